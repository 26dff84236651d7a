"""The 36-parameter open-loop periodic controller of the hexapod (DESIGN.md §3).

Per leg two (amplitude, phase, duty) triples in [0, 1]: the first drives the hip yaw, the second
both pitch joints. Parameter layout: ``params[6*leg : 6*leg+3]`` hip, ``params[6*leg+3 : 6*leg+6]``
pitch. The result is an (18, 100) table of joint targets (radians), row ``3*leg + j`` with j = 0
hip, 1 first pitch, 2 second pitch; column ``floor(100 t) mod 100`` is the target at time t.

Two smoothings of the square wave (``smoothing``):

- ``"legacy"``: 10 Gaussian taps, sigma 3 samples, over offsets -5..+4 (so shifted half a sample
  towards earlier samples); "up" while ``j < floor(100 duty)``.
- ``"centred21"``: the anchor's (APROL's pybullet pexod controller, docs/anchor.md): 21 centred
  taps (offsets -10..+10), sigma 10/3 samples; "up" while ``j < 100 duty``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

N_PARAMS = 36
N_SAMPLES = 100
HIP_SCALE = np.pi / 8
PITCH_SCALE = np.pi / 4
SMOOTHINGS = ("legacy", "centred21")
Smoothing = Literal["legacy", "centred21"]
_KERNEL_WINDOW = 10
_KERNEL_SIGMA = 3.0


def _smoothing_kernel() -> np.ndarray:
    offsets = np.arange(_KERNEL_WINDOW) - (_KERNEL_WINDOW - 1) / 2
    k = np.exp(-0.5 * (offsets / _KERNEL_SIGMA) ** 2)
    return k / k.sum()


_KERNEL = _smoothing_kernel()
# Circular convolution as a matrix product: row j of _SMOOTH averages samples around j.
_SMOOTH = np.zeros((N_SAMPLES, N_SAMPLES))
for _j in range(N_SAMPLES):
    for _w, _k in enumerate(_KERNEL):
        _SMOOTH[_j, (_j + _w - _KERNEL_WINDOW // 2) % N_SAMPLES] += _k


def _centred_smoothing(half_width: int, sigma: float) -> np.ndarray:
    """Circular convolution matrix with a normalised Gaussian over offsets -half..+half."""
    offsets = np.arange(-half_width, half_width + 1)
    k = np.exp(-0.5 * (offsets / sigma) ** 2)
    k /= k.sum()
    m = np.zeros((N_SAMPLES, N_SAMPLES))
    for j in range(N_SAMPLES):
        for d, w in zip(offsets, k, strict=True):
            m[j, (j + d) % N_SAMPLES] += w
    return m


_SMOOTH_CENTRED21 = _centred_smoothing(10, 10 / 3)


def signals(
    amplitude: np.ndarray, phase: np.ndarray, duty: np.ndarray, smoothing: Smoothing = "legacy"
) -> np.ndarray:
    """Periodic square waves, smoothed and phase-shifted: arrays (n,) -> (n, 100)."""
    amplitude, phase, duty = (
        np.atleast_1d(np.asarray(a, dtype=float)) for a in (amplitude, phase, duty)
    )
    j = np.arange(N_SAMPLES)
    if smoothing == "legacy":
        up = j[None, :] < np.floor(duty[:, None] * N_SAMPLES)
        matrix = _SMOOTH
    elif smoothing == "centred21":
        up = j[None, :] < duty[:, None] * N_SAMPLES
        matrix = _SMOOTH_CENTRED21
    else:
        raise ValueError(f"smoothing must be one of {SMOOTHINGS}, got {smoothing!r}")
    square = np.where(up, 1.0, -1.0) * amplitude[:, None]
    smooth = square @ matrix.T
    shift = np.floor(phase * N_SAMPLES).astype(int)
    idx = (j[None, :] + shift[:, None]) % N_SAMPLES
    return np.take_along_axis(smooth, idx, axis=1)


def joint_table(params: np.ndarray, smoothing: Smoothing = "legacy") -> np.ndarray:
    """(36,) parameters in [0, 1] -> (18, 100) joint targets in radians."""
    p = np.asarray(params, dtype=float)
    if p.shape != (N_PARAMS,):
        raise ValueError(f"controller parameters must have shape (36,), got {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < 0.0 or p.max() > 1.0:
        raise ValueError("controller parameters must be finite and in [0, 1]")
    triples = p.reshape(6, 2, 3)  # leg, (hip, pitch), (amplitude, phase, duty)
    waves = signals(
        triples[..., 0].ravel(), triples[..., 1].ravel(), triples[..., 2].ravel(), smoothing
    )
    waves = waves.reshape(6, 2, N_SAMPLES)
    table = np.empty((6, 3, N_SAMPLES))
    table[:, 0] = waves[:, 0] * HIP_SCALE
    table[:, 1] = waves[:, 1] * PITCH_SCALE
    table[:, 2] = waves[:, 1] * PITCH_SCALE
    return table.reshape(18, N_SAMPLES)


def sample_index(t: float | np.ndarray) -> np.ndarray:
    """Column of the table that applies at time ``t`` seconds."""
    return (np.floor(np.asarray(t) * N_SAMPLES).astype(int)) % N_SAMPLES
