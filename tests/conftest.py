"""Shared fixtures: offline settings and a tiny LeRobotDataset recorded from LeRobot's own gym_pusht."""

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
import torch

from lerobot_ragdiff.smoke_data import record_gym_pusht

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# `make test` runs two pytest workers on two cores: a second torch (OpenMP) thread per worker or per CLI
# it launches only oversubscribes them, and spinning threads then stall (beside a training, an h_phi fit
# ran 10 times slower on two threads than on one). The tests that check thread settings set their own.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)

VENV_BIN = Path(sys.executable).parent
# LeRobot 0.7's `lerobot-eval` renders videos from an RGB observation unless it records the rollouts as a
# dataset instead, and most of the tests' envs are state-only.
EVAL_RECORDING = "--eval.recording=true"

# A model small enough for CPU tests, as LeRobot CLI flags.
TINY_POLICY_FLAGS = [
    "--policy.type=ragdiff",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.pretrained_backbone_weights=null",
    "--policy.d_model=32",
    "--policy.n_layers=1",
    "--policy.n_heads=2",
    "--policy.dim_feedforward=64",
    "--policy.horizon=8",
    "--policy.n_action_steps=4",
    "--policy.n_obs_steps=2",
    "--policy.drop_n_last_frames=3",
    "--policy.num_inference_steps=5",
]


def _text(partial: bytes | str | None) -> str:
    """What TimeoutExpired kept of a stream (bytes, even for a text-mode Popen)."""
    if isinstance(partial, bytes):
        return partial.decode(errors="replace")
    return partial or ""


def _kill_process_tree(popen: subprocess.Popen) -> None:
    """SIGKILL the command, its process group and every descendant. torchrun starts its ranks in
    sessions of their own, so killing the launcher's group alone leaves them running and holding the
    output pipes open."""
    try:
        descendants = psutil.Process(popen.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        descendants = []
    with contextlib.suppress(ProcessLookupError):
        os.killpg(popen.pid, signal.SIGKILL)
    for proc in descendants:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
    psutil.wait_procs(descendants, timeout=10)


def run_cli(args: list[str], cwd: Path, timeout: int = 600,
            extra_env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1", **(extra_env or {}))
    # A session of its own, so a timeout can kill the command's process group with it.
    with subprocess.Popen(args, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as popen:
        try:
            stdout, stderr = popen.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            _kill_process_tree(popen)
            try:
                stdout, stderr = popen.communicate(timeout=30)
            except subprocess.TimeoutExpired as still_open:  # a process outside the tree holds a pipe
                stdout, stderr = (_text(still_open.stdout), _text(still_open.stderr))
                popen.stdout.close()
                popen.stderr.close()
                popen.wait()
            # Say where it hung: the tail of what the command printed before it was killed.
            raise AssertionError(f"{' '.join(args)} timed out after {timeout} s\n--- stdout ---\n{stdout[-6000:]}"
                                 f"\n--- stderr ---\n{stderr[-6000:]}") from None
    proc = subprocess.CompletedProcess(args, popen.returncode, stdout, stderr)
    if proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(args)} exited {proc.returncode}\n--- stdout ---\n{proc.stdout[-4000:]}"
            f"\n--- stderr ---\n{proc.stderr[-6000:]}"
        )
    return proc


# `lerobot-eval`'s own entry point (what the console script runs), called once per argument list.
_EVAL_MANY = """
import json, sys
from lerobot.scripts.lerobot_eval import main
for argv in json.loads(sys.argv[1]):
    sys.argv = ["lerobot-eval", *argv]
    main()
"""


def run_lerobot_eval_many(runs: list[list[str]], cwd: Path) -> subprocess.CompletedProcess:
    """`lerobot-eval <args>` for each argument list, in one process: LeRobot's import (tens of seconds on
    this VM) is paid once rather than per run."""
    return run_cli([sys.executable, "-c", _EVAL_MANY, json.dumps(runs)], cwd=cwd)


def tiny_env_state_policy(env_dim: int, env_max: float, force_max: float | None = None, **guidance):
    """A 1-layer RagDiff policy over state (3) and environment state (env_dim, MIN_MAX in [0, env_max]),
    with a force head on `observation.force` (MIN_MAX in [0, force_max]) when force_max is given, and
    `guidance` set on its config (validated); returns (config, policy)."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (3,)),
              "observation.environment_state": PolicyFeature(FeatureType.ENV, (env_dim,))}
    stats = {"observation.environment_state": {"min": torch.zeros(env_dim), "max": torch.ones(env_dim) * env_max},
             "observation.state": {"min": torch.zeros(3), "max": torch.ones(3)},
             "action": {"min": torch.zeros(4), "max": torch.ones(4)}}
    if force_max is not None:
        inputs["observation.force"] = PolicyFeature(FeatureType.STATE, (1,))
        stats["observation.force"] = {"min": torch.zeros(1), "max": torch.full((1,), force_max)}
    cfg = RagDiffConfig(
        device="cpu", d_model=16, n_layers=1, n_heads=2, dim_feedforward=32, horizon=8, n_action_steps=4,
        pretrained_backbone_weights=None, crop_shape=None, input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    for name, value in guidance.items():
        setattr(cfg.guidance, name, value)
    cfg.guidance.validate()
    return cfg, RagDiffPolicy(cfg, dataset_stats=stats)


def tiny_dataset_policy_config(repo_id: str, root: Path, **overrides):
    """The dataset at `root` and a 1-layer RagDiffConfig over its features (`overrides` set on it)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_ragdiff.configuration_ragdiff import RagDiffConfig

    ds = LeRobotDataset(repo_id, root=root)
    features = dataset_to_policy_features(ds.meta.features)
    settings = dict(device="cpu", d_model=32, n_layers=1, n_heads=2, dim_feedforward=64, horizon=8,
                    n_action_steps=4, num_inference_steps=5, pretrained_backbone_weights=None,
                    input_features={k: f for k, f in features.items() if k != "action"},
                    output_features={"action": features["action"]})
    return ds, RagDiffConfig(**(settings | overrides))


@pytest.fixture(scope="session")
def pusht_dataset(tmp_path_factory) -> tuple[str, Path]:
    root = tmp_path_factory.mktemp("datasets") / "pusht_tiny"
    repo_id = "local/pusht_tiny"
    record_gym_pusht(root, repo_id)
    return repo_id, root
