"""``lerobot-ragdiff-fit-force``: fit a trained checkpoint's contact force model g_phi further on its
dataset's frames, and write the result as a new pretrained_model folder (the checkpoint is kept).

    lerobot-ragdiff-fit-force --policy.path=CKPT --dataset.root=D --output_dir=OUT
        [--steps=20000] [--lr=1e-3] [--batch_size=64] [--seed=0]

Only the force head changes (see lerobot_ragdiff/force_fit.py for why); `lerobot-eval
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
    parser.add_argument("--dataset.root", dest="root", type=Path, required=True)
    parser.add_argument("--output_dir", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch_size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    import lerobot_policy_ragdiff  # noqa: F401  (registers the policy type)
    from lerobot_ragdiff.force_fit import check_output_dir, fit_force_head, load_columns, save_fitted
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    try:
        if not (args.policy_path / "config.json").is_file():
            raise ValueError(f"{args.policy_path} is not a pretrained_model folder (no config.json).")
        if not (args.root / "meta" / "info.json").is_file():
            raise ValueError(f"{args.root} is not a LeRobotDataset (no meta/info.json).")
        check_output_dir(args.policy_path, args.output_dir)  # before minutes of fitting, not after
        policy = RagDiffPolicy.from_pretrained(args.policy_path).eval()
        fit = fit_force_head(policy, load_columns(args.root), args.steps, args.lr, args.batch_size, args.seed)
        out = save_fitted(policy, args.policy_path, args.output_dir)
    except ValueError as err:
        sys.exit(f"lerobot-ragdiff-fit-force: error: {err}")
    print(f"g_phi fitted for {args.steps} steps on {fit['frames']} frames: mean squared error (normalised "
          f"force) {fit['mse_before']:.4f} -> {fit['mse_after']:.4f}; wrote {out}")


if __name__ == "__main__":
    main()
