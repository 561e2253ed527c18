"""Behaviour pinned across refactors: what the shipped demo checkpoint and memory do, recorded once.

Two records in `tests/pinned/`, checked here (PushT), in test_pinned_caregiving.py and in
test_pinned_demo.py (three files, so that pytest's workers run them side by side):
- `chunks.safetensors`: the actions every sampler mode executes in the first steps of seeded
  constrained-PushT episodes, driven by LeRobot's own `lerobot-eval` rollout (its env factory, env and
  policy processors, `select_action`), so the record does not depend on the project's episode loop;
- `demo_results.json`: `make demo`'s `results.json` (every number it reports) on the same assets.

A refactor that changes no behaviour keeps both. The tolerance is float noise: the sampler's value
gradients go through autograd, whose reduction order may change when code moves between modules, and a
guided chunk feeds back through the simulator, so a difference of a few ulps in one action may grow over
the following steps; 1e-4 relative on actions in pixels (0-512) is far below anything a behaviour change
makes. `python tests/test_pinned_behaviour.py --record` rewrites the records: only do so for a change
meant to alter behaviour, and say so in its commit.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

PINNED = Path(__file__).resolve().parent / "pinned"
ASSETS = Path(__file__).resolve().parents[1] / "lerobot_ragdiff" / "demo_assets"
MODES = ("dp", "cg", "sr", "iatten", "value", "ragdiff", "ragdiff_guard")
SEEDS = (100, 101)
STEPS = 40  # five chunks of n_action_steps 8
# A low force limit and a region on the first seed's path, so that every guidance term acts within STEPS.
ENV_SETTINGS = {"force_threshold": 2000.0, "regions": [{"shape": "circle", "center": [190.0, 385.0], "radius": 35.0}]}
ACTION_RTOL, ACTION_ATOL = 1e-4, 1e-3  # pixels
DEMO_RTOL, DEMO_ATOL = 1e-6, 1e-9

# Tiny caregiving checkpoints (untrained, seeded weights, saved with their processors and a memory of
# three expert demonstrations) that exercise what PushT's does not: the contact force model g_phi, the
# step force model h_phi and its replanning and per-step guard, the tier and drink-choice goal rules.
# Their guidance is each task's benchmark recipe with I-Atten switched on.
CAREGIVING_PINS = {
    "BedBathing-v0": {
        "policy": {"force_model": "contact", "force_position_dims": [0, 1, 2], "step_force_model": True},
        "guidance": {"attn_scale": 1.0, "value_scale": 0.3, "lambda_afford": 3000.0, "force_floor": 5.0,
                     "value_term_weights": {"force": 0.15}, "replan_on_force": True,
                     "replan_on_predicted_force": True, "guard_each_step": True, "guard_iters": 12}},
    "ShelfCleaning-v0": {
        "policy": {"force_model": "contact", "force_position_dims": [0, 1, 2], "force_anchor_dims": [0, 1, 2]},
        "guidance": {"attn_scale": 1.0, "value_scale": 0.3, "lambda_afford": 3000.0, "force_floor": 5.0,
                     "value_term_weights": {"force": 0.5}, "value_schedule": "constant"}},
    "DrinkFetching-v0": {
        "policy": {},
        "guidance": {"attn_scale": 1.0, "value_scale": 1.5, "lambda_goal": 3000.0, "value_schedule": "constant",
                     "choice_targets": {"0": [0, 1, 2], "1": [3, 4, 5]}, "choice_done": {"0": 6, "1": 7}}},
}
CAREGIVING_SEEDS = (0, 1)
CAREGIVING_STEPS = 32


def _pusht_env_config():
    from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig, RegionConfig

    return PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos", episode_length=STEPS,
                                     force_threshold=ENV_SETTINGS["force_threshold"],
                                     regions=[RegionConfig(**r) for r in ENV_SETTINGS["regions"]])


def _caregiving_env_config(task: str):
    from gym_caregiving.env_config import CaregivingEnvConfig

    return CaregivingEnvConfig(task=task, obs_type="environment_state_agent_pos", episode_length=CAREGIVING_STEPS)


def _rollout_actions(mode: str, memory: Path, checkpoint: Path = ASSETS / "checkpoint", env_cfg=None,
                     seeds=SEEDS, steps: int = STEPS, guidance: dict | None = None) -> np.ndarray:
    """(len(seeds), steps, action_dim) actions from `lerobot-eval`'s rollout of `mode`."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.sampler = mode
    config.memory.path = str(memory)
    for name, value in (guidance or {}).items():
        setattr(config.guidance, name, value)
    config.__post_init__()
    policy = RagDiffPolicy.from_pretrained(checkpoint, config=config).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    env_cfg = env_cfg or _pusht_env_config()
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    envs = make_env(env_cfg, n_envs=1, use_async_envs=False)
    (env,) = (e for suite in envs.values() for e in suite.values())
    actions = []
    try:
        for seed in seeds:
            torch.manual_seed(seed)
            policy.reset()
            out = rollout(env, policy, env_pre, env_post, pre, post, seeds=[seed])
            actions.append(out["action"][0, :steps].numpy())
    finally:
        env.close()
    return np.stack(actions)


