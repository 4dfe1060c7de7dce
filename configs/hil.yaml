# Hardware in the loop at the devices' real timing: the real drivers (their real protocols)
# against device emulators that start with the run (`emulator: {...}`), one process per node
# under the supervisor (clock: wall). The PA-10 emulator runs in a process of its own with
# the controller's real 10 ms watchdog and 2 ms cycle and integrates the commanded joint
# speeds; the ATI Net CAN emulator also runs in a process of its own, reached over a
# loopback socketcand link (python-can's `socketcand` interface), and serves at 1 kHz the
# contact wrench that the mock scenario computes, in the F/T node's process, for the
# emulated arm's pose (handed over through shared memory); the laser's TTL line is
# emulated. The camera stays the mock renderer (a GenTL simulator cannot show this scene),
# in its own process, fed with the arm's joints and the laser's state over the bus.
cell: hil
clock: wall
seed: 1
scenario: scenarios/step_3mm.yaml
devices:
  arm:
    backend: pa10
    rate_hz: 500
    timeout_ms: 100
    params: {link: "udp://127.0.0.1:0", emulator: {process: true, watchdog_s: 0.010},
             timeout_s: 0.05, command_timeout_s: 0.1}
    # the arm's process (and the emulator it starts) preempts the rest: SCHED_FIFO where
    # permitted (root, CAP_SYS_NICE or an rtprio limit), reported where not
    realtime: {priority: 80}
  ft:
    backend: ati-netcan
    rate_hz: 1000
    timeout_ms: 250
    # the emulator is a process of its own (socketcand server on a free loopback port); this
    # process computes the scenario's contact wrench before each request and shares it: a
    # real sensor answers within 1 ms, this one may need more on a busy machine
    # prefetch: the next request goes out as a reply is taken, answered while the node
    # publishes and sleeps (a reading is then up to 2 ms old, stamped at its request)
    params: {interface: socketcand, channel: vfd-hil, emulator: {source: shared, process: true},
             timeout_s: 0.2, prefetch_s: 0.002}

  camera:
    backend: mock
    rate_hz: 100
    timeout_ms: 200
    params: {width: 320, height: 240, fx: 400, fy: 400}
  laser:
    backend: lasiris
    rate_hz: 10
    params: {line: "emulated:hil-laser"}
detector:
  rate_hz: 1000
  force: {threshold: 1000, window: 100, model: velocity, refractory_s: 0.5}
  light: {laser_side: [0.0, 1.0], crease_check_breaks: true, min_ring_extent_px: 30}
controller:
  rate_hz: 100
safety: {watchdog_ms: 50, force_warn_n: 30, force_stop_n: 60}
supervisor: {start_timeout_s: 60}
