"""Evaluation report: per-episode metrics, paired statistics, tables and plots.

Input is the *actions* frame: one row per executed action (see
:func:`clusterte.adapt.episode.run_episode`) plus the tags ``method``, ``test_set``,
``condition``, ``case`` and ``fleet_fraction``.

Rules decided here (and relied on by the tests):

* An **episode** is one ``(test_set, method, case, fleet_fraction)``.  ``test_set`` is part of
  the key because the reference runs (intact robot, intact prior, method ``no_adapt``) share
  their case id with the test case they belong to, so ``(method, case, fleet_fraction)`` alone
  would merge the reference episode into the damaged ``no_adapt`` episode of that case.
* **Actions per target**: a reached target costs the number of actions spent on it; a missed
  target, and a target the episode never started, costs the full budget ``max_actions``.
* **Prediction error**: Euclidean error of ``(pred_dx, pred_dy)`` against ``(dx, dy)`` over the
  actions with ``valid`` true (and finite numbers); NaN when an episode has none.
* **Capability recovered**: an episode's progress per action divided by the progress per action
  of the reference episode on the same case.  NaN when the case has no reference episode or
  the reference's progress is not positive (the ratio would be meaningless).  Not clipped: it
  can exceed 1 or be negative.  Reference episodes themselves get NaN (not a comparison).
* **Main comparison**: only episodes whose ``fleet_fraction`` equals the largest fraction present
  (normally 1.0) enter :func:`summarize`, :func:`paired_test`, the per-index errors and the
  plots except :func:`plot_collab_curve`; the other fractions only feed the collaboration curve.
* **Summary means** ignore NaN values; ``n`` is the number of episodes, ``<metric>_n`` the
  number of finite values behind that metric's mean.

Everything here is pure (no tracking/orchestration imports); plot functions return figures and
leave saving to the caller.  Nothing here assumes a target radius: :func:`plot_paths` takes it
from the caller (``target_radius=``, default 0.25).

Layout (private modules; use ``from clusterte import report`` and ``report.<name>``):

* ``_metrics``: :func:`episode_metrics`, :func:`capability_recovered`,
  :func:`prediction_error_by_index`, :func:`main_fraction` and the frame's conventions.
* ``_stats``: :func:`bootstrap_ci`, :func:`paired_test`, :func:`summarize`.
* ``_tables``: :func:`markdown_table`.
* ``_plots``: ``plot_*``.
"""

from clusterte.report._metrics import (
    EPISODE_COLUMNS,
    EPISODE_KEYS,
    METHOD_ORDER,
    capability_recovered,
    episode_metrics,
    main_fraction,
    prediction_error_by_index,
)
from clusterte.report._plots import (
    plot_cluster_weights,
    plot_collab_curve,
    plot_learning_curves,
    plot_paths,
    plot_prediction_error,
)
from clusterte.report._stats import (
    HIGHER_IS_BETTER,
    LOWER_IS_BETTER,
    SUMMARY_METRICS,
    TEST_METRICS,
    bootstrap_ci,
    paired_test,
    summarize,
)
from clusterte.report._tables import markdown_table

__all__ = [
    "EPISODE_COLUMNS",
    "EPISODE_KEYS",
    "HIGHER_IS_BETTER",
    "LOWER_IS_BETTER",
    "METHOD_ORDER",
    "SUMMARY_METRICS",
    "TEST_METRICS",
    "bootstrap_ci",
    "capability_recovered",
    "episode_metrics",
    "main_fraction",
    "markdown_table",
    "paired_test",
    "plot_cluster_weights",
    "plot_collab_curve",
    "plot_learning_curves",
    "plot_paths",
    "plot_prediction_error",
    "prediction_error_by_index",
    "summarize",
]
