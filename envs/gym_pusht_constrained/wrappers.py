"""The outermost wrapper of the project's gym ids (``gym_pusht_constrained`` and ``gym_caregiving``)."""

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec


class TaskDescription(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shows the episode's ``task_description`` outside the wrappers ``gym.make`` adds.

    LeRobot 0.7's vector env reads ``task_description`` as a plain attribute of the outermost wrapper,
    and gymnasium's wrappers do not forward attributes. Without this, an episode's instruction (a
    stated preference, the drink asked for) would reach the policy as the task's name.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    @property
    def task_description(self) -> str:
        return self.env.get_wrapper_attr("task_description")


TASK_DESCRIPTION_WRAPPER = WrapperSpec("TaskDescription", f"{__name__}:TaskDescription", {})
