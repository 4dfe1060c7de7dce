"""Shared pieces for device emulators and CAN backends; third-party plugins may use them too.

* `ThreadedEmulator`: an emulator served by one background thread. It owns start/stop
  (joined, idempotent), the context-manager protocol, `running`, the fault switches every
  emulator offers (`silence()` / `resume()`, `malform_next(n)`) and a loop that survives
  its own handler: an exception while serving one request is counted (`errors`,
  `last_error`) and the emulator keeps serving, as a device's firmware does with a frame it
  cannot parse. Subclasses implement `_step()`, which waits for at most a few tens of ms.
* `CanEmulator`: a `ThreadedEmulator` on a python-can bus; subclasses implement `_handle`.
* `EmulatorParams`: base of a backend's emulator-only params, the nested model under the
  key `emulator` (`emulator: {}` = emulate with defaults; absent or null = the real device).
  `moved_to_emulator()` builds the hints that refuse the old flat keys (`emulate`,
  `emulate_*`, `emulator_*`) with what replaced them; `emulates(params)` says whether a
  backend's params start its emulator.
* `CanBusParams`: the params every CAN backend shares (interface, channel, bitrate,
  answer timeout, socketcand host/port, `emulator`) and their validation (no
  `udp_multicast`; an in-process emulator needs a bus it can open twice: `virtual` or
  `socketcan`, e.g. vcan; an emulator in its own process is reached through `socketcand`,
  vfd_hal/socketcand.py; socketcand only on loopback).
* `EmulatorProcess`: an emulator in a process of its own (`python -m MODULE …`) that prints
  its endpoint and stops when its stdin closes, so it never outlives the driver's process.
* `ManualClock`: a clock that moves only when told, to drive an emulator's timing logic
  (watchdogs, integration) deterministically in tests.
* `open_can_bus`, `drain_can`: open a bus the same way everywhere; drop queued frames with
  a frame and time budget (a flooded bus cannot hold a caller forever).

python-can is imported only inside these functions, so importing vfd_hal stays free of
hardware libraries.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any, ClassVar

from pydantic import Field, field_validator, model_validator

from vfd_hal.device import Params

if TYPE_CHECKING:
    import can

# udp_multicast leaves the loopback interface: vfd-hal never uses it.
FORBIDDEN_CAN_INTERFACES = frozenset({"udp_multicast"})
EMULATOR_CAN_INTERFACES = ("virtual", "socketcan")  # an emulator in the driver's process
PROCESS_EMULATOR_CAN_INTERFACE = "socketcand"  # an emulator in a process of its own


def check_loopback(host: str, what: str = "address") -> str:
    """`host` if it is a literal loopback address (127.0.0.0/8, ::1), else a ValueError that
    starts with `what`."""
    import ipaddress

    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"{what} {host!r} is not an IP address: give 127.0.0.1 or ::1 "
                         f"(loopback only)") from None
    if not ip.is_loopback:
        raise ValueError(f"{what} {host!r} is not loopback: only 127.0.0.1 (127.0.0.0/8) or "
                         f"::1 are allowed")
    return host


class ManualClock:
    """Time in seconds that changes only through `advance()` / `set()`; call it to read."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"a clock does not go back (dt = {dt})")
        with self._lock:
            self._t += dt
            return self._t

    def set(self, t: float) -> None:
        with self._lock:
            if t < self._t:
                raise ValueError(f"a clock does not go back ({t} < {self._t})")
            self._t = float(t)


