"""Angle wrapping: the library's one definition of "wrap to [-pi, pi)"."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["TWO_PI", "wrap_angle", "wrap_angle_scalar"]

TWO_PI = 2.0 * math.pi


def wrap_angle(a: float | np.ndarray) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``.

    Parameters
    ----------
    a : float or array-like of shape (...)
        Angles in radians.

    Returns
    -------
    ndarray of shape (...)
        ``(a + pi) mod 2 pi - pi`` as float (a 0-d array for a scalar input).
    """
    return (np.asarray(a, dtype=float) + math.pi) % TWO_PI - math.pi


def wrap_angle_scalar(a: float) -> float:
    """Same formula as :func:`wrap_angle` on one Python float, without numpy's per-call
    overhead (the planner's inner loop). Gives bit-identical results."""
    return (a + math.pi) % TWO_PI - math.pi
