"""The recorder (lerobot_ragdiff.recording): a LeRobotDataset v3 that LeRobot loads, per-episode users
recoverable from the data, careful/careless assignment, durability on failure and resume."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig
from gym_pusht_constrained.users import Preference
from lerobot_ragdiff import recording
from lerobot_ragdiff.recording import RecordSettings, careless_slots, load_episode_log, record_dataset

from conftest import VENV_BIN, run_cli


DEMO_CHECKPOINT = Path(recording.__file__).parent / "demo_assets" / "checkpoint"


def small_env(**kw):
    kw.setdefault("obs_type", "environment_state_agent_pos")
    kw.setdefault("episode_length", 40)
    return PushtConstrainedEnvConfig(**kw)


def test_recorded_dataset_loads_with_users_and_expert_labels(tmp_path):
    root = tmp_path / "ds"
    settings = RecordSettings(repo_id="local/rec", root=root, episodes=3, careless_fraction=1 / 3, seed=0,
                              keep_failed=True)
    record_dataset(small_env(), settings, progress=False)
    ds = LeRobotDataset("local/rec", root=root)
    assert ds.meta.info.codebase_version.startswith("v3")
    assert ds.num_episodes == 3
    for key in ("observation.state", "observation.environment_state", "observation.force",
                "observation.preference", "action", "annotation.careful", "annotation.preference"):
        assert key in ds.features, key
    assert ds.features["observation.preference"]["names"][:4] == ["stated", "force_limited", "force_threshold",
                                                                  "n_regions"]
    log = load_episode_log(root)
    assert [r["episode_index"] for r in log] == [0, 1, 2]
    assert sum(not r["careful"] for r in log) == 1
    for r in log:
        ep = ds.meta.episodes[r["episode_index"]]
        frame = ds[int(ep["dataset_from_index"])]
        assert bool(frame["annotation.careful"] > 0.5) == r["careful"]
        assert frame["task"] == r["task"] and frame["task"].startswith("Push the T")
        # The user of the episode is recoverable from the data itself (annotation.preference) ...
        pref = Preference.from_vector(frame["annotation.preference"].numpy())
        user = r["user"]["initial"]
        assert pref.force_threshold == pytest.approx(user["force_threshold"], rel=1e-5)
        assert len(pref.regions) == len(user["regions"])
        assert pref.regions[0].center == pytest.approx(tuple(user["regions"][0]["center"]), rel=1e-5)
        # ... and from the stated channel, since this user states it from the start.
        np.testing.assert_allclose(frame["observation.preference"], frame["annotation.preference"])
        assert set(r["metrics"]) >= {"is_success", "coverage", "force_violation_rate", "afford_violation_rate"}
        assert r["length"] == ep["length"]
    # Actions are the expert's at each observation, inside the workspace.
    actions = np.stack([ds[i]["action"].numpy() for i in range(0, len(ds), 7)])
    assert actions.min() >= 0 and actions.max() <= 512


def _episode_arrays(root, repo_id, keys):
    ds = LeRobotDataset(repo_id, root=root)
    return {k: np.stack([ds[i][k].numpy() for i in range(len(ds))]) for k in keys}, ds


def test_action_noise_perturbs_what_is_executed_and_keeps_the_experts_labels(tmp_path):
    base = dict(episodes=1, careless_fraction=0.0, seed=3, keep_failed=True)
    record_dataset(small_env(), RecordSettings(repo_id="local/clean", root=tmp_path / "clean", **base), progress=False)
    record_dataset(small_env(), RecordSettings(repo_id="local/dart", root=tmp_path / "dart", action_noise=5.0,
                                               action_noise_correlation=0.8, **base), progress=False)
    keys = ("observation.state", "action")
    clean, clean_ds = _episode_arrays(tmp_path / "clean", "local/clean", keys)
    dart, dart_ds = _episode_arrays(tmp_path / "dart", "local/dart", (*keys, "annotation.executed_action"))
    assert "annotation.executed_action" not in clean_ds.features  # a noise-free recording's schema is unchanged
    executed, label = dart["annotation.executed_action"], dart["action"]
    # Same reset, same expert: the first label is the noise-free recording's; then the states part ways.
    np.testing.assert_allclose(label[0], clean["action"][0])
    assert not np.allclose(dart["observation.state"][5:], clean["observation.state"][5:len(label)])
    # What was executed is the label plus an AR(1) perturbation of about the requested std, in the workspace.
    delta = executed - label
    assert executed.min() >= 0 and executed.max() <= 512
    assert 2.0 < delta.std() < 10.0
    assert np.corrcoef(delta[:-1, 0], delta[1:, 0])[0, 1] > 0.4
    # The next state follows the executed action, not the label: the agent moves towards the executed target.
    moved = dart["observation.state"][1:] - dart["observation.state"][:-1]
    towards_executed = np.sum(moved * (executed[:-1] - dart["observation.state"][:-1]), axis=1)
    towards_label = np.sum(moved * (label[:-1] - dart["observation.state"][:-1]), axis=1)
    assert towards_executed.mean() > 0 and towards_executed.mean() >= towards_label.mean() - 1e-6
    # Resuming without the noise would mix two kinds of episodes: refused, and the saved episode stays.
    with pytest.raises(ValueError, match="action_noise"):
        record_dataset(small_env(), RecordSettings(repo_id="local/dart", root=tmp_path / "dart", resume=True,
                                                   **(base | {"episodes": 2})), progress=False)
    assert LeRobotDataset("local/dart", root=tmp_path / "dart").num_episodes == 1


def test_prefmem_of_careful_demonstrations_leaves_out_episodes_executed_otherwise(tmp_path):
    """DART's and DAgger's episodes (in a merged dataset, by its episode log's `execution`) hold states
    and forces of other motion than the careful expert's: `only_careful` leaves them out of PrefMem."""
    from lerobot_ragdiff.memory.build import build_memory
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    root = tmp_path / "ds"
    record_dataset(small_env(episode_length=12), RecordSettings(repo_id="local/mix", root=root, episodes=2,
                                                                careless_fraction=0.0, keep_failed=True), progress=False)
    log = load_episode_log(root)
    log[0]["execution"] = {"action_noise": 5.0, "action_noise_correlation": 0.8}
    (root / recording.EPISODE_LOG).write_text("".join(json.dumps(r) + "\n" for r in log))
    policy = RagDiffPolicy.from_pretrained(DEMO_CHECKPOINT).eval()
    memory = build_memory(policy, root, "local/mix", tmp_path / "mem", stride=4, only_careful=True)
    assert {e["episode_index"] for e in memory.entries} == {1}
    log[1]["execution"] = log[0]["execution"]
    (root / recording.EPISODE_LOG).write_text("".join(json.dumps(r) + "\n" for r in log))
    with pytest.raises(ValueError, match="no episode .* the expert executed itself \\(2 ran other actions"):
        build_memory(policy, root, "local/mix", tmp_path / "mem2", stride=4, only_careful=True)
    assert not (tmp_path / "mem2").exists() or not any((tmp_path / "mem2").iterdir())


def test_a_merged_datasets_log_is_written_only_from_complete_logs(tmp_path):
    def dataset(name, episodes, logged):
        (tmp_path / name / "meta").mkdir(parents=True)
        (tmp_path / name / "meta" / "info.json").write_text(json.dumps({"total_episodes": episodes}))
        (tmp_path / name / recording.EPISODE_LOG).write_text(
            "".join(json.dumps({"episode_index": i, "seed": 10 * len(name) + i}) + "\n" for i in range(logged)))
        return tmp_path / name

    a, b, merged = dataset("a", 2, 2), dataset("bb", 1, 1), dataset("merged", 3, 0)
    assert recording.write_merged_log([a, b], merged)
    assert [(r["episode_index"], r["seed"], r["source"]) for r in load_episode_log(merged)] == [
        (0, 10, str(a)), (1, 11, str(a)), (2, 20, str(b))]
    short = dataset("short", 2, 1)  # a log behind its dataset: no log rather than a misnumbered one
    (merged / recording.EPISODE_LOG).unlink()
    assert not recording.write_merged_log([a, short], merged) and not (merged / recording.EPISODE_LOG).exists()
    with pytest.raises(ValueError, match="holds 3 episodes, its sources' logs 2"):
        recording.write_merged_log([a], merged)


def test_dagger_executes_the_policys_rollout_and_labels_it_with_the_expert(tmp_path):
    from lerobot_ragdiff.evaluation import PolicyRunner, run_episode
    from lerobot_ragdiff.env_factory import make_env

    base = dict(episodes=1, careless_fraction=0.0, seed=3)
    record_dataset(small_env(), RecordSettings(repo_id="local/clean", root=tmp_path / "clean", keep_failed=True,
                                               **base), progress=False)
    # keep_failed is not needed: the outcome is the policy's, so every DAgger episode is saved
    record_dataset(small_env(), RecordSettings(repo_id="local/dagger", root=tmp_path / "dagger",
                                               dagger_policy_path=DEMO_CHECKPOINT, **base), progress=False)
    keys = ("observation.state", "action", "annotation.executed_action")
    clean, _ = _episode_arrays(tmp_path / "clean", "local/clean", keys[:2])
    dagger, _ = _episode_arrays(tmp_path / "dagger", "local/dagger", keys)
    # What ran is the policy's own rollout from the same reset and sampling seed ...
    runner = PolicyRunner.from_pretrained(DEMO_CHECKPOINT, small_env(), sampler="dp")
    rollout = []
    run_episode(runner, make_env(small_env()), seed=3, act_hook=lambda obs, a: rollout.append(a) or a)
    np.testing.assert_allclose(dagger["annotation.executed_action"], np.stack(rollout), atol=1e-4)
    # ... and the labels are the expert's: its first is the demonstration's, then it answers the policy's states.
    label, executed = dagger["action"], dagger["annotation.executed_action"]
    np.testing.assert_allclose(label[0], clean["action"][0])
    assert np.linalg.norm(label - executed, axis=1).mean() > 5.0
    record = load_episode_log(tmp_path / "dagger")[0]
    assert record["seed"] == 3 and record["execution"]["dagger_policy_path"] == str(DEMO_CHECKPOINT.resolve())
    # beta = 1: every step executes the expert's action, the label
    record_dataset(small_env(), RecordSettings(repo_id="local/beta1", root=tmp_path / "beta1", dagger_expert_fraction=1.0,
                                               dagger_policy_path=DEMO_CHECKPOINT, **base), progress=False)
    beta1, _ = _episode_arrays(tmp_path / "beta1", "local/beta1", keys)
    np.testing.assert_array_equal(beta1["annotation.executed_action"], beta1["action"])
    # Resuming without the policy would mix two kinds of episodes: refused, and the saved episode stays.
    with pytest.raises(ValueError, match="dagger.policy_path"):
        record_dataset(small_env(), RecordSettings(repo_id="local/dagger", root=tmp_path / "dagger", resume=True,
                                                   **(base | {"episodes": 2})), progress=False)
    # ... and so would resuming it with another beta
    with pytest.raises(ValueError, match="dagger_expert_fraction"):
        record_dataset(small_env(), RecordSettings(repo_id="local/dagger", root=tmp_path / "dagger", resume=True,
                                                   dagger_policy_path=DEMO_CHECKPOINT, dagger_expert_fraction=0.5,
                                                   **(base | {"episodes": 2})), progress=False)
    assert LeRobotDataset("local/dagger", root=tmp_path / "dagger").num_episodes == 1


def test_dagger_settings_and_an_expert_that_cannot_relabel(tmp_path):
    from gym_caregiving.env_config import CaregivingEnvConfig

    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(ValueError, match="dagger_expert_fraction"):
            RecordSettings(repo_id="a/b", dagger_policy_path=DEMO_CHECKPOINT, dagger_expert_fraction=bad)
    with pytest.raises(FileNotFoundError, match="not a policy checkpoint"):
        RecordSettings(repo_id="a/b", dagger_policy_path=tmp_path)
    with pytest.raises(TypeError, match="relabel"):
        recording.expert_factory(CaregivingEnvConfig(task="Serving-v0", obs_type="environment_state_agent_pos"), relabel=True)


def test_pixels_are_recorded_as_images(tmp_path):
    root = tmp_path / "px"
    settings = RecordSettings(repo_id="local/px", root=root, episodes=1, careless_fraction=0.0, keep_failed=True)
    record_dataset(small_env(obs_type="pixels_agent_pos", episode_length=8), settings, progress=False)
    ds = LeRobotDataset("local/px", root=root)
    assert ds.features["observation.image"]["dtype"] == "image"
    item = ds[0]
    assert tuple(item["observation.image"].shape) == (3, 96, 96)
    assert "observation.environment_state" not in ds.features
    assert not (root / "videos").exists()


def test_resuming_with_other_features_is_refused_and_keeps_the_episodes(tmp_path):
    root = tmp_path / "ds"
    settings = RecordSettings(repo_id="local/rec", root=root, episodes=1, seed=0, keep_failed=True)
    record_dataset(small_env(episode_length=5), settings, progress=False)
    settings.episodes, settings.resume = 2, True
    with pytest.raises(ValueError, match=r"observation.environment_state is float32 \(16,\) in the dataset, "
                                         r"float32 \(30,\) here"):  # the region slots appended to the state
        record_dataset(small_env(episode_length=5, include_regions_in_state=True), settings, progress=False)
    with pytest.raises(ValueError, match="observation.environment_state is in the dataset, not in this recording; "
                                         "observation.image is not in the dataset"):
        record_dataset(small_env(episode_length=5, obs_type="pixels_agent_pos"), settings, progress=False)
    assert LeRobotDataset("local/rec", root=root).num_episodes == 1


def test_failure_mid_run_leaves_saved_episodes_readable_and_resume_completes(tmp_path, monkeypatch):
    root = tmp_path / "crash"
    env_cfg = small_env(episode_length=15)
    settings = RecordSettings(repo_id="local/crash", root=root, episodes=4, careless_fraction=0.5, seed=3,
                              keep_failed=True)
    real_factory = recording.expert_factory(env_cfg)
    calls = {"n": 0}

    class Exploding:
        def __init__(self, expert, explode):
            self.expert, self.explode, self.steps = expert, explode, 0

        def reset(self, obs, info):
            self.expert.reset(obs, info)

        def act(self, obs, info):
            self.steps += 1
            if self.explode and self.steps == 5:
                raise RuntimeError("simulated crash")
            return self.expert.act(obs, info)

    def factory(env, careful, rng):
        calls["n"] += 1
        return Exploding(real_factory(env, careful, rng), explode=calls["n"] == 3)

    monkeypatch.setattr(recording, "expert_factory", lambda cfg, relabel=False: factory)
    with pytest.raises(RuntimeError, match="simulated crash"):
        record_dataset(env_cfg, settings, progress=False)
    ds = LeRobotDataset("local/crash", root=root)
    assert ds.num_episodes == 2 and len(ds) == 30
    assert len(load_episode_log(root)) == 2
    with pytest.raises(FileExistsError, match="resume"):
        record_dataset(env_cfg, settings, progress=False)

    monkeypatch.setattr(recording, "expert_factory", lambda cfg, relabel=False: real_factory)
    settings.resume = True
    record_dataset(env_cfg, settings, progress=False)
    ds = LeRobotDataset("local/crash", root=root)
    log = load_episode_log(root)
    assert ds.num_episodes == 4 and [r["episode_index"] for r in log] == [0, 1, 2, 3]
    assert [r["seed"] for r in log] == [3, 4, 5, 6]  # attempt 2 crashed; the next attempt uses the next seed
    assert [not r["careful"] for r in log] == list(careless_slots(4, 0.5, 3))
    assert ds[len(ds) - 1]["episode_index"] == 3


def test_failed_episodes_are_dropped_unless_kept(tmp_path):
    # 5 steps cannot solve PushT: without keep_failed every attempt is dropped.
    settings = RecordSettings(repo_id="local/f", root=tmp_path / "f", episodes=1, max_attempts=2)
    with pytest.raises(RuntimeError, match="keep_failed"):
        record_dataset(small_env(episode_length=5), settings, progress=False)
    assert load_episode_log(tmp_path / "f") == []


def test_settings_and_interface_errors(tmp_path):
    with pytest.raises(ValueError, match="careless_fraction"):
        RecordSettings(repo_id="a/b", careless_fraction=1.5)
    with pytest.raises(ValueError, match="episodes"):
        RecordSettings(repo_id="a/b", episodes=0)
    with pytest.raises(ValueError, match="repo_id"):
        RecordSettings(repo_id="nodash")
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="action_noise"):
            RecordSettings(repo_id="a/b", action_noise=bad)
    with pytest.raises(ValueError, match="action_noise_correlation"):
        RecordSettings(repo_id="a/b", action_noise=1.0, action_noise_correlation=1.0)

    class NoExpert:
        package_name = "json"  # a module without make_expert

    with pytest.raises(TypeError, match="make_expert"):
        recording.expert_factory(NoExpert())
    mask = careless_slots(10, 0.3, 0)
    assert mask.sum() == 3 and np.array_equal(mask, careless_slots(10, 0.3, 0))