class ThreadedEmulator:
    """Base of an emulator served by one daemon thread (see the module docstring)."""

    thread_name = "emulator"
    join_timeout_s = 2.0

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._silent = False
        self._malform = 0
        self.errors = 0  # requests whose handling raised (the emulator kept serving)
        self.last_error: BaseException | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def start(self):
        """Start serving (no-op when running); returns self."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, name=self.thread_name,
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (joined) and release what the emulator opened. Idempotent."""
        if self._thread is not None:
            self._stop.set()
            if self._thread is not threading.current_thread():
                self._thread.join(timeout=self.join_timeout_s)
            self._thread = None
        self._close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- fault switches --------------------------------------------------------------------
    def silence(self) -> None:
        """Stop answering until `resume()`."""
        with self._lock:
            self._silent = True

    def resume(self) -> None:
        with self._lock:
            self._silent = False

    @property
    def silent(self) -> bool:
        with self._lock:
            return self._silent

    def malform_next(self, n: int = 1) -> None:
        """Corrupt the next `n` replies (how, each emulator says)."""
        with self._lock:
            self._malform += n

    def _take_malform(self) -> bool:
        """Whether the reply being sent now is to be corrupted (consumes one)."""
        with self._lock:
            if self._malform > 0:
                self._malform -= 1
                return True
            return False

    # -- for subclasses --------------------------------------------------------------------
    def _step(self) -> None:
        """Serve at most one request; wait for at most a few tens of milliseconds."""
        raise NotImplementedError

    def _close(self) -> None:
        """Release sockets or buses the emulator opened (after the thread stopped)."""

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as exc:  # noqa: BLE001 - one bad request must not end the device
                if self._stop.is_set():
                    return
                self.errors += 1
                self.last_error = exc
                time.sleep(0.001)  # a persistent failure must not spin a core


class CanEmulator(ThreadedEmulator):
    """A `ThreadedEmulator` on a python-can bus.

    `bus_or_channel` is an open bus (left open by `stop()`) or a channel name opened with
    `interface`. `_step` waits up to `_poll_timeout()` for one frame and hands it (or None)
    to `_handle`.
    """

    def __init__(self, bus_or_channel: can.BusABC | str, *, interface: str = "virtual") -> None:
        super().__init__()
        if isinstance(bus_or_channel, str):
            self.bus = open_can_bus(interface, bus_or_channel)
            self._owns_bus = True
        else:
            self.bus, self._owns_bus = bus_or_channel, False

    def _poll_timeout(self) -> float:
        return 0.02

    def _step(self) -> None:
        import can

        try:
            msg = self.bus.recv(timeout=self._poll_timeout())
        except can.CanError:
            msg = None
        self._handle(msg)

    def _handle(self, msg: can.Message | None) -> None:
        raise NotImplementedError

    def send_frame(self, arbitration_id: int, data: bytes, *, error_frame: bool = False) -> bool:
        """Send one classic frame; False when the bus refused it."""
        import can

        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                          is_error_frame=error_frame)
        try:
            self.bus.send(msg, timeout=0.1)
        except can.CanError:
            return False
        return True

    def _close(self) -> None:
        if self._owns_bus:
            self.bus.shutdown()
            self._owns_bus = False


class EmulatorProcess:
    """An emulator in a process of its own: ``python -m MODULE ARGS…``.

    The child prints one line, its endpoint (starting with `expect`, e.g. ``udp://`` or
    ``socketcand://``), then serves until its stdin reaches EOF: the parent closes the pipe
    in `stop()`, and the kernel closes it when the parent dies however it dies, so the
    emulator never outlives the driver's process. A child with its own interpreter keeps its
    timing however busy the driver's interpreter is (one GIL per process). Its stderr is the
    parent's, so its errors are seen.
    """

    start_timeout_s = 60.0  # an import on a loaded machine may take seconds
    stop_timeout_s = 2.0

    def __init__(self, module: str, args: list[str], *, expect: str, name: str) -> None:
        import select
        import subprocess
        import sys

        self.name = name
        self._proc = subprocess.Popen([sys.executable, "-m", module, *args],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self._proc.stdout], [], [], self.start_timeout_s)
        line = self._proc.stdout.readline().strip() if ready else ""
        if not line.startswith(expect):
            self._proc.kill()
            code = self._proc.wait()
            said = f"said {line!r}" if ready else f"said nothing in {self.start_timeout_s:g} s"
            raise RuntimeError(f"{name} emulator process did not start ({said}, exit code "
                               f"{code})")
        self.endpoint: str = line

    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def running(self) -> bool:
        return self._proc.poll() is None

    @property
    def returncode(self) -> int | None:
        """None while it runs; its exit code (negative: killed by that signal) after."""
        return self._proc.poll()

    def exited(self, wait_s: float = 0.0) -> int | None:
        """Its exit code if it has exited within `wait_s` s, else None. A killed process's
        sockets close a little before it can be reaped (its threads still exit): after a
        broken link, wait a moment before judging."""
        import subprocess

        try:
            return self._proc.wait(timeout=wait_s) if wait_s > 0 else self._proc.poll()
        except subprocess.TimeoutExpired:
            return None

    def stop(self) -> None:
        """Close its stdin and wait for it to exit (killed if it does not). Idempotent."""
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=self.stop_timeout_s)
        except Exception:  # noqa: BLE001 - it must go
            self._proc.kill()
            self._proc.wait()
        if self._proc.stdout is not None:
            self._proc.stdout.close()


