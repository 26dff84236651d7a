"""What each stage hands the next: frozen records that own their paths.

A stage's directory is ``<output_dir>/<stage>/<content key>/``; the record names the files in
it, so no path is spelled out twice and no id is parsed back out of a string. Every record has a
``cache_token`` (its content key), which is what a downstream task's cache key sees.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd

from tasks.common import write_json

#: The files stages write in their directories, named once: the writer and every reader use
#: these (or the records' properties below).
STAGE_SUMMARY = "summary.json"  # a design-time stage's summary (repertoire, basis)
REPERTOIRE_TABLE = "repertoire.parquet"
RANDOM_SEARCH = "random_search.json"
BASIS_ARRAYS = "basis.npz"
MODEL_TRACE = "trace.parquet"  # in a cluster model's directory: one record per Gibbs sweep


@dataclass(frozen=True)
class Repertoire:
    """The MAP-Elites repertoire: K policies and their intact outcomes."""

    root: Path
    key: str
    repertoire_id: str
    n_policies: int
    reach: tuple[float, float]
    history: tuple[dict, ...] = field(default=(), compare=False, hash=False, repr=False)

    @property
    def final(self) -> dict:
        """The last MAP-Elites batch's statistics (evaluations, coverage, QD score, ...)."""
        return self.history[-1] if self.history else {}

    @property
    def table(self) -> Path:
        """``repertoire.parquet``: columns p00..p35, dx, dy, dyaw (K rows)."""
        return self.root / REPERTOIRE_TABLE

    def load(self) -> pd.DataFrame:
        return pd.read_parquet(self.table)

    def cache_token(self) -> str:
        return self.repertoire_id


@dataclass(frozen=True)
class ConditionOutcomes:
    """The repertoire evaluated in the M sampled (train) and the held-out conditions."""

    root: Path
    key: str
    repertoire: Repertoire

    @property
    def outcomes(self) -> Path:
        """Long table: condition_id, policy_id, dx, dy, dyaw, flipped, body_contact, nonfinite."""
        return self.root / "outcomes.parquet"

    @property
    def conditions(self) -> Path:
        """condition_id, split (train / heldout), source, name, spec (JSON)."""
        return self.root / "conditions.parquet"

    @property
    def stats(self) -> Path:
        return self.root / "condition_stats.parquet"

    @property
    def noise(self) -> Path:
        """condition_id (``intact`` or a train id), noise_var_dx, noise_var_dy, noise_var_dyaw,
        flip_rate, n_policies, n_chains: the measured reset-free spread (if measured)."""
        return self.root / "noise.parquet"

    def cache_token(self) -> str:
        return self.key


@dataclass(frozen=True)
class BasisArtifact:
    """The SVD basis of outcome shifts (``basis.npz``) and its held-out scores."""

    root: Path
    key: str
    rank: int
    summary: dict = field(compare=False, hash=False)

    @property
    def path(self) -> Path:
        return self.root / BASIS_ARRAYS

    def cache_token(self) -> str:
        return self.key


@dataclass(frozen=True)
class ContextArtifact:
    """Everything an agent needs (``context.npz``, see ``clusterte.adapt.AdaptationContext``)."""

    path: Path
    key: str

    def cache_token(self) -> str:
        return self.key


