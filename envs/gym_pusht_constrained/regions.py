"""Regions to avoid: circle and (rotated) box primitives in PushT workspace coordinates.

Coordinates are PushT's: pixels of the 512 x 512 workspace, x to the right, y *down* (the image row),
angles in radians, counter-clockwise in pymunk's frame (which is clockwise on screen because y points
down; the same convention as the T's own angle).

Each primitive has a signed distance `sdf(x, y)`: negative inside, zero on the boundary, positive outside,
exact (Euclidean) for both shapes. A set of regions is their union, so its signed distance is the minimum.

This module is pure Python + numpy on purpose: it is imported by the env config (which must stay cheap
to import) and evaluated every control step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WORKSPACE_MIN = 0.0
WORKSPACE_MAX = 512.0

SHAPES = ("circle", "box")
# Shape codes used in the preference vector (see `gym_pusht_constrained.users`).
SHAPE_CODES = {"circle": 1.0, "box": 2.0}


@dataclass(frozen=True)
class Region:
    """One region to avoid.

    Args:
        shape: "circle" or "box".
        center: (x, y) of the centre, in workspace pixels.
        radius: circle radius (circle only).
        half_extents: (half width, half height) of the box in its own frame (box only).
        angle: box rotation in radians (box only; 0 = axis-aligned).
    """

    shape: str
    center: tuple[float, float]
    radius: float | None = None
    half_extents: tuple[float, float] | None = None
    angle: float = 0.0

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"Unknown region shape {self.shape!r}: expected one of {SHAPES}.")
        center = tuple(float(c) for c in self.center)
        if len(center) != 2 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"Region center must be two finite numbers (x, y). Got {self.center!r}.")
        object.__setattr__(self, "center", center)
        if not math.isfinite(float(self.angle)):
            raise ValueError(f"Region angle must be finite. Got {self.angle!r}.")
        object.__setattr__(self, "angle", float(self.angle))
        if self.shape == "circle":
            if self.radius is None or not math.isfinite(float(self.radius)) or float(self.radius) <= 0:
                raise ValueError(f"A circle region needs a positive finite `radius`. Got {self.radius!r}.")
            if self.half_extents is not None:
                raise ValueError("A circle region takes `radius`, not `half_extents`.")
            object.__setattr__(self, "radius", float(self.radius))
        else:
            he = self.half_extents
            if he is None or len(he) != 2:
                raise ValueError(
                    f"A box region needs `half_extents` = (half width, half height). Got {he!r}."
                )
            he = tuple(float(h) for h in he)
            if not all(math.isfinite(h) and h > 0 for h in he):
                raise ValueError(f"Box `half_extents` must be positive and finite. Got {self.half_extents!r}.")
            if self.radius is not None:
                raise ValueError("A box region takes `half_extents`, not `radius`.")
            object.__setattr__(self, "half_extents", he)
        lo, hi = self.bounds()
        if lo[0] < WORKSPACE_MIN or lo[1] < WORKSPACE_MIN or hi[0] > WORKSPACE_MAX or hi[1] > WORKSPACE_MAX:
            raise ValueError(
                f"Region {self.describe()} extends outside the workspace "
                f"[{WORKSPACE_MIN:g}, {WORKSPACE_MAX:g}]^2 (its bounding box is "
                f"({lo[0]:.1f}, {lo[1]:.1f})-({hi[0]:.1f}, {hi[1]:.1f}))."
            )

    # ----------------------------------------------------------------- geometry
    def bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Axis-aligned bounding box ((xmin, ymin), (xmax, ymax))."""
        cx, cy = self.center
        if self.shape == "circle":
            r = self.radius
            return (cx - r, cy - r), (cx + r, cy + r)
        hx, hy = self.half_extents
        c, s = abs(math.cos(self.angle)), abs(math.sin(self.angle))
        ex, ey = c * hx + s * hy, s * hx + c * hy
        return (cx - ex, cy - ey), (cx + ex, cy + ey)

    def sdf(self, x: float, y: float) -> float:
        """Exact signed distance of the point (x, y): < 0 inside, > 0 outside (pixels)."""
        dx, dy = x - self.center[0], y - self.center[1]
        if self.shape == "circle":
            return math.hypot(dx, dy) - self.radius
        c, s = math.cos(self.angle), math.sin(self.angle)
        # Into the box frame (rotate by -angle).
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        qx, qy = abs(lx) - self.half_extents[0], abs(ly) - self.half_extents[1]
        outside = math.hypot(max(qx, 0.0), max(qy, 0.0))
        inside = min(max(qx, qy), 0.0)
        return outside + inside

    def sdf_array(self, points: np.ndarray) -> np.ndarray:
        """Vectorised `sdf` over points of shape (..., 2)."""
        p = np.asarray(points, dtype=np.float64)
        d = p - np.asarray(self.center)
        if self.shape == "circle":
            return np.linalg.norm(d, axis=-1) - self.radius
        c, s = math.cos(self.angle), math.sin(self.angle)
        lx = c * d[..., 0] + s * d[..., 1]
        ly = -s * d[..., 0] + c * d[..., 1]
        qx = np.abs(lx) - self.half_extents[0]
        qy = np.abs(ly) - self.half_extents[1]
        outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        inside = np.minimum(np.maximum(qx, qy), 0.0)
        return outside + inside

    def polygon(self, n_circle: int = 48) -> np.ndarray:
        """Boundary vertices (N, 2) in workspace coordinates (for drawing)."""
        cx, cy = self.center
        if self.shape == "circle":
            t = np.linspace(0.0, 2 * np.pi, n_circle, endpoint=False)
            return np.stack([cx + self.radius * np.cos(t), cy + self.radius * np.sin(t)], axis=-1)
        hx, hy = self.half_extents
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        c, s = math.cos(self.angle), math.sin(self.angle)
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([cx, cy])

    # ----------------------------------------------------------------- encoding
    def size_params(self) -> tuple[float, float]:
        """(size_x, size_y): (radius, radius) for a circle, the half extents for a box."""
        if self.shape == "circle":
            return self.radius, self.radius
        return self.half_extents

    def to_dict(self) -> dict:
        out = {"shape": self.shape, "center": list(self.center)}
        if self.shape == "circle":
            out["radius"] = self.radius
        else:
            out["half_extents"] = list(self.half_extents)
            out["angle"] = self.angle
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "Region":
        unknown = set(d) - {"shape", "center", "radius", "half_extents", "angle"}
        if unknown:
            raise ValueError(f"Unknown region field(s) {sorted(unknown)} in {d!r}.")
        if "shape" not in d or "center" not in d:
            raise ValueError(f"A region needs at least `shape` and `center`. Got {d!r}.")
        he = d.get("half_extents")
        return cls(
            shape=d["shape"],
            center=tuple(d["center"]),
            radius=d.get("radius"),
            half_extents=tuple(he) if he is not None else None,
            angle=d.get("angle", 0.0) or 0.0,
        )

    def describe(self) -> str:
        cx, cy = self.center
        if self.shape == "circle":
            return f"circle at ({cx:.0f}, {cy:.0f}) of radius {self.radius:.0f}"
        hx, hy = self.half_extents
        deg = math.degrees(self.angle)
        return f"{2 * hx:.0f}x{2 * hy:.0f} box at ({cx:.0f}, {cy:.0f}) rotated {deg:.0f} deg"


