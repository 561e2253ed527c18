"""Crash repair of a LeRobotDataset being recorded: snapshots of its metadata at each checkpoint, and
the restore of the last one after a hard kill (recording.py takes the snapshots and repairs on resume)."""

import json
import logging
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq

logger = logging.getLogger(__name__)

CHECKPOINT_DIR = "meta/.ragdiff_checkpoint"
CHECKPOINTED = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")


def snapshot(root: Path) -> None:
    """Copy the small metadata files of a finalised dataset (the state `repair_dataset` restores)."""
    tmp = root / (CHECKPOINT_DIR + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for rel in CHECKPOINTED:
        if (root / rel).exists():
            shutil.copy2(root / rel, tmp / Path(rel).name)
    final = root / CHECKPOINT_DIR
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def footer_rows(path: Path) -> int | None:
    """A parquet file's row count from its footer; None when the file has none (an interrupted write)."""
    try:
        return pq.ParquetFile(path).metadata.num_rows
    except Exception:  # noqa: BLE001 - any unreadable file is an interrupted write
        return None


def repair_dataset(root: str | Path) -> bool:
    """Bring a recording killed hard (SIGKILL, power loss) while saving back to its last checkpoint.

    Parquet files that were still being written (no footer; meta/tasks.parquet too), and the files of
    an episode that info.json counts but whose metadata row was never flushed, are removed and the
    metadata restored from the snapshot taken at the last checkpoint; the frames of an episode written
    but never counted are removed. Returns True when something was repaired."""
    root = Path(root)
    broken, readable = [], {}  # readable: path -> its row count (from the footer the check reads anyway)
    for sub in ("data", "meta/episodes"):
        for path in sorted((root / sub).rglob("*.parquet")):
            rows = footer_rows(path)
            if rows is None:
                broken.append(path)
            else:
                readable[path] = rows

    # meta/tasks.parquet is rewritten when an episode brings a new task: a kill there leaves it footer-less
    # (the snapshot holds the last checkpoint's copy, which the restore below puts back)
    tasks_path = root / "meta" / "tasks.parquet"
    if tasks_path.exists() and footer_rows(tasks_path) is None:
        broken.append(tasks_path)

    # the episode indices each readable file holds, read once
    episodes_in = {path: set(pq.read_table(path, columns=["episode_index"]).column(0).to_pylist())
                   for path in readable}

    # A kill between LeRobot writing info.json and flushing the episode's metadata row leaves every file
    # readable but info.json counting an episode that meta/episodes does not hold.
    info_path = root / "meta" / "info.json"
    listed = sum(rows for p, rows in readable.items() if "meta/episodes" in p.as_posix())
    total = json.loads(info_path.read_text()).get("total_episodes") if info_path.exists() else listed
    ahead = total != listed
    if not broken and not ahead:
        # A kill after an episode's frames were written but before it was counted: remove them.
        orphans = [p for p in readable if min(episodes_in[p], default=-1) >= total]
        for path in orphans:
            path.unlink()
        if orphans:
            logger.warning("Repaired %s: removed %d file(s) of an episode that was never saved.", root, len(orphans))
        return bool(orphans)
    snapshot = root / CHECKPOINT_DIR
    if not snapshot.exists():
        raise RuntimeError(f"{root} has unreadable files {broken} or metadata ahead of its episodes, and no "
                           "checkpoint to restore.")
    kept = json.loads((snapshot / "info.json").read_text())["total_episodes"]
    # the interrupted save's own files (LeRobot writes each resumed episode to new files)
    stale = [p for p in readable if min(episodes_in[p], default=-1) >= kept]
    mixed = [p for p in readable if p not in stale and max(episodes_in[p], default=-1) >= kept]
    if mixed:
        raise RuntimeError(f"{root}: {mixed} hold episodes before and after the last checkpoint ({kept} "
                           "episodes); it cannot be restored without losing saved episodes.")
    for path in broken + stale:
        path.unlink()
    for rel in CHECKPOINTED:
        src = snapshot / Path(rel).name
        if src.exists():
            tmp = root / (rel + ".tmp")
            tmp.write_bytes(src.read_bytes())
            os.replace(tmp, root / rel)
    logger.warning("Repaired %s: removed %d interrupted file(s), restored the last checkpoint (%d episodes).",
                   root, len(broken) + len(stale), kept)
    return True
