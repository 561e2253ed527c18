"""The caregiving environment base class: scene assembly, control, sensing, the observation / info
contract and the per-episode simulated user. The five tasks (``tasks.py``) fill in scenes, users,
success rules and violation measures.

Scene assembly: each task's scene (``assets/<task>.xml``) is loaded with ``mujoco.MjSpec``; the Gen3
(``assets/gen3.xml``) is attached at the scene's ``robot_mount`` site, the task's tool
(``assets/tool_<tool>.xml``) at the arm's ``tool_mount`` and the manikin (``assets/manikin.xml``) at
``manikin_mount``. Names get the prefixes ``gen3/``, ``gen3/tool/`` and ``manikin/``.

Control (``CONTROL_HZ`` = 10 Hz, 50 physics steps of 2 ms each): an action is a tool-centre-point
(TCP) position target in the world frame. The target moves at most ``MAX_TCP_STEP`` per step and stays
within ``MAX_TCP_LEAD`` of the measured TCP; damped-least-squares differential IK on the site
Jacobian (position and a fixed tool orientation, with a null-space pull towards the home posture)
turns it into joint targets for the seven position servos.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import mujoco  # the package's __init__ has picked the headless GL backend (MUJOCO_GL) by now
import numpy as np
from gymnasium import spaces

from .geometry import look_at_xyaxes, quat_conj, quat_mul, rotation_error
from .manikin import LIMB_BODIES
from .preferences import PREFERENCE_DIM, UserPreference, parse_schedule
from .spec import AGENT_POS_DIM, CONTROL_HZ, check_obs_type, get_task_spec

PREFERENCE_NAMES = [
    "stated", "force_threshold", "region_kind", "region_a_x", "region_a_y", "region_a_z", "region_b_x",
    "region_b_y", "region_b_z", "region_radius", "goal_x", "goal_y", "goal_z", "goal_radius", "choice",
]

ASSETS = Path(__file__).resolve().parent / "assets"

PHYSICS_DT = 0.002
N_SUBSTEPS = int(round(1.0 / (CONTROL_HZ * PHYSICS_DT)))  # 50
SENSE_EVERY = 5  # tasks sample contacts every 5 physics steps (100 Hz)
MAX_TCP_STEP = 0.04  # m per control step (0.4 m/s)
MAX_TCP_LEAD = 0.08  # m between the TCP target and the measured TCP
CONTACT_EPS = 0.5  # N: below this a touch is not a contact for the force-violation rate
ARM_JOINTS = tuple(f"gen3/joint_{i}" for i in range(1, 8))
PREFERENCE_MODES = ("stated", "hidden")


def wrap_angle(q: np.ndarray) -> np.ndarray:
    return (np.asarray(q) + np.pi) % (2 * np.pi) - np.pi


def tool_down_rotation(yaw: float) -> np.ndarray:
    """Tool frame pointing straight down (tool z = -world z), tool x at ``yaw`` about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class DlsIK:
    """Damped-least-squares differential IK of one site on the Gen3's seven joints.

    ``solve`` iterates ``dq = J^T (J J^T + lambda^2 I)^-1 e + (I - J^+ J) k (q_home - q)`` on a scratch
    ``MjData`` (kinematics only), ``e`` stacking the position error and the weighted orientation error.
    """

    def __init__(self, model: mujoco.MjModel, site: str, joints=ARM_JOINTS, damping: float = 0.05,
                 rot_weight: float = 0.4, null_gain: float = 0.1, max_dq: float = 0.35):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = model.site(site).id
        jids = [model.joint(j).id for j in joints]
        self.qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([model.jnt_dofadr[j] for j in jids])
        self.limited = np.array([bool(model.jnt_limited[j]) for j in jids])
        rng = np.array([model.jnt_range[j] for j in jids])
        margin = np.deg2rad(2.0)
        self.lo = np.where(self.limited, rng[:, 0] + margin, -np.inf)
        self.hi = np.where(self.limited, rng[:, 1] - margin, np.inf)
        self.damping = damping
        self.rot_weight = rot_weight
        self.null_gain = null_gain
        self.max_dq = max_dq
        self.q_home = np.zeros(len(joints))
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site_id].copy(), self.data.site_xmat[self.site_id].reshape(3, 3).copy()

    def solve(self, q0: np.ndarray, p_target: np.ndarray, R_target: np.ndarray, iters: int = 4,
              tol: float = 1e-4) -> tuple[np.ndarray, float]:
        q = np.array(q0, dtype=float)
        m, d, sid = self.model, self.data, self.site_id
        lam2 = self.damping**2
        err = np.inf
        for _ in range(iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p = d.site_xpos[sid]
            R = d.site_xmat[sid].reshape(3, 3)
            e = np.concatenate([p_target - p, self.rot_weight * rotation_error(R_target, R)])
            err = float(np.linalg.norm(e[:3]))
            mujoco.mj_jacSite(m, d, self._jp, self._jr, sid)
            J = np.vstack([self._jp[:, self.dadr], self.rot_weight * self._jr[:, self.dadr]])
            JJt = J @ J.T + lam2 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, e)
            null = np.eye(len(q)) - np.linalg.pinv(J, rcond=1e-3) @ J  # exact projector: no task-space leak
            dq += null @ (self.null_gain * wrap_angle(self.q_home - q))
            n = np.linalg.norm(dq)
            if n > self.max_dq:
                dq *= self.max_dq / n
            q = np.clip(q + dq, self.lo, self.hi)
            if err < tol and np.linalg.norm(e[3:]) < 10 * tol:
                break
        p, R = self.fk(q)
        return q, float(np.linalg.norm(p_target - p))


