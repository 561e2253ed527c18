"""Build PrefMem from LeRobotDataset episodes: overlapping windows of T_o observations and a T_a-step
action snippet, each annotated with the preference stated in that frame (paper §IV-C b)."""

import shutil
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from ..keys import ANNOTATION_CAREFUL, ANNOTATION_PREFERENCE, OBS_PREFERENCE
from ..preference_codecs import decode_batch
from ..preferences import Preference
from ..episode_log import load_episode_log
from .encoders import make_text_encoder, make_window_encoder
from .store import PrefMem

# The users' true preferences, as the project's recorder annotates them; else what they stated.
PREFERENCE_KEYS = (ANNOTATION_PREFERENCE, OBS_PREFERENCE)
CAREFUL_KEY = ANNOTATION_CAREFUL


def _column(ds: LeRobotDataset, key: str) -> np.ndarray:
    return np.stack([np.asarray(v, dtype=np.float32) for v in ds.hf_dataset[key]])


def window_indices(episode_starts: np.ndarray, episode_ends: np.ndarray, n_obs: int, horizon: int,
                   stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each window anchor frame i: observation frames i-T_o+1..i and action frames i-T_o+1..
    i-T_o+horizon, clamped to the episode (LeRobot's copy-padding at episode edges)."""
    anchors, obs_idx, act_idx = [], [], []
    for start, end in zip(episode_starts, episode_ends, strict=True):
        for i in range(start, end, stride):
            anchors.append(i)
            obs_idx.append(np.clip(np.arange(i - n_obs + 1, i + 1), start, end - 1))
            act_idx.append(np.clip(np.arange(i - n_obs + 1, i - n_obs + 1 + horizon), start, end - 1))
    return np.array(anchors), np.array(obs_idx), np.array(act_idx)


def build_memory(policy, dataset_root: str | Path, repo_id: str, out: str | Path, stride: int = 4,
                 episodes: list[int] | None = None, copy_dataset: bool = True, preference_codec: str = "auto",
                 preference_key: str | None = None, only_careful: bool = False) -> PrefMem:
    """Encode every `stride`-th window of the dataset with the memory encoder of `policy.config.memory`.

    `preference_key`: the column holding each frame's preference vector (default: `annotation.preference`
    when the dataset has it, else `observation.preference`). `only_careful`: keep only the windows of
    demonstrations that respected their user (`annotation.careful` = 1) and that the expert executed
    itself (not DART's or DAgger's episodes, by the episode log), so prompts show compliant motion.
    """
    cfg = policy.config
    ds = LeRobotDataset(repo_id, root=dataset_root, episodes=episodes)
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} already exists and is not empty; pick a new folder for the memory")
    ep_index = np.asarray(ds.hf_dataset["episode_index"])
    bounds = np.flatnonzero(np.diff(ep_index)) + 1
    starts, ends = np.r_[0, bounds], np.r_[bounds, len(ep_index)]
    anchors, obs_idx, act_idx = window_indices(starts, ends, cfg.n_obs_steps, cfg.horizon, stride)
    if only_careful:
        if CAREFUL_KEY not in ds.features:
            raise ValueError(f"only_careful needs the `{CAREFUL_KEY}` column, which this dataset lacks")
        keep = _column(ds, CAREFUL_KEY).reshape(len(ds), -1)[anchors, 0] > 0.5
        # Episodes the env ran with other actions than their labels (DART noise, a DAgger policy: the
        # episode log's `execution`) show states and forces of that motion, not the careful expert's.
        executed_otherwise = [r["episode_index"] for r in load_episode_log(dataset_root) if r.get("execution")]
        keep &= ~np.isin(ep_index[anchors], executed_otherwise)
        if not keep.any():
            raise ValueError(f"only_careful: no episode of {dataset_root} is a careful demonstration the expert "
                             f"executed itself ({len(executed_otherwise)} ran other actions than their labels)")
        anchors, obs_idx, act_idx = anchors[keep], obs_idx[keep], act_idx[keep]
    if preference_key is None:
        preference_key = next((k for k in PREFERENCE_KEYS if k in ds.features), None)

    snippet_keys = [k for k in cfg.input_features if k in ds.features and not k.startswith("observation.image")]
    snippet_keys = [k for k in snippet_keys if k in ("observation.state", "observation.environment_state")]
    snippets = {k: _column(ds, k)[obs_idx] for k in snippet_keys}
    for key in cfg.image_features:
        frames = np.stack([np.asarray(ds.hf_dataset[int(i)][key]) for i in range(len(ds))])
        snippets[key] = frames[obs_idx]
    snippets["action"] = _column(ds, "action")[act_idx]

    preferences = [Preference()] * len(anchors)
    if preference_key is not None:
        if preference_key not in ds.features:
            raise ValueError(f"The dataset has no `{preference_key}` column")
        decoded = decode_batch(_column(ds, preference_key)[anchors], preference_codec)
        preferences = [p if p is not None else Preference() for p in decoded]
    task_index = np.asarray(ds.hf_dataset["task_index"])[anchors]
    tasks = ds.meta.tasks
    task_names = {int(row.task_index): name for name, row in tasks.iterrows()} if hasattr(tasks, "iterrows") else {}
    instructions = [task_names.get(int(t)) for t in task_index]

    encoder = make_window_encoder(cfg.memory, policy.retrieval)
    windows = {k: torch.from_numpy(v) for k, v in snippets.items() if k != "action"}
    keys = []
    for start in tqdm(range(0, len(anchors), 512), desc="Encoding memory windows", unit="batch"):
        keys.append(encoder.encode_windows({k: v[start:start + 512] for k, v in windows.items()}))
    embeddings = np.concatenate(keys)
    text_encoder = make_text_encoder(cfg.memory, encoder)
    text_embeddings = None
    if text_encoder is not None and any(instructions):
        unique = sorted({t for t in instructions if t})
        table = dict(zip(unique, text_encoder.encode_texts(unique), strict=True))
        dim = next(iter(table.values())).shape[0]
        text_embeddings = np.stack([table.get(t, np.zeros(dim, np.float32)) for t in instructions])

    entries = [
        {"episode_index": int(ep_index[a]), "frame_index": int(a), "preference": p.to_dict(),
         "instruction": instr, "source": "demo"}
        for a, p, instr in zip(anchors, preferences, instructions, strict=True)
    ]
    manifest = {
        "encoder": encoder.name, "encoder_fingerprint": encoder.fingerprint,
        "text_encoder": getattr(text_encoder, "fingerprint", None),
        "dataset_repo_id": repo_id, "dataset_revision": ds.meta.info.get("codebase_version"),
        "dataset_fingerprint": getattr(ds.hf_dataset, "_fingerprint", None),
        "n_obs_steps": cfg.n_obs_steps, "horizon": cfg.horizon, "stride": stride,
    }
    out.mkdir(parents=True, exist_ok=True)
    if copy_dataset:
        shutil.copytree(dataset_root, out / "dataset")
    memory = PrefMem(embeddings, snippets, entries, manifest, text_embeddings, root=out,
                     index_kind=cfg.memory.index, faiss_min_entries=cfg.memory.faiss_min_entries)
    memory.save(out)
    return memory
