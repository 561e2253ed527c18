"""``lerobot-ragdiff-bench``: reproduce the paper's Table II on the project's suite.

For each task (constrained PushT and the five caregiving tasks): record expert demonstrations (or take
a given dataset), train the base policy with the unchanged ``lerobot-train --policy.type=ragdiff`` (or
take a given checkpoint) and, where the budget says so, train PushT's further by DAgger and a warm
restart (not a given one); fit ShelfCleaning's force model further and PushT's and BedBathing's h_phi (a given checkpoint's
too, into copies: the given folder is kept); build PrefMem, then
evaluate every sampler mode on the same seeded episodes under the protocols Q1 (constant
preferences), Q2 (changing preferences, memory kept across trials) and language guidance
(DrinkFetching). Writes ``results.json``, ``table.md`` (laid out like Table II),
plots and a ragdiff-vs-dp GIF per task into ``--output_dir``.

Examples::

    lerobot-ragdiff-bench --budget=smoke                  # ~10 min on 2 CPU cores: checks the pipeline
    lerobot-ragdiff-bench --budget=full --workers=2       # the docs' table (hours), two cells at a time
    lerobot-ragdiff-bench --budget=full --tasks=BedBathing,Serving --modes=dp,ragdiff
    lerobot-ragdiff-bench --budget=full --tasks=BedBathing --policy.path=outputs/train/.../pretrained_model
    lerobot-ragdiff-bench --budget=full --report_only=true   # re-draw table and plots from finished cells

Resumable: a finished stage (dataset, checkpoint, memory) or cell (task x protocol x mode) is not
recomputed; an interrupted recording or training continues from its last checkpoint. A cell records
its settings (the budget's episode counts, the task's guidance scales, a digest of the checkpoint's
weights, PrefMem's checksum for the memory modes) and is computed again when they change; a folder
whose stages were built under another ``--budget`` is refused. Runs over disjoint ``--tasks`` may
share one ``--output_dir`` in parallel.
"""

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_ragdiff.scripts import cli

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

PROG = "lerobot-ragdiff-bench"


@dataclass
class BenchConfig:
    # Sizes of the run: "smoke" (~10 minutes on 2 CPU cores) or "full" (the docs' table).
    budget: str = "smoke"
    # Comma-separated tasks (pusht_constrained, BedBathing, MedicineHandover, Serving, ShelfCleaning,
    # DrinkFetching; the -v0 suffix is optional) or "all".
    tasks: str = "all"
    # Comma-separated sampler modes or "all".
    modes: str = "all"
    # Comma-separated protocols (q1, q2, language) or "all"; a task runs those it has.
    protocols: str = "all"
    # Where everything goes (default: outputs/bench/<budget>).
    output_dir: str | None = None
    # `--dataset.root`: a recorded LeRobotDataset to use instead of recording (one task only).
    dataset: cli.DatasetRootConfig = field(default_factory=cli.DatasetRootConfig)
    # `--policy.path`: a trained ragdiff checkpoint (pretrained_model folder) to use instead of training
    # (one task only).
    policy: cli.PolicyPathConfig = field(default_factory=cli.PolicyPathConfig)
    # Also sweep attn_scale and value_scale (ragdiff, Q1) on this task; empty: no sweep.
    sensitivity_task: str = ""
    # Only rebuild results.json, the table and the plots from the finished cells.
    report_only: bool = False
    # Render a ragdiff-vs-dp GIF per task (MuJoCo/pygame rendering).
    videos: bool = True
    # Evaluate this many cells side by side, one process each (a cell takes about one core: 2 on a
    # 2-core machine). The stages before them run one at a time.
    workers: int = 1
    seed: int = 0

    def __post_init__(self):
        from lerobot_ragdiff.bench.protocols import PROTOCOLS
        from lerobot_ragdiff.bench.tasks import BUDGETS, parse_modes, parse_tasks

        if self.budget not in BUDGETS:
            raise ValueError(f"`budget` must be one of {tuple(BUDGETS)}. Got {self.budget!r}.")
        self.task_list = parse_tasks(self.tasks)
        self.mode_list = parse_modes(self.modes)
        names = [p.strip() for p in self.protocols.split(",") if p.strip()]
        self.protocol_list = PROTOCOLS if names == ["all"] else tuple(names)
        bad = [p for p in self.protocol_list if p not in PROTOCOLS]
        if bad or not self.protocol_list:
            raise ValueError(f"Unknown protocol(s) {bad or names}; choose from {', '.join(PROTOCOLS)} (or 'all').")
        if (self.dataset.root or self.policy.path) and len(self.task_list) != 1:
            raise ValueError("`--dataset.root` / `--policy.path` belong to one task: pass a single `--tasks`.")
        for flag, path in (("--dataset.root", self.dataset.root), ("--policy.path", self.policy.path)):
            if path and not Path(path).exists():
                raise ValueError(f"`{flag}` {path} does not exist.")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"`workers` must be a positive integer. Got {self.workers!r}.")
        if self.sensitivity_task:
            self.sensitivity_task = parse_tasks(self.sensitivity_task)[0]
        self.out = Path(self.output_dir or f"outputs/bench/{self.budget}")


