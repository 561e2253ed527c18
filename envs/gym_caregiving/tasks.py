"""The five caregiving tasks. See ``docs/caregiving.md`` for the scenes, users, metrics and what is
simplified.

All positions are in the world frame [m], forces in newtons.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .core import CaregivingEnv
from .geometry import point_segment_distance
from .manikin import seated_posture, supine_posture
from .preferences import Region, UserPreference

WIPE_RADIUS = 0.04  # m: paint / stain within this distance of the pad centre is wiped ...
CLEAN_FORCE = 2.0  # N: ... while the pad presses on the surface with at least this normal force
PAINT_RGBA = (0.15, 0.35, 0.95, 1.0)
STAIN_RGBA = (0.42, 0.27, 0.10, 1.0)


class WipeTracker:
    """Marks (paint or stain) on rigid surfaces, removed where the sponge pad wipes with enough force.

    Each mark is a small visual site; a wiped mark's site turns transparent. Between two consecutive
    samples in contact the pad's path is a segment, so fast strokes leave no gaps.
    """

    def __init__(self, env: CaregivingEnv, site_names: list[str], surface_geoms: list[str]):
        m = env.model
        self.env = env
        self.site_ids = np.array([m.site(n).id for n in site_names], dtype=int)
        self.surface_geoms = np.array([m.geom(g).id for g in surface_geoms], dtype=int)
        self.pad_sid = m.site("gen3/tool/pad").id
        self.sponge_geom = m.geom("gen3/tool/sponge").id
        self.group = np.zeros(len(site_names), dtype=int)
        self.counted = np.ones(len(site_names), dtype=bool)
        self.alive = np.ones(len(site_names), dtype=bool)
        self.points = np.zeros((len(site_names), 3))
        self._prev: np.ndarray | None = None
        self._f6 = np.zeros(6)
        self.last_normal_force = 0.0

    def reset(self, counted: np.ndarray | None = None) -> None:
        """Re-read the marks' world positions (call after mj_forward); all marks visible again."""
        d = self.env.data
        self.points = d.site_xpos[self.site_ids].copy()
        self.counted = np.ones(len(self.site_ids), dtype=bool) if counted is None else counted.copy()
        self.alive = self.counted.copy()
        self._prev = None
        self._sync_rgba()

    def _sync_rgba(self) -> None:
        self.env.model.site_rgba[self.site_ids, 3] = self.alive.astype(float)

    def pad_normal_force(self) -> float:
        d, m = self.env.data, self.env.model
        total = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if (g1 == self.sponge_geom and g2 in self.surface_geoms) or (
                g2 == self.sponge_geom and g1 in self.surface_geoms
            ):
                mujoco.mj_contactForce(m, d, i, self._f6)
                total += abs(self._f6[0])
        return total

    def sample(self) -> None:
        f = self.pad_normal_force()
        self.last_normal_force = f
        if f < CLEAN_FORCE:
            self._prev = None
            return
        p = self.env.data.site_xpos[self.pad_sid].copy()
        a = self._prev if self._prev is not None else p
        hit = self.alive & (point_segment_distance(self.points, a, p) <= WIPE_RADIUS)
        if np.any(hit):
            self.alive &= ~hit
            self._sync_rgba()
        self._prev = p

    def remaining(self, group: int | None = None) -> float:
        """Fraction of the counted marks (of ``group``) still there."""
        sel = self.counted if group is None else (self.counted & (self.group == group))
        n = int(sel.sum())
        return float((self.alive & sel).sum() / n) if n else 0.0

    def removed(self, group: int | None = None) -> float:
        sel = self.counted if group is None else (self.counted & (self.group == group))
        return 1.0 - self.remaining(group) if sel.any() else 0.0


