# The fleet's hidden situations: each robot draws one (weight) and a jittered copy of it.
# Only evaluation code may read which situation a robot was in.
conditions:
  - spec: {name: intact}
  - spec: {name: missing_front_left, missing_legs: [2]}
  - spec: {name: missing_middle_right, missing_legs: [4]}
  - spec: {name: blocked_middle_left, blocked_legs: [1]}
  - spec: {name: ice, friction: 0.2}
    jitter: {friction: 0.04}
  - spec: {name: heavy_offset_payload, payload: {mass: 1.5, offset: [-0.08, 0.06]}}
    jitter: {payload_mass: 0.2, payload_offset: 0.01}
  - spec: {name: slope, slope_deg: 10.0}
    jitter: {slope_deg: 2.0}
