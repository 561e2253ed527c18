"""Simulated users' preferences and the fixed-size preference vector of every caregiving task.

The vector (``PREFERENCE_DIM`` = 15 floats, world frame, SI units) is the explicit preference channel
``observation.preference``:

=====  ==================  ==========================================================================
index  name                meaning
=====  ==================  ==========================================================================
0      stated              1 when the user has stated the preference to the robot, else 0 (then
                           every other entry is 0: nothing is known through the channel)
1      force_threshold     comfort / safety force limit [N]; 0 = no limit for this task
2      region_kind         region to avoid: 0 none, 1 sphere, 2 capsule, 3 axis-aligned box
3:6    region_a            sphere: centre; capsule: first end point; box: centre [m]
6:9    region_b            sphere: 0; capsule: second end point; box: half extents [m]
9      region_radius       sphere / capsule radius [m]; box: 0
10:13  goal                goal position [m] (handover region centre, preferred tier's stain centre,
                           named drink); 0 when the task has none
13     goal_radius         radius of the goal region [m]; 0 when not applicable
14     choice              discrete choice: assistance level (handover), tier (shelf: 0 lower,
                           1 upper), drink (0 can, 1 juice box); -1 when not applicable
=====  ==================  ==========================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

PREFERENCE_DIM = 15
PREFERENCE_LAYOUT: dict[str, slice] = {
    "stated": slice(0, 1),
    "force_threshold": slice(1, 2),
    "region_kind": slice(2, 3),
    "region_a": slice(3, 6),
    "region_b": slice(6, 9),
    "region_radius": slice(9, 10),
    "goal": slice(10, 13),
    "goal_radius": slice(13, 14),
    "choice": slice(14, 15),
}
REGION_KINDS = ("none", "sphere", "capsule", "box")


def _vec3(value: Any, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"`{name}` must have 3 components, got {value!r}.")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"`{name}` must be finite, got {value!r}.")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class Region:
    """A region to avoid, built from one primitive. ``signed_distance`` is > 0 outside."""

    kind: str = "none"
    a: tuple[float, float, float] = (0.0, 0.0, 0.0)
    b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0

    def __post_init__(self):
        if self.kind not in REGION_KINDS:
            raise ValueError(f"Unknown region kind {self.kind!r}; choose one of {REGION_KINDS}.")
        object.__setattr__(self, "a", _vec3(self.a, "region.a"))
        object.__setattr__(self, "b", _vec3(self.b, "region.b"))
        r = float(self.radius)
        if not math.isfinite(r) or r < 0:
            raise ValueError(f"`region.radius` must be finite and >= 0, got {self.radius!r}.")
        if self.kind in ("sphere", "capsule") and r <= 0:
            raise ValueError(f"A {self.kind} region needs a positive radius, got {self.radius!r}.")
        if self.kind == "box" and min(self.b) <= 0:
            raise ValueError(f"A box region needs positive half extents, got {self.b!r}.")
        object.__setattr__(self, "radius", r)

    @property
    def active(self) -> bool:
        return self.kind != "none"

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [m] of each point (``(..., 3)``) to the region; +inf when there is none."""
        p = np.asarray(points, dtype=float)
        a = np.asarray(self.a)
        b = np.asarray(self.b)
        if self.kind == "none":
            return np.full(p.shape[:-1], np.inf)
        if self.kind == "sphere":
            return np.linalg.norm(p - a, axis=-1) - self.radius
        if self.kind == "capsule":
            ab = b - a
            denom = float(ab @ ab)
            t = np.clip(((p - a) @ ab) / denom, 0.0, 1.0) if denom > 0 else np.zeros(p.shape[:-1])
            closest = a + t[..., None] * ab
            return np.linalg.norm(p - closest, axis=-1) - self.radius
        # axis-aligned box: the exact SDF
        q = np.abs(p - a) - b
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        return outside + inside

    def to_dict(self) -> dict:
        return {"kind": self.kind, "a": list(self.a), "b": list(self.b), "radius": self.radius}


