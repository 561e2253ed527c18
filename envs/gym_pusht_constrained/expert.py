"""Scripted expert for (constrained) PushT: push primitives chosen by look-ahead in a private simulator.

Each cycle the expert
 1. samples push primitives on the T's outer boundary (a contact point, a push direction within
    +-30 deg of the inward normal, a push length, a speed),
 2. re-simulates each one from the current state in its own copy of the env (the agent placed at the
    pre-contact point, the action sequence of the push applied), and scores it by how much it reduces
    the mean distance between the T's keypoints and the goal's, per control step spent (approach + push),
 3. picks one of the best few at random (the expert is multimodal: different episodes push the T home
    by different contacts and orders),
 4. drives the agent there along a shortest path around the T (8-px grid, obstacles inflated by the
    agent's radius), then executes the push, and starts over.

The *careful* variant respects the user of a constrained env: its approach paths avoid the regions, it
rejects pushes whose simulated agent path enters a region or whose simulated peak contact force exceeds
`force_margin` x the threshold, and it pushes slowly enough for the threshold. The *careless* variant
ignores both (straight to the contact, fast pushes). On plain PushT the two behave alike.

The expert reads the env's true state (it is a scripted demonstrator, not a policy) and the user's true
preference (``env.unwrapped.user``); it never changes the env it acts in.

With ``relabel=True`` it labels states that another controller drives (DAgger: a policy's rollout). Its
pushes are open-loop action sequences simulated from the pre-contact point, so it plans again as soon as
the agent has left them: more than ``PUSH_TRACKING_TOLERANCE`` px from the last push target (its own
pushes lag by at most ~14 px), an approach whose next leg is no longer free, or an approach that ran out
of steps short of the pre-contact point (the default pushes from wherever it got to).
"""

from __future__ import annotations

import math

import numpy as np

from .env import PushTConstrainedEnv
from .regions import union_sdf, union_sdf_array

AGENT_RADIUS = 15.0
WALL_LO, WALL_HI = 22.0, 490.0  # agent centre limits (walls at 5 and 506, agent radius 15)
PUSH_TRACKING_TOLERANCE = 25.0  # px; see `relabel`


class _PlanningSim(PushTConstrainedEnv):
    """The expert's private simulator: the same physics, without the goal coverage (a polygon
    intersection) and observation each step builds, which look-ahead never reads."""

    def _get_coverage(self):
        return 0.0

    def get_obs(self):
        return {}


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


