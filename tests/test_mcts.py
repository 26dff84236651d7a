"""Tests for the RTE-style MCTS planner (clusterte.adapt.mcts)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from clusterte.adapt.mcts import (
    Arena,
    DistanceField,
    MCTSConfig,
    compose,
    distance_field,
    greedy_action,
    plan,
    wrap_angle,
)

#: The search these behaviour tests were written at (the library's defaults until they became
#: the configuration's 300 / 6 / 0.9): a bigger one than the experiments plan with.
SEARCH = MCTSConfig(iterations=400, max_depth=10, gamma=0.95)


def synthetic_repertoire(K: int, rng: np.random.Generator, radius: float = 0.5):
    """(mean, var) (K, 3): end points uniform over a disc, yaw in ±0.6 rad, std 1-8 cm."""
    r = radius * np.sqrt(rng.random(K))
    th = rng.uniform(-math.pi, math.pi, K)
    mean = np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-0.6, 0.6, K)], axis=1)
    std = np.stack(
        [rng.uniform(0.01, 0.08, K), rng.uniform(0.01, 0.08, K), rng.uniform(0.02, 0.15, K)],
        axis=1,
    )
    return mean, std**2


def grid_repertoire(rmax: float = 0.4, step: float = 0.05, std: float = 0.0, seed: int = 0):
    """Moves on a (dx, dy) grid inside a disc of radius rmax, small random yaw changes."""
    g = np.arange(-rmax, rmax + 1e-9, step)
    dx, dy = np.meshgrid(g, g)
    keep = np.hypot(dx, dy) <= rmax + 1e-9
    dx, dy = dx[keep], dy[keep]
    rng = np.random.default_rng(seed)
    mean = np.stack([dx, dy, rng.uniform(-0.2, 0.2, dx.size)], axis=1)
    var = np.full_like(mean, std**2)
    return mean, var


def end_of(pose, mean, a):
    return compose(np.asarray(pose, float), mean[a])


# ---------------------------------------------------------------------------- compose / arena


def test_compose_rotation_and_translation():
    pose = np.array([1.0, 2.0, math.pi / 2])
    np.testing.assert_allclose(compose(pose, [1.0, 0.0, 0.0]), [1.0, 3.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(compose(pose, [0.0, 1.0, 0.0]), [0.0, 2.0, math.pi / 2], atol=1e-12)
    deltas = np.array([[1.0, 0.0, 0.1], [0.0, -1.0, -0.1], [0.0, 0.0, 0.0]])
    out = compose(pose, deltas)
    assert out.shape == (3, 3)
    np.testing.assert_allclose(out[0], [1.0, 3.0, math.pi / 2 + 0.1], atol=1e-12)
    np.testing.assert_allclose(out[1], [2.0, 2.0, math.pi / 2 - 0.1], atol=1e-12)
    np.testing.assert_allclose(out[2], pose, atol=1e-12)
    # yaw = 3pi/4: forward goes up-left
    r = compose([0.0, 0.0, 0.75 * math.pi], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(r[:2], [-math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)


def test_compose_wraps_yaw_and_is_associative():
    out = compose([0.0, 0.0, 3.0], [0.0, 0.0, 0.5])
    assert out[2] == pytest.approx(3.5 - 2 * math.pi)
    out = compose([0.0, 0.0, -3.0], [0.0, 0.0, -0.5])
    assert out[2] == pytest.approx(-3.5 + 2 * math.pi)
    a = wrap_angle(np.linspace(-20, 20, 101))
    assert np.all(a >= -math.pi) and np.all(a < math.pi)
    rng = np.random.default_rng(1)
    p = np.array([0.3, -0.2, 2.9])
    d1 = rng.normal(size=(50, 3))
    d2 = rng.normal(size=(50, 3))
    lhs = compose(compose(p, d1), d2)
    # (p ⊕ d1) ⊕ d2 == p ⊕ ((0 ⊕ d1) ⊕ d2) up to yaw wrapping
    d12 = compose(compose(np.zeros(3), d1), d2)
    alt = compose(p, d12)
    np.testing.assert_allclose(lhs[:, :2], alt[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(lhs[:, 2] - alt[:, 2]), 0.0, atol=1e-12)


def test_arena_collisions_vectorised():
    arena = Arena(-1.0, 1.0, -1.0, 1.0, obstacles=[(0.5, 0.5, 0.1, 0.1)])
    assert isinstance(arena.obstacles, tuple) and hash(arena) == hash(
        Arena(-1.0, 1.0, -1.0, 1.0, obstacles=((0.5, 0.5, 0.1, 0.1),))
    )
    pts = np.array(
        [[0.0, 0.0], [0.9, 0.0], [0.84, 0.0], [0.5, 0.5], [0.5, 0.74], [0.5, 0.76], [2.0, 0]]
    )
    hit = arena.collides(pts)
    assert hit.tolist() == [False, True, False, True, True, False, True]
    assert arena.inside(pts).tolist() == [True, True, True, True, True, True, False]
    assert bool(arena.collides([0.0, 0.0])) is False
    assert arena.collides(pts.reshape(7, 1, 2)).shape == (7, 1)
    # disc of radius 0.15 against the box corner (0.6, 0.6): diagonal clearance 0.1*sqrt(2)
    assert arena.collides([0.7, 0.7])
    assert not arena.collides([0.72, 0.72])
    # a segment whose end points are free but which crosses the obstacle
    assert not arena.collides([0.5, 0.1]) and not arena.collides([0.5, 0.9 - 0.05])
    p0 = np.array([[0.0, 0.5], [0.0, 0.0]])
    p1 = np.array([[0.82, 0.5], [0.8, 0.0]])
    assert not arena.collides(p0).any() and not arena.collides(p1).any()
    assert arena.segment_collides(p0, p1).tolist() == [True, False]


def test_distance_field_goes_around_obstacles():
    arena = Arena(-2.0, 2.0, -2.0, 2.0, obstacles=((0.0, 0.0, 0.2, 1.0),))
    target = (1.0, 0.0)
    f = distance_field(arena, target)
    assert isinstance(f, DistanceField)
    assert distance_field(arena, target) is f  # cached
    assert distance_field(Arena(-2.0, 2.0, -2.0, 2.0), target) is None  # empty arena: Euclid
    # line of sight: (close to) Euclidean
    assert f.at(1.0, 1.0) == pytest.approx(1.0, abs=0.05)
    assert f(np.array([1.5]), np.array([0.0]))[0] == pytest.approx(0.5, abs=0.05)
    # behind the wall: must go around its end (|y| > 1.15 + margin)
    d = f.at(-1.0, 0.0)
    assert d > 2.0 + 0.8
    assert f.at(-1.0, 0.0) == pytest.approx(f(np.array([-1.0]), np.array([0.0]))[0])


# ---------------------------------------------------------------------------- planning


def test_one_step_target_perfect_model():
    mean, var = grid_repertoire()
    pose = np.array([0.2, -0.1, 0.4])
    target = compose(pose, [0.35, 0.0, 0.0])[:2]
    arena = Arena(-3.0, 3.0, -3.0, 3.0)
    cfg = MCTSConfig(iterations=150)
    a = plan(pose, target, mean, var, arena, cfg, np.random.default_rng(0))
    end = end_of(pose, mean, a)
    assert np.linalg.norm(end[:2] - target) <= arena.target_radius
    g = greedy_action(pose, target, mean, arena)
    assert np.linalg.norm(end_of(pose, mean, g)[:2] - target) < 0.03


def test_plan_avoids_action_leaving_the_arena():
    # wall at x = 0.5: a disc of radius 0.15 centred beyond x = 0.35 leaves the arena
    arena = Arena(-2.0, 0.5, -2.0, 2.0)
    pose = np.array([0.0, 0.0, 0.0])
    target = np.array([0.45, 0.0])
    grid_mean, _ = grid_repertoire(rmax=0.3, step=0.1)
    mean = np.vstack([[0.45, 0.0, 0.0], [0.8, 0.0, 0.0], grid_mean])
    var = np.full_like(mean, 0.02**2)
    naive = int(np.argmin(np.linalg.norm(compose(pose, mean)[:, :2] - target, axis=1)))
    assert naive == 0  # the naive greedy choice leaves the arena
    for seed in range(3):
        a = plan(pose, target, mean, var, arena, SEARCH, np.random.default_rng(seed))
        end = end_of(pose, mean, a)
        assert a not in (0, 1)
        assert not arena.segment_collides(pose[:2], end[:2])
        assert np.linalg.norm(end[:2] - target) <= arena.target_radius
    assert greedy_action(pose, target, mean, arena) not in (0, 1)


def test_obstacle_avoidance_closed_loop():
    arena = Arena(-1.5, 2.0, -1.5, 1.5, obstacles=((0.5, 0.0, 0.1, 0.4),))
    mean, var = grid_repertoire(std=0.01)
    pose = np.array([0.0, 0.0, 0.0])
    target = np.array([1.1, 0.0])
    rng = np.random.default_rng(3)
    a = plan(pose, target, mean, var, arena, SEARCH, rng)
    assert not arena.segment_collides(pose[:2], end_of(pose, mean, a)[:2])
    # executing mean outcomes reaches the target without touching the obstacle
    for _ in range(8):
        a = plan(pose, target, mean, var, arena, SEARCH, rng)
        new = end_of(pose, mean, a)
        assert not arena.segment_collides(pose[:2], new[:2])
        pose = new
        if np.linalg.norm(pose[:2] - target) <= arena.target_radius:
            break
    assert np.linalg.norm(pose[:2] - target) <= arena.target_radius


def test_determinism_for_same_seed():
    mean, var = synthetic_repertoire(500, np.random.default_rng(7))
    arena = Arena(-2.0, 2.0, -2.0, 2.0, obstacles=((0.0, 0.6, 0.3, 0.3),))
    pose, target = np.array([-1.2, 0.0, 0.3]), np.array([0.6, 1.2])
    cfg = MCTSConfig(iterations=200)
    a1, s1 = plan(pose, target, mean, var, arena, cfg, np.random.default_rng(42), return_stats=True)
    a2, s2 = plan(pose, target, mean, var, arena, cfg, np.random.default_rng(42), return_stats=True)
    assert a1 == a2
    assert s1["root_actions"] == s2["root_actions"]
    assert s1["root_visits"] == s2["root_visits"]
    assert s1["root_values"] == s2["root_values"]
    assert sum(s1["root_visits"]) == cfg.iterations
    # the caller's generator is the only source of randomness: its state advances
    rng = np.random.default_rng(42)
    plan(pose, target, mean, var, arena, cfg, rng)
    assert rng.random() != np.random.default_rng(42).random()
    with pytest.raises(ValueError):
        plan(pose, target, mean, var, arena, cfg, None)


def test_multistep_target_first_action_makes_progress():
    mean, var = grid_repertoire(std=0.02)
    arena = Arena(-3.0, 3.0, -3.0, 3.0)
    for seed, yaw, heading in [(0, 0.0, 0.0), (1, 1.0, 2.5), (2, -2.0, -1.2)]:
        pose = np.array([-0.5, 0.3, yaw])
        target = pose[:2] + 1.5 * np.array([math.cos(heading), math.sin(heading)])
        a = plan(pose, target, mean, var, arena, SEARCH, np.random.default_rng(seed))
        d1 = np.linalg.norm(end_of(pose, mean, a)[:2] - target)
        assert d1 < 1.5 - 0.25, (seed, d1)


@pytest.mark.parametrize("risky_first", [True, False])
def test_variance_matters_near_wall(risky_first):
    # wall 0.2 m to the robot's right (y = -0.35); both candidates predict the same mean move
    arena = Arena(-2.0, 2.0, -0.35, 2.0)
    pose = np.array([0.0, 0.0, 0.0])
    target = np.array([0.4, 0.0])
    risky = ([0.4, 0.0, 0.0], [0.1**2, 0.25**2, 0.1**2])
    safe = ([0.4, 0.0, 0.0], [1e-4, 1e-4, 1e-4])
    pair = [risky, safe] if risky_first else [safe, risky]
    others = [[-0.2, 0.0, 0.0], [0.0, 0.2, 0.0], [0.1, 0.1, 0.0], [-0.1, -0.1, 0.0]]
    mean = np.array([pair[0][0], pair[1][0], *others])
    var = np.array([pair[0][1], pair[1][1], *([[1e-4] * 3] * len(others))])
    i_safe = 1 if risky_first else 0
    a, st = plan(pose, target, mean, var, arena, SEARCH, np.random.default_rng(0), True)
    assert a == i_safe
    q = dict(zip(st["root_actions"], st["root_values"], strict=True))
    assert q[i_safe] > q[1 - i_safe]


def test_greedy_action_avoids_obstacles():
    arena = Arena(-2.0, 2.0, -2.0, 2.0, obstacles=((0.4, 0.0, 0.1, 0.2),))
    mean, _ = grid_repertoire()
    pose = np.zeros(3)
    a = greedy_action(pose, np.array([0.4, 0.0]), mean, arena)
    assert not arena.segment_collides(pose[:2], end_of(pose, mean, a)[:2])


def test_config_validation_and_time_budget(monkeypatch):
    with pytest.raises(ValueError):
        MCTSConfig(iterations=0)
    with pytest.raises(ValueError):
        MCTSConfig(gamma=0.0)
    # A clock that advances 10 ms per reading: the 50 ms budget must stop the search after the
    # iteration that reads past the deadline, whatever this machine's speed.
    import clusterte.adapt.mcts._search as search_module

    readings = iter(np.arange(0.0, 100.0, 0.01))
    monkeypatch.setattr(search_module.time, "perf_counter", lambda: float(next(readings)))
    mean, var = synthetic_repertoire(300, np.random.default_rng(0))
    cfg = replace(MCTSConfig(), iterations=10**6, time_budget_s=0.05)
    _, st = plan([0, 0, 0], [1.5, 0.5], mean, var, Arena(-2, 2, -2, 2), cfg,
                 np.random.default_rng(0), return_stats=True)  # fmt: skip
    assert st["iterations"] == 6  # readings 0.01 .. 0.06 after t0 = 0; 0.06 > 0.05 stops it
