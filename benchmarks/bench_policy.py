"""Side-by-side: training throughput and per-chunk inference latency of `ragdiff` (transformer) against
LeRobot's `diffusion` (U-Net) at a comparable parameter count, on the same data, in one run.

    .venv/bin/python benchmarks/bench_policy.py [--obs_type=environment_state_agent_pos] [--train_steps=30]
        [--output=outputs/bench/policy.json]

Both policies go through their own LeRobot pre-processors (normalisation) and the same optimizer; the
U-Net's `down_dims` are picked so that its parameter count is closest to the transformer's.
"""

import json
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass
from datetime import date
from pathlib import Path

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot.configs.types import FeatureType

from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.scripts import cli
from lerobot_ragdiff.smoke_data import record_gym_pusht

PROG = "bench_policy.py"


@dataclass
class BenchPolicyConfig:
    # environment_state_agent_pos or pixels_agent_pos.
    obs_type: str = "environment_state_agent_pos"
    episodes: int = 10
    train_steps: int = 30
    batch_size: int = 64
    inference_steps: int = 100
    repeats: int = 10
    d_model: int = 256
    n_layers: int = 4
    # A JSON file for the figures (overwritten).
    output: str = "outputs/bench/policy.json"

    def __post_init__(self):
        if self.obs_type not in ("environment_state_agent_pos", "pixels_agent_pos"):
            raise ValueError(f"`--obs_type` must be environment_state_agent_pos or pixels_agent_pos. Got {self.obs_type!r}.")
from timing import median_ms

UNET_CANDIDATES = [(64, 128, 256), (96, 192, 384), (128, 256, 512), (160, 320, 640), (192, 384, 768),
                   (256, 512, 1024), (512, 1024, 2048)]


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


def make_configs(ds: LeRobotDataset, args) -> tuple[RagDiffConfig, DiffusionConfig]:
    features = dataset_to_policy_features(ds.meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    inputs = {k: f for k, f in features.items() if k not in outputs}
    common = dict(device="cpu", input_features=inputs, output_features=outputs, horizon=16, n_action_steps=8,
                  n_obs_steps=2, pretrained_backbone_weights=None, num_inference_steps=args.inference_steps,
                  use_group_norm=True, crop_shape=None)
    ragdiff = RagDiffConfig(**common, d_model=args.d_model, n_layers=args.n_layers, n_heads=4,
                            dim_feedforward=4 * args.d_model)
    target = n_params(RagDiffPolicy(ragdiff))
    best = min(UNET_CANDIDATES, key=lambda dims: abs(
        n_params(DiffusionPolicy(DiffusionConfig(**common, down_dims=dims))) - target))
    return ragdiff, DiffusionConfig(**common, down_dims=best)


def bench_training(policy, preprocessor, loader, steps: int) -> float:
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    policy.train()
    times, it = [], iter(loader)
    for step in range(steps + 3):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        batch = preprocessor(batch)
        start = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        if step >= 3:  # warm-up
            times.append(time.perf_counter() - start)
    return loader.batch_size / statistics.median(times)


@torch.no_grad()
def bench_inference(policy, preprocessor, ds, repeats: int) -> float:
    policy.eval()
    item = ds[len(ds) // 2]
    batch = {k: v.unsqueeze(0) for k, v in item.items() if isinstance(v, torch.Tensor) and k.startswith("observation")}
    batch = preprocessor(batch)
    policy.reset()
    return median_ms(lambda: policy.predict_action_chunk(batch), repeats)


def main(argv: list[str] | None = None):
    args = cli.parse(BenchPolicyConfig, cli.argv(argv), PROG, cli.RENAMED_FLAGS | {"--out": "--output"})
    output = Path(args.output)
    torch.manual_seed(0)

    with tempfile.TemporaryDirectory() as tmp:
        root = record_gym_pusht(Path(tmp) / "pusht", "local/bench_pusht", n_episodes=args.episodes, n_steps=60,
                                obs_type=args.obs_type)
        meta_ds = LeRobotDataset("local/bench_pusht", root=root)
        ragdiff_cfg, diffusion_cfg = make_configs(meta_ds, args)
        results = {}
        for name, cfg, cls in (("ragdiff", ragdiff_cfg, RagDiffPolicy), ("diffusion", diffusion_cfg, DiffusionPolicy)):
            ds = LeRobotDataset("local/bench_pusht", root=root,
                                delta_timestamps=resolve_delta_timestamps(cfg, meta_ds.meta))
            loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, drop_last=True)
            policy = cls(cfg)
            pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
            results[name] = {
                "params": n_params(policy),
                "train_samples_per_s": bench_training(policy, pre, loader, args.train_steps),
                "chunk_latency_ms": bench_inference(policy, pre, ds, args.repeats),
                "arch": (f"d_model={cfg.d_model}, n_layers={cfg.n_layers}" if name == "ragdiff"
                         else f"down_dims={cfg.down_dims}"),
            }
    report = {"date": date.today().isoformat(), "machine": f"{platform.processor() or platform.machine()}, "
              f"{torch.get_num_threads()} torch threads", "args": {k: str(v) for k, v in vars(args).items()},
              "results": results}
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2))
    r, d = results["ragdiff"], results["diffusion"]
    print(f"| policy | architecture | params | train samples/s (batch {args.batch_size}) | "
          f"chunk latency ms ({args.inference_steps} steps, batch 1) |")
    print("|---|---|---|---|---|")
    for name, x in results.items():
        print(f"| {name} | {x['arch']} | {x['params'] / 1e6:.2f} M | {x['train_samples_per_s']:.0f} | "
              f"{x['chunk_latency_ms']:.1f} |")
    print(f"ratio ragdiff/diffusion: training throughput {r['train_samples_per_s'] / d['train_samples_per_s']:.2f}x, "
          f"latency {r['chunk_latency_ms'] / d['chunk_latency_ms']:.2f}x")


if __name__ == "__main__":
    main()
