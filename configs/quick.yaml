# README default: the whole pipeline in about 12 minutes on our 2 cores (25 on a machine half as fast).
name: quick
seed: 0
workers: 2
# 1/120 s with 50 solver iterations: the fastest setting agreeing with the 1/240 s, 50-iteration
# reference at r >= 0.95 in dx and dy with the anchor's robot (0.973 / 0.969 on 100 random
# policies, 1.96x faster; docs/anchor.md §4; 30 iterations: 0.959 / 0.924 at 2.5x).
sim: {timestep: 0.008333333333333333, solver_iterations: 50}
repertoire:
  niches: 400
  initial_random: 256
  batch_size: 64
  batches: 40
  # Measured reach at this budget: |dx|, |dy| <= 0.49 m after 2816 evaluations (a +/- 1.3 m
  # archive kept 54 elites, 13.5 % coverage); the anchor robot's full repertoire reaches 1.23 m.
  descriptor_bounds: [[-0.5, 0.5], [-0.5, 0.5]]
  checkpoint_every: 4
# The simulated library (issue #30): sampled from the deployment families, not typed by hand
# (clusterte.sim.families): missing, blocked and shortened on each of the six legs, weak motors,
# ice, a payload, and each damage kind with ice and with a payload (on drawn legs), 29 entries,
# each drawn once (jittered) with the design-time seed. Every prior's noise: the reset-free
# spread of 12 policies over 3 chains per condition.
conditions: {distribution: null, library: {}, n_conditions: 29, n_heldout: 4, noise_chains: 3, noise_policies: 12}
basis: {explained_variance: 0.9}
arena: {bounds: [-1.5, 1.5, -1.5, 1.5], n_targets: 4, max_actions_per_target: 8}
mcts: {iterations: 200, max_depth: 5}
# Deployed robots differ from the design simulator (issue #13, benchmarks/reality_gap.py): every
# fleet robot and every test robot, never MAP-Elites, the simulated conditions, the basis or the
# simulated priors. The proposed reality's finer physics (1/480 s, 100 iterations) is left out:
# it would make each deployed robot's rollout about 5x dearer than quick's 20 minutes allow.
reality:
  systematic: {mass_scale: 1.15, joint_damping: 0.025, servo_gain_scale: 0.8, actuation_delay: 2, link_friction_scale: 0.8, restitution: 0.1, contact_stiffness: 10000.0, contact_damping: 150.0}
  jitter: {mass_scale: 0.03, joint_damping: 0.003, servo_gain_scale: 0.05, actuation_delay: 0.5, link_friction_scale: 0.1, contact_stiffness: 2000.0}
  odometry_noise: [0.01, 0.01, 0.02]
fleet: {world: conditions/world.yaml, n_robots: 42, batch_size: 7, agent: rte}
# The seed's §5 extensions (issue #16): proposed_sub and proposed_ft here, and both together in
# the study config.
clustering: {sweeps: 8, burn_in: 2, subclusters: {enabled: true}, finetune: {enabled: true}}
# The default run a newcomer waits for (issue #29: make run <= 25 min on a 2-core machine whose
# rollouts are half as fast as ours): the positive control (oracle - rte) and the three declared
# primary comparisons on 12 seen cases, one planner seed each, the six methods they need and the
# collaborative-learning curve's two ends. Measured at 46 min on such a machine with 16 cases x
# 2 seeds, 4 novel cases, aprol, proposed_ft and a 0.5 archive fraction: the evaluation was 27
# of the 46 (the oracle tables 10), the random-search baseline 4. What only the study
# (`make study`) shows: aprol, proposed_ft, the novel conditions, the attribution rows and
# the power to separate the fleet methods (48 cases x 2 seeds). Each deployed robot's oracle
# table is its own under the reality's per-robot jitter; oracle_rf is left to paper.yaml.
evaluation:
  n_seen: 12
  novel: null
  collab_fractions: [0.0, 1.0]
  planner_seeds: 1
  # fleet_pooled (issue #22): one prior fitted to all fleet experiences, no clustering.
  # proposed_sub: the headline's fleet part alone (no simulated fallback), a variant row.
  methods: [rte, sim_mixture, proposed, proposed_sub, proposed_hybrid, oracle, fleet_pooled]
  # The headline fleet method (proposed_hybrid since issue #30) against each baseline.
  primary: ["proposed_hybrid:rte", "proposed_hybrid:sim_mixture", "proposed_hybrid:fleet_pooled"]