def _pusht_rollouts(tmp: Path) -> dict[str, np.ndarray]:
    """PushT's rollouts under every mode, keyed by mode."""
    torch.set_num_threads(1)
    out = {}
    for mode in MODES:
        memory = tmp / f"prefmem_{mode}"  # a copy: statements may update a memory
        shutil.copytree(ASSETS / "prefmem", memory)
        out[mode] = _rollout_actions(mode, memory)
    return out


def _caregiving_rollouts(tmp: Path) -> dict[str, np.ndarray]:
    """Each caregiving pin's rollouts under every mode but CG, keyed by task/mode."""
    torch.set_num_threads(1)
    out = {}
    for task, spec in CAREGIVING_PINS.items():
        for mode in MODES:
            if mode == "cg":  # no classifier: these checkpoints have no training-time constraint
                continue
            memory = tmp / task / f"prefmem_{mode}"
            shutil.copytree(PINNED / "caregiving" / task / "prefmem", memory)
            out[f"{task}/{mode}"] = _rollout_actions(
                mode, memory, PINNED / "caregiving" / task / "policy", _caregiving_env_config(task),
                CAREGIVING_SEEDS, CAREGIVING_STEPS, spec["guidance"])
    return out


def _all_rollouts(tmp: Path) -> dict[str, np.ndarray]:
    return _pusht_rollouts(tmp) | _caregiving_rollouts(tmp)


def assert_pinned_actions(got: dict[str, np.ndarray]) -> None:
    from safetensors.numpy import load_file

    pinned = load_file(PINNED / "chunks.safetensors")
    for key, actions in got.items():
        np.testing.assert_allclose(actions, pinned[key], rtol=ACTION_RTOL, atol=ACTION_ATOL,
                                   err_msg=f"{key!r} changed its actions")


def _demo_results(tmp: Path) -> dict:
    subprocess.run([sys.executable, "-m", "lerobot_ragdiff.scripts.demo", f"--output_dir={tmp / 'demo'}"],
                   check=True, capture_output=True, text=True, timeout=900)
    results = json.loads((tmp / "demo" / "results.json").read_text())
    results.pop("seconds")
    return results


def _assert_close(pinned, got, path: str = "") -> None:
    if isinstance(pinned, dict):
        assert isinstance(got, dict) and set(got) == set(pinned), f"{path}: keys {sorted(got)} != {sorted(pinned)}"
        for key in pinned:
            _assert_close(pinned[key], got[key], f"{path}.{key}")
    elif isinstance(pinned, list):
        assert isinstance(got, list) and len(got) == len(pinned), f"{path}: length {len(got)} != {len(pinned)}"
        for i, (a, b) in enumerate(zip(pinned, got, strict=True)):
            _assert_close(a, b, f"{path}[{i}]")
    elif isinstance(pinned, float) and not isinstance(got, bool):
        assert got == pytest.approx(pinned, rel=DEMO_RTOL, abs=DEMO_ATOL, nan_ok=True), f"{path}: {got} != {pinned}"
    else:
        assert got == pinned, f"{path}: {got!r} != {pinned!r}"


def test_every_sampler_mode_executes_the_pinned_actions_on_pusht(tmp_path):
    assert_pinned_actions(_pusht_rollouts(tmp_path))


def _record() -> None:
    import tempfile

    from safetensors.numpy import save_file

    PINNED.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        rollouts = _all_rollouts(Path(tmp))
        save_file({m: np.ascontiguousarray(a) for m, a in rollouts.items()}, str(PINNED / "chunks.safetensors"))
        (PINNED / "demo_results.json").write_text(json.dumps(_demo_results(Path(tmp)), indent=1) + "\n")
    print(f"recorded {PINNED}")


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/test_pinned_behaviour.py --record")
    _record()
