"""Artifact I/O for tasks: every file is written to a temporary name and renamed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from clusterte._io import atomic_write


def _atomic(path: Path | str, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, write)


def write_parquet(df: pd.DataFrame, path: Path | str) -> Path:
    return _atomic(path, lambda fh: df.to_parquet(fh, index=False))


def write_json(obj: object, path: Path | str) -> Path:
    text = json.dumps(obj, indent=2, sort_keys=True, default=float)
    return _atomic(path, lambda fh: fh.write(text.encode()))


def write_npz(path: Path | str, **arrays: np.ndarray) -> Path:
    return _atomic(path, lambda fh: np.savez(fh, **arrays))


def save_figure(fig, path: Path | str) -> Path:
    import matplotlib.pyplot as plt

    out = _atomic(path, lambda fh: fig.savefig(fh, format="png", dpi=110, bbox_inches="tight"))
    plt.close(fig)
    return out


def write_text(text: str, path: Path | str) -> Path:
    return _atomic(path, lambda fh: fh.write(text.encode()))