class EmulatorParams(Params):
    """Base of a backend's emulator-only params: the nested model under the key `emulator`.

    A backend declares its emulator's params in a subclass (every field with a description
    and the bounds a flat param would have) and the field `emulator: Sub | None =
    Field(None, ...)` in its params model; `emulator: {}` starts the emulator with the
    defaults, no `emulator` (or `emulator: null`) talks to the real device.

    `plant`: a cell with a scenario whose backend runs this emulator gets the
    hardware-in-the-loop plant (`sim/hil.py`), which feeds emulators from the scenario's
    models. False for emulator options that start no emulator of their own.
    """

    plant: ClassVar[bool] = True


EMULATE_MOVED = ("`emulate` moved to `emulator`: `emulate: true` is now `emulator: {}` "
                 "(the emulator's params go inside it), `emulate: false` is no `emulator` key")


def moved_to_emulator(**renamed: str) -> dict[str, str]:
    """`Params.moved_keys` for flat emulator params now in the nested `emulator` model:
    `old_key="new_field"` each; the hint for `emulate` itself is always included."""
    hints = {"emulate": EMULATE_MOVED}
    hints.update({old: f"`{old}` moved to `emulator: {{{new}: …}}`"
                  for old, new in renamed.items()})
    return hints


def emulates(params: Any) -> bool:
    """Whether a backend's params start its device's emulator (an `emulator` model given
    whose class wants the hardware-in-the-loop plant)."""
    emulator = getattr(params, "emulator", None)
    return isinstance(emulator, EmulatorParams) and emulator.plant


