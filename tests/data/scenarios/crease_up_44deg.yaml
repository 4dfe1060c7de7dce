# A steep concave crease across the path (drawn by `vfd bench detection --random 40 --seed 5858`, #34): in PyBullet the paper's fixed-axis force loop drives the tool into the rising face until the protective stop (91.8 N); `control.normal: force` climbs it.
name: crease_up_44deg
seed: 1751473259
surface:
  discontinuity:
    kind: crease
    point_m: [0.0, 0.0045]
    direction_deg: 283.24
    angle_deg: 44.55
  stiffness_n_per_m: 16638.0
  friction: 0.2
  patches: []
path:
  start_m: [-0.0447, 0.0045]
  end_m: [0.0115, 0.0045]
  speed_mps: 0.01995
  settle_s: 0.5
noise: {std_n: 0.341}
contact_force_n: 19.58
marks:
  center_m: [0.0002, 0.0056]
  spacing_m: 0.0573
  size_m: 0.012