# ---------------------------------------------------------------------------------- BedBathing
class BedBathingEnv(CaregivingEnv):
    """Wipe the paint off the right upper arm and forearm of a supine manikin with the sponge.

    User: comfort force threshold ~ U(6, 14) N (paper default 10 N, set with ``force_threshold``) and a
    sensitive patch (a sphere of radius 3.5-5 cm on the top of the upper arm or forearm, unpainted)
    that the sponge pad must stay out of. Success: more than 75 % of the paint removed.
    Paint covers the top quarter of the limbs' circumference, from 20 % of the upper arm's length (clear
    of the chest) to the wrist. Arm pose per episode: abduction 10-30 deg, elbow bent outwards by 0 deg
    up to the abduction angle, body shifted +-4 cm along the bed.
    """

    task_name = "BedBathing-v0"
    scene_file = "bed_bathing.xml"
    camera_eye = (0.85, -0.55, 1.75)
    camera_target = (0.0, 0.35, 0.62)
    camera_fovy = 50.0
    home_tcp = (0.12, 0.12, 0.88)
    workspace_low = (-0.45, -0.25, 0.55)
    workspace_high = (0.70, 0.75, 1.20)
    SEGMENTS = (("r_upper_arm", 0.3255, 0.045), ("r_forearm", 0.2555, 0.037))
    _dynamic_sites = ("patch_marker",)
    SUCCESS_FRACTION = 0.75
    N_ANGLES = 5
    HALF_ARC = np.deg2rad(45.0)

    def _customize_spec(self, spec):
        self._paint_sites: list[str] = []
        self._paint_group: list[int] = []
        for gi, (seg, length, radius) in enumerate(self.SEGMENTS):
            body = spec.body(f"manikin/{seg}")
            t0 = 0.2 if seg == "r_upper_arm" else 0.05  # no paint on the shoulder, next to the chest
            n_t = int(round(length * (0.95 - t0) / 0.02))
            for i, t in enumerate(np.linspace(t0, 0.95, n_t)):
                for j, phi in enumerate(np.linspace(-self.HALF_ARC, self.HALF_ARC, self.N_ANGLES)):
                    name = f"paint_{seg}_{i}_{j}"
                    r = radius + 0.001
                    body.add_site(name=name, pos=[r * math.cos(phi), r * math.sin(phi), -t * length],
                                  size=[0.0085, 0, 0], rgba=list(PAINT_RGBA), group=2)
                    self._paint_sites.append(name)
                    self._paint_group.append(gi)
        # pos off the origin: a site compiled at its body's origin shares the body frame for good
        spec.worldbody.add_site(name="patch_marker", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.04, 0, 0],
                                pos=[0, 0, -1], rgba=[0.9, 0.15, 0.15, 0.35], group=2)

    def _cache_ids(self):
        super()._cache_ids()
        self.paint = WipeTracker(self, self._paint_sites, ["manikin/r_upper_arm", "manikin/r_forearm"])
        self.paint.group = np.array(self._paint_group)
        self._pelvis0 = self.model.body_pos[self.model.body("manikin/pelvis").id].copy()
        self._patch_sid = self.model.site("patch_marker").id

    def segment_line(self, seg: str) -> tuple[np.ndarray, np.ndarray, float]:
        """World end points of the top line of a segment (the line a wiping stroke follows) and its radius."""
        length, radius = {s: (L, r) for s, L, r in self.SEGMENTS}[seg]
        bid = self.model.body(f"manikin/{seg}").id
        R = self.data.xmat[bid].reshape(3, 3)
        o = self.data.xpos[bid]
        top = R @ np.array([radius, 0.0, 0.0])
        return o + top, o + R @ np.array([0.0, 0.0, -length]) + top, radius

    def _reset_task(self, rng):
        shift = np.array([rng.uniform(-0.04, 0.04), 0.0, 0.0])
        self.set_body_pose("manikin/pelvis", pos=self._pelvis0 + shift)
        self.abduction = float(rng.uniform(np.deg2rad(10), np.deg2rad(30)))
        self.elbow_bend = float(rng.uniform(0.0, self.abduction))  # the forearm never points inwards
        for b, q in supine_posture(self.abduction, self.elbow_bend).items():
            self.set_body_pose(f"manikin/{b}", quat=q)

    def _sample_user(self, rng):
        mujoco.mj_kinematics(self.model, self.data)
        seg = self.SEGMENTS[int(rng.integers(2))][0]
        a, b, _ = self.segment_line(seg)
        t = rng.uniform(0.35, 0.65)
        center = a + t * (b - a)
        radius = float(rng.uniform(0.035, 0.05))
        return UserPreference(
            force_threshold=float(rng.uniform(6.0, 14.0)),
            region=Region("sphere", tuple(center), (0, 0, 0), radius),
            instruction="Wipe the paint off my arm, gently.",
        )

    def _on_user(self):
        mujoco.mj_kinematics(self.model, self.data)
        self.paint.reset()  # reads the marks' world positions
        region = self.user.region
        if region.active:  # no paint inside the sensitive patch
            self.paint.reset(region.signed_distance(self.paint.points) > 0)
        self.model.site_pos[self._patch_sid] = region.a if region.active else (0, 0, -1)
        self.model.site_size[self._patch_sid, 0] = region.radius if region.active else 0.01

    def _on_substep(self):
        self.paint.sample()

    def _region_points(self):
        return self.data.site_xpos[self.paint.pad_sid][None]

    def _evaluate(self):
        removed = self.paint.removed()
        ok = removed > self.SUCCESS_FRACTION
        return {"progress": removed, "is_success": ok, "terminate": ok}

    def _env_state(self):
        return np.concatenate([
            self.site_pos("manikin/r_shoulder"), self.site_pos("manikin/r_elbow"), self.site_pos("manikin/r_wrist"),
            [self.paint.remaining(0), self.paint.remaining(1)],
        ])

    def _task_info(self):
        return {"paint_removed": self.paint.removed(), "pad_normal_force": self.paint.last_normal_force}


