"""`lerobot-ragdiff-memory {build,inspect,update,push,pull}`: manage a PrefMem.

    lerobot-ragdiff-memory build --policy.path=CKPT --dataset.repo_id=R --dataset.root=D --output_dir=MEM
        [--stride=4] [--episodes="[0,1,2]"] [--only_careful=true] [--copy_dataset=false]
        [--memory.encoder=policy|clip|siglip --memory.encoder_name=ID_OR_PATH --memory.text_encoder=ID|minilm]
        [--memory.index=...] [--preference_codec=auto] [--preference_key=COLUMN]
    lerobot-ragdiff-memory inspect --memory.path=MEM
    lerobot-ragdiff-memory update --memory.path=MEM --entry="[3,7]" --preference='{"force_threshold": 5}'
    lerobot-ragdiff-memory push --memory.path=MEM --repo_id=user/my_prefmem [--private=true]
    lerobot-ragdiff-memory pull --repo_id=user/my_prefmem [--revision=main]

The first word picks the subcommand; its flags follow LeRobot's `--key=value` style (draccus), and
`lerobot-ragdiff-memory <subcommand> --help` lists them.
"""

import json
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lerobot_ragdiff.scripts import cli
from lerobot_ragdiff.scripts.cli import DatasetConfig, PolicyPathConfig

PROG = "lerobot-ragdiff-memory"
RENAMED = cli.RENAMED_FLAGS | {"--path": "--memory.path", "--no_copy_dataset": "--copy_dataset=false"}


@dataclass
class EncoderOverrides:
    """Overrides of the checkpoint's `memory` config for the memory being built (default: the checkpoint's)."""

    # policy | clip | siglip
    encoder: str | None = None
    # Hub id or local folder of the clip/siglip model.
    encoder_name: str | None = None
    # Hub id or local folder of the instruction encoder, or minilm.
    text_encoder: str | None = None
    # The FAISS index kind.
    index: str | None = None


@dataclass
class MemoryPathConfig:
    # Local folder of a memory (written by `lerobot-ragdiff-memory build`).
    path: str | None = None


