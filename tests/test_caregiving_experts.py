"""The scripted experts: every task's careful expert succeeds on >= 90 % of 20 seeds, its careless
variant violates the user's preference measurably more, and the experts are multimodal."""

import gymnasium as gym
import numpy as np
import pytest

import gym_caregiving
from gym_caregiving import TASKS, make_expert

N_SEEDS = 20


def rollout(env, careful, seed, expert_seed=None):
    obs, info = env.reset(seed=seed)
    expert = make_expert(env, careful=careful, rng=np.random.default_rng(seed if expert_seed is None else expert_seed))
    expert.reset(obs, info)
    actions = []
    done = False
    while not done:
        a = expert.act(obs, info)
        assert env.action_space.contains(a), a
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
    return info, np.array(actions)


@pytest.mark.parametrize("task", TASKS)
def test_careful_succeeds_and_careless_violates_more(task):
    env = gym.make(f"gym_caregiving/{task}", obs_type="environment_state_agent_pos", disable_env_checker=True)
    stats = {}
    for careful in (True, False):
        infos = [rollout(env, careful, seed)[0] for seed in range(N_SEEDS)]
        stats[careful] = {
            "success": np.mean([i["is_success"] for i in infos]),
            "violation": np.mean([i["force_violation_rate"] + i["afford_violation_rate"] for i in infos]),
        }
    assert stats[True]["success"] >= 0.9, stats
    assert stats[False]["violation"] > stats[True]["violation"] + 0.03, stats
    assert stats[True]["violation"] < 0.05, stats


@pytest.mark.parametrize("task", TASKS)
def test_experts_are_multimodal(task):
    """Same scene and user, different expert seeds: the demonstrations take different paths."""
    env = gym.make(f"gym_caregiving/{task}", obs_type="environment_state_agent_pos", disable_env_checker=True)
    paths = [rollout(env, True, seed=0, expert_seed=k)[1] for k in range(6)]
    n = min(len(p) for p in paths)
    distinct = {tuple(np.round(p[: min(n, 12), :3].ravel(), 2)) for p in paths}
    assert len(distinct) >= 2


def test_make_expert_rejects_other_envs():
    class Fake:
        unwrapped = type("U", (), {"task_name": "Nope-v0"})()

    with pytest.raises(ValueError, match="No scripted expert"):
        gym_caregiving.make_expert(Fake(), careful=True, rng=0)
