"""Finished benchmark cells on disk: one JSON file per (task, protocol, mode), written atomically, so a
rerun skips what is done and parallel runs over disjoint tasks never collide."""

from __future__ import annotations

import json
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from .tasks import Budget, task_slug

# The guidance-scale sweep: one scale varies, the other stays at the checkpoint's default.
ATTN_SCALES = (0.0, 0.5, 1.0, 2.0, 4.0)
VALUE_SCALES = (0.0, 0.1, 0.3, 1.0, 3.0)


class CellStore:
    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, task: str, protocol: str, name: str) -> Path:
        return self.root / task_slug(task) / "cells" / f"{protocol}__{name}.json"

    def has(self, task: str, protocol: str, name: str) -> bool:
        return self.path(task, protocol, name).is_file()

    def save(self, cell: dict) -> Path:
        path = self.path(cell["task"], cell["protocol"], cell["mode"])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        tmp.write_text(json.dumps(cell, default=float))
        os.replace(tmp, path)  # a killed run leaves the old file or the new one, never half of one
        return path

    def cells(self) -> list[dict]:
        out = []
        for path in sorted(self.root.glob("*/cells/*.json")):
            try:
                out.append(json.loads(path.read_text()))
            except json.JSONDecodeError as err:
                raise ValueError(f"Benchmark cell {path} is corrupt ({err}); delete it to recompute it") from err
        return out


@dataclass(frozen=True)
class SensitivityCell:
    """ragdiff under Q1 with one guidance scale changed."""

    task: str
    scale: str  # "attn_scale" | "value_scale"
    value: float

    @property
    def name(self) -> str:
        return f"{self.scale}={self.value:g}"

    def run(self, checkpoint: Path, memory_root: Path, budget: Budget, progress=None) -> dict:
        from .protocols import run_q1

        start = time.time()
        episodes = run_q1(self.task, "ragdiff", checkpoint, memory_root, budget, progress,
                          **{f"guidance.{self.scale}": self.value})
        return {"task": self.task, "protocol": "sensitivity", "mode": self.name, "scale": self.scale,
                "value": self.value, "budget": budget.name, "episodes": episodes, "seconds": time.time() - start}


def sensitivity_cells(task: str) -> list[SensitivityCell]:
    return ([SensitivityCell(task, "attn_scale", v) for v in ATTN_SCALES]
            + [SensitivityCell(task, "value_scale", v) for v in VALUE_SCALES])
