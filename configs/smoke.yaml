# CI: the whole pipeline in under 3 minutes.
name: smoke
seed: 0
workers: 2
sim: {timestep: 0.01, solver_iterations: 10, policy_duration: 1.5, settle_duration: 0.5}
repertoire:
  niches: 24
  initial_random: 48
  batch_size: 16
  batches: 3
  descriptor_bounds: [[-0.3, 0.3], [-0.3, 0.3]]
  checkpoint_every: 1
  cvt_samples: 2000
conditions: {distribution: conditions/evaluation.yaml, n_conditions: 3, n_heldout: 1, noise_chains: 2, noise_policies: 4}
basis: {rank: 2}
arena: {bounds: [-1.0, 1.0, -1.0, 1.0], n_targets: 1, max_actions_per_target: 3, target_min_distance: 0.3}
mcts: {iterations: 30, max_depth: 3}
# A reality gap (cheap factors only) so the end-to-end tests run deployed robots.
reality:
  systematic: {servo_gain_scale: 0.8, actuation_delay: 2, link_friction_scale: 0.8}
  jitter: {servo_gain_scale: 0.05}
  odometry_noise: [0.01, 0.01, 0.02]
fleet: {world: conditions/world.yaml, n_robots: 6, batch_size: 3, agent: rte}
# Both seed §5 extensions, so every code path of proposed_sub / _hybrid / _ft / _ft_sub runs end
# to end.
clustering: {sweeps: 3, burn_in: 1, subclusters: {enabled: true}, finetune: {enabled: true}}
evaluation: {n_seen: 2, novel: conditions/novel.yaml, methods: [rte, proposed, proposed_sub, proposed_hybrid, proposed_cal, proposed_ft, proposed_ft_sub, oracle, oracle_rf], collab_fractions: [0.0, 1.0], bootstrap: 200, planner_seeds: 2}
output_dir: outputs
