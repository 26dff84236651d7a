# The reality-gap ablation of issue #22 (`make ablation`): the study with no systematic reality
# gap (jitter and odometry only), so the README can say how much of each fleet method's gain is
# the shift that every deployed robot shares; its primary comparisons are declared below.
# Otherwise the study of issue #13 (`make study`): quick's robot, repertoire, simulated conditions and
# reality gap (so a clone that ran `make run` reuses its first three stages), a larger fleet
# deployed in 4 waves, and enough test cases for the effects in play. At most 90 minutes on 2
# cores. n from a power analysis on quick's measured paired spread (commit 3c56d09, 2 planner
# seeds per case): sd of proposed - rte 1.18 actions per target, so n = 48 detects 0.49 with
# 80 % power (paired t, alpha 0.05); the oracle's effect on quick was 0.91.
name: ablation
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
  random_search: true  # the QD reference (quick skips it: issue #29)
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
  systematic: {}
  # the study's jitter, but for contact stiffness (it jitters around a systematic soft contact)
  jitter: {mass_scale: 0.03, joint_damping: 0.003, servo_gain_scale: 0.05, actuation_delay: 0.5, link_friction_scale: 0.1}
  odometry_noise: [0.01, 0.01, 0.02]
# 96 robots in 4 waves of 24: wave 1 adapts with RTE, waves 2-4 with the best fleet method
# measured, on the model re-clustered after the wave before (the collaborative-learning curve
# over time): the headline, proposed_hybrid (issue #30: it ties proposed_sub on 12 drawn worlds
# and does not lose to the simulated library where the fleet never met the situation).
fleet: {world: conditions/world.yaml, n_robots: 96, batch_size: 8, agent: rte, waves: 4, wave_agent: proposed_hybrid}
# The seed's §5 extensions (issue #16), each its own method row: sub-clusters (a second DP) and
# the SVD basis fine-tuned on the fleet's outcomes.
clustering: {sweeps: 8, burn_in: 2, subclusters: {enabled: true}, finetune: {enabled: true}}
# The study's 48 seen cases and planner seeds; no novel set and no collaborative curve (the
# question is the seen situations' gain without the shared shift; 60 minutes at most).
evaluation:
  n_seen: 48
  novel: null
  collab_fractions: [1.0]
  planner_seeds: 2
  methods: [rte, rte_fleet, sim_mixture, sim_mixture_fleet, fleet_pooled, proposed, proposed_hybrid, oracle]
  primary: ["proposed_hybrid:sim_mixture", "proposed_hybrid:rte", "proposed_hybrid:fleet_pooled", "proposed:sim_mixture"]
