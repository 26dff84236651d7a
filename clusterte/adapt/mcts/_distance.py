"""Obstacle-aware distance-to-go: a grid wavefront around the arena's boxes."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from clusterte.adapt.mcts._arena import Arena

__all__ = ["DistanceField", "distance_field"]


class DistanceField:
    """Approximate obstacle-aware (geodesic) distance from any point to ``target`` for a disc
    robot, on a grid: exact Euclidean distance on cells that see the target along a straight
    line with clearance ``robot_radius + margin``; beyond, an 8-connected wavefront in which
    cells with less than that clearance (narrow passages, near walls) cost ``narrow_cost``
    times more; values are extended a few cells into obstacles so that lookups near their
    boundary stay finite, and unreachable cells get ``euclid + max finite``.  Evaluated with
    bilinear interpolation.  Used to rank goal-directed actions and to value leaves, so the
    planner is neither trapped behind obstacles nor lured into gaps it cannot pass safely.

    Parameters
    ----------
    arena : Arena
    target : array-like of shape (2,)
    res : float, optional
        Cell size; default ``max(0.04, sqrt(area / max_cells))``.
    margin : float, default=0.1
        Clearance beyond ``robot_radius`` below which a cell counts as narrow.
    narrow_cost : float, default=4.0
        Cost multiplier of narrow cells.
    max_cells : int, default=12000

    Attributes
    ----------
    grid : ndarray of shape (ny, nx)
        Distance-to-go at the cell centres.
    x0, y0, res : float
        Grid origin (the arena's lower-left corner) and cell size.
    nx, ny : int
    """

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
        self._flat = D.ravel()
        self._flat_list = self._flat.tolist()

    def __call__(self, px, py) -> np.ndarray:
        """Vectorised bilinear lookup.

        Parameters
        ----------
        px, py : array-like of shape (...)

        Returns
        -------
        ndarray of shape (...)
        """
        gx = np.asarray(px, dtype=float) * self._inv - self._ox
        gy = np.asarray(py, dtype=float) * self._inv - self._oy
        j0 = np.minimum(np.maximum(gx.astype(np.intp), 0), self.nx - 2)
        i0 = np.minimum(np.maximum(gy.astype(np.intp), 0), self.ny - 2)
        fx = np.minimum(np.maximum(gx - j0, 0.0), 1.0)
        fy = np.minimum(np.maximum(gy - i0, 0.0), 1.0)
        k = i0 * self.nx + j0
        f = self._flat
        f00 = f[k]
        f01 = f[k + 1]
        k += self.nx
        f10 = f[k]
        top = f00 + fx * (f01 - f00)
        bot = f10 + fx * (f[k + 1] - f10)
        return top + fy * (bot - top)

    def at(self, x: float, y: float) -> float:
        """Scalar bilinear lookup (the planner's inner loop)."""
        gx = (x - self.x0) / self.res - 0.5
        gy = (y - self.y0) / self.res - 0.5
        j0 = min(max(int(math.floor(gx)), 0), self.nx - 2)
        i0 = min(max(int(math.floor(gy)), 0), self.ny - 2)
        fx = min(max(gx - j0, 0.0), 1.0)
        fy = min(max(gy - i0, 0.0), 1.0)
        f = self._flat_list
        k = i0 * self.nx + j0
        top = f[k] + fx * (f[k + 1] - f[k])
        bot = f[k + self.nx] + fx * (f[k + self.nx + 1] - f[k + self.nx])
        return top + fy * (bot - top)


@lru_cache(maxsize=32)
def _cached_field(arena: Arena, tx: float, ty: float) -> DistanceField:
    return DistanceField(arena, (tx, ty))


def distance_field(arena: Arena, target) -> DistanceField | None:
    """Cached :class:`DistanceField` for (arena, target).

    Parameters
    ----------
    arena : Arena
    target : array-like of shape (2,)
        Rounded to 1e-9 for the cache key (32 fields are kept).

    Returns
    -------
    DistanceField or None
        None when the arena has no obstacles (then the Euclidean distance is exact).
    """
    if not arena.obstacles:
        return None
    return _cached_field(arena, round(float(target[0]), 9), round(float(target[1]), 9))
