"""LASIRIS SNF laser (660 nm, 7 concentric circles in the paper's cell) switched by a TTL line.

The SNF's modulation input takes a TTL level; this driver drives it through one line (see
`drivers.lasiris.lines`): `line: "gpio:/dev/gpiochip0:17"`, `"serial:/dev/ttyUSB0:rts"` or
`"emulated"` (options of the emulated line, e.g. its log file, under `emulator:`).
`active_low: true` when the laser emits on a low level.

Safety: the line is driven to "off" as soon as it is opened (configure), on deactivate,
close, fault, when the driver object is garbage-collected, and at interpreter exit (an
`atexit` hook walks a weak registry of open lasers). A hard kill (SIGKILL, os._exit, power
loss of the host) cannot be caught in software: wire the laser's interlock for that.
`read()` reports the level read back from the line where the line type can (GPIO,
emulator), otherwise the commanded level; a read-back that disagrees with the command is
a fault.
"""

from __future__ import annotations

import atexit
import logging
import threading
import weakref
from typing import ClassVar

from pydantic import Field, field_validator, model_validator

from vfd_drivers.lasiris.lines import TtlLine, open_line, parse_line_spec
from vfd_hal.device import Laser, Params
from vfd_hal.emulation import EmulatorParams
from vfd_hal.errors import DeviceFault
from vfd_hal.types import Header, LaserCommand, LaserState
from vfd_hal.validation import FieldError

log = logging.getLogger(__name__)


class LasirisEmulatorParams(EmulatorParams):
    """Options of an emulated line (`line: emulated[:NAME]`, `vfd_drivers.lasiris.emulator`).

    The line spec chooses the emulated line (it is the line's address), so these start no
    emulator of their own and need no hardware-in-the-loop plant."""

    plant: ClassVar[bool] = False

    log: str | None = Field(None, description="append each level change (with its time) to "
                            "this file")


class LasirisParams(Params):
    line: str = Field("emulated", description="TTL enable line: gpio:/dev/gpiochipN:OFFSET, "
                      "serial:PORT:rts|dtr, or emulated[:NAME]")
    active_low: bool = Field(False, description="the laser is on when the line is low")
    emulator: LasirisEmulatorParams | None = Field(
        None, description="options of an emulated line (line: emulated[:NAME] only)")
    frame_id: str = Field("laser", description="frame_id of the published laser states")

    moved_keys = {"emulator_log": "`emulator_log` moved to `emulator: {log: …}`"}

    @field_validator("line")
    @classmethod
    def _check_line(cls, v: str) -> str:
        parse_line_spec(v)
        return v

    @model_validator(mode="after")
    def _emulator_needs_emulated_line(self) -> LasirisParams:
        if self.emulator is not None and parse_line_spec(self.line)[0] != "emulated":
            raise FieldError(("emulator",), f"applies to emulated lines only (line: emulated "
                             f"or emulated:NAME), not {self.line!r}")
        return self


_OPEN: weakref.WeakSet[LasirisLaser] = weakref.WeakSet()
_OPEN_LOCK = threading.Lock()


def _switch_all_off() -> None:
    """atexit hook: every laser still open goes off."""
    with _OPEN_LOCK:
        lasers = list(_OPEN)
    for laser in lasers:
        laser.emergency_off()


atexit.register(_switch_all_off)


def _line_off(line: TtlLine, off_level: bool) -> None:
    """weakref.finalize callback: must not reference the laser object itself."""
    try:
        line.set(off_level)
    except Exception:  # noqa: BLE001 - best effort while the object is being collected
        pass


class LasirisLaser(Laser):
    """A laser on a TTL line. `write(LaserCommand(on=True))` emits; safe state is off."""

    Params = LasirisParams

    def __init__(self, params=None, context=None):
        super().__init__(params, context)
        self.line: TtlLine | None = None
        self._commanded = False
        self._seq = 0
        self._finalizer: weakref.finalize | None = None

    # -- levels ----------------------------------------------------------------------------
    def _level_for(self, on: bool) -> bool:
        return on != self.params.active_low

    def _drive(self, on: bool) -> None:
        if self.line is None:
            raise DeviceFault("line not open")
        level = self._level_for(on)
        self.line.set(level)
        self._commanded = on
        if self.line.supports_readback and self.line.get() != level:
            raise DeviceFault(
                f"line {self.line.describe()} reads back "
                f"{int(not level)} after driving {int(level)} (wiring or driver fault)"
            )

    def emergency_off(self) -> None:
        """Drive the line off now, whatever the lifecycle state; never raises."""
        line = self.line
        if line is None:
            return
        try:
            line.set(self._level_for(False))
            self._commanded = False
        except Exception as exc:  # noqa: BLE001 - last line of defence, log and go on
            log.error("%s: could not switch the laser off: %s", self.describe(), exc)

    # -- lifecycle hooks -------------------------------------------------------------------
    def _on_configure(self) -> None:
        emu = self.params.emulator
        self.line = open_line(self.params.line, emulator_log=emu.log if emu else None)
        self._drive(False)
        with _OPEN_LOCK:
            _OPEN.add(self)
        self._finalizer = weakref.finalize(self, _line_off, self.line, self._level_for(False))
        self._finalizer.atexit = False  # exit is handled by _switch_all_off

    def _on_activate(self) -> None:
        self._drive(False)  # a new activation starts dark, whatever happened before

    def _safe_stop(self) -> None:
        self._drive(False)

    def _on_close(self) -> None:
        try:
            self.emergency_off()
        finally:
            with _OPEN_LOCK:
                _OPEN.discard(self)
            if self._finalizer is not None:
                self._finalizer.detach()
            if self.line is not None:
                self.line.close()

    def _write(self, command: LaserCommand) -> None:
        if not isinstance(command, LaserCommand):
            raise TypeError(f"write() takes a LaserCommand, "
                            f"got {type(command).__name__}")
        self._drive(bool(command.on))

    def identity(self) -> dict:
        """The TTL line, its polarity and read-back, and the level it is at. The SNF has no
        data interface: no serial number or firmware to ask for."""
        out = {**super().identity(), "model": "LASIRIS SNF on a TTL modulation line",
               "line": self.line.describe() if self.line is not None else self.params.line,
               "active_low": self.params.active_low}
        if self.line is not None:
            out["readback"] = bool(self.line.supports_readback)
            status = {"commanded_on": self._commanded}
            if self.line.supports_readback:
                status["line_level"] = int(self.line.get())
            out["status"] = status
        return out

    def _read(self) -> LaserState:
        assert self.line is not None
        if self.line.supports_readback:
            on = self.line.get() == self._level_for(True)
        else:
            on = self._commanded
        self._seq += 1
        return LaserState(on, Header(self.context.now(), self._seq, self.params.frame_id))
