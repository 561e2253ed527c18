"""Guidance-scale tuning on validation episodes: success / force- / afford-violation rates of sampler
modes of one benchmark checkpoint, on env seeds 5000+ (the benchmark's own episodes use 1000-3011,
so tuning here never sees them). This is how the guidance settings of each task's recipe
(lerobot_ragdiff/bench/recipes.toml) are chosen.

    .venv/bin/python benchmarks/bench_validation.py --task=ShelfCleaning-v0 \
        --run=outputs/bench_full --modes=dp,ragdiff --episodes=12 \
        --overrides='{"guidance.attn_scale": 0.3, "guidance.value_scale": 0.1}'

`--first_seed` starts another block of validation episodes (refused where it would reach the
benchmark's seeds). `--protocol=language` (DrinkFetching) runs the language protocol on the same seeds
instead of Q1.
`--protocol=q2` runs Q2's three trials for `--episodes` users on seeds 6000+ (the benchmark's Q2 users
are 2000+) and prints the force-violation rate after the change in trial 1 and in trials 2-3.
A block is refused, too, where it would replay scenes the checkpoint was trained on: the env seeds of
the episodes of its training dataset (its `train_config.json`), from the dataset's episode log. A
DAgger base's rollouts ran on seeds 6000+ (`tasks.DAGGER_SEED`), so give its Q2 another `--first_seed`.
`--overrides` are policy config overrides applied on top of the task's recipe (its evaluation sampling
and guidance; pass `--defaults=true` to start from the checkpoint's own guidance instead). Prints one line
per mode; `--output=FILE.json` also writes each episode's scalar figures per mode (for paired
comparisons: every mode samples an episode from the same noise).
"""

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from lerobot_ragdiff.bench import protocols, tasks  # noqa: E402
from lerobot_ragdiff.bench.pipeline import TaskPipeline  # noqa: E402
from lerobot_ragdiff.recording import EPISODE_LOG, load_episode_log  # noqa: E402
from lerobot_ragdiff.scripts import cli  # noqa: E402

VALIDATION_SEED = 5000
Q2_VALIDATION_SEED = 6000
# The benchmark draws Q1 episodes from 1000, Q2 users from 2000 and language episodes from 3000.
BENCHMARK_SEEDS = range(protocols.Q1_SEED, protocols.LANGUAGE_SEED + 1000)


def trained_seeds(checkpoint: Path) -> tuple[set[int], Path] | None:
    """The env seeds of the episodes `checkpoint` was trained on, and its dataset; None where its
    `train_config.json` or the dataset's episode log cannot be found (a dataset merged by hand)."""
    config = checkpoint / "train_config.json"
    if not config.exists():
        return None
    root = json.loads(config.read_text()).get("dataset", {}).get("root")
    if root is None or not (Path(root) / EPISODE_LOG).exists():  # a relative root is the training's cwd's
        return None
    return {record["seed"] for record in load_episode_log(root)}, Path(root)


PROG = "bench_validation.py"


@dataclasses.dataclass
class ValidationConfig:
    # The benchmark task (BedBathing or BedBathing-v0, pusht_constrained, ...).
    task: str | None = None
    # A benchmark output dir holding the task's checkpoint and PrefMem.
    run: str = "outputs/bench_full"
    # `--policy.path`: a pretrained_model dir to evaluate instead of the run's last checkpoint (e.g. an
    # intermediate one, checkpoints/002000/pretrained_model).
    policy: cli.PolicyPathConfig = dataclasses.field(default_factory=cli.PolicyPathConfig)
    # Comma-separated sampler modes.
    modes: str = "dp,ragdiff"
    # Episodes (Q2: users, three trials each).
    episodes: int = 12
    # First env seed (default 5000, Q2 6000): a fresh block of validation
    # episodes; it must stay clear of the benchmark's seeds (1000-3999).
    first_seed: int | None = None
    # q1, q2 or language.
    protocol: str = "q1"
    # Policy config overrides, a JSON object: `--overrides='{"guidance.attn_scale": 0.3}'`.
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    # Ignore the guidance of the task's recipe.
    defaults: bool = False
    # A JSON file for each episode's scalar figures, per mode (overwritten).
    output: str | None = None

    def __post_init__(self):
        if self.task is None:
            raise ValueError("`--task` is required.")
        if self.protocol not in ("q1", "q2", "language"):
            raise ValueError(f"`--protocol` must be one of q1, q2, language. Got {self.protocol!r}.")