class _TGeometry:
    """The T's two rectangles in its body frame, boundary samples and a world-frame signed distance."""

    def __init__(self, block_shapes, spacing: float = 6.0):
        rects = []
        for shape in block_shapes:
            v = np.array([tuple(p) for p in shape.get_vertices()])
            lo, hi = v.min(0), v.max(0)
            rects.append(((lo + hi) / 2, (hi - lo) / 2))
        self.rects = rects
        pts, normals = [], []
        for center, half in rects:
            for axis in (0, 1):
                for sign in (-1.0, 1.0):
                    other = 1 - axis
                    n = np.zeros(2)
                    n[axis] = sign
                    length = 2 * half[other]
                    k = max(int(length // spacing), 1)
                    ts = (np.arange(k) + 0.5) / k * length - half[other]
                    for t in ts:
                        p = center.copy()
                        p[axis] += sign * half[axis]
                        p[other] += t
                        # Keep outer-boundary points: outside (or on the edge of) every other rectangle.
                        if any(self._box_sdf_local(p + 0.5 * n, c2, h2) < 0 for c2, h2 in rects):
                            continue
                        pts.append(p)
                        normals.append(n)
        self.points = np.array(pts)
        self.normals = np.array(normals)
        # Keypoint layout of PushTEnv.get_keypoints (vertices of each shape, in order).
        self.local_keypoints = np.array([tuple(p) for s in block_shapes for p in s.get_vertices()])

    @staticmethod
    def _box_sdf_local(p, c, h):
        q = np.abs(p - c) - h
        return float(np.hypot(max(q[0], 0), max(q[1], 0)) + min(max(q[0], q[1]), 0))

    def sdf(self, pts: np.ndarray, pos, angle: float) -> np.ndarray:
        """Signed distance of world points (..., 2) to the T at pose (pos, angle)."""
        p = np.asarray(pts, dtype=np.float64) - np.asarray(pos)
        c, s = math.cos(angle), math.sin(angle)
        lx = c * p[..., 0] + s * p[..., 1]
        ly = -s * p[..., 0] + c * p[..., 1]
        out = np.full(lx.shape, np.inf)
        for center, half in self.rects:
            qx = np.abs(lx - center[0]) - half[0]
            qy = np.abs(ly - center[1]) - half[1]
            d = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)
            out = np.minimum(out, d)
        return out

    def keypoints(self, pos, angle) -> np.ndarray:
        return self.local_keypoints @ _rot(angle).T + np.asarray(pos)


class _GridPlanner:
    """Shortest agent paths on an 8-px grid around the T (and, for the careful expert, the regions)."""

    NEIGHBOURS = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]

    def __init__(self, cell: float = 8.0, obstacle_penalty: float = 25.0):
        self.cell = cell
        self.n = int(math.ceil(512 / cell))
        c = (np.arange(self.n) + 0.5) * cell
        self.centers = np.stack(np.meshgrid(c, c, indexing="xy"), axis=-1)  # [row=y, col=x, 2]
        self.penalty = obstacle_penalty

    def solve(self, start: np.ndarray, blocked: np.ndarray) -> np.ndarray:
        """Travel cost (pixels) from `start` to every cell; blocked cells cost `penalty` x their length."""
        n = self.n
        w = np.where(blocked, self.penalty, 1.0)
        dist = np.full((n + 2, n + 2), np.inf)
        si, sj = self.cell_of(start)
        inner = dist[1:-1, 1:-1]
        inner[si, sj] = 0.0
        wc = self.cell
        lengths = [wc * (math.sqrt(2) if di and dj else 1.0) for di, dj in self.NEIGHBOURS]
        for _ in range(4 * n):
            best = inner.copy()
            for (di, dj), length in zip(self.NEIGHBOURS, lengths, strict=True):
                nb = dist[1 + di : n + 1 + di, 1 + dj : n + 1 + dj]
                np.minimum(best, nb + length * w, out=best)
            if np.array_equal(best, inner):
                break
            inner[...] = best
        return inner.copy()

    def cell_of(self, p) -> tuple[int, int]:
        j = int(np.clip(p[0] // self.cell, 0, self.n - 1))
        i = int(np.clip(p[1] // self.cell, 0, self.n - 1))
        return i, j

    def path(self, dist: np.ndarray, goal: np.ndarray, start: np.ndarray) -> list[np.ndarray]:
        """Cells from `start` to `goal` following the cost field downhill (as world points)."""
        i, j = self.cell_of(goal)
        pts = [np.asarray(goal, dtype=np.float64)]
        n = self.n
        for _ in range(4 * n):
            if dist[i, j] == 0.0:
                break
            best, bi, bj = dist[i, j], i, j
            for di, dj in self.NEIGHBOURS:
                a, b = i + di, j + dj
                if 0 <= a < n and 0 <= b < n and dist[a, b] < best:
                    best, bi, bj = dist[a, b], a, b
            if (bi, bj) == (i, j):
                break
            i, j = bi, bj
            pts.append(self.centers[i, j].copy())
        pts.append(np.asarray(start, dtype=np.float64))
        return pts[::-1]


class PushTExpert:
    """Scripted PushT demonstrator (careful or careless); see the module docstring.

    Args:
        env: the (possibly wrapped) PushTConstrainedEnv (or gym_pusht PushTEnv) it acts in.
        careful: respect the user's force threshold and regions.
        rng: numpy Generator (or seed) for the random choices.
        fast_speed / fine_speed: push speed in pixels per control step far from / near the goal.
        force_margin: the careful expert keeps simulated peak forces under force_margin x threshold.
        n_candidates: push primitives simulated per decision.
        top_k: the choice is made at random among the top_k candidates (softmax on score).
        relabel: plan again whenever the agent has left the plan (see the module docstring), for labelling
            states that another controller drives.
    """

    def __init__(
        self,
        env,
        careful: bool = True,
        rng=None,
        fast_speed: float = 14.0,
        fine_speed: float = 6.0,
        force_margin: float = 0.8,
        n_candidates: int = 48,
        top_k: int = 4,
        temperature: float = 0.15,
        relabel: bool = False,
    ):
        self.env = env.unwrapped
        self.careful = bool(careful)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.fast_speed = float(fast_speed)
        self.fine_speed = float(fine_speed)
        self.force_margin = float(force_margin)
        self.n_candidates = int(n_candidates)
        self.top_k = int(top_k)
        self.temperature = float(temperature)
        self.relabel = bool(relabel)
        self.sim = _PlanningSim(obs_type="environment_state_agent_pos", force_threshold=math.inf,
                                       n_regions=0, max_regions=0)
        self.sim.reset(seed=0)
        self.geom = _TGeometry(self.sim._block_shapes)
        self.grid = _GridPlanner()
        self.force_per_speed = 800.0  # force units per (px / control step), refined from simulated pushes
        self.reset()

    # ------------------------------------------------------------------ public API
    def reset(self, observation=None, info=None):
        self.mode = "plan"
        self.path: list[np.ndarray] = []
        self.push_actions: list[np.ndarray] = []
        self.pre_contact = None
        self.steps_in_mode = 0
        self.planned_block = None
        self.last_target = None

    def act(self, observation=None, info=None) -> np.ndarray:
        env = self.env
        agent = np.array(env.agent.position)
        block = (np.array(env.block.position), float(env.block.angle))
        if self.mode == "approach" and self._block_moved(block):
            self.mode = "plan"  # something bumped the T: the plan is stale
        if self.relabel and self._left_plan(agent, block):
            self.mode = "plan"
        if self.mode == "plan":
            self._plan(agent, block)
        self.steps_in_mode += 1
        action = agent
        if self.mode == "approach":
            if np.linalg.norm(agent - self.pre_contact) < 5.0 or (self.steps_in_mode > 40 and not self.relabel):
                self.mode = "push"
                self.steps_in_mode = 1
            else:
                if self.steps_in_mode > 40:  # relabel: never push from short of the pre-contact point
                    self._plan(agent, block)
                    self.steps_in_mode = 1
                action = self._approach_action(agent)
        if self.mode == "push":
            action = self.push_actions.pop(0)
            if not self.push_actions:
                self.mode = "plan"
        self.last_target = np.clip(action, 0.0, 512.0).astype(np.float32)
        return self.last_target

    def _left_plan(self, agent, block) -> bool:
        """Whether a controller other than the expert has taken the agent off its plan (`relabel`)."""
        if self.mode == "push":
            return self.last_target is None or np.linalg.norm(agent - self.last_target) > PUSH_TRACKING_TOLERANCE
        if self.mode == "approach":
            _, regions = self._user()
            target = self.path[0] if self.path else self.pre_contact
            return not self._segment_free(agent, np.asarray(target, dtype=float), block, regions)
        return False

    # ------------------------------------------------------------------ constraints of the user
    def _user(self):
        user = getattr(self.env, "user", None)
        if user is None or not self.careful:
            return math.inf, ()
        return user.force_threshold, tuple(user.regions)

    # ------------------------------------------------------------------ planning
    def _goal_keypoints(self):
        g = self.env.goal_pose
        return self.geom.keypoints(g[:2], g[2])

    def _cost(self, pos, angle) -> float:
        return float(np.linalg.norm(self.geom.keypoints(pos, angle) - self._goal_keypoints(), axis=1).mean())

    def _block_moved(self, block) -> bool:
        p0, a0 = self.planned_block
        return np.linalg.norm(block[0] - p0) > 2.0 or abs(block[1] - a0) > 0.03

    def _blocked(self, block, regions) -> np.ndarray:
        c = self.grid.centers
        blocked = self.geom.sdf(c, *block) < AGENT_RADIUS + 4.0
        blocked |= (c[..., 0] < WALL_LO) | (c[..., 0] > WALL_HI) | (c[..., 1] < WALL_LO) | (c[..., 1] > WALL_HI)
        if regions:
            blocked |= union_sdf_array(regions, c) < 8.0
        return blocked

    def _plan(self, agent, block):
        thr, regions = self._user()
        cost0 = self._cost(*block)
        fine = cost0 < 20.0
        blocked = self._blocked(block, regions)
        dist = self.grid.solve(agent, blocked)

        # Speed: as fast as the phase allows, slow enough for the user's threshold (careful only).
        speed = self.fine_speed if fine else self.fast_speed
        if math.isfinite(thr):
            speed = min(speed, max(2.0, 0.75 * self.force_margin * thr / self.force_per_speed))
        lengths = (3.0, 6.0, 10.0) if cost0 < 8.0 else (6.0, 12.0, 20.0) if fine else (15.0, 30.0, 50.0)

        R = _rot(block[1])
        pts_w = self.geom.points @ R.T + block[0]
        nrm_w = self.geom.normals @ R.T
        n_pts = len(pts_w)
        idx = self.rng.choice(n_pts, size=min(self.n_candidates, n_pts * 3), replace=n_pts < self.n_candidates)
        candidates = []
        for k in idx:
            delta = math.radians(self.rng.choice([-30.0, -15.0, 0.0, 15.0, 30.0]))
            u = -(_rot(delta) @ nrm_w[k])
            length = float(self.rng.choice(lengths))
            pre = pts_w[k] - u * (AGENT_RADIUS + 5.0)
            if not (WALL_LO <= pre[0] <= WALL_HI and WALL_LO <= pre[1] <= WALL_HI):
                continue
            if self.geom.sdf(pre[None], *block)[0] < AGENT_RADIUS + 2.0:
                continue  # the pre-contact point collides with another part of the T
            if regions and union_sdf(regions, *pre) < 4.0:
                continue
            approach = self._approach_cost(dist, blocked, pre, agent)
            if not math.isfinite(approach):
                continue
            candidates.append((pre, u, length, approach))
        if not candidates:
            # Nothing reachable: back off from the T towards the workspace centre and try again.
            self._back_off(agent, block)
            return

        scored = []
        for pre, u, length, approach in candidates:
            result = self._simulate(agent, block, pre, u, length, speed, thr, regions)
            if result is None:
                continue
            cost1, actions, n_push = result
            approach_steps = approach / 25.0 + 2.0
            gain = cost0 - cost1
            scored.append((gain / (approach_steps + n_push), gain, pre, actions))
        if not scored:
            speed = max(2.0, speed / 2)
            for pre, u, length, approach in candidates[: self.n_candidates // 2]:
                result = self._simulate(agent, block, pre, u, min(length, 6.0), speed, thr, regions)
                if result is not None:
                    cost1, actions, n_push = result
                    scored.append(((cost0 - cost1) / (approach / 25.0 + 2.0 + n_push), cost0 - cost1, pre, actions))
        if not scored:
            self._back_off(agent, block)
            return
        scored.sort(key=lambda s: -s[0])
        top = scored[: self.top_k]
        best = top[0][0]
        scale = max(abs(best), 1e-6) * self.temperature
        logits = np.array([(s[0] - best) / scale for s in top])
        p = np.exp(logits - logits.max())
        p /= p.sum()
        choice = top[int(self.rng.choice(len(top), p=p))]
        _, _, pre, actions = choice
        self.pre_contact = pre
        self.push_actions = [a for a in actions]
        self.path = self._smooth(self.grid.path(dist, pre, agent), block, regions)
        self.mode = "approach"
        self.steps_in_mode = 0
        self.planned_block = block

    def _approach_cost(self, dist, blocked, pre, agent) -> float:
        if np.linalg.norm(pre - agent) < 1.5 * self.grid.cell:
            return float(np.linalg.norm(pre - agent))
        i, j = self.grid.cell_of(pre)
        best = math.inf
        n = self.grid.n
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if 0 <= a < n and 0 <= b < n and not blocked[a, b]:
                    best = min(best, dist[a, b] + float(np.linalg.norm(self.grid.centers[a, b] - pre)))
        if best > 10 * 512:
            return math.inf
        return best

    def _back_off(self, agent: np.ndarray, block) -> None:
        """Step 30 px away from the T towards the workspace centre, then plan again."""
        away = agent + 30.0 * _unit(np.array([256.0, 256.0]) - agent)
        self.mode, self.path, self.pre_contact = "approach", [away], away
        self.push_actions = [away]
        self.planned_block = block
        self.steps_in_mode = 0

    def _simulate(self, agent, block, pre, u, length, speed, thr, regions):
        """Run the push in the private sim; None when it breaks the user's constraints (careful)."""
        sim = self.sim
        sim.agent.position = tuple(pre)
        sim.agent.velocity = (0.0, 0.0)
        sim.block.angle = block[1]
        sim.block.position = tuple(block[0])
        sim.block.velocity = (0.0, 0.0)
        sim.block.angular_velocity = 0.0
        travel = 5.0 + length
        n_push = int(math.ceil(travel / speed))
        actions = [pre + u * min(speed * (k + 1), travel) for k in range(n_push)]
        actions.append(pre + u * max(travel - 12.0, 0.0))  # ease off before leaving
        peak = 0.0
        for a in actions:
            sim.step(a)
            peak = max(peak, sim._last_force)
            if regions and union_sdf(regions, *sim.agent.position) < 2.0:
                return None
        if peak > 0:
            est = peak / speed
            self.force_per_speed = 0.9 * self.force_per_speed + 0.1 * max(est, self.force_per_speed * 0.5)
        if peak > self.force_margin * thr:
            return None
        return self._cost(np.array(sim.block.position), float(sim.block.angle)), actions, len(actions)

    def _smooth(self, pts, block, regions) -> list[np.ndarray]:
        """Shortcut a grid path where the straight segment stays clear."""
        if len(pts) <= 2:
            return pts[1:]
        out = []
        i = 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self._segment_free(pts[i], pts[j], block, regions):
                j -= 1
            out.append(pts[j])
            i = j
        return out

    def _segment_free(self, a, b, block, regions) -> bool:
        n = max(int(np.linalg.norm(b - a) // 4.0), 1) + 1
        s = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
        # The first samples may be inside the inflated T when the agent has just pushed it.
        d = self.geom.sdf(s, *block)
        start_inside = d[0] < AGENT_RADIUS + 3.0
        ok = d >= AGENT_RADIUS + 3.0
        if start_inside:
            # Allow leaving: the distance must not decrease while inside.
            leaving = np.concatenate([[True], np.diff(d) >= -1e-6])
            ok = ok | leaving
        if not ok.all():
            return False
        if regions and np.any(union_sdf_array(regions, s) < 6.0):
            return False
        return True

    def _approach_action(self, agent) -> np.ndarray:
        while len(self.path) > 1 and np.linalg.norm(self.path[0] - agent) < 12.0:
            self.path.pop(0)
        target = self.path[0] if self.path else self.pre_contact
        return np.clip(target, 0.0, 512.0).astype(np.float32)


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0])