@dataclass
class BuildConfig:
    """Build a memory from LeRobotDataset episodes."""

    policy: PolicyPathConfig = field(default_factory=PolicyPathConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    # Folder of the new memory.
    output_dir: str | None = None
    # One entry every `stride` frames.
    stride: int = 4
    # Episode indices to take (default: all).
    episodes: list[int] | None = None
    memory: EncoderOverrides = field(default_factory=EncoderOverrides)
    preference_codec: str = "auto"
    # Column of the preference vectors (default: annotation.preference, else observation.preference).
    preference_key: str | None = None
    # Keep only demonstrations that respected their user.
    only_careful: bool = False
    # Copy the dataset into the memory (a memory without it cannot be pushed on its own).
    copy_dataset: bool = True

    def validate(self) -> None:
        _require(self, "policy.path", "dataset.repo_id", "dataset.root", "output_dir")


@dataclass
class InspectConfig:
    """Summarise a memory."""

    memory: MemoryPathConfig = field(default_factory=MemoryPathConfig)

    def validate(self) -> None:
        _require(self, "memory.path")


@dataclass
class UpdateConfig:
    """Merge a preference into given entries."""

    memory: MemoryPathConfig = field(default_factory=MemoryPathConfig)
    # Entry indices.
    entry: list[int] | None = None
    # The preference, e.g. {"force_threshold": 5}.
    preference: dict[str, Any] | None = None

    def validate(self) -> None:
        _require(self, "memory.path", "entry", "preference")


@dataclass
class PushConfig:
    """Upload a memory as a Hub dataset repo."""

    memory: MemoryPathConfig = field(default_factory=MemoryPathConfig)
    repo_id: str | None = None
    private: bool = False

    def validate(self) -> None:
        _require(self, "memory.path", "repo_id")


@dataclass
class PullConfig:
    """Download a memory from the Hub and print its local path."""

    repo_id: str | None = None
    revision: str | None = None

    def validate(self) -> None:
        _require(self, "repo_id")


SUBCOMMANDS = {"build": BuildConfig, "inspect": InspectConfig, "update": UpdateConfig, "push": PushConfig,
               "pull": PullConfig}


def _require(cfg, *names: str) -> None:
    for name in names:
        value = cfg
        for part in name.split("."):
            value = getattr(value, part)
        if value is None:
            raise ValueError(f"`--{name}` is required.")


def cmd_build(cfg: BuildConfig) -> None:
    from lerobot_ragdiff.memory.build import build_memory
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    policy = RagDiffPolicy.from_pretrained(cfg.policy.path).eval()
    for name in ("encoder", "encoder_name", "text_encoder", "index"):
        if getattr(cfg.memory, name) is not None:
            setattr(policy.config.memory, name, getattr(cfg.memory, name))
    policy.config.memory.validate()
    memory = build_memory(policy, cfg.dataset.root, cfg.dataset.repo_id, cfg.output_dir, stride=cfg.stride,
                          episodes=cfg.episodes, copy_dataset=cfg.copy_dataset,
                          preference_codec=cfg.preference_codec, preference_key=cfg.preference_key,
                          only_careful=cfg.only_careful)
    print(f"Built a memory of {len(memory)} entries (encoder {memory.manifest['encoder']}, dim {memory.dim}) "
          f"at {cfg.output_dir}")


def summary(memory) -> dict:
    kinds = Counter()
    thresholds = []
    for pref in memory.preferences:
        kinds.update(r.kind for r in pref.regions)
        if pref.force_threshold is not None:
            thresholds.append(pref.force_threshold)
    nearest = nearest_similarities(memory)
    return {
        "entries": len(memory), "dim": memory.dim, "index": memory.index_kind,
        "encoder": memory.manifest.get("encoder"), "dataset": memory.manifest.get("dataset_repo_id"),
        "runtime_entries": sum(e.get("source") == "runtime" for e in memory.entries),
        "updated_entries": sum(bool(e.get("updated")) for e in memory.entries),
        "with_force_threshold": len(thresholds),
        "force_threshold_range": [min(thresholds), max(thresholds)] if thresholds else None,
        "region_kinds": dict(kinds),
        "instructions": sorted({e.get("instruction") for e in memory.entries if e.get("instruction")})[:10],
        # Similarity of entries to their nearest other entry of the same demonstration (in-cluster) and
        # of another one (out-of-cluster): choose memory.delta in the gap, as the paper does.
        **{f"nearest_{name}_similarity_quantiles": {
            q: round(float(np.quantile(values, q)), 4) for q in (0.05, 0.25, 0.5, 0.75, 0.95)}
           for name, values in nearest.items() if len(values)},
    }


def nearest_similarities(memory, sample: int = 256) -> dict[str, np.ndarray]:
    """For up to `sample` entries: the similarity to their nearest other entry of the same episode and
    of another episode (entries appended at run time count as one episode of their own)."""
    rows = np.random.default_rng(0).choice(len(memory), min(len(memory), sample), replace=False)
    episodes = np.array([e.get("episode_index", -1) for e in memory.entries])
    best = {"in_episode": np.full(len(rows), -np.inf), "other_episode": np.full(len(rows), -np.inf)}
    for start in range(0, len(memory), 65_536):  # blocks of entries: bounded memory for large banks
        cols = np.arange(start, min(start + 65_536, len(memory)))
        scores = memory.embeddings[rows] @ memory.embeddings[cols].T
        scores[rows[:, None] == cols[None]] = -np.inf  # not itself
        same = episodes[rows][:, None] == episodes[cols][None]
        for name, mask in (("in_episode", same), ("other_episode", ~same)):
            best[name] = np.maximum(best[name], np.where(mask, scores, -np.inf).max(1))
    return {name: values[np.isfinite(values)] for name, values in best.items()}


def main(argv: list[str] | None = None) -> None:
    args = cli.argv(argv)
    if not args or args[0] not in SUBCOMMANDS:
        hint = "" if not args or args[0].startswith("-") else f" Got {args[0]!r}."
        raise cli.CLIError(PROG, f"the first word picks the subcommand: one of {', '.join(SUBCOMMANDS)}.{hint}")
    command = args[0]
    cfg = cli.parse(SUBCOMMANDS[command], args[1:], f"{PROG} {command}", RENAMED)
    from lerobot_ragdiff.memory.store import PrefMem, PrefMemError
    from lerobot_ragdiff.preferences import Preference

    try:
        cfg.validate()
        if command == "build":
            cmd_build(cfg)
        elif command == "inspect":
            print(json.dumps(summary(PrefMem.load(cfg.memory.path)), indent=2))
        elif command == "update":
            memory = PrefMem.load(cfg.memory.path)
            preference = Preference.from_dict(cfg.preference)
            for i in cfg.entry:
                if not 0 <= i < len(memory):
                    raise PrefMemError(f"Entry {i} does not exist (the memory has {len(memory)} entries)")
            for i in cfg.entry:
                memory.preferences[i] = memory.preferences[i].merged_with(preference)
                memory.entries[i]["preference"] = memory.preferences[i].to_dict()
                memory.entries[i]["updated"] = True
            memory.save()
            print(f"Updated entries {cfg.entry}")
        elif command == "push":
            print(PrefMem.load(cfg.memory.path).push_to_hub(cfg.repo_id, private=cfg.private or None))
        elif command == "pull":
            from huggingface_hub import snapshot_download
            from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

            from lerobot_ragdiff.memory.checks import check_revision

            check_revision(cfg.revision)
            try:
                folder = snapshot_download(repo_id=cfg.repo_id, repo_type="dataset", revision=cfg.revision)
            except (HfHubHTTPError, LocalEntryNotFoundError) as err:  # not on the Hub, or offline and not cached
                raise PrefMemError(f"Cannot fetch the dataset repo {cfg.repo_id!r}"
                                   f"{f' at {cfg.revision!r}' if cfg.revision else ''}: {err}") from err
            PrefMem.load(folder)  # validate what was downloaded
            print(folder)
    except (PrefMemError, ValueError, FileExistsError) as err:
        raise cli.CLIError(f"{PROG} {command}", str(err)) from None


if __name__ == "__main__":
    main()
