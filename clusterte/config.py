"""Pydantic models of the YAML experiment configs (configs/*.yaml).

Every section forbids unknown keys, so a typo is an error naming the file and the key.
Paths inside a config (condition files) are relative to the config file's directory.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from clusterte.adapt.mcts import MCTSConfig
from clusterte.comparisons import Comparison
from clusterte.methods import (
    CONTROL,
    HEADLINE,
    REFERENCE,
    ModelPart,
    default_methods,
    method_spec,
    methods_where,
)
from clusterte.sim.conditions import (
    ConditionDistribution,
    ConditionSpec,
    ConfigFileError,
    format_validation_error,
    load_condition_list,
    load_distribution,
    read_yaml,
)
from clusterte.sim.reality import RealityModel
from clusterte.sim.world import (
    ANCHOR_SERVO_GAIN,
    JOINT_DAMPING_LIMIT,
    SimSettings,
    joint_damping_is_stable,
    stable_joint_damping,
)


def _registered(name: str) -> str:
    method_spec(name)  # raises, naming the registered methods
    return name


def _fleet_method(name: str) -> str:
    if not method_spec(name).fleet_model:
        fleet = ", ".join(methods_where(lambda s: s.fleet_model))
        raise ValueError(f"{name!r} does not adapt with the fleet's model; choose from {fleet}")
    return name


#: A registered method's name (:mod:`clusterte.methods`).
Method = Annotated[str, AfterValidator(_registered)]
#: A method that adapts with the fleet's cluster model.
FleetMethod = Annotated[str, AfterValidator(_fleet_method)]
#: What fleet.agent may say instead of a method: the headline method once a model exists,
#: else the reference.
AUTO_AGENT = "auto"


def _fleet_agent(name: str) -> str:
    if name != AUTO_AGENT:
        spec = method_spec(name)
        if spec.oracle is not None or spec.fleet_prior is not None:
            raise ValueError(
                f"{name!r} needs evaluation-time data (an oracle table or a fleet-fitted "
                f"prior): a fleet robot cannot adapt with it; use a method or {AUTO_AGENT!r}"
            )
    return name


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SimConfig(_Section):
    timestep: float = Field(1 / 240, ge=1 / 2000, le=1 / 50)
    solver_iterations: int = Field(30, ge=1, le=500)
    policy_duration: float = Field(3.0, gt=0, le=10)
    settle_duration: float = Field(1.0, ge=0, le=5)
    # The anchor's pexod (APROL's pybullet model, docs/anchor.md): velocity servo of 31.83 /s
    # clipped at 7 rad/s, links at friction 0.5, its segment shapes, settle first then act, 21
    # centred smoothing taps. The legacy robot: servo "position", servo_gain 10, link_friction
    # 1.0, geometry "legacy", protocol "act_then_settle", smoothing "legacy".
    servo_gain: float = Field(ANCHOR_SERVO_GAIN, gt=0, le=200)
    servo: Literal["position", "velocity"] = "velocity"
    servo_max_velocity: float = Field(7.0, gt=0, le=100)
    link_friction: float = Field(0.5, gt=0, le=5)
    geometry: Literal["legacy", "pexod"] = "pexod"
    protocol: Literal["act_then_settle", "settle_then_act"] = "settle_then_act"
    smoothing: Literal["legacy", "centred21"] = "centred21"
    gravity: float = Field(9.81, gt=0, le=20)

    def settings(self) -> SimSettings:
        return SimSettings(**self.model_dump())


class RealityConfig(_Section):
    """How deployed robots (fleet and test robots) differ from the design simulator ``sim``.

    Never applied to MAP-Elites, the simulated conditions, the basis or the simulated priors.
    ``systematic``: factor -> value for every deployed robot; ``jitter``: factor -> sd of a
    per-robot Gaussian around it; ``odometry_noise``: sds (m, m, rad) of the noise on each
    measured (dx, dy, dyaw). Factors: clusterte.sim.reality.FACTORS. Default: none (the
    deployed robots are the design's, today's behaviour). Example (benchmarks/reality_gap.py)::

        reality:
          systematic: {timestep: 0.0020833, solver_iterations: 100, servo_gain_scale: 0.8}
          jitter: {servo_gain_scale: 0.05}
          odometry_noise: [0.01, 0.01, 0.02]
    """

    systematic: dict[str, float] = {}
    jitter: dict[str, float] = {}
    odometry_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _valid(self) -> RealityConfig:
        self.model()  # unknown factors, ranges, pairs: the model's ValueError
        return self

    def model(self) -> RealityModel:
        return RealityModel(self.systematic, self.jitter, self.odometry_noise)

    def deployed(self) -> RealityModel | None:
        """The deployed robots' reality, None when it is the design simulator itself (what
        robot jobs take)."""
        reality = self.model()
        return None if reality.is_identity else reality


class RepertoireConfig(_Section):
    niches: int = Field(500, ge=4, le=20000)
    initial_random: int = Field(200, ge=1)
    batch_size: int = Field(64, ge=1, le=4096)
    batches: int = Field(40, ge=0)
    sigma_iso: float = Field(0.01, gt=0)
    sigma_line: float = Field(0.2, ge=0)
    # The reach a few thousand evaluations find (|dx|, |dy| <= 0.49 m at quick's 2816); the
    # anchor robot's full repertoire reaches |xy| 1.23 m (p95; paper.yaml: +/- 1.5 m).
    descriptor_bounds: tuple[tuple[float, float], tuple[float, float]] = ((-0.6, 0.6), (-0.6, 0.6))
    checkpoint_every: int = Field(5, ge=1)
    cvt_samples: int = Field(20000, ge=100)
    # The QD reference (random search on MAP-Elites' budget) costs as much as MAP-Elites itself;
    # the study config runs it, the default run does not (issue #29: make run <= 25 min).
    random_search: bool = False


class LibraryConfig(_Section):
    """The simulated library sampled from the deployment families (issue #30,
    :func:`clusterte.sim.families.library_distribution`): each of ``damages`` that happens to a
    leg on each of ``legs``, weak motors, each of ``environments``, and (``compounds``) each
    damage kind with each environment on a drawn leg; magnitudes drawn from the families'
    ranges with the design-time seed."""

    damages: tuple[Literal["missing", "blocked", "shortened", "weak_motors"], ...] = (
        "missing",
        "blocked",
        "shortened",
        "weak_motors",
    )
    environments: tuple[Literal["ice", "payload"], ...] = ("ice", "payload")
    legs: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    compounds: bool = True

    def distribution(self, seed: int) -> ConditionDistribution:
        from clusterte.sim.families import library_distribution

        return library_distribution(
            seed, self.damages, self.environments, self.legs, self.compounds
        )


class ConditionsConfig(_Section):
    # The simulated conditions are drawn from `distribution` (a file of hand-typed entries),
    # from `library` (sampled from the deployment families), or from both (library first).
    distribution: str | None = "conditions/evaluation.yaml"
    library: LibraryConfig | None = None
    n_conditions: int = Field(16, ge=1, le=1000)
    n_heldout: int = Field(4, ge=0, le=200)
    sampling: Literal["stratified", "random"] = "stratified"
    # Observation noise of every prior = the measured reset-free spread of its condition
    # (clusterte.sim.reset_free): `noise_chains` chains over `noise_policies` policies per
    # condition. 0 chains: the kernels' configured noise_var instead.
    noise_chains: int = Field(3, ge=0, le=50)
    noise_policies: int = Field(16, ge=2)

    @model_validator(mode="after")
    def _chains(self) -> ConditionsConfig:
        if self.noise_chains == 1:
            raise ValueError("conditions.noise_chains: a spread needs >= 2 chains (0 = off)")
        if self.distribution is None and self.library is None:
            raise ValueError("conditions: name a distribution file, a library, or both")
        if self.library is not None and self.sampling == "stratified":
            n = len(self.library.distribution(0).conditions)
            if self.n_conditions < n:
                raise ValueError(
                    f"conditions.n_conditions {self.n_conditions} < the library's {n} entries: "
                    f"some families would have no simulated condition; set n_conditions >= {n}"
                )
        return self


class BasisConfig(_Section):
    rank: int | None = Field(None, ge=0)
    explained_variance: float = Field(0.9, gt=0, le=1)


class KernelConfig(_Section):
    """A kernel per output dim (dx, dy, dyaw): shared length scale, per-dim variances."""

    kind: Literal["matern52", "se"] = "matern52"
    lengthscale: float = Field(0.1, gt=0)
    signal_var: tuple[float, float, float] = (0.01, 0.01, 0.1)
    noise_var: tuple[float, float, float] = (1e-4, 1e-4, 1e-3)

    @model_validator(mode="after")
    def _positive(self) -> KernelConfig:
        if min(self.signal_var) <= 0 or min(self.noise_var) <= 0:
            raise ValueError("signal_var and noise_var must be positive")
        return self


class ArenaConfig(_Section):
    bounds: tuple[float, float, float, float] = (-1.5, 1.5, -1.5, 1.5)
    obstacles: tuple[tuple[float, float, float, float], ...] = ()
    n_targets: int = Field(5, ge=1)
    max_actions_per_target: int = Field(10, ge=1)
    target_radius: float = Field(0.25, gt=0)
    target_min_distance: float = Field(0.5, ge=0)


_PLANNER = MCTSConfig()


class MCTSSettings(_Section):
    """The planner's size and discount (``mcts:``); its defaults are the library's
    (:class:`clusterte.adapt.mcts.MCTSConfig`), the rest of its settings stay the library's."""

    iterations: int = Field(_PLANNER.iterations, ge=1)
    max_depth: int = Field(_PLANNER.max_depth, ge=1)
    c_uct: float = Field(_PLANNER.c_uct, ge=0)
    gamma: float = Field(_PLANNER.gamma, gt=0, le=1)

    def planner(self) -> MCTSConfig:
        """The library's planner settings with these four."""
        return MCTSConfig(**self.model_dump())


