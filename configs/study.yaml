# The study of issue #13 (`make study`): quick's robot, repertoire, simulated conditions and
# reality gap (so a clone that ran `make run` reuses its first three stages), a larger fleet
# deployed in 4 waves, and enough test cases for the effects in play. At most 90 minutes on 2
# cores. n from a power analysis on quick's measured paired spread (commit 3c56d09, 2 planner
# seeds per case): sd of proposed - rte 1.18 actions per target, so n = 48 detects 0.49 with
# 80 % power (paired t, alpha 0.05); the oracle's effect on quick was 0.91.
name: study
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
  systematic: {mass_scale: 1.15, joint_damping: 0.025, servo_gain_scale: 0.8, actuation_delay: 2, link_friction_scale: 0.8, restitution: 0.1, contact_stiffness: 10000.0, contact_damping: 150.0}
  jitter: {mass_scale: 0.03, joint_damping: 0.003, servo_gain_scale: 0.05, actuation_delay: 0.5, link_friction_scale: 0.1, contact_stiffness: 2000.0}
  odometry_noise: [0.01, 0.01, 0.02]
# 96 robots in 4 waves of 24: wave 1 adapts with RTE, waves 2-4 with the headline fleet method,
# on the model re-clustered after the wave before (the collaborative-learning curve over time).
# proposed_hybrid since issue #30: over 12 drawn worlds at 2820fe4 it tied proposed_sub (-0.00
# actions per target) with a steadier gap closure (0.45 to 0.73 per draw against 0.30 to 0.83),
# and on this study's left-out set (the fleet never met the situation) it lost 0.07 to
# sim_mixture where proposed_sub lost 0.36 (exploration at 5f99389, the cached left-out models).
fleet: {world: conditions/world.yaml, n_robots: 96, batch_size: 8, agent: rte, waves: 4, wave_agent: proposed_hybrid}
# The seed's §5 extensions (issue #16), each its own method row: sub-clusters (a second DP) and
# the SVD basis fine-tuned on the fleet's outcomes.
clustering: {sweeps: 8, burn_in: 2, subclusters: {enabled: true}, finetune: {enabled: true}}
evaluation:
  n_seen: 48
  novel: conditions/novel.yaml
  novel_seeds: 3
  # Trimmed from [0, 0.25, 0.5, 0.75, 1] when issue #22's rows and left-out set joined (the
  # issue's rule: archive fractions or novel seeds, never the 48 seen cases), to stay in 90 min.
  collab_fractions: [0.0, 0.5, 1.0]
  planner_seeds: 2
  # The attribution rows of issue #22 after the oracle: fleet baselines without clustering
  # (fleet_pooled), without grouping (fleet_experiences), with the hidden labels (proposed_truth),
  # hard selection (proposed_select) and the fixed-mean priors with fleet-fitted kernels.
  # proposed_ft (the fine-tuned basis without sub-clusters) left for proposed_hybrid (issue #30:
  # the study's 90 minutes); proposed_ft_sub keeps the fine-tuned basis in the table.
  methods: [rte, aprol, sim_mixture, proposed, proposed_sub, proposed_hybrid, proposed_ft_sub, oracle, rte_fleet, sim_mixture_fleet, fleet_pooled, fleet_experiences, proposed_select, proposed_truth]
  # Declared before the run (issue #22): Holm-adjusted over this family, beside the raw p.
  # Issue #30 made proposed_hybrid the headline: its comparisons replace proposed's but one.
  primary: ["proposed_hybrid:sim_mixture", "proposed_hybrid:rte", "proposed_hybrid:fleet_pooled", "proposed_hybrid:fleet_experiences", "proposed:sim_mixture"]
  # Per seen situation a model fitted without its experiences: the fleet methods on a situation
  # the fleet never met (test set left_out).
  left_out: true