def main(argv: list[str] | None = None) -> None:
    args = cli.parse(ValidationConfig, cli.argv(argv), PROG)
    # As in lerobot-ragdiff-bench: batch-1 inference gains nothing from a second thread, and OpenMP
    # threads stall when a training or a bench shares the cores.
    torch.set_num_threads(1)

    task = tasks.parse_tasks(args.task)[0]
    modes = tasks.parse_modes(args.modes)
    overrides = args.overrides
    first = args.first_seed if args.first_seed is not None else (
        Q2_VALIDATION_SEED if args.protocol == "q2" else VALIDATION_SEED)
    if first < BENCHMARK_SEEDS.stop and first + args.episodes > BENCHMARK_SEEDS.start:
        raise SystemExit(f"--first_seed={first} with {args.episodes} episodes overlaps the benchmark's seeds "
                         f"{BENCHMARK_SEEDS.start}-{BENCHMARK_SEEDS.stop - 1}; tuning must not see them")
    pipeline = TaskPipeline(task, tasks.BUDGETS["full"], Path(args.run))
    checkpoint = Path(args.policy.path) if args.policy.path else pipeline.checkpoint  # a given one is evaluated as it is
    if not (checkpoint / "config.json").exists():
        raise SystemExit(f"No checkpoint for {task} at {checkpoint} (no config.json there)")
    trained = trained_seeds(checkpoint)
    if trained is None:
        print(f"(no episode log for {checkpoint}'s training dataset: cannot check that these episodes "
              f"are not scenes it was trained on)", flush=True)
    elif replayed := sorted(trained[0] & set(range(first, first + args.episodes))):
        raise SystemExit(f"--first_seed={first} with {args.episodes} episodes replays {len(replayed)} scenes "
                         f"{checkpoint} was trained on (env seeds {replayed[0]}-{replayed[-1]} of "
                         f"{trained[1]}); give another --first_seed")
    if args.defaults:  # the checkpoint's own values of the guidance settings the task's recipe sets
        saved = json.loads((checkpoint / "config.json").read_text())["guidance"]
        overrides = {f"guidance.{name}": saved.get(name) for name in tasks.GUIDANCE_SCALES.get(task, {})} | overrides
    if args.protocol == "language" and task != tasks.LANGUAGE_TASK:
        raise SystemExit(f"--protocol=language is {tasks.LANGUAGE_TASK}'s only, not {task}'s")
    # The full budget's protocol (each task's own episode length), on the validation seeds.
    if args.protocol == "q2" and "q2" not in protocols.protocols_for(task):
        raise SystemExit(f"{task} has no Q2 (its users have no force limit)")
    budget = dataclasses.replace(tasks.BUDGETS["full"], q1_episodes=args.episodes, task_q1_episodes=(),
                                 q2_users=args.episodes, language_episodes=args.episodes)
    seeds = range(first, first + args.episodes)
    run = protocols.RUNNERS[args.protocol]
    applied = tasks.eval_overrides(task, checkpoint) | overrides  # what every mode runs with
    written: dict[str, dict] = {}
    unit = "users" if args.protocol == "q2" else "episodes"
    for mode in modes:
        start = time.time()
        with tqdm(total=protocols.cell_size(task, args.protocol, budget), desc=f"{task} {args.protocol} {mode}",
                  unit="ep", mininterval=10.0) as bar:
            episodes = run(task, mode, checkpoint, pipeline.memory_root, budget, progress=bar, first_seed=first,
                           **overrides)
        if args.protocol == "q2":
            after = {k: float(np.mean([e["violation_after_change"] for e in episodes if e["trial"] in trials]))
                     for k, trials in (("said", (1,)), ("unsaid", (2, 3)))}
            figures = (f"force violation after the change: trial 1 {after['said']:.2f}  trials 2-3 "
                       f"{after['unsaid']:.2f}  success {np.mean([e['success'] for e in episodes]):.2f}")
        else:
            mean = {k: float(np.mean([e[k] for e in episodes]))
                    for k in ("success", "force_violation_rate", "afford_violation_rate", "max_progress")}
            figures = (f"success {mean['success']:.3f}  force {mean['force_violation_rate']:.2f}  "
                       f"afford {mean['afford_violation_rate']:.2f}  max progress {mean['max_progress']:.2f}")
        print(f"{task} {args.protocol} {mode} {checkpoint} {json.dumps(applied)}: "
              f"{figures}  ({args.episodes} {unit}, seeds {seeds.start}-{seeds.stop - 1}, {time.time() - start:.0f} s)",
              flush=True)
        if args.output is not None:  # scalars only: the trajectories would make it megabytes
            written[mode] = {"overrides": applied,
                             "episodes": [{k: v for k, v in e.items() if not isinstance(v, (list, dict))}
                                          for e in episodes]}
            Path(args.output).write_text(json.dumps({"task": task, "protocol": args.protocol, "modes": written}, indent=1))


if __name__ == "__main__":
    main()
