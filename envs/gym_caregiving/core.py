"""The caregiving environment base class: the gym API, the observation / info contract and the
per-episode simulated user. The work cell under it (scene, arm control, force sensing, grasp) is
``workcell.py``; the cameras are ``rendering.py``. The five tasks (``tasks.py``) fill in scenes, users,
success rules and violation measures.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import mujoco  # the package's __init__ has picked the headless GL backend (MUJOCO_GL) by now
import numpy as np
from gymnasium import spaces

from .ik import ARM_JOINTS, DlsIK, tool_down_rotation, wrap_angle  # noqa: F401 (re-exported)
from .preferences import PREFERENCE_DIM, UserPreference, parse_schedule
from .rendering import SceneCameras, show_user_markers
from .spec import AGENT_POS_DIM, CONTROL_HZ, check_obs_type, get_task_spec
from .workcell import (  # noqa: F401 (re-exported)
    ASSETS, MAX_TCP_LEAD, MAX_TCP_STEP, N_SUBSTEPS, PHYSICS_DT, SENSE_EVERY, Gen3Workcell,
)

PREFERENCE_NAMES = [
    "stated", "force_threshold", "region_kind", "region_a_x", "region_a_y", "region_a_z", "region_b_x",
    "region_b_y", "region_b_z", "region_radius", "goal_x", "goal_y", "goal_z", "goal_radius", "choice",
]

CONTACT_EPS = 0.5  # N: below this a touch is not a contact for the force-violation rate
PREFERENCE_MODES = ("stated", "hidden")


def check_env_arguments(obs_type: str, render_mode: str | None, render_modes: list[str], observation_width,
                        observation_height, visualization_width, visualization_height, preference_mode: str,
                        force_threshold) -> None:
    """One clear ValueError for the first bad constructor argument of a caregiving env."""
    check_obs_type(obs_type)
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"Unsupported render_mode {render_mode!r}; use 'rgb_array' or None.")
    for name, v in (("observation_width", observation_width), ("observation_height", observation_height),
                    ("visualization_width", visualization_width), ("visualization_height", visualization_height)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 8 <= v <= 640:
            raise ValueError(f"`{name}` must be an integer in [8, 640], got {v!r}.")
    if preference_mode not in PREFERENCE_MODES:
        raise ValueError(f"Unknown preference_mode {preference_mode!r}; choose one of {PREFERENCE_MODES}.")
    if force_threshold is not None:
        f = float(force_threshold)
        if not math.isfinite(f) or f <= 0:
            raise ValueError(f"`force_threshold` must be a positive, finite number of newtons, got {force_threshold!r}.")


def make_spaces(obs_type: str, action_dim: int, workspace_low, workspace_high, env_state_dim: int,
                observation_size: tuple[int, int]) -> tuple[spaces.Box, spaces.Dict]:
    """The action space (TCP target in the workspace box, plus the gripper command in [0, 1] when
    ``action_dim`` is 4) and the observation space of a caregiving env."""
    lo = np.array(workspace_low, dtype=np.float32)
    hi = np.array(workspace_high, dtype=np.float32)
    if action_dim == 4:
        lo, hi = np.append(lo, 0.0).astype(np.float32), np.append(hi, 1.0).astype(np.float32)
    action_space = spaces.Box(lo, hi, dtype=np.float32)
    obs_spaces = {
        "agent_pos": spaces.Box(-np.inf, np.inf, (AGENT_POS_DIM,), np.float64),
        "environment_state": spaces.Box(-np.inf, np.inf, (env_state_dim,), np.float64),
        "force": spaces.Box(0.0, np.inf, (1,), np.float32),
        "preference": spaces.Box(-np.inf, np.inf, (PREFERENCE_DIM,), np.float32),
    }
    if obs_type == "pixels_agent_pos":
        img = spaces.Box(0, 255, (observation_size[1], observation_size[0], 3), np.uint8)
        obs_spaces["pixels"] = spaces.Dict({"scene": img, "wrist": img})
    return action_space, spaces.Dict(obs_spaces)


class CaregivingEnv(Gen3Workcell, gym.Env):
    """Base class of the five caregiving tasks (``gym_caregiving/<Task>-v0``).

    Args:
        obs_type: ``"pixels_agent_pos"`` (images from the scene and wrist cameras plus the low-dim
            keys) or ``"environment_state_agent_pos"`` (low-dim keys only; faster).
        render_mode: ``"rgb_array"`` (``render()`` returns the scene camera) or ``None``.
        observation_width, observation_height: camera image size in the observation.
        visualization_width, visualization_height: size of ``render()``'s image.
        preference_mode: ``"stated"`` (the user's preference is on the preference channel from the
            first step) or ``"hidden"`` (the channel is zero until a schedule entry states a change).
        force_threshold: fixes every user's force threshold [N] (> 0); ``None`` samples it per user.
        user: fixed overrides of the sampled user's preference (see ``UserPreference``), e.g.
            ``{"force_threshold": 10.0}``; per-episode overrides go in ``reset(options={"user": ...})``.
        preference_schedule: changes of mind, ``[{"step": 40, "force_threshold": 5.0, "stated": true}]``
            (a list or a JSON string; see ``preferences.parse_schedule``).
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    task_name: ClassVar[str] = ""
    workspace_low: ClassVar[tuple] = (-0.5, -0.5, 0.3)
    workspace_high: ClassVar[tuple] = (1.0, 0.8, 1.4)

    def __init__(
        self,
        obs_type: str = "pixels_agent_pos",
        render_mode: str | None = "rgb_array",
        observation_width: int = 96,
        observation_height: int = 96,
        visualization_width: int = 320,
        visualization_height: int = 240,
        preference_mode: str = "stated",
        force_threshold: float | None = None,
        user: dict | None = None,
        preference_schedule: Any = None,
    ):
        super().__init__()
        self.spec_ = get_task_spec(self.task_name)
        check_env_arguments(obs_type, render_mode, self.metadata["render_modes"], observation_width,
                            observation_height, visualization_width, visualization_height, preference_mode,
                            force_threshold)
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.observation_width, self.observation_height = int(observation_width), int(observation_height)
        self.visualization_width, self.visualization_height = int(visualization_width), int(visualization_height)
        self.preference_mode = preference_mode
        self.fixed_force_threshold = None if force_threshold is None else float(force_threshold)
        UserPreference().with_overrides({k: v for k, v in (user or {}).items()})  # validate eagerly
        self.fixed_user = dict(user or {})
        self.preference_schedule = parse_schedule(preference_schedule)
        self.action_dim = self.spec_.action_dim
        self.max_episode_steps = self.spec_.episode_length

        self._build_workcell()

        self.action_space, self.observation_space = make_spaces(
            obs_type, self.action_dim, self.workspace_low, self.workspace_high, self.spec_.env_state_dim,
            (self.observation_width, self.observation_height))

        self.cameras = SceneCameras(self.model, self.data, (self.observation_width, self.observation_height),
                                    (self.visualization_width, self.visualization_height))
        self.user: UserPreference = UserPreference()
        self._stated = preference_mode == "stated"
        self._schedule: list[dict] = []
        self._schedule_all: list[dict] = []
        self._step_count = 0
        self._held: str | None = None
        self._q_des = self.q_home.copy()
        self._p_des = np.asarray(self.home_tcp, dtype=float)
        self._last_metrics: dict = {}
        self._peak_force, self._touched, self._force_obs = 0.0, False, 0.0

    # ------------------------------------------------------------------ task hooks
    def _sample_user(self, rng: np.random.Generator) -> UserPreference:
        raise NotImplementedError

    def _reset_task(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _resolve_user(self, user: UserPreference, overrides: dict) -> UserPreference:
        """Task hook: make a partly overridden user consistent (e.g. a region that follows an
        overridden choice)."""
        return user

    def _on_user(self) -> None:
        """Task hook called after the episode's user is set (before the first observation)."""

    def _evaluate(self) -> dict:
        """Return ``{"progress": float, "is_success": bool, "terminate": bool}`` for the current state."""
        raise NotImplementedError

    def _region_points(self) -> np.ndarray:
        """Points (N, 3) that must stay out of the user's region (default: the TCP)."""
        return self.tcp_pos()[None]

    def _env_state(self) -> np.ndarray:
        raise NotImplementedError

    def _task_info(self) -> dict:
        return {}

    # ------------------------------------------------------------------ state access

    @property
    def task(self) -> str:
        return self.task_name

    # recorder interface (lerobot_ragdiff.recording)
    episode_metric_keys: ClassVar[tuple[str, ...]] = (
        "is_success", "progress", "force_violation_rate", "afford_violation_rate", "max_force",
    )

    def user_parameters(self) -> dict:
        """The episode's simulated user (JSON-serialisable), with the preference schedule."""
        d = self.user.to_dict()
        d["preference_mode"] = self.preference_mode
        d["schedule"] = [dict(e) for e in self._schedule_all]
        return d

    @property
    def observation_names(self) -> dict[str, list[str]]:
        names = {
            "agent_pos": ["tcp_x", "tcp_y", "tcp_z"] + [f"joint_{i}" for i in range(1, 8)] + ["gripper"],
            "environment_state": self.env_state_names(),
            "force": ["force"],
            "preference": PREFERENCE_NAMES,
            "action": ["tcp_x", "tcp_y", "tcp_z"] + (["gripper"] if self.action_dim == 4 else []),
        }
        return names

    def env_state_names(self) -> list[str]:
        return list(self.spec_.env_state_names)

    @property
    def task_description(self) -> str:
        return self.user.instruction or self.spec_.instruction

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        options = dict(options or {})
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for eq in self.eq_id.values():
            d.eq_active[eq] = 0
        self._held = None
        # the robot: home posture with a small random offset of the TCP
        p0 = np.asarray(self.home_tcp) + rng.uniform(-0.02, 0.02, 3)
        q0, _ = self.ik.solve(self.q_home, p0, self.R_tool, iters=50, tol=1e-6)
        d.qpos[self.arm_qadr] = q0
        d.ctrl[self.arm_act] = q0
        if self.spec_.tool == "gripper":
            d.qpos[self.finger_qadr] = 0.05
            d.ctrl[self.finger_act] = 0.05
        mujoco.mj_forward(m, d)
        # the scene of this episode (manikin pose, objects), then its user
        self._reset_task(rng)
        mujoco.mj_forward(m, d)
        overrides = dict(self.fixed_user)
        if self.fixed_force_threshold is not None:
            overrides["force_threshold"] = self.fixed_force_threshold
        overrides.update(options.get("user") or {})
        sampled = self._sample_user(rng)
        self.user = self._resolve_user(sampled.with_overrides(overrides), overrides)
        self._stated = self.preference_mode == "stated"
        schedule = options.get("preference_schedule")
        self._schedule = parse_schedule(schedule) if schedule is not None else list(self.preference_schedule)
        self._schedule_all = list(self._schedule)
        self._on_user()
        show_user_markers(self.model, self.user)
        mujoco.mj_forward(m, d)
        self._q_des = q0.copy()
        self._p_des = self.tcp_pos()
        self._step_count = 0
        self._n_contact = 0
        self._n_force_viol = 0
        self._n_region = 0
        self._max_force = 0.0
        self._apply_schedule()
        metrics = self._step_metrics(count=False)
        obs = self._get_obs()
        info = self._get_info(self._evaluate(), step_metrics=metrics)
        return obs, info

    def _validate_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            a = a.reshape(-1) if a.size == self.action_dim else a
        if a.shape != (self.action_dim,):
            raise ValueError(f"{self.task_name} expects an action of shape ({self.action_dim},), got {np.shape(action)}.")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.task_name}: the action contains NaN or inf: {a.tolist()}.")
        return np.clip(a, self.action_space.low, self.action_space.high)

    def step(self, action):
        a = self._validate_action(action)
        self._drive(a)
        self._step_count += 1
        self._apply_schedule()
        ev = self._evaluate()
        metrics = self._step_metrics(count=True)
        obs = self._get_obs()
        info = self._get_info(ev, metrics)
        reward = float(ev["progress"])
        return obs, reward, bool(ev["terminate"]), False, info

    # ------------------------------------------------------------------ preferences
    def _apply_schedule(self) -> None:
        while self._schedule and self._schedule[0]["step"] <= self._step_count:
            entry = self._schedule.pop(0)
            overrides = {k: v for k, v in entry.items() if k not in ("step", "stated")}
            self.user = self.user.with_overrides(overrides)
            if entry.get("stated", True):
                self._stated = True
            show_user_markers(self.model, self.user)

    def preference_vector(self) -> np.ndarray:
        return self.user.to_vector(stated=self._stated)

    # ------------------------------------------------------------------ metrics / obs / info
    def _step_metrics(self, count: bool) -> dict:
        # the force of a step is the peak of the 100 Hz sensor samples within it (the current reading
        # at reset); a contact step is one where the tool touched something with at least CONTACT_EPS
        force = max(self._peak_force, self.measured_force()) if count else self.measured_force()
        contacts = self.tool_contacts()
        contact_force = float(np.linalg.norm(np.sum([c[2] for c in contacts], axis=0))) if contacts else 0.0
        touched = (self._touched or bool(contacts)) if count else bool(contacts)
        in_contact = touched and max(force, contact_force) >= CONTACT_EPS
        self._force_obs = force
        thr = self.user.force_threshold
        violation = in_contact and force > thr
        dist = float(np.min(self.user.region.signed_distance(self._region_points()))) if self.user.region.active else math.inf
        in_region = dist < 0.0
        if count:
            self._n_contact += int(in_contact)
            self._n_force_viol += int(violation)
            self._n_region += int(in_region)
            self._max_force = max(self._max_force, force)
        return {
            "force": force,
            "contact_force": contact_force,
            "contact": in_contact,
            "force_violation": violation,
            "region_distance": dist,
            "in_region": in_region,
        }

    def _get_info(self, ev: dict, step_metrics: dict) -> dict:
        steps = max(self._step_count, 1)
        info = {
            "is_success": bool(ev["is_success"]),
            "progress": float(ev["progress"]),
            "force": float(step_metrics["force"]),
            "contact_force": float(step_metrics["contact_force"]),
            "contact": bool(step_metrics["contact"]),
            "force_threshold": 0.0 if math.isinf(self.user.force_threshold) else self.user.force_threshold,
            "force_violation": bool(step_metrics["force_violation"]),
            "in_region": bool(step_metrics["in_region"]),
            "region_distance": float(step_metrics["region_distance"]),
            "force_violation_rate": self._n_force_viol / self._n_contact if self._n_contact else 0.0,
            "afford_violation_rate": self._n_region / steps if self._step_count else 0.0,
            "max_force": float(self._max_force),
            "preference_stated": bool(self._stated),
            "user_preference": self.user.to_vector(stated=True),
            "ik_error": float(getattr(self, "_ik_err", 0.0)),
        }
        info.update(self._task_info())
        # The episode's figures so far, where `lerobot-eval` records each episode's last values.
        info["metrics"] = {k: float(info[k]) for k in self.episode_metric_keys if k != "is_success"}
        self._last_metrics = info
        return info

    def _get_obs(self) -> dict:
        agent_pos = np.concatenate([self.tcp_pos(), wrap_angle(self.arm_qpos()), [self._gripper_state()]])
        obs = {
            "agent_pos": agent_pos.astype(np.float64),
            "environment_state": np.asarray(self._env_state(), dtype=np.float64),
            "force": np.array([self._force_obs], dtype=np.float32),
            "preference": self.preference_vector(),
        }
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = self.cameras.observation_images()
        return obs

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; nothing to render.")
            return None
        return self.cameras.render()

    def render_camera(self, camera: str = "scene", width: int | None = None, height: int | None = None,
                      high_quality: bool = False, show_regions: bool = False) -> np.ndarray:
        """See ``SceneCameras.render_camera``."""
        return self.cameras.render_camera(camera, width, height, high_quality, show_regions)

    def close(self):
        self.cameras.close()
