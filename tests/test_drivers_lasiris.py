"""LASIRIS laser driver against the emulated TTL line."""

from __future__ import annotations

import gc
import itertools
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vfd_drivers.lasiris import emulator
from vfd_drivers.lasiris.driver import LasirisLaser, _switch_all_off
from vfd_drivers.lasiris.lines import open_line
from vfd_hal import open_device
from vfd_hal.device import State
from vfd_hal.errors import BackendError, DeviceFault, LifecycleError
from vfd_hal.testing import BackendContract
from vfd_hal.types import LaserCommand

REPO = Path(__file__).resolve().parents[1]


def _levels(line: emulator.EmulatedLine) -> list[bool]:
    return [c.level for c in line.history]


def test_on_off_toggles_level_and_read_reports_it():
    with open_device("laser", "lasiris", line="emulated:toggle") as laser:
        line = emulator.get_line("toggle")
        assert line.level is False and laser.read().on is False
        laser.write(LaserCommand(on=True))
        assert line.level is True and laser.read().on is True
        laser.write(LaserCommand(on=False))
        assert line.level is False and laser.read().on is False
        laser.write(LaserCommand(on=True))
    # configure drives off first, then on/off/on, then close forces off
    assert _levels(line) == [False, True, False, True, False]
    stamps = [c.stamp for c in line.history]
    assert stamps == sorted(stamps)


def test_active_low_inverts_the_electrical_level():
    with open_device("laser", "lasiris", line="emulated:inv", active_low=True) as laser:
        line = emulator.get_line("inv")
        assert line.level is True  # off = high
        laser.write(LaserCommand(on=True))
        assert line.level is False and laser.read().on is True
    assert line.level is True


def test_write_needs_active_state():
    laser = open_device("laser", "lasiris", line="emulated:lc")
    with pytest.raises(LifecycleError, match="write"):
        laser.write(LaserCommand(on=True))
    laser.configure()
    with pytest.raises(LifecycleError, match="inactive"):
        laser.write(LaserCommand(on=True))
    assert laser.read().on is False  # read works while inactive
    laser.activate()
    laser.write(LaserCommand(on=True))
    laser.deactivate()
    assert emulator.get_line("lc").level is False  # deactivate is a safe stop
    laser.close()


def test_fault_forces_off_and_needs_recover():
    laser = open_device("laser", "lasiris", line="emulated:flt")
    laser.configure()
    laser.activate()
    laser.write(LaserCommand(on=True))
    line = emulator.get_line("flt")
    assert line.level is True
    laser.fault("test: force sensor lost")
    assert laser.state is State.FAULT and line.level is False
    with pytest.raises(LifecycleError, match="force sensor lost"):
        laser.write(LaserCommand(on=True))
    laser.recover()
    laser.activate()
    laser.write(LaserCommand(on=True))
    assert line.level is True
    laser.close()
    assert line.level is False and line.closed


def test_line_failure_faults_the_device():
    laser = open_device("laser", "lasiris", line="emulated:broken")
    laser.configure()
    laser.activate()
    line = emulator.get_line("broken")
    line.fail_writes = "driver chip not responding"
    with pytest.raises(DeviceFault, match="driver chip not responding"):
        laser.write(LaserCommand(on=True))
    assert laser.state is State.FAULT
    assert "safe stop also failed" in laser.fault_reason
    line.fail_writes = None
    laser.close()
    assert line.level is False


def test_readback_mismatch_is_a_fault():
    laser = open_device("laser", "lasiris", line="emulated:stuck")
    laser.configure()
    laser.activate()
    line = emulator.get_line("stuck")
    line.get = lambda: False  # output stuck low: commanded high never reads back
    with pytest.raises(DeviceFault, match="reads back 0 after driving 1"):
        laser.write(LaserCommand(on=True))
    assert laser.state is State.FAULT
    laser.close()


def test_atexit_hook_and_garbage_collection_switch_off():
    laser = open_device("laser", "lasiris", line="emulated:exit")
    laser.configure()
    laser.activate()
    laser.write(LaserCommand(on=True))
    line = emulator.get_line("exit")
    _switch_all_off()  # what atexit runs
    assert line.level is False
    laser.write(LaserCommand(on=True))
    del laser
    gc.collect()
    assert line.level is False


