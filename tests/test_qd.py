"""MAP-Elites on a cheap analytic function, resume after a kill, the repertoire schema."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.config import RepertoireConfig
from clusterte.qd.map_elites import PARAM_COLUMNS, arc_fitness
from clusterte.qd.run import evolve, random_search

REP = RepertoireConfig(
    niches=40,
    initial_random=40,
    batch_size=32,
    batches=25,
    descriptor_bounds=((-1, 1), (-1, 1)),
    checkpoint_every=5,
    cvt_samples=4000,
)


def analytic(params: np.ndarray):
    """(dx, dy) from two parameters; the heading error is a bowl in six others, so quality
    (not reach) is what selection must find: random search covers, MAP-Elites improves."""
    p = np.asarray(params)
    dx, dy = 2 * (p[:, 0] - 0.5), 2 * (p[:, 1] - 0.5)
    dyaw = 2 * np.arctan2(dy, dx) + 2 * ((p[:, 2:8] - 0.3) ** 2).sum(1)
    return np.stack([dx, dy, dyaw], 1), np.zeros((len(p), 3), bool)


def test_arc_fitness():
    assert arc_fitness(np.array([[1.0, 0.0, 0.0]]))[0] == pytest.approx(0.0)
    assert arc_fitness(np.array([[1.0, 1.0, np.pi / 2]]))[0] == pytest.approx(0.0)
    assert arc_fitness(np.array([[1.0, 0.0, 1.0]]))[0] == pytest.approx(-1.0)


def test_map_elites_fills_archive_and_beats_random_search():
    me = evolve(REP, seed=0, evaluate=analytic)
    stats = me.stats()
    assert stats.coverage >= 0.6
    rnd = random_search(REP, 0, stats.evaluations, analytic)
    assert stats.qd_score > rnd["qd_score"]
    assert stats.coverage >= rnd["coverage"]


def test_resume_after_kill_gives_the_same_archive(tmp_path):
    ckpt = tmp_path / "ckpt.pkl"
    calls = {"n": 0}

    def dying(params):
        calls["n"] += 1
        if calls["n"] == 13:
            raise KeyboardInterrupt("killed")
        return analytic(params)

    with pytest.raises(KeyboardInterrupt):
        evolve(REP, seed=1, evaluate=dying, checkpoint=ckpt)
    assert ckpt.exists()
    resumed = evolve(REP, seed=1, evaluate=analytic, checkpoint=ckpt)
    straight = evolve(REP, seed=1, evaluate=analytic)
    a, b = resumed.repertoire(), straight.repertoire()
    assert len(a) == len(b) and resumed.evaluations == straight.evaluations
    np.testing.assert_array_equal(a[PARAM_COLUMNS].to_numpy(), b[PARAM_COLUMNS].to_numpy())


def test_repertoire_schema():
    df = evolve(REP.model_copy(update={"batches": 2}), seed=2, evaluate=analytic).repertoire()
    assert list(df.columns) == [
        "niche_id",
        *PARAM_COLUMNS,
        "dx",
        "dy",
        "dyaw",
        "fitness",
        "valid",
        "flipped",
        "body_contact",
        "nonfinite",
    ]
    assert df["niche_id"].is_monotonic_increasing and df["niche_id"].is_unique
    assert df[PARAM_COLUMNS].to_numpy().min() >= 0 and df[PARAM_COLUMNS].to_numpy().max() <= 1
    assert str(df["valid"].dtype) == "bool" and str(df["niche_id"].dtype) == "int64"


def test_invalid_rollouts_never_become_elites():
    def flipping(params):
        out, flags = analytic(params)
        flags[:, 0] = params[:, 30] > 0.5
        return out, flags

    df = evolve(REP.model_copy(update={"batches": 3}), seed=3, evaluate=flipping).repertoire()
    assert df["valid"].all() and (df["p30"] <= 0.5).all()
