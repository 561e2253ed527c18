"""The cleaning tasks: bed bathing and shelf cleaning, where a sponge pad wipes marks off surfaces
(``WipeTracker``). See ``docs/caregiving.md`` for the scenes, users, metrics and what is simplified.

All positions are in the world frame [m], forces in newtons.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .core import CaregivingEnv
from .geometry import point_segment_distance
from .manikin import supine_posture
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
