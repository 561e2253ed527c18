"""The per-episode log of a recorded dataset: one JSON line per episode in `EPISODE_LOG`.

Each record names the dataset episode index, the env seed, the expert variant, the task, the simulated
user and the metrics (recording.py writes them); it is pushed to the Hub with the dataset.
"""

import json
import os
from pathlib import Path

EPISODE_LOG = "meta/ragdiff_episodes.jsonl"


def load_episode_log(root: str | Path) -> list[dict]:
    """The per-episode records (seed, expert variant, user, metrics) of a recorded dataset."""
    path = Path(root) / EPISODE_LOG
    if not path.exists():
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def write_merged_log(sources: list[str | Path], merged_root: str | Path) -> bool:
    """The episode log of a dataset that LeRobot's merge (`lerobot-edit-dataset --operation.type=merge`)
    built from `sources`, in that order: their records, renumbered as the merge numbers the episodes, each
    naming its `source`. LeRobot's tools copy only their own metadata. Written only when every source
    has a complete log (returns whether it was), since a partial one would misname episodes."""
    records = []
    for source in sources:
        log, info = load_episode_log(source), Path(source) / "meta" / "info.json"
        if not log or not info.exists():
            return False
        info = json.loads(info.read_text())
        if len(log) != info["total_episodes"] or [r["episode_index"] for r in log] != list(range(len(log))):
            return False
        records += [r | {"episode_index": len(records) + i, "source": str(source)} for i, r in enumerate(log)]
    merged = json.loads((Path(merged_root) / "meta" / "info.json").read_text())
    if merged["total_episodes"] != len(records):
        raise ValueError(f"The merged dataset at {merged_root} holds {merged['total_episodes']} episodes, its "
                         f"sources' logs {len(records)}")
    path = Path(merged_root) / EPISODE_LOG
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    os.replace(tmp, path)
    return True


def append_record(root: Path, record: dict) -> None:
    """Append one episode's record to the log, flushed to disk before the next episode starts."""
    path = root / EPISODE_LOG
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def trim_log(root: Path, n_episodes: int) -> list[dict]:
    """Keep the log lines of the episodes the dataset really holds (after a hard kill)."""
    records = [r for r in load_episode_log(root) if r["episode_index"] < n_episodes]
    path = root / EPISODE_LOG
    if path.exists():
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
        os.replace(tmp, path)
    return records
