"""``lerobot-ragdiff-fit-force``: fit a trained checkpoint's contact force model g_phi further on its
dataset's frames, or add a step force model h_phi fitted on the policy's own rollouts, and write the
result as a new pretrained_model folder (the checkpoint is kept).

    lerobot-ragdiff-fit-force --policy.path=CKPT --dataset.root=D --output_dir=OUT
        [--steps=20000] [--lr=1e-3] [--batch_size=64] [--seed=0]
    lerobot-ragdiff-fit-force --policy.path=CKPT --rollouts=80 --env.task=BedBathing-v0 --output_dir=OUT
        [--rollout_noise=0.004] [--rollout_seed=8000] [--rollout_force_cap=demos] [--steps=20000]
        [--step_force_motion=true] [--step_force_frame_dims=0,1,...,15] ...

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
the two heads.
"""

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-ragdiff-fit-force", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", type=Path, required=True)
    parser.add_argument("--dataset.root", dest="root", type=Path, default=None)
    parser.add_argument("--rollouts", type=int, default=0, help="fit h_phi on this many rollouts instead")
    parser.add_argument("--env.task", dest="env_task", default=None, help="the benchmark task to roll out in")
    parser.add_argument("--rollout_noise", type=float, default=0.004,
                        help="std of the jitter on the executed positions, in action units (e.g. metres)")
    parser.add_argument("--rollout_seed", type=int, default=8000, help="first env seed of the rollouts")
    parser.add_argument("--rollout_force_cap", default=None,
                        help="fit h_phi on the rollouts' forces capped at this value, or at the highest force "
                             "of the checkpoint's dataset statistics with 'demos' (default: not capped)")
    parser.add_argument("--step_force_motion", type=_boolean, default=False,
                        help="h_phi also reads the tool's displacement over the last control step")
    parser.add_argument("--step_force_frame_dims", type=_indices, default=None,
                        help="environment-state indices of a pushed object's keypoints (x, y pairs): h_phi also "
                             "reads the tool's positions in that object's frame")
    parser.add_argument("--output_dir", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch_size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    return parser


def _boolean(text: str) -> bool:
    if text.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() == "true"


def _indices(text: str) -> tuple[int, ...]:
    """'0,1,2' or '[0, 1, 2]' -> (0, 1, 2)."""
    try:
        return tuple(int(part) for part in text.strip().strip("[]").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    import lerobot_policy_ragdiff  # noqa: F401  (registers the policy type)
    from lerobot_ragdiff.force_fit import check_output_dir, fit_force_head, load_columns, save_fitted
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    try:
        if not (args.policy_path / "config.json").is_file():
            raise ValueError(f"{args.policy_path} is not a pretrained_model folder (no config.json).")
        if args.rollouts < 0:
            raise ValueError(f"`--rollouts` must be >= 0. Got {args.rollouts}.")
        if args.rollouts and args.root is not None:
            raise ValueError("Give either `--dataset.root` (fit g_phi) or `--rollouts` (fit h_phi), not both.")
        if args.rollouts and args.env_task is None:
            raise ValueError("`--rollouts` needs `--env.task`, the task to roll the policy out in.")
        if args.rollout_force_cap is not None and not args.rollouts:
            raise ValueError("`--rollout_force_cap` caps the forces of `--rollouts`: give both or neither.")
        if (args.step_force_motion or args.step_force_frame_dims is not None) and not args.rollouts:
            raise ValueError("`--step_force_motion` and `--step_force_frame_dims` shape h_phi, which `--rollouts` fits.")
        if not args.rollouts:
            if args.root is None:
                raise ValueError("Give `--dataset.root` (fit g_phi on its frames) or `--rollouts` (fit h_phi).")
            if not (args.root / "meta" / "info.json").is_file():
                raise ValueError(f"{args.root} is not a LeRobotDataset (no meta/info.json).")
        check_output_dir(args.policy_path, args.output_dir)  # before minutes of fitting, not after
        policy = RagDiffPolicy.from_pretrained(args.policy_path).eval()
        if args.rollouts:
            fit, head, of = _fit_on_rollouts(policy, args), "h_phi", f" of {args.rollouts} rollouts"
            if args.rollout_force_cap is not None:
                of += f" ({fit['capped']:.1%} of them capped at {fit['force_cap']:.6g})"
        else:
            fit = fit_force_head(policy, load_columns(args.root), args.steps, args.lr, args.batch_size, args.seed)
            head, of = "g_phi", ""
        out = save_fitted(policy, args.policy_path, args.output_dir)
    except ValueError as err:
        sys.exit(f"lerobot-ragdiff-fit-force: error: {err}")
    units = f"force / {fit['scale']:.6g}" if "scale" in fit else "normalised force"
    print(f"{head} fitted for {args.steps} steps on {fit['frames']} frames{of}: mean squared error ({units}) "
          f"{fit['mse_before']:.4f} -> {fit['mse_after']:.4f}; wrote {out}")


def _fit_on_rollouts(policy, args) -> dict:
    from lerobot_ragdiff.bench.tasks import eval_sampling, make_env_config, parse_tasks
    from lerobot_ragdiff.env_factory import make_env
    from lerobot_ragdiff.evaluation import PolicyRunner
    from lerobot_ragdiff.force_fit import collect_step_pairs, fit_step_force_head, set_step_force_inputs

    # Checked before minutes of rollouts, not after.
    force_cap = _force_cap(policy, args.rollout_force_cap)
    set_step_force_inputs(policy, args.step_force_motion, args.step_force_frame_dims)
    tasks = parse_tasks(args.env_task)  # the bench's names: BedBathing or BedBathing-v0
    if len(tasks) != 1:
        raise ValueError(f"`--env.task` names one task to roll out in. Got {args.env_task!r}.")
    task = tasks[0]
    env_cfg = make_env_config(task)
    # The base's own actions (`dp`), sampled and executed as the benchmark's cells sample and execute
    # them (EVAL_SAMPLING): what the guard will project. A copy of the checkpoint acts, so the fitted one
    # keeps its own config.
    runner = PolicyRunner.from_pretrained(args.policy_path, env_cfg, sampler="dp", **eval_sampling(task))
    env = make_env(env_cfg)
    try:
        pairs = collect_step_pairs(runner, env, range(args.rollout_seed, args.rollout_seed + args.rollouts),
                                   args.rollout_noise, seed=args.seed)
    finally:
        env.close()
    fit = fit_step_force_head(policy, pairs, args.steps, args.lr, args.batch_size, args.seed, force_cap=force_cap,
                              motion=args.step_force_motion, frame_dims=args.step_force_frame_dims)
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
