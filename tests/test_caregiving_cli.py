"""The caregiving suite through the project's and LeRobot's CLIs: recording expert demonstrations with
the recorder, and `lerobot-eval --env.type=caregiving` running a tiny ragdiff checkpoint on every task."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import gym_caregiving
from gym_caregiving import TASKS
from gym_caregiving.env_config import CaregivingEnvConfig

from conftest import EVAL_RECORDING, VENV_BIN, run_cli, run_lerobot_eval_many


def expert_stats(task: str, obs_type: str, seeds=(0, 1)) -> dict[str, dict[str, torch.Tensor]]:
    """Dataset-style statistics of expert rollouts (what a recorded dataset's stats would hold)."""
    env = gym.make(f"gym_caregiving/{task}", obs_type=obs_type, disable_env_checker=True)
    cols: dict[str, list] = {}
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        expert = gym_caregiving.make_expert(env, careful=True, rng=np.random.default_rng(seed))
        expert.reset(obs, info)
        for _ in range(30):
            a = expert.act(obs, info)
            cols.setdefault("action", []).append(a)
            for k, ds_key in (("agent_pos", "observation.state"), ("environment_state", "observation.environment_state"),
                              ("force", "observation.force")):
                cols.setdefault(ds_key, []).append(obs[k])
            for cam in ("scene", "wrist") if "pixels" in obs else ():
                cols.setdefault(f"observation.images.{cam}", []).append(obs["pixels"][cam].transpose(2, 0, 1) / 255.0)
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
    env.close()
    stats = {}
    for k, v in cols.items():
        x = np.asarray(v, dtype=np.float64)
        axes = (0, 2, 3) if x.ndim == 4 else (0,)
        keep = x.ndim == 4
        stats[k] = {name: torch.as_tensor(fn(x, axis=axes, keepdims=keep)[0] if keep else fn(x, axis=axes),
                                          dtype=torch.float32)
                    for name, fn in (("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max))}
        stats[k]["std"] = torch.clamp(stats[k]["std"], min=1e-3)
    return stats


def tiny_checkpoint(task: str, obs_type: str, out):
    from lerobot.envs.utils import env_to_policy_features

    from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
    from lerobot_ragdiff.processor_ragdiff import make_ragdiff_pre_post_processors

    features = env_to_policy_features(CaregivingEnvConfig(task=task, obs_type=obs_type))
    config = RagDiffConfig(
        device="cpu", d_model=32, n_layers=1, n_heads=2, dim_feedforward=64, horizon=8, n_action_steps=4,
        n_obs_steps=2, num_inference_steps=3, pretrained_backbone_weights=None, crop_shape=None,
        input_features={k: f for k, f in features.items() if k != "action"},
        output_features={"action": features["action"]},
    )
    stats = expert_stats(task, obs_type)
    policy = RagDiffPolicy(config, dataset_stats=stats)
    pre, post = make_ragdiff_pre_post_processors(config, dataset_stats=stats)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def test_recorder_writes_caregiving_demonstrations(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_ragdiff.recording import RecordSettings, load_episode_log, record_dataset

    root = tmp_path / "ds"
    cfg = CaregivingEnvConfig(task="DrinkFetching-v0", obs_type="environment_state_agent_pos")
    settings = RecordSettings(repo_id="local/drinks", root=root, episodes=2, careless_fraction=0.5, seed=0,
                              keep_failed=True)
    record_dataset(cfg, settings, progress=False)
    ds = LeRobotDataset("local/drinks", root=root)
    assert ds.num_episodes == 2
    for key in ("observation.state", "observation.environment_state", "observation.force",
                "observation.preference", "action", "annotation.careful", "annotation.preference"):
        assert key in ds.features, key
    assert ds.features["observation.preference"]["names"][:2] == ["stated", "force_threshold"]
    assert ds.features["action"]["names"] == ["tcp_x", "tcp_y", "tcp_z", "gripper"]
    log = load_episode_log(root)
    assert sorted(r["careful"] for r in log) == [False, True]
    for r in log:
        frame = ds[int(ds.meta.episodes[r["episode_index"]]["dataset_from_index"])]
        assert frame["task"] == r["task"] == r["user"]["instruction"]  # the language instruction
        assert int(frame["annotation.preference"][14]) == r["user"]["choice"]
        assert set(r["metrics"]) >= {"is_success", "force_violation_rate", "afford_violation_rate"}


def test_recorder_keeps_the_expert_holding_after_success(tmp_path):
    from lerobot_ragdiff.recording import RecordSettings, load_episode_log, record_dataset

    cfg = CaregivingEnvConfig(task="MedicineHandover-v0", obs_type="environment_state_agent_pos")
    logs = {}
    for extra in (0, 7):
        root = tmp_path / f"ds{extra}"
        record_dataset(cfg, RecordSettings(repo_id="local/handover", root=root, episodes=1, careless_fraction=0.0,
                                           frames_after_success=extra), progress=False)
        logs[extra] = load_episode_log(root)[0]
    assert logs[0]["metrics"]["is_success"] and logs[7]["metrics"] == logs[0]["metrics"]
    assert logs[7]["length"] == logs[0]["length"] + 7
    with pytest.raises(ValueError, match="frames_after_success"):
        RecordSettings(repo_id="local/handover", frames_after_success=-1)


@pytest.mark.slow
def test_recorder_cli_with_cameras(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "bb"
    run_cli([str(VENV_BIN / "lerobot-ragdiff-record"), "--env.type=caregiving", "--env.task=BedBathing-v0",
             "--env.episode_length=6", "--episodes=1", "--keep_failed=true", "--careless_fraction=0",
             "--dataset.repo_id=local/bb", f"--dataset.root={root}"], cwd=tmp_path)
    ds = LeRobotDataset("local/bb", root=root)
    assert ds.features["observation.images.scene"]["dtype"] == "image"
    assert tuple(ds[0]["observation.images.wrist"].shape) == (3, 96, 96)


def _eval_obs_type(task: str) -> str:
    return "pixels_agent_pos" if task == "BedBathing-v0" else "environment_state_agent_pos"


@pytest.fixture(scope="module")
def evaluated_tasks(tmp_path_factory):
    """`lerobot-eval --env.type=caregiving` on a tiny checkpoint of every task, all in one process."""
    root = tmp_path_factory.mktemp("caregiving_eval")
    runs = []
    for task in TASKS:
        ckpt = tiny_checkpoint(task, _eval_obs_type(task), root / task / "ckpt")
        runs.append([f"--policy.path={ckpt}", "--env.type=caregiving", f"--env.task={task}",
                     f"--env.obs_type={_eval_obs_type(task)}", "--env.episode_length=6", "--eval.n_episodes=1",
                     "--eval.batch_size=1", EVAL_RECORDING, "--policy.device=cpu",
                     f"--output_dir={root / task / 'eval'}"])
    run_lerobot_eval_many(runs, cwd=root)
    return root


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_lerobot_eval_runs_a_tiny_ragdiff_checkpoint(task, evaluated_tasks):
    info = json.loads((evaluated_tasks / task / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
