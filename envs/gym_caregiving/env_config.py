"""``--env.type=caregiving``: LeRobot env config of the MuJoCo caregiving suite.

Imported by the plugin shim before LeRobot parses its CLI, so it imports only LeRobot's config
classes and this package's pure-Python task table (no MuJoCo).

Examples::

    lerobot-eval --policy.path=outputs/train/.../pretrained_model --env.type=caregiving \\
        --env.task=BedBathing-v0 --eval.n_episodes=10 --eval.batch_size=1
    # a fixed comfort threshold, and a user who lowers it at step 40 and says so:
    --env.force_threshold=10 --env.schedule='[{step: 40, force_threshold: 6}]'
    # the upper tier, a silent user (nothing on the preference channel):
    --env.task=ShelfCleaning-v0 --env.choice=1 --env.preference_mode=hidden
    # state-only observations (no cameras; much faster):
    --env.obs_type=environment_state_agent_pos
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .preferences import PREFERENCE_DIM, Region, UserPreference, parse_schedule
from .spec import AGENT_POS_DIM, CAMERAS, CONTROL_HZ, FORCE_DIM, check_obs_type, get_task_spec

OBS_FORCE = "observation.force"
OBS_PREFERENCE = "observation.preference"
PREFERENCE_MODES = ("stated", "hidden")


@dataclass
class CaregivingRegionConfig:
    """A region to avoid (world frame, metres): ``sphere`` (centre ``a``, ``radius``), ``capsule``
    (segment ``a``-``b``, ``radius``) or ``box`` (centre ``a``, half extents ``b``)."""

    kind: str = "sphere"
    a: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    b: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    radius: float = 0.0

    def to_dict(self) -> dict:
        return {"kind": self.kind, "a": list(self.a), "b": list(self.b), "radius": float(self.radius)}


@dataclass
class CaregivingPreferenceChange:
    """The user changes their mind from control step ``step`` on; unset fields stay as they were.
    ``stated``: whether the user tells the robot (the change appears on the preference channel)."""

    step: int = 1
    stated: bool = True
    force_threshold: float | None = None
    region: CaregivingRegionConfig | None = None
    goal: list[float] | None = None
    goal_radius: float | None = None
    choice: int | None = None

    def to_dict(self) -> dict:
        d: dict = {"step": self.step, "stated": self.stated}
        for k in ("force_threshold", "goal", "goal_radius", "choice"):
            v = getattr(self, k)
            if v is not None:
                d[k] = list(v) if k == "goal" else v
        if self.region is not None:
            d["region"] = self.region.to_dict()
        return d


@EnvConfig.register_subclass("caregiving")
@dataclass
class CaregivingEnvConfig(EnvConfig):
    """The caregiving suite (gym ids ``gym_caregiving/<task>``).

    Fields beyond LeRobot's:
        task: BedBathing-v0 | MedicineHandover-v0 | Serving-v0 | ShelfCleaning-v0 | DrinkFetching-v0.
        episode_length: control steps per episode (10 Hz); unset = the task's default.
        obs_type: "pixels_agent_pos" (scene and wrist cameras + low-dim keys) or
            "environment_state_agent_pos" (low-dim keys only).
        preference_mode: "stated" (the user's preference is on ``observation.preference`` from the start)
            or "hidden" (zeros until a schedule entry with ``stated: true``).
        force_threshold: every user's force limit [N] (> 0, ``inf`` = no limit); unset = per-user draw.
        region: every user's region to avoid (world frame); unset = per-user draw.
        choice: the users' discrete choice (handover: assistance level 0-2; shelf: tier 0/1; drinks:
            0 can, 1 juice box); unset = per-user draw.
        schedule: changes of mind at given steps (CaregivingPreferenceChange).
    """

    task: str | None = "BedBathing-v0"
    fps: int = CONTROL_HZ
    episode_length: int | None = None
    obs_type: str = "pixels_agent_pos"
    render_mode: str = "rgb_array"
    observation_height: int = 96
    observation_width: int = 96
    visualization_height: int = 240
    visualization_width: int = 320
    preference_mode: str = "stated"
    force_threshold: float | None = None
    region: CaregivingRegionConfig | None = None
    choice: int | None = None
    schedule: list[CaregivingPreferenceChange] = field(default_factory=list)
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            "pixels/scene": f"{OBS_IMAGES}.scene",
            "pixels/wrist": f"{OBS_IMAGES}.wrist",
            "force": OBS_FORCE,
            "preference": OBS_PREFERENCE,
        }
    )

    def __post_init__(self):
        spec = get_task_spec(self.task)
        if self.fps != CONTROL_HZ:
            raise ValueError(f"The caregiving tasks run at {CONTROL_HZ} Hz; `env.fps` must be {CONTROL_HZ}, got {self.fps}.")
        if self.episode_length is None:
            self.episode_length = spec.episode_length
        for name in ("episode_length", "observation_height", "observation_width", "visualization_height",
                     "visualization_width"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"`env.{name}` must be a positive integer. Got {v!r}.")
        for name in ("observation_height", "observation_width", "visualization_height", "visualization_width"):
            if getattr(self, name) > 640:
                raise ValueError(f"`env.{name}` must be at most 640 (the scenes' offscreen buffer). Got {getattr(self, name)}.")
        check_obs_type(self.obs_type, "env.obs_type")
        if self.preference_mode not in PREFERENCE_MODES:
            raise ValueError(f"`env.preference_mode` must be one of {PREFERENCE_MODES}. Got {self.preference_mode!r}.")
        if self.force_threshold is not None:
            f = float(self.force_threshold)
            if math.isnan(f) or f <= 0:
                raise ValueError(f"`env.force_threshold` must be a positive number of newtons (inf = no limit). "
                                 f"Got {self.force_threshold!r}.")
        # validate users and schedule now: a clear error at parse time, not inside a vector-env worker
        UserPreference().with_overrides(self.user_overrides())
        changes = parse_schedule([c.to_dict() for c in self.schedule])
        for c in changes:
            if c["step"] >= self.episode_length:
                raise ValueError(f"A preference change at step {c['step']} never happens in an episode of "
                                 f"{self.episode_length} steps.")
        if len({c["step"] for c in changes}) != len(changes):
            raise ValueError("Two preference changes at the same step in `env.schedule`.")

        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(spec.action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(AGENT_POS_DIM,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(spec.env_state_dim,)),
            "force": PolicyFeature(type=FeatureType.STATE, shape=(FORCE_DIM,)),
            "preference": PolicyFeature(type=FeatureType.STATE, shape=(PREFERENCE_DIM,)),
        }
        if self.obs_type == "pixels_agent_pos":
            for cam in CAMERAS:
                self.features[f"pixels/{cam}"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
                )

    def user_overrides(self) -> dict:
        d: dict = {}
        if self.force_threshold is not None:
            d["force_threshold"] = float(self.force_threshold)
        if self.region is not None:
            d["region"] = Region(**self.region.to_dict())
        if self.choice is not None:
            d["choice"] = int(self.choice)
        return d

    @property
    def gym_kwargs(self) -> dict:
        user = {k: (v.to_dict() if isinstance(v, Region) else v) for k, v in self.user_overrides().items()}
        return {
            "obs_type": self.obs_type,
            "render_mode": self.render_mode,
            "observation_width": self.observation_width,
            "observation_height": self.observation_height,
            "visualization_width": self.visualization_width,
            "visualization_height": self.visualization_height,
            "max_episode_steps": self.episode_length,
            "preference_mode": self.preference_mode,
            "user": user or None,
            "preference_schedule": [c.to_dict() for c in self.schedule],
        }
