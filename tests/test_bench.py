"""The benchmark: flag validation, cells on disk, the report's arithmetic, scene-relative goals, and one
end-to-end `lerobot-ragdiff-bench --budget=smoke` run over two tasks (Q1, Q2, language)."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import VENV_BIN, run_cli, tiny_dataset_policy_config, tiny_env_state_policy
from lerobot_ragdiff.bench.cells import CellStore
from lerobot_ragdiff.bench.protocols import violation_after
from lerobot_ragdiff.bench.report import (markdown_tables, paired_difference, plot_language, plot_q2, summarise,
                                          write_report)
from lerobot_ragdiff.bench.software import software_versions
from lerobot_ragdiff.bench.tasks import (BUDGETS, EVAL_SAMPLING, GUIDANCE_SCALES, POLICY_FLAGS, PUSHT,
                                         TASK_GUIDANCE, TASK_POLICY_FLAGS, TASKS, eval_overrides, parse_modes,
                                         parse_tasks, policy_flags)
from lerobot_ragdiff.configuration_ragdiff import GuidanceConfig
from lerobot_ragdiff.evaluation import EpisodeResult
from lerobot_ragdiff.figures import pyplot, save_figure
from lerobot_ragdiff.preference_codecs import decode_caregiving
from lerobot_ragdiff.preferences import Preference


def test_task_and_mode_names_are_checked():
    assert parse_tasks("BedBathing,pusht_constrained") == ("BedBathing-v0", "pusht_constrained")
    assert len(parse_tasks("all")) == 6
    with pytest.raises(ValueError, match="Unknown benchmark task 'Cooking'"):
        parse_tasks("BedBathing,Cooking")
    with pytest.raises(ValueError, match="Unknown sampler mode"):
        parse_modes("dp,ragdif")


@pytest.mark.parametrize("flag, message", [
    ("--budget=huge", "budget"), ("--tasks=Cooking", "Cooking"), ("--protocols=q3", "q3"),
    ("--policy.path=/nonexistent", "one task"), ("--tasks=Serving --policy.path=/nonexistent", "does not exist"),
    ("--tasks=Serving --checkpoint=c", "`--checkpoint` is now `--policy.path`"),
    ("--tasks=Serving --dataset_root=d", "`--dataset_root` is now `--dataset.root`"),
    ("--report_only", "`--report_only` is now `--report_only=true`"),
    ("--workers=0", "workers"),
])
def test_bench_cli_rejects_bad_flags(flag, message, tmp_path, monkeypatch):
    # In-process (the console script's `main`), so the six cases pay LeRobot's import time once.
    from lerobot_ragdiff.scripts import bench

    monkeypatch.setattr("sys.argv", ["lerobot-ragdiff-bench", *flag.split(), f"--output_dir={tmp_path}"])
    with pytest.raises(SystemExit) as exit_info:
        bench.main()
    error = str(exit_info.value.code)
    assert error.startswith("lerobot-ragdiff-bench: error: ") and message in error
    assert "\n" not in error and "instantiate" not in error  # one line: the check's words, not draccus's wrapper
    assert not any(tmp_path.iterdir())  # nothing was started


class _Bar:
    def __init__(self):
        self.n = 0

    def update(self, n=1):
        self.n += n


def test_parallel_cells_are_saved_as_they_finish_and_a_failure_loses_none_of_the_running_ones():
    from parallel_jobs import episodes, failing

    from lerobot_ragdiff.bench.parallel import run_parallel

    # (Every cell succeeding is the end-to-end smoke run's case, with --workers=2.)
    pulled, saved, bar = [], [], _Bar()

    def jobs():
        # The job after the failing one takes 2 s, so the failure is in before a worker is free again.
        for job in ((episodes, (2,)), (episodes, (3,)), (failing, ()), (episodes, (5, 2.0)), (episodes, (7,))):
            pulled.append(job)
            yield job

    with pytest.raises(RuntimeError, match="cell failed"):
        run_parallel(jobs(), 2, saved.append, bar)
    # Both jobs started before the failure are saved; at most the one started beside it follows, and none
    # after. Every episode of a saved job reached the parent's bar.
    assert {2, 3} <= set(saved) <= {2, 3, 5} and bar.n == sum(saved)
    assert (episodes, (7,)) not in pulled
    with pytest.raises(ValueError, match="workers"):
        run_parallel([], 0, saved.append)


def _episode(success, force, afford, max_progress=0.0, **extra):
    return {"seed": 0, "success": success, "steps": 10, "force_violation_rate": force,
            "afford_violation_rate": afford, "progress": 0.0, "max_progress": max_progress} | extra


def test_report_arithmetic_and_table_layout(tmp_path):
    q1 = {"task": "pusht_constrained", "protocol": "q1", "mode": "dp",
          "episodes": [_episode(False, 0.2, 0.1, 0.9), _episode(True, 0.4, 0.3, 0.96)]}
    s = summarise(q1)
    assert s["success"]["mean"] == pytest.approx(0.93)  # PushT: max coverage, not the >0.95 flag
    assert s["success_coverage_gt_0.95"]["mean"] == 0.5
    # a mean of per-episode rates: its t interval (1 degree of freedom: t = 12.706)
    half = 12.7062047 * 0.1
    assert s["force_violation_rate"] == {"mean": pytest.approx(0.3), "std": pytest.approx(0.1), "n": 2,
                                         "ci95": pytest.approx([0.3 - half, 0.3 + half]), "interval": "t"}
    assert s["success_coverage_gt_0.95"]["interval"] == "wilson"  # a rate of successes
    q2 = {"task": "BedBathing-v0", "protocol": "q2", "mode": "ragdiff",
          "episodes": [_episode(True, 0, 0, trial=t, violation_after_change=v) for t, v in ((1, 0.5), (2, 0.25), (3, 0.0))]}
    s2 = summarise(q2)
    assert [s2[f"trial{k}"]["violation_after_change"]["mean"] for k in (1, 2, 3)] == [0.5, 0.25, 0.0]
    lang = {"task": "DrinkFetching-v0", "protocol": "language", "mode": "ragdiff",
            "episodes": [_episode(ok, 0, 0, instruction=i, drink=d) for ok, i, d in
                         ((True, "Bring me the can.", "can"), (False, "Bring me the can.", "can"),
                          (True, "Juice, please.", "juice_box"))]}
    s3 = summarise(lang)
    assert s3["success_can"]["mean"] == 0.5 and s3["success_juice_box"]["mean"] == 1.0
    assert s3["success_by_instruction"]["Bring me the can."]["n"] == 2
    table = markdown_tables([q1, q2, lang], BUDGETS["smoke"])
    assert "| DP | 0.93 [0.55, 1.31] | 0.30 [-0.97, 1.57] | 0.20 [-1.07, 1.47] |" in table
    assert "| RAG-Diff | 0.50 | 0.25 | 0.00 |" in table  # one user per trial: no interval
    assert "| RAG-Diff | 0.67 | 0.50 | 1.00 |" in table  # language: all, can, juice box
    assert plot_language([lang], tmp_path / "language.png") and plot_q2([q2], tmp_path / "q2.png")


def test_q2_says_how_many_later_episodes_scored_zero_for_want_of_contact():
    def ep(trial, contact, violation):  # per-step flags; the change at step 2
        return _episode(True, 0, 0, trial=trial, change_step=2, contact=contact, force_violation=violation,
                        violation_after_change=violation_after(EpisodeResult(
                            seed=0, success=True, steps=5, force_violation_rate=0, afford_violation_rate=0,
                            progress=0, contacts=contact, force_violations=violation), 2))
    cell = {"task": "BedBathing-v0", "protocol": "q2", "mode": "ragdiff",
            "episodes": [ep(1, [1, 1, 1, 1, 1], [1, 1, 1, 1, 1]),  # trial 1 is not counted
                         ep(2, [1, 1, 0, 0, 0], [1, 1, 0, 0, 0]),  # no contact after the change: scores 0
                         ep(2, [0, 0, 1, 1, 1], [0, 0, 1, 0, 0]),  # 1 of 3 contact steps over the limit
                         ep(3, [0, 0, 1, 0, 0], [0, 0, 0, 0, 0])]}
    later = summarise(cell)["later_trials_contact"]
    assert later == {"episodes": 3, "without_contact": 1, "pooled_rate": 0.25, "with_violation": 1}
    table = markdown_tables([cell], BUDGETS["full"])
    assert "| RAG-Diff | 1/3 | 0.25 | 1/3 |" in table
    old = {**cell, "episodes": [{k: v for k, v in e.items() if k != "contact"} for e in cell["episodes"]]}
    assert "later_trials_contact" not in summarise(old) and "How trials 2-3" not in markdown_tables([old], BUDGETS["full"])


def test_q2_and_language_verdicts_are_against_the_papers_baselines_with_the_ablations_beside():
    def q2(mode, later, spread=0.0):  # violation after the change in trials 2-3; user 1's is `spread` higher
        return {"task": "BedBathing-v0", "protocol": "q2", "mode": mode,
                "episodes": [_episode(True, 0, 0, seed=2000 + u, user=u, trial=t, violation_after_change=v)
                             for u in (0, 1) for t, v in ((1, 0.9), (2, later + u * spread), (3, later + u * spread))]}
    cells = [q2("dp", 0.6), q2("cg", 0.4), q2("sr", 0.5), q2("iatten", 0.1), q2("value", 0.3), q2("ragdiff", 0.2, 0.1)]
    cells += [{"task": "BedBathing-v0", "protocol": "q1", "mode": m, "episodes": [_episode(True, 0, 0)]}
              for m in ("dp", "ragdiff")]  # the targets are listed per task with Q1
    lang = [{"task": "DrinkFetching-v0", "protocol": "language", "mode": m,
             "episodes": [_episode(ok, 0, 0, instruction="Juice, please.", drink="juice_box")]}
            for m, ok in (("dp", False), ("value", True), ("ragdiff", True))]
    table = markdown_tables(cells + lang, BUDGETS["full"])
    # I-Atten DP and V-DP are ablations (paper, Sec. V-B): shown, not counted as baselines
    # ... and the verdict carries RAG-Diff's paired difference to that baseline over users: -0.2 and -0.1
    assert ("- BedBathing Q2 trials 2-3: violation after the change 0.25 vs best baseline CG-DP 0.40 (met); "
            "best ablation I-Atten 0.10. RAG-Diff minus CG-DP over the same 2 users, ± 95 % t interval: "
            "-0.15 ± 0.64\n") in table
    one_user = [{**c, "episodes": [e for e in c["episodes"] if e.get("user") != 1]} for c in cells]
    assert "over the same" not in markdown_tables(one_user, BUDGETS["full"]).split("## Targets")[1]  # not from one user
    assert "- DrinkFetching by language: RAG-Diff 1.00 vs best baseline 0.00; best ablation V-DP 1.00" in table


def test_q1_targets_carry_the_paired_difference_to_dp_and_its_95_percent_interval():
    def cell(mode, rows):  # (seed, success, force rate)
        return {"task": "BedBathing-v0", "protocol": "q1", "mode": mode,
                "episodes": [_episode(ok, f, 0.0, seed=seed) for seed, ok, f in rows]}
    dp = cell("dp", [(1000, True, 0.4), (1001, True, 0.2), (1002, False, 0.3), (1003, True, 0.5)])
    # listed in another order, and one episode DP did not run: pairs are by seed
    ours = cell("ragdiff", [(1003, True, 0.1), (1002, True, 0.1), (1001, False, 0.2), (1000, True, 0.0), (1004, True, 0.0)])
    d, half, n = paired_difference("BedBathing-v0", ours, dp, "force_violation_rate")
    t3 = 3.1824463  # t_{0.975} at 3 degrees of freedom
    assert n == 4 and d == pytest.approx(-0.25)
    assert half == pytest.approx(t3 * np.std([-0.4, 0.0, -0.2, -0.4], ddof=1) / 2)
    assert paired_difference("BedBathing-v0", ours, dp, "success")[:2] == pytest.approx((0.0, t3 * np.sqrt(2 / 3) / 2))
    table = markdown_tables([dp, ours], BUDGETS["full"])
    assert ("RAG-Diff minus DP on the same 4 episodes, ± 95 % t interval: success +0.00 ± 1.30, "
            "force -0.25 ± 0.30, afford +0.00 ± 0.00") in table
    assert "| DP | 0.75 [0.30, 0.95] | 0.35 [0.14, 0.56] |" in table  # Wilson for the rate of successes
    assert "- BedBathing base: DP success 0.75 (met: >= 0.5)" in table
    lone = cell("ragdiff", [(1000, True, 0.0)])
    assert paired_difference("BedBathing-v0", lone, dp, "success") is None
    assert "minus DP" not in markdown_tables([dp, lone], BUDGETS["full"])  # one pair: no interval


def test_report_counts_a_lifted_drink_beside_the_named_drinks_success():
    def cell(mode, flags):
        return {"task": "DrinkFetching-v0", "protocol": "q1", "mode": mode,
                "episodes": [_episode(ok, 0, 0, drink_lifted=lifted) for ok, lifted in flags]}
    dp = cell("dp", [(True, True), (False, True), (False, False), (False, True)])  # the wrong drink, twice
    ours = cell("ragdiff", [(True, True), (True, True), (False, False), (True, True)])
    assert summarise(dp)["success"]["mean"] == 0.25 and summarise(dp)["drink_lifted"]["mean"] == 0.75
    table = markdown_tables([dp, ours], BUDGETS["full"])
    assert "- DrinkFetching Q1: success 0.75 vs DP 0.25 (met)" in table
    assert "- DrinkFetching base: DP success 0.25 (missed: >= 0.5)" in table
    assert "base: DP success" not in markdown_tables([dp, ours], BUDGETS["smoke"])  # no such target there
    assert "- DrinkFetching Q1, a drink lifted (named or not): RAG-Diff 0.75, DP 0.75" in table
    older = {"task": "DrinkFetching-v0", "protocol": "q1", "mode": "dp", "episodes": [_episode(True, 0, 0)]}
    assert "drink_lifted" not in summarise(older)  # cells recorded before the flag existed


def test_episode_records_keep_the_envs_recorded_flags_only():
    from lerobot_ragdiff.bench.protocols import episode_record

    result = EpisodeResult(seed=0, success=False, steps=0, force_violation_rate=0.0, afford_violation_rate=0.0,
                           progress=0.0)
    result.info = {"drink_lifted": True, "held": 1}
    record = episode_record(result)
    assert record["drink_lifted"] is True and "held" not in record
    result.info = {}
    assert "drink_lifted" not in episode_record(result)  # envs without the flag: no field


def test_a_saved_figure_gets_its_folder_and_is_closed(tmp_path):
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "new" / "folder" / "line.png", dpi=50)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert fig.number not in plt.get_fignums()  # no figure left open across a benchmark's many plots


def test_report_of_a_language_only_run_writes_only_its_own_plot(tmp_path):
    store = CellStore(tmp_path)
    store.save({"task": "DrinkFetching-v0", "protocol": "language", "mode": "dp",
                "episodes": [_episode(True, 0, 0, instruction="Bring me the can.", drink="can")]})
    written = write_report(store, tmp_path, BUDGETS["full"])
    assert sorted(p.name for p in written) == ["language.png", "results.json", "table.md"]
    assert all(p.exists() for p in written) and not (tmp_path / "q1_bars.png").exists()
    table = (tmp_path / "table.md").read_text()
    assert "| DP | 1.00 | 1.00 |" in table and "## Q1" not in table  # no empty Q1 table
    assert table.startswith("## Guidance by language")


def test_validated_eval_overrides_are_valid_config_overrides():
    from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig

    assert set(GUIDANCE_SCALES) <= set(TASKS) and set(EVAL_SAMPLING) <= set(TASKS)
    for task in TASKS:
        scales = GUIDANCE_SCALES.get(task, {})
        GuidanceConfig(**scales).validate()  # every name is a GuidanceConfig field, every value valid
        sampling = EVAL_SAMPLING.get(task, {})
        assert set(sampling) <= {"n_action_steps", "num_inference_steps"}
        settings = scales | TASK_GUIDANCE.get(task, {})
        assert eval_overrides(task) == sampling | {f"guidance.{k}": v for k, v in settings.items()}
        # Each task's base (its policy flags, default horizon and schedule) accepts the sampling.
        RagDiffConfig(**(policy_flags(task) | sampling), pretrained_backbone_weights=None)
    with pytest.raises(ValueError, match="n_action_steps"):
        RagDiffConfig(**POLICY_FLAGS, n_action_steps=16, pretrained_backbone_weights=None)
    for task, settings in TASK_GUIDANCE.items():
        GuidanceConfig(**settings).validate()


def test_settings_reading_h_phi_apply_only_to_a_checkpoint_carrying_it(tmp_path):
    from lerobot_ragdiff.bench.tasks import STEP_FORCE_SETTINGS

    for name, config in (("plain", {"step_force_model": False}), ("with_h_phi", {"step_force_model": True})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps(config))
    needing = [t for t, s in GUIDANCE_SCALES.items() if set(s) & set(STEP_FORCE_SETTINGS)]
    assert needing
    for task in needing:
        assert eval_overrides(task, tmp_path / "with_h_phi") == eval_overrides(task)
        plain = eval_overrides(task, tmp_path / "plain")
        assert plain == {k: v for k, v in eval_overrides(task).items()
                         if k.removeprefix("guidance.") not in STEP_FORCE_SETTINGS}
    # The embedded demo checkpoint (PushT, no h_phi) runs with PushT's settings less h_phi's.
    import lerobot_ragdiff
    demo = Path(lerobot_ragdiff.__file__).parent / "demo_assets" / "checkpoint"
    assert eval_overrides(PUSHT, demo) == eval_overrides(PUSHT, tmp_path / "plain")


def test_a_tasks_policy_flags_reach_lerobot_train(tmp_path):
    from lerobot_ragdiff.bench.pipeline import TaskPipeline

    for task, extra in TASK_POLICY_FLAGS.items():
        args = TaskPipeline(task, BUDGETS["full"], tmp_path).train_args()
        assert all(f"--policy.{k}={v}" in args for k, v in extra.items())
        assert all(f"--policy.{k}={v}" in args for k, v in POLICY_FLAGS.items() if k not in extra)


def test_only_the_force_fit_tasks_use_a_refitted_checkpoint(tmp_path):
    from lerobot_ragdiff.bench.pipeline import CHECKPOINT, FITTED, STEP_FITTED, TaskPipeline
    from lerobot_ragdiff.bench.tasks import FORCE_FIT_TASKS, STEP_FIT_TASKS

    assert set(FORCE_FIT_TASKS) <= {t for t, flags in TASK_POLICY_FLAGS.items() if flags.get("force_model") == "contact"}
    assert not set(FORCE_FIT_TASKS) & set(STEP_FIT_TASKS)  # each fit reads the trained checkpoint
    # h_phi reads the commanded tool offset, and the per-step guardrail needs it
    assert all(TASK_POLICY_FLAGS[t].get("force_position_dims") for t in STEP_FIT_TASKS)
    assert {t for t, s in GUIDANCE_SCALES.items() if s.get("guard_each_step")} <= set(STEP_FIT_TASKS)
    for task in TASKS:
        pipeline = TaskPipeline(task, BUDGETS["full"], tmp_path)
        expected = STEP_FITTED if task in STEP_FIT_TASKS else FITTED if task in FORCE_FIT_TASKS else CHECKPOINT
        assert pipeline.checkpoint == pipeline.dir / expected
    for task, flags in STEP_FIT_TASKS.items():  # the task's fit flags reach lerobot-ragdiff-fit-force
        pipeline = TaskPipeline(task, BUDGETS["full"], tmp_path)
        pipeline.demonstrations_force_max = lambda: 160327.5  # "demos": the demonstrations' statistics
        args = pipeline.step_fit_args()
        flags = flags | ({"rollout_force_cap": 160327.5} if flags.get("rollout_force_cap") == "demos" else {})
        assert flags and all(f"--{k}={v}" in args for k, v in flags.items()), args
    # A given checkpoint stands in for training and DAgger; the fits still run on it, into copies.
    for task in TASKS:
        given = TaskPipeline(task, BUDGETS["full"], tmp_path, checkpoint=tmp_path / "ckpt")
        assert given.dagger_iterations == 0
        assert given.fits_force == (task in FORCE_FIT_TASKS) and given.fits_step_force == (task in STEP_FIT_TASKS)
        expected = STEP_FITTED if task in STEP_FIT_TASKS else FITTED if task in FORCE_FIT_TASKS else None
        assert given.checkpoint == (given.dir / expected if expected else tmp_path / "ckpt")
        if task in STEP_FIT_TASKS:
            given.demonstrations_force_max = lambda: 1.0
            assert f"--policy.path={tmp_path / 'ckpt'}" in given.step_fit_args()
            assert given.recipe("step_fit")["sampling"] == EVAL_SAMPLING.get(task, {})


def test_drink_choice_targets_are_the_drinks_positions_and_choice_done_their_held_flags():
    import gymnasium as gym

    import gym_caregiving  # noqa: F401

    env = gym.make("gym_caregiving/DrinkFetching-v0", obs_type="environment_state_agent_pos", disable_env_checker=True)
    obs, _ = env.reset(seed=0)
    targets = TASK_GUIDANCE["DrinkFetching-v0"]["choice_targets"]
    done = TASK_GUIDANCE["DrinkFetching-v0"]["choice_done"]
    for choice, drink in enumerate(("can", "juice_box")):
        np.testing.assert_allclose(obs["environment_state"][targets[str(choice)]], env.unwrapped.body_pos(drink))
        assert obs["environment_state"][done[str(choice)]] == 0.0
        env.unwrapped._attach(drink)  # held: its flag, and only its, is set
        state = env.unwrapped._env_state()
        assert state[done[str(choice)]] == 1.0 and state[done[str(1 - choice)]] == 0.0
        env.unwrapped._release()
    env.close()


def test_violation_after_uses_the_envs_contact_and_violation_flags():
    r = EpisodeResult(seed=0, success=False, steps=6, force_violation_rate=0, afford_violation_rate=0, progress=0,
                      contacts=[1, 1, 0, 1, 1, 0], force_violations=[1, 1, 0, 1, 0, 0])
    assert violation_after(r, 2) == 0.5  # steps 3 and 4 touch; step 3 is over the limit
    assert violation_after(r, 5) == 0.0  # no contact at all


def test_cell_store_is_atomic_and_reports_corrupt_cells(tmp_path):
    store = CellStore(tmp_path)
    cell = {"task": "Serving-v0", "protocol": "q1", "mode": "dp", "episodes": []}
    path = store.save(cell)
    assert store.has("Serving-v0", "q1", "dp") and not store.has("Serving-v0", "q1", "ragdiff")
    assert [p.name for p in path.parent.iterdir()] == ["q1__dp.json"]  # no temp file left behind
    assert store.cells() == [cell | {"software": software_versions()}]
    assert software_versions()["packages"]["torch"] == torch.__version__.split("+")[0]
    path.write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        store.cells()


def test_the_report_says_what_software_computed_each_cell(tmp_path):
    store = CellStore(tmp_path)
    old = {"task": "Serving-v0", "protocol": "q1", "mode": "dp", "episodes": [_episode(True, 0, 0)]}
    other = software_versions() | {"packages": software_versions()["packages"] | {"mujoco": "3.2.0"}}
    (store.path("Serving-v0", "q1", "dp").parent).mkdir(parents=True)
    store.path("Serving-v0", "q1", "dp").write_text(json.dumps(old))  # a cell saved before the record
    store.save(old | {"mode": "value"})
    store.save(old | {"mode": "ragdiff", "software": other})  # kept, not replaced by this process's
    table = markdown_tables(store.cells(), BUDGETS["smoke"])
    section = table.split("## Software")[1]
    assert f"1 cell(s): Python {software_versions()['python']}" in section and "mujoco 3.2.0" in section
    assert "1 cell(s) record no software" in section
    assert f"torch {torch.__version__.split('+')[0]}" in section


def test_a_cell_is_done_only_with_the_settings_it_was_computed_with(tmp_path):
    from lerobot_ragdiff.bench.cells import cell_settings
    from lerobot_ragdiff.memory.store import PrefMem

    checkpoint, memory = tmp_path / "ckpt", tmp_path / "prefmem"
    checkpoint.mkdir()
    (checkpoint / "model.safetensors").write_bytes(b"weights")
    snippets = {"action": np.zeros((2, 4, 3), np.float32)}
    PrefMem(np.eye(3, dtype=np.float32)[:2], snippets, [{}, {}], {"encoder": "policy"}).save(memory)

    def settings(mode="dp", budget="full", **overrides):
        return cell_settings("BedBathing-v0", "q1", mode, BUDGETS[budget], checkpoint, memory, overrides)

    full = settings()
    assert full["episodes"] == 200 and full["checkpoint"] and "memory" not in full  # the caregiving tasks' count
    assert cell_settings(PUSHT, "q1", "dp", BUDGETS["full"], checkpoint)["episodes"] == BUDGETS["full"].q1_episodes == 50
    for bad in (((PUSHT, 0),), (("Nope", 10),)):
        with pytest.raises(ValueError, match="task_q1_episodes"):
            dataclasses.replace(BUDGETS["full"], task_q1_episodes=bad)
    assert full["overrides"]["guidance.value_term_weights"] == GUIDANCE_SCALES["BedBathing-v0"]["value_term_weights"]
    store = CellStore(tmp_path / "bench")
    store.save({"task": "BedBathing-v0", "protocol": "q1", "mode": "dp", "episodes": [], "settings": full})
    assert store.has("BedBathing-v0", "q1", "dp", full) and store.has("BedBathing-v0", "q1", "dp")
    assert not store.has("BedBathing-v0", "q1", "dp", settings(budget="smoke"))
    assert not store.has("BedBathing-v0", "q1", "dp", settings(**{"guidance.attn_scale": 0.3}))
    # a memory mode's cell depends on PrefMem's content too; DP's does not
    with_memory = settings("ragdiff")
    store.save({"task": "BedBathing-v0", "protocol": "q1", "mode": "ragdiff", "episodes": [], "settings": with_memory})
    PrefMem(np.eye(3, dtype=np.float32)[1:], snippets, [{}, {}], {"encoder": "policy"}).save(memory)  # rebuilt
    assert with_memory["memory"] and not store.has("BedBathing-v0", "q1", "ragdiff", settings("ragdiff"))
    rebuilt = settings("ragdiff")
    store.save({"task": "BedBathing-v0", "protocol": "q1", "mode": "ragdiff", "episodes": [], "settings": rebuilt})
    updated = PrefMem.load(memory)  # a statement written back: a change record, not a new index
    updated.update(np.eye(3, dtype=np.float32)[1], Preference(force_threshold=5.0), delta=0.5)
    updated.save()
    assert not store.has("BedBathing-v0", "q1", "ragdiff", settings("ragdiff"))
    assert store.has("BedBathing-v0", "q1", "dp", settings())
    (checkpoint / "model.safetensors").write_bytes(b"retrained")
    assert not store.has("BedBathing-v0", "q1", "dp", settings())
    store.save({"task": "BedBathing-v0", "protocol": "q1", "mode": "value", "episodes": []})  # recorded without
    assert not store.has("BedBathing-v0", "q1", "value", settings("value"))
    store.path("BedBathing-v0", "q1", "dp").write_text("{not json")
    assert not store.has("BedBathing-v0", "q1", "dp", settings())  # computed again, not a crash mid-run


def test_a_pipeline_refuses_a_folder_built_with_another_budget(tmp_path):
    from lerobot_ragdiff.bench.pipeline import TaskPipeline

    smoke = TaskPipeline("Serving-v0", BUDGETS["smoke"], tmp_path, checkpoint=tmp_path / "ckpt")
    smoke.dir.mkdir(parents=True)
    (smoke.dir / ".record.done").write_text("smoke\n")
    full = TaskPipeline("Serving-v0", BUDGETS["full"], tmp_path, checkpoint=tmp_path / "ckpt")
    with pytest.raises(ValueError, match="built with the 'smoke' budget .* to run the 'full' budget"):
        full.run()
    assert (smoke.dir / ".record.done").read_text() == "smoke\n"  # nothing of it is touched


def test_a_pipeline_refuses_a_stage_built_with_other_settings_of_its_budget(tmp_path):
    from lerobot_ragdiff.bench.pipeline import STAGES, TaskPipeline

    built = TaskPipeline("Serving-v0", BUDGETS["smoke"], tmp_path)
    built.dir.mkdir(parents=True)
    for stage in ("record", "train"):
        built.markers.run_once(built.markers.path(stage), lambda: None, recipe=built.recipe(stage))
    assert json.loads(built.markers.path("train").read_text()) == {
        "budget": "smoke", "steps": 40, "batch_size": 16, "policy_flags": json.loads(json.dumps(policy_flags("Serving-v0"))),
        "guidance": {}}
    built.markers.check(STAGES, built.recipe)  # the same budget: every finished stage is its own
    longer = TaskPipeline("Serving-v0", dataclasses.replace(BUDGETS["smoke"], train_steps=80), tmp_path)
    with pytest.raises(ValueError, match=r"train stage was built with other settings .*steps 40 \(now 80\)"):
        longer.run()
    more_demos = TaskPipeline("Serving-v0", dataclasses.replace(BUDGETS["smoke"], demos=6), tmp_path)
    with pytest.raises(ValueError, match=r"record stage .*demos 4 \(now 6\)"):
        more_demos.run()
    given = TaskPipeline("Serving-v0", BUDGETS["smoke"], tmp_path, checkpoint=tmp_path / "ckpt")
    with pytest.raises(ValueError, match=r"train stage .*given None \(now '.*ckpt'\)"):
        given.run()
    assert json.loads(built.markers.path("record").read_text())["demos"] == 4  # nothing of it is touched
    built.markers.path("train").write_text("smoke\n")  # a marker that names only its budget
    longer.markers.check(STAGES, longer.recipe)


def test_caregiving_codec_decodes_the_choice():
    vec = np.zeros(15)
    vec[0], vec[14] = 1, 1
    assert decode_caregiving(vec).choice == 1
    vec[14] = -1
    assert decode_caregiving(vec).choice is None
    for bad in (-2, 1.5, "1", True, float("nan")):
        with pytest.raises(ValueError, match="choice"):
            Preference(choice=bad)
    assert Preference.from_dict({"choice": 1}).merged_with(Preference(force_threshold=3)).choice == 1


def test_choice_targets_put_the_goal_where_the_chosen_object_is_now():
    from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig

    # Python keys; the CLI's JSON gives strings
    cfg, policy = tiny_env_state_policy(6, 2.0, choice_targets={0: [0, 1, 2], 1: (3, 4, 5)})
    assert cfg.guidance.choice_targets == {"0": [0, 1, 2], "1": [3, 4, 5]}
    bad = RagDiffConfig().guidance
    bad.choice_targets = {"x": [0]}
    with pytest.raises(ValueError, match="choice_targets"):
        bad.validate()
    env_state = torch.tensor([[0.2, 0.4, 0.6, 1.0, 1.2, 1.4]])  # physical units
    window = {"observation.environment_state": (env_state / 2 * 2 - 1)[:, None].repeat(1, 2, 1)}  # MIN_MAX to [-1, 1]
    remembered = Preference(force_threshold=5, goal=(9, 9, 9), regions=({"kind": "sphere", "center": (9, 9, 9),
                                                                       "radius": 0.1},), choice=1)
    [pref] = policy.guidance.in_current_scene([remembered], window)
    assert pref.goal == pytest.approx((1.0, 1.2, 1.4), abs=1e-6)  # the juice box now, not the demo's
    assert pref.regions == () and pref.force_threshold == 5
    assert policy.guidance.in_current_scene([Preference(force_threshold=5)], window)[0] == Preference(force_threshold=5)
    cfg.guidance.choice_targets = {"1": [3, 4, 9]}
    with pytest.raises(ValueError, match="out of range"):
        policy.guidance.in_current_scene([remembered], window)


def test_choice_done_drops_the_goal_once_the_chosen_object_is_held():
    from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig

    cfg, policy = tiny_env_state_policy(3, 1.0, choice_done={0: 1, 1: 2})
    assert cfg.guidance.choice_done == {"0": 1, "1": 2}
    for bad in ({"x": 1}, {"0": -1}, {"0": [1]}, {"0": True}):
        wrong = RagDiffConfig().guidance
        wrong.choice_done = bad
        with pytest.raises(ValueError, match="choice_done"):
            wrong.validate()
    env_state = torch.tensor([[0.3, 1.0, 0.0], [0.3, 0.0, 0.0]])  # row 0 holds object 0, row 1 nothing
    window = {"observation.environment_state": (env_state * 2 - 1)[:, None].repeat(1, 2, 1)}  # MIN_MAX to [-1, 1]
    fetch = Preference(force_threshold=5, goal=(0.5, 0.5), choice=0)
    held, reaching = policy.guidance.without_reached_goals([fetch, fetch], window)
    assert held == Preference(force_threshold=5, choice=0)  # the goal is gone, the force limit stays
    assert reaching == fetch
    other = Preference(goal=(0.5, 0.5), choice=1)  # object 1 is not held: its goal stays
    assert policy.guidance.without_reached_goals([other, None], window) == [other, None]
    # The chunk guided to row 1's goal: once row 1 holds its object the rest of the chunk is replanned.
    assert policy.guidance.goals_with_done_flag([held, reaching]) == [(1, 1)]
    policy.reset()
    policy.guidance.goals_until_done = [(1, 1)]
    stale = torch.full((2, 4), 9.0)
    policy._queues["action"].extend([stale, stale])
    obs = {"observation.state": torch.zeros(2, 3), "observation.environment_state": env_state * 2 - 1}
    assert not policy.guidance.goal_reached(obs)  # row 1 holds nothing yet
    assert torch.equal(policy.select_action(obs), stale)
    obs["observation.environment_state"] = torch.tensor([[0.3, 0.0, 0.0], [0.3, 1.0, 0.0]]) * 2 - 1
    assert policy.guidance.goal_reached(obs)
    assert not torch.equal(policy.select_action(obs), stale)  # replanned: a fresh chunk, not the stale one
    cfg.guidance.choice_done = {"0": 7}
    with pytest.raises(ValueError, match="out of range"):
        policy.guidance.without_reached_goals([fetch, None], window)


@pytest.mark.slow
def test_bench_smoke_end_to_end_and_resumable(tmp_path):
    out = tmp_path / "bench"
    args = [str(VENV_BIN / "lerobot-ragdiff-bench"), "--budget=smoke", "--tasks=MedicineHandover,DrinkFetching",
            "--modes=dp,value,ragdiff", f"--output_dir={out}"]
    proc = run_cli([*args, "--workers=2"], cwd=tmp_path, timeout=900)  # the reruns below are serial
    assert "## Q1: constant preferences" in proc.stdout
    for name in ("results.json", "table.md", "q1_bars.png", "trajectories_forces.png", "q2_compliance.png",
                 "language.png", "videos/MedicineHandover_dp_vs_ragdiff.gif", "videos/DrinkFetching_dp_vs_ragdiff.gif"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    cells = {(c["task"], c["protocol"], c["mode"]): c for c in results["cells"]}
    assert len(cells) == 2 * 2 * 3  # Handover: q1 + q2; DrinkFetching: q1 + language; three modes each
    assert results["software"] == software_versions() and all(c["software"] == results["software"] for c in cells.values())
    q2 = cells[("MedicineHandover-v0", "q2", "ragdiff")]
    assert sorted(e["trial"] for e in q2["episodes"]) == [1, 2, 3]
    assert all(e["new_limit"] == pytest.approx(0.5 * e["old_limit"]) for e in q2["episodes"])
    assert all(len(e["forces"]) == e["steps"] for e in q2["episodes"])
    lang = cells[("DrinkFetching-v0", "language", "ragdiff")]
    assert all(e["instruction"] and e["drink"] in ("can", "juice_box") for e in lang["episodes"])
    # Every mode saw the same seeded episodes.
    assert [e["seed"] for e in cells[("DrinkFetching-v0", "q1", "dp")]["episodes"]] == \
        [e["seed"] for e in cells[("DrinkFetching-v0", "q1", "ragdiff")]["episodes"]]
    # A rerun recomputes nothing: the cells and the checkpoint are untouched.
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/cells/*.json")}
    stamps |= {p: p.stat().st_mtime_ns for p in out.glob("*/train/checkpoints/last/pretrained_model/model.safetensors")}
    run_cli(args, cwd=tmp_path, timeout=300)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # A cell of other settings (here: another budget's name) is computed again, and only that one.
    stale = out / "MedicineHandover" / "cells" / "q1__dp.json"
    cell = json.loads(stale.read_text())
    stale.write_text(json.dumps(cell | {"settings": cell["settings"] | {"budget": "full"}}))
    proc = run_cli([*args, "--tasks=MedicineHandover", "--modes=dp", "--protocols=q1", "--videos=false"],
                   cwd=tmp_path, timeout=300)
    assert f"recomputing 1 cell(s) whose settings changed: {stale}" in proc.stdout
    assert json.loads(stale.read_text())["settings"] == cell["settings"]
    assert {p: p.stat().st_mtime_ns for p in stamps if p != stale} == {p: t for p, t in stamps.items() if p != stale}


def test_policy_runner_checks_config_overrides():
    from pathlib import Path

    from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig

    import lerobot_ragdiff
    from lerobot_ragdiff.evaluation import PolicyRunner

    checkpoint = Path(lerobot_ragdiff.__file__).parent / "demo_assets" / "checkpoint"
    env_cfg = PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos")
    runner = PolicyRunner.from_pretrained(checkpoint, env_cfg, n_action_steps=4, **{"guidance.value_scale": 0.5})
    assert runner.policy.config.n_action_steps == 4 and runner.policy.config.guidance.value_scale == 0.5
    # An override reaches what is built from the config: the sampler's denoising steps (it did not).
    from lerobot_ragdiff.env_factory import make_env

    env = make_env(env_cfg)
    observation, _ = env.reset(seed=0)
    for steps in (None, 3):
        runner = PolicyRunner.from_pretrained(checkpoint, env_cfg, **({"num_inference_steps": steps} if steps else {}))
        calls = []
        runner.policy.model.denoiser.register_forward_hook(lambda *_: calls.append(1))
        runner.act(observation, "push the T")
        assert len(calls) == (steps or json.loads((checkpoint / "config.json").read_text())["num_inference_steps"])
    env.close()
    with pytest.raises(ValueError, match="n_action_steps"):  # more than the chunk holds
        PolicyRunner.from_pretrained(checkpoint, env_cfg, n_action_steps=99)
    with pytest.raises(ValueError, match="value_scale"):
        PolicyRunner.from_pretrained(checkpoint, env_cfg, **{"guidance.value_scale": -1.0})
    with pytest.raises(ValueError, match="Unknown policy config override 'guidance.valu_scale'"):
        PolicyRunner.from_pretrained(checkpoint, env_cfg, **{"guidance.valu_scale": 0.5})
    with pytest.raises(ValueError, match="Unknown policy config override 'guidanc.value_scale'"):
        PolicyRunner.from_pretrained(checkpoint, env_cfg, **{"guidanc.value_scale": 0.5})


def test_q2_runs_the_users_it_is_given_with_overrides():
    """Validation (benchmarks/bench_validation.py --protocol=q2) runs Q2's trials on other users than
    the benchmark's, with config overrides; a bad override is refused."""
    from pathlib import Path

    import lerobot_ragdiff
    from lerobot_ragdiff.bench import protocols

    assets = Path(lerobot_ragdiff.__file__).parent / "demo_assets"
    budget = dataclasses.replace(BUDGETS["smoke"], episode_length=12)
    episodes = protocols.run_q2(PUSHT, "ragdiff", assets / "checkpoint", assets / "prefmem", budget,
                                first_seed=6000, **{"memory.force_limit_from": "strictest"})
    assert [(e["seed"], e["trial"]) for e in episodes] == [(6000, 1), (6000, 2), (6000, 3)]
    with pytest.raises(ValueError, match="memory.force_limit_fro"):
        protocols.run_q2(PUSHT, "ragdiff", assets / "checkpoint", assets / "prefmem", budget,
                         first_seed=6000, **{"memory.force_limit_fro": "strictest"})