class CaregivingEnv(gym.Env):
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
    scene_file: ClassVar[str] = ""
    camera_eye: ClassVar[tuple] = (1.5, -1.5, 1.5)
    camera_target: ClassVar[tuple] = (0.5, 0.0, 0.6)
    camera_fovy: ClassVar[float] = 50.0
    home_tcp: ClassVar[tuple] = (0.45, 0.0, 0.9)
    tool_yaw: ClassVar[float] = 0.0
    workspace_low: ClassVar[tuple] = (-0.5, -0.5, 0.3)
    workspace_high: ClassVar[tuple] = (1.0, 0.8, 1.4)
    graspable: ClassVar[tuple[str, ...]] = ()
    _dynamic_sites: ClassVar[tuple[str, ...]] = ()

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
        check_obs_type(obs_type)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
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

        self.model = self._build_model()
        self.data = mujoco.MjData(self.model)
        self._cache_ids()
        self.R_tool = tool_down_rotation(self.tool_yaw)
        self.ik = DlsIK(self.model, "gen3/tool/tcp")
        self.q_home = self._solve_home()
        self.ik.q_home = self.q_home.copy()

        lo = np.array(self.workspace_low, dtype=np.float32)
        hi = np.array(self.workspace_high, dtype=np.float32)
        if self.action_dim == 4:
            lo, hi = np.append(lo, 0.0).astype(np.float32), np.append(hi, 1.0).astype(np.float32)
        self.action_space = spaces.Box(lo, hi, dtype=np.float32)
        obs_spaces = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (AGENT_POS_DIM,), np.float64),
            "environment_state": spaces.Box(-np.inf, np.inf, (self.spec_.env_state_dim,), np.float64),
            "force": spaces.Box(0.0, np.inf, (1,), np.float32),
            "preference": spaces.Box(-np.inf, np.inf, (PREFERENCE_DIM,), np.float32),
        }
        if obs_type == "pixels_agent_pos":
            img = spaces.Box(0, 255, (self.observation_height, self.observation_width, 3), np.uint8)
            obs_spaces["pixels"] = spaces.Dict({"scene": img, "wrist": img})
        self.observation_space = spaces.Dict(obs_spaces)

        self._obs_renderer: mujoco.Renderer | None = None
        self._vis_renderer: mujoco.Renderer | None = None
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
        self._acc6 = np.zeros(6)

    # ------------------------------------------------------------------ scene
    def _build_model(self) -> mujoco.MjModel:
        spec = mujoco.MjSpec.from_file(str(ASSETS / self.scene_file))
        arm = mujoco.MjSpec.from_file(str(ASSETS / "gen3.xml"))
        tool = mujoco.MjSpec.from_file(str(ASSETS / f"tool_{self.spec_.tool}.xml"))
        arm.attach(tool, site=arm.site("tool_mount"), prefix="tool/")
        spec.attach(arm, site=spec.site("robot_mount"), prefix="gen3/")
        spec.attach(mujoco.MjSpec.from_file(str(ASSETS / "manikin.xml")), site=spec.site("manikin_mount"),
                    prefix="manikin/")
        spec.worldbody.add_camera(name="scene", pos=list(self.camera_eye),
                                  xyaxes=list(look_at_xyaxes(self.camera_eye, self.camera_target)),
                                  fovy=self.camera_fovy)
        # the user's region and goal, drawn only when asked for (site group 5 is hidden by default)
        spec.worldbody.add_site(name="region_viz", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0.01, 0.01], pos=[0, 0, -1],
                                rgba=[0.95, 0.1, 0.1, 0.3], group=5)
        spec.worldbody.add_site(name="goal_viz", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0.01, 0.01], pos=[0, 0, -1],
                                rgba=[0.1, 0.85, 0.25, 0.3], group=5)
        for obj in self.graspable:
            spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY, name=f"hold_{obj}",
                              name1=obj, name2="gen3/tool/tool", active=False,
                              solref=[0.004, 1.0], solimp=[0.99, 0.999, 0.001, 0.5, 2.0])
            spec.add_exclude(bodyname1=obj, bodyname2="gen3/tool/tool")
        self._customize_spec(spec)
        model = spec.compile()
        if abs(model.opt.timestep - PHYSICS_DT) > 1e-12:
            raise RuntimeError(f"{self.scene_file}: timestep {model.opt.timestep} != {PHYSICS_DT} s")
        # sites moved at run time must not keep the compiler's "same frame as the body" shortcut
        for name in ("region_viz", "goal_viz", *self._dynamic_sites):
            model.site_sameframe[model.site(name).id] = 0
        return model

    def _customize_spec(self, spec: mujoco.MjSpec) -> None:
        """Task hook: add sites, geoms, equalities before compiling."""

    def _cache_ids(self) -> None:
        m = self.model
        jids = [m.joint(j).id for j in ARM_JOINTS]
        self.arm_qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self.arm_dadr = np.array([m.jnt_dofadr[j] for j in jids])
        self.arm_act = np.array([m.actuator(j).id for j in ARM_JOINTS])
        self.tcp_sid = m.site("gen3/tool/tcp").id
        self.tool_bid = m.body("gen3/tool/tool").id
        self.ft_sid = m.site("gen3/tool/ft").id
        s = m.sensor("gen3/tool/ft_force")
        self.ft_adr = int(m.sensor_adr[s.id])
        # every geom of the tool subtree
        tool_bodies = {b for b in range(m.nbody) if self._is_descendant(b, self.tool_bid)}
        self.tool_geom = np.array([m.geom_bodyid[g] in tool_bodies for g in range(m.ngeom)])
        self.tool_mass = float(m.body_subtreemass[self.tool_bid])
        self.manikin_body = {name: m.body(f"manikin/{name}").id for name in (*LIMB_BODIES, "pelvis")}
        self.eq_id = {obj: m.equality(f"hold_{obj}").id for obj in self.graspable}
        self.obj_bid = {obj: m.body(obj).id for obj in self.graspable}
        self.obj_mass = {obj: float(m.body_subtreemass[self.obj_bid[obj]]) for obj in self.graspable}
        self.grasp_zone_sid = m.site("gen3/tool/grasp_zone").id if self.graspable else -1
        if self.spec_.tool == "gripper":
            self.finger_act = np.array([m.actuator("gen3/tool/finger_l").id, m.actuator("gen3/tool/finger_r").id])
            self.finger_qadr = np.array([m.jnt_qposadr[m.joint("gen3/tool/finger_l").id],
                                         m.jnt_qposadr[m.joint("gen3/tool/finger_r").id]])
        self.geom_body = np.asarray(m.geom_bodyid)

    def _base_xy(self) -> np.ndarray:
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self.model.body("gen3/base_link").id][:2].copy()

    def _is_descendant(self, body: int, ancestor: int) -> bool:
        while body != 0:
            if body == ancestor:
                return True
            body = int(self.model.body_parentid[body])
        return ancestor == 0

    def _solve_home(self) -> np.ndarray:
        bx, by = self._base_xy()
        heading = math.atan2(self.home_tcp[1] - by, self.home_tcp[0] - bx)
        # an elbow-up, tool-down posture facing the home TCP (joint 1 turns about -z of the world)
        q = np.array([-heading, np.deg2rad(-20), 0.0, np.deg2rad(130), 0.0, np.deg2rad(60), 0.0])
        self.ik.q_home = q.copy()
        q, err = self.ik.solve(q, np.asarray(self.home_tcp, dtype=float), self.R_tool, iters=300, tol=1e-6)
        if err > 1e-3:
            raise RuntimeError(f"{self.task_name}: home TCP {self.home_tcp} unreachable (IK error {err:.4f} m).")
        return q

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

    def _on_substep(self) -> None:
        """Called every ``SENSE_EVERY`` physics steps (tasks that clean surfaces use it)."""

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
    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.tcp_sid].copy()

    def tcp_mat(self) -> np.ndarray:
        return self.data.site_xmat[self.tcp_sid].reshape(3, 3).copy()

    def arm_qpos(self) -> np.ndarray:
        return self.data.qpos[self.arm_qadr].copy()

    @property
    def held_object(self) -> str | None:
        return self._held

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

    def _gripper_state(self) -> float:
        if self.spec_.tool == "gripper":
            opening = float(np.sum(self.data.qpos[self.finger_qadr]))
            return float(np.clip(1.0 - opening / 0.1, 0.0, 1.0))
        if self.spec_.tool == "holder":
            return 1.0 if self._held else 0.0
        return 0.0

    def _com_acceleration(self, body: int) -> np.ndarray:
        """Linear acceleration [m/s^2, world] of ``body``'s centre of mass, gravity included the way an
        accelerometer reads it (+g upwards at rest)."""
        # mjOBJ_BODY: the body's inertial frame, i.e. at its centre of mass
        mujoco.mj_objectAcceleration(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, body, self._acc6, 0)
        return self._acc6[3:]

    def measured_force_vector(self) -> np.ndarray:
        """The force the tool (with a held object) exerts on its surroundings [N, world frame], from the
        wrist force sensor with the payload's weight and inertia removed -- what an F/T sensor with
        tool-load compensation reports.

        MuJoCo's force sensor reads the force ``P`` the bracelet exerts on the tool subtree. Newton for
        the payload, ``P + C + m g = m a``, gives the contact force ``-C = P - m (a - g)``, ``a - g`` being
        what an accelerometer at the payload's centre of mass reads."""
        d = self.data
        f_site = d.sensordata[self.ft_adr:self.ft_adr + 3]
        f_world = d.site_xmat[self.ft_sid].reshape(3, 3) @ f_site
        f = f_world - self.tool_mass * self._com_acceleration(self.tool_bid)
        if self._held:
            f = f - self.obj_mass[self._held] * self._com_acceleration(self.obj_bid[self._held])
        return f

    def measured_force(self) -> float:
        return float(np.linalg.norm(self.measured_force_vector()))

    def _tool_touching(self) -> bool:
        """Whether the tool (or the held object) touches anything right now."""
        d = self.data
        if d.ncon == 0:
            return False
        g = np.asarray(d.contact.geom[: d.ncon], dtype=int)
        t = self.tool_geom[g]
        if self._held:
            t |= self.geom_body[g] == self.obj_bid[self._held]
        return bool(np.any(t[:, 0] != t[:, 1]))

    def _sense(self) -> None:
        """The 100 Hz wrist sensor loop: peak force and contact over the control step."""
        self._peak_force = max(self._peak_force, self.measured_force())
        self._touched = self._touched or self._tool_touching()

    def tool_contacts(self) -> list[tuple[int, int, np.ndarray]]:
        """(tool-side geom, other geom, world contact force) for every contact of the tool / held object."""
        d = self.data
        out = []
        held_bid = self.obj_bid[self._held] if self._held else -1
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            t1 = self.tool_geom[g1] or self.geom_body[g1] == held_bid
            t2 = self.tool_geom[g2] or self.geom_body[g2] == held_bid
            if t1 == t2:
                continue
            mujoco.mj_contactForce(self.model, d, i, f6)
            frame = c.frame.reshape(3, 3)
            f_world = frame.T @ f6[:3]
            out.append((g1, g2, f_world) if t1 else (g2, g1, -f_world))
        return out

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
        self._sync_region_viz()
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
        m, d = self.model, self.data
        p_now = self.tcp_pos()
        delta = a[:3] - self._p_des
        n = float(np.linalg.norm(delta))
        target = self._p_des + (delta * (MAX_TCP_STEP / n) if n > MAX_TCP_STEP else delta)
        lead = target - p_now
        nl = float(np.linalg.norm(lead))
        if nl > MAX_TCP_LEAD:
            target = p_now + lead * (MAX_TCP_LEAD / nl)
        q_prev = self._q_des
        self._q_des, self._ik_err = self.ik.solve(self._q_des, target, self.R_tool)
        self._p_des = target
        if self.action_dim == 4:
            self._command_grasp(a[3] >= 0.5)
        elif self.graspable:
            self._command_grasp(True)
        self._peak_force, self._touched = 0.0, False
        for k in range(N_SUBSTEPS):
            # joint targets ramp linearly over the control period (the servo loop's interpolation)
            d.ctrl[self.arm_act] = q_prev + ((k + 1) / N_SUBSTEPS) * (self._q_des - q_prev)
            mujoco.mj_step(m, d)
            if (k + 1) % SENSE_EVERY == 0:
                self._sense()
                self._on_substep()
        self._step_count += 1
        self._apply_schedule()
        ev = self._evaluate()
        metrics = self._step_metrics(count=True)
        obs = self._get_obs()
        info = self._get_info(ev, metrics)
        reward = float(ev["progress"])
        return obs, reward, bool(ev["terminate"]), False, info

    # ------------------------------------------------------------------ grasping (weld model)
    def _object_in_zone(self, obj: str) -> bool:
        R = self.data.site_xmat[self.grasp_zone_sid].reshape(3, 3)
        rel = R.T @ (self.data.xipos[self.obj_bid[obj]] - self.data.site_xpos[self.grasp_zone_sid])
        return bool(np.all(np.abs(rel) <= self.model.site_size[self.grasp_zone_sid]))

    def _attach(self, obj: str) -> None:
        m, d = self.model, self.data
        eq, b1, b2 = self.eq_id[obj], self.obj_bid[obj], self.tool_bid
        # relpose = pose of body2 (tool) in the frame of body1 (object)
        R1 = d.xmat[b1].reshape(3, 3)
        m.eq_data[eq, 0:3] = 0.0
        m.eq_data[eq, 3:6] = R1.T @ (d.xpos[b2] - d.xpos[b1])
        m.eq_data[eq, 6:10] = quat_mul(quat_conj(d.xquat[b1]), d.xquat[b2])
        m.eq_data[eq, 10] = 1.0
        d.eq_active[eq] = 1
        self._held = obj

    def _release(self) -> None:
        if self._held is not None:
            self.data.eq_active[self.eq_id[self._held]] = 0
            self._held = None

    def _command_grasp(self, close: bool) -> None:
        if self.spec_.tool == "gripper":
            self.data.ctrl[self.finger_act] = 0.0 if close else 0.05
        if close and self._held is None:
            for obj in self.graspable:
                if self._can_grasp(obj) and self._object_in_zone(obj):
                    self._attach(obj)
                    break
        elif not close:
            self._release()

    def _can_grasp(self, obj: str) -> bool:
        return True

    # ------------------------------------------------------------------ preferences
    def _apply_schedule(self) -> None:
        while self._schedule and self._schedule[0]["step"] <= self._step_count:
            entry = self._schedule.pop(0)
            overrides = {k: v for k, v in entry.items() if k not in ("step", "stated")}
            self.user = self.user.with_overrides(overrides)
            if entry.get("stated", True):
                self._stated = True
            self._sync_region_viz()

    def _sync_region_viz(self) -> None:
        m = self.model
        sid, gid = m.site("region_viz").id, m.site("goal_viz").id
        r = self.user.region
        m.site_rgba[sid, 3] = 0.3 if r.active else 0.0
        a, b = np.asarray(r.a), np.asarray(r.b)
        if r.kind == "sphere":
            m.site_type[sid] = mujoco.mjtGeom.mjGEOM_SPHERE
            m.site_pos[sid], m.site_size[sid] = a, [r.radius, r.radius, r.radius]
            m.site_quat[sid] = [1, 0, 0, 0]
        elif r.kind == "capsule":
            axis = b - a
            half = float(np.linalg.norm(axis)) / 2
            m.site_type[sid] = mujoco.mjtGeom.mjGEOM_CAPSULE
            m.site_pos[sid], m.site_size[sid] = (a + b) / 2, [r.radius, half, 0]
            q = np.zeros(4)
            mujoco.mju_quatZ2Vec(q, axis / max(2 * half, 1e-9))
            m.site_quat[sid] = q
        elif r.kind == "box":
            m.site_type[sid] = mujoco.mjtGeom.mjGEOM_BOX
            m.site_pos[sid], m.site_size[sid] = a, b
            m.site_quat[sid] = [1, 0, 0, 0]
        g = self.user.goal
        m.site_rgba[gid, 3] = 0.3 if g is not None else 0.0
        if g is not None:
            gr = max(self.user.goal_radius, 0.015)
            m.site_pos[gid], m.site_size[gid] = g, [gr, gr, gr]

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
            obs["pixels"] = {
                "scene": self._render_camera("scene", self._get_obs_renderer()),
                "wrist": self._render_camera("gen3/wrist", self._get_obs_renderer()),
            }
        return obs

    # ------------------------------------------------------------------ rendering
    def _get_obs_renderer(self) -> mujoco.Renderer:
        if self._obs_renderer is None:
            self._obs_renderer = mujoco.Renderer(self.model, self.observation_height, self.observation_width)
        return self._obs_renderer

    def _render_camera(self, camera: str, renderer: mujoco.Renderer, show_regions: bool = False) -> np.ndarray:
        if show_regions:
            opt = mujoco.MjvOption()
            opt.sitegroup[5] = 1
            renderer.update_scene(self.data, camera=camera, scene_option=opt)
        else:
            renderer.update_scene(self.data, camera=camera)
        return renderer.render().copy()

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; nothing to render.")
            return None
        if self._vis_renderer is None:
            self._vis_renderer = mujoco.Renderer(self.model, self.visualization_height, self.visualization_width)
        return self._render_camera("scene", self._vis_renderer)

    def render_camera(self, camera: str = "scene", width: int | None = None, height: int | None = None,
                      high_quality: bool = False, show_regions: bool = False) -> np.ndarray:
        """An image from ``"scene"`` or ``"wrist"`` at any size (docs, videos). ``high_quality`` turns on
        shadows and 4x multisampling, which the observation cameras leave off for speed;
        ``show_regions`` draws the user's region to avoid (red) and goal (green)."""
        name = {"scene": "scene", "wrist": "gen3/wrist"}.get(camera)
        if name is None:
            raise ValueError(f"Unknown camera {camera!r}; choose 'scene' or 'wrist'.")
        m = self.model
        saved = (m.vis.quality.offsamples, m.light_castshadow.copy())
        if high_quality:
            m.vis.quality.offsamples = 4
            m.light_castshadow[:] = 1
        r = mujoco.Renderer(m, height or self.visualization_height, width or self.visualization_width)
        try:
            return self._render_camera(name, r, show_regions)
        finally:
            r.close()
            m.vis.quality.offsamples, m.light_castshadow[:] = saved[0], saved[1]

    def close(self):
        for r in (self._obs_renderer, self._vis_renderer):
            if r is not None:
                r.close()
        self._obs_renderer = self._vis_renderer = None

    # ------------------------------------------------------------------ helpers for tasks
    def set_body_pose(self, body: str, pos=None, quat=None) -> None:
        """Move a static (joint-less) body of the compiled model, e.g. a manikin segment."""
        bid = self.model.body(body).id
        if pos is not None:
            self.model.body_pos[bid] = pos
        if quat is not None:
            self.model.body_quat[bid] = np.asarray(quat) / np.linalg.norm(quat)

    def set_free_body(self, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        jid = self.model.body(body).jntadr[0]
        adr = self.model.jnt_qposadr[jid]
        self.data.qpos[adr:adr + 3] = pos
        self.data.qpos[adr + 3:adr + 7] = quat
        dadr = self.model.jnt_dofadr[jid]
        self.data.qvel[dadr:dadr + 6] = 0.0

    def site_pos(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.model.site(name).id].copy()

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self.model.body(name).id].copy()
