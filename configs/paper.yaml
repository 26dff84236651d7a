# Seed scale (seed §3.4): 2000 niches, 64 evaluation conditions, hundreds of fleet robots.
# Days of CPU on 2 cores; meant for a Dask cluster (`clusterte run configs/paper.yaml --runner dask --address ...`).
name: paper
seed: 0
workers: 2
sim: {timestep: 0.004166666666666667, solver_iterations: 50}
repertoire:
  niches: 2000
  initial_random: 1000
  batch_size: 200
  batches: 1000
  descriptor_bounds: [[-1.5, 1.5], [-1.5, 1.5]]  # the anchor's own archives: |x|, |y| <= 1.5 m
  checkpoint_every: 20
  cvt_samples: 100000
conditions: {distribution: conditions/evaluation.yaml, n_conditions: 64, n_heldout: 16}
basis: {explained_variance: 0.95}
# Scaled with the anchor robot's full reach (median walk 0.84 m per action, 1.75x the legacy
# robot's 0.48 m): the arena, target distances, RTE's length scale and the prior variances.
arena: {bounds: [-3.5, 3.5, -3.5, 3.5], n_targets: 10, max_actions_per_target: 20, target_min_distance: 0.9}
rte: {kernel: {kind: se, lengthscale: 0.18, signal_var: [0.03, 0.03, 0.1]}}
mcts: {iterations: 1000, max_depth: 10}
fleet: {world: conditions/world.yaml, n_robots: 500, batch_size: 20, agent: auto}
clustering: {sweeps: 30, burn_in: 5}
evaluation: {n_seen: 50, novel: conditions/novel.yaml}
