"""Geometry of the task: pose composition and the walled arena with box obstacles.

Poses are world ``(x, y, yaw)``; moves are robot-frame ``(dx, dy, dyaw)`` (x forward, y
left, yaw counter-clockwise; metres / radians).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from clusterte._angles import wrap_angle

__all__ = ["Arena", "compose"]


def compose(pose, delta) -> np.ndarray:
    """Pose composition ``pose ⊕ delta``.

    ``(x, y, yaw) ⊕ (dx, dy, dyaw) = (x + cos(yaw) dx - sin(yaw) dy, y + sin(yaw) dx +
    cos(yaw) dy, wrap(yaw + dyaw))``; broadcasts like numpy (one pose with many deltas
    gives one pose per delta).

    Parameters
    ----------
    pose : array-like of shape (3,) or (N, 3)
        World poses ``(x, y, yaw)``.
    delta : array-like of shape (3,) or (N, 3)
        Robot-frame displacements ``(dx, dy, dyaw)``.

    Returns
    -------
    ndarray of shape (3,) or (N, 3)
        Yaw wrapped to [-pi, pi).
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


@dataclass(frozen=True)
class Arena:
    """Rectangular walled arena with axis-aligned box obstacles; the robot is a disc.

    Hashable (used as a cache key of :func:`~clusterte.adapt.mcts.distance_field`).

    Parameters
    ----------
    xmin, xmax, ymin, ymax : float
        Walls (``xmin < xmax``, ``ymin < ymax``).
    obstacles : sequence of (cx, cy, hx, hy), default=()
        Boxes by centre and half extents (stored as a tuple of float tuples).
    target_radius : float, default=0.25
        A target is reached when the robot's centre is within this distance.
    robot_radius : float, default=0.15
        Radius of the robot's disc for collision checks.
    """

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
        """Whether points lie inside the walls shrunk by ``margin``.

        Parameters
        ----------
        xy : array-like of shape (..., 2)
        margin : float, default=0.0

        Returns
        -------
        bool ndarray of shape (...)
        """
        xy = np.asarray(xy, dtype=float)
        x, y = xy[..., 0], xy[..., 1]
        return (
            (x - margin >= self.xmin)
            & (x + margin <= self.xmax)
            & (y - margin >= self.ymin)
            & (y + margin <= self.ymax)
        )

    def collides(self, xy, radius: float | None = None) -> np.ndarray:
        """Whether a disc centred at each point crosses a wall or overlaps an obstacle box.

        Parameters
        ----------
        xy : array-like of shape (2,) or (..., 2)
        radius : float, optional
            Disc radius; default :attr:`robot_radius`.

        Returns
        -------
        bool ndarray of shape () or (...)
        """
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
        """Whether straight moves collide, checked at ``n_samples`` points
        ``p0 + t (p1 - p0)``, ``t = 1/n .. 1`` (the start is excluded).

        Parameters
        ----------
        p0, p1 : array-like of shape (..., 2) (or (..., 3) poses; yaw is ignored)
            Start and end points.
        radius : float, optional
            Disc radius; default :attr:`robot_radius`.
        n_samples : int, default=4

        Returns
        -------
        bool ndarray of shape (...)
        """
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