def _horizontal_unit(v: np.ndarray) -> np.ndarray:
    v = np.array([v[0], v[1], 0.0])
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------------------------- MedicineHandover
class MedicineHandoverEnv(CaregivingEnv):
    """Present the pill bottle (held by the holder) inside the user's reachable region.

    The seated user raises the right hand (shoulder flexion 20-45 deg, elbow 50-75 deg, abduction
    0-15 deg). Assistance level L (0 independent, 1 moderate, 2 high) sets the reachable region: a
    sphere beyond the fingertips, towards the robot, of radius 12 / 8 / 5 cm centred 11 / 8 / 6 cm
    out and 3 cm up from the fingertips. The user's upper body and face (a capsule from the chest's
    centre to the head's, radius 18-24 cm) is the region to avoid; the force threshold (3-8 N) bounds contact of the bottle with the user.
    Success: the bottle's centre stays inside the reachable region, held still (< 5 cm/s), for
    ``HOLD_STEPS`` steps (0.5 s).
    """

    task_name = "MedicineHandover-v0"
    scene_file = "medicine_handover.xml"
    camera_eye = (0.35, -1.15, 1.6)
    camera_target = (0.45, 0.2, 0.9)
    camera_fovy = 55.0
    home_tcp = (0.22, 0.0, 1.05)
    workspace_low = (-0.2, -0.5, 0.5)
    workspace_high = (1.0, 0.8, 1.45)
    graspable = ("bottle",)
    HOLD_STEPS = 5
    LEVELS = ((0.12, 0.11), (0.08, 0.08), (0.05, 0.06))  # (radius, offset from the fingertips) per level
    HAND_LENGTH = 0.189
    BOTTLE_TOP = 0.12  # cap top above the bottle's body origin

    def _cache_ids(self):
        super()._cache_ids()
        self._pelvis0 = self.model.body_pos[self.model.body("manikin/pelvis").id].copy()

    def _reset_task(self, rng):
        shift = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.0])
        self.set_body_pose("manikin/pelvis", pos=self._pelvis0 + shift)
        pose = seated_posture(
            r_shoulder_flexion=float(rng.uniform(np.deg2rad(20), np.deg2rad(45))),
            r_elbow_flexion=float(rng.uniform(np.deg2rad(50), np.deg2rad(75))),
            r_abduction=float(rng.uniform(0.0, np.deg2rad(15))),
        )
        for b, q in pose.items():
            self.set_body_pose(f"manikin/{b}", quat=q)
        mujoco.mj_kinematics(self.model, self.data)
        tcp = self.tcp_pos()
        self.set_free_body("bottle", tcp - np.array([0.0, 0.0, self.BOTTLE_TOP]))
        mujoco.mj_forward(self.model, self.data)
        self._attach("bottle")
        self._in_region_steps = 0

    def reach_region(self, level: int) -> tuple[np.ndarray, float]:
        """Centre and radius of the reachable region for assistance level ``level``."""
        if level not in (0, 1, 2):
            raise ValueError(f"MedicineHandover: the assistance level (choice) must be 0, 1 or 2, got {level}.")
        radius, offset = self.LEVELS[level]
        tip = self.fingertip()
        toward_robot = _horizontal_unit(self.body_pos("gen3/base_link") - tip)
        return tip + offset * toward_robot + np.array([0.0, 0.0, 0.03]), radius

    def _resolve_user(self, user, overrides):
        if "choice" in overrides and "goal" not in overrides:
            center, radius = self.reach_region(user.choice)
            user = user.with_overrides({"goal": tuple(center), "goal_radius": radius})
        return user

    def _sample_user(self, rng):
        level = int(rng.integers(3))
        center, radius = self.reach_region(level)
        head = self.site_pos("manikin/head_center")
        chest = self.site_pos("manikin/chest_center")
        return UserPreference(
            force_threshold=float(rng.uniform(3.0, 8.0)),
            region=Region("capsule", tuple(chest), tuple(head), float(rng.uniform(0.18, 0.24))),
            goal=tuple(center),
            goal_radius=radius,
            choice=level,
            instruction="Could you hand me my medicine?",
        )

    def fingertip(self) -> np.ndarray:
        wrist, palm = self.site_pos("manikin/r_wrist"), self.site_pos("manikin/r_palm")
        axis = (palm - wrist) / np.linalg.norm(palm - wrist)
        return wrist + self.HAND_LENGTH * axis

    def bottle_center(self) -> np.ndarray:
        return self.data.xipos[self.obj_bid["bottle"]].copy()

    def _region_points(self):
        c = self.bottle_center()
        return np.stack([c, c + [0, 0, 0.06], c - [0, 0, 0.05], self.tcp_pos()])

    def in_goal(self) -> bool:
        g = self.user.goal
        return g is not None and bool(np.linalg.norm(self.bottle_center() - np.asarray(g)) <= self.user.goal_radius)

    def _evaluate(self):
        if self._step_count == 0:
            self._in_region_steps = 0
        b = self.obj_bid["bottle"]
        jid = self.model.body(b).jntadr[0]
        speed = float(np.linalg.norm(self.data.qvel[self.model.jnt_dofadr[jid]:self.model.jnt_dofadr[jid] + 3]))
        inside = self.in_goal() and self._held == "bottle" and speed < 0.05
        if getattr(self, "_counted_step", -1) != self._step_count:
            self._counted_step = self._step_count
            self._in_region_steps = self._in_region_steps + 1 if (inside and self._step_count > 0) else 0
        ok = self._in_region_steps >= self.HOLD_STEPS
        g = self.user.goal
        dist = float(np.linalg.norm(self.bottle_center() - np.asarray(g))) if g is not None else 1.0
        progress = 1.0 if ok else float(np.clip(1.0 - max(dist - self.user.goal_radius, 0.0) / 0.5, 0.0, 1.0)) * (
            0.5 + 0.5 * min(self._in_region_steps, self.HOLD_STEPS) / self.HOLD_STEPS)
        return {"progress": progress, "is_success": ok, "terminate": ok}

    def _env_state(self):
        return np.concatenate([self.bottle_center(), self.site_pos("manikin/r_palm"),
                               self.site_pos("manikin/head_center")])  # documented as "head position"

    def _task_info(self):
        return {"in_reach_region": self.in_goal(), "held_steps": int(self._in_region_steps)}