def run(cfg: BenchConfig) -> Path:
    import torch
    from tqdm import tqdm

    from lerobot_ragdiff.bench import report
    from lerobot_ragdiff.bench.cells import CellStore, cell_settings, run_cell, sensitivity_cells
    from lerobot_ragdiff.bench.parallel import run_parallel
    from lerobot_ragdiff.bench.pipeline import TaskPipeline
    from lerobot_ragdiff.bench.protocols import cell_size, protocols_for
    from lerobot_ragdiff.bench.tasks import BUDGETS

    # Batch-1 inference of a small model gains nothing from a second thread, and OpenMP threads stall
    # when other processes (a parallel bench, a training) share the cores.
    torch.set_num_threads(1)
    budget = BUDGETS[cfg.budget]
    cfg.out.mkdir(parents=True, exist_ok=True)
    store = CellStore(cfg.out)
    if not cfg.report_only:
        pipelines = {t: TaskPipeline(t, budget, cfg.out, Path(cfg.dataset.root) if cfg.dataset.root else None,
                                     Path(cfg.policy.path) if cfg.policy.path else None, cfg.seed)
                     for t in cfg.task_list}
        stages = "Record / train / DAgger / restart / fit g_phi and h_phi / build PrefMem"
        with tqdm(total=len(pipelines), desc=stages, unit="task") as bar:
            for pipeline in pipelines.values():
                pipeline.run(progress=bar)
                bar.update(1)
        # A cell is done when its file holds the settings it would be computed with now (cells.cell_settings):
        # one of another budget, guidance scale, checkpoint or memory is computed again.
        settings = {(t, p, m): cell_settings(t, p, m, budget, pipelines[t].checkpoint, pipelines[t].memory_root)
                    for t in cfg.task_list for p in protocols_for(t) if p in cfg.protocol_list for m in cfg.mode_list}
        todo = [cell for cell in settings if not store.has(*cell, settings[cell])]
        sweep_pipeline = None
        if cfg.sensitivity_task:
            sweep_pipeline = pipelines.get(cfg.sensitivity_task) or TaskPipeline(cfg.sensitivity_task, budget, cfg.out)
        sweep = [c for c in (sensitivity_cells(cfg.sensitivity_task) if cfg.sensitivity_task else [])
                 if not store.has(c.task, "sensitivity", c.name,
                                  c.settings(sweep_pipeline.checkpoint, sweep_pipeline.memory_root, budget))]
        stale = [store.path(*cell) for cell in todo if store.has(*cell)]
        stale += [store.path(c.task, "sensitivity", c.name) for c in sweep if store.has(c.task, "sensitivity", c.name)]
        if stale:
            print(f"[bench] recomputing {len(stale)} cell(s) whose settings changed: "
                  + ", ".join(str(path) for path in stale))
        total = (sum(cell_size(t, p, budget) for t, p, _ in todo)
                 + sum(cell_size(c.task, "q1", budget) for c in sweep))
        with tqdm(total=total, desc="Evaluating cells", unit="ep") as bar:

            def pending():
                """(fn, args, label) of each cell still to compute. Each is checked again just before it
                starts: a parallel run (e.g. over other tasks, with the same sensitivity task) may have
                finished it meanwhile."""
                for task, protocol, mode in todo:
                    if store.has(task, protocol, mode, settings[task, protocol, mode]):
                        bar.update(cell_size(task, protocol, budget))
                        continue
                    pipeline = pipelines[task]
                    yield (run_cell, (task, protocol, mode, pipeline.checkpoint, pipeline.memory_root, budget),
                           f"{task} {protocol} {mode}")
                for cell in sweep:
                    if store.has(cell.task, "sensitivity", cell.name,
                                 cell.settings(sweep_pipeline.checkpoint, sweep_pipeline.memory_root, budget)):
                        bar.update(cell_size(cell.task, "q1", budget))
                        continue
                    yield (cell.run, (sweep_pipeline.checkpoint, sweep_pipeline.memory_root, budget),
                           f"sensitivity {cell.name}")

            if cfg.workers == 1:
                for fn, args, label in pending():
                    bar.set_postfix_str(label)
                    store.save(fn(*args, progress=bar))
            else:
                bar.set_postfix_str(f"{cfg.workers} workers")
                run_parallel(((fn, args) for fn, args, _ in pending()), cfg.workers, store.save, bar)
        if cfg.videos:
            for task in cfg.task_list:
                report.render_video(task, pipelines[task].checkpoint, pipelines[task].memory_root, budget,
                                    cfg.out / "videos")
    written = report.write_report(store, cfg.out, budget)
    print("\n" + (cfg.out / "table.md").read_text())
    print(f"[bench] wrote {', '.join(str(p) for p in written)}")
    return cfg.out


def main(argv: list[str] | None = None) -> None:
    from lerobot_ragdiff.bench.pipeline import StageError

    cfg = cli.parse(BenchConfig, cli.argv(argv), PROG)
    logging.basicConfig(level=logging.WARNING)
    try:
        run(cfg)
    except (ValueError, StageError) as err:  # a failed stage: one line (and its log)
        raise cli.CLIError(PROG, str(err)) from None


if __name__ == "__main__":
    main()
