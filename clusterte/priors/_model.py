"""Cluster model: each cluster's GP prior, and the saved model of all clusters.

A cluster's prior mean for output dimension ``d`` over all ``K`` policies is (seed eq. 23)::

    mu_d = intact[:, d] + alpha[d, :r] @ vectors[d] + alpha[d, r]

and each dimension has its own :class:`~clusterte.gp.Kernel`. A :class:`ClusterModel` is
saved as ``model.json`` + ``model.npz`` (written atomically; the json records the npz's
sha256, so a torn pair is detected on load). Optional parts (seed §5): the second DP's
sub-clusters, the basis the coefficients refer to when it is not the context's (a basis
fine-tuned on fleet outcomes), and a model clustered on such a basis (``finetuned/``).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clusterte._io import atomic_write_bytes, jsonable
from clusterte.basis import check_basis
from clusterte.gp import Kernel
from clusterte.priors._experience import D_OUT
from clusterte.priors._pooled import PooledData, Subcluster

__all__ = ["MODEL_FORMAT", "ClusterModel", "ClusterPrior", "prior_mean"]

#: Version of the ``model.json`` / ``model.npz`` layout written by :meth:`ClusterModel.save`
#: (format 1, without the optional parts, is still read).
MODEL_FORMAT = 2


def prior_mean(alpha: np.ndarray, intact: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Prior mean over all policies of the coefficients ``alpha`` (seed eq. 23).

    Parameters
    ----------
    alpha : array of shape (3, r + 1)
        Basis weights and offset per output dimension.
    intact : array of shape (K, 3)
    vectors : array of shape (3, r, K)

    Returns
    -------
    ndarray of shape (K, 3)
    """
    intact, vectors = check_basis(intact, vectors)
    alpha = np.asarray(alpha, dtype=float)
    r = vectors.shape[1]
    if alpha.shape != (D_OUT, r + 1):
        raise ValueError(f"alpha must have shape ({D_OUT}, {r + 1}); got {alpha.shape}")
    shift = np.einsum("dj,djk->kd", alpha[:, :r], vectors) + alpha[:, r]
    return intact + shift


@dataclass(eq=False)
class ClusterPrior:
    """One cluster's GP prior.

    Parameters
    ----------
    alpha : array of shape (3, r + 1)
        Coefficients per output dimension (``r`` basis weights, then the offset).
    kernels : tuple of 3 Kernel
        One :class:`~clusterte.gp.Kernel` per output dimension.
    weight : float, default=0.0
        ``N_c / N``.
    members : tuple of str, default=()
        Ids of the member experiences.
    source : int or None, default=None
        Index of the condition the cluster was seeded from / centred on (0 = intact,
        ``m >= 1`` = ``sim_outcomes[m - 1]``).
    """

    alpha: np.ndarray
    kernels: tuple[Kernel, ...]
    weight: float = 0.0
    members: tuple[str, ...] = ()
    source: int | None = None

    def __post_init__(self) -> None:
        self.alpha = np.asarray(self.alpha, dtype=float)
        if self.alpha.ndim != 2 or self.alpha.shape[0] != D_OUT:
            raise ValueError(f"alpha must have shape ({D_OUT}, r + 1); got {self.alpha.shape}")
        self.kernels = tuple(self.kernels)
        if len(self.kernels) != D_OUT or not all(isinstance(k, Kernel) for k in self.kernels):
            raise ValueError(f"need {D_OUT} Kernel objects; got {self.kernels!r}")
        self.members = tuple(str(m) for m in self.members)
        self.weight = float(self.weight)
        self.source = None if self.source is None else int(self.source)

    @property
    def rank(self) -> int:
        """Basis rank ``r``."""
        return int(self.alpha.shape[1] - 1)

    def mean(self, intact: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """Prior mean over all policies (:func:`prior_mean`).

        Parameters
        ----------
        intact : array of shape (K, 3)
        vectors : array of shape (3, r, K)

        Returns
        -------
        ndarray of shape (K, 3)
        """
        return prior_mean(self.alpha, intact, vectors)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ClusterPrior):
            return NotImplemented
        return (
            np.array_equal(self.alpha, other.alpha)
            and self.kernels == other.kernels
            and self.weight == other.weight
            and self.members == other.members
            and self.source == other.source
        )

    __hash__ = None  # type: ignore[assignment]


# ------------------------------------------------------------------- cluster model


