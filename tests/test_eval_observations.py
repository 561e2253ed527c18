"""The project's episode loop feeds the policy exactly the observation batches `lerobot-eval` does: the
same env (LeRobot's env factory) and the same conversions, on both project envs."""

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

import lerobot_ragdiff

DEMO_CHECKPOINT = Path(lerobot_ragdiff.__file__).parent / "demo_assets" / "checkpoint"  # constrained PushT
PINNED = Path(__file__).resolve().parent / "pinned" / "caregiving"
STEPS = 10


def pusht_config():
    from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig

    return PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos", episode_length=STEPS)


def caregiving_config(obs_type="environment_state_agent_pos"):
    from gym_caregiving.env_config import CaregivingEnvConfig

    return CaregivingEnvConfig(task="DrinkFetching-v0", obs_type=obs_type, episode_length=STEPS)


def recording(policy) -> list[dict]:
    """Make `policy.select_action` record every batch it is given."""
    seen, select_action = [], policy.select_action

    def record(batch):
        seen.append({k: (v.clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v)) for k, v in batch.items()})
        return select_action(batch)

    policy.select_action = record
    return seen


def assert_same_batches(ours: list[dict], theirs: list[dict]) -> None:
    assert len(ours) == len(theirs) == STEPS
    for step, (a, b) in enumerate(zip(ours, theirs, strict=True)):
        assert set(a) == set(b), (step, sorted(a), sorted(b))
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), (step, key)
            else:
                assert a[key] == b[key], (step, key)


@pytest.mark.parametrize("env_config, checkpoint", [
    (pusht_config, DEMO_CHECKPOINT),
    (caregiving_config, PINNED / "DrinkFetching-v0" / "policy"),
], ids=["pusht_constrained", "caregiving"])
def test_the_episode_loop_feeds_the_policy_what_lerobot_eval_feeds_it(env_config, checkpoint):
    from lerobot.envs.factory import make_env as lerobot_make_env
    from lerobot.scripts.lerobot_eval import rollout

    from lerobot_ragdiff.env_factory import make_env
    from lerobot_ragdiff.evaluation import PolicyRunner, run_episode

    torch.set_num_threads(1)
    env_cfg, seed = env_config(), 3
    runner = PolicyRunner.from_pretrained(checkpoint, env_cfg, sampler="dp")
    seen = recording(runner.policy)
    env = make_env(env_cfg)
    executed = []
    ours = run_episode(runner, env, seed, act_hook=lambda obs, action: executed.append(action) or action)
    env.close()
    batches_ours, seen[:] = list(seen), []

    (vec,) = (e for suite in lerobot_make_env(env_cfg, n_envs=1).values() for e in suite.values())
    torch.manual_seed(seed)  # as run_episode seeds the sampler
    out = rollout(vec, runner.policy, runner.env_pre, runner.env_post, runner.pre, runner.post, seeds=[seed])
    vec.close()
    assert_same_batches(batches_ours, seen)
    assert batches_ours[0]["task"][0] not in ("", env_cfg.task)  # the episode's own instruction
    assert ours.steps == STEPS
    np.testing.assert_array_equal(np.stack(executed), out["action"][0].numpy())


def test_camera_observations_convert_as_lerobot_evals():
    """Images too (caregiving's two cameras): channel-first floats in [0, 1], the same as the vector env's."""
    from lerobot.envs.factory import make_env as lerobot_make_env
    from lerobot.envs.utils import prepare_canonical_observation

    from lerobot_ragdiff.env_factory import make_env, observation_batch, task_description

    env_cfg = caregiving_config("pixels_agent_pos")
    env = make_env(env_cfg)
    obs, _ = env.reset(seed=1)
    ours = observation_batch(obs, task_description(env))
    env.close()
    (vec,) = (e for suite in lerobot_make_env(env_cfg, n_envs=1).values() for e in suite.values())
    vec_obs, _ = vec.reset(seed=[1])
    theirs = prepare_canonical_observation(vec_obs) | {"task": list(vec.call("task_description"))}
    vec.close()
    assert set(ours) == set(theirs) and "observation.images.wrist" in ours
    for key, value in theirs.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(ours[key], value), key
        else:
            assert ours[key] == value
