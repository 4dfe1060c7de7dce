"""Device interfaces and their lifecycle.

Every backend subclasses one of `Arm`, `Camera`, `ForceTorqueSensor` or `Laser` and fills in
the `_on_*` hooks and `_read` / `_write`. The base class enforces the lifecycle, so backends
cannot get it wrong:

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE
    ACTIVE --deactivate--> INACTIVE;  any --close--> FINALIZED
    any --fault(reason)--> FAULT --recover--> INACTIVE

* `read()` works in INACTIVE and ACTIVE; `write()` only in ACTIVE.
* A `DeviceFault` raised by a hook faults the device: `_safe_stop()` runs (arm: zero velocity
  and hold; laser: off) and the fault is re-raised. Leaving FAULT takes an explicit
  `recover()`, and commands need a new `activate()`, which resets the command setpoint to the
  current state so an arm never jumps.
* `with device:` configures and activates, and on exit deactivates and closes.
"""

from __future__ import annotations

import enum
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict

from vfd_hal.errors import DeviceFault, LifecycleError
from vfd_hal.types import ArmState, Image, LaserCommand, LaserState, Twist, Wrench


class State(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    FINALIZED = "finalized"


class Params(BaseModel):
    """Base of every backend's params model: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)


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

    def __init__(self, params: Params | None = None, context: DeviceContext | None = None):
        self.params = params if params is not None else self.Params()
        self.context = context if context is not None else DeviceContext()
        self._state = State.UNCONFIGURED
        self._fault_reason: str | None = None
        self._lock = threading.RLock()

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self._state

    @property
    def fault_reason(self) -> str | None:
        return self._fault_reason

    def configure(self) -> None:
        with self._lock:
            self._require(State.UNCONFIGURED, "configure")
            self._guard(self._on_configure)
            self._state = State.INACTIVE

    def activate(self) -> None:
        with self._lock:
            self._require(State.INACTIVE, "activate")
            self._guard(self._on_activate)
            self._state = State.ACTIVE

    def deactivate(self) -> None:
        with self._lock:
            if self._state is not State.ACTIVE:
                return
            try:
                self._safe_stop()
            finally:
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
            except Exception:  # noqa: BLE001 - closing must finish even if the stop failed
                pass
            finally:
                try:
                    if self._state is not State.UNCONFIGURED:
                        self._on_close()
                finally:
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
        """Leave FAULT after the cause is gone; the device is INACTIVE afterwards."""
        with self._lock:
            self._require(State.FAULT, "recover")
            self._on_recover()
            self._fault_reason = None
            self._state = State.INACTIVE

    def __enter__(self):
        if self._state is State.UNCONFIGURED:
            self.configure()
        if self._state is State.INACTIVE:
            self.activate()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.deactivate()
        finally:
            self.close()

    # -- data ------------------------------------------------------------------------------
    def read(self):
        """The latest sample or state. Allowed while INACTIVE or ACTIVE."""
        with self._lock:
            if self._state not in (State.INACTIVE, State.ACTIVE):
                raise LifecycleError(
                    f"{self.describe()}: read() needs an inactive or active device, state is "
                    f"{self._state.value}"
                    + (f" ({self._fault_reason})" if self._fault_reason else "")
                )
            return self._guard(self._read)

    def describe(self) -> str:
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
    def _require(self, state: State, op: str) -> None:
        if self._state is not state:
            raise LifecycleError(
                f"{self.describe()}: {op}() needs state {state.value}, state is "
                f"{self._state.value}" + (f" ({self._fault_reason})" if self._fault_reason else "")
            )

    def _guard(self, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except DeviceFault as exc:
            self.fault(str(exc))
            raise

    # -- hooks for backends ----------------------------------------------------------------
    def _on_configure(self) -> None:
        """Open the connection and check the device answers."""

    def _on_activate(self) -> None:
        """Start streaming / enable motion. Actuators reset setpoints to the current state."""

    def _on_deactivate(self) -> None:
        """Stop streaming / disable motion."""

    def _on_close(self) -> None:
        """Release the connection."""

    def _on_recover(self) -> None:
        """Clear the device's alarm, if it has one."""

    def _safe_stop(self) -> None:
        """Bring the device to its safe state (actuators override this)."""

    @abstractmethod
    def _read(self):
        """Return the latest sample."""


class Actuator(Device):
    """A device that accepts commands (only while ACTIVE)."""

    def write(self, command) -> None:
        with self._lock:
            if self._state is not State.ACTIVE:
                raise LifecycleError(
                    f"{self.describe()}: write() needs an active device, state is "
                    f"{self._state.value}"
                    + (f" ({self._fault_reason})" if self._fault_reason else "")
                )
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