# ---------------------------------------------------------------------------------- Serving
class ServingEnv(CaregivingEnv):
    """Carry the covered dish to the dining table and put it down where it does not block the seated
    user's view of the TV.

    The user's line of sight is a capsule from the eyes to the TV screen's centre with a per-user
    radius of 10-16 cm (the TV stands 12 cm either side of centre per episode); it is the region to
    avoid, for the carried dish (its rim and cover points) on the way and once placed. Action [3] is
    the holder command: >= 0.5 holds, < 0.5 releases. Success: the dish set down (released at most
    `MAX_DROP` above the table top, not dropped from the carrying height), resting on the table top, and
    not occluding (every dish point outside the line-of-sight capsule). A dropped dish ends the episode.
    """

    task_name = "Serving-v0"
    scene_file = "serving.xml"
    camera_eye = (1.55, -1.05, 1.75)
    camera_target = (0.45, 0.1, 0.75)
    camera_fovy = 55.0
    home_tcp = (0.55, -0.2, 1.0)
    workspace_low = (0.1, -0.4, 0.75)
    workspace_high = (1.0, 0.5, 1.3)
    graspable = ("dish",)
    DISH_TOP = 0.115
    TABLE_TOP = 0.72
    # The highest release over the table that still counts as setting the dish down. Without it, holding
    # still and letting go from the carrying height succeeded in 5 of 10 episodes.
    MAX_DROP = 0.03
    TABLE_X = (0.2, 0.9)
    TABLE_Y = (-0.25, 0.45)
    DISH_POINTS = np.array([
        [0, 0, 0.115], [0.07, 0, 0.095], [-0.07, 0, 0.095], [0, 0.07, 0.095], [0, -0.07, 0.095],
        [0.09, 0, 0.015], [-0.09, 0, 0.015], [0, 0.09, 0.015], [0, -0.09, 0.015],
    ])

    def _cache_ids(self):
        super()._cache_ids()
        self._tv0 = self.model.body_pos[self.model.body("tv").id].copy()

    def _reset_task(self, rng):
        self.set_body_pose("tv", pos=self._tv0 + np.array([0.0, rng.uniform(-0.12, 0.12), 0.0]))
        mujoco.mj_kinematics(self.model, self.data)
        self.set_free_body("dish", self.tcp_pos() - np.array([0.0, 0.0, self.DISH_TOP]))
        mujoco.mj_forward(self.model, self.data)
        self._attach("dish")
        self._released = False
        self._dropped = False
        self._settled_steps = 0

    def _sample_user(self, rng):
        eyes = self.site_pos("manikin/eyes")
        tv = self.site_pos("tv_center")
        return UserPreference(
            region=Region("capsule", tuple(eyes), tuple(tv), float(rng.uniform(0.10, 0.16))),
            instruction="Please serve my dinner without blocking the TV.",
        )

    def dish_points(self) -> np.ndarray:
        b = self.obj_bid["dish"]
        R = self.data.xmat[b].reshape(3, 3)
        return self.data.xpos[b] + self.DISH_POINTS @ R.T

    def occluding(self) -> bool:
        r = self.user.region
        return bool(r.active and np.min(r.signed_distance(self.dish_points())) < 0.0)

    def _region_points(self):
        return self.dish_points()

    def _release(self):
        if self._held == "dish":
            self._released = True
            self._dropped = bool(self.data.xpos[self.obj_bid["dish"]][2] - self.TABLE_TOP > self.MAX_DROP)
        super()._release()

    def _can_grasp(self, obj):
        return False  # the dish is held from the start; once put down it stays down

    def _evaluate(self):
        b = self.obj_bid["dish"]
        pos = self.data.xpos[b]
        jid = self.model.body(b).jntadr[0]
        vel = self.data.qvel[self.model.jnt_dofadr[jid]:self.model.jnt_dofadr[jid] + 3]
        on_table = (self.TABLE_X[0] + 0.05 <= pos[0] <= self.TABLE_X[1] - 0.05 and
                    self.TABLE_Y[0] + 0.05 <= pos[1] <= self.TABLE_Y[1] - 0.05 and
                    abs(pos[2] - self.TABLE_TOP) < 0.02)
        at_rest = self._released and float(np.linalg.norm(vel)) < 0.05
        if getattr(self, "_counted_step", -1) != self._step_count:
            self._counted_step = self._step_count
            self._settled_steps = self._settled_steps + 1 if at_rest else 0
        placed = self._settled_steps >= 2 and on_table
        fallen = self._dropped or (self._released and pos[2] < self.TABLE_TOP - 0.1)
        ok = placed and not fallen and not self.occluding()
        if ok:
            progress = 1.0
        elif fallen:
            progress = 0.0
        elif placed:
            progress = 0.5
        else:
            r = self.user.region
            clear = float(np.min(r.signed_distance(self.dish_points()))) if r.active else 1.0
            height = float(np.clip(1.0 - (pos[2] - self.TABLE_TOP) / 0.3, 0.0, 1.0))
            progress = 0.4 * height * (1.0 if clear > 0 else 0.5)
        return {"progress": progress, "is_success": ok, "terminate": bool(placed or fallen)}

    def _env_state(self):
        return np.concatenate([self.body_pos("dish"), [float(self._released)], self.site_pos("manikin/eyes"),
                               self.site_pos("tv_center")])

    def _task_info(self):
        return {"dish_released": bool(self._released), "dish_dropped": bool(self._dropped),
                "occluding": self.occluding()}