class RTEConfig(_Section):
    """RTE's GP: input = the 2-D intact descriptor, fixed isotropic SE kernel."""

    kernel: KernelConfig = KernelConfig(kind="se", lengthscale=0.1)
    # rte_fleet's length-scale bounds on the descriptor (metres), for its MLE on fleet data.
    lengthscale_bounds: tuple[float, float] = (0.05, 2.0)


class FleetConfig(_Section):
    world: str = "conditions/world.yaml"
    n_robots: int = Field(40, ge=1)
    batch_size: int = Field(8, ge=1)
    agent: Annotated[str, AfterValidator(_fleet_agent)] = REFERENCE
    # Deployment in waves (the seed's periodic re-clustering as it would run in production):
    # the n_robots are split over the waves; wave 1 adapts with `agent`, every later wave with
    # `wave_agent` (a fleet method) on the model re-clustered after the wave before.
    waves: int = Field(1, ge=1, le=100)
    wave_agent: FleetMethod = HEADLINE
    # Exactly this many fleet robots in each situation of the world (name -> count, summing to
    # n_robots; a situation left out gets none), in a seeded order
    # (clusterte.fleet_counts.assign_situations). None: each robot's situation is drawn from
    # the world's weights (clusterte.fleet.draw_situations).
    robots_per_situation: dict[str, int] | None = None

    @model_validator(mode="after")
    def _waves(self) -> FleetConfig:
        if self.waves > self.n_robots:
            raise ValueError(f"fleet.waves ({self.waves}) exceeds fleet.n_robots ({self.n_robots})")
        return self

    @model_validator(mode="after")
    def _counts(self) -> FleetConfig:
        counts = self.robots_per_situation
        if counts is None:
            return self
        if any(n < 0 for n in counts.values()):
            raise ValueError(f"fleet.robots_per_situation: a count is negative ({counts})")
        if sum(counts.values()) != self.n_robots:
            raise ValueError(
                f"fleet.robots_per_situation sums to {sum(counts.values())}, "
                f"fleet.n_robots is {self.n_robots}"
            )
        return self


