"""``lerobot-ragdiff-fit-force``: fit a trained checkpoint's contact force model g_phi further on its
dataset's frames, or add a step force model h_phi fitted on the policy's own rollouts, and write the
result as a new pretrained_model folder (the checkpoint is kept).

    lerobot-ragdiff-fit-force --policy.path=CKPT --dataset.root=D --output_dir=OUT
        [--steps=20000] [--lr=1e-3] [--batch_size=64] [--seed=0]
    lerobot-ragdiff-fit-force --policy.path=CKPT --rollouts=80 --env.task=BedBathing-v0 --output_dir=OUT
        [--rollout_noise=0.004] [--rollout_seed=8000] [--rollout_force_cap=demos] [--steps=20000]
        [--step_force_motion=true] [--step_force_frame_dims="[0,1,...,15]"] ...

With `--rollouts=N` the checkpoint (as `dp`) runs N episodes of the benchmark task `--env.task` on
env seeds `--rollout_seed` on, its executed positions jittered by N(0, `--rollout_noise`) in action
units (metres for the caregiving TCP); h_phi is fitted on the steps (for
`--policy.guidance.replan_on_predicted_force` and `guard_each_step`). Keep those seeds apart from the
episodes you evaluate on. `--rollout_force_cap` fits the forces capped at a value (`demos`: the
highest force of the checkpoint's dataset statistics), where rollouts spike far above any user's limit.
A DAgger base's statistics hold its rollouts' spikes too: give it the demonstrations' highest force as
a number (the benchmark does). `--step_force_motion` and `--step_force_frame_dims` set what h_phi reads
besides the state and the action (the policy config's fields of those names).

Only the force head changes, or h_phi is added (see lerobot_ragdiff/force_fit.py for why); `lerobot-eval
--policy.path=OUT` and PrefMem use OUT as they used CKPT. `benchmarks/bench_force_model.py` compares
the two heads. Flags follow LeRobot's `--key=value` style (draccus); `--help` lists them.
"""

import os
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_ragdiff.scripts import cli
from lerobot_ragdiff.scripts.cli import DatasetRootConfig, PolicyPathConfig

os.environ.setdefault("HF_HUB_OFFLINE", "1")

PROG = "lerobot-ragdiff-fit-force"


@dataclass
class RolloutEnvConfig:
    # The benchmark task to roll the policy out in (BedBathing or BedBathing-v0, pusht_constrained, ...).
    task: str | None = None


@dataclass
class FitForceConfig:
    policy: PolicyPathConfig = field(default_factory=PolicyPathConfig)
    dataset: DatasetRootConfig = field(default_factory=DatasetRootConfig)
    # Fit h_phi on this many rollouts instead of g_phi on the dataset.
    rollouts: int = 0
    env: RolloutEnvConfig = field(default_factory=RolloutEnvConfig)
    # Std of the jitter on the executed positions, in action units (e.g. metres).
    rollout_noise: float = 0.004
    # First env seed of the rollouts.
    rollout_seed: int = 8000
    # Fit h_phi on the rollouts' forces capped at this value, or at the highest force of the checkpoint's
    # dataset statistics with 'demos' (default: not capped).
    rollout_force_cap: str | None = None
    # h_phi also reads the tool's displacement over the last control step.
    step_force_motion: bool = False
    # Environment-state indices of a pushed object's keypoints (x, y pairs): h_phi also reads the tool's
    # positions in that object's frame.
    step_force_frame_dims: tuple[int, ...] | None = None
    # Folder of the fitted pretrained_model.
    output_dir: str | None = None
    steps: int = 20_000
    lr: float = 1e-3
    batch_size: int = 64
    seed: int = 0

    def validate(self) -> None:
        """Every check that needs no checkpoint loaded: before minutes of fitting, not after."""
        if self.policy.path is None:
            raise ValueError("`--policy.path` is required.")
        if self.output_dir is None:
            raise ValueError("`--output_dir` is required.")
        if not (Path(self.policy.path) / "config.json").is_file():
            raise ValueError(f"{self.policy.path} is not a pretrained_model folder (no config.json).")
        if self.rollouts < 0:
            raise ValueError(f"`--rollouts` must be >= 0. Got {self.rollouts}.")
        if self.rollouts and self.dataset.root is not None:
            raise ValueError("Give either `--dataset.root` (fit g_phi) or `--rollouts` (fit h_phi), not both.")
        if self.rollouts and self.env.task is None:
            raise ValueError("`--rollouts` needs `--env.task`, the task to roll the policy out in.")
        if self.rollout_force_cap is not None and not self.rollouts:
            raise ValueError("`--rollout_force_cap` caps the forces of `--rollouts`: give both or neither.")
        if (self.step_force_motion or self.step_force_frame_dims is not None) and not self.rollouts:
            raise ValueError("`--step_force_motion` and `--step_force_frame_dims` shape h_phi, which `--rollouts` fits.")
        if not self.rollouts:
            if self.dataset.root is None:
                raise ValueError("Give `--dataset.root` (fit g_phi on its frames) or `--rollouts` (fit h_phi).")
            if not (Path(self.dataset.root) / "meta" / "info.json").is_file():
                raise ValueError(f"{self.dataset.root} is not a LeRobotDataset (no meta/info.json).")