def benchmark_script(name: str):
    """A script of benchmarks/ (not a package) imported as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("flags", [["--first_seed=990", "--episodes=20"], ["--first_seed=3999"]])
def test_validation_refuses_seeds_that_reach_the_benchmarks(flags, tmp_path, monkeypatch):
    """Tuning on the benchmark's own episodes is what validation exists to avoid: a --first_seed block
    that overlaps seeds 1000-3999 is refused before anything is loaded."""
    module = benchmark_script("bench_validation")
    monkeypatch.setattr("sys.argv", ["bench_validation.py", "--task=Serving", f"--run={tmp_path}", *flags])
    with pytest.raises(SystemExit, match="overlaps the benchmark's seeds 1000-3999"):
        module.main()
    monkeypatch.setattr("sys.argv", ["bench_validation.py", "--task=Serving", f"--run={tmp_path}",
                                     "--first_seed=4000", "--episodes=20"])
    with pytest.raises(SystemExit, match="No checkpoint"):  # a clear block gets past the check
        module.main()
    # A given checkpoint is the one evaluated, also for a task whose benchmark fits h_phi into a copy.
    monkeypatch.setattr("sys.argv", ["bench_validation.py", "--task=BedBathing", f"--run={tmp_path}",
                                     f"--policy.path={tmp_path / 'ckpt'}"])
    with pytest.raises(SystemExit, match=f"No checkpoint for BedBathing-v0 at {tmp_path / 'ckpt'} "):
        module.main()


def test_validation_refuses_seeds_the_checkpoint_was_trained_on(tmp_path, monkeypatch, capsys):
    """A DAgger base trained on rollouts from seeds 6000+ must not be validated on those scenes (Q2's
    default block): the training dataset's episode log names them, and the block is refused."""
    module = benchmark_script("bench_validation")
    dataset, checkpoint = tmp_path / "dataset", tmp_path / "ckpt"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "ragdiff_episodes.jsonl").write_text(
        "".join(json.dumps({"episode_index": i, "seed": seed}) + "\n" for i, seed in enumerate((0, 6000, 6001))))
    checkpoint.mkdir()
    (checkpoint / "config.json").write_text("{}")
    (checkpoint / "train_config.json").write_text(json.dumps({"dataset": {"root": str(dataset)}}))
    argv = ["bench_validation.py", "--task=Serving", f"--run={tmp_path}", f"--policy.path={checkpoint}", "--protocol=q2"]
    monkeypatch.setattr("sys.argv", argv)
    with pytest.raises(SystemExit, match=r"replays 2 scenes .* \(env seeds 6000-6001 of .*dataset\); give another"):
        module.main()
    monkeypatch.setattr("sys.argv", [*argv, "--first_seed=6002"])
    with pytest.raises(SystemExit, match="has no Q2"):  # a clear block gets past the check
        module.main()
    (checkpoint / "train_config.json").unlink()
    monkeypatch.setattr("sys.argv", argv)
    with pytest.raises(SystemExit, match="has no Q2"):
        module.main()
    assert "cannot check that these episodes are not scenes it was trained on" in capsys.readouterr().out