@pytest.mark.parametrize("ending", ["", "raise RuntimeError('crash in user code')",
                                    "sys.exit(3)"])
def test_interpreter_exit_switches_laser_off(tmp_path, ending):
    log_file = tmp_path / "line.log"
    script = textwrap.dedent(f"""
        import sys
        from vfd_hal import open_device
        from vfd_hal.types import LaserCommand
        laser = open_device("laser", "lasiris", line="emulated",
                            emulator={{"log": {str(log_file)!r}}})
        laser.configure(); laser.activate()
        laser.write(LaserCommand(on=True))
        {ending}
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == {"": 0, "sys.exit(3)": 3}.get(ending, 1), proc.stderr
    levels = [c.level for c in emulator.read_log(log_file)]
    assert levels == [False, True, False]


@pytest.mark.parametrize("spec, module, package", [
    ("gpio:/dev/gpiochip0:17", "gpiod", "gpiod"),
    ("serial:/dev/ttyUSB0:rts", "serial", "pyserial"),
])
def test_missing_package_named_only_for_its_line_type(monkeypatch, spec, module, package):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail here
    with pytest.raises(BackendError, match=f"needs the Python package '{package}'"):
        open_line(spec)
    laser = LasirisLaser(LasirisLaser.Params(line=spec))  # building it imports nothing
    with pytest.raises(BackendError, match=package):
        laser.configure()
    # the other line types do not need it
    assert open_line("emulated").get() is False


def test_serial_line_sets_rts_before_open(monkeypatch):
    serial = pytest.importorskip("serial")
    events = []

    class FakeSerial:
        def __init__(self):
            self.is_open = False

        def __setattr__(self, name, value):
            if name in ("rts", "dtr", "port"):
                events.append((name, value, self.is_open))
            object.__setattr__(self, name, value)

        def open(self):
            object.__setattr__(self, "is_open", True)
            events.append(("open", None, True))

        def close(self):
            events.append(("close", None, True))

    monkeypatch.setattr(serial, "Serial", FakeSerial)
    with open_device("laser", "lasiris", line="serial:/dev/ttyFAKE:dtr",
                     active_low=True) as laser:
        laser.write(LaserCommand(on=True))
        assert laser.read().on is True
    assert events[:4] == [("port", "/dev/ttyFAKE", False), ("rts", False, False),
                          ("dtr", False, False), ("open", None, True)]
    # active-low: off = asserted (True), on = released (False). configure and activate
    # drive off, write on, deactivate and close drive off again, then the port closes
    assert [e[1] for e in events[4:] if e[0] == "dtr"] == [True, True, False, True, True]
    assert events[-1][0] == "close"


class TestLasirisContract(BackendContract):
    """Bad params, a stuck line (read-back mismatch), failing hooks, leftovers
    (vfd_hal.testing). A TTL line cannot go silent: it has no answer to wait for."""

    KIND, BACKEND = "laser", "lasiris"
    BAD_PARAMS = [({"line": "usb:1"}, "unknown laser line"),
                  ({"line": "serial:/dev/ttyUSB0:cts"}, "expected serial:PORT:rts"),
                  ({"line": "gpio:/dev/gpiochip0:x"}, "gpio:/dev/gpiochipN:OFFSET"),
                  ({"emulator_log": "x.log"}, "`emulator_log` moved to `emulator: {log: …}`"),
                  ({"line": "gpio:/dev/gpiochip0:17", "emulator": {}},
                   "emulator: applies to emulated lines only"),
                  ({"emulator": {"log": 3}}, "emulator.log")]
    _names = itertools.count()

    def params(self, mode):
        if mode == "hardware":
            return super().params(mode)
        return {"line": f"emulated:contract-{next(self._names)}"}  # a fresh line each time

    def malform(self, dev):
        dev.line.get = lambda: not dev.line.level  # output stuck at the other level