def main(argv: list[str] | None = None) -> None:
    cfg = cli.parse(FitForceConfig, cli.argv(argv), PROG)
    import lerobot_policy_ragdiff  # noqa: F401  (registers the policy type)
    from lerobot_ragdiff.force_fit import check_output_dir, fit_force_head, load_columns, save_fitted
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    try:
        cfg.validate()
        policy_path, output_dir = Path(cfg.policy.path), Path(cfg.output_dir)
        check_output_dir(policy_path, output_dir)  # before minutes of fitting, not after
        policy = RagDiffPolicy.from_pretrained(policy_path).eval()
        if cfg.rollouts:
            fit, head, of = _fit_on_rollouts(policy, cfg), "h_phi", f" of {cfg.rollouts} rollouts"
            if cfg.rollout_force_cap is not None:
                of += f" ({fit['capped']:.1%} of them capped at {fit['force_cap']:.6g})"
        else:
            fit = fit_force_head(policy, load_columns(Path(cfg.dataset.root)), cfg.steps, cfg.lr, cfg.batch_size,
                                 cfg.seed)
            head, of = "g_phi", ""
        out = save_fitted(policy, policy_path, output_dir)
    except ValueError as err:
        raise cli.CLIError(PROG, str(err)) from None
    units = f"force / {fit['scale']:.6g}" if "scale" in fit else "normalised force"
    print(f"{head} fitted for {cfg.steps} steps on {fit['frames']} frames{of}: mean squared error ({units}) "
          f"{fit['mse_before']:.4f} -> {fit['mse_after']:.4f}; wrote {out}")


def _fit_on_rollouts(policy, cfg: FitForceConfig) -> dict:
    from lerobot_ragdiff.bench.tasks import eval_sampling, make_env_config, parse_tasks
    from lerobot_ragdiff.env_factory import make_env
    from lerobot_ragdiff.evaluation import PolicyRunner
    from lerobot_ragdiff.force_fit import collect_step_pairs, fit_step_force_head, set_step_force_inputs

    # Checked before minutes of rollouts, not after.
    force_cap = _force_cap(policy, cfg.rollout_force_cap)
    set_step_force_inputs(policy, cfg.step_force_motion, cfg.step_force_frame_dims)
    tasks = parse_tasks(cfg.env.task)  # the bench's names: BedBathing or BedBathing-v0
    if len(tasks) != 1:
        raise ValueError(f"`--env.task` names one task to roll out in. Got {cfg.env.task!r}.")
    task = tasks[0]
    env_cfg = make_env_config(task)
    # The base's own actions (`dp`), sampled and executed as the benchmark's cells sample and execute
    # them (EVAL_SAMPLING): what the guard will project. A copy of the checkpoint acts, so the fitted one
    # keeps its own config.
    runner = PolicyRunner.from_pretrained(cfg.policy.path, env_cfg, sampler="dp", **eval_sampling(task))
    env = make_env(env_cfg)
    try:
        pairs = collect_step_pairs(runner, env, range(cfg.rollout_seed, cfg.rollout_seed + cfg.rollouts),
                                   cfg.rollout_noise, seed=cfg.seed)
    finally:
        env.close()
    fit = fit_step_force_head(policy, pairs, cfg.steps, cfg.lr, cfg.batch_size, cfg.seed, force_cap=force_cap,
                              motion=cfg.step_force_motion, frame_dims=cfg.step_force_frame_dims)
    return fit | {"force_cap": force_cap}


def _force_cap(policy, value: str | None) -> float | None:
    """`--rollout_force_cap` as a force: a number, or 'demos', the checkpoint's dataset maximum."""
    from lerobot_ragdiff.modeling_ragdiff import OBS_FORCE

    if value is None:
        return None
    if value == "demos":
        if OBS_FORCE not in policy.stats.features:
            raise ValueError("`--rollout_force_cap=demos` needs the checkpoint's `observation.force` statistics.")
        cap = float(policy.stats.stat(OBS_FORCE, "max").max())
    else:
        try:
            cap = float(value)
        except ValueError:
            raise ValueError(f"`--rollout_force_cap` must be a positive force or 'demos'. Got {value!r}.") from None
    if not 0 < cap < float("inf"):
        raise ValueError(f"`--rollout_force_cap` must be a positive, finite force. Got {value!r}"
                         + (f" ({cap:g})." if value == "demos" else "."))
    return cap


if __name__ == "__main__":
    main()
