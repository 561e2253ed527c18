"""No import loop inside the benchmark package: its modules' imports of each other, at module level or
inside a function alike, form no cycle."""

import ast
from pathlib import Path

import lerobot_ragdiff.bench

BENCH = Path(lerobot_ragdiff.bench.__file__).parent
PACKAGE = "lerobot_ragdiff.bench"


def bench_imports(path: Path) -> set[str]:
    """The bench modules `path` imports anywhere in its body (`from .x import`, `from . import x`,
    `import lerobot_ragdiff.bench.x`, ...)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:
                base = f"{PACKAGE}.{node.module}" if node.module else PACKAGE
            elif node.level == 0 and node.module:
                base = node.module
            else:
                continue
            targets = [base] if base != PACKAGE else [f"{PACKAGE}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            continue
        names |= {t.removeprefix(PACKAGE + ".").split(".")[0] for t in targets if t.startswith(PACKAGE + ".")}
    return names


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path + [node, nxt]
            if nxt not in state and (cycle := visit(nxt, path + [node])):
                return cycle
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node, [])):
            return cycle
    return None


def test_the_cycle_finder_finds_a_lazy_import_loop(tmp_path):
    (tmp_path / "a.py").write_text("from .b import x\n")
    (tmp_path / "b.py").write_text("def f():\n    from .a import y\n")
    graph = {p.stem: bench_imports(p) for p in tmp_path.glob("*.py")}
    assert graph == {"a": {"b"}, "b": {"a"}}
    assert find_cycle(graph) == ["a", "b", "a"]


def test_bench_modules_import_each_other_without_a_loop():
    graph = {path.stem: bench_imports(path) - {path.stem} for path in BENCH.glob("*.py")}
    assert graph["cells"] >= {"protocols"}  # the walk sees the imports
    assert find_cycle(graph) is None, find_cycle(graph)
