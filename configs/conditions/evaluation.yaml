# Distribution of simulated evaluation conditions (DESIGN.md §3): sampled with the experiment
# seed into M conditions for the SVD basis (plus held-out ones to score it). Covers every field.
# Magnitudes for the anchor's pexod (docs/anchor.md §6): its torque limit binds below strength
# ~0.2 (0.07: the walk changes by ~25 %, no flips); `friction` is the ground coefficient of the
# anchor (the robot's links are 0.5, Bullet multiplies), and f <= 0.2 halves the walk or worse.
conditions:
  - spec: {name: missing_one, missing_legs: [2]}
  - spec: {name: missing_rear_left, missing_legs: [0]}
  - spec: {name: missing_middle_right, missing_legs: [4]}
  - spec: {name: missing_two, missing_legs: [1, 3]}
  - spec: {name: shortened_one, shortened_legs: {3: 0.5}}
    jitter: {tibia_scale: 0.15}
  - spec: {name: shortened_two, shortened_legs: {0: 0.6, 5: 0.4}}
    jitter: {tibia_scale: 0.1}
  - spec: {name: blocked_one, blocked_legs: [1]}
  - spec: {name: blocked_two, blocked_legs: [2, 5]}
  - spec: {name: passive_one, passive_legs: [4]}
  - spec: {name: weak_motors, motor_strength: 0.07}
    jitter: {motor_strength: 0.02}
  - spec: {name: low_friction, friction: 0.2}
    jitter: {friction: 0.05}
  - spec: {name: high_friction, friction: 2.0}
    jitter: {friction: 0.3}
  - spec: {name: payload_offset, payload: {mass: 1.0, offset: [0.06, 0.05]}}
    jitter: {payload_mass: 0.3, payload_offset: 0.02}
  - spec: {name: uphill, slope_deg: 8.0}
    jitter: {slope_deg: 3.0}
  - spec: {name: downhill, slope_deg: -8.0}
    jitter: {slope_deg: 3.0}
