"""The 36-parameter open-loop periodic controller of the hexapod (DESIGN.md §3).

Per leg two (amplitude, phase, duty) triples in [0, 1]: the first drives the hip yaw, the second
both pitch joints. Parameter layout: ``params[6*leg : 6*leg+3]`` hip, ``params[6*leg+3 : 6*leg+6]``
pitch. The result is an (18, 100) table of joint targets (radians), row ``3*leg + j`` with j = 0
hip, 1 first pitch, 2 second pitch; column ``floor(100 t) mod 100`` is the target at time t.
"""

from __future__ import annotations

import numpy as np

N_PARAMS = 36
N_SAMPLES = 100
HIP_SCALE = np.pi / 8
PITCH_SCALE = np.pi / 4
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


def signals(amplitude: np.ndarray, phase: np.ndarray, duty: np.ndarray) -> np.ndarray:
    """Periodic square waves, smoothed and phase-shifted: arrays (n,) -> (n, 100)."""
    amplitude, phase, duty = (
        np.atleast_1d(np.asarray(a, dtype=float)) for a in (amplitude, phase, duty)
    )
    j = np.arange(N_SAMPLES)
    square = (
        np.where(j[None, :] < np.floor(duty[:, None] * N_SAMPLES), 1.0, -1.0) * amplitude[:, None]
    )
    smooth = square @ _SMOOTH.T
    shift = np.floor(phase * N_SAMPLES).astype(int)
    idx = (j[None, :] + shift[:, None]) % N_SAMPLES
    return np.take_along_axis(smooth, idx, axis=1)


def joint_table(params: np.ndarray) -> np.ndarray:
    """(36,) parameters in [0, 1] -> (18, 100) joint targets in radians."""
    p = np.asarray(params, dtype=float)
    if p.shape != (N_PARAMS,):
        raise ValueError(f"controller parameters must have shape (36,), got {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < 0.0 or p.max() > 1.0:
        raise ValueError("controller parameters must be finite and in [0, 1]")
    triples = p.reshape(6, 2, 3)  # leg, (hip, pitch), (amplitude, phase, duty)
    waves = signals(triples[..., 0].ravel(), triples[..., 1].ravel(), triples[..., 2].ravel())
    waves = waves.reshape(6, 2, N_SAMPLES)
    table = np.empty((6, 3, N_SAMPLES))
    table[:, 0] = waves[:, 0] * HIP_SCALE
    table[:, 1] = waves[:, 1] * PITCH_SCALE
    table[:, 2] = waves[:, 1] * PITCH_SCALE
    return table.reshape(18, N_SAMPLES)


def sample_index(t: float | np.ndarray) -> np.ndarray:
    """Column of the table that applies at time ``t`` seconds."""
    return (np.floor(np.asarray(t) * N_SAMPLES).astype(int)) % N_SAMPLES
