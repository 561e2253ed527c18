"""The simulated work cell under every caregiving task: the MuJoCo scene with the Gen3 arm, its tool and
the manikin, the arm's TCP controller, the wrist force sensing and the weld-model grasp.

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
from typing import ClassVar

import mujoco  # the package's __init__ has picked the headless GL backend (MUJOCO_GL) by now
import numpy as np

from .geometry import look_at_xyaxes, quat_conj, quat_mul
from .ik import ARM_JOINTS, DlsIK, tool_down_rotation
from .manikin import LIMB_BODIES
from .spec import CONTROL_HZ

ASSETS = Path(__file__).resolve().parent / "assets"

PHYSICS_DT = 0.002
N_SUBSTEPS = int(round(1.0 / (CONTROL_HZ * PHYSICS_DT)))  # 50
SENSE_EVERY = 5  # tasks sample contacts every 5 physics steps (100 Hz)
MAX_TCP_STEP = 0.04  # m per control step (0.4 m/s)
MAX_TCP_LEAD = 0.08  # m between the TCP target and the measured TCP


class Gen3Workcell:
    """The scene, arm, sensing and grasp half of a caregiving env (``CaregivingEnv`` adds the gym API).

    A subclass sets ``task_name``, ``spec_`` (the task's ``TaskSpec``) and ``action_dim``, and calls
    ``_build_workcell``; the class attributes below place the scene camera, the arm's home and what the
    tool can grasp.
    """

    scene_file: ClassVar[str] = ""
    camera_eye: ClassVar[tuple] = (1.5, -1.5, 1.5)
    camera_target: ClassVar[tuple] = (0.5, 0.0, 0.6)
    camera_fovy: ClassVar[float] = 50.0
    home_tcp: ClassVar[tuple] = (0.45, 0.0, 0.9)
    tool_yaw: ClassVar[float] = 0.0
    graspable: ClassVar[tuple[str, ...]] = ()
    _dynamic_sites: ClassVar[tuple[str, ...]] = ()

    def _build_workcell(self) -> None:
        """Compile the scene, cache its ids and solve the arm's home posture."""
        self.model = self._build_model()
        self.data = mujoco.MjData(self.model)
        self._cache_ids()
        self.R_tool = tool_down_rotation(self.tool_yaw)
        self.ik = DlsIK(self.model, "gen3/tool/tcp")
        self.q_home = self._solve_home()
        self.ik.q_home = self.q_home.copy()
        self._acc6 = np.zeros(6)  # mj_objectAcceleration's output buffer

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

    def _gripper_state(self) -> float:
        if self.spec_.tool == "gripper":
            opening = float(np.sum(self.data.qpos[self.finger_qadr]))
            return float(np.clip(1.0 - opening / 0.1, 0.0, 1.0))
        if self.spec_.tool == "holder":
            return 1.0 if self._held else 0.0
        return 0.0

    # ------------------------------------------------------------------ force sensing (wrist F/T sensor)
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

    # ------------------------------------------------------------------ control
    def _drive(self, a: np.ndarray) -> None:
        """One control step: move the TCP target towards ``a[:3]``, solve the IK, command the grasp and run
        the physics, sampling the wrist sensor every ``SENSE_EVERY`` physics steps."""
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

    def _on_substep(self) -> None:
        """Called every ``SENSE_EVERY`` physics steps (tasks that clean surfaces use it)."""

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
