"""Device interfaces and their lifecycle.

Every backend subclasses one of `Arm`, `Camera`, `ForceTorqueSensor` or `Laser` and fills in
the `_on_*` hooks and `_read` / `_write`. The base class enforces the lifecycle (after
ros2_control's hardware components), so backends cannot get it wrong:

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE
    ACTIVE --deactivate--> INACTIVE;  any --close--> FINALIZED
    any --fault(reason)--> FAULT --recover--> INACTIVE (UNCONFIGURED if never configured)

* `read()` works in INACTIVE and ACTIVE; `write()` only in ACTIVE.
* A failed `configure()` undoes what it did (`_on_close`, which must tolerate half-built
  state) and stays UNCONFIGURED, so it can be retried.
* Any exception a hook raises while configured (`_on_activate`, `_on_deactivate`, `_read`,
  `_write`) faults the device: `_safe_stop()` runs (arm: zero velocity and hold; laser:
  off), and the exception is re-raised as a `DeviceFault` that keeps its type (an `OSError`
  from a socket is both, see `vfd_hal.errors.as_device_fault`) and carries the
  ``kind:backend`` prefix. Leaving FAULT takes an explicit `recover()`, and commands need a
  new `activate()`, which resets the command setpoint to the current state so an arm never
  jumps.
* `with device:` configures and activates (LifecycleError if it cannot reach ACTIVE, e.g.
  a closed or faulted device), and on exit deactivates and closes.
* Safety net: an actuator that was not closed is stopped at interpreter exit, and any
  device that is garbage-collected unclosed is closed, with a warning (python-can's
  ``BusABC.__del__`` does the same for buses).

Hooks raise; the base class maps:

| hook            | raises                       | state afterwards            |
|-----------------|------------------------------|-----------------------------|
| `_on_configure` | anything                     | UNCONFIGURED (undone)       |
| `_on_activate`  | anything                     | FAULT (safe stop ran)       |
| `_on_deactivate`| anything                     | FAULT (safe stop ran)       |
| `_read`/`_write`| anything                     | FAULT (safe stop ran)       |
| `_on_recover`   | anything                     | FAULT (still)               |
| `_on_close`     | anything (logged)            | FINALIZED                   |
"""

from __future__ import annotations

import atexit
import enum
import logging
import threading
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, model_validator

from vfd_hal.errors import LifecycleError, as_device_fault
from vfd_hal.types import ArmState, Image, LaserCommand, LaserState, Twist, Wrench
from vfd_hal.validation import FieldError

log = logging.getLogger(__name__)


