"""A trained `ragdiff` checkpoint's training loss on chosen episodes of a LeRobotDataset: the episodes it
was trained on against held-out ones tells over- from underfitting (`lerobot-train` logs only the
training batches' loss).

    .venv/bin/python benchmarks/bench_heldout_loss.py --policy.path=DIR/pretrained_model \\
        --dataset.root=DATASET --episodes="[[0,100],[100,400]]" [--batches=20] [--batch_size=64]

Each pair `[A,B]` of `--episodes` is one split (episodes A to B-1), named `A:B` in the output. The checkpoint's own pre-processor normalises
the batches; the policy runs in eval mode (no dropout) without gradients. Every split and every
checkpoint draws the same frames from the same episodes and the same diffusion noise and timesteps
(seeded), so two checkpoints' figures on one split are paired. Beside the loss terms (whose mean over
uniformly drawn timesteps is dominated by the noisiest ones), `action_mse` is the mean squared error,
in the dataset's action units (the checkpoint's post-processor unnormalises the chunk; PushT: px²)
averaged over the action dimensions, between a chunk DP samples (`sampler=dp`, seeded noise) and the
demonstration's actions over the steps a chunk executes. It compares checkpoints whose normalisation
statistics differ (bases trained on different recordings); the loss terms are in each checkpoint's
own normalised units. Prints the mean of each figure over the batches, ± its 95 % t interval.
"""

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION
from torch.utils.data import default_collate
from tqdm import tqdm

from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.scripts import cli
from lerobot_ragdiff.stats import t_interval

PROG = "bench_heldout_loss.py"


@dataclass
class HeldoutLossConfig:
    # The ragdiff checkpoint (pretrained_model folder).
    policy: cli.PolicyPathConfig = field(default_factory=cli.PolicyPathConfig)
    dataset: cli.DatasetConfig = field(default_factory=lambda: cli.DatasetConfig(repo_id="local/heldout"))
    # The splits, each a pair [A,B]: episodes A to B-1.
    episodes: list[tuple[int, int]] = field(default_factory=list)
    batches: int = 20
    batch_size: int = 64
    seed: int = 0
    # A JSON file for the figures (overwritten).
    output: str | None = None

    def __post_init__(self):
        if self.policy.path is None or self.dataset.root is None:
            raise ValueError("`--policy.path` and `--dataset.root` are required.")
        if not self.episodes:
            raise ValueError('`--episodes` is required, e.g. `--episodes="[[0,100],[100,400]]"`.')
        for start, stop in self.episodes:
            if not 0 <= start < stop:
                raise ValueError(f"`--episodes` [{start},{stop}]: need 0 <= A < B")
        if self.batches < 2 or self.batch_size < 1:
            raise ValueError("`--batches` must be at least 2 (for an interval) and `--batch_size` at least 1")


def old_episodes_flag(args: list[str]) -> str | None:
    """The message for argparse's repeated `--episodes=A:B`, or None."""
    splits = [a.partition("=")[2] for a in args if a.startswith("--episodes=") and ":" in a]
    if not splits:
        return None
    pairs = ",".join(f"[{x.replace(':', ',')}]" for x in splits)
    return f"`--episodes={splits[0]}` is now `--episodes=[{pairs}]` (each split a pair [A,B])"


def executed_action_mse(policy, postprocessor, batch: dict, actions: torch.Tensor) -> float:
    """MSE, in the dataset's units, between DP's sampled chunk for the (normalised) `batch` and the
    demonstrated `actions` on the steps a chunk executes (from the last observation step on, as
    LeRobot's diffusion policy executes), padding left out."""
    cfg = policy.config
    start = cfg.n_obs_steps - 1
    steps = slice(start, start + cfg.n_action_steps)
    policy.reset()  # an empty queue: predict_action_chunk reads the batch's observation window
    chunk = postprocessor(policy.predict_action_chunk(batch))
    err = ((chunk - actions[:, steps]) ** 2).mean(-1)
    return float(err[~batch[f"{ACTION}_is_pad"][:, steps]].mean())


@torch.no_grad()
def split_losses(policy, preprocessor, postprocessor, dataset: LeRobotDataset, batches: int, batch_size: int,
                 seed: int) -> dict[str, list[float]]:
    """Each loss term of `policy.forward` on `batches` seeded batches of `dataset`'s frames."""
    frames = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))
    if len(frames) < batches * batch_size:
        raise ValueError(f"{len(frames)} frames hold fewer than {batches} batches of {batch_size}")
    terms: dict[str, list[float]] = {}
    for b in tqdm(range(batches), desc="batches", leave=False):
        batch = default_collate([dataset[int(i)] for i in frames[b * batch_size:(b + 1) * batch_size]])
        actions = batch[ACTION].clone()  # the demonstration, in dataset units
        batch = preprocessor(batch)
        torch.manual_seed(seed + b)  # the same noise and timesteps for every checkpoint
        loss, info = policy.forward(batch)
        info["action_mse"] = executed_action_mse(policy, postprocessor, batch, actions)
        for name, value in {"loss": loss.item(), **info}.items():
            terms.setdefault(name, []).append(float(value))
    return terms


def main(argv: list[str] | None = None):
    args = cli.argv(argv)
    if (message := old_episodes_flag(args)) is not None:
        raise cli.CLIError(PROG, message)
    cfg = cli.parse(HeldoutLossConfig, args, PROG, cli.RENAMED_FLAGS | {"--repo_id": "--dataset.repo_id"})
    checkpoint, root, repo_id = Path(cfg.policy.path), Path(cfg.dataset.root), cfg.dataset.repo_id
    splits = [range(start, stop) for start, stop in cfg.episodes]

    policy = RagDiffPolicy.from_pretrained(checkpoint).eval()
    policy.config.sampler = "dp"  # action_mse is the base's, unguided
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    for split in splits:
        if split.stop > meta.total_episodes:
            raise cli.CLIError(PROG, f"`--episodes` [{split.start},{split.stop}]: the dataset has "
                                     f"{meta.total_episodes} episodes")
    delta_timestamps = resolve_delta_timestamps(policy.config, meta)
    report = {"checkpoint": str(checkpoint), "dataset_root": str(root), "splits": {}}
    for split in splits:
        dataset = LeRobotDataset(repo_id, root=root, episodes=list(split),
                                 delta_timestamps=delta_timestamps)
        terms = split_losses(policy, preprocessor, postprocessor, dataset, cfg.batches, cfg.batch_size, cfg.seed)
        name = f"{split.start}:{split.stop}"
        report["splits"][name] = {k: dict(zip(("mean", "ci95_half_width"), t_interval(v)[:2]),
                                          batches=v)  # per batch: pair two checkpoints batch by batch
                                  for k, v in terms.items()}
        print(f"episodes {name}: " + "  ".join(f"{k} {s['mean']:.4f} ± {s['ci95_half_width']:.4f}"
                                               for k, s in report["splits"][name].items()))
    if cfg.output:
        output = Path(cfg.output)
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