def _arrays_equal(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


def _jsonable(obj: Any) -> Any:
    """:func:`clusterte._io.jsonable` keeping NaN and inf (``model.json`` writes them)."""
    return jsonable(obj, keep_non_finite=True)


@dataclass(eq=False)
class ClusterModel:
    """The clusters found by the Dirichlet-process sampler and their GP priors.

    Parameters
    ----------
    clusters : list of C ClusterPrior
        Largest first.
    rank : int
        Basis rank ``r``.
    kernel_kind : str, default="matern52"
        Kernel family used by the sampler.
    feature_spec : JSON-able, optional
        Description of the GP input features (opaque here).
    repertoire_id : str, optional
        Id / hash of the repertoire the policy ids refer to.
    experience_ids : list of E str
        Ids of all experiences the model was fitted on.
    dp_alpha : float
        DP concentration used.
    trace : list of dict
        Per-sweep records (``sweep``, ``log_prob``, ``n_clusters``, ``seconds``, ...).
    prior_var : array of shape (3, r + 1), optional
        Coefficient prior variance used.
    best_sweep : int, optional
        Index of the sweep whose state this is (None if not from a sampler).
    config : dict
        JSON-able sampler configuration.
    subclusters : list of Subcluster
        The second DP's sub-clusters (grouped by cluster), or empty.
    subcluster_alpha : float, optional
        Its concentration (None without sub-clusters).
    vectors : array of shape (3, r, K), optional
        The basis the coefficients refer to, if not the adaptation context's.
    basis_fit : dict, optional
        JSON-able record of how :attr:`vectors` were fitted.
    finetuned : ClusterModel, optional
        The same experiences clustered on a basis fine-tuned on them (saved in ``finetuned/``).
    calibration : dict, optional
        JSON-able: how much the mixture of this model's sub-clusters may trust the fleet,
        fitted on the fleet's own experiences
        (:class:`clusterte.adapt.calibration.MixtureCalibration`); None: not calibrated.
    """

    clusters: list[ClusterPrior]
    rank: int
    kernel_kind: str = "matern52"
    feature_spec: Any = None
    repertoire_id: str | None = None
    experience_ids: list[str] = field(default_factory=list)
    dp_alpha: float = float("nan")
    trace: list[dict] = field(default_factory=list)
    prior_var: np.ndarray | None = None
    best_sweep: int | None = None
    config: dict = field(default_factory=dict)
    subclusters: list[Subcluster] = field(default_factory=list)
    subcluster_alpha: float | None = None
    vectors: np.ndarray | None = None
    basis_fit: dict | None = None
    finetuned: ClusterModel | None = None
    calibration: dict | None = None

    JSON_NAME = "model.json"
    NPZ_NAME = "model.npz"
    FINETUNED_DIR = "finetuned"

    def __post_init__(self) -> None:
        self.clusters = list(self.clusters)
        self.rank = int(self.rank)
        self.experience_ids = [str(i) for i in self.experience_ids]
        for c in self.clusters:
            if c.alpha.shape != (D_OUT, self.rank + 1):
                raise ValueError(
                    f"cluster alpha shape {c.alpha.shape} != ({D_OUT}, {self.rank + 1})"
                )
        if self.prior_var is not None:
            self.prior_var = np.asarray(self.prior_var, dtype=float)
        self.subclusters = list(self.subclusters)
        for sub in self.subclusters:
            if not 0 <= sub.cluster < len(self.clusters):
                raise ValueError(f"sub-cluster of cluster {sub.cluster}: no such cluster")
        if self.vectors is not None:
            self.vectors = np.asarray(self.vectors, dtype=float)
            if self.vectors.ndim != 3 or self.vectors.shape[:2] != (D_OUT, self.rank):
                raise ValueError(
                    f"vectors must have shape ({D_OUT}, {self.rank}, K); got {self.vectors.shape}"
                )

    @property
    def n_clusters(self) -> int:
        """Number of clusters C."""
        return len(self.clusters)

    @property
    def weights(self) -> np.ndarray:
        """Cluster weights ``N_c / N``, shape (C,)."""
        return np.array([c.weight for c in self.clusters], dtype=float)

    @property
    def alphas(self) -> np.ndarray:
        """Coefficients of all clusters, shape (C, 3, r + 1)."""
        return np.array([c.alpha for c in self.clusters]).reshape(-1, D_OUT, self.rank + 1)

    def prior_means(self, intact: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """Prior means of all clusters over all policies.

        Parameters
        ----------
        intact : array of shape (K, 3)
        vectors : array of shape (3, r, K)
            With ``r`` = :attr:`rank`.

        Returns
        -------
        ndarray of shape (C, K, 3)
        """
        intact, vectors = check_basis(intact, vectors)
        if vectors.shape[1] != self.rank:
            raise ValueError(f"vectors have rank {vectors.shape[1]}, model rank {self.rank}")
        a = self.alphas
        r = self.rank
        shift = np.einsum("cdj,djk->ckd", a[:, :, :r], vectors) + a[:, None, :, r]
        return intact[None] + shift

    def assignment(self, experience_ids: Sequence[str] | None = None) -> np.ndarray:
        """Cluster index of each experience id.

        Parameters
        ----------
        experience_ids : sequence of n str, optional
            Default: :attr:`experience_ids`.

        Returns
        -------
        int64 ndarray of shape (n,)
            Index into :attr:`clusters`; -1 for an id in no cluster.
        """
        ids = self.experience_ids if experience_ids is None else [str(i) for i in experience_ids]
        where = {m: c for c, cl in enumerate(self.clusters) for m in cl.members}
        return np.array([where.get(i, -1) for i in ids], dtype=np.int64)

    # ------------------------------------------------------------------ persistence

    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``model.json`` + ``model.npz`` into ``directory`` atomically (temp + rename).

        The npz is written first; the json (written last) records the npz's sha256, so a
        torn pair is detected by :meth:`load`.

        Parameters
        ----------
        directory : path-like
            Created if missing.

        Returns
        -------
        Path
            ``directory``.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        C, R = self.n_clusters, self.rank + 1
        q = self.clusters[0].kernels[0].q if C else 0
        arrays = {
            "alpha": self.alphas.reshape(C, D_OUT, R),
            "weight": self.weights,
            "lengthscales": np.array(
                [[k.lengthscales for k in c.kernels] for c in self.clusters], dtype=float
            ).reshape(C, D_OUT, q),
            "signal_var": np.array(
                [[k.signal_var for k in c.kernels] for c in self.clusters], dtype=float
            ).reshape(C, D_OUT),
            "noise_var": np.array(
                [[k.noise_var for k in c.kernels] for c in self.clusters], dtype=float
            ).reshape(C, D_OUT),
        }
        if self.prior_var is not None:
            arrays["prior_var"] = self.prior_var
        if self.vectors is not None:
            arrays["vectors"] = self.vectors
        if self.subclusters:
            subs = self.subclusters
            arrays["sub_cluster"] = np.array([s.cluster for s in subs], dtype=np.int64)
            arrays["sub_weight"] = np.array([s.weight for s in subs], dtype=float)
            arrays["sub_offsets"] = np.cumsum([0] + [s.pooled.n for s in subs]).astype(np.int64)
            arrays["sub_policy"] = np.concatenate([s.pooled.policy_ids for s in subs])
            arrays["sub_mean"] = np.concatenate([s.pooled.mean for s in subs]).reshape(-1, D_OUT)
            arrays["sub_count"] = np.concatenate([s.pooled.count for s in subs])
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        npz_bytes = buf.getvalue()
        meta = {
            "format": MODEL_FORMAT,
            "npz_sha256": hashlib.sha256(npz_bytes).hexdigest(),
            "rank": self.rank,
            "q": q,
            "kernel_kind": self.kernel_kind,
            "feature_spec": self.feature_spec,
            "repertoire_id": self.repertoire_id,
            "experience_ids": self.experience_ids,
            "dp_alpha": self.dp_alpha,
            "best_sweep": self.best_sweep,
            "config": self.config,
            "trace": self.trace,
            "subcluster_alpha": self.subcluster_alpha,
            "subclusters": [
                {"members": list(s.members), "pooled_members": list(s.pooled_members)}
                for s in self.subclusters
            ],
            "basis_fit": self.basis_fit,
            "calibration": self.calibration,
            "finetuned": self.finetuned is not None,
            "clusters": [
                {
                    "weight": c.weight,
                    "members": list(c.members),
                    "source": c.source,
                    "kernel_kinds": [k.kind for k in c.kernels],
                }
                for c in self.clusters
            ],
        }
        if self.finetuned is not None:
            # written first; this json (written last) records the child's json hash, which
            # covers the child's npz: a torn save of the pair is detected on load
            child = self.finetuned.save(directory / self.FINETUNED_DIR) / self.JSON_NAME
            meta["finetuned_json_sha256"] = hashlib.sha256(child.read_bytes()).hexdigest()
        json_bytes = json.dumps(_jsonable(meta), indent=1, allow_nan=True).encode()
        atomic_write_bytes(directory / self.NPZ_NAME, npz_bytes)
        atomic_write_bytes(directory / self.JSON_NAME, json_bytes)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike) -> ClusterModel:
        """Read a model written by :meth:`save`.

        Raises
        ------
        ValueError
            For an unknown format or an npz that does not match the json.
        """
        directory = Path(directory)
        meta = json.loads((directory / cls.JSON_NAME).read_text())
        if meta.get("format") not in (1, MODEL_FORMAT):
            raise ValueError(f"{directory}: unsupported model format {meta.get('format')!r}")
        npz_bytes = (directory / cls.NPZ_NAME).read_bytes()
        if hashlib.sha256(npz_bytes).hexdigest() != meta["npz_sha256"]:
            raise ValueError(f"{directory}: {cls.NPZ_NAME} does not match {cls.JSON_NAME}")
        with np.load(io.BytesIO(npz_bytes)) as z:
            arr = {k: z[k] for k in z.files}
        clusters = []
        for c, cm in enumerate(meta["clusters"]):
            kernels = tuple(
                Kernel(
                    cm["kernel_kinds"][d],
                    arr["lengthscales"][c, d],
                    float(arr["signal_var"][c, d]),
                    float(arr["noise_var"][c, d]),
                )
                for d in range(D_OUT)
            )
            clusters.append(
                ClusterPrior(
                    alpha=arr["alpha"][c],
                    kernels=kernels,
                    weight=float(arr["weight"][c]),
                    members=tuple(cm["members"]),
                    source=cm["source"],
                )
            )
        subclusters = []
        for j, sm in enumerate(meta.get("subclusters", [])):
            lo, hi = arr["sub_offsets"][j], arr["sub_offsets"][j + 1]
            pooled = PooledData(
                arr["sub_policy"][lo:hi], arr["sub_mean"][lo:hi], arr["sub_count"][lo:hi]
            )
            subclusters.append(
                Subcluster(
                    int(arr["sub_cluster"][j]),
                    tuple(sm["members"]),
                    tuple(sm["pooled_members"]),
                    pooled,
                    float(arr["sub_weight"][j]),
                )
            )
        finetuned = None
        if meta.get("finetuned"):
            child = directory / cls.FINETUNED_DIR / cls.JSON_NAME
            expected = meta.get("finetuned_json_sha256")  # absent: written before it was kept
            if expected and hashlib.sha256(child.read_bytes()).hexdigest() != expected:
                raise ValueError(
                    f"{directory}: {cls.FINETUNED_DIR}/ does not match {cls.JSON_NAME}"
                )
            finetuned = cls.load(directory / cls.FINETUNED_DIR)
        return cls(
            clusters=clusters,
            rank=meta["rank"],
            kernel_kind=meta["kernel_kind"],
            feature_spec=meta["feature_spec"],
            repertoire_id=meta["repertoire_id"],
            experience_ids=meta["experience_ids"],
            dp_alpha=meta["dp_alpha"],
            trace=meta["trace"],
            prior_var=arr.get("prior_var"),
            best_sweep=meta["best_sweep"],
            config=meta["config"],
            subclusters=subclusters,
            subcluster_alpha=meta.get("subcluster_alpha"),
            vectors=arr.get("vectors"),
            basis_fit=meta.get("basis_fit"),
            finetuned=finetuned,
            calibration=meta.get("calibration"),
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ClusterModel):
            return NotImplemented
        pv_eq = (self.prior_var is None and other.prior_var is None) or (
            self.prior_var is not None
            and other.prior_var is not None
            and np.array_equal(self.prior_var, other.prior_var)
        )
        return (
            self.clusters == other.clusters
            and self.rank == other.rank
            and self.kernel_kind == other.kernel_kind
            and _jsonable(self.feature_spec) == _jsonable(other.feature_spec)
            and self.repertoire_id == other.repertoire_id
            and self.experience_ids == other.experience_ids
            and (
                self.dp_alpha == other.dp_alpha
                or (np.isnan(self.dp_alpha) and np.isnan(other.dp_alpha))
            )
            and _jsonable(self.trace) == _jsonable(other.trace)
            and pv_eq
            and self.best_sweep == other.best_sweep
            and _jsonable(self.config) == _jsonable(other.config)
            and self.subclusters == other.subclusters
            and self.subcluster_alpha == other.subcluster_alpha
            and _arrays_equal(self.vectors, other.vectors)
            and _jsonable(self.basis_fit) == _jsonable(other.basis_fit)
            and self.finetuned == other.finetuned
            and _jsonable(self.calibration) == _jsonable(other.calibration)
        )

    __hash__ = None  # type: ignore[assignment]
