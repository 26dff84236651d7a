# Novel test conditions: never in the fleet's world. A list of condition specs.
- {name: missing_diagonal, missing_legs: [0, 3]}
- {name: short_rear_right, shortened_legs: {5: 0.4}}
- {name: passive_front_left_slippery, passive_legs: [2], friction: 0.5}
- {name: weak_downhill, motor_strength: 0.05, slope_deg: -6.0}
