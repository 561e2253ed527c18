"""What the benchmark's pipeline makes of each task's recipe under each budget, for `test_bench_recipes.py`:
the `lerobot-train` flags of the base and of the warm restart, the policy flags, the evaluation overrides
(with and without h_phi in the checkpoint), each stage's recorded recipe and the step fit's flags.
Paths are written relative to `<root>` (the output folder) and `<bin>` (the console scripts)."""

import dataclasses
import json
from pathlib import Path

from lerobot_ragdiff.bench import pipeline as stages
from lerobot_ragdiff.bench.pipeline import STAGES, TaskPipeline
from lerobot_ragdiff.bench.tasks import (BUDGETS, DEMO_FRAMES_AFTER_SUCCESS, STEP_FIT_TASKS, TASKS, eval_overrides,
                                         eval_sampling, policy_flags)

CONSTRAINT = {"force_threshold": 1.0}  # the population constraint, fixed: it is the env's, not the recipe's
FORCE_MAX = 160327.5  # the demonstrations' highest force, fixed: it is the dataset's, not the recipe's


def snapshot(root: Path, monkeypatch) -> dict:
    monkeypatch.setattr(stages, "population_constraint", lambda task, n_users=20: dict(CONSTRAINT))
    checkpoints = {}
    for name, carries_h_phi in (("plain", False), ("with_h_phi", True)):
        (root / name).mkdir(parents=True, exist_ok=True)
        (root / name / "config.json").write_text(json.dumps({"step_force_model": carries_h_phi}))
        checkpoints[name] = root / name
    out: dict = {"budgets": {name: dataclasses.asdict(b) for name, b in BUDGETS.items()}, "tasks": {}}
    for task in TASKS:
        entry = {"policy_flags": policy_flags(task), "eval_sampling": eval_sampling(task),
                 "eval_overrides": eval_overrides(task),
                 **{f"eval_overrides_{name}": eval_overrides(task, path) for name, path in checkpoints.items()},
                 "frames_after_success": DEMO_FRAMES_AFTER_SUCCESS.get(task, 0),
                 "step_fit_flags": STEP_FIT_TASKS.get(task), "budgets": {}}
        for name, budget in BUDGETS.items():
            per_budget = {}
            for given in (None, root / "given"):
                p = TaskPipeline(task, budget, root / "bench", checkpoint=given)
                p.demonstrations_force_max = lambda: FORCE_MAX
                made = {"train_args": p.train_args(), "restart_args": p.restart_args(),
                        "recipes": {stage: p.recipe(stage) for stage in STAGES},
                        "fits_force": p.fits_force, "fits_step_force": p.fits_step_force,
                        "dagger_iterations": p.dagger_iterations, "restart_steps": p.restart_steps,
                        "checkpoint": str(p.checkpoint)}
                if p.fits_step_force:
                    made["step_fit_recipe_flags"] = p.recipe("step_fit").get("flags")
                per_budget["given" if given else "trained"] = made
            entry["budgets"][name] = per_budget
        out["tasks"][task] = entry
    text = json.dumps(out, sort_keys=True, default=str)
    return json.loads(text.replace(str(root), "<root>").replace(str(stages.BIN), "<bin>"))