@dataclass(frozen=True)
class UserPreference:
    """One simulated user's preference. ``force_threshold=inf`` means no force limit."""

    force_threshold: float = math.inf
    region: Region = field(default_factory=Region)
    goal: tuple[float, float, float] | None = None
    goal_radius: float = 0.0
    choice: int = -1
    instruction: str = ""

    def __post_init__(self):
        f = float(self.force_threshold)
        if math.isnan(f) or f <= 0:
            raise ValueError(f"`force_threshold` must be a positive number of newtons, got {self.force_threshold!r}.")
        object.__setattr__(self, "force_threshold", f)
        if isinstance(self.region, dict):
            object.__setattr__(self, "region", Region(**self.region))
        elif not isinstance(self.region, Region):
            raise ValueError(f"`region` must be a Region or a dict, got {type(self.region).__name__}.")
        if self.goal is not None:
            object.__setattr__(self, "goal", _vec3(self.goal, "goal"))
        gr = float(self.goal_radius)
        if not math.isfinite(gr) or gr < 0:
            raise ValueError(f"`goal_radius` must be finite and >= 0, got {self.goal_radius!r}.")
        object.__setattr__(self, "goal_radius", gr)
        if int(self.choice) != self.choice:
            raise ValueError(f"`choice` must be an integer, got {self.choice!r}.")
        object.__setattr__(self, "choice", int(self.choice))

    def with_overrides(self, overrides: dict | None) -> UserPreference:
        """A copy with some fields replaced (``region`` may be a dict); unknown keys are an error."""
        if not overrides:
            return self
        known = {"force_threshold", "region", "goal", "goal_radius", "choice", "instruction"}
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"Unknown user-preference field(s) {sorted(unknown)}; known: {sorted(known)}.")
        kw = dict(overrides)
        if isinstance(kw.get("region"), dict):
            kw["region"] = Region(**kw["region"])
        return replace(self, **kw)

    def to_vector(self, stated: bool = True) -> np.ndarray:
        v = np.zeros(PREFERENCE_DIM, dtype=np.float32)
        if not stated:
            return v
        v[0] = 1.0
        v[1] = 0.0 if math.isinf(self.force_threshold) else self.force_threshold
        v[2] = REGION_KINDS.index(self.region.kind)
        v[3:6] = self.region.a
        v[6:9] = self.region.b
        v[9] = self.region.radius
        if self.goal is not None:
            v[10:13] = self.goal
        v[13] = self.goal_radius
        v[14] = self.choice
        return v

    @classmethod
    def from_vector(cls, vector: np.ndarray, instruction: str = "") -> UserPreference:
        v = np.asarray(vector, dtype=float).reshape(-1)
        if v.shape != (PREFERENCE_DIM,):
            raise ValueError(f"A preference vector has {PREFERENCE_DIM} entries, got shape {v.shape}.")
        if v[0] < 0.5:
            raise ValueError("This preference vector is not stated (flag 0): it carries no preference.")
        kind = REGION_KINDS[int(round(v[2]))]
        region = Region(kind, tuple(v[3:6]), tuple(v[6:9]), float(v[9])) if kind != "none" else Region()
        goal = tuple(v[10:13]) if (np.any(v[10:13] != 0) or v[13] > 0) else None
        return cls(
            force_threshold=math.inf if v[1] == 0 else float(v[1]),
            region=region,
            goal=goal,
            goal_radius=float(v[13]),
            choice=int(round(v[14])),
            instruction=instruction,
        )

    def to_dict(self) -> dict:
        return {
            "force_threshold": None if math.isinf(self.force_threshold) else self.force_threshold,
            "region": self.region.to_dict(),
            "goal": None if self.goal is None else list(self.goal),
            "goal_radius": self.goal_radius,
            "choice": self.choice,
            "instruction": self.instruction,
        }


def parse_schedule(schedule: Any) -> list[dict]:
    """Validate a preference schedule: a list of ``{"step": int >= 0, "stated": bool, <overrides>}``.

    Each entry changes the user's preference from control step ``step`` on (the user changes their
    mind). ``stated`` (default true) says whether the user tells the robot, i.e. whether the change
    appears on the preference channel. A JSON string is accepted.
    """
    if schedule is None or schedule == "" or schedule == []:
        return []
    if isinstance(schedule, str):
        import json

        try:
            schedule = json.loads(schedule)
        except json.JSONDecodeError as e:
            raise ValueError(f"`preference_schedule` is not valid JSON: {e}") from None
    if isinstance(schedule, dict):
        schedule = [schedule]
    if not isinstance(schedule, (list, tuple)):
        raise ValueError(f"`preference_schedule` must be a list of dicts, got {type(schedule).__name__}.")
    out = []
    for entry in schedule:
        if not isinstance(entry, dict) or "step" not in entry:
            raise ValueError(f"Every preference-schedule entry needs a `step`, got {entry!r}.")
        step = entry["step"]
        if not isinstance(step, int) or isinstance(step, bool) or step < 0:
            raise ValueError(f"A preference-schedule `step` must be an integer >= 0, got {step!r}.")
        out.append(dict(entry))
    # validate the overrides eagerly against a neutral preference
    for entry in out:
        overrides = {k: v for k, v in entry.items() if k not in ("step", "stated")}
        UserPreference().with_overrides(overrides)
    return sorted(out, key=lambda e: e["step"])
