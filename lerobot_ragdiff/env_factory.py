"""One env of a LeRobot env config and its observations, exactly as ``lerobot-eval`` gets them.

``lerobot.envs.make_env`` wraps each env in LeRobot's vector env, whose step info carries only
success and float metrics and which renders only image observations. The project's episode loop reads
what LeRobot lacks there: the env's per-step info (force, threshold, region), its simulated user and its
renders. So it holds the gym env itself, built by the factory LeRobot's vector env builds each of its
envs with (the config's ``sim_settings()`` through LeRobot's gym integration), and converts each raw
observation with the functions the vector env and ``lerobot-eval`` apply to it.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import registry
from lerobot.envs.utils import prepare_canonical_observation
from lerobot.sim.integrations.gym import canonical_observation, env_fns


def make_env(env_cfg, render: bool = False) -> gym.Env:
    """The env ``lerobot-eval --env.type=...`` steps for `env_cfg`; `render` asks for RGB frames.
    A missing package or an id the package does not register is named in the error."""
    _check_registered(env_cfg)
    settings = env_cfg.sim_settings()
    if settings["type"] != "gym":
        raise ValueError(f"Env type {env_cfg.type!r} runs on LeRobot's {settings['type']!r} simulator; "
                         "the project's episode loop runs gym envs.")
    options = dict(settings["kwargs"])
    if render:
        options["gym_kwargs"] = {**options["gym_kwargs"], "render_mode": "rgb_array"}
    (make,) = env_fns(task=settings["task"], n_envs=1, **options)[settings["task"]][0]
    return make()


def observation_batch(observation: dict[str, Any], task: str) -> dict[str, Any]:
    """The batch of one that ``lerobot-eval`` builds from an env's raw `observation` before the env's
    processors: LeRobot keys, float tensors (images channel-first in [0, 1]) and the episode's `task`
    (`task_description(env)`)."""
    canonical = canonical_observation(observation)
    batch = prepare_canonical_observation({key: np.asarray(value)[None] for key, value in canonical.items()})
    batch["task"] = [task]
    return batch


def task_description(env: gym.Env) -> str:
    """The language prompt of the episode, read as LeRobot's vector env reads it."""
    return str(getattr(env, "task_description", getattr(env, "task", "")))


def _check_registered(env_cfg) -> None:
    gym_id = env_cfg.gym_id
    if gym_id not in registry:
        try:
            importlib.import_module(env_cfg.package_name)
        except ModuleNotFoundError as e:
            raise ModuleNotFoundError(
                f"Package '{env_cfg.package_name}' for env type '{env_cfg.type}' is not installed."
            ) from e
    if gym_id not in registry:
        raise gym.error.NameNotFound(f"'{env_cfg.package_name}' did not register '{gym_id}'.")
