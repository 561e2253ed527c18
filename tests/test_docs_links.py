"""The user docs hold together: every relative link and image in README.md and docs/*.md resolves
(files, and `#anchors` to headings), no doc names an experiment run, and docs/ stays under 300 KB."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
MAX_DOCS_BYTES = 300_000

LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)


def _prose(text: str) -> str:
    """The markdown without code blocks and inline code, where brackets are not links."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def links(text: str) -> list[str]:
    return LINK.findall(_prose(text))


def anchors(text: str) -> set[str]:
    """GitHub's heading ids: lower case, punctuation dropped, spaces to hyphens, repeats numbered."""
    seen: dict[str, int] = {}
    out = set()
    for title in HEADING.findall(FENCE.sub("", text)):
        slug = re.sub(r"[^\w\- ]", "", title.replace("`", "").strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def broken_links(page: Path) -> list[str]:
    broken = []
    for target in links(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto: ...
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target} (no file {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest})")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text(encoding="utf-8")):
            broken.append(f"{target} (no heading #{anchor} in {dest.name})")
    return broken


def tree_bytes(folder: Path) -> int:
    """Apparent size of a folder as `du -sb` counts it: every file and every directory entry."""
    return sum(p.lstat().st_size for p in [folder, *folder.rglob("*")])


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_and_image_resolves(page):
    assert page.exists()
    assert broken_links(page) == []


def test_docs_images_are_all_linked():
    linked = {(page.parent / t.partition("#")[0]).resolve() for page in PAGES
              for t in links(page.read_text(encoding="utf-8"))}
    unlinked = [p.name for p in sorted((DOCS / "img").glob("*")) if p.resolve() not in linked]
    assert unlinked == []


def test_docs_name_no_experiment_runs():
    pattern = re.compile(r"\bruns? [A-Z]{1,2}\b|run_[A-Z]{1,2}\b")
    found = [f"{p.name}: {m.group(0)}" for p in PAGES for m in pattern.finditer(p.read_text(encoding="utf-8"))]
    assert found == []


def test_docs_folder_is_small():
    assert tree_bytes(DOCS) < MAX_DOCS_BYTES


def test_checks_catch_what_they_guard(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# Title here\n\n[ok](#title-here) ![gone](img/missing.png) [bad](#nowhere)\n"
                    "```\n[not a link](nowhere.md)\n```\n`[code](x.md)` [web](https://example.org)\n")
    assert [b.split(" (")[0] for b in broken_links(page)] == ["img/missing.png", "#nowhere"]
    (tmp_path / "big.bin").write_bytes(b"\0" * MAX_DOCS_BYTES)
    assert tree_bytes(tmp_path) >= MAX_DOCS_BYTES
    assert anchors("## Force models: `lerobot-ragdiff-fit-force`\n## A × B\n## A × B\n") == {
        "force-models-lerobot-ragdiff-fit-force", "a--b", "a--b-1"}
