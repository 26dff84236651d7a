"""Shared task plumbing: cache policy, content keys, atomic artifact writes."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd


def _library_hash() -> str:
    """Hash of the clusterte library's source: Prefect's TASK_SOURCE only sees a task's own
    body, so a change in the library (a planner fix, say) must change the keys too."""
    root = Path(__file__).resolve().parents[1] / "clusterte"
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


# Bump the date part by hand for changes outside clusterte/ that alter a stage's outputs.
CODE_VERSION = f"2026-12-13.1+{_library_hash()}"


def content_key(*parts: object) -> str:
    """A short stable hash of JSON-able parts (plus the code version)."""
    blob = json.dumps([CODE_VERSION, *parts], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def file_hash(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _atomic(path: Path, write: Callable[[str], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_parquet(df: pd.DataFrame, path: Path | str) -> Path:
    return _atomic(Path(path), lambda tmp: df.to_parquet(tmp, index=False))


def write_json(obj: object, path: Path | str) -> Path:
    def w(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True, default=float)

    return _atomic(Path(path), w)


def write_npz(path: Path | str, **arrays: np.ndarray) -> Path:
    def w(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    return _atomic(Path(path), w)


def save_figure(fig, path: Path | str) -> Path:
    import matplotlib.pyplot as plt

    out = _atomic(
        Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    )
    plt.close(fig)
    return out


def read_json(path: Path | str) -> dict:
    return json.loads(Path(path).read_text())
