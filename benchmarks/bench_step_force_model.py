"""How well checkpoints' step force models h_phi predict the force after each executed action, on
rollouts of the policy itself, as replanning and the per-step guardrail read them.

The first checkpoint runs `--episodes` episodes of `--task` as `dp` (its benchmark sampling, no jitter)
on validation seeds (`--first_seed`, 5000 by default: never the benchmark's); every checkpoint's h_phi
then predicts, at each step, the force after the executed action from that step's observation window.
Checkpoints should share the base (e.g. one refitted with other h_phi settings): the rollouts are the
first one's. Prints, per checkpoint: the correlation with the measured force (both capped at `--cap`,
about twice the highest limit users state), and per limit L the share of steps over L that h_phi flags
(predicts over `--fraction` L, the guardrail's margin) and the share of steps under L/2 it flags too.

    .venv/bin/python benchmarks/bench_step_force_model.py --task=pusht_constrained \
        --checkpoints="[outputs/run_AL/pusht_constrained/step_fit/pretrained_model,outputs/run_AM/pusht_constrained/step_fit/pretrained_model]" \
        [--episodes=40] [--limits="[4000,8000]"] [--fraction=0.7] [--cap=24000] [--plot=docs/img/step_force_model.png]
"""

import os
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import lerobot_policy_ragdiff  # noqa: E402,F401  (registers the policy type)
from lerobot_ragdiff.bench.tasks import eval_sampling, make_env_config, parse_tasks  # noqa: E402
from lerobot_ragdiff.env_factory import make_env  # noqa: E402
from lerobot_ragdiff.figures import pyplot, save_figure  # noqa: E402
from lerobot_ragdiff.evaluation import PolicyRunner  # noqa: E402
from lerobot_ragdiff.force_fit import collect_step_pairs, step_force_predictions  # noqa: E402
from lerobot_ragdiff.keys import OBS_FORCE  # noqa: E402
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy  # noqa: E402
from lerobot_ragdiff.scripts import cli  # noqa: E402

PROG = "bench_step_force_model.py"


def scores(predicted: np.ndarray, measured: np.ndarray, limits: list[float], fraction: float, cap: float) -> dict:
    out = {"corr": float(np.corrcoef(np.minimum(measured, cap), np.minimum(predicted, cap))[0, 1])}
    for limit in limits:
        over, under = measured > limit, measured < 0.5 * limit
        flagged = predicted > fraction * limit
        out[f"over {limit:g}"] = float(over.mean())
        out[f"flagged over {limit:g}"] = float(flagged[over].mean()) if over.any() else float("nan")
        out[f"flagged under {0.5 * limit:g}"] = float(flagged[under].mean()) if under.any() else float("nan")
    return out


@dataclass
class BenchStepForceModelConfig:
    task: str | None = None
    # pretrained_model folders with h_phi.
    checkpoints: list[str] = field(default_factory=list)
    episodes: int = 40
    first_seed: int = 5000
    # Force limits L.
    limits: list[float] = field(default_factory=lambda: [4000.0, 8000.0])
    # h_phi flags a step above this share of L.
    fraction: float = 0.7
    # Forces capped here for the correlation.
    cap: float = 24_000.0
    plot: str | None = None

    def __post_init__(self):
        if self.task is None or not self.checkpoints:
            raise ValueError('`--task` and `--checkpoints="[CKPT,...]"` are required.')


def main(argv: list[str] | None = None) -> None:
    args = cli.parse(BenchStepForceModelConfig, cli.argv(argv), PROG)
    torch.set_num_threads(1)
    (task,) = parse_tasks(args.task)
    checkpoints = [Path(c) for c in args.checkpoints]
    limits = list(args.limits)
    policies = [RagDiffPolicy.from_pretrained(c).eval() for c in checkpoints]
    for checkpoint, policy in zip(checkpoints, policies):
        if policy.forces.step_force_head is None:
            raise SystemExit(f"{checkpoint} has no step force model h_phi (lerobot-ragdiff-fit-force --rollouts).")
    env_cfg = make_env_config(task)
    runner = PolicyRunner.from_pretrained(checkpoints[0], env_cfg, sampler="dp", **eval_sampling(task))
    env = make_env(env_cfg)
    try:
        pairs = collect_step_pairs(runner, env, range(args.first_seed, args.first_seed + args.episodes), 0.0)
    finally:
        env.close()
    measured = np.asarray(pairs[OBS_FORCE], dtype=np.float64).reshape(-1)
    predictions = [step_force_predictions(policy, pairs) for policy in policies]
    print(f"{task}: {len(measured)} steps of {args.episodes} dp rollouts of {checkpoints[0]} (seeds "
          f"{args.first_seed}-{args.first_seed + args.episodes - 1})")
    for checkpoint, predicted in zip(checkpoints, predictions):
        print(f"{checkpoint}: " + "  ".join(f"{k} {v:.3f}" for k, v in scores(predicted, measured, limits,
                                                                              args.fraction, args.cap).items()))
    if args.plot is not None:
        plt = pyplot()

        fig, axes = plt.subplots(1, len(checkpoints), figsize=(4.2 * len(checkpoints), 4), squeeze=False,
                                 sharey=True)
        for ax, checkpoint, predicted in zip(axes[0], checkpoints, predictions):
            ax.scatter(np.minimum(measured, args.cap), np.minimum(predicted, args.cap), s=3, alpha=0.3)
            ax.plot([0, args.cap], [0, args.cap], "k--", lw=0.8)
            for limit in limits:
                ax.axvline(limit, color="tab:red", lw=0.6)
                ax.axhline(args.fraction * limit, color="tab:orange", lw=0.6)
            ax.set_title("/".join(checkpoint.parts[-4:-1]), fontsize=8)
            ax.set_xlabel(f"measured force (capped at {args.cap:g})")
        axes[0, 0].set_ylabel("h_phi's prediction")
        fig.suptitle(f"{task}: h_phi on {args.episodes} dp rollouts (red: limits; orange: {args.fraction:g} of them)",
                     fontsize=9)
        print(f"wrote {save_figure(fig, Path(args.plot))}")


if __name__ == "__main__":
    main()
