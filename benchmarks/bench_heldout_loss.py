"""A trained `ragdiff` checkpoint's training loss on chosen episodes of a LeRobotDataset: the episodes it
was trained on against held-out ones tells over- from underfitting (`lerobot-train` logs only the
training batches' loss).

    .venv/bin/python benchmarks/bench_heldout_loss.py --checkpoint=DIR/pretrained_model \\
        --dataset_root=DATASET --episodes=0:100 --episodes=100:400 [--batches=20] [--batch_size=64]

Each `--episodes=A:B` is one split (episodes A to B-1). The checkpoint's own pre-processor normalises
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

import argparse
import json
from pathlib import Path

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION
from torch.utils.data import default_collate
from tqdm import tqdm

from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.stats import t_interval


def episode_range(text: str) -> range:
    try:
        start, stop = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--episodes takes A:B (episodes A to B-1), got {text!r}") from None
    if not 0 <= start < stop:
        raise argparse.ArgumentTypeError(f"--episodes {text!r}: need 0 <= A < B")
    return range(start, stop)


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


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a ragdiff pretrained_model folder")
    parser.add_argument("--dataset_root", type=Path, required=True)
    parser.add_argument("--repo_id", default="local/heldout")
    parser.add_argument("--episodes", type=episode_range, action="append", required=True,
                        help="a split A:B (repeat the flag for more)")
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--batch_size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, help="a JSON file for the figures (overwritten)")
    args = parser.parse_args()
    if args.batches < 2 or args.batch_size < 1:
        parser.error("--batches must be at least 2 (for an interval) and --batch_size at least 1")

    policy = RagDiffPolicy.from_pretrained(args.checkpoint).eval()
    policy.config.sampler = "dp"  # action_mse is the base's, unguided
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(args.checkpoint))
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.dataset_root)
    for split in args.episodes:
        if split.stop > meta.total_episodes:
            parser.error(f"--episodes {split.start}:{split.stop}: the dataset has {meta.total_episodes} episodes")
    delta_timestamps = resolve_delta_timestamps(policy.config, meta)
    report = {"checkpoint": str(args.checkpoint), "dataset_root": str(args.dataset_root), "splits": {}}
    for split in args.episodes:
        dataset = LeRobotDataset(args.repo_id, root=args.dataset_root, episodes=list(split),
                                 delta_timestamps=delta_timestamps)
        terms = split_losses(policy, preprocessor, postprocessor, dataset, args.batches, args.batch_size, args.seed)
        name = f"{split.start}:{split.stop}"
        report["splits"][name] = {k: dict(zip(("mean", "ci95_half_width"), t_interval(v)[:2]),
                                          batches=v)  # per batch: pair two checkpoints batch by batch
                                  for k, v in terms.items()}
        print(f"episodes {name}: " + "  ".join(f"{k} {s['mean']:.4f} ± {s['ci95_half_width']:.4f}"
                                               for k, s in report["splits"][name].items()))
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