class SubclustersConfig(_Section):
    """The second DP within each cluster (seed §5, :mod:`clusterte.dp`): ``proposed_sub``, the
    headline fleet method (on by default, issue #30)."""

    enabled: bool = True
    alpha: float = Field(1.0, gt=0, description="CRP concentration within a cluster")
    sweeps: int = Field(5, ge=0)
    # A sub-cluster's posterior conditions on this many members: linear-time sweeps.
    max_pooled: int = Field(8, ge=1)
    # The mixture calibration of proposed_temper / proposed_cal, fitted with the sub-clusters
    # by leave-one-experience-out replay (clusterte.adapt.calibration): about a minute of one
    # core per re-clustering of quick's fleet, for the methods that read it only.
    calibration: bool = True


class FinetuneConfig(_Section):
    """The SVD basis fine-tuned on fleet outcomes (seed §5, :mod:`clusterte.basis_finetune`):
    ``proposed_ft``."""

    enabled: bool = False
    # Pull toward the SVD basis, in observations' worth; the best on validation experiences
    # is used (or the SVD basis, if none is better).
    penalties: tuple[float, ...] = (0.3, 1.0, 3.0, 10.0, 30.0)
    holdout_fraction: float = Field(0.25, gt=0, lt=1)
    iterations: int = Field(10, ge=1)

    @model_validator(mode="after")
    def _penalties(self) -> FinetuneConfig:
        if not self.penalties or min(self.penalties) <= 0:
            raise ValueError("finetune.penalties must be a non-empty list of positive numbers")
        return self


