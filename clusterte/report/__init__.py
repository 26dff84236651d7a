"""Evaluation report: per-episode metrics, paired statistics, tables and plots.

Input is the *actions* frame: one row per executed action (see
:func:`clusterte.adapt.episode.run_episode`) plus the tags ``method``, ``test_set``,
``condition``, ``case``, ``fleet_fraction`` and ``replicate`` (older frames lack ``replicate``:
it is then ``"0"``; and may lack ``pred_sd_dyaw``: then there is no dyaw calibration).

Rules decided here (and relied on by the tests):

* An **episode** is one ``(test_set, method, case, fleet_fraction, replicate)``.  ``test_set``
  is part of the key because the reference runs (intact robot, intact prior, method
  ``no_adapt``) share their case id with the test case they belong to, so ``(method, case,
  fleet_fraction)`` alone would merge the reference episode into the damaged ``no_adapt``
  episode of that case.  A **replicate** is the same case run again with another planner seed
  (every method with the same condition and targets).
* A **case row** (:func:`case_metrics`) is the mean over a case's replicates of every numeric
  metric (NaN skipped), with ``n_replicates``.  Replicates are not independent cases: the
  statistics (:func:`summarize`, :func:`paired_test`, :func:`by_condition`) take case rows and
  raise on several rows per case; pairing is by case.
* **Actions per target**: a reached target costs the number of actions spent on it; a missed
  target, and a target the episode never started, costs the full budget ``max_actions``.
  **Actions per reached target**: the mean over the reached targets only (NaN if none);
  **miss rate** = 1 - success rate.
* **Observed actions** are those with ``valid`` true *or* ``flipped`` true: a flip is a measured
  displacement (data), only a non-finite rollout is not.  The **prediction error** is the
  Euclidean error of ``(pred_dx, pred_dy)`` against ``(dx, dy)`` over the observed actions with
  finite numbers; NaN when an episode has none.  :func:`calibration` uses the same actions.
* **Capability recovered**: an episode's (or case's) progress per action divided by the mean
  progress per action of the reference rows on the same case (works on either level).  NaN
  when the case has no reference or the reference's progress is not positive (the ratio would
  be meaningless).  Not clipped: it can exceed 1 or be negative.  Reference rows themselves get
  NaN (not a comparison).
* **Positive controls**: each oracle (a registered method with an ``oracle`` table) is paired against
  ``rte``; a comparison of priors means something only where the oracle significantly beats
  ``rte``.  ``detectable_difference`` in every paired test says what the study could resolve.
* **Main comparison**: only rows whose ``fleet_fraction`` equals the largest fraction present
  (normally 1.0) enter :func:`summarize`, :func:`paired_test`, :func:`by_condition`,
  :func:`calibration`, the per-index errors and the plots except :func:`plot_collab_curve`;
  the other fractions only feed the collaboration curve.
* **Summary means** ignore NaN values; ``n`` is the number of cases, ``<metric>_n`` the
  number of finite values behind that metric's mean.

Everything here is pure (no tracking/orchestration imports); plot functions return figures and
leave saving to the caller.  Nothing here assumes a target radius: :func:`plot_paths` takes it
from the caller (``target_radius=``, default 0.25).

Layout (private modules; use ``from clusterte import report`` and ``report.<name>``):

* ``_metrics``: :func:`episode_metrics`, :func:`case_metrics`, :func:`capability_recovered`,
  :func:`by_condition`, :func:`calibration`, :func:`calibration_summary`,
  :func:`prediction_error_by_index`, :func:`main_fraction` and the frame's conventions.
* ``_stats``: :func:`bootstrap_ci`, :func:`detectable_difference`, :func:`paired_test`,
  :func:`summarize`.
* ``_tables``: :func:`markdown_table`.
* ``_robustness``: :func:`robustness_results_markdown` (the robustness study's results.md:
  :func:`robustness_markdown` and :func:`robustness_diagnostics_markdown`; issue #31).
* ``_plots``: ``plot_*``.
* ``_diagnostics``: :func:`situation_diagnostics` (why a fleet prior falls short of the oracle,
  per situation: fleet coverage, gap closure, prior error, mixture weights; issue #23).
"""

from clusterte.report._diagnostics import WEIGHT_STEPS, situation_diagnostics
from clusterte.report._metrics import (
    CALIBRATION_COLUMNS,
    CALIBRATION_DIMS,
    CASE_KEYS,
    CONDITION_METRICS,
    EPISODE_COLUMNS,
    EPISODE_KEYS,
    METHOD_ORDER,
    by_condition,
    calibration,
    calibration_summary,
    capability_recovered,
    case_metrics,
    episode_metrics,
    main_fraction,
    prediction_error_by_index,
    probe_columns,
    robot_metrics,
)
from clusterte.report._plots import (
    plot_by_condition,
    plot_cluster_weights,
    plot_collab_curve,
    plot_contingency,
    plot_forest,
    plot_gap_closure,
    plot_gibbs_trace,
    plot_learning_curves,
    plot_method_means,
    plot_paths,
    plot_prediction_error,
    plot_subclusters,
    plot_wave_curve,
)
from clusterte.report._robustness import (
    ROBOT_BINS,
    robustness_diagnostics_markdown,
    robustness_markdown,
    robustness_results_markdown,
)
from clusterte.report._stats import (
    ATTRIBUTION_REFERENCES,
    CONTROL_METRICS,
    HIGHER_IS_BETTER,
    LOWER_IS_BETTER,
    SUMMARY_METRICS,
    TEST_METRICS,
    VARIANT_METRICS,
    bootstrap_ci,
    detectable_difference,
    holm,
    paired_test,
    summarize,
)
from clusterte.report._tables import markdown_table

__all__ = [
    "WEIGHT_STEPS",
    "ATTRIBUTION_REFERENCES",
    "CALIBRATION_COLUMNS",
    "CALIBRATION_DIMS",
    "CASE_KEYS",
    "CONDITION_METRICS",
    "CONTROL_METRICS",
    "EPISODE_COLUMNS",
    "EPISODE_KEYS",
    "HIGHER_IS_BETTER",
    "LOWER_IS_BETTER",
    "METHOD_ORDER",
    "SUMMARY_METRICS",
    "TEST_METRICS",
    "VARIANT_METRICS",
    "bootstrap_ci",
    "holm",
    "by_condition",
    "calibration",
    "calibration_summary",
    "capability_recovered",
    "case_metrics",
    "detectable_difference",
    "episode_metrics",
    "main_fraction",
    "markdown_table",
    "paired_test",
    "plot_by_condition",
    "plot_cluster_weights",
    "plot_collab_curve",
    "plot_contingency",
    "plot_gibbs_trace",
    "plot_subclusters",
    "plot_learning_curves",
    "plot_forest",
    "plot_gap_closure",
    "plot_method_means",
    "plot_paths",
    "plot_prediction_error",
    "plot_wave_curve",
    "prediction_error_by_index",
    "probe_columns",
    "robot_metrics",
    "ROBOT_BINS",
    "robustness_diagnostics_markdown",
    "robustness_markdown",
    "robustness_results_markdown",
    "situation_diagnostics",
    "summarize",
]
