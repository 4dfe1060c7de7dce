"""The backend contract kit: the tests every backend must pass, written once.

Subclass `BackendContract` in a test module (pytest collects `Test*` classes), name the
backend, give params that open it against its emulator, and say how to make the device go
silent and send garbage (after python-can's back2back_test, one base case per interface):

    from vfd_hal.testing import BackendContract

    class TestAtiContract(BackendContract):
        KIND, BACKEND = "ft", "ati-netcan"
        PARAMS = {"interface": "virtual", "channel": "contract", "emulator": {},
                  "timeout_s": 1.0}
        BAD_PARAMS = [({"base_id": 0x80}, "base_id")]

        def silence(self, dev): dev.emulator.silence()
        def resume(self, dev): dev.emulator.resume()
        def malform(self, dev): dev.emulator.malform_next(1)

What it checks: the registry loads the backend (through its entry point for a plugin); bad
params are refused with a `ParamsError` naming them (a key in the model's `moved_keys`, such
as a flat emulator param now under `emulator`, with what replaced it); `with` reads a sample
of the kind's type and closes; silence → `DeviceTimeout` → FAULT with the safe stop run →
`recover()` once the device answers again → active again; malformed input → `DeviceFault` →
FAULT with the safe stop; any exception from a hook (an `OSError` from the link) faults the
device, keeps its type and runs the safe stop; closing leaves no thread and no file
descriptor behind.

On a bench, the same contract runs against real hardware: set `VFD_TEST_<KIND>_<BACKEND>`
(upper case, `-` → `_`, e.g. `VFD_TEST_FT_ATI_NETCAN='{"channel": "can0"}'`) to a JSON
object of params; they replace `PARAMS` in a second, `hardware` parametrisation (skipped
otherwise). Tests that need an emulator's fault injection are skipped on hardware.

Importing this module imports pytest; `import vfd_hal` does not import it.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from typing import Any, ClassVar

import pytest

from vfd_hal import registry
from vfd_hal.device import KINDS, Actuator, Device, DeviceContext, State
from vfd_hal.errors import DeviceFault, DeviceTimeout, ParamsError
from vfd_hal.types import ArmState, Image, LaserCommand, LaserState, Twist, Wrench

SAMPLE_TYPES = {"arm": ArmState, "ft": Wrench, "camera": (Image, type(None)),
                "laser": LaserState}
SAFE_COMMANDS = {"arm": lambda: Twist.zero(), "laser": lambda: LaserCommand(False)}


def _fds() -> set[str]:
    try:
        return set(os.listdir("/proc/self/fd"))
    except OSError:  # not Linux: the fd check is skipped
        return set()


class EmulatorFaults:
    """Fault injection through a `vfd_hal.emulation.ThreadedEmulator` the device runs at
    `dev.emulator` (the built-in drivers' `emulator:` param). Mix in before the contract:
    `class TestMine(EmulatorFaults, BackendContract)`."""

    def silence(self, dev: Device) -> None:
        dev.emulator.silence()

    def resume(self, dev: Device) -> None:
        dev.emulator.resume()

    def malform(self, dev: Device) -> None:
        dev.emulator.malform_next(1)


class BackendContract:
    """Base class of a backend's contract tests (see the module docstring)."""

    KIND: ClassVar[str] = ""
    BACKEND: ClassVar[str] = ""
    PARAMS: ClassVar[dict[str, Any]] = {}
    BAD_PARAMS: ClassVar[list[tuple[dict[str, Any], str]]] = []
    PLUGIN: ClassVar[bool] = False  # found only through an entry point
    TIMEOUT_WAIT_S: ClassVar[float] = 10.0  # how long silence may take to be noticed
    SETTLE_S: ClassVar[float] = 2.0  # how long threads may take to end after close

    # -- what a subclass may override --------------------------------------------------------
    def context(self) -> DeviceContext | None:
        """The DeviceContext to open the device with (simulated backends need a scenario)."""
        return None

    def params(self, mode: str) -> dict[str, Any]:
        """Params for this run: PARAMS, or the bench's JSON in hardware mode."""
        if mode == "hardware":
            return dict(json.loads(os.environ[self.env_var()]))
        return dict(self.PARAMS)

    def silence(self, dev: Device) -> None:
        """Make the device stop answering (emulator fault injection)."""
        pytest.skip(f"{type(self).__name__} defines no silence()")

    def resume(self, dev: Device) -> None:
        """Undo `silence`."""

    def malform(self, dev: Device) -> None:
        """Make the device's next answer malformed."""
        pytest.skip(f"{type(self).__name__} defines no malform()")

    def exercise(self, dev: Device) -> Any:
        """One cycle of use: a safe command for actuators, then a read."""
        if isinstance(dev, Actuator) and self.KIND in SAFE_COMMANDS:
            dev.write(SAFE_COMMANDS[self.KIND]())
        return dev.read()

    # -- plumbing ----------------------------------------------------------------------------
    @classmethod
    def env_var(cls) -> str:
        return f"VFD_TEST_{cls.KIND}_{cls.BACKEND}".upper().replace("-", "_")

    @pytest.fixture(params=["emulated", "hardware"])
    def mode(self, request) -> str:
        if request.param == "hardware" and not os.environ.get(self.env_var()):
            pytest.skip(f"no hardware: set {self.env_var()} to a JSON object of params")
        return request.param

    def open(self, mode: str, **extra: Any) -> Device:
        return registry.open_device(self.KIND, self.BACKEND, context=self.context(),
                                    **{**self.params(mode), **extra})

    @staticmethod
    def spy_safe_stop(dev: Device) -> list[float]:
        """Record every run of the device's safe stop (the list of times)."""
        calls: list[float] = []
        real = dev._safe_stop

        def spy() -> None:
            calls.append(time.monotonic())
            real()

        dev._safe_stop = spy  # type: ignore[method-assign]
        return calls

    def wait_for_timeout(self, dev: Device) -> DeviceTimeout:
        deadline = time.monotonic() + self.TIMEOUT_WAIT_S
        while True:
            try:
                self.exercise(dev)
            except DeviceTimeout as exc:
                return exc
            if time.monotonic() > deadline:
                pytest.fail(f"{dev.describe()}: still answering {self.TIMEOUT_WAIT_S} s "
                            "after silence()")
            time.sleep(0.005)

    # -- the contract ------------------------------------------------------------------------
    def test_the_registry_loads_it(self):
        cls = registry.load(self.KIND, self.BACKEND)
        assert issubclass(cls, KINDS[self.KIND])
        origin = registry.spec(self.KIND, self.BACKEND).origin
        assert origin.startswith("plugin") if self.PLUGIN else origin == "built-in"

    def test_every_param_is_described(self):
        cls = registry.load(self.KIND, self.BACKEND)
        undocumented = [r["name"] for r in registry.params_reference(cls)
                        if not r["description"]]
        assert undocumented == [], f"params without a description: {undocumented}"

    def test_bad_params_are_refused_by_name(self):
        for params, message in self.BAD_PARAMS:
            with pytest.raises(ParamsError, match=message):
                registry.open_device(self.KIND, self.BACKEND, context=self.context(),
                                     **{**self.PARAMS, **params})
        with pytest.raises(ParamsError, match="no_such_param: unknown parameter"):
            registry.open_device(self.KIND, self.BACKEND, context=self.context(),
                                 **{**self.PARAMS, "no_such_param": 1})

    def test_moved_keys_are_refused_with_what_replaced_them(self):
        """Each key in the params model's `moved_keys` (e.g. a flat `emulate` now in the
        nested `emulator`) is refused by name with its hint, never as an unknown key."""
        cls = registry.load(self.KIND, self.BACKEND)
        for key, hint in cls.Params.moved_keys.items():
            with pytest.raises(ParamsError, match=re.escape(f"{key}: {hint}")):
                registry.open_device(self.KIND, self.BACKEND, context=self.context(),
                                     **{**self.PARAMS, key: True})

    def test_with_reads_a_sample_and_closes(self, mode):
        dev = self.open(mode)
        with dev:
            assert dev.state is State.ACTIVE
            sample = self.exercise(dev)
            assert isinstance(sample, SAMPLE_TYPES[self.KIND])
        assert dev.state is State.FINALIZED
        dev.close()  # idempotent

    def test_silence_times_out_faults_safely_and_recovers(self, mode):
        if mode == "hardware":
            pytest.skip("needs the emulator's fault injection")
        dev = self.open(mode)
        with dev:
            self.exercise(dev)
            stops = self.spy_safe_stop(dev)
            self.silence(dev)
            exc = self.wait_for_timeout(dev)
            assert isinstance(exc, TimeoutError)
            assert str(exc).startswith(dev.describe())
            assert dev.state is State.FAULT and stops, "a timeout must fault and stop safely"
            self.resume(dev)
            deadline = time.monotonic() + self.TIMEOUT_WAIT_S
            while True:
                try:
                    dev.recover()
                    break
                except DeviceFault:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
            assert dev.state is State.INACTIVE
            dev.activate()
            assert isinstance(self.exercise(dev), SAMPLE_TYPES[self.KIND])

    def test_malformed_input_faults_safely(self, mode):
        if mode == "hardware":
            pytest.skip("needs the emulator's fault injection")
        dev = self.open(mode)
        with dev:
            self.exercise(dev)
            stops = self.spy_safe_stop(dev)
            self.malform(dev)
            deadline = time.monotonic() + self.TIMEOUT_WAIT_S
            with pytest.raises(DeviceFault):
                while time.monotonic() < deadline:
                    self.exercise(dev)
                    time.sleep(0.002)
            assert dev.state is State.FAULT and stops

    def test_a_failing_hook_faults_keeps_the_type_and_stops_safely(self, mode, monkeypatch):
        dev = self.open(mode)
        with dev:
            self.exercise(dev)
            stops = self.spy_safe_stop(dev)

            def broken(*args):
                raise OSError(103, "link went away")

            hook = "_write" if isinstance(dev, Actuator) else "_read"
            monkeypatch.setattr(dev, hook, broken)
            with pytest.raises(OSError) as info:
                self.exercise(dev)
            assert isinstance(info.value, DeviceFault) and info.value.errno == 103
            assert dev.state is State.FAULT and stops

    def test_close_leaves_no_thread_and_no_file_descriptor(self, mode):
        def opened_and_closed() -> None:
            dev = self.open(mode)
            with dev:
                self.exercise(dev)

        opened_and_closed()  # first use may load libraries and open lasting handles
        threads = {t.ident for t in threading.enumerate()}
        fds = _fds()
        for _ in range(2):
            opened_and_closed()
        deadline = time.monotonic() + self.SETTLE_S
        while True:
            new = [t for t in threading.enumerate() if t.ident not in threads and t.is_alive()]
            leaked = _fds() - fds
            if not new and not leaked:
                return
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert new == [], f"threads left running after close: {[t.name for t in new]}"
        assert leaked == set(), f"file descriptors left open after close: {sorted(leaked)}"