@pytest.mark.slow
def test_record_cli(tmp_path):
    """`lerobot-ragdiff-record` end to end (LeRobot-style flags, summary, episode log)."""
    root = tmp_path / "cli"
    proc = run_cli([str(VENV_BIN / "lerobot-ragdiff-record"), "--env.type=pusht_constrained",
                    "--env.obs_type=environment_state_agent_pos", "--env.episode_length=30",
                    "--env.force_threshold=6000", "--env.regions=[{shape: circle, center: [100, 420], radius: 30}]",
                    "--episodes=2", "--careless_fraction=0.5", "--seed=1", "--keep_failed=true",
                    "--dataset.repo_id=local/cli", f"--dataset.root={root}"], cwd=Path(__file__).parent.parent)
    assert "Recorded 2 episodes" in proc.stdout
    log = [json.loads(line) for line in (root / "meta" / "ragdiff_episodes.jsonl").read_text().splitlines()]
    assert len(log) == 2 and {r["careful"] for r in log} == {True, False}
    assert all(r["user"]["initial"]["force_threshold"] == 6000 for r in log)
    assert math.isclose(log[0]["user"]["initial"]["regions"][0]["radius"], 30)


@pytest.mark.slow
def test_record_cli_killed_mid_run_keeps_saved_episodes(tmp_path):
    """A hard kill (SIGKILL) mid-episode: every episode saved before it stays readable (checkpoint_every=1)."""
    import os
    import signal
    import subprocess
    import time

    root = tmp_path / "killed"
    args = [str(VENV_BIN / "lerobot-ragdiff-record"), "--env.type=pusht_constrained",
            "--env.obs_type=environment_state_agent_pos", "--env.episode_length=25", "--episodes=50",
            "--keep_failed=true", "--dataset.repo_id=local/killed", f"--dataset.root={root}"]
    proc = subprocess.Popen(args, env=dict(os.environ, HF_HUB_OFFLINE="1"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    log = root / "meta" / "ragdiff_episodes.jsonl"
    deadline = time.time() + 120
    try:
        while time.time() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 2):
            time.sleep(0.2)
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    recording.repair_dataset(root)  # a no-op unless the kill landed while an episode was being written
    n_logged = len(load_episode_log(root))
    assert n_logged >= 2
    ds = LeRobotDataset("local/killed", root=root)
    assert ds.num_episodes >= 2 and abs(ds.num_episodes - n_logged) <= 1
    assert len(ds) == sum(ds.meta.episodes[i]["length"] for i in range(ds.num_episodes))
    _ = ds[len(ds) - 1]


def test_repair_handles_metadata_ahead_of_the_episode_rows(tmp_path):
    # A kill after info.json counted a third episode but before its metadata row was flushed: every
    # file is readable, the dataset is inconsistent. Repair goes back to the last checkpoint.
    import shutil

    root = tmp_path / "ahead"
    env_cfg = small_env(episode_length=10)
    settings = RecordSettings(repo_id="local/ahead", root=root, episodes=2, careless_fraction=0.0, keep_failed=True)
    record_dataset(env_cfg, settings, progress=False)
    two = tmp_path / "checkpoint_at_two"
    shutil.copytree(root / recording.CHECKPOINT_DIR, two)
    settings.episodes, settings.resume = 3, True
    record_dataset(env_cfg, settings, progress=False)
    shutil.rmtree(root / recording.CHECKPOINT_DIR)
    shutil.copytree(two, root / recording.CHECKPOINT_DIR)
    (root / "meta" / "episodes" / "chunk-000" / "file-002.parquet").unlink()
    assert recording.repair_dataset(root)
    assert not recording.repair_dataset(root)
    ds = LeRobotDataset("local/ahead", root=root)
    assert ds.num_episodes == 2 and len(ds) == sum(ds.meta.episodes[i]["length"] for i in range(2))
    assert not (root / "data" / "chunk-000" / "file-002.parquet").exists()


def test_repair_removes_the_frames_of_an_episode_never_counted(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / "orphan"
    settings = RecordSettings(repo_id="local/orphan", root=root, episodes=2, careless_fraction=0.0, keep_failed=True)
    record_dataset(small_env(episode_length=10), settings, progress=False)
    data = root / "data" / "chunk-000"
    table = pq.read_table(data / "file-001.parquet")
    table = table.set_column(table.schema.get_field_index("episode_index"), "episode_index",
                             pa.array([2] * len(table), type=table.schema.field("episode_index").type))
    pq.write_table(table, data / "file-002.parquet")  # frames written, the episode never counted
    assert recording.repair_dataset(root)
    ds = LeRobotDataset("local/orphan", root=root)
    assert ds.num_episodes == 2 and len(ds) == sum(ds.meta.episodes[i]["length"] for i in range(2))
    assert not (data / "file-002.parquet").exists() and (data / "file-001.parquet").exists()


def test_repair_restores_the_last_checkpoint(tmp_path):
    root = tmp_path / "rep"
    env_cfg = small_env(episode_length=10)
    settings = RecordSettings(repo_id="local/rep", root=root, episodes=2, careless_fraction=0.0, keep_failed=True)
    record_dataset(env_cfg, settings, progress=False)
    assert not recording.repair_dataset(root)
    # Simulate a kill while a third episode was being written: a footer-less parquet file and metadata
    # that already counts the episode.
    (root / "data" / "chunk-000" / "file-002.parquet").write_bytes(b"PAR1 half-written")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_episodes"] += 1
    (root / "meta" / "info.json").write_text(json.dumps(info))
    assert recording.repair_dataset(root)
    ds = LeRobotDataset("local/rep", root=root)
    assert ds.num_episodes == 2 and not (root / "data" / "chunk-000" / "file-002.parquet").exists()
    settings.episodes, settings.resume = 3, True
    record_dataset(env_cfg, settings, progress=False)
    assert LeRobotDataset("local/rep", root=root).num_episodes == 3


def test_repair_restores_a_half_written_tasks_file(tmp_path):
    # A kill while LeRobot rewrote meta/tasks.parquet for a new task (the fresh-clone run that found it:
    # LeRobotDataset then failed reading it). Repair puts back the last checkpoint's copy.
    root = tmp_path / "tasks"
    settings = RecordSettings(repo_id="local/tasks", root=root, episodes=2, careless_fraction=0.0, keep_failed=True)
    record_dataset(small_env(episode_length=10), settings, progress=False)
    tasks = root / "meta" / "tasks.parquet"
    saved = tasks.read_bytes()
    tasks.write_bytes(saved[: len(saved) // 2])  # no footer
    assert recording.repair_dataset(root)
    assert tasks.read_bytes() == saved
    ds = LeRobotDataset("local/tasks", root=root)
    assert ds.num_episodes == 2 and len(ds) == sum(ds.meta.episodes[i]["length"] for i in range(2))


def test_make_env_names_a_missing_package_or_an_unregistered_id():
    import gymnasium as gym
    from types import SimpleNamespace

    from lerobot_ragdiff.env_factory import make_env

    missing = SimpleNamespace(type="nope", package_name="gym_no_such_package", gym_id="gym_no_such_package/X-v0",
                              gym_kwargs={})
    with pytest.raises(ModuleNotFoundError, match="'gym_no_such_package' for env type 'nope' is not installed"):
        make_env(missing)
    unregistered = SimpleNamespace(type="pusht_constrained", package_name="gym_pusht_constrained",
                                   gym_id="gym_pusht_constrained/NoSuchTask-v0", gym_kwargs={})
    with pytest.raises(gym.error.NameNotFound, match="did not register 'gym_pusht_constrained/NoSuchTask-v0'"):
        make_env(unregistered)
    env = make_env(small_env(), render=True)
    assert env.render_mode == "rgb_array"
    env.close()
