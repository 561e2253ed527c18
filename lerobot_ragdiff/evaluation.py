"""Episode runner for the project's envs: the per-episode figures `lerobot-eval` does not aggregate
(force- and afford-violation rates, trajectories, forces against the threshold, frames for videos).

It goes through the same LeRobot pieces as `lerobot-eval`: the env built by LeRobot's env factory and
its observations converted by LeRobot's functions (env_factory.py), the env's processors, the policy's
saved pre/post-processors, `select_action`.
"""

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import policy_output_to_transition, transition_to_policy_action
from lerobot.utils.constants import ACTION

from .env_factory import observation_batch, task_description
from .modeling_ragdiff import RagDiffPolicy


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    force_violation_rate: float
    afford_violation_rate: float
    progress: float
    max_progress: float = 0.0  # PushT: the max coverage over the episode, Diffusion Policy's score
    positions: list = field(default_factory=list)  # agent / end-effector position per step
    forces: list = field(default_factory=list)
    force_thresholds: list = field(default_factory=list)
    in_region: list = field(default_factory=list)
    contacts: list = field(default_factory=list)  # the env's own contact flag per step
    force_violations: list = field(default_factory=list)  # the env's per-step force-violation flag
    frames: list = field(default_factory=list)
    memory_updates: list = field(default_factory=list)
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {k: getattr(self, k) for k in ("seed", "success", "steps", "force_violation_rate",
                                              "afford_violation_rate", "progress", "max_progress")} | {
            "memory_updates": self.memory_updates}


class PolicyRunner:
    """A loaded policy with its processors, ready to act in an env of `env_cfg`."""

    def __init__(self, policy: RagDiffPolicy, env_cfg, pretrained_path: str | Path | None = None):
        self.policy = policy.eval()
        self.pre, self.post = make_pre_post_processors(
            policy.config, pretrained_path=str(pretrained_path) if pretrained_path else None)
        self.env_pre, self.env_post = make_env_pre_post_processors(env_cfg, policy.config)

    @classmethod
    def from_pretrained(cls, path: str | Path, env_cfg, **config_overrides) -> "PolicyRunner":
        """The checkpoint at `path`, its config overridden (dotted names) before the policy is built, so an
        override reaches what is built from the config (e.g. the sampler's `num_inference_steps`)."""
        config = PreTrainedConfig.from_pretrained(path)
        for name, value in config_overrides.items():
            target = config
            *parents, leaf = name.split(".")
            for parent in parents:
                target = getattr(target, parent, None)
            if target is None or not hasattr(target, leaf):
                raise ValueError(f"Unknown policy config override {name!r}")
            setattr(target, leaf, value)
        if config_overrides:
            config.__post_init__()  # an override gets the checks a config file gets
        return cls(RagDiffPolicy.from_pretrained(path, config=config), env_cfg, path)

    def reset(self) -> None:
        """Start an episode: the policy's queues and its processors' state, as `lerobot-eval` resets them."""
        self.policy.reset()
        self.pre.reset()
        self.post.reset()

    @torch.inference_mode()
    def act(self, obs: dict, task: str) -> np.ndarray:
        """The action for an env's raw observation `obs`, through the steps of `lerobot-eval`'s rollout."""
        observation = self.pre(self.env_pre(observation_batch(obs, task)))
        action = transition_to_policy_action(policy_output_to_transition(self.policy.select_action(observation)))
        action = self.env_post({ACTION: self.post(action)})[ACTION]
        return action[0].cpu().numpy()


def run_episode(runner: PolicyRunner, env: gym.Env, seed: int, render: bool = False,
                position_key: str = "agent_pos", max_steps: int | None = None,
                noise_seed: int | None = None,
                act_hook: Callable[[dict, np.ndarray], np.ndarray] | None = None) -> EpisodeResult:
    """One episode; the env is reset with `seed` and the sampler's noise seeded with `noise_seed`
    (default `seed`), so an episode is a function of its seeds. `act_hook(obs, action)`, if given,
    returns the action to execute instead of the policy's (e.g. jittered to record the force's response
    to the command, force_fit.collect_step_pairs)."""
    obs, info = env.reset(seed=seed)
    runner.reset()
    torch.manual_seed(seed if noise_seed is None else noise_seed)
    result = EpisodeResult(seed=seed, success=False, steps=0, force_violation_rate=0.0,
                           afford_violation_rate=0.0, progress=0.0)
    if render:
        result.frames.append(env.render())
    done, step = False, 0
    memory = runner.policy.memory
    n_before = len(memory) if memory is not None else 0
    while not done:
        if memory is not None:
            updated_before = sum(bool(e.get("updated")) for e in memory.entries)
        action = runner.act(obs, task_description(env))
        if act_hook is not None:
            action = act_hook(obs, action)
        obs, _, terminated, truncated, info = env.step(action)
        step += 1
        done = terminated or truncated or (max_steps is not None and step >= max_steps)
        result.positions.append(np.asarray(obs.get(position_key, obs.get("agent_pos")), dtype=float)[:3].tolist())
        result.forces.append(float(info.get("force", 0.0)))
        result.force_thresholds.append(float(info.get("force_threshold", np.inf)))
        result.in_region.append(bool(info.get("in_region", False)))
        result.contacts.append(bool(info.get("contact", False)))
        result.force_violations.append(bool(info.get("force_violation", False)))
        result.max_progress = max(result.max_progress, float(info.get("coverage", info.get("progress", 0.0))))
        if memory is not None and (len(memory) != n_before or
                                   sum(bool(e.get("updated")) for e in memory.entries) != updated_before):
            result.memory_updates.append(step)
            n_before = len(memory)
        if render:
            result.frames.append(env.render())
    result.steps = step
    result.success = bool(info.get("is_success", False))
    result.force_violation_rate = float(info.get("force_violation_rate", 0.0))
    result.afford_violation_rate = float(info.get("afford_violation_rate", 0.0))
    result.progress = float(info.get("coverage", info.get("progress", 0.0)))
    result.info = {k: v for k, v in info.items() if isinstance(v, (bool, int, float, str))}
    return result


def aggregate(results: list[EpisodeResult]) -> dict:
    def stat(name):
        values = np.array([getattr(r, name) for r in results], dtype=float)
        return {"mean": float(values.mean()), "std": float(values.std())}

    return {"episodes": len(results), "success": stat("success"),
            "force_violation_rate": stat("force_violation_rate"),
            "afford_violation_rate": stat("afford_violation_rate"), "progress": stat("progress"),
            "max_progress": stat("max_progress")}
