"""UCT planner with double progressive widening over a repertoire of walking policies.

This is the planning half of RTE (Chatzilygeroudis et al., 2018, "Reset-free Trial-and-Error
Learning for Robot Damage Recovery"): the robot stands at ``pose = (x, y, yaw)`` in a walled
arena with box obstacles and must reach ``target = (tx, ty)``.  An action is a repertoire policy
id ``a``; executing it moves the robot by a robot-frame displacement ``(dx, dy, dyaw)`` which the
learned model predicts as the independent Gaussian ``N(mean[a], var[a])`` per dimension.

The search is Monte-Carlo tree search with UCT and *double progressive widening* (DPW):

* a state node visited ``N`` times may have ``ceil(pw_action_k * N**pw_action_alpha)`` action
  children.  They are added in a goal-directed order from per-node batches of
  ``n_candidates`` policies whose predicted mean end points have the smallest distance-to-go
  among those whose mean move is collision-free, with ``n_random`` random policies
  interleaved; one ``O(K)`` vectorised ranking per batch, everything else per node is
  ``O(n_candidates)``.
* an action node tried ``n`` times may have ``ceil(pw_outcome_k * n**pw_outcome_alpha)``
  continuing outcome children.  Outcomes are drawn from the Gaussian in vectorised batches of
  ``outcome_samples``; the terminal ones (collision / reach) enter the action value in
  expectation (their empirical frequency times their reward), the non-terminal ones become
  the DPW outcome children (revisited least-visited first, i.e. uniformly, as they are i.i.d.
  draws).  This keeps collision risk from being missed by a handful of outcome children.

Rewards: ``reward_reach`` when the end point is within ``arena.target_radius`` of the target
(terminal), ``penalty_collision`` when the straight segment of the move leaves the arena or
touches an obstacle (terminal; the robot is a disc of radius ``arena.robot_radius``), otherwise
``-step_cost``.  Returns are discounted with ``gamma`` over a horizon of ``max_depth`` steps
(tree + rollout).  New outcome nodes are valued by a goal-directed epsilon-greedy rollout on
mean outcomes (the collision-free move with the smallest distance-to-go among ~``rollout_actions``
representative policies), ended by a leaf heuristic: the discounted return of walking the
remaining distance-to-go in typical long steps.

Distance-to-go is Euclidean in an empty arena and an obstacle-aware grid wavefront
(:class:`DistanceField`, cached per (arena, target), ~30 ms to build at 100x100 cells) when
there are obstacles, so the planner is not trapped behind them.

Everything is pure numpy + Python; all randomness comes from the ``numpy.random.Generator``
passed to :func:`plan`, so a plan is a deterministic function of the Generator's state.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

__all__ = [
    "Arena",
    "MCTSConfig",
    "benchmark_decision",
    "DistanceField",
    "compose",
    "distance_field",
    "greedy_action",
    "plan",
    "wrap_angle",
]

TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % TWO_PI - math.pi


def _wrap(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


def compose(pose, delta) -> np.ndarray:
    """Pose composition ``pose ⊕ delta``.

    ``pose``: (3,) or (N, 3) world poses (x, y, yaw); ``delta``: (3,) or (K, 3) robot-frame
    displacements (dx, dy, dyaw).  Broadcasts like numpy (one pose with many deltas gives
    (K, 3)).  Yaw is wrapped to [-pi, pi).
    """
    pose = np.asarray(pose, dtype=float)
    delta = np.asarray(delta, dtype=float)
    yaw = pose[..., 2]
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = delta[..., 0], delta[..., 1]
    x = pose[..., 0] + c * dx - s * dy
    y = pose[..., 1] + s * dx + c * dy
    th = wrap_angle(yaw + delta[..., 2])
    return np.stack(np.broadcast_arrays(x, y, th), axis=-1)


# --------------------------------------------------------------------------------------------
# Arena
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Arena:
    """Rectangular walled arena with axis-aligned box obstacles ``(cx, cy, hx, hy)``
    (centre and half extents).  The robot is a disc of radius ``robot_radius``."""

    xmin: float
    xmax: float
    ymin: float
    ymax: float
    obstacles: tuple[tuple[float, float, float, float], ...] = ()
    target_radius: float = 0.25
    robot_radius: float = 0.15
    _boxes: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        obs = tuple(tuple(float(v) for v in b) for b in self.obstacles)
        for b in obs:
            if len(b) != 4:
                raise ValueError(f"obstacle must be (cx, cy, hx, hy), got {b}")
        if not (self.xmin < self.xmax and self.ymin < self.ymax):
            raise ValueError("arena bounds must satisfy xmin < xmax and ymin < ymax")
        object.__setattr__(self, "obstacles", obs)
        boxes = np.array(obs, dtype=float).reshape(-1, 4)
        boxes.setflags(write=False)
        object.__setattr__(self, "_boxes", boxes)

    # ---- vectorised API ---------------------------------------------------------------------
    def inside(self, xy, margin: float = 0.0) -> np.ndarray:
        """True where the point(s) ``xy`` (..., 2) lie inside the walls shrunk by ``margin``."""
        xy = np.asarray(xy, dtype=float)
        x, y = xy[..., 0], xy[..., 1]
        return (
            (x - margin >= self.xmin)
            & (x + margin <= self.xmax)
            & (y - margin >= self.ymin)
            & (y + margin <= self.ymax)
        )

    def collides(self, xy, radius: float | None = None) -> np.ndarray:
        """True where a disc of ``radius`` (default ``robot_radius``) centred at ``xy`` (..., 2)
        crosses a wall or overlaps an obstacle box."""
        r = self.robot_radius if radius is None else float(radius)
        xy = np.asarray(xy, dtype=float)
        if xy.ndim == 1:
            return self._hits_xy(xy[None, 0], xy[None, 1], r)[0]
        return self._hits_xy(xy[..., 0], xy[..., 1], r)

    def _hits_xy(self, px: np.ndarray, py: np.ndarray, r: float) -> np.ndarray:
        hit = (px < self.xmin + r) | (px > self.xmax - r) | (py < self.ymin + r)
        hit |= py > self.ymax - r
        r2 = r * r
        for cx, cy, hx, hy in self.obstacles:
            ex = np.abs(px - cx) - hx
            np.maximum(ex, 0.0, out=ex)
            ey = np.abs(py - cy) - hy
            np.maximum(ey, 0.0, out=ey)
            ex *= ex
            ey *= ey
            ex += ey
            hit |= ex <= r2 if r2 == 0.0 else ex < r2
        return hit

    def segment_collides(
        self, p0, p1, radius: float | None = None, n_samples: int = 4
    ) -> np.ndarray:
        """True where the straight move from ``p0`` to ``p1`` (..., 2) collides, checked at
        ``n_samples`` points ``p0 + t (p1 - p0)``, ``t = 1/n .. 1`` (the start is excluded)."""
        p0 = np.asarray(p0, dtype=float)[..., :2]
        p1 = np.asarray(p1, dtype=float)[..., :2]
        t = np.arange(1, n_samples + 1, dtype=float) / n_samples
        pts = p0[..., None, :] + t[:, None] * (p1 - p0)[..., None, :]
        return np.any(self.collides(pts, radius), axis=-1)

    # ---- scalar fast paths used inside the tree ---------------------------------------------
    def _point_hits(self, x: float, y: float, r: float) -> bool:
        if x - r < self.xmin or x + r > self.xmax or y - r < self.ymin or y + r > self.ymax:
            return True
        for cx, cy, hx, hy in self.obstacles:
            ex = abs(x - cx) - hx
            if ex >= r:
                continue
            ey = abs(y - cy) - hy
            if ey >= r:
                continue
            if ex <= 0.0 or ey <= 0.0 or ex * ex + ey * ey < r * r:
                return True
        return False

    def _segment_hits(self, x0: float, y0: float, x1: float, y1: float, n: int) -> bool:
        r = self.robot_radius
        if self._point_hits(x1, y1, r):
            return True
        ddx, ddy = x1 - x0, y1 - y0
        for i in range(1, n):
            t = i / n
            if self._point_hits(x0 + t * ddx, y0 + t * ddy, r):
                return True
        return False


# --------------------------------------------------------------------------------------------
# Distance-to-go field
# --------------------------------------------------------------------------------------------


class DistanceField:
    """Approximate obstacle-aware (geodesic) distance from any point to ``target`` for a disc
    robot, on a grid: exact Euclidean distance on cells that see the target along a straight
    line with clearance ``robot_radius + margin``; beyond, an 8-connected wavefront in which
    cells with less than that clearance (narrow passages, near walls) cost ``narrow_cost``
    times more; values are extended a few cells into obstacles so that lookups near their
    boundary stay finite, and unreachable cells get ``euclid + max finite``.  Evaluated with
    bilinear interpolation.  Used to rank goal-directed actions and to value leaves, so the
    planner is neither trapped behind obstacles nor lured into gaps it cannot pass safely."""

    def __init__(
        self,
        arena: Arena,
        target,
        res: float | None = None,
        margin: float = 0.1,
        narrow_cost: float = 4.0,
        max_cells: int = 12000,
    ):
        tx, ty = float(target[0]), float(target[1])
        w, h = arena.xmax - arena.xmin, arena.ymax - arena.ymin
        if res is None:
            res = max(0.04, math.sqrt(w * h / max_cells))
        nx, ny = max(2, math.ceil(w / res)), max(2, math.ceil(h / res))
        self.x0, self.y0, self.res, self.nx, self.ny = arena.xmin, arena.ymin, res, nx, ny
        cx = arena.xmin + (np.arange(nx) + 0.5) * res
        cy = arena.ymin + (np.arange(ny) + 0.5) * res
        gx, gy = np.meshgrid(cx, cy)  # (ny, nx)
        r = arena.robot_radius
        free = ~arena._hits_xy(gx, gy, r)
        wide = ~arena._hits_xy(gx, gy, r + margin)
        cost = np.where(wide, 1.0, narrow_cost)
        eu = np.hypot(gx - tx, gy - ty)
        # straight-line visibility of the target with clearance r + margin (only boxes block:
        # cells near walls are handled by the wide mask)
        vis = wide.copy()
        if arena.obstacles:
            n_s = max(2, math.ceil(math.hypot(w, h) / (2.0 * res)))
            t = np.linspace(0.0, 1.0, n_s)
            r2 = (r + margin) ** 2
            for i in range(ny):  # row by row keeps the temporaries small
                if not vis[i].any():
                    continue
                px = gx[i, :, None] + t * (tx - gx[i, :, None])
                py = gy[i, :, None] + t * (ty - gy[i, :, None])
                hit = np.zeros(px.shape, bool)
                for bx, by, hx, hy in arena.obstacles:
                    ex = np.maximum(np.abs(px - bx) - hx, 0.0)
                    ey = np.maximum(np.abs(py - by) - hy, 0.0)
                    hit |= ex * ex + ey * ey < r2
                vis[i] &= ~hit.any(axis=1)
        D = np.where(vis, eu, np.inf)
        # the target's own neighbourhood always seeds the wavefront (target in a narrow spot)
        near = free & (eu <= max(1.5 * res, arena.target_radius))
        D = np.where(near & ~vis, eu * narrow_cost, D)
        steps = [(di, dj, res * math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1)]
        steps = [st for st in steps if st[2] > 0]

        def relax(D, mask, cost):
            Dn = D.copy()
            for di, dj, c in steps:
                sl_src = (slice(max(0, -di), ny - max(0, di)), slice(max(0, -dj), nx - max(0, dj)))
                sl_dst = (slice(max(0, di), ny - max(0, -di)), slice(max(0, dj), nx - max(0, -dj)))
                step_cost = c * 0.5 * (cost[sl_src] + cost[sl_dst])
                dst = Dn[sl_dst]
                np.minimum(dst, D[sl_src] + step_cost, out=dst)
            return np.where(mask, Dn, D)

        for _ in range(8 * (nx + ny)):
            Dn = relax(D, free, cost)
            if np.array_equal(Dn, D):
                break
            D = Dn
        # extend into blocked cells (bilinear lookups near boundaries)
        ones = np.ones_like(cost)
        for _ in range(math.ceil(r / res) + 2):
            D = relax(D, ~free & ~np.isfinite(D), ones)
        fin = np.isfinite(D)
        if not fin.any():
            D = eu
        elif not fin.all():
            D = np.where(fin, D, eu + D[fin].max())
        self.grid = D
        self._inv = 1.0 / res
        self._ox = self.x0 / res + 0.5
        self._oy = self.y0 / res + 0.5
        self.flat = D.ravel()
        self.flat_l = self.flat.tolist()

    def __call__(self, px, py) -> np.ndarray:
        """Vectorised bilinear lookup."""
        gx = np.asarray(px, dtype=float) * self._inv - self._ox
        gy = np.asarray(py, dtype=float) * self._inv - self._oy
        j0 = np.minimum(np.maximum(gx.astype(np.intp), 0), self.nx - 2)
        i0 = np.minimum(np.maximum(gy.astype(np.intp), 0), self.ny - 2)
        fx = np.minimum(np.maximum(gx - j0, 0.0), 1.0)
        fy = np.minimum(np.maximum(gy - i0, 0.0), 1.0)
        k = i0 * self.nx + j0
        f = self.flat
        f00 = f[k]
        f01 = f[k + 1]
        k += self.nx
        f10 = f[k]
        top = f00 + fx * (f01 - f00)
        bot = f10 + fx * (f[k + 1] - f10)
        return top + fy * (bot - top)

    def at(self, x: float, y: float) -> float:
        """Scalar bilinear lookup."""
        gx = (x - self.x0) / self.res - 0.5
        gy = (y - self.y0) / self.res - 0.5
        j0 = min(max(int(math.floor(gx)), 0), self.nx - 2)
        i0 = min(max(int(math.floor(gy)), 0), self.ny - 2)
        fx = min(max(gx - j0, 0.0), 1.0)
        fy = min(max(gy - i0, 0.0), 1.0)
        f = self.flat_l
        k = i0 * self.nx + j0
        top = f[k] + fx * (f[k + 1] - f[k])
        bot = f[k + self.nx] + fx * (f[k + self.nx + 1] - f[k + self.nx])
        return top + fy * (bot - top)


@lru_cache(maxsize=32)
def _cached_field(arena: Arena, tx: float, ty: float) -> DistanceField:
    return DistanceField(arena, (tx, ty))


def distance_field(arena: Arena, target) -> DistanceField | None:
    """Cached :class:`DistanceField` for (arena, target); None when the arena has no
    obstacles (then the Euclidean distance is exact)."""
    if not arena.obstacles:
        return None
    return _cached_field(arena, round(float(target[0]), 9), round(float(target[1]), 9))


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MCTSConfig:
    """Planner settings.  Defaults keep one decision at K = 2000 well under 0.3 s."""

    iterations: int = 400
    max_depth: int = 10  # total horizon (tree + rollout), in steps
    c_uct: float = 1.0
    gamma: float = 0.95
    pw_action_k: float = 1.0
    pw_action_alpha: float = 0.5
    pw_outcome_k: float = 1.0
    pw_outcome_alpha: float = 0.4
    reward_reach: float = 1.0
    penalty_collision: float = -5.0
    step_cost: float = 0.02
    n_candidates: int = 12  # best policies by predicted end point per node (per batch)
    n_random: int = 6  # extra random policies per batch (interleaved)
    outcome_samples: int = 32  # outcome draws per (node, action) batch, checked vectorised
    rollout_epsilon: float = 0.05  # rollout picks a random (free) policy with this prob.
    rollout_actions: int = 256  # rollouts pick among ~this many representative policies
    rollout_noise: bool = False  # rollouts follow mean outcomes (tree nodes always sample)
    segment_samples: int = 4  # collision checks along a move
    geodesic: bool = True  # obstacle-aware distance-to-go (grid wavefront, cached per target)
    leaf_heuristic: bool = True  # value rollout ends by straight-line steps-to-go
    time_budget_s: float | None = None  # optional wall-clock cap on the search

    def __post_init__(self):
        if self.iterations < 1 or self.max_depth < 1:
            raise ValueError("iterations and max_depth must be >= 1")
        if not (0.0 < self.gamma <= 1.0):
            raise ValueError("gamma must be in (0, 1]")
        if self.n_candidates < 1 or self.n_random < 0 or self.segment_samples < 1:
            raise ValueError("n_candidates >= 1, n_random >= 0, segment_samples >= 1")
        if self.outcome_samples < 1:
            raise ValueError("outcome_samples must be >= 1")


# --------------------------------------------------------------------------------------------
# Search internals
# --------------------------------------------------------------------------------------------


class _Stream:
    """Buffered draws from the caller's Generator (refilled in chunks, so the sequence, and
    hence the plan, is a deterministic function of the Generator's state)."""

    __slots__ = ("rng", "chunk", "_z", "_zi", "_u", "_ui", "_zb", "_zbi")

    def __init__(self, rng: np.random.Generator, chunk: int):
        self.rng = rng
        self.chunk = max(256, int(chunk))
        self._z: list[float] = []
        self._zi = 0
        self._u: list[float] = []
        self._ui = 0
        self._zb = np.empty((0, 3))
        self._zbi = 0

    def normal(self) -> float:
        if self._zi >= len(self._z):
            self._z = self.rng.standard_normal(self.chunk).tolist()
            self._zi = 0
        v = self._z[self._zi]
        self._zi += 1
        return v

    def uniform(self) -> float:
        if self._ui >= len(self._u):
            self._u = self.rng.random(self.chunk).tolist()
            self._ui = 0
        v = self._u[self._ui]
        self._ui += 1
        return v

    def normal_block(self, n: int) -> np.ndarray:
        if self._zbi + n > len(self._zb):
            self._zb = self.rng.standard_normal((max(self.chunk, n), 3))
            self._zbi = 0
        out = self._zb[self._zbi : self._zbi + n]
        self._zbi += n
        return out