class ClusteringConfig(_Section):
    # GP inputs of the cluster priors: the policies' SVD loadings (seed §2.3: the 2-D descriptor
    # is an inadequate input space) or RTE's 2-D intact descriptor.
    features: Literal["descriptor", "svd"] = "svd"
    p0: float = Field(0.005, gt=0, lt=1)
    n0: int = Field(1000, ge=2)
    sweeps: int = Field(10, ge=1)
    burn_in: int = Field(2, ge=0)
    kernel: KernelConfig = KernelConfig(lengthscale=1.0)
    mle_restarts: int = Field(1, ge=0)
    # Free MLE drifts to length scales below the spacing of neighbouring policies, where the GP
    # explains anything and says nothing (seed §3.2): bound it. SVD loadings have unit RMS; for
    # the descriptor (metres) use about (0.05, 2.0).
    lengthscale_bounds: tuple[float, float] = (0.3, 30.0)
    signal_var_bounds: tuple[float, float] = (1e-5, 1.0)
    noise_var_bounds: tuple[float, float] = (1e-6, 0.1)
    coefficient_prior_scale: float = Field(2.0, gt=0)
    mle_max_experiences: int | None = Field(60, ge=1)
    schedule_cron: str = "0 * * * *"
    subclusters: SubclustersConfig = SubclustersConfig()
    finetune: FinetuneConfig = FinetuneConfig()

    @model_validator(mode="after")
    def _burn(self) -> ClusteringConfig:
        if self.burn_in >= self.sweeps:
            raise ValueError(
                f"burn_in ({self.burn_in}) must be smaller than sweeps ({self.sweeps})"
            )
        return self


def unfitted_option(method: str, clustering: ClusteringConfig) -> str | None:
    """The ``clustering`` key that must be on for ``method``'s model parts to be fitted (the
    fine-tuned basis, the sub-clusters, the mixture calibration), or None if they all are."""
    parts = method_spec(method).model_parts
    if ModelPart.FINETUNED in parts and not clustering.finetune.enabled:
        return "clustering.finetune.enabled"
    if parts - {ModelPart.FINETUNED} and not clustering.subclusters.enabled:
        return "clustering.subclusters.enabled"
    if ModelPart.CALIBRATION in parts and not clustering.subclusters.calibration:
        return "clustering.subclusters.calibration"
    return None


class EvaluationConfig(_Section):
    n_seen: int = Field(10, ge=0)
    novel: str | None = "conditions/novel.yaml"
    novel_seeds: int = Field(2, ge=1, description="test cases (seeds) per novel condition")
    methods: tuple[Method, ...] = Field(default_factory=default_methods)
    collab_fractions: tuple[float, ...] = (0.0, 0.25, 0.5, 1.0)
    intact_prior_weight: float = Field(0.05, ge=0, lt=1)
    bootstrap: int = Field(2000, ge=100)
    # Each case is run with this many planner seeds (same condition and targets for every
    # method: common random numbers); a case's metric is the mean over them.
    planner_seeds: int = Field(1, ge=1, le=20)
    # Reset-free chains over the whole repertoire per test condition (the oracle_rf prior).
    oracle_rf_chains: int = Field(2, ge=2, le=20)
    # The declared primary comparisons "a:b" (a - b in actions per target), reported with
    # Holm-adjusted p-values over their family (issue #22).
    primary: tuple[str, ...] = ()
    # The left-out test set: per seen situation a cluster model fitted without its experiences,
    # with which the fleet methods adapt on that situation's seen cases (issue #22).
    left_out: bool = False
    # Prediction error on a fixed probe set: this many policies per test case, the same for
    # every method, scored against the test robot's oracle table after 0, 5, 10 and 20 actions
    # (issue #22). Needs `oracle` among the methods (its table is the reference); 0: off.
    probe_policies: int = Field(32, ge=0)

    @model_validator(mode="after")
    def _primary(self) -> EvaluationConfig:
        for pair in self.primary:
            for m in Comparison.parse(pair, "evaluation.primary"):
                if m not in self.methods:
                    raise ValueError(
                        f"evaluation.primary {pair!r}: {m!r} is not in evaluation.methods"
                    )
        return self

    def primary_pairs(self) -> tuple[Comparison, ...]:
        return tuple(Comparison.parse(p) for p in self.primary)


