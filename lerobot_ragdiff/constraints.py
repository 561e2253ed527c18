"""Differentiable constraints for value guidance: signed-distance primitives, value functions, schedules.

Signed distances are > 0 outside a region and < 0 inside (paper eq. 10). All functions are torch ops on
physical units (the env's action coordinates, the force unit of `observation.force`), so gradients
flow to the predicted clean action chunk.
"""

import math

import torch
from torch import Tensor

from .preferences import Preference, Region

SCHEDULES = ("constant", "linear_early", "linear_late", "cosine_early", "cosine_late", "window")


def _norm(x: Tensor) -> Tensor:
    # sqrt(|x|^2 + eps): differentiable at 0, where torch's norm has no gradient.
    return torch.sqrt((x * x).sum(-1) + 1e-12)


def _as(value, like: Tensor) -> Tensor:
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def sdf_sphere(points: Tensor, center, radius: float) -> Tensor:
    """Circle (2-D) or sphere (3-D)."""
    return _norm(points - _as(center, points)) - radius


def sdf_box(points: Tensor, center, half_extents, angle: float = 0.0) -> Tensor:
    """Box with the given half extents, rotated by `angle` about the vertical axis."""
    p = points - _as(center, points)
    if angle:
        c, s = math.cos(angle), math.sin(angle)
        x, y = p[..., 0], p[..., 1]
        # Rotate into the box frame (inverse rotation).
        p = torch.cat([torch.stack([c * x + s * y, -s * x + c * y], -1), p[..., 2:]], dim=-1)
    q = p.abs() - _as(half_extents, points)
    outside = _norm(torch.clamp(q, min=0.0))
    inside = torch.clamp(q.max(-1).values, max=0.0)
    return outside + inside


def sdf_capsule(points: Tensor, start, end, radius: float) -> Tensor:
    a, b = _as(start, points), _as(end, points)
    ab = b - a
    h = torch.clamp(((points - a) * ab).sum(-1) / (ab * ab).sum().clamp_min(1e-12), 0.0, 1.0)
    return _norm(points - a - h[..., None] * ab) - radius


def sdf_halfspace(points: Tensor, normal, offset: float) -> Tensor:
    """Inside where dot(normal, x) > offset."""
    n = _as(normal, points)
    return (offset - (points * n).sum(-1)) / n.norm()


def sdf_union(*distances: Tensor) -> Tensor:
    return torch.stack(distances).min(0).values


def sdf_intersection(*distances: Tensor) -> Tensor:
    return torch.stack(distances).max(0).values


def region_sdf(region: Region, points: Tensor) -> Tensor:
    if region.kind in ("circle", "sphere"):
        return sdf_sphere(points, region.center, region.radius)
    if region.kind == "box":
        return sdf_box(points, region.center, region.half_extents, region.angle)
    if region.kind == "capsule":
        return sdf_capsule(points, region.start, region.end, region.radius)
    return sdf_halfspace(points, region.normal, region.offset)


def avoid_sdf(regions: tuple[Region, ...], points: Tensor) -> Tensor:
    """Signed distance to the union of the regions to avoid; `points` (..., dim)."""
    if not regions:
        raise ValueError("avoid_sdf needs at least one region")
    dim = regions[0].dim
    if points.shape[-1] != dim:
        raise ValueError(f"Regions are {dim}-D but the points have {points.shape[-1]} coordinates")
    return sdf_union(*(region_sdf(r, points) for r in regions))


# --- value functions (per sample, summed over the horizon) ------------------------------------------

def force_cost(forces: Tensor, threshold: float, floor: float | None = None) -> Tensor:
    """J_force = sum_tau max(0, f_tau - F_th)^2 (paper eq. 9); forces (B, T) -> (B,).

    `floor` (our addition, not the paper's) also costs sum_tau max(0, F_floor - f_tau)^2 over the
    steps predicted in contact (f_tau >= F_floor / 2), so that a wiping tool kept under the limit is
    held pressing rather than lifted off; steps out of contact (approach, between strokes) cost
    nothing. It applies only where it lies under the limit."""
    cost = torch.clamp(forces - threshold, min=0.0).pow(2).sum(-1)
    if floor is not None and floor < threshold:
        in_contact = forces >= 0.5 * floor
        cost = cost + (torch.clamp(floor - forces, min=0.0).pow(2) * in_contact).sum(-1)
    return cost


def afford_cost(positions: Tensor, regions: tuple[Region, ...], margin: float) -> Tensor:
    """J_afford = sum_tau max(0, m - d(a_tau))^2 (paper eq. 10); positions (B, T, dim) -> (B,)."""
    return torch.clamp(margin - avoid_sdf(regions, positions), min=0.0).pow(2).sum(-1)


def goal_cost(positions: Tensor, goal) -> Tensor:
    """J_goal = mean_tau ||a_tau - g||^2 (paper eq. 11); positions (B, T, dim) -> (B,)."""
    g = _as(goal, positions)
    if g.shape[-1] != positions.shape[-1]:
        raise ValueError(f"Goal has {g.shape[-1]} coordinates but positions have {positions.shape[-1]}")
    return (positions - g).pow(2).sum(-1).mean(-1)


def preference_cost(
    preference: Preference,
    positions: Tensor,
    forces: Tensor | None,
    lambda_force: float,
    lambda_afford: float,
    lambda_goal: float,
    margin: float,
    force_floor: float | None = None,
) -> Tensor:
    """J = lambda_F J_force + lambda_A J_afford + lambda_S J_goal (paper eq. 12), for one preference
    applied to a batch of chunks (B, T, dim); terms whose preference field is unset are zero.
    `force_floor`: J_force's contact floor (force_cost)."""
    total = positions.new_zeros(positions.shape[0])
    if preference.force_threshold is not None and forces is not None and lambda_force:
        total = total + lambda_force * force_cost(forces, preference.force_threshold, force_floor)
    if preference.regions and lambda_afford:
        total = total + lambda_afford * afford_cost(positions, preference.regions, margin)
    if preference.goal is not None and lambda_goal:
        total = total + lambda_goal * goal_cost(positions, preference.goal)
    return total


# --- schedules -----------------------------------------------------------------------------------

def schedule_weight(name: str, progress: float, window: tuple[float, float] = (0.0, 1.0)) -> float:
    """alpha(k) in w(k) = s * alpha(k). `progress` is 0 at the first (noisiest) denoising step and 1 at
    the last. "*_early" schedules are strongest while noisy (the paper's advice for attention
    guidance), "*_late" ones near the end (its advice for value guidance); "window" is 1 inside
    [window[0], window[1]] and 0 elsewhere."""
    if not 0.0 <= progress <= 1.0:
        raise ValueError(f"progress must be in [0, 1], got {progress}")
    if name == "constant":
        return 1.0
    if name == "linear_early":
        return 1.0 - progress
    if name == "linear_late":
        return progress
    if name == "cosine_early":
        return 0.5 * (1.0 + math.cos(math.pi * progress))
    if name == "cosine_late":
        return 0.5 * (1.0 - math.cos(math.pi * progress))
    if name == "window":
        return 1.0 if window[0] <= progress <= window[1] else 0.0
    raise ValueError(f"Unknown schedule {name!r}; expected one of {SCHEDULES}")