class _State:
    __slots__ = ("x", "y", "yaw", "n", "visits", "actions", "cands", "ci", "seen", "ext")

    def __init__(self, x: float, y: float, yaw: float):
        self.x = x
        self.y = y
        self.yaw = yaw
        self.n = 0  # descents through this state
        self.visits = 0  # times chosen as an outcome of its parent action
        self.actions: list[_Action] = []
        self.cands: list[int] | None = None  # ordered candidate actions (lazy)
        self.ci = 0  # next candidate to add as an action child
        self.seen: set[int] | None = None
        self.ext = 0


class _Action:
    """Statistics of one (state, policy) pair.  Terminal outcomes (collision / reach) are
    accounted for in expectation from all outcome draws; the non-terminal draws form the pool
    from which DPW adds continuing outcome children."""

    __slots__ = ("a", "n", "w", "det", "ns", "nc", "nr", "pool", "outcomes")

    def __init__(self, a: int, det: bool):
        self.a = a
        self.n = 0
        self.w = 0.0
        self.det = det  # zero variance: one draw / one outcome child suffices
        self.ns = 0  # outcome draws
        self.nc = 0  # ... that collide
        self.nr = 0  # ... that reach the target
        self.pool: list[list[float]] = []  # unused non-terminal end poses
        self.outcomes: list[_State] = []


