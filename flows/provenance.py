"""Where a result comes from: the commit and config that produced it, and whether it moved."""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import dataclass
from pathlib import Path

from clusterte import numerics
from clusterte.comparisons import Comparison
from clusterte.config import ExperimentConfig
from clusterte.methods import CONTROL, REFERENCE
from tasks.artifacts import EvaluationFiles

REPO = Path(__file__).resolve().parents[1]
COMMITTED = REPO / "docs" / "results"
#: What ``clusterte run --publish`` copies to :data:`COMMITTED` (source, destination pattern).
RUN_FILES = tuple(
    (f.name, f"{{name}}-{f.name}")
    for f in (EvaluationFiles(Path()).summary, EvaluationFiles(Path()).results)
)
#: Keys a reproduction check skips at any depth: where and by which commit a result was made
#: (a robustness summary carries them per draw), not what it says.
IGNORED = ("provenance", "results_dir")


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
    """Commit, config and machine of a result; ``models``: per cluster model used (by name),
    what it was fitted on (``model_dir``, ``n_experiences``, ``experiences_hash``)."""
    out = {
        "commit": git_commit(),
        "config": cfg.name,
        "config_hash": cfg.section_hash(*ExperimentConfig.model_fields.keys() - {"source"}),
        "machine": numerics.machine(),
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
    m = prov.get("machine")
    if m:
        blas = ", ".join(
            f"{b.get('internal_api')} {b.get('version')} {b.get('architecture')} x{b.get('num_threads')}"
            for b in m.get("blas", [])
        )
        lines += ["", f"Machine: {machine_line(m)}; BLAS {blas}; Python {m.get('python')}."]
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
            if k in IGNORED:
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


def summary_differences(ours: dict, committed: dict) -> dict[str, tuple]:
    """``{flattened key: (committed value, our value)}`` for every value that differs between
    two summaries as JSON reads them (keys like ``draws.3.calibration``, sorted; a side
    without the key has ``None``); :data:`IGNORED` keys are skipped and NaN equals NaN."""
    a, b = _flat(ours), _flat(committed)
    return {
        k: (b.get(k), a.get(k))
        for k in sorted(a.keys() | b.keys())
        if not _same(a.get(k), b.get(k))
    }


def machine_line(m: dict | None) -> str:
    """One line of a provenance's machine: CPU, SIMD level, numeric mode, key versions."""
    if not m:
        return "an unrecorded machine"
    pk = m.get("packages", {})
    return (
        f"{m.get('cpu')} ({m.get('simd_level')}, {m.get('cores')} cores), numerics "
        f"{m.get('numerics')} (numpy dispatch {'+'.join(m.get('numpy_dispatch_active', []))}), "
        f"numpy {pk.get('numpy')}, scipy {pk.get('scipy')}, pybullet {pk.get('pybullet')}, "
        f"lock {m.get('lock')}"
    )


def headline_comparisons(summary: dict) -> dict[str, dict]:
    """The comparisons a README quotes: every primary comparison and the positive control
    (oracle - rte), per test set, keyed ``test_set/name``; of a robustness summary, every
    pooled comparison, keyed ``pooled/name``."""
    out = {
        f"pooled/{name}": {"mean_difference": e["estimate"], "ci": e.get("ci")}
        for name, e in summary.get("pooled", {}).items()
        if "estimate" in e
    }
    for test_set, family in summary.get("primary", {}).items():
        for name, t in family.items():
            out[f"{test_set}/{name}"] = t
    control = Comparison(CONTROL, REFERENCE).key
    for test_set, family in summary.get("controls", {}).items():
        t = (family.get(control) or {}).get("actions_per_target")
        if t:
            out[f"{test_set}/{control}"] = t
    return {k: t for k, t in out.items() if t and t.get("mean_difference") is not None}


def _sign(x: float) -> int:
    return 0 if x == 0 else (1 if x > 0 else -1)


def _holds(committed: dict, ours: dict | None) -> bool:
    """Same sign and inside the committed confidence interval."""
    if not ours or ours.get("mean_difference") is None:
        return False
    a, b = float(committed["mean_difference"]), float(ours["mean_difference"])
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    lo, hi = committed.get("ci") or (a, a)
    return _sign(a) == _sign(b) and float(lo) <= b <= float(hi)


@dataclass(frozen=True)
class Reproduction:
    """How a summary compares with the committed one: ``identical``, ``within`` (differs, but
    every headline comparison agrees in sign and lies within the committed interval),
    ``beyond`` (some do not) or ``missing`` (nothing committed)."""

    verdict: str
    line: str
    differing: tuple[str, ...] = ()
    headline_off: tuple[str, ...] = ()


def compare_with_committed(
    summary: dict, name: str, committed_dir: Path = COMMITTED
) -> Reproduction:
    """Does ``summary`` equal the committed ``docs/results/<name>-summary.json``, and if not,
    do its headline comparisons still say what the committed ones say?"""
    path = committed_dir / f"{name}-summary.json"
    if not path.is_file():
        return Reproduction("missing", f"no committed summary at {path} to compare with")
    committed = json.loads(path.read_text())
    ours = json.loads(json.dumps(summary, default=float))
    diffs = summary_differences(ours, committed)
    prov = committed.get("provenance", {})
    origin = prov.get("commit", "an unrecorded commit")
    rel = path.relative_to(REPO) if path.is_relative_to(REPO) else path
    if not diffs:
        return Reproduction(
            "identical", f"summary identical to the committed {rel} (from {origin})"
        )
    theirs_m = prov.get("machine")
    ours_m = summary.get("provenance", {}).get("machine")
    where = f"committed on {machine_line(theirs_m)}; this run on {machine_line(ours_m)}"
    heads = headline_comparisons(committed)
    ours_heads = headline_comparisons(ours)
    off = tuple(k for k, t in heads.items() if not _holds(t, ours_heads.get(k)))
    shown = ", ".join(f"{k}: {old} -> {new}" for k, (old, new) in list(diffs.items())[:3])
    if not off:
        return Reproduction(
            "within",
            f"summary differs from the committed {rel} (from {origin}) in {len(diffs)} values "
            f"(e.g. {shown}), but all {len(heads)} headline comparisons agree in sign and lie "
            f"within the committed 95 % intervals ({where})",
            tuple(diffs),
        )
    detail = "; ".join(
        f"{k}: {heads[k]['mean_difference']:+.3f} {list(heads[k].get('ci') or [])} -> "
        f"{(ours_heads.get(k) or {}).get('mean_difference')}"
        for k in off[:4]
    )
    return Reproduction(
        "beyond",
        f"summary DIFFERS from the committed {rel} (from {origin}) in {len(diffs)} values and "
        f"{len(off)} of {len(heads)} headline comparisons leave the committed sign or interval "
        f"({detail}); {where}. Regenerate docs/results if this commit changed the results",
        tuple(diffs),
        off,
    )


def publish(out_dir: Path, name: str, files=RUN_FILES, committed: Path = COMMITTED) -> list[Path]:
    """Copy ``files`` ((source in ``out_dir``, destination with ``{name}``), ...) to
    ``committed`` (atomically: what the README quotes, committed with the code that made it).

    Returns
    -------
    list of Path
        The files written.
    """
    from clusterte._io import atomic_write_bytes

    return [
        atomic_write_bytes(committed / dst.format(name=name), (Path(out_dir) / src).read_bytes())
        for src, dst in files
    ]
