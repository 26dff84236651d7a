"""clusterte: hexapod repertoires (MAP-Elites), RTE adaptation (GP + MCTS) and
Dirichlet-process clustering of a robot fleet's experiences.

Pure numpy / scipy / pandas library (no Prefect or MLflow imports); the pipeline that uses
it lives in ``tasks/`` and ``flows/``. Subpackages and modules:

* :mod:`clusterte.sim` -- the PyBullet hexapod, its controller and damage conditions.
* :mod:`clusterte.qd` -- the repertoire (MAP-Elites over the final (dx, dy)).
* :mod:`clusterte.basis` -- the SVD basis of the simulated outcome shifts.
* :mod:`clusterte.gp` -- Gaussian processes over the repertoire, kernel fits.
* :mod:`clusterte.priors` -- cluster GP priors and the saved cluster model.
* :mod:`clusterte.dp` -- the Dirichlet-process Gibbs sampler.
* :mod:`clusterte.adapt` -- agents, the MCTS planner, the arena episode.
* :mod:`clusterte.report` -- metrics, statistics, tables and plots of the evaluation.

Data contracts between modules: ``docs/interfaces.md``.
"""
