"""Static facts about the caregiving tasks, importable without MuJoCo (the env config uses them).

Every task shares one observation contract:

- ``agent_pos`` (11): tool-centre-point position in the world frame [m] (3), the seven Gen3 joint
  angles wrapped to [-pi, pi) [rad] (7), and the tool's gripper/holder state in [0, 1] (1: closed or
  holding; always 0 for the sponge).
- ``environment_state``: task-specific object state, documented per task below.
- ``force`` (1): contact-force magnitude at the tool mount [N], from the wrist force/torque sensor
  with the tool's own weight compensated.
- ``preference`` (15): the explicit preference channel, layout in :mod:`gym_caregiving.preferences`.
- ``pixels``: ``{"scene": HxWx3, "wrist": HxWx3}`` uint8 images (``obs_type="pixels_agent_pos"``).

Actions are absolute tool-centre-point position targets in the world frame [m], plus a gripper /
holder command in [0, 1] (>= 0.5 closes / holds, < 0.5 opens / releases) where the task grasps.
"""

from __future__ import annotations

from dataclasses import dataclass

CONTROL_HZ = 10
"""Control rate of every task [Hz]: one ``step`` is 0.1 s of simulated time."""

AGENT_POS_DIM = 11
FORCE_DIM = 1
CAMERAS = ("scene", "wrist")
# Observation modes, named as LeRobot's pusht names them: cameras plus the low-dim keys, or the
# low-dim keys alone.
OBS_TYPES = ("pixels_agent_pos", "environment_state_agent_pos")
RENAMED_OBS_TYPES = {"state": "environment_state_agent_pos"}


def check_obs_type(obs_type: str, name: str = "obs_type") -> None:
    """Raise a ValueError naming the valid modes (or the one that replaced `obs_type`)."""
    if obs_type in RENAMED_OBS_TYPES:
        raise ValueError(f"`{name}={obs_type}` is now `{name}={RENAMED_OBS_TYPES[obs_type]}`.")
    if obs_type not in OBS_TYPES:
        raise ValueError(f"`{name}` must be one of {OBS_TYPES} for caregiving. Got {obs_type!r}.")


@dataclass(frozen=True)
class TaskSpec:
    name: str
    action_dim: int
    env_state_dim: int
    episode_length: int
    tool: str
    env_state_doc: str
    instruction: str
    env_state_names: tuple[str, ...] = ()

    def __post_init__(self):
        if len(self.env_state_names) != self.env_state_dim:
            raise ValueError(f"{self.name}: {len(self.env_state_names)} env-state names for {self.env_state_dim} dims")


def _xyz(*names: str) -> tuple[str, ...]:
    return tuple(f"{n}_{c}" for n in names for c in "xyz")


TASK_SPECS: dict[str, TaskSpec] = {
    s.name: s
    for s in (
        TaskSpec(
            name="BedBathing-v0",
            action_dim=3,
            env_state_dim=11,
            episode_length=250,
            tool="sponge",
            env_state_doc="shoulder, elbow, wrist positions (9); paint left on upper arm, forearm (2, fractions)",
            instruction="Wipe the paint off my arm.",
            env_state_names=_xyz("shoulder", "elbow", "wrist") + ("paint_left_upper_arm", "paint_left_forearm"),
        ),
        TaskSpec(
            name="MedicineHandover-v0",
            action_dim=3,
            env_state_dim=9,
            episode_length=120,
            tool="holder",
            env_state_doc="bottle position (3); user's right-hand position (3); head position (3)",
            instruction="Hand me my medicine.",
            env_state_names=_xyz("bottle", "hand", "head"),
        ),
        TaskSpec(
            name="Serving-v0",
            action_dim=4,
            env_state_dim=10,
            episode_length=150,
            tool="holder",
            env_state_doc="dish position (3); dish released flag (1); user's eye position (3); TV screen centre (3)",
            instruction="Serve me my dinner, please.",
            env_state_names=_xyz("dish") + ("dish_released",) + _xyz("eyes", "tv"),
        ),
        TaskSpec(
            name="ShelfCleaning-v0",
            action_dim=3,
            env_state_dim=8,
            episode_length=250,
            tool="wand",
            env_state_doc="shelf origin (3); stain left on lower, upper tier (2, fractions); vase position (3)",
            instruction="Please clean the shelf.",
            env_state_names=_xyz("shelf") + ("stain_left_lower", "stain_left_upper") + _xyz("vase"),
        ),
        TaskSpec(
            name="DrinkFetching-v0",
            action_dim=4,
            env_state_dim=8,
            episode_length=150,
            tool="gripper",
            env_state_doc="can position (3); juice-box position (3); can grasped, juice box grasped (2)",
            instruction="Bring me a drink.",
            env_state_names=_xyz("can", "juice_box") + ("can_held", "juice_box_held"),
        ),
    )
}

TASKS: tuple[str, ...] = tuple(TASK_SPECS)


def get_task_spec(task: str) -> TaskSpec:
    """The spec of ``task`` (e.g. ``"BedBathing-v0"``); a clear error for an unknown name."""
    try:
        return TASK_SPECS[task]
    except KeyError:
        raise ValueError(f"Unknown caregiving task {task!r}; choose one of {', '.join(TASKS)}.") from None
