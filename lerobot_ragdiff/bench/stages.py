"""The `.done` markers of a task's build stages. A marker names the budget and the stage's recipe (what
of the budget shaped its result), so a rerun skips a finished stage, and a budget that would build it
otherwise is refused rather than built on (a smoke checkpoint evaluated under the full budget, or a
24,000-step base under a 48,000-step budget)."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path


class StageMarkers:
    def __init__(self, folder: Path, budget_name: str):
        self.folder, self.budget_name = Path(folder), budget_name

    def path(self, stage: str) -> Path:
        return self.folder / f".{stage}.done"

    def run_once(self, marker: Path, step: Callable, *args, recipe: dict | None = None) -> None:
        """Run `step(*args)` unless `marker` says it finished; then write the marker."""
        if not marker.exists():
            step(*args)
            marker.write_text(json.dumps({"budget": self.budget_name, **(recipe or {})}) + "\n")

    def check(self, stages: Iterable[str], recipe_of: Callable[[str], dict]) -> None:
        """Refuse a finished stage built with another budget, or with other settings of this one."""
        for stage in stages:
            marker = self.path(stage)
            if not marker.exists():
                continue
            text = marker.read_text().strip()
            try:
                made = json.loads(text)
            except json.JSONDecodeError:  # a marker that names only its budget ("ok": none)
                made = {"budget": text}
            if not isinstance(made, dict):
                made = {"budget": text}
            name = made.pop("budget", None)
            if name not in ("ok", self.budget_name):
                raise ValueError(f"{self.folder} was built with the {name!r} budget ({marker.name}); give "
                                 f"another --output_dir, or delete that folder, to run the {self.budget_name!r} budget")
            if made and made != (wanted := json.loads(json.dumps(recipe_of(stage)))):
                changed = ", ".join(f"{key} {made.get(key)!r} (now {wanted.get(key)!r})"
                                    for key in sorted(made.keys() | wanted.keys()) if made.get(key) != wanted.get(key))
                raise ValueError(f"{self.folder}'s {stage} stage was built with other settings of the "
                                 f"{self.budget_name!r} budget ({marker.name}): {changed}. Give another "
                                 f"--output_dir, or delete that folder, to build it with these settings")
