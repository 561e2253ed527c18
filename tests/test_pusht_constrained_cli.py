"""End-to-end (slow, launches the CLIs): record constrained-PushT demonstrations with
`lerobot-ragdiff-record`, train a few steps of `lerobot-train --policy.type=ragdiff` on them, and run
`lerobot-eval --env.type=pusht_constrained` with the checkpoint."""

import json

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from conftest import EVAL_RECORDING, TINY_POLICY_FLAGS, VENV_BIN, run_cli

TRAIN_FLAGS = ["--steps=3", "--batch_size=4", "--save_freq=3", "--log_freq=1", "--env_eval_freq=0",
               "--num_workers=0", "--trackio.enable=false"]


@pytest.fixture(scope="module")
def constrained_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pc") / "pusht_constrained"
    run_cli([str(VENV_BIN / "lerobot-ragdiff-record"), "--env.type=pusht_constrained",
             "--env.obs_type=environment_state_agent_pos", "--env.episode_length=40", "--episodes=2",
             "--careless_fraction=0.5", "--seed=0", "--keep_failed=true",
             "--dataset.repo_id=local/pusht_constrained", f"--dataset.root={root}"], cwd=root.parent)
    return "local/pusht_constrained", root


@pytest.fixture(scope="module")
def constrained_checkpoint(constrained_dataset, tmp_path_factory):
    repo_id, root = constrained_dataset
    out = tmp_path_factory.mktemp("train_pc") / "run"
    run_cli([str(VENV_BIN / "lerobot-train"), f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
             *TINY_POLICY_FLAGS, *TRAIN_FLAGS, f"--output_dir={out}"], cwd=root.parent)
    return out / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.slow
def test_recorded_dataset_trains_ragdiff(constrained_dataset, constrained_checkpoint):
    repo_id, root = constrained_dataset
    ds = LeRobotDataset(repo_id, root=root)
    assert ds.num_episodes == 2 and "observation.force" in ds.features
    assert (constrained_checkpoint / "model.safetensors").is_file()
    cfg = json.loads((constrained_checkpoint / "config.json").read_text())
    assert cfg["type"] == "ragdiff"


@pytest.mark.slow
def test_lerobot_eval_on_pusht_constrained(constrained_checkpoint, tmp_path):
    out = tmp_path / "eval"
    run_cli([str(VENV_BIN / "lerobot-eval"), f"--policy.path={constrained_checkpoint}",
             "--env.type=pusht_constrained", "--env.obs_type=environment_state_agent_pos",
             "--env.episode_length=10", "--env.force_threshold=6000",
             "--env.regions=[{shape: circle, center: [120, 400], radius: 35}]",
             "--eval.n_episodes=1", "--eval.batch_size=1", EVAL_RECORDING, "--policy.device=cpu",
             f"--output_dir={out}"],
            cwd=tmp_path)
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    episode = info["per_task"][0]["metrics"]["per_episode"][0]
    metrics = episode["metrics"]  # the env's figures at the episode's end, as lerobot-eval records them
    assert {"force_violation_rate", "afford_violation_rate", "coverage"} <= set(metrics)