@dataclass(frozen=True)
class FleetArtifact:
    """The fleet's experience archive, its hidden situations (scoring only) and its episodes.

    ``experience_ids``: the experiences of this fleet wave and the waves before it, the archive
    as it was after this wave; what the re-clustering after it reads. None: the whole archive,
    whatever it holds now (the scheduled re-clustering).
    """

    archive_root: Path
    key: str
    repertoire: Repertoire
    context: ContextArtifact
    steps: Path
    n_experiences: int
    experience_ids: tuple[str, ...] | None = field(default=None, repr=False)

    @property
    def ground_truth(self) -> Path:
        """robot_id, situation, spec: never an input to adaptation, only to ARI / NMI."""
        return self.archive_root.parent / f"{self.archive_root.name}-ground_truth.parquet"

    @property
    def models_root(self) -> Path:
        """Where cluster models of this archive live: one store per clustering setting."""
        return self.archive_root.parent.parent / "models"

    def cache_token(self) -> str:
        return self.key

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self), default=str))

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> FleetArtifact:
        rep = data["repertoire"]
        return cls(
            archive_root=Path(data["archive_root"]),
            key=data["key"],
            repertoire=Repertoire(
                Path(rep["root"]),
                rep["key"],
                rep["repertoire_id"],
                int(rep["n_policies"]),
                tuple(rep["reach"]),
            ),
            context=ContextArtifact(Path(data["context"]["path"]), data["context"]["key"]),
            steps=Path(data["steps"]),
            n_experiences=int(data["n_experiences"]),
            experience_ids=None
            if data.get("experience_ids") is None
            else tuple(data["experience_ids"]),
        )


@dataclass(frozen=True)
class ClusterArtifact:
    """A cluster model version (``ClusterModel`` directory) of one archive and setting."""

    model_dir: Path
    version: int
    skipped: bool
    n_experiences: int
    n_clusters: int
    scores: dict = field(default_factory=dict, compare=False, hash=False)
    experiences_hash: str = ""  # content hash of the experiences it was fitted on

    @property
    def trace(self) -> Path:
        """The Gibbs sweeps' records (``trace.parquet``; absent in a model from before them)."""
        return self.model_dir / MODEL_TRACE

    def cache_token(self) -> str:
        # The directory is unique per (store, version) and versions are immutable.
        return str(self.model_dir)


@dataclass(frozen=True)
class EvaluationFiles:
    """The evaluation's files in ``out_dir``: what its flow and its report task write and what
    the robustness study and the dose-response read."""

    out_dir: Path

    @property
    def actions(self) -> Path:
        """Every action of every episode (the flow's robot batches, concatenated)."""
        return self.out_dir / "actions.parquet"

    @property
    def cases(self) -> Path:
        """The test cases (test set, condition, spec, seed)."""
        return self.out_dir / "cases.parquet"

    @property
    def episodes(self) -> Path:
        """One row per episode (method, case, planner replicate): the episode metrics."""
        return self.out_dir / "episodes.parquet"

    @property
    def case_metrics(self) -> Path:
        """One row per (method, case): the mean over its planner replicates."""
        return self.out_dir / "cases_metrics.parquet"

    @property
    def calibration(self) -> Path:
        return self.out_dir / "calibration.parquet"

    @property
    def summary(self) -> Path:
        return self.out_dir / "summary.json"

    @property
    def results(self) -> Path:
        """``results.md``: the tables, then the run's provenance."""
        return self.out_dir / "results.md"

    def logged(self) -> tuple[Path, ...]:
        """What the evaluation logs to MLflow besides its plots."""
        return (self.summary, self.results, self.actions, self.episodes, self.cases)


@dataclass(frozen=True)
class EvaluationArtifact:
    """The evaluation report: ``summary.json``, ``results.md``, tables and plots."""

    out_dir: Path
    summary: dict = field(compare=False, hash=False)
    # How the summary compares with the committed one (flows.provenance.Reproduction.verdict).
    reproduction: str = field(default="missing", compare=False, hash=False)
    reproduction_line: str = field(default="", compare=False, hash=False)

    @property
    def files(self) -> EvaluationFiles:
        return EvaluationFiles(self.out_dir)

    @property
    def results_md(self) -> Path:
        return self.files.results


def save_pointer(path: Path, fleet: FleetArtifact, model: ClusterArtifact | None) -> None:
    """Record the current archive (and model) of a config for the scheduled re-clustering."""
    write_json(
        {"fleet": fleet.to_json(), "model_dir": str(model.model_dir) if model else None}, path
    )


def load_pointer(path: Path) -> FleetArtifact:
    """The config's current archive, as a fleet that names no experiences: the scheduled
    re-clustering reads everything the archive holds (field uploads too)."""
    fleet = FleetArtifact.from_json(json.loads(Path(path).read_text())["fleet"])
    return replace(fleet, experience_ids=None)
