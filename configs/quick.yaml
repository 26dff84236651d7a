# README default: the whole pipeline in under 20 minutes on 2 cores.
name: quick
seed: 0
workers: 2
# 1/120 s with 30 solver iterations: 2.5x faster than the 1/240 s reference, correlation dx 0.92,
# dy 0.83 on 200 random policies (benchmarks/sim.py); the library default is 1/240 s, 20 iterations.
sim: {timestep: 0.008333333333333333, solver_iterations: 30}
repertoire:
  niches: 400
  initial_random: 256
  batch_size: 64
  batches: 40
  descriptor_bounds: [[-0.4, 0.4], [-0.4, 0.4]]  # measured reach: |dx|, |dy| <= 0.44 m after 2048 evaluations
  checkpoint_every: 4
conditions: {distribution: conditions/evaluation.yaml, n_conditions: 15, n_heldout: 4}
basis: {explained_variance: 0.9}
arena: {bounds: [-1.5, 1.5, -1.5, 1.5], n_targets: 4, max_actions_per_target: 8}
mcts: {iterations: 200, max_depth: 5}
fleet: {world: conditions/world.yaml, n_robots: 42, batch_size: 7, agent: rte}
clustering: {sweeps: 8, burn_in: 2}
evaluation: {n_seen: 20, novel: conditions/novel.yaml, collab_fractions: [0.0, 0.5, 1.0]}
