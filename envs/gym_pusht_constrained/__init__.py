"""Constrained PushT (``--env.type=pusht_constrained``): LeRobot's PushT with a measured agent-T contact
force, regions to avoid and simulated users with a force threshold, plus a scripted expert.

Importing this package only registers the gym id (cheap); the env, the expert and pymunk load on use::

    import gymnasium as gym
    import gym_pusht_constrained  # noqa: F401
    env = gym.make("gym_pusht_constrained/PushTConstrained-v0", obs_type="environment_state_agent_pos")

See ``env.py`` (observation, info, force units), ``users.py`` (preference vector layout) and
``expert.py`` (the scripted expert used by ``lerobot-ragdiff-record``).
"""

from gymnasium.envs.registration import register, registry

from .wrappers import TASK_DESCRIPTION_WRAPPER

ENV_ID = "gym_pusht_constrained/PushTConstrained-v0"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="gym_pusht_constrained.env:PushTConstrainedEnv",
        max_episode_steps=300,
        kwargs={"obs_type": "environment_state_agent_pos"},
        additional_wrappers=(TASK_DESCRIPTION_WRAPPER,),
    )


def make_expert(env, careful: bool = True, rng=None, relabel: bool = False):
    """The scripted expert for this env (recorder interface, see ``lerobot_ragdiff.recording``);
    ``relabel=True`` labels states a policy drives (DAgger)."""
    from .expert import PushTExpert

    return PushTExpert(env, careful=careful, rng=rng, relabel=relabel)


__all__ = ["ENV_ID", "make_expert"]