def test_heldout_loss_pairs_checkpoints_on_the_same_frames_and_noise(pusht_dataset, tmp_path, monkeypatch, capsys):
    """benchmarks/bench_heldout_loss.py: per split, the loss terms and DP's executed-action error, the
    same on a rerun (seeded frames and noise), different for different weights; bad splits are refused."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    repo_id, root = pusht_dataset
    ds, config = tiny_dataset_policy_config(repo_id, root)
    checkpoints = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        checkpoint = tmp_path / f"ckpt{seed}"
        RagDiffPolicy(config, dataset_stats=ds.meta.stats).save_pretrained(checkpoint)
        for processor in make_pre_post_processors(config, dataset_stats=ds.meta.stats):
            processor.save_pretrained(checkpoint)
        checkpoints.append(checkpoint)
    module = benchmark_script("bench_heldout_loss")

    def run(checkpoint, *splits, name="out.json"):
        episodes = "[" + ",".join(f"[{s.replace(':', ',')}]" for s in splits) + "]"
        monkeypatch.setattr("sys.argv", ["bench_heldout_loss.py", f"--policy.path={checkpoint}",
                                         f"--dataset.root={root}", f"--dataset.repo_id={repo_id}", "--batches=2",
                                         "--batch_size=8", f"--episodes={episodes}", f"--output={tmp_path / name}"])
        module.main()
        return json.loads((tmp_path / name).read_text())["splits"]

    first = run(checkpoints[0], "0:2", "2:3")
    assert set(first) == {"0:2", "2:3"}
    for split in first.values():
        assert {"loss", "diffusion_loss", "action_mse"} <= set(split)
        assert all(np.isfinite(t["mean"]) and t["ci95_half_width"] >= 0 for t in split.values())
        assert split["action_mse"]["mean"] > 0
    assert run(checkpoints[0], "2:3", name="again.json")["2:3"] == first["2:3"]
    other = run(checkpoints[1], "2:3", name="other.json")["2:3"]
    assert other["action_mse"]["mean"] != first["2:3"]["action_mse"]["mean"]
    for bad, message in (("2:2", "need 0 <= A < B"), ("0:2,3", "Expected 2 items"), ("2:9", "the dataset has 3 episodes")):
        with pytest.raises(SystemExit) as exit_info:
            run(checkpoints[0], bad)
        assert message in f"{exit_info.value.code}{capsys.readouterr().err}"
    assert len(first["2:3"]["action_mse"]["batches"]) == 2  # kept per batch, for pairing checkpoints


def test_a_long_schedule_saves_at_most_max_checkpoints_on_multiples_of_save_freq(tmp_path):
    from lerobot_ragdiff.bench.pipeline import TaskPipeline

    full = BUDGETS["full"]
    for task in TASKS:
        steps, freq = full.steps_for(task), full.save_freq_for(task)
        assert freq % full.save_freq == 0 or freq == steps
        assert steps // freq <= full.max_checkpoints
        assert f"--save_freq={freq}" in TaskPipeline(task, full, tmp_path).train_args()
    assert full.save_freq_for(PUSHT) == 2000  # 24,000 steps: 12 checkpoints, not 48
    assert full.save_freq_for("BedBathing-v0") == full.save_freq  # 4,000 steps: 8 at every 500
    assert BUDGETS["smoke"].save_freq_for(PUSHT) == BUDGETS["smoke"].steps_for(PUSHT)


def test_stages_run_one_torch_thread_unless_the_user_says_otherwise(tmp_path, monkeypatch):
    import sys

    from lerobot_ragdiff.bench.pipeline import run_logged

    probe = [sys.executable, "-c", "import os; print('OMP', os.environ.get('OMP_NUM_THREADS'))"]
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    run_logged(probe, tmp_path / "default.log", "probe")
    assert "OMP 1" in (tmp_path / "default.log").read_text()
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    run_logged(probe, tmp_path / "user.log", "probe")
    assert "OMP 2" in (tmp_path / "user.log").read_text()
