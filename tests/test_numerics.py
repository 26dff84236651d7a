"""The portable numeric mode (issue #29): pinned dispatch and BLAS in every process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from clusterte import numerics

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
X86 = numerics.platform.machine() in ("x86_64", "AMD64")


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in numerics.PORTABLE_ENVIRONMENT}
    base.pop(numerics.MODE_VARIABLE, None)
    return subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        env={**base, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )


STATE = (
    "import json, flows\n"
    "from clusterte import numerics\n"
    "m = numerics.machine()\n"
    "print(json.dumps({'active': m['numpy_dispatch_active'], 'blas': m['blas'],"
    " 'mode': m['numerics'], 'key': numerics.key()}))"
)


@pytest.mark.skipif(not X86, reason="the pinned kernels are x86-64's")
def test_portable_mode_pins_dispatch_and_blas_before_numpy_loads():
    proc = _python(STATE, OPENBLAS_NUM_THREADS="2", OPENBLAS_CORETYPE="Sandybridge")
    assert proc.returncode == 0, proc.stderr
    state = json.loads(proc.stdout.strip().splitlines()[-1])
    assert state["mode"] == "portable" and state["key"] == "portable:x86_64"
    assert not {"X86_V4", "AVX512_ICL", "AVX512_SPR"} & set(state["active"])
    # the user's conflicting BLAS settings are overridden: the mode is what the key says
    assert {(b["architecture"], b["num_threads"]) for b in state["blas"]} == {("Haswell", 1)}


def test_native_mode_leaves_the_machine_alone_and_keys_apart():
    proc = _python(STATE, CLUSTERTE_NUMERICS="native", OPENBLAS_NUM_THREADS="2")
    assert proc.returncode == 0, proc.stderr
    state = json.loads(proc.stdout.strip().splitlines()[-1])
    assert state["mode"] == "native" and state["key"].startswith("native:")
    assert {b["num_threads"] for b in state["blas"]} == {2}


@pytest.mark.skipif(not X86, reason="the pinned kernels are x86-64's")
def test_numpy_imported_first_is_refused_with_what_to_do():
    proc = _python("import numpy, flows", OPENBLAS_NUM_THREADS="2")
    assert proc.returncode != 0
    assert "CLUSTERTE_NUMERICS=native" in proc.stderr and "imported before" in proc.stderr


def test_an_unknown_mode_is_an_error_naming_the_modes():
    proc = _python("import flows", CLUSTERTE_NUMERICS="fast")
    assert proc.returncode != 0 and "portable, native" in proc.stderr


def test_simd_level_reads_the_cpu_flags():
    if not X86:
        pytest.skip("x86-64 levels")
    v3 = {"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe", "sse4_2"}
    assert numerics.simd_level(v3) == "x86-64-v3"
    v4 = v3 | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}
    assert numerics.simd_level(v4) == "x86-64-v4"
    assert numerics.simd_level({"sse4_2"}) == "x86-64-v2"


def test_spawned_workers_run_the_sessions_numerics():
    """The rollout pool's workers (spawned) inherit the mode this session applied."""
    from clusterte.sim.evaluator import process_pool

    def openblas(m):  # other pools (libgomp via scikit-learn) depend on what was imported
        return {
            (b["version"], b["architecture"], b["num_threads"])
            for b in m["blas"]
            if b["internal_api"] == "openblas"
        }

    ours = numerics.machine()
    theirs = process_pool(2).submit(numerics.machine).result(timeout=120)
    for key in ("numerics", "numpy_dispatch_active"):
        assert theirs[key] == ours[key], key
    assert openblas(theirs) == openblas(ours) and openblas(ours)
    assert ours["numerics"] == numerics.requested_mode()


def _without_provenance(summary: dict) -> str:
    """The summary's values as canonical JSON (NaN compares equal to NaN)."""
    kept = {k: v for k, v in summary.items() if k != "provenance"}
    return json.dumps(kept, sort_keys=True, default=float)


@pytest.mark.slow
@pytest.mark.skipif(not X86, reason="the pinned kernels are x86-64's")
@pytest.mark.extended
def test_an_avx2_machines_default_dispatch_gives_the_portable_summary(first_run, repo, tmp_root):
    """Cross-mode check on smoke: this session's run (portable mode, whatever this CPU is)
    against a run in native mode whose dispatch and BLAS are pinned by hand to what an AVX2
    machine without AVX-512 picks by default. The summaries must be identical, bit for bit."""
    from conftest import smoke_copy

    root = tmp_root / "smoke-avx2-native"
    cfg = smoke_copy(repo, root, "smoke")
    env = {k: v for k, v in os.environ.items() if k not in numerics.PORTABLE_ENVIRONMENT}
    env.update(numerics.PORTABLE_ENVIRONMENT)
    env.update(
        CLUSTERTE_NUMERICS="native",
        PREFECT_HOME=str(root / "prefect"),
        MLFLOW_TRACKING_URI=f"sqlite:///{root / 'mlflow.db'}",
    )
    env.pop("PREFECT_API_URL", None)
    proc = subprocess.run(
        [sys.executable, "-m", "flows.cli", "run", cfg],
        cwd=repo,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = [ln for ln in proc.stdout.splitlines() if ln.startswith("results: ")][-1]
    summary_path = Path(results.removeprefix("results: ")).parent / "summary.json"
    theirs = json.loads(summary_path.read_text())
    ours = first_run[0].evaluation.summary
    assert theirs["provenance"]["machine"]["numerics"] == "native"
    assert _without_provenance(theirs) == _without_provenance(ours)
