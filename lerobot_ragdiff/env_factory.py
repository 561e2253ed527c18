"""One (non-vectorised) env from a LeRobot env config, as LeRobot's gym integration builds each env of
``lerobot-eval``'s vector env: the recorder, the evaluation loop and the benchmark all build theirs here."""

from __future__ import annotations

import importlib

import gymnasium as gym
from gymnasium.envs.registration import registry


def make_env(env_cfg, render: bool = False) -> gym.Env:
    """``gym.make(env_cfg.gym_id)`` after importing the env package that registers it; `render` asks for
    RGB frames. A missing package or an id the package does not register is named in the error."""
    if env_cfg.gym_id not in registry:
        try:
            importlib.import_module(env_cfg.package_name)
        except ModuleNotFoundError as e:
            raise ModuleNotFoundError(
                f"Package '{env_cfg.package_name}' for env type '{env_cfg.type}' is not installed."
            ) from e
    if env_cfg.gym_id not in registry:
        raise gym.error.NameNotFound(f"'{env_cfg.package_name}' did not register '{env_cfg.gym_id}'.")
    kwargs = dict(env_cfg.gym_kwargs)
    if render:
        kwargs["render_mode"] = "rgb_array"
    return gym.make(env_cfg.gym_id, disable_env_checker=True, **kwargs)
