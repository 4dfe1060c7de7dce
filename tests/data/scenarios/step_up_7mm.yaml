# A 7.3 mm step rising across the path (random suite seed 7373, scenario 4): the tool runs into its face (tests/test_stop_at_discontinuity.py).
name: step_up_7mm
seed: 901894604
surface:
  discontinuity:
    kind: step
    point_m: [0.0, 0.0059]
    direction_deg: 288.21
    height_mm: 7.26
  stiffness_n_per_m: 18537.0
  friction: 0.2
  patches: []
path:
  start_m: [-0.0664, 0.0059]
  end_m: [0.01, 0.0059]
  speed_mps: 0.01476
  settle_s: 0.5
noise: {std_n: 0.146}
contact_force_n: 7.67
marks:
  center_m: [0.002, -0.0096]
  spacing_m: 0.0534
  size_m: 0.012
