"""Shared by the benchmark scripts: strict-JSON results, written atomically (temp + rename)."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np


def write_json_atomic(path: Path | str, obj: dict, **dump_kwargs) -> None:
    """``obj`` as indented JSON in ``path`` (its directory created), through the project's one
    atomic write (:func:`clusterte._io.atomic_write_bytes`)."""
    from clusterte._io import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(obj, indent=1, **dump_kwargs) + "\n").encode())


def jsonable(x):
    """Strict JSON (:func:`clusterte._io.jsonable`): NaN / inf -> null, numpy scalars and arrays
    -> Python, paths -> str."""
    from clusterte._io import jsonable as to_json

    return to_json(x)


def machine_info() -> dict:
    """CPU count and load, platform, Python, numpy and pybullet versions (every benchmark's JSON)."""
    import pybullet as pb

    try:
        from importlib.metadata import version

        pb_version = version("pybullet")
    except Exception:  # noqa: BLE001
        pb_version = None
    info = {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pybullet": pb_version,
        "pybullet_api_version": pb.getAPIVersion(),
    }
    if hasattr(os, "sched_getaffinity"):
        info["cpus_available"] = len(os.sched_getaffinity(0))
    if hasattr(os, "getloadavg"):
        info["loadavg_start"] = list(os.getloadavg())
    return info
