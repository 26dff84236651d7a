"""Our pexod with the anchor's options walks like the anchor's (APROL's pybullet pexod).

The fixture (tests/data/anchor/, README there) holds elites of the anchor's shipped MAP-Elites
archives with the final body position the anchor recorded for each. The check uses the five
farthest-walking intact elites (anchor displacement 1.17-1.36 m: where the legacy robot falls
shortest) at our default physics with ``SimSettings.anchor()``, measured as the anchor measures
(final body xy in the world frame, from a start at the origin).

Tolerances, from benchmarks/anchor.py on the fixture's 40 intact elites (docs/anchor.md): with the
anchor's options the xy error has rms 0.097 m (median 0.035, 90th percentile 0.145, max 0.32;
rms of disjoint groups of 5: 0.02-0.20), on these five 0.08 m, and |ours| / |anchor's| is 0.92-1.00;
the legacy robot's rms on them is 0.67 m, its reach ratio 0.27-0.59. So: rms <= 0.2 m, every
reach ratio in [0.8, 1.2], no flip. The legacy robot must fail the same check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.world import HexapodWorld, SimSettings

FIXTURE = Path(__file__).parent / "data/anchor/block_None_friction_1.dat"
N_ELITES = 5
RMS_TOLERANCE = 0.2  # m
REACH_RATIO = (0.8, 1.2)


def farthest_elites(n: int = N_ELITES) -> tuple[np.ndarray, np.ndarray]:
    """(params (n, 36), the anchor's final xy (n, 2)) of the n farthest-walking elites."""
    data = np.loadtxt(FIXTURE, comments="#")
    xy = (2 * data[:, 1:3] - 1) * 1.5
    order = np.argsort(-np.linalg.norm(xy, axis=1), kind="stable")[:n]
    return data[order, 3:39], xy[order]


def agreement(settings: SimSettings) -> dict:
    params, ref = farthest_elites()
    with HexapodWorld(ConditionSpec(friction=1.0), settings) as world:
        rolls = [world.rollout_from_reset(p) for p in params]
    ours = np.array([r.end_pose[:2] for r in rolls])
    err = np.linalg.norm(ours - ref, axis=1)
    return {
        "rms": float(np.sqrt(np.mean(err**2))),
        "reach_ratio": np.linalg.norm(ours, axis=1) / np.linalg.norm(ref, axis=1),
        "flipped": [r.flipped for r in rolls],
    }


def passes(a: dict) -> bool:
    lo, hi = REACH_RATIO
    return (
        a["rms"] <= RMS_TOLERANCE
        and bool(np.all((a["reach_ratio"] >= lo) & (a["reach_ratio"] <= hi)))
        and not any(a["flipped"])
    )


def test_fixture_elites_walk_far():
    _, xy = farthest_elites()
    assert np.linalg.norm(xy, axis=1).min() > 1.0


def test_anchor_options_reproduce_the_anchors_elites():
    a = agreement(SimSettings.anchor())
    assert passes(a), a


@pytest.mark.parametrize(
    "settings", [SimSettings.legacy(), SimSettings.anchor("servo", "friction")]
)
def test_the_check_fails_without_the_anchor_model(settings):
    """The legacy robot (and a partial anchor model) must fail: the check can fail."""
    a = agreement(settings)
    assert not passes(a), a
