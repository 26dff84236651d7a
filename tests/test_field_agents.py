"""Agents shared between field sessions (clusterte.field._agents): a session reads its
method's template until its first observe, then owns a copy that decides bit for bit as an
agent of its own would; the template never changes."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.adapt.agents import Component, MixtureAgent, kernels_from
from clusterte.field._agents import (
    AgentTemplates,
    SharedAgent,
    array_buffers,
    fork_agent,
    owned_nbytes,
)
from clusterte.priors import PooledData

K = 40


def _agent() -> MixtureAgent:
    rng = np.random.default_rng(3)
    X = rng.uniform(-0.5, 0.5, (K, 2))
    a = np.stack([X[:, 0], X[:, 1], 0.3 * X[:, 0]], 1)
    kernels = kernels_from("matern52", 0.2, 2, (0.01, 0.01, 0.1), (1e-4, 1e-4, 1e-3))
    pooled = PooledData(np.arange(0, K, 3), a[::3] + 0.05, np.full(len(a[::3]), 2))
    return MixtureAgent(
        "m",
        [
            Component(a, kernels, np.log(0.6)),
            Component(a + 0.2, kernels, np.log(0.4), pooled=pooled, between_var=np.full(3, 1e-3)),
        ],
        X,
    )


def _observations(n: int):
    rng = np.random.default_rng(7)
    return [(int(rng.integers(K)), rng.normal(0.1, 0.2, 3)) for _ in range(n)]


def _state(agent) -> tuple[np.ndarray, ...]:
    mean, var = agent.predict()
    return mean, var, agent.weights()


def test_a_shared_agent_decides_as_its_own_agent_and_leaves_the_template_alone():
    templates = AgentTemplates(lambda key: _agent(), capacity=2)
    first, second = templates.session_agent("m"), templates.session_agent("m")
    before = _state(templates.get("m"))
    own = _agent()
    for i, y in _observations(6):
        first.observe(i, y)
        own.observe(i, y)
        for got, want in zip(_state(first), _state(own), strict=True):
            np.testing.assert_array_equal(got, want)
    assert first.forked and not second.forked and templates.built == 1
    for got, want in zip(_state(second), before, strict=True):
        np.testing.assert_array_equal(got, want)  # the other session still reads the prior
    for got, want in zip(_state(templates.get("m")), before, strict=True):
        np.testing.assert_array_equal(got, want)
    assert first.n_obs == 6 and second.n_obs == 0  # other attributes: the current agent's


def test_template_arrays_are_read_only_and_a_fork_shares_only_them():
    templates = AgentTemplates(lambda key: _agent(), capacity=1)
    template = templates.get("m")
    with pytest.raises(ValueError, match="read-only"):
        template.gps[0][0]._mean += 1.0
    with pytest.raises(ValueError, match="read-only"):
        template.observe(0, np.zeros(3))  # the template is never conditioned
    session = templates.session_agent("m")
    assert session.nbytes == 0
    session.observe(1, np.array([0.1, 0.0, 0.2]))
    fresh = fork_agent(_agent())
    own_buffers = ("_L", "_Vt", "_a", "_idx", "_y", "_mean", "_var")
    expected = sum(
        getattr(gp, name).nbytes for gps in fresh.gps for gp in gps for name in own_buffers
    )
    assert session.nbytes == expected  # the GPs' posterior state, not the inputs they share
    assert 0 < session.nbytes < templates.nbytes


def test_a_forks_bytes_skip_the_template_yet_equal_a_whole_walk_as_its_gps_grow():
    templates = AgentTemplates(lambda key: _agent(), capacity=1)
    template = templates.get("m")
    shared = frozenset(array_buffers(template))
    session = templates.session_agent("m")
    sizes = []
    for policy, outcome in _observations(40):  # the GPs' buffers double at 16 and 32 rows
        session.observe(policy, outcome)
        assert session.nbytes == owned_nbytes(session.current, shared)
        sizes.append(session.nbytes)
    assert sizes[-1] > sizes[0]


def test_templates_are_built_once_per_key_and_bounded():
    built = []

    def build(key):
        built.append(key)
        return _agent()

    templates = AgentTemplates(build, capacity=2)
    for key in ("a", "b", "a", "c", "a", "b"):
        templates.session_agent(key)
    assert built == ["a", "b", "c", "b"] and len(templates) == 2
    with pytest.raises(ValueError, match="capacity"):
        AgentTemplates(build, capacity=0)


def test_a_failing_build_keeps_nothing():
    def build(key):
        raise ValueError(f"no sub-clusters for {key}")

    templates = AgentTemplates(build, capacity=2)
    with pytest.raises(ValueError, match="no sub-clusters"):
        templates.session_agent("x")
    assert len(templates) == 0 and templates.nbytes == 0


def test_owned_nbytes_counts_each_buffer_once_and_skips_shared_ones():
    base = np.zeros(100)
    holder = {"a": base, "view": base[10:20], "list": [base, np.ones(5)], "obj": SharedAgent(None)}
    assert owned_nbytes(holder) == base.nbytes + 5 * 8
    assert owned_nbytes(holder, shared={id(base)}) == 5 * 8


def test_a_service_process_freezes_what_it_built_before_serving():
    """The objects a worker holds before it serves leave the cyclic collector's reach (a full
    collection of a loaded worker otherwise stalls every request on it), and collection of
    what comes later still runs."""
    import gc
    import weakref

    from flows.field_process import freeze_startup_objects

    class Node:
        pass

    try:
        frozen = freeze_startup_objects()  # objects frozen can still die by reference count
        assert frozen > 1000 and gc.get_freeze_count() > 0.9 * frozen
        node = Node()
        node.itself = node  # a cycle made after the freeze: only the collector frees it
        gone = weakref.ref(node)
        del node
        gc.collect()
        assert gone() is None
        assert gc.get_freeze_count() > 0.9 * frozen  # the collection left the frozen ones be
    finally:
        gc.unfreeze()
