"""configs/hil.yaml: the real drivers against their emulators at the devices' real timing
(the PA-10 controller's 10 ms watchdog and 2 ms cycle), one process per node under the
supervisor, as `vfd run configs/hil.yaml` runs it.

Behaviour only, on a machine that may be busy (CI runs on 2 shared cores, and the suite
must pass with CPU hogs beside it): the PA-10's command cycle stays 2 ms but the emulator's
watchdog is 50 ms instead of the controller's 10 ms, and the soft streams run slower (F/T
250 Hz, camera 25 Hz). Whether the real 10 ms and 1 kHz hold is a measured figure of
`vfd run configs/hil.yaml` (60 s), quoted in docs/hil.md, not a test's bound.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS
from vfd_hal.config import load_config
from vfd_hal.runtime.supervisor import Supervisor

pytestmark = pytest.mark.slow
DURATION_S = 4.0
FT_HZ = 250


@pytest.fixture(scope="module")
def hil(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hil")
    cfg = yaml.safe_load((CONFIGS / "hil.yaml").read_text())
    cfg["scenario"] = str(CONFIGS / "scenarios" / "step_3mm.yaml")
    pa10 = cfg["devices"]["arm"]["params"]
    assert pa10["emulator"] == {"process": True, "watchdog_s": 0.010}  # the real watchdog
    pa10["emulator"]["watchdog_s"] = 0.050
    cfg["devices"]["ft"]["rate_hz"] = FT_HZ
    # the emulator is a process of its own (socketcand), but beside CPU hogs either process
    # may be starved for a while (a success is expected here, so the T_OK-style margin)
    cfg["devices"]["ft"]["params"]["timeout_s"] = 2.0
    cfg["devices"]["camera"]["rate_hz"] = 25
    cfg["detector"]["rate_hz"] = FT_HZ
    cfg["detector"]["force"].update(rate_hz=FT_HZ, window=40)
    # heartbeats: a node process beside CPU hogs may go unheard for a while (the supervisor
    # judges silence by what it hears, worker.silence_ns); losing one is tested elsewhere
    cfg["supervisor"] = {"keys_dir": str(tmp / "keys"), "start_timeout_s": 120,
                         "heartbeat_timeout_s": 5.0}
    # the controller holds the arm while the F/T data is stale (a starved F/T process):
    # the plan runs on meanwhile, so the tool may lag it for a while; following the path is
    # not what this test checks (tests/test_health.py does, on the lockstep clock)
    cfg["health"] = {"path_error_s": 10.0}
    path = tmp / "hil.yaml"
    path.write_text(yaml.safe_dump(cfg))
    sup = Supervisor(load_config(path), duration_s=DURATION_S, progress=False,
                     work_dir=tmp / "work")
    return sup, sup.run()


def test_every_node_ran_in_a_process_of_its_own_and_the_run_is_ok(hil):
    _, s = hil
    assert s["status"] == "ok", (s["reason"], s["processes"])
    assert set(s["processes"]) == {"camera", "ft", "laser", "arm", "detector", "controller"}
    for name, p in s["processes"].items():
        assert p["exit_code"] == 0 and p["status"] == "ok", (name, p)
    # the real-time settings of configs/hil.yaml were applied, or why not is said
    assert set(s["processes"]["arm"]["realtime"]) == {"priority"}


def test_the_pa10_controller_never_lost_its_commands(hil):
    """The emulator's watchdog (a controller alarm, which faults the driver and ends the run
    `fault`) never tripped, and the arm came down through the PA-10 protocol."""
    sup, s = hil
    assert s["fault"] is None
    arm = s["nodes"]["arm"]
    assert arm["cycles"] > 0.5 * 500 * DURATION_S
    z = np.array([p[3] for p in sup.recorder.path])
    assert z[0] - z.min() > 0.0015


def test_the_force_came_over_can_at_the_scenarios_value(hil):
    sup, s = hil
    t_f = np.array(sup.recorder.fz)
    # the stream flowed through the ATI protocol for the whole run; how fast it flowed is a
    # timing figure (beside CPU hogs the in-process emulator answered 266 of a nominal 1000
    # in 4 s): the rate at the real 1 kHz is measured by `vfd run configs/hil.yaml`
    assert len(t_f) > 0.1 * FT_HZ * DURATION_S
    assert t_f[0, 0] < 1.0 and t_f[-1, 0] > DURATION_S - 0.5, (t_f[0, 0], t_f[-1, 0])
    assert np.diff(t_f[:, 0]).max() < 2.0  # never silent for the driver's timeout
    f = -t_f[t_f[:, 0] > 1.5, 1]
    assert 5.0 < np.median(f) < 14.0  # pressing with F_d = 10 N


def test_the_laser_was_on_and_is_off_at_the_end(hil):
    sup, s = hil
    assert any(on for _, on in sup.recorder.laser)
    assert s["shutdown"]["laser_off"] and s["shutdown"]["arm_stopped"]
