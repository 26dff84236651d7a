"""Every random stream of an experiment, named in one place.

A stream is identified by the experiment seed and a purpose, so adding draws to one purpose
never shifts another (condition draws use ``numpy.random.default_rng([seed, stream, k])``, see
:meth:`clusterte.sim.ConditionDistribution.draw`). The numbers below are part of the results:
changing one changes every number downstream.
"""

from __future__ import annotations

import zlib

import numpy as np

#: Draws of the simulated training conditions (design time).
TRAIN_CONDITIONS = 0
#: Draws of the held-out simulated conditions (basis scoring).
HELDOUT_CONDITIONS = 1
#: The fleet's hidden situations, robot k = draw k.
FLEET_SITUATIONS = 10
#: The seen test cases, case k = draw k of the fleet's world.
TEST_SITUATIONS = 20

# Kept as they were when they lived in their modules, so no number moves. Known: [seed, 1] is
# also the generator of the held-out conditions' stratified order (ConditionDistribution.draw
# with stream HELDOUT_CONDITIONS): the MAP-Elites variation and that order share their bits.
# Harmless for the results (one permutes conditions, the other mutates policies), and giving
# MAP-Elites its own stream would move every repertoire and so every number at once.
_MAP_ELITES = 1
_RANDOM_SEARCH = 2
_SUBCLUSTERS = 5
_TARGETS = 7
_EPISODE = 11
_NOISE_POLICIES = 13
_CHAIN = 17
#: A deployed robot's reality: its jittered physics, then its odometry noise.
_REALITY = 19
#: The probe policies of a test case (prediction error on a fixed set, issue #22).
_PROBE = 23
#: The simulated library's magnitudes and compound legs (clusterte.sim.families, issue #30).
_LIBRARY = 29


def library_rng(seed: int) -> np.random.Generator:
    """The generator of the simulated library's magnitudes and compound legs."""
    return np.random.default_rng([seed, _LIBRARY])


def map_elites_rng(seed: int) -> np.random.Generator:
    """The generator of MAP-Elites' variation (its CVT archive is seeded apart)."""
    return np.random.default_rng([seed, _MAP_ELITES])


def random_search_rng(seed: int) -> np.random.Generator:
    """The generator of the random-search baseline's policies."""
    return np.random.default_rng([seed, _RANDOM_SEARCH])


def subcluster_rng(seed: int) -> np.random.Generator:
    """The generator of the second DP's sweeps (one stream through every cluster in turn)."""
    return np.random.default_rng([seed, _SUBCLUSTERS])


#: The prefix of a simulated fleet robot's id (``robot-00042``); the field's robots use ``field``.
FLEET_ROBOT = "robot"


def robot_name(index: int, prefix: str = FLEET_ROBOT) -> str:
    """The id of robot ``index``: ``<prefix>-<index, five digits>`` (part of the results: the
    experience keys hash it, :func:`experience_key`)."""
    if index < 0:
        raise ValueError(f"a robot index is >= 0, got {index}")
    if not prefix or "-" in prefix:
        raise ValueError(f"a robot id prefix is a non-empty word without '-', got {prefix!r}")
    return f"{prefix}-{index:05d}"


def robot_index(robot_id: str) -> int:
    """The index of a robot id made by :func:`robot_name` (``robot-00042`` -> 42)."""
    prefix, sep, digits = str(robot_id).partition("-")
    if not (prefix and sep and digits.isdigit()):
        raise ValueError(f"not a robot id of the form <prefix>-<index>: {robot_id!r}")
    return int(digits)


def fleet_robot_seed(seed: int, robot_index: int) -> int:
    """Seed of fleet robot ``robot_index`` (its targets and its planner)."""
    return seed * 100003 + robot_index


def test_case_seed(seed: int, case_index: int) -> int:
    """Seed of test case ``case_index``: shared by every method (common random numbers)."""
    return seed * 1_000_003 + 7919 * (case_index + 1)


def targets_rng(job_seed: int) -> np.random.Generator:
    """The generator of a robot's target sequence."""
    return np.random.default_rng([job_seed, _TARGETS])


def episode_rng(job_seed: int, replicate: int = 0) -> np.random.Generator:
    """The generator of a robot's planner during its episode (``replicate``: another draw of
    the planner for the same case)."""
    if replicate == 0:
        return np.random.default_rng([job_seed, _EPISODE])
    return np.random.default_rng([job_seed, _EPISODE, replicate])


def noise_policy_rng(seed: int) -> np.random.Generator:
    """The generator of which policies the reset-free spread is measured on."""
    return np.random.default_rng([seed, _NOISE_POLICIES])


def chain_seeds(seed: int, n_chains: int) -> list[int]:
    """Seeds of the ``n_chains`` reset-free chains of a measurement (order, warm-up policy)."""
    return [int(s) for s in np.random.default_rng([seed, _CHAIN]).integers(2**31, size=n_chains)]


def reality_rng(seed: int, robot_key: int) -> np.random.Generator:
    """The generator of one deployed robot's reality (:class:`clusterte.sim.reality.RealityModel`):
    draw its physics (``robot_settings``) first, then its odometry noise (``measure``), in
    execution order. ``robot_key`` names the robot: its job seed (:func:`fleet_robot_seed`,
    :func:`test_case_seed`), so a robot keeps its reality whatever else is drawn."""
    return np.random.default_rng([seed, _REALITY, robot_key])


def probe_rng(job_seed: int) -> np.random.Generator:
    """The generator of a test case's probe policies: the case's seed alone, so every method
    and planner replicate of the case is scored on the same policies."""
    return np.random.default_rng([job_seed, _PROBE])


def experience_key(robot_id: str, ordinal: int) -> int:
    """A stable integer naming one robot's ``ordinal``-th archived experience (ingest order).

    Every seeded order or split of the re-clustering (sub-cluster sweeps, held-out and
    validation experiences) is drawn from this key, never from the experience id: a fleet
    robot's experience id carries its stage's cache key, which hashes code, so seeding by the id
    would reshuffle the results of a code change that leaves every outcome as it was.
    """
    if ordinal < 0:
        raise ValueError(f"ordinal must be >= 0, got {ordinal}")
    return zlib.crc32(f"{robot_id}#{int(ordinal)}".encode())
