"""Constrained PushT: LeRobot's PushT (``gym_pusht``) with a measured contact force, regions to avoid and
a simulated user who states a force threshold and regions (fixed, or changing at given steps).

Subclasses ``gym_pusht.envs.pusht.PushTEnv``: the physics, the action space (absolute agent target in
[0, 512]^2), the PD controller, the T, the goal, the success rule (coverage > 0.95) and the rendering all
stay PushT's own. What this class adds:

Contact force
    PushT's collision handler is replaced by one that, besides counting contact points as PushT does,
    sums the collision impulses pymunk's solver applied between the agent and the T at each physics
    sub-step (``arbiter.total_impulse`` in ``post_solve``), converts the sum to a force by dividing by
    the sub-step ``dt`` (0.01 s) and keeps the peak magnitude over the 10 sub-steps of a control step.

    **Units**: pymunk's, i.e. (T mass) x pixel / s^2 -- the T's mass is 1, lengths are workspace pixels,
    time is seconds. PushT's space has full damping (``damping=0``: bodies keep no velocity between
    sub-steps), so pushing is quasi-static and the force is close to ``m * v_push / dt``: pushing at
    100 px/s (10 px per control step) measures about 7,000-10,000 units, at 200 px/s about twice that.
    Without contact the force is exactly 0.

Regions to avoid
    Circles and rotated boxes in workspace pixels (``regions.py``). ``info["region_sdf"]`` is the
    signed distance of the agent's *centre* to the union of the regions at the end of the step (< 0
    inside, +inf without regions); ``info["region_sdf_min"]`` is negative exactly when the agent's way
    during the step (the straight segment between its positions at consecutive control steps) entered a
    region -- so a fast pass between two control steps counts -- and is then the deepest point (exact for
    circles, sampled every 2 px for boxes); ``info["in_region"]`` is ``region_sdf_min < 0``. Regions
    are drawn into every rendered image (observation pixels and ``render()``) as translucent red shapes
    with a red outline.

Observation (a dict; both PushT dict observation types are supported)
    ``agent_pos`` (2,), then ``environment_state`` (16,) T keypoints for ``environment_state_agent_pos``
    or ``pixels`` (H, W, 3) uint8 for ``pixels_agent_pos``; ``force`` (1,) the control step's peak
    contact force; ``preference`` the user's latest explicit statement (layout in ``users.py``).
    By default the environment state is exactly PushT's 16 keypoints and does *not* contain the regions
    (the base policy stays preference-agnostic); ``include_regions_in_state=True`` appends the true
    region slots (7 floats per slot, ``max_regions`` slots, layout of ``users.py``).

Info (every step; the values at the last step of an episode are the episode's metrics)
    ``is_success``, ``coverage`` (PushT's), ``force``, ``force_threshold`` (inf = none), ``in_region``,
    ``region_sdf``, ``region_sdf_min``, ``contact`` (agent touched the T during the step),
    ``force_violation`` (this step),
    ``force_violation_rate`` (contact steps over the threshold / contact steps so far),
    ``afford_violation_rate`` (steps in a region / steps so far), ``n_contact_steps``, ``n_steps``,
    ``user_preference`` (the true preference vector), ``preference_changed``.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
from gym_pusht.envs.pusht import PushTEnv
from gymnasium import spaces

from .overlay import REGION_EDGE, REGION_FILL, RegionOverlay  # noqa: F401 (REGION_*: re-exported)
from .regions import swept_union_sdf, union_sdf
from .users import STATED_MODES, Preference, SimulatedUser, UserPopulation, as_change, preference_dim

OBS_TYPES = ("environment_state_agent_pos", "pixels_agent_pos")

TASK = "Push the T-shaped block onto the green target."


class PushTConstrainedEnv(PushTEnv):
    """PushT with contact-force measurement, regions to avoid and a simulated user (see module doc)."""

    metadata = {**PushTEnv.metadata, "render_fps": 10}

    def __init__(
        self,
        obs_type: str = "environment_state_agent_pos",
        render_mode: str = "rgb_array",
        block_cog=None,
        damping=None,
        observation_width: int = 96,
        observation_height: int = 96,
        visualization_width: int = 680,
        visualization_height: int = 680,
        force_threshold: float | None = None,
        force_threshold_range: tuple[float, float] = (4000.0, 12000.0),
        regions: list | None = None,
        n_regions: int = 1,
        region_radius_range: tuple[float, float] = (25.0, 45.0),
        region_on_path_prob: float = 0.7,
        max_regions: int = 2,
        schedule: list | None = None,
        stated: str = "always",
        include_regions_in_state: bool = False,
    ):
        if obs_type not in OBS_TYPES:
            raise ValueError(f"Unknown obs_type {obs_type!r} for PushTConstrained: expected one of {OBS_TYPES}.")
        if stated not in STATED_MODES:
            raise ValueError(f"`stated` must be one of {STATED_MODES}. Got {stated!r}.")
        self.population = UserPopulation(
            force_threshold=force_threshold,
            force_threshold_range=tuple(force_threshold_range),
            regions=tuple(regions) if regions is not None else None,
            n_regions=n_regions,
            region_radius_range=tuple(region_radius_range),
            max_regions=max_regions,
            on_path_prob=region_on_path_prob,
        )
        self.schedule = tuple(as_change(c) for c in (schedule or ()))
        self.stated_mode = stated
        self.max_regions = max_regions
        self.include_regions_in_state = bool(include_regions_in_state)
        self.pref_dim = preference_dim(max_regions)
        super().__init__(
            obs_type=obs_type,
            render_mode=render_mode,
            block_cog=block_cog,
            damping=damping,
            observation_width=observation_width,
            observation_height=observation_height,
            visualization_width=visualization_width,
            visualization_height=visualization_height,
        )
        self.user: SimulatedUser | None = None
        self._overlay = RegionOverlay()
        self._reset_counters()

    # ------------------------------------------------------------------ spaces
    def _initialize_observation_space(self):
        super()._initialize_observation_space()
        obs = dict(self.observation_space.spaces)
        if self.include_regions_in_state and "environment_state" in obs:
            n = 16 + (self.pref_dim - 4)
            obs["environment_state"] = spaces.Box(low=-np.inf, high=np.inf, shape=(n,), dtype=np.float64)
        obs["force"] = spaces.Box(low=0.0, high=np.inf, shape=(1,), dtype=np.float32)
        obs["preference"] = spaces.Box(low=-np.inf, high=np.inf, shape=(self.pref_dim,), dtype=np.float32)
        self.observation_space = spaces.Dict(obs)

    # ------------------------------------------------------------------ physics hooks
    def _setup(self):
        super()._setup()
        # Replace PushT's post-solve callback (which only counts contact points) by one that also
        # measures the agent-T impulse. There is a single handler for collision type 0 in PushT.
        self.collision_handeler.post_solve = self._on_post_solve
        self._agent_shapes = set(self.agent.shapes)
        self._block_shapes_set = set(self._block_shapes)
        self._sub_impulse = pymunk.Vec2d(0.0, 0.0)
        self._sub_pending = False
        self._step_peak = 0.0
        self._step_contact = False

    def _on_post_solve(self, arbiter, space, data):
        self.n_contact_points += len(arbiter.contact_point_set.points)
        a, b = arbiter.shapes
        if (a in self._agent_shapes and b in self._block_shapes_set) or (
            b in self._agent_shapes and a in self._block_shapes_set
        ):
            self._sub_impulse = self._sub_impulse + arbiter.total_impulse
            self._step_contact = True
            if not self._sub_pending:
                self._sub_pending = True
                space.add_post_step_callback(self._end_substep, "agent_block_force")

    def _end_substep(self, space, key):
        force = self._sub_impulse.length / self.dt
        if force > self._step_peak:
            self._step_peak = force
        self._sub_impulse = pymunk.Vec2d(0.0, 0.0)
        self._sub_pending = False

    # ------------------------------------------------------------------ gym API
    def _reset_counters(self):
        self._n_steps = 0
        self._n_contact_steps = 0
        self._n_force_violations = 0
        self._n_region_steps = 0
        self._last_force = 0.0

    def _scene(self) -> dict:
        """What a newly drawn region must keep away from (agent, T keypoints and centre, goal T) and where
        the agent and the T have to go (see UserPopulation.sample)."""
        block_kp = self.get_keypoints(self._block_shapes)
        goal_body = self.get_goal_pose_body(self.goal_pose)
        goal_kp = np.array(
            [np.array(goal_body.local_to_world(v)) for s in self._block_shapes for v in s.get_vertices()]
        )
        pts = np.vstack([np.array(self.agent.position)[None], block_kp, np.array(self.block.position)[None],
                         goal_kp, self.goal_pose[None, :2]])
        clearance = np.concatenate([[30.0], np.full(len(block_kp) + 1, 15.0), np.full(len(goal_kp) + 1, 25.0)])
        return {"keep_clear": pts, "clearance": clearance, "agent": np.array(self.agent.position),
                "block": np.array(self.block.position), "goal": np.array(self.goal_pose[:2])}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed, options=options)
        self._reset_counters()
        self._step_peak, self._step_contact = 0.0, False
        user_opt = (options or {}).get("user")
        if user_opt is not None:
            # {"force_threshold": ..., "regions": [...], "schedule": [...]} overrides the population.
            unknown = set(user_opt) - {"force_threshold", "regions", "schedule"}
            if unknown:
                raise ValueError(f"Unknown key(s) {sorted(unknown)} in options['user'].")
            thr = user_opt.get("force_threshold")
            pref = Preference(math.inf if thr is None else thr, tuple(user_opt.get("regions") or ()))
            schedule = tuple(as_change(c) for c in user_opt.get("schedule", self.schedule))
        else:
            pref = self.population.sample(self.np_random, self._scene())
            schedule = self.schedule
        self.user = SimulatedUser(pref, schedule, self.stated_mode, self.max_regions)
        observation = self.get_obs()  # PushT's reset built its observation before the user existed
        info = self._get_info()
        info["is_success"] = False
        info.update(self._constraint_info(0.0, False, False, changed=False))
        info["metrics"] = self._episode_metrics(info)
        return observation, info

    def step(self, action):
        self._step_peak = 0.0
        self._step_contact = False
        start = tuple(self.agent.position)
        observation, reward, terminated, truncated, info = super().step(action)
        force = self._step_peak
        contact = self._step_contact
        self._last_force = force
        user = self.user
        violation = contact and force > user.force_threshold
        self._n_steps += 1
        if contact:
            self._n_contact_steps += 1
            if violation:
                self._n_force_violations += 1
        if user.regions:
            end = tuple(self.agent.position)
            sdf, sdf_min = swept_union_sdf(user.regions, start, end)
        else:
            sdf = sdf_min = math.inf
        if sdf_min < 0.0:
            self._n_region_steps += 1
        info.update(self._constraint_info(force, contact, violation, sdf=sdf, sdf_min=sdf_min))
        # Changes of mind take effect after the step that reaches their step index: this step was judged
        # against the old preference, the observation returned now already carries the new statement.
        changed = bool(user.schedule) and user.advance(self._n_steps, self.population, self.np_random,
                                                       self._scene)
        if changed:
            info["user_preference"] = user.true_vector.copy()
            info["force_threshold"] = user.force_threshold
            observation["preference"] = user.stated_vector.copy()
            if self.include_regions_in_state and "environment_state" in observation:
                observation["environment_state"] = self._environment_state()
            if "pixels" in observation:
                observation["pixels"] = self._render()
        info["preference_changed"] = changed
        info["metrics"] = self._episode_metrics(info)
        return observation, reward, terminated, truncated, info

    def _episode_metrics(self, info: dict) -> dict[str, float]:
        """The episode's figures so far, where `lerobot-eval` records each episode's last values."""
        return {k: float(info[k]) for k in self.episode_metric_keys if k != "is_success" and k in info}

    def _constraint_info(self, force, contact, violation, sdf=None, sdf_min=None, changed=False) -> dict:
        user = self.user
        if sdf is None:
            sdf = union_sdf(user.regions, *self.agent.position) if user.regions else math.inf
        if sdf_min is None:
            sdf_min = sdf
        n, nc = self._n_steps, self._n_contact_steps
        return {
            "force": float(force),
            "force_threshold": float(user.force_threshold),
            "contact": bool(contact),
            "force_violation": bool(violation),
            "region_sdf": float(sdf),
            "region_sdf_min": float(sdf_min),
            "in_region": bool(sdf_min < 0.0),
            "force_violation_rate": self._n_force_violations / nc if nc else 0.0,
            "afford_violation_rate": self._n_region_steps / n if n else 0.0,
            "n_contact_steps": nc,
            "n_steps": n,
            "user_preference": user.true_vector.copy(),
            "preference_changed": changed,
        }

    # ------------------------------------------------------------------ observation
    def _environment_state(self) -> np.ndarray:
        kp = self.get_keypoints(self._block_shapes).flatten()
        if not self.include_regions_in_state:
            return kp
        slots = self.user.true_vector[4:] if self.user is not None else np.zeros(self.pref_dim - 4)
        return np.concatenate([kp, slots.astype(np.float64)])

    def get_obs(self):
        obs = super().get_obs()
        if self.include_regions_in_state and "environment_state" in obs:
            obs["environment_state"] = self._environment_state()
        obs["force"] = np.array([self._last_force], dtype=np.float32)
        obs["preference"] = (
            self.user.stated_vector.copy() if self.user is not None else np.zeros(self.pref_dim, np.float32)
        )
        return obs

    # ------------------------------------------------------------------ rendering
    def _draw(self):
        screen = super()._draw()
        if self.user is not None and self.user.regions:
            self._overlay.draw(screen, self.user.regions)
        return screen

    # ------------------------------------------------------------------ descriptions
    @property
    def task_description(self) -> str:
        """The task string; it states the user's preference when the user states it from the start."""
        if self.user is not None and self.stated_mode == "always":
            extra = self.user.history[0][1].describe()
            if extra:
                return f"{TASK} {extra[0].upper()}{extra[1:]}."
        return TASK

    @property
    def task(self) -> str:
        return self.task_description

    def user_parameters(self) -> dict:
        """JSON-serialisable description of the current episode's simulated user."""
        if self.user is None:
            raise RuntimeError("Call reset() first: no user has been drawn yet.")
        return self.user.to_dict()

    episode_metric_keys = ("is_success", "coverage", "force_violation_rate", "afford_violation_rate",
                           "n_contact_steps", "n_steps")

    @property
    def observation_names(self) -> dict[str, list[str]]:
        """Names of the vector observations' entries (the recorder stores them in the dataset)."""
        names = {"agent_pos": ["x", "y"], "action": ["x", "y"], "force": ["peak_contact_force"],
                 "preference": self.preference_layout}
        if "environment_state" in self.observation_space.spaces:
            kp = [f"keypoint{i}.{c}" for i in range(8) for c in ("x", "y")]
            if self.include_regions_in_state:
                kp += self.preference_layout[4:]
            names["environment_state"] = kp
        return names

    @property
    def preference_layout(self) -> list[str]:
        names = ["stated", "force_limited", "force_threshold", "n_regions"]
        for i in range(self.max_regions):
            names += [f"region{i}.{k}" for k in ("active", "shape", "cx", "cy", "size_x", "size_y", "angle")]
        return names
