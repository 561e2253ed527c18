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
