# The robustness study of issue #23 (`make robustness`): quick's design-time stages (a clone that
# ran `make run` reuses its repertoire, simulated conditions and basis) and a family of drawn
# deployments. Each draw: a fleet world of 8 situations (the intact robot and 7 composed at
# random from the damage, terrain and load families, singles and compounds, with jitter), a
# systematic reality gap (every factor's offset from the design g * u times quick's, g uniform
# in [0.4, 1.6], u in [0.5, 1.5] per factor: milder and harsher than quick's), a fleet robot
# count for each situation (3, 4, 6 or 8, drawn per situation: fleet density varies within a
# world, and the fleet has exactly these counts) and a deployment seed of its own (issue #30:
# its fleet robots, test cases, targets, planner seeds and jitter; the design-time stages keep
# quick's seed), then its own fleet, re-clustering and evaluation. The draws' seeds follow
# from `seed` here; their specs are saved with the results (outputs/robustness/<key>/draw-<k>/,
# summary.json "draws", each with its deployment seed).
#
# Seen cases per draw from a power analysis of the pooled effect (not per draw): quick's paired
# sd of proposed_sub - rte is about 1.2 actions per target, so 12 draws x 16 cases = 192 pairs
# detect a pooled 0.25 with 80 % power without heterogeneity (paired t, alpha 0.05); each draw
# alone detects about 0.9, its positive control included (quick's oracle - rte: about 1).
name: robustness
base: quick.yaml
seed: 2300
draws: 12
ranges:
  n_situations: 8
  compound_fraction: 0.5
  gap_scale: [0.4, 1.6]
  factor_spread: 0.5
  robots_per_situation: [3, 4, 6, 8]
fleet: {waves: 1, batch_size: 8}
# quick fits the fine-tuned basis (proposed_ft) and the mixture calibration (proposed_temper,
# proposed_cal) with its clusters; no draw's method reads either, and they were most of a
# draw's single-core re-clustering (measured on quick's fleet: the whole stage 2:05, of which
# the fine-tuned basis's Gibbs run 31 s and the calibration's replay 62 s; the sub-clusters 1 s).
# The draws' models are otherwise the same.
clustering: {finetune: {enabled: false}, subclusters: {calibration: false}}
# One planner seed per case (issue #30's <= 100 min for 12 draws): the power analysis above
# counts cases, not planner draws, and a second seed was half of a draw's time.
evaluation:
  n_seen: 16
  novel: null
  collab_fractions: [1.0]
  planner_seeds: 1
  # proposed_hybrid, the headline since issue #30 (proposed_sub falling back to the simulated
  # mixture instead of the intact prior; it tied proposed_sub on all 12 draws at 2820fe4, -0.00,
  # and lost less to sim_mixture where the fleet never met the situation: the study's left-out
  # set); proposed_sub stays as its variant. proposed_temper and proposed_cal (issue #30: the
  # calibrated between-robot variance, temper, CRP weights) left the rows after tying or losing
  # (+0.02, +0.10; kept in docs/results/robustness-variants-2820fe4-*, README "Results on the
  # fair simulated library").
  methods: [rte, sim_mixture, proposed, proposed_sub, proposed_hybrid, fleet_pooled, oracle]
# The within-world dose-response (issue #30, clusterte.density): per draw the fleet methods
# re-fitted on the first n fleet robots of each situation (nested; a situation with fewer keeps
# all) and run on the draw's seen cases with its test robots, targets and planner seeds. Each
# level costs a model fit with only the parts its methods read (the sub-clusters: 15-60 s) and
# 16 episodes (about 20 s) per method and draw on 2 cores; the issue's 1, 2, 3, 4, 6 would add
# about 4 min to a draw, so three levels, and the default fleet method only (proposed_cal tied
# proposed_sub at every level over 9 draws at 6e80380).
density:
  levels: [1, 2, 4]
  methods: [proposed_hybrid]
  planner_seeds: 1
# Each draw's primary family (Holm within the draw) and what is pooled over draws.
comparisons:
  - "oracle:rte"
  - "proposed_hybrid:rte"
  - "proposed_hybrid:sim_mixture"
  - "proposed_hybrid:proposed_sub"
  - "proposed_sub:rte"
  - "proposed_sub:sim_mixture"
  - "proposed:rte"
  - "fleet_pooled:rte"
  - "sim_mixture:rte"
  - "proposed_hybrid:fleet_pooled"