class CanBusParams(Params):
    """Params shared by CAN backends; subclasses add their own and may change defaults.

    A subclass with emulator params narrows `emulator` to its own `EmulatorParams`
    subclass (and extends `moved_keys` with `moved_to_emulator(...)`).
    """

    interface: str = Field("socketcan", description="python-can interface: socketcan, pcan, "
                           "kvaser, virtual, ...")
    channel: str = Field("can0", description="python-can channel, e.g. can0, PCAN_USBBUS1")
    bitrate: int = Field(1_000_000, gt=0, description="bit/s; for socketcan set it with "
                         "`ip link` (python-can ignores it there)")
    timeout_s: float = Field(0.05, gt=0.0, le=5.0, description="answer timeout per request, s")
    host: str = Field("127.0.0.1", description="interface socketcand: the server's address "
                      "(loopback only; python-can's client speaks IPv4)")
    port: int | None = Field(None, ge=1, le=65535, description="interface socketcand: the "
                             "server's TCP port (socketcand's default is 29536); none with an "
                             "emulator process, which picks a free port")
    emulator: EmulatorParams | None = Field(
        None, description="start the device's emulator on the same bus: in this process "
        "(interface virtual or socketcan) or, where the backend offers `process: true`, in a "
        "process of its own reached through interface socketcand; absent or null: the real "
        "device")
    moved_keys = moved_to_emulator()

    @field_validator("interface")
    @classmethod
    def _interface_allowed(cls, v: str) -> str:
        if v in FORBIDDEN_CAN_INTERFACES:
            raise ValueError(f"interface {v!r} is not allowed: it is not loopback-only")
        return v

    @model_validator(mode="after")
    def _emulate_needs_shared_bus(self):
        socketcand = self.interface == PROCESS_EMULATOR_CAN_INTERFACE
        if not socketcand and (self.port is not None or self.host != "127.0.0.1"):
            raise ValueError(f"host and port are for interface socketcand, not "
                             f"{self.interface!r}")
        if socketcand:
            check_loopback(self.host, "host: the socketcand server's address")
            if len(self.channel) > 16 or any(c.isspace() or c in "<>" for c in self.channel):
                raise ValueError(f"channel {self.channel!r}: a socketcand bus name has at most "
                                 f"16 characters, no spaces, no '<' or '>'")
        in_process = self.emulator is not None and not getattr(self.emulator, "process", False)
        if in_process and self.interface not in EMULATOR_CAN_INTERFACES:
            hint = (" or `emulator: {process: true}` with interface socketcand"
                    if "process" in type(self.emulator).model_fields else "")
            raise ValueError(
                f"emulator needs interface virtual or socketcan (a vcan device), not "
                f"{self.interface!r}: the emulator must open the same bus a second time{hint}")
        if self.emulator is not None and not in_process:
            if not socketcand:
                raise ValueError(f"emulator.process: true needs interface socketcand (the "
                                 f"emulator process serves the bus over loopback TCP), not "
                                 f"{self.interface!r}")
            if self.port is not None:
                raise ValueError("port: leave it out with `emulator: {process: true}`: the "
                                 "emulator process picks a free port")
        elif socketcand and self.port is None:
            raise ValueError("interface socketcand needs `port`, the socketcand server's TCP "
                             "port (and `host`, default 127.0.0.1)")
        return self


def open_can_bus(interface: str, channel: str, *, bitrate: int | None = None,
                 filters: list[dict[str, Any]] | None = None, host: str | None = None,
                 port: int | None = None) -> can.BusABC:
    """Open a python-can bus that never receives its own frames.

    Raises ValueError for a forbidden interface, can.CanError / OSError when it cannot open.
    On `virtual`, a driver and an emulator in one process see only each other's frames.
    `socketcand` needs `host` (loopback only) and `port`; it is opened with python-can's
    `tcp_tune` (TCP_NODELAY, TCP_QUICKACK), without which a reply of two frames may wait
    for a delayed ACK.
    """
    import can

    if interface in FORBIDDEN_CAN_INTERFACES:
        raise ValueError(f"CAN interface {interface!r} is not allowed (it is not loopback-only)")
    kwargs: dict[str, Any] = {"receive_own_messages": False}
    if bitrate is not None:
        kwargs["bitrate"] = bitrate
    if filters is not None:
        kwargs["can_filters"] = filters
    if interface == PROCESS_EMULATOR_CAN_INTERFACE:
        if host is None or port is None:
            raise ValueError("CAN interface socketcand needs host and port")
        kwargs.update(host=check_loopback(host, "socketcand host"), port=port, tcp_tune=True)
    return can.Bus(interface=interface, channel=channel, **kwargs)


def drain_can(bus: can.BusABC, *, max_frames: int | None = None,
              budget_s: float | None = None) -> tuple[int, bool]:
    """Drop queued frames; returns (frames dropped, queue found empty).

    Stops at an empty queue, after `max_frames`, or after `budget_s` seconds, whichever
    comes first, so a flood cannot hold the caller.
    """
    end = None if budget_s is None else time.monotonic() + budget_s
    n = 0
    while max_frames is None or n < max_frames:
        if end is not None and time.monotonic() > end:
            return n, False
        if bus.recv(timeout=0.0) is None:
            return n, True
        n += 1
    return n, False
