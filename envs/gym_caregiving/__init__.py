"""MuJoCo caregiving suite: a Kinova Gen3 arm and a manikin, five tasks (``--env.type=caregiving``).

Gym ids: ``gym_caregiving/BedBathing-v0``, ``MedicineHandover-v0``, ``Serving-v0``,
``ShelfCleaning-v0``, ``DrinkFetching-v0``. Importing this package only registers them (MuJoCo is
imported when an env is made). See ``docs/caregiving.md``.
"""

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # headless machines: offscreen EGL rendering

from gymnasium.envs.registration import register, registry
from gym_pusht_constrained.wrappers import TASK_DESCRIPTION_WRAPPER

from .spec import CONTROL_HZ, TASK_SPECS, TASKS, get_task_spec

_ENTRY_POINTS = {
    "BedBathing-v0": "gym_caregiving.tasks:BedBathingEnv",
    "MedicineHandover-v0": "gym_caregiving.tasks:MedicineHandoverEnv",
    "Serving-v0": "gym_caregiving.tasks:ServingEnv",
    "ShelfCleaning-v0": "gym_caregiving.tasks:ShelfCleaningEnv",
    "DrinkFetching-v0": "gym_caregiving.tasks:DrinkFetchingEnv",
}

for _task, _entry in _ENTRY_POINTS.items():
    _id = f"gym_caregiving/{_task}"
    if _id not in registry:
        register(id=_id, entry_point=_entry, max_episode_steps=TASK_SPECS[_task].episode_length,
                 nondeterministic=False, additional_wrappers=(TASK_DESCRIPTION_WRAPPER,))



def make_expert(env, careful: bool = True, rng=None):
    """The scripted expert of ``env``'s task (recorder interface, see ``lerobot_ragdiff.recording``):
    an object with ``reset(observation, info)`` and ``act(observation, info) -> action``."""
    from .experts import make_expert as _make_expert

    return _make_expert(env, careful, rng)


__all__ = ["CONTROL_HZ", "TASKS", "TASK_SPECS", "get_task_spec", "make_expert"]
