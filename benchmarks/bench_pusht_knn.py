"""A nearest-neighbour reference for constrained PushT: replay the next actions of the demonstration
frame nearest to the current observation, on the validation seeds the base policies are tuned on.

It reads exactly what DP reads (agent position and T keypoints, min-max normalised with the dataset's
stats, the last observation only) and learns nothing, so it shows what the demonstrations support
without training: a DP base that scores below it is limited by its learning (steps, model), not by
its data.

    .venv/bin/python benchmarks/bench_pusht_knn.py --dataset.root=outputs/bench_full/pusht_constrained/dataset \
        [--episodes=20] [--n_action_steps=8]

Prints one line: mean max coverage (PushT's score) and success (coverage > 0.95), each with its 95 %
interval (t, Wilson), and the violation rates.
"""

import os
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from lerobot_ragdiff.bench import tasks  # noqa: E402
from lerobot_ragdiff.env_factory import make_env  # noqa: E402
from lerobot_ragdiff.normalization import PolicyStatistics  # noqa: E402
from lerobot_ragdiff.scripts import cli  # noqa: E402
from lerobot_ragdiff.stats import t_interval, wilson_interval  # noqa: E402

VALIDATION_SEED = 5000  # benchmarks/bench_validation.py's seeds, never the benchmark's own
KEYS = ("observation.state", "observation.environment_state")


class NearestFrame:
    """The demonstrations' frames as points (normalised state, environment state) and their actions."""

    def __init__(self, root: Path):
        ds = LeRobotDataset("local/bench_pusht_constrained", root=root)
        table = ds.hf_dataset.with_format("numpy")
        # The policy's own map (LeRobot's MIN_MAX normaliser), so the points are the base's inputs.
        features = {key: PolicyFeature(type_, tuple(ds.meta.features[key]["shape"]))
                    for key, type_ in zip(KEYS, (FeatureType.STATE, FeatureType.ENV), strict=True)}
        self.stats = PolicyStatistics(features, {FeatureType.STATE: NormalizationMode.MIN_MAX,
                                                 FeatureType.ENV: NormalizationMode.MIN_MAX}, ds.meta.stats)
        self.points = np.concatenate([self._norm(k, np.stack(table[k])) for k in KEYS], axis=1)
        self.actions = np.stack(table["action"])
        self.episode = np.asarray(table["episode_index"])

    def _norm(self, key: str, x: np.ndarray) -> np.ndarray:
        return self.stats.normalize(torch.as_tensor(x, dtype=torch.float32), key).numpy()

    def chunk(self, obs: dict, n: int) -> np.ndarray:
        x = np.concatenate([self._norm(KEYS[0], obs["agent_pos"]), self._norm(KEYS[1], obs["environment_state"])])
        i = j = int(np.argmin(((self.points - x) ** 2).sum(axis=1)))
        out = []
        for _ in range(n):  # the frame's next n actions, holding its episode's last one
            out.append(self.actions[j])
            if j + 1 < len(self.actions) and self.episode[j + 1] == self.episode[i]:
                j += 1
        return np.stack(out)


PROG = "bench_pusht_knn.py"


@dataclass
class BenchPushTKnnConfig:
    # `--dataset.root`: a recorded pusht_constrained dataset.
    dataset: cli.DatasetRootConfig = field(default_factory=cli.DatasetRootConfig)
    episodes: int = 20
    # Actions replayed per lookup.
    n_action_steps: int = 8

    def __post_init__(self):
        if self.dataset.root is None:
            raise ValueError("`--dataset.root` is required.")
        if self.episodes <= 0 or self.n_action_steps <= 0:
            raise ValueError("`--episodes` and `--n_action_steps` must be positive")


def main(argv: list[str] | None = None) -> None:
    args = cli.parse(BenchPushTKnnConfig, cli.argv(argv), PROG)
    dataset_root = Path(args.dataset.root)
    if not (dataset_root / "meta" / "info.json").exists():
        raise cli.CLIError(PROG, f"No LeRobotDataset at {dataset_root} (no meta/info.json)")
    reference = NearestFrame(dataset_root)
    env = make_env(tasks.make_env_config(tasks.PUSHT))
    rows = []
    for seed in tqdm(range(VALIDATION_SEED, VALIDATION_SEED + args.episodes), desc="kNN episodes"):
        obs, info = env.reset(seed=seed)
        best, done = 0.0, False
        while not done:
            for action in reference.chunk(obs, args.n_action_steps):
                obs, _, terminated, truncated, info = env.step(action)
                best = max(best, float(info["coverage"]))
                done = terminated or truncated
                if done:
                    break
        rows.append((best, bool(info["is_success"]), info["force_violation_rate"], info["afford_violation_rate"]))
    cov, ok, force, afford = (np.asarray(c, dtype=float) for c in zip(*rows, strict=True))
    _, cov_half, _ = t_interval(cov)
    ok_low, ok_high = wilson_interval(int(ok.sum()), len(ok))
    print(f"kNN reference, {len(reference.points)} frames, {args.n_action_steps} actions per lookup, "
          f"{args.episodes} episodes (seeds {VALIDATION_SEED}-{VALIDATION_SEED + args.episodes - 1}): "
          f"mean max coverage {cov.mean():.2f} ± {cov_half:.2f}, success {ok.mean():.2f} "
          f"[{ok_low:.2f}, {ok_high:.2f}] (95 % intervals), "
          f"force {force.mean():.2f}, afford {afford.mean():.2f}")


if __name__ == "__main__":
    main()