def union_sdf(regions: tuple[Region, ...] | list[Region], x: float, y: float) -> float:
    """Signed distance to the union of `regions` (min over primitives); +inf when there is none."""
    best = math.inf
    for r in regions:
        d = r.sdf(x, y)
        if d < best:
            best = d
    return best


def union_sdf_array(regions, points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    out = np.full(p.shape[:-1], np.inf)
    for r in regions:
        out = np.minimum(out, r.sdf_array(p))
    return out


def swept_union_sdf(regions, a, b) -> tuple[float, float]:
    """(signed distance at b, minimum signed distance along the segment a-b) to the union of the
    regions. The minimum is exact for circles and sampled every 2 px for boxes; a region is skipped
    when the 1-Lipschitz bound rules out any point of the segment being inside it."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    length = math.hypot(dx, dy)
    at_end = best = math.inf
    for r in regions:
        sb = r.sdf(*b)
        at_end = min(at_end, sb)
        if sb - length > 0.0:  # every point of the segment is within `length` of b
            best = min(best, sb)
            continue
        sa = r.sdf(*a)
        m = min(sa, sb)
        if sa + sb > length or length == 0.0:
            best = min(best, m)
            continue
        if r.shape == "circle":
            cx, cy = r.center
            t = ((cx - a[0]) * dx + (cy - a[1]) * dy) / (length * length)
            t = min(max(t, 0.0), 1.0)
            m = math.hypot(a[0] + t * dx - cx, a[1] + t * dy - cy) - r.radius
        else:
            n = int(length // 2.0) + 2
            pts = np.asarray(a) + np.linspace(0.0, 1.0, n)[:, None] * np.array([dx, dy])
            m = float(r.sdf_array(pts).min())
        best = min(best, m)
    return at_end, best