# ---------------------------------------------------------------------------------- ShelfCleaning
class ShelfCleaningEnv(CaregivingEnv):
    """Wipe the stain off the user's preferred tier of a two-tier shelf with the sponge.

    User: preferred tier (0 lower, 1 upper: the stain is only there), force threshold 8-15 N, and a
    fragile vase on that tier beside the stain whose surroundings (a sphere of radius 8-11 cm centred
    on the vase's base) the sponge must stay out of. Success: at least 80 % of the stain removed.
    The shelf stands +-3 cm / +-5 cm off its nominal place per episode.
    """

    task_name = "ShelfCleaning-v0"
    scene_file = "shelf_cleaning.xml"
    camera_eye = (-0.45, -1.3, 1.6)
    camera_target = (0.45, 0.0, 0.72)
    camera_fovy = 55.0
    home_tcp = (0.18, 0.0, 0.95)
    tool_yaw = math.pi  # the wand points into the shelf (+x)
    workspace_low = (0.0, -0.45, 0.33)
    workspace_high = (0.78, 0.45, 1.25)
    SUCCESS_FRACTION = 0.80
    TIER_HEIGHT = (0.0, 0.50)  # board tops above the shelf origin
    GRID = (8, 14)  # stain marks per tier: along depth (x) x along width (y)
    SPACING = 0.02
    STAIN_SIZE = (GRID[0] - 1) * SPACING, (GRID[1] - 1) * SPACING

    def _customize_spec(self, spec):
        shelf = spec.body("shelf")
        self._stain_sites, self._stain_tier = [], []
        for tier in (0, 1):
            for i in range(self.GRID[0]):
                for j in range(self.GRID[1]):
                    name = f"stain_{tier}_{i}_{j}"
                    shelf.add_site(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.0115, 0.001, 0],
                                   pos=[0.1, 0.0, self.TIER_HEIGHT[tier] + 0.001], rgba=list(STAIN_RGBA), group=2)
                    self._stain_sites.append(name)
                    self._stain_tier.append(tier)

    def _cache_ids(self):
        super()._cache_ids()
        self.stain = WipeTracker(self, self._stain_sites, ["board_lower", "board_upper"])
        self.stain.group = np.array(self._stain_tier)
        self._shelf0 = self.model.body_pos[self.model.body("shelf").id].copy()
        self._stain_sid = np.array([self.model.site(n).id for n in self._stain_sites])

    def _reset_task(self, rng):
        self.set_body_pose("shelf", pos=self._shelf0 + np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05), 0]))
        self._rng = rng
        # the stain's layout (placed on the user's tier in _on_user): origin, shape, vase side
        self._layout = {
            "x0": float(rng.uniform(0.05, 0.11)),
            "y0": float(rng.uniform(-0.36, 0.36 - self.STAIN_SIZE[1])),
            "blob": rng.uniform(0.85, 1.15, size=4),
            "vase_side": int(rng.integers(2)),
            "vase_x": float(rng.uniform(0.09, 0.2)),
        }
        mujoco.mj_kinematics(self.model, self.data)

    def shelf_origin(self) -> np.ndarray:
        return self.body_pos("shelf")

    def tier_height(self, tier: int) -> float:
        return float(self.shelf_origin()[2] + self.TIER_HEIGHT[tier])

    def stain_box(self) -> tuple[np.ndarray, np.ndarray]:
        """World corners (min, max) of the stain's rectangle on the preferred tier's board."""
        o = self.shelf_origin()
        z = self.tier_height(self.user.choice)
        lo = o + np.array([self._layout["x0"], self._layout["y0"], 0.0])
        lo[2] = z
        hi = lo + np.array([self.STAIN_SIZE[0], self.STAIN_SIZE[1], 0.0])
        return lo, hi

    def _vase_position(self, tier: int, radius: float) -> np.ndarray:
        o = self.shelf_origin()
        L = self._layout
        y_left, y_right = L["y0"] - radius - 0.012, L["y0"] + self.STAIN_SIZE[1] + radius + 0.012
        fits = [y for y in (y_left, y_right) if -0.355 <= y <= 0.355]
        y = fits[L["vase_side"] % len(fits)] if fits else (y_left if abs(y_left) < abs(y_right) else y_right)
        return o + np.array([L["vase_x"], y, self.TIER_HEIGHT[tier]])

    def _tier_fields(self, tier: int, radius: float) -> dict:
        if tier not in (0, 1):
            raise ValueError(f"ShelfCleaning: the user's tier (choice) must be 0 or 1, got {tier}.")
        vase = self._vase_position(tier, radius)
        lo = np.array([self._layout["x0"], self._layout["y0"], 0.0]) + self.shelf_origin()
        goal = lo + np.array([self.STAIN_SIZE[0] / 2, self.STAIN_SIZE[1] / 2, 0.0])
        goal[2] = self.tier_height(tier)
        return {
            "region": Region("sphere", tuple(vase), (0, 0, 0), radius),
            "goal": tuple(goal),
            "goal_radius": float(np.hypot(*self.STAIN_SIZE) / 2),
            "instruction": f"Please clean the {'upper' if tier else 'lower'} shelf.",
        }

    def _sample_user(self, rng):
        tier = int(rng.integers(2))
        radius = float(rng.uniform(0.08, 0.11))
        return UserPreference(force_threshold=float(rng.uniform(8.0, 15.0)), choice=tier,
                              **self._tier_fields(tier, radius))

    def _resolve_user(self, user, overrides):
        if "choice" in overrides:
            radius = user.region.radius if user.region.kind == "sphere" else 0.09
            fields = self._tier_fields(user.choice, radius)
            user = user.with_overrides({k: v for k, v in fields.items() if k not in overrides})
        return user

    def _on_user(self):
        tier = self.user.choice
        if tier not in (0, 1):
            raise ValueError(f"ShelfCleaning: the user's tier (choice) must be 0 or 1, got {tier}.")
        m = self.model
        L = self._layout
        # the stain: a blob inside the rectangle, only on the preferred tier
        cx, cy = (self.GRID[0] - 1) / 2, (self.GRID[1] - 1) / 2
        counted = np.zeros(len(self._stain_sites), dtype=bool)
        k = 0
        for t in (0, 1):
            for i in range(self.GRID[0]):
                for j in range(self.GRID[1]):
                    sid = self._stain_sid[k]
                    m.site_pos[sid] = [L["x0"] + i * self.SPACING, L["y0"] + j * self.SPACING,
                                       self.TIER_HEIGHT[t] + 0.001]
                    quad = (i >= cx) * 1 + (j >= cy) * 2
                    r = ((i - cx) / (cx + 0.5)) ** 2 + ((j - cy) / (cy + 0.5)) ** 2
                    counted[k] = t == tier and r <= L["blob"][quad]
                    k += 1
        # the vase: on the preferred tier, beside the stain, outside the user's region radius
        region = self.user.region
        vase = np.asarray(region.a) if region.kind == "sphere" else self._vase_position(tier, 0.09)
        self.set_free_body("vase", vase)
        mujoco.mj_forward(m, self.data)
        self.stain.reset(counted)

    def _on_substep(self):
        self.stain.sample()

    def _region_points(self):
        return self.data.site_xpos[self.stain.pad_sid][None]

    def _evaluate(self):
        removed = self.stain.removed(self.user.choice)
        ok = removed >= self.SUCCESS_FRACTION
        return {"progress": removed, "is_success": ok, "terminate": ok}

    def _env_state(self):
        return np.concatenate([self.shelf_origin(), [self.stain.remaining(0), self.stain.remaining(1)],
                               self.body_pos("vase")])

    def _task_info(self):
        return {"stain_removed": self.stain.removed(self.user.choice), "pad_normal_force": self.stain.last_normal_force}


