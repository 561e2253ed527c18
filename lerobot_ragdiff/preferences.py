"""Typed user preferences: what a user wants, validated on entry.

A `Preference` is what PrefMem stores per entry and what value guidance is parameterised by:
a contact-force threshold (N or the env's documented force unit), regions to avoid (built from
signed-distance primitives, combined by union) and a goal position. Bad input is a clear error, never
a silent default.
"""

import json
import math
from dataclasses import asdict, dataclass, field

REGION_KINDS = ("circle", "sphere", "box", "capsule", "halfspace")


def _vector(name: str, value, dims: tuple[int, ...] = (2, 3)) -> tuple[float, ...]:
    try:
        vec = tuple(float(v) for v in value)
    except TypeError as err:
        raise ValueError(f"{name} must be a sequence of numbers, got {value!r}") from err
    if len(vec) not in dims:
        raise ValueError(f"{name} must have {' or '.join(map(str, dims))} coordinates, got {len(vec)}")
    if not all(math.isfinite(v) for v in vec):
        raise ValueError(f"{name} must be finite, got {vec}")
    return vec


def _positive(name: str, value) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return value


@dataclass(frozen=True)
class Region:
    """One signed-distance primitive, in the coordinates of the policy's action (position) space.

    kind "circle"/"sphere": `center`, `radius`. "box": `center`, `half_extents` (+ `angle`, a rotation
    about the vertical axis in radians, for 2-D boxes). "capsule": segment `start`-`end`, `radius`.
    "halfspace": points with `dot(normal, x) > offset` are inside.
    """

    kind: str
    center: tuple[float, ...] | None = None
    radius: float | None = None
    half_extents: tuple[float, ...] | None = None
    angle: float = 0.0
    start: tuple[float, ...] | None = None
    end: tuple[float, ...] | None = None
    normal: tuple[float, ...] | None = None
    offset: float = 0.0

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        if self.kind not in REGION_KINDS:
            raise ValueError(f"Unknown region kind {self.kind!r}; expected one of {REGION_KINDS}")
        if self.kind in ("circle", "sphere"):
            set_("center", _vector(f"{self.kind}.center", self.center))
            set_("radius", _positive(f"{self.kind}.radius", self.radius))
        elif self.kind == "box":
            set_("center", _vector("box.center", self.center))
            set_("half_extents", _vector("box.half_extents", self.half_extents, (len(self.center),)))
            if any(h <= 0 for h in self.half_extents):
                raise ValueError(f"box.half_extents must be positive, got {self.half_extents}")
            if not math.isfinite(self.angle):
                raise ValueError(f"box.angle must be finite, got {self.angle}")
        elif self.kind == "capsule":
            set_("start", _vector("capsule.start", self.start))
            set_("end", _vector("capsule.end", self.end, (len(self.start),)))
            set_("radius", _positive("capsule.radius", self.radius))
        else:
            set_("normal", _vector("halfspace.normal", self.normal))
            if math.hypot(*self.normal) == 0:
                raise ValueError("halfspace.normal must be non-zero")
            if not math.isfinite(self.offset):
                raise ValueError(f"halfspace.offset must be finite, got {self.offset}")

    @property
    def dim(self) -> int:
        ref = self.center or self.start or self.normal
        return len(ref)

    def to_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class Preference:
    """A user's preference. Every field is optional: an empty preference asks for nothing."""

    force_threshold: float | None = None
    regions: tuple[Region, ...] = field(default_factory=tuple)
    goal: tuple[float, ...] | None = None
    instruction: str | None = None
    choice: int | None = None  # a discrete choice (e.g. which drink); see GuidanceConfig.choice_targets

    def __post_init__(self):
        if self.force_threshold is not None:
            object.__setattr__(self, "force_threshold", _positive("force_threshold", self.force_threshold))
        regions = tuple(r if isinstance(r, Region) else Region(**r) for r in self.regions)
        if len({r.dim for r in regions}) > 1:
            raise ValueError(f"All regions must have the same dimension, got {[r.dim for r in regions]}")
        object.__setattr__(self, "regions", regions)
        if self.goal is not None:
            object.__setattr__(self, "goal", _vector("goal", self.goal))
        if self.instruction is not None and not isinstance(self.instruction, str):
            raise ValueError(f"instruction must be a string, got {self.instruction!r}")
        if self.choice is not None:
            if isinstance(self.choice, bool) or not isinstance(self.choice, (int, float)) \
                    or not float(self.choice).is_integer() or self.choice < 0:
                raise ValueError(f"choice must be a non-negative integer, got {self.choice!r}")
            object.__setattr__(self, "choice", int(self.choice))

    @property
    def is_empty(self) -> bool:
        return self.force_threshold is None and not self.regions and self.goal is None

    def merged_with(self, newer: "Preference") -> "Preference":
        """Fields the newer statement sets override this one's; unset fields are kept."""
        return Preference(
            force_threshold=newer.force_threshold if newer.force_threshold is not None else self.force_threshold,
            regions=newer.regions if newer.regions else self.regions,
            goal=newer.goal if newer.goal is not None else self.goal,
            instruction=newer.instruction if newer.instruction is not None else self.instruction,
            choice=newer.choice if newer.choice is not None else self.choice,
        )

    def to_dict(self) -> dict:
        out = {}
        if self.force_threshold is not None:
            out["force_threshold"] = self.force_threshold
        if self.regions:
            out["regions"] = [r.to_dict() for r in self.regions]
        if self.goal is not None:
            out["goal"] = list(self.goal)
        if self.instruction is not None:
            out["instruction"] = self.instruction
        if self.choice is not None:
            out["choice"] = self.choice
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "Preference":
        if not isinstance(data, dict):
            raise ValueError(f"A preference must be a JSON object, got {type(data).__name__}")
        unknown = set(data) - {"force_threshold", "regions", "goal", "instruction", "choice"}
        if unknown:
            raise ValueError(f"Unknown preference fields: {sorted(unknown)}")
        return cls(**data)

    @classmethod
    def parse(cls, value) -> "Preference":
        """A Preference from a Preference, a dict, or a JSON string."""
        if isinstance(value, Preference):
            return value
        if isinstance(value, str):
            return cls.from_json(value)
        return cls.from_dict(value)

    @classmethod
    def from_json(cls, text: str) -> "Preference":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"Preference is not valid JSON: {err}") from err
        return cls.from_dict(data)