class State(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    FINALIZED = "finalized"


class Params(BaseModel):
    """Base of every backend's params model: unknown keys are errors.

    `moved_keys` maps a key the model no longer has to what replaced it (e.g. `emulate` →
    the nested `emulator` model): such a key is refused with that hint rather than as an
    unknown key, blamed on the key itself.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    moved_keys: ClassVar[dict[str, str]] = {}

    @model_validator(mode="before")
    @classmethod
    def _refuse_moved_keys(cls, data: Any) -> Any:
        if isinstance(data, dict) and cls.moved_keys:
            for key in data:
                if key in cls.moved_keys and key not in cls.model_fields:
                    raise FieldError((key,), cls.moved_keys[key])
        return data


@dataclass
class DeviceContext:
    """What a backend may need from its surroundings besides its own params.

    `clock` returns the current time in seconds (sim or wall monotonic). `scenario` is the
    cell's scenario (for simulated backends). `shared` holds per-process objects that several
    backends share, such as one simulated world. `base_dir` resolves relative paths.
    """

    clock: Callable[[], float] | None = None
    scenario: Any = None
    shared: dict[str, Any] = field(default_factory=dict)
    base_dir: Path = field(default_factory=Path.cwd)
    seed: int = 0

    def simulated_world(self, key: str, factory: Callable[[], Any], backends: str) -> Any:
        """The process's simulated world stored under `key`, built by `factory` on first use.

        Simulated backends (`backends`, e.g. "mock") share it; they need the scenario.
        """
        world = self.shared.get(key)
        if world is None:
            if self.scenario is None:
                from vfd_hal.errors import BackendError

                raise BackendError(f"{backends} backends need a scenario: name one in the cell "
                                   f"config (`scenario:`) or pass DeviceContext(scenario=...)")
            world = self.shared[key] = factory()
        return world

    def now(self) -> float:
        if self.clock is None:
            import time

            return time.monotonic()
        return self.clock()


class Device(ABC):
    """Lifecycle shared by every device kind."""

    kind: ClassVar[str] = ""
    Params: ClassVar[type[Params]] = Params
    summary: ClassVar[str] = ""
    """One line for `vfd backends` (plugins set it; default: the class docstring's first line)."""

    def __init__(self, params: Params | None = None, context: DeviceContext | None = None):
        self.params = params if params is not None else self.Params()
        self.context = context if context is not None else DeviceContext()
        self._state = State.UNCONFIGURED
        self._fault_reason: str | None = None
        self._configured = False  # _on_configure succeeded and _on_close has not run
        self._lock = threading.RLock()

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self._state

    @property
    def fault_reason(self) -> str | None:
        return self._fault_reason

    def configure(self) -> None:
        """Open the connection and check the device answers.

        Raises:
            DeviceFault: the device did not come up; the device stays UNCONFIGURED (what the
                hook opened is closed again) and `configure()` may be retried.
            LifecycleError: the device is not UNCONFIGURED.
        """
        with self._lock:
            self._require(State.UNCONFIGURED, "configure")
            try:
                self._on_configure()
            except Exception as exc:
                self._undo_configure()
                raise as_device_fault(exc, self.describe()) from exc
            self._configured = True
            self._fault_reason = None
            self._state = State.INACTIVE

    def activate(self) -> None:
        """Start streaming / enable commands. Raises DeviceFault (device then in FAULT)."""
        with self._lock:
            self._require(State.INACTIVE, "activate")
            self._guard(self._on_activate)
            self._state = State.ACTIVE

    def deactivate(self) -> None:
        """Stop safely and stop streaming; a no-op unless ACTIVE."""
        with self._lock:
            if self._state is not State.ACTIVE:
                return
            self._guard(self._safe_stop)
            self._guard(self._on_deactivate)
            self._state = State.INACTIVE

    def close(self) -> None:
        """Stop safely and release the device. Idempotent; never raises DeviceFault."""
        with self._lock:
            if self._state is State.FINALIZED:
                return
            try:
                if self._state in (State.ACTIVE, State.FAULT):
                    self._safe_stop()
            except Exception as exc:  # noqa: BLE001 - closing must finish even if the stop failed
                log.error("%s: safe stop on close failed: %s", self.describe(), exc)
            finally:
                try:
                    if self._configured:
                        self._on_close()
                except Exception as exc:  # noqa: BLE001 - the device is gone either way
                    log.error("%s: close failed: %s", self.describe(), exc)
                finally:
                    self._configured = False
                    self._state = State.FINALIZED

    def fault(self, reason: str) -> None:
        """Enter FAULT: stop safely (arm holds, laser off) and remember why."""
        with self._lock:
            if self._state is State.FINALIZED:
                return
            self._state = State.FAULT
            self._fault_reason = reason
            try:
                self._safe_stop()
            except Exception as exc:  # noqa: BLE001 - report, the device stays faulted
                self._fault_reason = f"{reason}; safe stop also failed: {exc}"

    def recover(self) -> None:
        """Leave FAULT after the cause is gone: INACTIVE afterwards (UNCONFIGURED if the
        device was never configured). Raises DeviceFault if the device's alarm cannot be
        cleared (it stays in FAULT)."""
        with self._lock:
            self._require(State.FAULT, "recover")
            if self._configured:
                try:
                    self._on_recover()
                except Exception as exc:
                    self._fault_reason = f"{self._fault_reason}; recover failed: {exc}"
                    raise as_device_fault(exc, self.describe()) from exc
            self._fault_reason = None
            self._state = State.INACTIVE if self._configured else State.UNCONFIGURED

    def __enter__(self):
        if self._state is State.UNCONFIGURED:
            self.configure()
        if self._state is State.INACTIVE:
            self.activate()
        if self._state is not State.ACTIVE:
            raise LifecycleError(f"{self.describe()}: cannot be used in `with`: state is "
                                 f"{self._state.value}" + self._why())
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.deactivate()
        finally:
            self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.describe()} {self._state.value}{self._why()}>"

    def __del__(self) -> None:
        # Not closed by its owner: release it (the arm stops, the laser goes off first).
        state = getattr(self, "_state", State.FINALIZED)
        if state is not State.FINALIZED and state is not State.UNCONFIGURED:
            log.warning("%s was not properly shut down", self.describe())
            try:
                self.close()
            except Exception:  # noqa: BLE001 - nothing to raise to in a finalizer
                pass

    # -- data ------------------------------------------------------------------------------
    def read(self):
        """The latest sample or state. Allowed while INACTIVE or ACTIVE.

        Raises:
            LifecycleError: the device is not INACTIVE or ACTIVE.
            DeviceFault: the read failed (the device is then in FAULT, safely stopped).
        """
        with self._lock:
            if self._state not in (State.INACTIVE, State.ACTIVE):
                raise LifecycleError(
                    f"{self.describe()}: read() needs an inactive or active device, state is "
                    f"{self._state.value}" + self._why())
            return self._guard(self._read)

    def describe(self) -> str:
        """The device's prefix in messages: ``kind:backend``."""
        return f"{self.kind}:{getattr(self, 'backend_name', type(self).__name__)}"

    def identity(self) -> dict[str, Any]:
        """What the device says about itself, for `vfd probe` and logs (JSON-able values).

        Backends override it and add what they know, under these keys where they apply:
        `model`, `serial`, `firmware`, `calibration` (index or name), `units` ({quantity:
        unit}), `status` (the latest status and fault bits the device reported). Called
        after configure, it reports the device's own answers; it reads nothing new from
        the device and never raises DeviceFault.
        """
        return {"backend": self.describe()}

    # -- helpers ---------------------------------------------------------------------------
    def _why(self) -> str:
        return f" ({self._fault_reason})" if self._fault_reason else ""

    def _require(self, state: State, op: str) -> None:
        if self._state is not state:
            raise LifecycleError(
                f"{self.describe()}: {op}() needs state {state.value}, state is "
                f"{self._state.value}" + self._why())

    def _guard(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run a hook; any exception faults the device (safe stop) and is re-raised as a
        DeviceFault of its own type."""
        try:
            return fn(*args)
        except Exception as exc:
            fault = as_device_fault(exc, self.describe())
            self.fault(str(fault))
            if fault is exc:
                raise
            raise fault from exc

    def _undo_configure(self) -> None:
        """After a failed `_on_configure`: bring what it opened to the safe state and close
        it; never raises."""
        for step in (self._safe_stop, self._on_close):
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - undoing half-built state, best effort
                log.debug("%s: undoing a failed configure: %s", self.describe(), exc)

    # -- hooks for backends ----------------------------------------------------------------
    def _on_configure(self) -> None:
        """Open the connection and check the device answers. Raise on failure (the base class
        then calls `_on_close` to undo a partial configure)."""

    def _on_activate(self) -> None:
        """Start streaming / enable motion. Actuators reset setpoints to the current state."""

    def _on_deactivate(self) -> None:
        """Stop streaming / disable motion (after `_safe_stop`)."""

    def _on_close(self) -> None:
        """Release the connection. Called once, also after a failed configure: tolerate
        half-built state. Exceptions are logged, not raised."""

    def _on_recover(self) -> None:
        """Clear the device's alarm, if it has one (raise if it cannot be cleared)."""

    def _safe_stop(self) -> None:
        """Bring the device to its safe state (actuators override this). May be called in any
        state, also before configure finished: tolerate missing connections."""

    @abstractmethod
    def _read(self):
        """Return the latest sample."""


_OPEN_ACTUATORS: weakref.WeakSet = weakref.WeakSet()


def stop_open_actuators() -> None:
    """At interpreter exit: every actuator still configured stops (arm holds, laser off)."""
    for dev in list(_OPEN_ACTUATORS):
        if dev.state not in (State.FINALIZED, State.UNCONFIGURED):
            log.warning("%s still open at exit: stopping it", dev.describe())
            try:
                dev.close()
            except Exception:  # noqa: BLE001 - keep stopping the others
                pass


atexit.register(stop_open_actuators)


class Actuator(Device):
    """A device that accepts commands (only while ACTIVE); stopped at exit if left open."""

    def configure(self) -> None:
        super().configure()
        _OPEN_ACTUATORS.add(self)

    def write(self, command) -> None:
        """Send one command.

        Raises:
            LifecycleError: the device is not ACTIVE.
            DeviceFault: the command failed (the device is then in FAULT, safely stopped).
        """
        with self._lock:
            if self._state is not State.ACTIVE:
                raise LifecycleError(
                    f"{self.describe()}: write() needs an active device, state is "
                    f"{self._state.value}" + self._why())
            self._guard(self._write, command)

    @abstractmethod
    def _write(self, command) -> None:
        """Send one command to the device."""


class Arm(Actuator):
    """A velocity-controlled arm. `write(Twist)`: tool-point twist in the base frame."""

    kind = "arm"

    def read(self) -> ArmState:
        return super().read()

    def write(self, command: Twist) -> None:
        super().write(command)

    def stop(self) -> None:
        """Zero velocity and hold now (usable in any state but FINALIZED)."""
        with self._lock:
            if self._state is not State.FINALIZED and self._state is not State.UNCONFIGURED:
                self._safe_stop()


class Camera(Device):
    """A camera. `read()` returns the latest frame (an `Image`) or None before the first."""

    kind = "camera"

    def read(self) -> Image | None:
        return super().read()


class ForceTorqueSensor(Device):
    """A 6-axis force/torque sensor. `read()` returns the latest `Wrench` (sensor frame)."""

    kind = "ft"

    def read(self) -> Wrench:
        return super().read()


class Laser(Actuator):
    """A switchable laser. `write(LaserCommand)`; its safe state is off."""

    kind = "laser"

    def read(self) -> LaserState:
        return super().read()

    def write(self, command: LaserCommand) -> None:
        super().write(command)


KINDS: dict[str, type[Device]] = {
    "arm": Arm,
    "camera": Camera,
    "ft": ForceTorqueSensor,
    "laser": Laser,
}