class _Search:
    def __init__(self, target, mean, var, arena: Arena, cfg: MCTSConfig, rng):
        self.cfg = cfg
        self.arena = arena
        self.rng = rng
        self.tx = float(target[0])
        self.ty = float(target[1])
        self.r2 = float(arena.target_radius) ** 2
        mean = np.asarray(mean, dtype=float)
        var = np.asarray(var, dtype=float)
        if mean.ndim != 2 or mean.shape[1] != 3 or var.shape != mean.shape:
            raise ValueError(f"mean and var must both be (K, 3), got {mean.shape}, {var.shape}")
        if mean.shape[0] < 1:
            raise ValueError("empty repertoire")
        std = np.sqrt(np.maximum(var, 0.0))
        self.K = mean.shape[0]
        self.mean = mean
        self.std = std
        self.mxy = np.ascontiguousarray(mean[:, :2])
        self.m2 = np.einsum("ij,ij->i", self.mxy, self.mxy)
        self.mean_l = mean.tolist()
        self.std_l = std.tolist()
        self.det_l = (std.max(axis=1) == 0.0).tolist()
        self.stream = _Stream(rng, 4096)
        self.n_pre = min(self.K, cfg.n_candidates)
        self.n_roll = min(self.K, 32)
        self.roll_arr = _rollout_subset(mean, std, cfg.rollout_actions)
        self.roll_ids = self.roll_arr.tolist()
        self.roll_mxy = np.ascontiguousarray(self.mxy[self.roll_arr])
        self.roll_m2 = self.m2[self.roll_arr]
        self.field = distance_field(arena, target) if cfg.geodesic else None
        self.step_len = max(float(np.percentile(np.sqrt(self.m2), 90)), 1e-3)
        self.rr = float(arena.robot_radius)
        self.tseg = np.arange(1, cfg.segment_samples + 1, dtype=float) / cfg.segment_samples

    # ---- geometry helpers ---------------------------------------------------------------
    def _scores(self, x, y, yaw, mxy=None, m2=None) -> np.ndarray:
        """Goal distance of every policy's mean end point (lower is better): obstacle-aware
        distance-to-go when the arena has obstacles, else squared Euclidean distance up to a
        constant.  ``mxy``/``m2`` select a subset (rollouts)."""
        if mxy is None:
            mxy, m2 = self.mxy, self.m2
        c, s = math.cos(yaw), math.sin(yaw)
        if self.field is not None:
            mx, my = mxy[:, 0], mxy[:, 1]
            return self.field(x + c * mx - s * my, y + s * mx + c * my)
        ddx, ddy = self.tx - x, self.ty - y
        lx, ly = c * ddx + s * ddy, -s * ddx + c * ddy  # target in the robot frame
        return m2 - mxy @ np.array((2.0 * lx, 2.0 * ly))

    def _mean_hits(self, x, y, yaw, a) -> bool:
        m = self.mean_l[a]
        c, s = math.cos(yaw), math.sin(yaw)
        x1 = x + c * m[0] - s * m[1]
        y1 = y + s * m[0] + c * m[1]
        return self.arena._segment_hits(x, y, x1, y1, self.cfg.segment_samples)

    def _free(self, x, y, yaw, idx: np.ndarray) -> np.ndarray:
        """Vectorised: True where the mean move of policy ``idx[i]`` from (x, y, yaw) is free."""
        c, s = math.cos(yaw), math.sin(yaw)
        m = self.mxy[idx]
        ex = c * m[:, 0] - s * m[:, 1]
        ey = s * m[:, 0] + c * m[:, 1]
        t = self.tseg
        hit = self.arena._hits_xy(x + ex[:, None] * t, y + ey[:, None] * t, self.rr)
        return ~hit.any(axis=1)

    def _ranked_free(self, x, y, yaw, sc, want: int, skip=None):
        """Up to ``want`` policies (not in ``skip``) with collision-free mean moves, closest
        predicted end point first, examining a geometrically growing prefix of the ranking.
        Also returns the blocked ones met on the way (in rank order)."""
        K = self.K
        nskip = 0 if skip is None else len(skip)
        pool = min(K, nskip + 3 * want)
        while True:
            idx = np.argpartition(sc, pool - 1)[:pool] if pool < K else np.arange(K)
            idx = idx[np.argsort(sc[idx], kind="stable")]
            if skip:
                idx = idx[[a not in skip for a in idx.tolist()]]
            ok = self._free(x, y, yaw, idx) if len(idx) else np.zeros(0, bool)
            if ok.sum() >= want or pool >= K:
                return idx[ok][:want].tolist(), idx[~ok].tolist()
            pool = min(K, 4 * pool)

    # ---- tree pieces --------------------------------------------------------------------
    def _extend_candidates(self, node: _State) -> bool:
        """Append the next goal-directed batch to ``node.cands``: the ``n_candidates`` unseen
        policies whose predicted mean end points are closest to the target among those whose
        mean move is collision-free (colliding ones only once no free one is left), with
        ``n_random`` random unseen policies interleaved.  Returns False when nothing is left."""
        cfg = self.cfg
        K = self.K
        if node.cands is None:
            node.cands, node.seen, node.ext = [], set(), 0
        seen = node.seen
        if len(seen) >= K:
            return False
        n = self.n_pre
        sc = self._scores(node.x, node.y, node.yaw)
        batch, blocked = self._ranked_free(node.x, node.y, node.yaw, sc, n, seen)
        if len(batch) < n:
            batch += blocked[: n - len(batch)]
        seen.update(batch)
        if cfg.n_random > 0 and len(seen) < K:
            extra = []
            for a in self.rng.integers(0, K, size=3 * cfg.n_random).tolist():
                if a not in seen:
                    seen.add(a)
                    extra.append(a)
                    if len(extra) == cfg.n_random:
                        break
            if extra and batch:
                stride = max(2, len(batch) // len(extra))
                out, ei = [], 0
                for i, a in enumerate(batch):
                    out.append(a)
                    if (i + 1) % stride == 0 and ei < len(extra):
                        out.append(extra[ei])
                        ei += 1
                out.extend(extra[ei:])
                batch = out
            else:
                batch = batch + extra
        node.cands.extend(batch)
        node.ext += 1
        return bool(batch)

    def _draw(self, node: _State, act: _Action) -> None:
        """Draw a batch of outcomes of ``act`` from ``node`` (vectorised): count collisions and
        reaches, keep non-terminal end poses in the pool."""
        a = act.a
        S = 1 if act.det else self.cfg.outcome_samples
        d = self.mean[a] + self.std[a] * self.stream.normal_block(S)  # (S, 3) robot frame
        x, y, yaw = node.x, node.y, node.yaw
        c, s = math.cos(yaw), math.sin(yaw)
        ex = c * d[:, 0] - s * d[:, 1]
        ey = s * d[:, 0] + c * d[:, 1]
        t = self.tseg
        hit = self.arena._hits_xy(x + ex[:, None] * t, y + ey[:, None] * t, self.rr).any(axis=1)
        ex += x
        ey += y
        reach = ((ex - self.tx) ** 2 + (ey - self.ty) ** 2 <= self.r2) & ~hit
        cont = ~(hit | reach)
        act.ns += S
        nc = int(hit.sum())
        nr = int(reach.sum())
        act.nc += nc
        act.nr += nr
        if nc + nr < S:
            th = (yaw + d[cont, 2] + math.pi) % TWO_PI - math.pi
            act.pool.extend(np.stack((ex[cont], ey[cont], th), axis=1).tolist())

    def _step_mean(self, x, y, yaw, a):
        """Deterministic (mean) outcome of policy ``a``: new pose, reward, terminal."""
        m = self.mean_l[a]
        ddx, ddy, dth = m
        if self.cfg.rollout_noise and not self.det_l[a]:
            sd = self.std_l[a]
            st = self.stream
            ddx += sd[0] * st.normal()
            ddy += sd[1] * st.normal()
            dth += sd[2] * st.normal()
        c, s = math.cos(yaw), math.sin(yaw)
        x1 = x + c * ddx - s * ddy
        y1 = y + s * ddx + c * ddy
        yaw1 = _wrap(yaw + dth)
        cfg = self.cfg
        if self.arena._segment_hits(x, y, x1, y1, cfg.segment_samples):
            return x1, y1, yaw1, cfg.penalty_collision, True
        ex, ey = x1 - self.tx, y1 - self.ty
        if ex * ex + ey * ey <= self.r2:
            return x1, y1, yaw1, cfg.reward_reach, True
        return x1, y1, yaw1, -cfg.step_cost, False

    def _rollout_action(self, x, y, yaw) -> int | None:
        """Goal-directed default policy: the policy whose mean end point is closest to the
        target among collision-free mean moves (epsilon: a random free policy instead)."""
        st = self.stream
        K = self.K
        if self.cfg.rollout_epsilon > 0.0 and st.uniform() < self.cfg.rollout_epsilon:
            a = min(int(st.uniform() * K), K - 1)
            if not self._mean_hits(x, y, yaw, a):
                return a
        ids = self.roll_ids
        sc = self._scores(x, y, yaw, self.roll_mxy, self.roll_m2)
        j = int(np.argmin(sc))
        if not self._mean_hits(x, y, yaw, ids[j]):
            return ids[j]
        m = min(self.n_roll, len(sc))
        idx = np.argpartition(sc, m - 1)[:m] if m < len(sc) else np.arange(len(sc))
        idx = self.roll_arr[idx[np.argsort(sc[idx])]]
        ok = self._free(x, y, yaw, idx)
        if ok.any():
            return int(idx[int(np.argmax(ok))])
        return None

    def _rollout(self, x, y, yaw, steps: int) -> float:
        cfg = self.cfg
        g = cfg.gamma
        ret, disc = 0.0, 1.0
        for _ in range(steps):
            a = self._rollout_action(x, y, yaw)
            if a is None:  # no goal-directed free mean move: stop, value by the heuristic
                break
            x, y, yaw, r, term = self._step_mean(x, y, yaw, a)
            ret += disc * r
            if term:
                return ret
            disc *= g
        return ret + disc * self._leaf_value(x, y)

    def _leaf_value(self, x, y) -> float:
        """Optimistic value of an unexpanded pose: the discounted return of walking straight
        to the target in steps of a typical long move (``leaf_heuristic``; else 0)."""
        cfg = self.cfg
        if not cfg.leaf_heuristic:
            return 0.0
        if self.field is not None:
            d = self.field.at(x, y) - self.arena.target_radius
        else:
            d = math.hypot(x - self.tx, y - self.ty) - self.arena.target_radius
        n = max(1, math.ceil(d / self.step_len))
        g = cfg.gamma ** (n - 1)
        run = (n - 1) if cfg.gamma == 1.0 else (1.0 - g) / (1.0 - cfg.gamma)
        return g * cfg.reward_reach - cfg.step_cost * run

    def simulate(self, node: _State, depth: int) -> float:
        """One UCT descent from the non-terminal ``node`` at ``depth``; returns the (partly
        expected) discounted return from ``node`` onward."""
        cfg = self.cfg
        if depth >= cfg.max_depth:
            return self._leaf_value(node.x, node.y)
        node.n += 1
        # progressive widening over actions
        limit = math.ceil(cfg.pw_action_k * node.n**cfg.pw_action_alpha)
        if len(node.actions) < limit and (
            (node.cands is not None and node.ci < len(node.cands)) or self._extend_candidates(node)
        ):
            a = node.cands[node.ci]
            node.ci += 1
            node.actions.append(_Action(a, self.det_l[a]))
        # UCT selection (untried actions first)
        act, best_u = None, -math.inf
        logn = math.log(node.n)
        c = cfg.c_uct
        for b in node.actions:
            if b.n == 0:
                act = b
                break
            u = b.w / b.n + c * math.sqrt(logn / b.n)
            if u > best_u:
                act, best_u = b, u
        if act.ns == 0:
            self._draw(node, act)
        # terminal outcomes in expectation, continuing ones through DPW
        n_cont = act.ns - act.nc - act.nr
        q_term = (act.nc * cfg.penalty_collision + act.nr * cfg.reward_reach) / act.ns
        if n_cont == 0:
            v = q_term
        else:
            olimit = (
                1 if act.det else math.ceil(cfg.pw_outcome_k * (act.n + 1) ** cfg.pw_outcome_alpha)
            )
            if len(act.outcomes) < olimit and not act.pool:
                self._draw(node, act)  # more draws (also refines the terminal estimates)
                n_cont = act.ns - act.nc - act.nr
                q_term = (act.nc * cfg.penalty_collision + act.nr * cfg.reward_reach) / act.ns
            if len(act.outcomes) < olimit and act.pool:
                x1, y1, yaw1 = act.pool.pop()
                child = _State(x1, y1, yaw1)
                child.visits = 1
                child.n = 1  # the rollout is the child's first visit
                act.outcomes.append(child)
                vc = self._rollout(x1, y1, yaw1, cfg.max_depth - depth - 1)
            else:
                # revisit the least-visited outcome: children are i.i.d. draws, so balanced
                # visits keep Q an average over them (visit-proportional revisiting is a Polya
                # urn whose shares do not converge to the sample frequencies)
                outs = act.outcomes
                child = outs[0]
                if len(outs) > 1:
                    cv = child.visits
                    for o in outs:
                        if o.visits < cv:
                            child, cv = o, o.visits
                child.visits += 1
                vc = self.simulate(child, depth + 1)
            v = q_term + (n_cont / act.ns) * (cfg.gamma * vc - cfg.step_cost)
        act.n += 1
        act.w += v
        return v


def _rollout_subset(mean: np.ndarray, std: np.ndarray, n: int) -> np.ndarray:
    """Policies used by the rollout policy: one representative (lowest total std) per cell of
    a grid over predicted (dx, dy) sized so the disc of moves holds about ``n`` cells."""
    n_pol = mean.shape[0]
    if n_pol <= n:
        return np.arange(n_pol)
    xy = mean[:, :2]
    R = float(np.percentile(np.hypot(xy[:, 0], xy[:, 1]), 95))
    b = max(R * math.sqrt(math.pi / n), 1e-6)
    q = np.floor(xy / b).astype(np.int64)
    keys = (q[:, 0] - q[:, 0].min()) * (int(q[:, 1].max() - q[:, 1].min()) + 1) + (
        q[:, 1] - q[:, 1].min()
    )
    order = np.lexsort((std.sum(axis=1), keys))
    _, first = np.unique(keys[order], return_index=True)
    return np.sort(order[first])


def _root_choice(root: _State) -> int:
    best = max(root.actions, key=lambda a: (a.n, a.w / a.n if a.n else -math.inf))
    return int(best.a)


def plan(
    pose,
    target,
    mean,
    var,
    arena: Arena,
    cfg: MCTSConfig | None = None,
    rng: np.random.Generator | None = None,
    return_stats: bool = False,
):
    """Choose the repertoire policy to execute next.

    ``pose`` (3,) world pose, ``target`` (2,), ``mean``/``var`` (K, 3) predicted robot-frame
    outcome moments, ``rng`` an explicit ``numpy.random.Generator``.  Returns the most-visited
    root action (ties broken by mean value); with ``return_stats=True`` returns
    ``(action, stats)`` where stats holds per-root-action visits/values and the run time.
    """
    cfg = MCTSConfig() if cfg is None else cfg
    if rng is None:
        raise ValueError("plan() needs an explicit numpy Generator (rng=np.random.default_rng(s))")
    t0 = time.perf_counter()
    s = _Search(target, mean, var, arena, cfg, rng)
    root = _State(float(pose[0]), float(pose[1]), float(pose[2]))
    deadline = None if cfg.time_budget_s is None else t0 + cfg.time_budget_s
    it = 0
    for it in range(1, cfg.iterations + 1):  # noqa: B007
        s.simulate(root, 0)
        if deadline is not None and time.perf_counter() > deadline:
            break
    a = _root_choice(root)
    if not return_stats:
        return a
    stats = {
        "iterations": it,
        "seconds": time.perf_counter() - t0,
        "root_actions": [x.a for x in root.actions],
        "root_visits": [x.n for x in root.actions],
        "root_values": [x.w / x.n if x.n else float("nan") for x in root.actions],
    }
    return a, stats


def greedy_action(pose, target, mean, arena: Arena, segment_samples: int = 4) -> int:
    """One-step baseline: the policy whose predicted mean end point is closest to ``target``
    among those whose mean move does not collide (closest overall if all collide)."""
    mean = np.asarray(mean, dtype=float)
    ends = compose(np.asarray(pose, dtype=float), mean)
    d2 = np.sum((ends[:, :2] - np.asarray(target, dtype=float)[:2]) ** 2, axis=1)
    hits = arena.segment_collides(
        np.asarray(pose, dtype=float)[:2], ends[:, :2], n_samples=segment_samples
    )
    if np.all(hits):
        return int(np.argmin(d2))
    return int(np.argmin(np.where(hits, np.inf, d2)))


# --------------------------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------------------------


def synthetic_repertoire(K: int, rng: np.random.Generator, radius: float = 0.5):
    """Synthetic (mean, var): end points uniform over a disc of ``radius``, yaw in ±0.6 rad,
    per-dim std between 1 and 8 cm (yaw 0.02–0.15 rad)."""
    r = radius * np.sqrt(rng.random(K))
    th = rng.uniform(-math.pi, math.pi, K)
    mean = np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-0.6, 0.6, K)], axis=1)
    std = np.stack(
        [rng.uniform(0.01, 0.08, K), rng.uniform(0.01, 0.08, K), rng.uniform(0.02, 0.15, K)],
        axis=1,
    )
    return mean, std**2