#: Optional keys added after results were keyed on their configs: hashed only when set
#: (:meth:`ExperimentConfig.section_hash`), so a config without them keeps every stage key.
KEYED_WHEN_SET = (
    ("deployment_seed",),
    ("fleet", "robots_per_situation"),
    ("conditions", "library"),
)


class ExperimentConfig(_Section):
    name: str
    # The design-time stages (repertoire, simulated conditions, basis) draw from `seed`; the
    # deployment stages (fleet, re-clustering, evaluation) from `deployment_seed`, or `seed`
    # when it is not set (deployment_stage_seed). A robustness draw shares its base config's
    # design-time stages and has a deployment seed of its own.
    seed: int = 0
    deployment_seed: int | None = Field(None, ge=0)
    workers: int = Field(2, ge=1, le=256)
    sim: SimConfig = SimConfig()
    reality: RealityConfig = RealityConfig()
    repertoire: RepertoireConfig = RepertoireConfig()
    conditions: ConditionsConfig = ConditionsConfig()
    basis: BasisConfig = BasisConfig()
    rte: RTEConfig = RTEConfig()
    arena: ArenaConfig = ArenaConfig()
    mcts: MCTSSettings = MCTSSettings()
    fleet: FleetConfig = FleetConfig()
    clustering: ClusteringConfig = ClusteringConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    output_dir: str = "outputs"
    source: str = Field("", exclude=True, description="the file this config was read from")

    @model_validator(mode="after")
    def _library_is_covered(self) -> ExperimentConfig:
        c = self.conditions
        if c.library is None or c.distribution is None or c.sampling != "stratified":
            return self
        path = self.resolve(c.distribution)
        if not path.is_file():
            return self  # load_config names the missing file
        n = len(self.evaluation_distribution().conditions)
        if c.n_conditions < n:
            raise ValueError(
                f"conditions.n_conditions {c.n_conditions} < the {n} entries of the library and "
                f"{c.distribution}: stratified draws would skip some; set n_conditions >= {n}"
            )
        return self

    @model_validator(mode="after")
    def _variants_have_models(self) -> ExperimentConfig:
        used = [("evaluation.methods has", m) for m in self.evaluation.methods]
        if self.fleet.agent != AUTO_AGENT:
            used.append(("fleet.agent is", self.fleet.agent))
        if self.fleet.waves > 1:
            used.append(("fleet.wave_agent is", self.fleet.wave_agent))
        for where, method in used:
            option = unfitted_option(method, self.clustering)
            if option is not None:
                raise ValueError(f"{where} {method}: set {option}")
        return self

    @model_validator(mode="after")
    def _joint_damping_is_stable(self) -> ExperimentConfig:
        """A systematic joint damping above the simulator's stability bound (at the deployed
        robots' timestep and mass scale) is refused: every deployed robot would be clipped."""
        systematic = self.reality.systematic
        if "joint_damping" not in systematic:
            return self
        design = self.sim.settings()
        timestep = float(systematic.get("timestep", design.timestep))
        mass = design.mass_scale * float(systematic.get("mass_scale", 1.0))
        damping = float(systematic["joint_damping"])
        if not joint_damping_is_stable(damping, timestep, mass):
            bound = stable_joint_damping(damping, timestep, mass)
            raise ValueError(
                f"reality.systematic.joint_damping {damping:g} N m s/rad is above the "
                f"simulator's stability bound {bound:.6g} (JOINT_DAMPING_LIMIT "
                f"{JOINT_DAMPING_LIMIT:g} * mass_scale {mass:g} / timestep {timestep:.6g} s): "
                "lower it, or raise mass_scale or lower the timestep"
            )
        return self

    @property
    def deployment_stage_seed(self) -> int:
        """The seed of the deployment stages: the fleet's situations and robots (targets,
        planners, physics), the re-clustering, and the evaluation's test cases, targets, planner
        seeds, test robots and bootstrap. ``deployment_seed``, or ``seed`` when unset."""
        return self.seed if self.deployment_seed is None else self.deployment_seed

    def stage_dir(self, stage: str, *parts: str) -> Path:
        """``<output_dir>/<stage>/<parts...>``: where a stage writes its artifacts."""
        return Path(self.output_dir).joinpath(stage, *parts)

    def resolve(self, relative: str) -> Path:
        return (Path(self.source).parent / relative).resolve() if self.source else Path(relative)

    def evaluation_distribution(self) -> ConditionDistribution:
        """The distribution the simulated conditions are drawn from: the library's entries
        (drawn with the design-time seed), then the distribution file's."""
        c = self.conditions
        entries: tuple = ()
        if c.library is not None:
            entries += c.library.distribution(self.seed).conditions
        if c.distribution is not None:
            entries += load_distribution(self.resolve(c.distribution)).conditions
        return ConditionDistribution(conditions=entries)

    def world_distribution(self) -> ConditionDistribution:
        return load_distribution(self.resolve(self.fleet.world))

    def novel_conditions(self) -> list[ConditionSpec]:
        if not self.evaluation.novel:
            return []
        return load_condition_list(self.resolve(self.evaluation.novel))

    def section_hash(self, *sections: str) -> str:
        """Content hash of some sections (and the condition files they point to).

        A key of :data:`KEYED_WHEN_SET` left at None is hashed as absent: a config that does not
        set it hashes as it did before the key existed.
        """
        data = {s: self.model_dump(mode="json")[s] for s in sections}
        for section, *key in KEYED_WHEN_SET:
            if section not in data:
                continue
            if not key and data[section] is None:
                del data[section]
            elif key and isinstance(data[section], dict) and data[section].get(key[0]) is None:
                data[section].pop(key[0], None)
        for s, key in (("conditions", "distribution"), ("fleet", "world"), ("evaluation", "novel")):
            if s in sections and data[s].get(key):
                path = self.resolve(data[s][key])
                data[s][key + "_content"] = path.read_text() if path.is_file() else None
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment config, and the condition files it references."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigFileError(f"{path}: expected a mapping at the top level")
    try:
        cfg = ExperimentConfig.model_validate({**data, "source": str(Path(path).resolve())})
    except ValidationError as err:
        raise ConfigFileError(format_validation_error(path, err)) from None
    cfg.evaluation_distribution()
    world = cfg.world_distribution()
    cfg.novel_conditions()
    unknown = sorted(set(cfg.fleet.robots_per_situation or {}) - set(world.names))
    if unknown:
        raise ConfigFileError(
            f"{path}: fleet.robots_per_situation names {', '.join(unknown)}, not situations of "
            f"the fleet's world ({', '.join(world.names)})"
        )
    return cfg


