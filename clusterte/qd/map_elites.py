"""MAP-Elites on pyribs: CVT archive over (dx, dy), iso+line-DD variation, arc-following fitness.

The loop is split into ``ask`` / ``tell`` so the caller decides how candidates are evaluated
(a process pool, a Dask cluster, or a cheap analytic function in tests). The whole optimiser
state (archive, emitter and its random generator) pickles, so a checkpoint resumes exactly.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from ribs.archives import CVTArchive
from ribs.emitters import IsoLineEmitter
from ribs.schedulers import Scheduler

from clusterte._angles import wrap_angle
from clusterte._io import atomic_write
from clusterte.seeding import map_elites_rng
from clusterte.sim.controller import N_PARAMS

QD_OFFSET = np.pi  # fitness lies in [-pi, 0]; the QD score sums fitness + pi over elites
PARAM_COLUMNS = [f"p{i:02d}" for i in range(N_PARAMS)]
FLAG_COLUMNS = ["valid", "flipped", "body_contact", "nonfinite"]


def arc_fitness(outcomes: np.ndarray) -> np.ndarray:
    """-|wrap_angle(dyaw - 2 atan2(dy, dx))|: 0 when the robot ends tangent to the arc it walked."""
    o = np.asarray(outcomes, dtype=float).reshape(-1, 3)
    return -np.abs(wrap_angle(o[:, 2] - 2 * np.arctan2(o[:, 1], o[:, 0])))


@dataclass
class QDStats:
    evaluations: int
    coverage: float
    qd_score: float
    best_fitness: float
    n_elites: int


def make_archive(niches: int, bounds, seed: int, samples: int, dim: int = N_PARAMS) -> CVTArchive:
    return CVTArchive(
        solution_dim=dim,
        centroids=niches,
        ranges=[tuple(b) for b in bounds],
        samples=samples,
        seed=seed,
        qd_score_offset=-QD_OFFSET,
        extra_fields={"outcome": ((3,), np.float64), "flags": ((3,), np.bool_)},
    )


@dataclass
class MapElites:
    """One MAP-Elites run: ``ask`` a batch, evaluate it, ``tell`` the outcomes back."""

    niches: int
    bounds: tuple
    seed: int
    batch_size: int = 64
    initial_random: int = 200
    sigma_iso: float = 0.01
    sigma_line: float = 0.2
    cvt_samples: int = 20000
    dim: int = N_PARAMS
    evaluations: int = 0
    batches_done: int = 0
    history: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.archive = make_archive(self.niches, self.bounds, self.seed, self.cvt_samples, self.dim)
        self._rng = map_elites_rng(self.seed)
        self.scheduler: Scheduler | None = None
        self._pending: np.ndarray | None = None

    def ask(self) -> np.ndarray:
        """The next batch of candidates in [0, 1]^dim: random until the archive is seeded."""
        if self.scheduler is None:
            self._pending = self._rng.random((self.initial_random, self.dim))
        else:
            self._pending = self.scheduler.ask()
        return self._pending

    def tell(self, outcomes: np.ndarray, flags: np.ndarray) -> QDStats:
        """``outcomes`` (n, 3) and ``flags`` (n, 3: flipped, body_contact, nonfinite)."""
        assert self._pending is not None, "tell() without ask()"
        outcomes = np.asarray(outcomes, dtype=float)
        flags = np.asarray(flags, dtype=bool)
        invalid = flags[:, 0] | flags[:, 2] | ~np.all(np.isfinite(outcomes), axis=1)
        # An invalid rollout is data, not an elite: it gets the worst fitness and is not kept.
        safe = np.where(invalid[:, None], 0.0, outcomes)
        fitness = np.where(invalid, -np.inf, arc_fitness(safe))
        measures = np.clip(safe[:, :2], self.archive.lower_bounds, self.archive.upper_bounds)
        if self.scheduler is None:
            keep = ~invalid
            self.archive.add(
                self._pending[keep],
                fitness[keep],
                measures[keep],
                outcome=safe[keep],
                flags=flags[keep],
            )
            self._start_emitter()
        else:
            # The scheduler must be told every candidate; invalid ones get a fitness below any elite.
            self.scheduler.tell(
                np.where(invalid, -2 * np.pi, fitness), measures, outcome=safe, flags=flags
            )
        self.evaluations += len(outcomes)
        self.batches_done += 1
        self._pending = None
        stats = self.stats()
        self.history.append(stats.__dict__)
        return stats

    def _start_emitter(self) -> None:
        emitter = IsoLineEmitter(
            self.archive,
            iso_sigma=self.sigma_iso,
            line_sigma=self.sigma_line,
            x0=np.full(self.dim, 0.5),
            bounds=[(0.0, 1.0)] * self.dim,
            batch_size=self.batch_size,
            seed=int(self._rng.integers(2**31)),
        )
        self.scheduler = Scheduler(self.archive, [emitter])

    def stats(self) -> QDStats:
        s = self.archive.stats
        best = float(s.obj_max) if s.num_elites else float("nan")
        return QDStats(
            self.evaluations,
            float(s.coverage),
            float(s.qd_score) if s.num_elites else 0.0,
            best,
            int(s.num_elites),
        )

    # --- persistence -------------------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Atomically pickle the whole optimiser state."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda fh: pickle.dump(self, fh))

    @staticmethod
    def load(path: Path | str) -> MapElites:
        with open(path, "rb") as f:
            obj = pickle.load(f)
        if not isinstance(obj, MapElites):
            raise ValueError(f"{path} is not a MAP-Elites checkpoint")
        return obj

    def repertoire(self) -> pd.DataFrame:
        """Elites as the repertoire table of docs/interfaces.md, sorted by niche id."""
        return archive_frame(self.archive)


def archive_frame(archive: CVTArchive) -> pd.DataFrame:
    data = archive.data()
    order = np.argsort(data["index"])
    sol, out, flags = data["solution"][order], data["outcome"][order], data["flags"][order]
    df = pd.DataFrame(sol, columns=PARAM_COLUMNS)
    df.insert(0, "niche_id", data["index"][order].astype(np.int64))
    df["dx"], df["dy"], df["dyaw"] = out[:, 0], out[:, 1], out[:, 2]
    df["fitness"] = data["objective"][order].astype(np.float64)
    df["flipped"], df["body_contact"], df["nonfinite"] = flags[:, 0], flags[:, 1], flags[:, 2]
    df["valid"] = ~(df["flipped"] | df["nonfinite"])
    # An invalid candidate told to the scheduler could still fill an empty niche: never keep it.
    df = df[df["valid"]]
    return df[
        ["niche_id", *PARAM_COLUMNS, "dx", "dy", "dyaw", "fitness", *FLAG_COLUMNS]
    ].reset_index(drop=True)


def random_search_archive(
    outcomes: np.ndarray,
    flags: np.ndarray,
    params: np.ndarray,
    niches: int,
    bounds,
    seed: int,
    samples: int,
) -> CVTArchive:
    """The same archive (same centroids) filled by uniform random policies: MAP-Elites' baseline."""
    archive = make_archive(niches, bounds, seed, samples, params.shape[1])
    invalid = flags[:, 0] | flags[:, 2] | ~np.all(np.isfinite(outcomes), axis=1)
    keep = ~invalid
    o = outcomes[keep]
    m = np.clip(o[:, :2], archive.lower_bounds, archive.upper_bounds)
    archive.add(params[keep], arc_fitness(o), m, outcome=o, flags=flags[keep])
    return archive