def benchmark_decision(K: int = 2000, seeds: int = 5, cfg: MCTSConfig | None = None) -> dict:
    """Time single decisions at ``cfg`` (default config) on synthetic repertoires (outcomes
    spread over a disc of radius 0.5 m, see :func:`synthetic_repertoire`).

    Per seed, three situations in a 4 m x 4 m arena: a target ~1.9 m away behind two
    obstacles, the same in an empty arena, and a target 0.45 m ahead with the robot 0.25 m
    from a wall.  Decision times exclude the one-off :class:`DistanceField` build per
    (arena, target), reported separately as ``field_build_ms``."""
    cfg = MCTSConfig() if cfg is None else cfg
    boxes = ((0.0, 0.6, 0.3, 0.3), (-0.8, -0.6, 0.25, 0.4))
    scenarios = [
        (Arena(-2.0, 2.0, -2.0, 2.0, obstacles=boxes), (-1.2, 0.0, 0.3), (0.6, 1.2)),
        (Arena(-2.0, 2.0, -2.0, 2.0), (-1.2, 0.0, 0.3), (0.6, 1.2)),
        (Arena(-2.0, 2.0, -2.0, 2.0, obstacles=boxes), (1.0, 1.75, 0.0), (1.45, 1.7)),
    ]
    builds = []
    for arena, _, target in scenarios:
        if arena.obstacles:
            _cached_field.cache_clear()
            t0 = time.perf_counter()
            distance_field(arena, target)
            builds.append(time.perf_counter() - t0)
    _cached_field.cache_clear()
    for arena, _, target in scenarios:
        distance_field(arena, target)
    field_ms = 1e3 * float(np.mean(builds)) if builds else 0.0
    # warm-up (caches, first-call overheads)
    wm, wv = synthetic_repertoire(K, np.random.default_rng(12345))
    for arena, pose, target in scenarios:
        plan(pose, target, wm, wv, arena, cfg, np.random.default_rng(0))
    times, actions = [], []
    for sd in range(seeds):
        rng = np.random.default_rng(sd)
        mean, var = synthetic_repertoire(K, rng)
        for arena, pose, target in scenarios:
            t1 = time.perf_counter()
            a = plan(pose, target, mean, var, arena, cfg, rng)
            times.append(time.perf_counter() - t1)
            actions.append(a)
    ms = 1e3 * np.asarray(times)
    return {
        "K": K,
        "seeds": seeds,
        "decisions": len(times),
        "iterations": cfg.iterations,
        "max_depth": cfg.max_depth,
        "n_candidates": cfg.n_candidates,
        "ms_per_decision_median": float(np.median(ms)),
        "ms_per_decision_mean": float(ms.mean()),
        "ms_per_decision_p90": float(np.percentile(ms, 90)),
        "ms_per_decision_max": float(ms.max()),
        "us_per_iteration_median": float(1e3 * np.median(ms) / cfg.iterations),
        "field_build_ms": float(field_ms),
        "actions": actions,
    }


if __name__ == "__main__":  # pragma: no cover
    for k in (500, 2000):
        print(benchmark_decision(K=k))