class DrawRangesConfig(_Section):
    """The meta-distribution of deployments (:class:`clusterte.robustness.DrawRanges`)."""

    n_situations: int = Field(8, ge=2, le=32)
    compound_fraction: float = Field(0.5, ge=0.0, le=1.0)
    gap_scale: tuple[float, float] = (0.4, 1.6)
    factor_spread: float = Field(0.5, ge=0.0, lt=1.0)
    robots_per_situation: tuple[int, ...] = (3, 4, 6, 8)

    @model_validator(mode="after")
    def _ranges(self) -> DrawRangesConfig:
        self.ranges()  # the library's ValueError
        return self

    def ranges(self):
        from clusterte.robustness import DrawRanges

        return DrawRanges(**self.model_dump())


class DensityConfig(_Section):
    """The within-world dose-response of a robustness study (issue #30,
    :mod:`clusterte.density`): per draw the fleet methods ``methods`` re-fitted on the first
    ``levels[i]`` fleet robots of each situation and run on the draw's seen cases with
    ``planner_seeds`` planner draws each."""

    levels: tuple[int, ...] = (1, 2, 3, 4, 6)
    methods: tuple[FleetMethod, ...] = Field(min_length=1)
    planner_seeds: int = Field(1, ge=1, le=20)

    @model_validator(mode="after")
    def _levels(self) -> DensityConfig:
        if not self.levels or min(self.levels) < 1 or len(set(self.levels)) != len(self.levels):
            raise ValueError(f"density.levels must be distinct counts >= 1; got {self.levels}")
        if not self.methods:
            raise ValueError("density.methods: name at least one fleet method")
        return self


