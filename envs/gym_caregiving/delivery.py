"""The delivery tasks: medicine handover, serving and drink fetching, where the arm brings an object
to the user. See ``docs/caregiving.md`` for the scenes, users, metrics and what is simplified.

All positions are in the world frame [m], forces in newtons.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .core import CaregivingEnv
from .manikin import seated_posture
from .preferences import Region, UserPreference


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
