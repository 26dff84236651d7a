"""Portable numerics: the same bits on every x86-64-v3 machine, with or without AVX-512.

numpy picks SIMD kernels per CPU at import time (``exp``, ``sin``, reductions: an AVX-512
machine runs other code than an AVX2 one) and OpenBLAS picks its kernels and threads per CPU.
The GP, the MCTS planner and the physics turn a last-bit difference into another decision, so
without pinning a result depends on the machine it was made on (issue #29: the fleet stage, the
first that fits a GP, is where an AVX2 machine and an AVX-512 one part).

The *portable* mode (the default) caps numpy's runtime dispatch at ``X86_V3`` (AVX2 + FMA3),
fixes OpenBLAS's kernel to ``Haswell`` and every BLAS / OpenMP pool to one thread. Both must be
in the environment before numpy is imported, and spawned workers inherit it, so
:func:`apply` runs first in the command line, in ``flows/__init__`` and in the test session.
The *native* mode leaves everything to the machine (faster on AVX-512, not comparable).

This module imports nothing heavy at import time: it has to run before numpy does.
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata

MODE_VARIABLE = "CLUSTERTE_NUMERICS"
MODES = ("portable", "native")
# numpy >= 2.4 names its x86 dispatch targets by microarchitecture level; everything above
# X86_V3 is disabled (AVX512_SPR appears only on numpy builds and CPUs that have it).
_NUMPY_ABOVE_V3 = "X86_V4 AVX512_ICL AVX512_SPR"
PORTABLE_ENVIRONMENT = {
    "NPY_DISABLE_CPU_FEATURES": _NUMPY_ABOVE_V3,
    "OPENBLAS_CORETYPE": "Haswell",
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
# What the portable mode needs of the CPU (x86-64-v3); a CPU without it cannot run the pinned
# kernels, so the mode refuses it instead of running something else under the same name.
_V3_FLAGS = ("avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe")
_V4_FLAGS = ("avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl")
PACKAGES = (
    "numpy",
    "scipy",
    "pybullet",
    "pandas",
    "pyarrow",
    "ribs",
    "scikit-learn",
    "prefect",
    "mlflow",
    "dask",
    "distributed",
)


class NumericsError(RuntimeError):
    """The requested numeric mode cannot be had in this process or on this machine."""


def requested_mode() -> str:
    """``CLUSTERTE_NUMERICS`` (``portable`` unless set); an unknown value is an error."""
    mode = os.environ.get(MODE_VARIABLE, "portable").strip().lower() or "portable"
    if mode not in MODES:
        raise NumericsError(
            f"{MODE_VARIABLE}={mode!r} is not a numeric mode; use one of {', '.join(MODES)}"
        )
    return mode


def cpu_flags() -> set[str]:
    """The CPU's feature flags from ``/proc/cpuinfo`` (empty off Linux)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def simd_level(flags: set[str] | None = None) -> str:
    """The machine's x86-64 microarchitecture level (``x86-64-v2`` / ``-v3`` / ``-v4``)."""
    flags = cpu_flags() if flags is None else flags
    if platform.machine() not in ("x86_64", "AMD64"):
        return platform.machine()
    if all(f in flags for f in _V3_FLAGS):
        return "x86-64-v4" if all(f in flags for f in _V4_FLAGS) else "x86-64-v3"
    return "x86-64-v2" if "sse4_2" in flags else "x86-64"


def apply(mode: str | None = None) -> str:
    """Put ``mode``'s environment in place for this process and every process it spawns.

    Returns the mode. Portable mode overrides a conflicting user setting (it is what the
    mode means); with numpy already imported under other settings it raises, since numpy
    reads them once (set ``CLUSTERTE_NUMERICS=native`` to run unpinned).
    """
    mode = mode or requested_mode()
    if mode not in MODES:
        raise NumericsError(f"unknown numeric mode {mode!r}; use one of {', '.join(MODES)}")
    os.environ[MODE_VARIABLE] = mode
    if mode == "native":
        return mode
    if platform.machine() in ("x86_64", "AMD64"):
        level = simd_level()
        if level not in ("x86-64-v3", "x86-64-v4"):
            raise NumericsError(
                f"portable numerics need an x86-64-v3 CPU (AVX2 + FMA); this one is {level} "
                f"({cpu_model()}). Set {MODE_VARIABLE}=native to run unpinned (results will "
                "not be comparable with the committed ones)."
            )
        env = PORTABLE_ENVIRONMENT
    else:  # another architecture: one thread, but its kernels are its own
        env = {k: v for k, v in PORTABLE_ENVIRONMENT.items() if k.endswith("_NUM_THREADS")}
    stale = [k for k, v in env.items() if os.environ.get(k) != v]
    os.environ.update(env)
    if stale and "numpy" in sys.modules:
        check()
    return mode


def _numpy_dispatch() -> tuple[list[str], list[str]]:
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    active = [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]
    return list(__cpu_dispatch__), active


def _blas() -> list[dict]:
    import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS so it is listed too)
    from threadpoolctl import threadpool_info

    keys = ("internal_api", "version", "architecture", "num_threads", "threading_layer", "prefix")
    pools = [{k: info.get(k) for k in keys} for info in threadpool_info()]
    return sorted(pools, key=lambda b: (str(b["internal_api"]), str(b["version"])))


def check() -> None:
    """Raise if this process does not run the numerics its mode promises (numpy imported
    before :func:`apply`, or a BLAS pool on another kernel or thread count)."""
    mode = requested_mode()
    if mode == "native" or platform.machine() not in ("x86_64", "AMD64"):
        return
    _, active = _numpy_dispatch()
    above = [t for t in active if t in _NUMPY_ABOVE_V3.split()]
    wrong_blas = [
        b
        for b in _blas()
        if b["internal_api"] == "openblas"
        and (b["architecture"] not in (None, "Haswell") or b["num_threads"] != 1)
    ]
    if above or wrong_blas:
        raise NumericsError(
            "portable numerics were asked for but this process runs "
            + (f"numpy dispatch {above} " if above else "")
            + (f"BLAS {wrong_blas} " if wrong_blas else "")
            + "(numpy was imported before clusterte.numerics.apply()); start through the "
            f"`clusterte` command, or set {MODE_VARIABLE}=native"
        )


def key() -> str:
    """What a stage's cached output depends on besides code and inputs: the numeric mode, and
    in native mode the dispatch and BLAS kernels this machine picked."""
    mode = requested_mode()
    if mode == "portable":
        return f"portable:{platform.machine()}"
    _, active = _numpy_dispatch()
    blas = ",".join(f"{b['architecture']}x{b['num_threads']}" for b in _blas())
    return f"native:{platform.machine()}:{'+'.join(active)}:{blas}"


def lock_hash() -> str | None:
    """sha256 (12 hex) of ``requirements.lock`` beside the package, if there is one."""
    import hashlib
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "requirements.lock"
    if not path.is_file():
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def machine() -> dict:
    """Where a number was made: CPU and SIMD level, numpy's active dispatch, BLAS library,
    kernel and threads, Python, the numeric mode and the installed package versions."""
    dispatch, active = _numpy_dispatch()
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "numerics": requested_mode(),
        "cpu": cpu_model(),
        "arch": platform.machine(),
        "simd_level": simd_level(),
        "cores": os.cpu_count(),
        "numpy_dispatch": dispatch,
        "numpy_dispatch_active": active,
        "blas": _blas(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": versions,
        "lock": lock_hash(),
    }