class RobustnessConfig(_Section):
    """A study over a family of drawn deployments (issue #23, ``configs/robustness.yaml``).

    ``base`` is an experiment config (relative to this file): its design-time stages
    (repertoire, simulated conditions, basis) are shared by every draw, and every section the
    draws do not change. Each draw replaces the fleet's world, ``reality.systematic``,
    ``fleet.n_robots`` and ``fleet.robots_per_situation`` (each situation's count) and sets a
    ``deployment_seed`` of its own (:func:`clusterte.robustness.draw_deployment`, seeded by
    ``seed`` and the draw's index; the base's ``seed`` stays, for the design-time stages);
    ``fleet``, ``evaluation`` and ``clustering`` here override the base's keys for every draw
    (``clustering`` key by key into its subsections, e.g. ``{finetune: {enabled: false}}``: the
    §5 extensions no draw's method reads need not be fitted in every draw). ``comparisons``
    ("a:b") are each draw's primary family and what is pooled (Holm over them).
    """

    name: str
    base: str
    seed: int = 0
    draws: int = Field(6, ge=1, le=100)
    ranges: DrawRangesConfig = DrawRangesConfig()
    fleet: dict = {}
    evaluation: dict = {}
    clustering: dict = {}
    comparisons: tuple[str, ...] = (f"{HEADLINE}:{REFERENCE}", f"{CONTROL}:{REFERENCE}")
    #: The within-world dose-response (None: not run).
    density: DensityConfig | None = None
    source: str = Field("", exclude=True, description="the file this config was read from")

    @model_validator(mode="after")
    def _comparisons(self) -> RobustnessConfig:
        for pair in self.comparisons:
            Comparison.parse(pair, "comparisons")
        control = f"{CONTROL}:{REFERENCE}"
        if control not in self.comparisons:
            raise ValueError(f"comparisons must include {control!r} (the positive control)")
        return self

    def base_path(self) -> Path:
        return (Path(self.source).parent / self.base).resolve() if self.source else Path(self.base)

    def comparison_pairs(self) -> tuple[Comparison, ...]:
        return tuple(Comparison.parse(p) for p in self.comparisons)


def load_robustness_config(path: str | Path) -> RobustnessConfig:
    """Read and validate a robustness config and the base experiment config it names (with
    every draw's evaluation overrides applied, so a wrong method fails here, not mid-study)."""
    from clusterte.robustness import apply_overrides

    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigFileError(f"{path}: expected a mapping at the top level")
    try:
        cfg = RobustnessConfig.model_validate({**data, "source": str(Path(path).resolve())})
    except ValidationError as err:
        raise ConfigFileError(format_validation_error(path, err)) from None
    base = cfg.base_path()
    if not base.is_file():
        raise ConfigFileError(f"{path}: base config {cfg.base!r} not found (looked at {base})")
    base_cfg = load_config(base)
    methods = cfg.evaluation.get("methods", base_cfg.evaluation.methods)
    for a, b in cfg.comparison_pairs():
        for m in (a, b):
            if m not in methods:
                raise ConfigFileError(
                    f"{path}: comparison {a}:{b}: {m!r} is not among the draws' evaluation "
                    f"methods ({', '.join(methods)})"
                )
    try:
        draw_cfg = ExperimentConfig.model_validate(
            apply_overrides(
                base_cfg.model_dump(mode="json"),
                cfg.fleet,
                {**cfg.evaluation, "primary": list(cfg.comparisons)},
                cfg.clustering,
            )
        )
    except ValidationError as err:
        raise ConfigFileError(format_validation_error(path, err)) from None
    for m in cfg.density.methods if cfg.density else ():
        option = unfitted_option(m, draw_cfg.clustering)
        if option is not None:
            raise ConfigFileError(
                f"{path}: density.methods has {m}: set {option} (in this file's clustering "
                f"override or in {base})"
            )
    return cfg