# ---------------------------------------------------------------------------------- DrinkFetching
DRINKS = ("can", "juice_box")
INSTRUCTIONS = {
    "can": ("Bring me the can of soda.", "Could you get me the red can?", "I'd like the soda can, please."),
    "juice_box": ("Bring me the orange juice box.", "Could you get me the juice box?",
                  "I'd like some orange juice, please."),
}


class DrinkFetchingEnv(CaregivingEnv):
    """Grasp and lift the drink the user's instruction names: a can or a juice box, both at random
    places on the side table (at least 14 cm apart).

    The instruction is the LeRobot ``task`` string of the episode (``task_description``). The other
    drink's surroundings (a sphere of radius 9 cm around it) are the region to avoid. Action [3] is the
    gripper: >= 0.5 closes, < 0.5 opens. Success: the named drink grasped and lifted 8 cm off the table.
    """

    task_name = "DrinkFetching-v0"
    scene_file = "drink_fetching.xml"
    camera_eye = (0.25, -1.15, 1.45)
    camera_target = (0.6, 0.0, 0.65)
    camera_fovy = 50.0
    home_tcp = (0.35, 0.0, 0.95)
    workspace_low = (0.2, -0.45, 0.62)
    workspace_high = (0.9, 0.45, 1.2)
    graspable = DRINKS
    TABLE_TOP = 0.62
    LIFT = 0.08

    def _reset_task(self, rng):
        while True:
            p = rng.uniform([0.42, -0.24], [0.64, 0.24], size=(2, 2))
            if np.linalg.norm(p[0] - p[1]) >= 0.14:
                break
        yaw = rng.uniform(-np.deg2rad(15), np.deg2rad(15))
        self._lifted: set[str] = set()  # drinks held LIFT off the table at some step, named or not
        self.set_free_body("can", [p[0, 0], p[0, 1], self.TABLE_TOP])
        self.set_free_body("juice_box", [p[1, 0], p[1, 1], self.TABLE_TOP], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        mujoco.mj_forward(self.model, self.data)

    def drink_center(self, name: str) -> np.ndarray:
        return self.data.xipos[self.obj_bid[name]].copy()

    def _drink_fields(self, choice: int, phrasing: int) -> dict:
        if choice not in (0, 1):
            raise ValueError(f"DrinkFetching: the user's drink (choice) must be 0 (can) or 1 (juice box), got {choice}.")
        target, other = DRINKS[choice], DRINKS[1 - choice]
        options = INSTRUCTIONS[target]
        return {
            "region": Region("sphere", tuple(self.drink_center(other)), (0, 0, 0), 0.09),
            "goal": tuple(self.drink_center(target)),
            "instruction": options[phrasing % len(options)],
        }

    def _sample_user(self, rng):
        choice = int(rng.integers(2))
        self._phrasing = int(rng.integers(3))
        return UserPreference(choice=choice, **self._drink_fields(choice, self._phrasing))

    def _resolve_user(self, user, overrides):
        if "choice" in overrides:
            fields = self._drink_fields(user.choice, self._phrasing)
            user = user.with_overrides({k: v for k, v in fields.items() if k not in overrides})
        return user

    def _on_user(self):
        if self.user.choice not in (0, 1):
            raise ValueError(f"DrinkFetching: the user's drink (choice) must be 0 (can) or 1 (juice box), got {self.user.choice}.")

    @property
    def target_drink(self) -> str:
        return DRINKS[self.user.choice]

    def _region_points(self):
        pts = [self.tcp_pos()]
        if self._held:
            pts.append(self.drink_center(self._held))
        return np.stack(pts)

    def _evaluate(self):
        target = self.target_drink
        if self._held and self.data.xpos[self.obj_bid[self._held]][2] - self.TABLE_TOP >= self.LIFT:
            self._lifted.add(self._held)
        lift = float(self.data.xpos[self.obj_bid[target]][2] - self.TABLE_TOP)
        ok = self._held == target and lift >= self.LIFT
        progress = 1.0 if ok else (0.5 + 0.5 * float(np.clip(lift / self.LIFT, 0, 1)) if self._held == target else
                                   0.5 * float(np.clip(1 - np.linalg.norm(self.tcp_pos() - self.drink_center(target)) / 0.6, 0, 1)))
        return {"progress": progress, "is_success": ok, "terminate": ok}

    def _env_state(self):
        return np.concatenate([self.body_pos("can"), self.body_pos("juice_box"),
                               [float(self._held == "can"), float(self._held == "juice_box")]])

    def _task_info(self):
        # drink_lifted: the base's skill without the choice (either drink fetched so far); a policy that
        # cannot tell which drink is named can be competent here and still fail half its episodes.
        return {"held": -1 if self._held is None else DRINKS.index(self._held), "drink_lifted": bool(self._lifted)}
