# The fleet's hidden situations: each robot draws one (weight) and a jittered copy of it.
# Only evaluation code may read which situation a robot was in.
#
# Single situations (each close to one simulated condition of evaluation.yaml) and compound
# ones (a damage together with a terrain or load change) that no single simulated condition
# holds: the seed's parametric prior (intact + regression on the SVD basis) can represent a
# compound, a mixture of single simulated conditions cannot (issue #13). Slopes are left out:
# on a slope a policy's outcome depends on the heading, which no per-policy prior holds
# (README, "Slopes are reported apart"); the novel weak_downhill case keeps one in the test.
conditions:
  - spec: {name: intact}
  - spec: {name: missing_front_left, missing_legs: [2]}
  - spec: {name: blocked_middle_left, blocked_legs: [1]}
  - spec: {name: ice, friction: 0.2}
    jitter: {friction: 0.04}
  - spec: {name: heavy_offset_payload, payload: {mass: 1.5, offset: [-0.08, 0.06]}}
    jitter: {payload_mass: 0.2, payload_offset: 0.01}
  - spec: {name: missing_front_left_on_ice, missing_legs: [2], friction: 0.25}
    jitter: {friction: 0.04}
  - spec: {name: blocked_with_payload, blocked_legs: [1], payload: {mass: 1.5, offset: [-0.08, 0.06]}}
    jitter: {payload_mass: 0.2, payload_offset: 0.01}
  - spec: {name: weak_motors_on_ice, motor_strength: 0.1, friction: 0.3}
    jitter: {motor_strength: 0.02, friction: 0.05}
