"""TTL lines that switch the laser: a GPIO line, a serial port's RTS/DTR, or an emulator.

A line works with *electrical* levels (True = asserted/high); polarity (active-high or
active-low laser input) is the driver's business. `line` specs:

* `gpio:/dev/gpiochip0:17` — offset 17 of a GPIO chip, through libgpiod's v2 Python API
  (package `gpiod`): `gpiod.request_lines(path, consumer=..., config={offset:
  gpiod.LineSettings(direction=Direction.OUTPUT, output_value=Value.INACTIVE)})`, then
  `request.set_value(offset, Value.ACTIVE|INACTIVE)` / `get_value(offset)` (libgpiod
  bindings/python, https://git.kernel.org/pub/scm/libs/libgpiod/libgpiod.git; kernel GPIO v2
  uAPI: docs.kernel.org/userspace-api/gpio/gpio-v2-line-set-values-ioctl.html). The line is
  requested with its output already inactive, so the laser never flashes while opening.
* `serial:/dev/ttyUSB0:rts` or `...:dtr` — a modem-control output of a serial port through
  pyserial (`Serial.rts` / `Serial.dtr`; https://pyserial.readthedocs.io/en/latest/
  pyserial_api.html). pyserial asserts RTS and DTR when it opens a port unless they are set
  beforehand, so both are set inactive *before* `open()`. Level True = signal asserted;
  note that at the TTL pin of a typical USB-serial adapter an asserted RTS/DTR is *low*
  (the RS-232 logic is inverted), which is what the driver's `active_low` is for.
  pyserial cannot read an output back, so `get()` returns the commanded state.
* `emulated` / `emulated:NAME` — `drivers.lasiris.emulator.EmulatedLine`.

A missing `gpiod` or `pyserial` raises BackendError naming the package, and only when that
kind of line is chosen.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Protocol

from vfd_drivers.lasiris.emulator import EmulatedLine, get_line
from vfd_hal.errors import BackendError, DeviceFault

CONSUMER = "vfd-hal-lasiris"


class TtlLine(Protocol):
    """An output line. `get()` returns the level read back (or commanded, see each type)."""

    supports_readback: bool

    def set(self, level: bool) -> None: ...

    def get(self) -> bool: ...

    def close(self) -> None: ...

    def describe(self) -> str: ...


def _import(module: str, package: str, spec: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise BackendError(
            f"laser line {spec!r} needs the Python package {package!r}, which is not "
            f"installed here (pip install {package})"
        ) from exc


class GpioLine:
    """One GPIO output through libgpiod v2."""

    supports_readback = True  # get_value() on an output returns the driven value

    def __init__(self, chip: str, offset: int, spec: str) -> None:
        gpiod = _import("gpiod", "gpiod", spec)
        from gpiod.line import Direction, Value  # noqa: PLC0415 - only after the check

        self._value = Value
        self.chip, self.offset = chip, offset
        try:
            self._request = gpiod.request_lines(
                chip,
                consumer=CONSUMER,
                config={offset: gpiod.LineSettings(direction=Direction.OUTPUT,
                                                   output_value=Value.INACTIVE)},
            )
        except (OSError, ValueError) as exc:
            raise DeviceFault(f"laser line {spec}: cannot request GPIO line: {exc}") from exc

    def set(self, level: bool) -> None:
        try:
            self._request.set_value(self.offset,
                                    self._value.ACTIVE if level else self._value.INACTIVE)
        except OSError as exc:
            raise DeviceFault(f"laser line {self.describe()}: set failed: {exc}") from exc

    def get(self) -> bool:
        try:
            return self._request.get_value(self.offset) == self._value.ACTIVE
        except OSError as exc:
            raise DeviceFault(f"laser line {self.describe()}: read failed: {exc}") from exc

    def close(self) -> None:
        self._request.release()

    def describe(self) -> str:
        return f"gpio:{self.chip}:{self.offset}"


class SerialControlLine:
    """The RTS or DTR output of a serial port, through pyserial."""

    supports_readback = False

    def __init__(self, port: str, signal: str, spec: str) -> None:
        serial = _import("serial", "pyserial", spec)
        self.port, self.signal = port, signal
        ser = serial.Serial()
        ser.port = port
        # Set both outputs inactive before open(): pyserial applies them on open, otherwise
        # it would assert them (and switch the laser on) for a moment.
        ser.rts = False
        ser.dtr = False
        try:
            ser.open()
        except (OSError, serial.SerialException) as exc:
            raise DeviceFault(f"laser line {spec}: cannot open serial port: {exc}") from exc
        self._ser = ser
        self._level = False

    def set(self, level: bool) -> None:
        try:
            setattr(self._ser, self.signal, bool(level))
        except OSError as exc:
            raise DeviceFault(f"laser line {self.describe()}: set failed: {exc}") from exc
        self._level = bool(level)

    def get(self) -> bool:
        return self._level

    def close(self) -> None:
        self._ser.close()

    def describe(self) -> str:
        return f"serial:{self.port}:{self.signal}"


def parse_line_spec(spec: str) -> tuple[str, str, str]:
    """Split a `line` spec into (kind, where, which); ValueError says what is wrong."""
    kind, _, rest = spec.partition(":")
    if kind == "emulated":
        return kind, rest, ""
    if kind == "gpio":
        chip, _, offset = rest.rpartition(":")
        if not chip or not offset.isdigit():
            raise ValueError(f"bad GPIO line {spec!r}: expected gpio:/dev/gpiochipN:OFFSET")
        return kind, chip, offset
    if kind == "serial":
        port, _, signal = rest.rpartition(":")
        if not port or signal.lower() not in ("rts", "dtr"):
            raise ValueError(f"bad serial line {spec!r}: expected serial:PORT:rts or "
                             f"serial:PORT:dtr")
        return kind, port, signal.lower()
    raise ValueError(f"unknown laser line {spec!r}: expected gpio:CHIP:OFFSET, "
                     f"serial:PORT:rts|dtr, emulated or emulated:NAME")


def open_line(spec: str, *, emulator_log: str | Path | None = None) -> TtlLine:
    """Open the line described by `spec` (see the module docstring)."""
    try:
        kind, where, which = parse_line_spec(spec)
    except ValueError as exc:
        raise BackendError(str(exc)) from exc
    if kind == "emulated":
        return get_line(where, emulator_log) if where else EmulatedLine(log_path=emulator_log)
    if kind == "gpio":
        return GpioLine(where, int(which), spec)
    return SerialControlLine(where, which, spec)
