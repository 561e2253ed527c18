"""The benchmark's recipes (bench/recipes.toml) make exactly what the pipeline made before they moved out
of code: the same `lerobot-train` flags, evaluation overrides and stage recipes for every task and budget
(tests/fixtures/bench_recipes.json, taken from the code before the move). One difference is intended:
PushT averages its weights with LeRobot's own EMA (`--ema.type=warmup`, a `lerobot-train` flag) where it
had the policy's `use_ema` flag."""

import copy
import json
from pathlib import Path

import pytest

from bench_recipe_snapshot import snapshot
from lerobot_ragdiff.bench.tasks import PUSHT, RECIPES_FILE, load_recipes

FIXTURE = Path(__file__).parent / "fixtures" / "bench_recipes.json"


def expected_now() -> dict:
    """The fixture with the intended difference: PushT's `use_ema` policy flag became `--ema.type=warmup`."""
    expected = copy.deepcopy(json.loads(FIXTURE.read_text()))
    pusht = expected["tasks"][PUSHT]
    assert pusht["policy_flags"].pop("use_ema") is True
    for per_budget in pusht["budgets"].values():
        for made in per_budget.values():
            made["train_args"].remove("--policy.use_ema=True")
            made["train_args"].append("--ema.type=warmup")
            made["restart_args"].append("--ema.type=warmup")
            train = made["recipes"]["train"]
            if "policy_flags" in train:  # a given checkpoint's train recipe names the checkpoint only
                assert train["policy_flags"].pop("use_ema") is True
                train["train_flags"] = {"ema.type": "warmup"}
    return expected


def test_recipes_make_what_the_pipeline_made_before(tmp_path, monkeypatch):
    now, expected = snapshot(tmp_path, monkeypatch), expected_now()
    for task in expected["tasks"]:  # per task first, so a failure names the task
        assert json.dumps(now["tasks"][task], sort_keys=True) == json.dumps(expected["tasks"][task], sort_keys=True), task
    # as text: an int where a float was (3000 for 3000.0) would change a flag's or a cell's settings
    assert json.dumps(now, sort_keys=True) == json.dumps(expected, sort_keys=True)


def test_a_recipe_with_an_unknown_task_or_entry_is_refused(tmp_path):
    text = RECIPES_FILE.read_text()
    bad_task = tmp_path / "task.toml"
    bad_task.write_text(text + '\n["Cooking-v0".guidance]\nattn_scale = 0.0\n')
    with pytest.raises(ValueError, match="'Cooking-v0' is not a benchmark task"):
        load_recipes(bad_task)
    bad_entry = tmp_path / "entry.toml"
    bad_entry.write_text(text + '\n["Serving-v0".guidanse]\nattn_scale = 0.0\n')
    with pytest.raises(ValueError, match=r"Serving-v0's recipe has unknown entries \['guidanse'\]"):
        load_recipes(bad_entry)


def test_a_base_trained_with_lerobots_ema_samples_with_its_average(tmp_path, monkeypatch):
    """PushT trains with `--ema.type=warmup`: LeRobot writes the averaged weights beside each checkpoint's
    `pretrained_model/`, in `pretrained_model_ema/`. DAgger's rollouts, the fits, PrefMem and the cells use
    the average; the warm restart trains the trained weights further."""
    import dataclasses

    from lerobot_ragdiff.bench import pipeline as stages
    from lerobot_ragdiff.bench.tasks import BUDGETS, train_flags

    assert train_flags(PUSHT) == {"ema.type": "warmup"}
    budget = dataclasses.replace(BUDGETS["smoke"], dagger_iterations=1)
    p = stages.TaskPipeline(PUSHT, budget, tmp_path)
    p.demonstrations_force_max = lambda: 1.0
    trained = p.dir / "dagger" / "iteration_1" / stages.CHECKPOINT
    restarted = p.dir / "restart" / stages.CHECKPOINT
    assert p._base_checkpoint == restarted  # no average on disk: the checkpoint itself
    for folder in (p.dir / stages.CHECKPOINT, trained, restarted):
        (folder.parent / "pretrained_model_ema").mkdir(parents=True)
    average = restarted.parent / "pretrained_model_ema"
    assert p._base_checkpoint == average
    assert f"--policy.path={average}" in p.step_fit_args()
    assert f"--policy.path={trained}" in p.restart_args()  # trained further from its trained weights
    jobs = []
    monkeypatch.setattr(stages, "run_side_by_side", lambda commands, stage: jobs.extend(a for a, _ in commands))
    p._relabel(1)
    assert jobs and all(f"--dagger.policy_path={p.dir / 'train' / 'checkpoints' / 'last' / 'pretrained_model_ema'}"
                        in args for args in jobs)
    given = stages.TaskPipeline(PUSHT, BUDGETS["smoke"], tmp_path, checkpoint=restarted)
    assert given._base_checkpoint == restarted  # a given checkpoint is used as given
