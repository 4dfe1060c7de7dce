# The paper's experiment end to end in PyBullet: contact physics at 1 kHz, the eye-in-hand
# camera with the laser's rings at 100 Hz, all four devices in one shared world.
cell: cell1
clock: sim            # lockstep: as fast as the machine allows, bit-for-bit repeatable
seed: 1
scenario: scenarios/step_3mm.yaml
devices:
  arm:    {backend: pybullet, rate_hz: 500}
  ft:     {backend: pybullet, rate_hz: 1000}
  camera: {backend: pybullet, rate_hz: 100, params: {width: 320, height: 240, fx: 400, fy: 400}}
  laser:  {backend: pybullet, rate_hz: 10}
detector:
  rate_hz: 1000
  # constant-velocity Kalman model: the GLR sees slope changes (creases) as well as steps;
  # all three force axes: at a crease the contact normal tilts, so the force along the path
  # changes by about F_d·sin(angle) where f_z changes by only v·tan(angle)/lambda_f; alone
  # the GLR raises many false alarms (friction), which fusion removes (paper §III, §V).
  # U = 500, not the paper's 1000: at 1000 PyBullet's force path missed convex creases of
  # 12-25 deg (GLR peaks 560-600), and fusion keeps the added alarms off the lines
  force: {threshold: 500, window: 100, model: velocity, axes: xyz, refractory_s: 0.5}
  # the laser sits on the image's +v side of the camera (pa10_model: flange +y): where a step
  # face casts a shadow, the line is the row of ring ends on the laser's side (the top edge);
  # creases are found by triangulating the rings (the laser's mount comes from pa10_model);
  # the two innermost rings (< 30 px across) are too small to tell a jog from noise
  light: {laser_side: [0.0, 1.0], crease_check_breaks: true, min_ring_extent_px: 30}
  # on a pooled laser line (p_c within 8 px of it) a GLR above 0.5 U (250) is a detection:
  # gentle creases ridden slowly in noise (15 deg at 5 mm/s, sigma 0.44 N) peak at 250-450
  # there, where the run's quiet stretches stay under 130
  gate: {distance_px: 8, zone_threshold_fraction: 0.5}
controller:
  rate_hz: 100
  # F_d: the task's contact force; out of contact (a deep step down, a steep convex crease)
  # the tool approaches at 20 mm/s at least, not only lambda_f·F_d
  control: {lambda_v: 1.0, lambda_f: 0.002, approach_mps: 0.02}
safety: {watchdog_ms: 50, force_warn_n: 30, force_stop_n: 60}
