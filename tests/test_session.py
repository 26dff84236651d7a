"""The adaptation session (issue #24): act / observe without a simulator, and the episode loop
driving the same session."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.adapt import (
    AdaptationSession,
    Arena,
    Component,
    MCTSConfig,
    MixtureAgent,
    SessionError,
)
from clusterte.adapt.agents import kernels_from

K = 12


def make_session(seed: int = 0, probe=None, probe_steps=()) -> AdaptationSession:
    rng = np.random.default_rng(1)
    features = rng.uniform(size=(K, 2))
    mean = np.column_stack([rng.uniform(-0.2, 0.3, K), rng.uniform(-0.2, 0.2, K), np.zeros(K)])
    agent = MixtureAgent(
        "rte", [Component(mean, kernels_from("matern52", 0.5, 2, 0.01, 1e-4))], features
    )
    return AdaptationSession(
        agent,
        rng.uniform(size=(K, 4)),
        Arena(-1.0, 1.0, -1.0, 1.0),
        MCTSConfig(iterations=20, max_depth=2),
        np.random.default_rng(seed),
        probe_error=probe,
        probe_steps=probe_steps,
    )


def drive(session: AdaptationSession, moves: np.ndarray, target=(0.6, 0.0), n: int = 4):
    """A robot without physics: policy k moves it by ``moves[k]`` in its own frame."""
    pose = np.zeros(3)
    rows = []
    for i in range(n):
        d = session.act(pose, target)
        row = session.observe(d.policy_id, moves[d.policy_id], pose, float(i + 1))
        pose = np.array([row["end_x"], row["end_y"], row["end_yaw"]])
        rows.append(row)
        if row["reached"]:
            break
    return rows


def test_a_session_is_deterministic_given_its_seed_and_learns_what_it_observes():
    moves = np.tile([0.1, 0.0, 0.0], (K, 1))
    a, b = make_session(seed=3), make_session(seed=3)
    ra, rb = drive(a, moves), drive(b, moves)
    assert [r["policy_id"] for r in ra] == [r["policy_id"] for r in rb]
    assert a.n_steps == len(ra) and a.agent.n_obs == len(ra)
    first = ra[0]["policy_id"]
    mean, _ = a.agent.predict()
    assert mean[first, 0] == pytest.approx(0.1, abs=0.02)  # conditioned on what it observed


def test_the_default_end_pose_is_the_start_moved_by_the_outcome_in_the_robot_frame():
    s = make_session()
    start = np.array([0.1, 0.2, np.pi / 2])
    d = s.act(start, (0.5, 0.5))
    row = s.observe(d.policy_id, [0.2, 0.0, 0.1], start, 1.0)
    assert (row["end_x"], row["end_y"], row["end_yaw"]) == pytest.approx(
        (0.1, 0.4, np.pi / 2 + 0.1)
    )
    assert row["distance_before"] == pytest.approx(np.hypot(0.4, 0.3))
    assert row["valid"] and not row["flipped"]


def test_the_target_index_advances_on_a_new_target_or_after_a_reached_one():
    s = make_session()
    moves = np.tile([0.0, 0.0, 0.0], (K, 1))
    pose = np.zeros(3)
    idx = []
    for target in [(0.5, 0.0), (0.5, 0.0), (-0.5, 0.0)]:
        d = s.act(pose, target)
        s.observe(d.policy_id, moves[d.policy_id], pose, 1.0)
        idx.append(d.target_index)
    assert idx == [0, 0, 1]
    d = s.act(pose, (0.02, 0.0))  # within the target radius of where the robot stands
    assert s.observe(d.policy_id, [0.0, 0.0, 0.0], pose, 1.0)["reached"]
    assert s.act(pose, (0.02, 0.0)).target_index == 3


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda s, d, p: s.observe(d.policy_id, [0.1, 0, 0], p, 1.0), "observe without act"),
        (lambda s, d, p: s.act(p, (5.0, 0.0)), "outside the arena"),
        (lambda s, d, p: s.act([0.0, np.nan, 0.0], (0.5, 0.0)), "finite"),
        (lambda s, d, p: s.act([0.0, 0.0], (0.5, 0.0)), "pose must have 3 values"),
    ],
)
def test_bad_requests_raise_and_change_nothing(call, message):
    s = make_session()
    pose = np.zeros(3)
    d = s.act(pose, (0.5, 0.0))
    s.observe(d.policy_id, [0.1, 0.0, 0.0], pose, 1.0)
    before = (s.n_steps, s.agent.n_obs, s.rng.bit_generator.state["state"])
    with pytest.raises(SessionError, match=message):
        call(s, d, pose)
    assert (s.n_steps, s.agent.n_obs, s.rng.bit_generator.state["state"]) == before
    assert s.pending is None


def test_observe_checks_it_answers_the_pending_action():
    s = make_session()
    pose = np.zeros(3)
    d = s.act(pose, (0.5, 0.0))
    with pytest.raises(SessionError, match="not observed yet"):
        s.act(pose, (0.5, 0.0))
    with pytest.raises(SessionError, match="was not chosen"):
        s.observe((d.policy_id + 1) % K, [0.1, 0, 0], pose, 1.0)
    with pytest.raises(SessionError, match="differs from the pose act planned from"):
        s.observe(d.policy_id, [0.1, 0, 0], [0.1, 0.0, 0.0], 1.0)
    with pytest.raises(SessionError, match="outcome must have 3 values"):
        s.observe(d.policy_id, [0.1, 0], pose, 1.0)
    assert s.pending == d and s.agent.n_obs == 0
    s.observe(d.policy_id, [0.1, 0, 0], pose, 1.0)
    assert s.n_steps == 1


def test_a_lost_measurement_teaches_a_zero_move_and_stays_out_of_the_upload():
    from clusterte.archive import episode_experience

    s = make_session()
    pose = np.zeros(3)
    d = s.act(pose, (0.5, 0.0))
    row = s.observe(d.policy_id, [np.nan, np.nan, np.nan], pose, 3.0)
    assert not row["valid"] and np.isnan(row["dx"]) and s.agent.n_obs == 1
    assert (row["end_x"], row["end_y"]) == (0.0, 0.0)
    d = s.act(pose, (0.5, 0.0))
    s.observe(d.policy_id, [0.1, 0.0, 0.0], pose, 6.0)
    frame = episode_experience(s.steps(), "robot-1", "robot-1-ep0", "b0", "rep", 3.0)
    assert list(frame["step"]) == [0] and list(frame["time"]) == [3.0]
    assert frame["dx"].tolist() == [0.1]


def test_the_probe_is_scored_on_the_prediction_before_the_listed_steps():
    calls = []

    def probe(mean):
        calls.append(mean.shape)
        return float(len(calls))

    s = make_session(probe=probe, probe_steps=(0, 2))
    rows = drive(s, np.tile([0.0, 0.0, 0.0], (K, 1)), n=3)
    assert [r["probe_error"] for r in rows][0] == 1.0 and np.isnan(rows[1]["probe_error"])
    assert rows[2]["probe_error"] == 2.0 and calls == [(K, 3), (K, 3)]
