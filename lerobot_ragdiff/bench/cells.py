"""Benchmark cells: one cell is the episodes of one (task, protocol, mode), computed by `run_cell` (or a
sensitivity sweep's `SensitivityCell.run`) and kept on disk as one JSON file, written atomically, so a
rerun skips what is done and parallel runs over disjoint tasks never collide. Each cell records the
settings it was computed with (`cell_settings`); a rerun recomputes a cell whose settings changed."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from ..memory.store import content_digest
from .protocols import RUNNERS, cell_size, run_q1
from .software import software_versions
from .tasks import MEMORY_MODES, Budget, eval_overrides, task_slug

# The guidance-scale sweep: one scale varies, the other stays at the checkpoint's default.
ATTN_SCALES = (0.0, 0.5, 1.0, 2.0, 4.0)
VALUE_SCALES = (0.0, 0.1, 0.3, 1.0, 3.0)


def weights_digest(checkpoint: Path) -> str | None:
    """A short digest of a checkpoint's weights (`model.safetensors`), or None without the file."""
    weights = Path(checkpoint) / "model.safetensors"
    if not weights.is_file():
        return None
    stat = weights.stat()  # a rewritten file is hashed again; every cell of one checkpoint reads it once
    return _file_digest(str(weights.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=64)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def _canonical(value):
    return json.loads(json.dumps(value, sort_keys=True, default=float))


def memory_digest(memory_root: Path) -> str | None:
    """A digest of PrefMem's live content (index and change log), or None without a readable memory (a
    broken memory: the cell's own run reports it)."""
    digest = content_digest(memory_root)
    return digest[:16] if digest is not None else None


def run_cell(task: str, protocol: str, mode: str, checkpoint: Path, memory_root: Path, budget: Budget,
             progress=None) -> dict:
    """The cell of (`task`, `protocol`, `mode`): its episodes, with the settings they were computed with."""
    settings, start = cell_settings(task, protocol, mode, budget, checkpoint, memory_root), time.time()
    episodes = RUNNERS[protocol](task, mode, checkpoint, memory_root, budget, progress)
    return {"task": task, "protocol": protocol, "mode": mode, "budget": budget.name, "episodes": episodes,
            "seconds": time.time() - start, "settings": settings}


def cell_settings(task: str, protocol: str, mode: str, budget: Budget, checkpoint: Path,
                  memory_root: Path | None = None, overrides: dict | None = None) -> dict:
    """What a cell's figures depend on besides the code: the budget's protocol sizes, the evaluation
    overrides of the task (its guidance scales, executed actions per chunk) plus `overrides`, the
    checkpoint's weights and, for the modes that read it, PrefMem's content."""
    settings = {"budget": budget.name, "episodes": cell_size(task, protocol, budget),
                "episode_length": budget.episode_length, "overrides": eval_overrides(task, checkpoint) | (overrides or {}),
                "checkpoint": weights_digest(checkpoint)}
    if mode in MEMORY_MODES:
        settings["memory"] = memory_digest(memory_root) if memory_root is not None else None
    return _canonical(settings)


class CellStore:
    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, task: str, protocol: str, name: str) -> Path:
        return self.root / task_slug(task) / "cells" / f"{protocol}__{name}.json"

    def has(self, task: str, protocol: str, name: str, settings: dict | None = None) -> bool:
        """Whether the cell is done, and, given `settings`, done with those (a cell of other settings,
        or of none recorded, is to be computed again)."""
        path = self.path(task, protocol, name)
        if not path.is_file():
            return False
        if settings is None:
            return True
        try:
            return json.loads(path.read_text()).get("settings") == _canonical(settings)
        except json.JSONDecodeError:
            return False  # a corrupt cell is computed again, and overwritten atomically

    def save(self, cell: dict) -> Path:
        """Write `cell`, with the software of this process unless it records its own (a cell is saved by
        the process that computed it, or by the one whose `--workers` did: the same interpreter and packages)."""
        cell = {**cell, "software": cell.get("software") or software_versions()}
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
        settings, start = self.settings(checkpoint, memory_root, budget), time.time()
        episodes = run_q1(self.task, "ragdiff", checkpoint, memory_root, budget, progress, **self.overrides)
        return {"task": self.task, "protocol": "sensitivity", "mode": self.name, "scale": self.scale,
                "value": self.value, "budget": budget.name, "episodes": episodes, "seconds": time.time() - start,
                "settings": settings}

    @property
    def overrides(self) -> dict:
        return {f"guidance.{self.scale}": self.value}

    def settings(self, checkpoint: Path, memory_root: Path, budget: Budget) -> dict:
        return cell_settings(self.task, "q1", "ragdiff", budget, checkpoint, memory_root, self.overrides)


def sensitivity_cells(task: str) -> list[SensitivityCell]:
    return ([SensitivityCell(task, "attn_scale", v) for v in ATTN_SCALES]
            + [SensitivityCell(task, "value_scale", v) for v in VALUE_SCALES])
