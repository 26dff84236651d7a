# One condition spec (DESIGN.md §3), e.g. for `clusterte render`.
name: lf_missing_ice
missing_legs: [2]
friction: 0.2
