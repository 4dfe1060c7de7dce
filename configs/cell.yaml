# The real cell of the paper (Pomares et al.): Mitsubishi PA-10 on ARCNET, an ATI Net CAN OEM
# force/torque sensor, a Photonfocus MV-D752-160-CL-8 on a CameraLink grabber, a LASIRIS SNF
# ring laser on a TTL line. `vfd check configs/cell.yaml` validates it anywhere; running it
# needs the hardware (and root or CAP_NET_RAW for the raw ARCNET socket).
cell: cell1                 # zenoh keys are vfd/cell1/...
clock: wall                 # real devices run in real time
seed: 1                     # seeds the (software) noise of nothing here; kept for the summary
scenario: scenarios/step_3mm.yaml  # the task: the four marks and the tool path (and, for
                                   # scoring, where the discontinuity really is)
transport:
  listen: ["tcp/127.0.0.1:7447"]   # so that `vfd echo` and split nodes can join, loopback only
devices:
  arm:
    backend: pa10           # PA-10 servo controller, ARCNET protocol
    rate_hz: 500            # arm node: state out, twist in (the driver itself cycles at 2 ms)
    timeout_ms: 50          # no state for 50 ms faults the node and stops the arm
    params:
      link: "arcnet://arc0" # raw ARCNET socket on interface arc0 (COM20020 card)
      cycle_s: 0.002        # the controller's 2 ms communication cycle
      timeout_s: 0.02       # a reply missing for 20 ms is a fault (controller watchdog 10 ms)
      command_timeout_s: 0.05  # no write for 50 ms: the driver sends zero speeds
      damping: 0.001        # damped least squares for twist -> joint speeds
  ft:
    backend: ati-netcan     # ATI Net CAN OEM F/T sensor
    rate_hz: 1000           # the force path runs at 1 kHz (paper §III)
    timeout_ms: 20
    params:
      interface: socketcan  # python-can interface: socketcan, pcan, kvaser, ...
      channel: can0         # `ip link set can0 up type can bitrate 1000000`
      bitrate: 1000000      # the sensor's CAN bit rate (set with ATI's tools)
      base_id: 0            # the sensor's base ID: frames use (base_id << 4) | opcode
      timeout_s: 0.005      # one strain-gauge read must answer within 5 ms
      calibration: 0        # active calibration index
  camera:
    backend: photonfocus    # MV-D752-160-CL-8: frames and GenICam (SFNC) settings via GenTL
    rate_hz: 100            # the paper's 100 fps at 320x240
    timeout_ms: 100
    params:
      cti: /opt/grabber/lib/grabber_gentl.cti   # the grabber's GenTL producer (its CLProtocol
                                                # module reaches the camera's features)
      width: 320            # ROI as in the paper
      height: 240
      offset_x: 216         # centred on the 752x582 sensor
      offset_y: 171
      exposure_us: 2000     # short, so that only the laser stripes exceed the threshold
      frame_time_us: 10000  # 100 fps
      fx: 400.0             # intrinsics of the calibrated 320x240 view (px)
      fy: 400.0
      cx: 159.5
      cy: 119.5
      frame_timeout_s: 0.1
  laser:
    backend: lasiris        # LASIRIS SNF 660 nm, 7 concentric circles
    rate_hz: 10
    params:
      line: "gpio:/dev/gpiochip0:17"  # TTL enable on GPIO line 17 (or "serial:/dev/ttyUSB0:rts")
      active_low: false
detector:
  rate_hz: 1000
  # U = 1000 (paper); all three axes: a crease tilts the contact force along the path
  force: {threshold: 1000, window: 100, model: velocity, axes: xyz, refractory_s: 0.5}
  light: {threshold: 70, laser_side: [0.0, 1.0], crease_check_breaks: true,
          min_ring_extent_px: 30}  # luminance 70
  # for 660 nm; the laser is on image +v; its mount (for creases) comes from pa10_model
  gate: {distance_px: 8}
controller:
  rate_hz: 100
  # F_d: the task's contact force; out of contact the tool approaches at 10 mm/s at least
  control: {lambda_v: 1.0, lambda_f: 0.002, max_linear_mps: 0.02, approach_mps: 0.01}
safety:
  watchdog_ms: 50           # no fresh twist for 50 ms: zero velocity, hold
  max_linear_mps: 0.02
  max_angular_rps: 0.2
  force_warn_n: 25
  force_stop_n: 40          # protective stop (latched) above 40 N
  estop_key: estop          # any message on vfd/cell1/estop stops the arm
