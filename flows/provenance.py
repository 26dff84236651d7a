"""Where a result comes from: the commit and config that produced it, and whether it moved."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

from clusterte.config import ExperimentConfig

REPO = Path(__file__).resolve().parents[1]
COMMITTED = REPO / "docs" / "results"
IGNORED = ("provenance",)


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=repo, capture_output=True, text=True, check=True
    ).stdout.strip()


def git_commit(repo: Path = REPO) -> str:
    """``HEAD``'s short hash, ``+dirty`` if tracked files differ from it; ``unknown`` off git."""
    try:
        head = _git(repo, "rev-parse", "--short=12", "HEAD")
        dirty = _git(repo, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def provenance(cfg: ExperimentConfig, models: dict | None = None) -> dict:
    """Commit and config of a result; ``models``: per cluster model used (by name), what it was
    fitted on (``model_dir``, ``n_experiences``, ``experiences_hash``)."""
    out = {
        "commit": git_commit(),
        "config": cfg.name,
        "config_hash": cfg.section_hash(*ExperimentConfig.model_fields.keys() - {"source"}),
    }
    if models:
        out["models"] = models
    return out


def provenance_markdown(prov: dict) -> str:
    """The provenance as a Markdown section (the end of ``results.md``)."""
    lines = [
        "## Provenance",
        "",
        f"Commit `{prov.get('commit')}`, config `{prov.get('config')}` "
        f"(hash `{prov.get('config_hash')}`).",
    ]
    models = prov.get("models") or {}
    if models:
        lines += [
            "",
            "| model | fitted on (experiences) | experiences' content hash | directory |",
            "|---|---:|---|---|",
        ]
        for name, m in models.items():
            lines.append(
                f"| {name} | {m.get('n_experiences', '?')} | `{m.get('experiences_hash') or '?'}` "
                f"| `{m.get('model_dir')}` |"
            )
    return "\n".join(lines) + "\n"


def _flat(obj, prefix: str = "") -> dict:
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if prefix == "" and k in IGNORED:
                continue
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    if isinstance(obj, list):
        out = {}
        for i, v in enumerate(obj):
            out.update(_flat(v, f"{prefix}{i}."))
        return out
    return {prefix.rstrip("."): obj}


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def compare_with_committed(summary: dict, name: str, committed_dir: Path = COMMITTED) -> str:
    """One line: does ``summary`` equal the committed ``docs/results/<name>-summary.json``?"""
    path = committed_dir / f"{name}-summary.json"
    if not path.is_file():
        return f"no committed summary at {path} to compare with"
    committed = json.loads(path.read_text())
    ours = json.loads(json.dumps(summary, default=float))
    a, b = _flat(ours), _flat(committed)
    diffs = [k for k in sorted(a.keys() | b.keys()) if not _same(a.get(k), b.get(k))]
    origin = committed.get("provenance", {}).get("commit", "an unrecorded commit")
    rel = path.relative_to(REPO) if path.is_relative_to(REPO) else path
    if not diffs:
        return f"summary matches the committed {rel} (from {origin})"
    shown = ", ".join(f"{k}: {b.get(k)} -> {a.get(k)}" for k in diffs[:3])
    return (
        f"summary DIFFERS from the committed {rel} (from {origin}) in {len(diffs)} values, "
        f"e.g. {shown}; regenerate docs/results if this commit changed the results"
    )
