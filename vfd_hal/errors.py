"""Exceptions raised by vfd-hal. Each says what went wrong and where.

The tree (python-can style: catch the branch you can handle)::

    VfdError
     ├── ConfigError        a config, scenario or calibration file is invalid (file, line, key)
     ├── BackendError       a backend is unknown or cannot load here (missing package)
     │    └── ParamsError   … or its params are invalid (also a ValueError)
     ├── LifecycleError     an operation the device's lifecycle state does not allow
     ├── DeviceFault        the device failed (bad status, malformed data, disconnect);
     │    │                 optional status `code`; `device` is the kind:backend prefix
     │    └── DeviceTimeout … by not answering in time (also a TimeoutError)
     ├── InputError         a user-supplied data file (CSV, image, bag) is malformed
     ├── TransportError     a zenoh session cannot be opened (vfd_hal.transport)
     └── CodecError         a payload cannot be decoded or encoded (vfd_hal.codec)

Any other exception a backend's hook raises (an `OSError` from a socket, a `ValueError` from
a parser) reaches the caller as a `DeviceFault` that is also of the original type
(`device.Device` wraps it), so `except DeviceFault` and `except OSError` both catch it.
"""

from __future__ import annotations


class VfdError(Exception):
    """Base class of every vfd-hal error."""


class ConfigError(VfdError):
    """A config or scenario file is invalid. `str()` is `file:line: key.path: message`."""

    def __init__(self, message: str, *, file: str | None = None, line: int | None = None,
                 key: str | None = None) -> None:
        self.file, self.line, self.key, self.detail = file, line, key, message
        where = ""
        if file:
            where = f"{file}:{line}: " if line else f"{file}: "
        super().__init__(f"{where}{key + ': ' if key else ''}{message}")


class BackendError(VfdError):
    """A backend is unknown or cannot load here (e.g. its vendor package is missing)."""


class ParamsError(BackendError, ValueError):
    """A backend's params are invalid; the message names each bad parameter."""


class LifecycleError(VfdError):
    """An operation was requested in a lifecycle state that does not allow it."""


class DeviceFault(VfdError):
    """The device failed (timeout, bad status, malformed data, disconnect).

    `code` is the device's own status or error code where it has one (shown as
    ``[code 0x8820]``); `device` is the ``kind:backend`` prefix, set by the device base
    class when the fault leaves a backend's hook, so backends need not build it.
    """

    def __init__(self, message: str = "", *, code: int | str | None = None,
                 device: str | None = None) -> None:
        super().__init__(message)
        self.message, self.code, self.device = str(message), code, device

    def __str__(self) -> str:
        msg = self.message
        if self.device and not msg.startswith(self.device):
            msg = f"{self.device}: {msg}"
        if self.code is not None:
            code = f"{self.code:#06x}" if isinstance(self.code, int) else str(self.code)
            msg = f"{msg} [code {code}]"
        return msg


class DeviceTimeout(DeviceFault, TimeoutError):
    """The device did not answer in time."""


class InputError(VfdError):
    """A user-supplied data file (CSV, image) is unreadable or malformed."""


_WRAPPERS: dict[type, type] = {}


def as_device_fault(exc: Exception, device: str) -> DeviceFault:
    """`exc` as a DeviceFault for `device`, keeping its type.

    A DeviceFault gets the device prefix; any other exception becomes an instance of a
    subclass of both DeviceFault and its own type (e.g. `OSError`), with the same args, the
    original as `__cause__`, and the message ``"<Type>: <text>"``.
    """
    if isinstance(exc, DeviceFault):
        if exc.device is None:
            exc.device = device
        return exc
    cls = type(exc)
    wrapper = _WRAPPERS.get(cls)
    if wrapper is None:
        try:
            wrapper = type(cls.__name__, (DeviceFault, cls),
                           {"__module__": cls.__module__, "__str__": DeviceFault.__str__,
                            "__doc__": f"{cls.__name__} raised by a device (a DeviceFault)."})
        except TypeError:  # an exception type that cannot be a second base (layout)
            wrapper = DeviceFault
        _WRAPPERS[cls] = wrapper
    new = None
    if wrapper is not DeviceFault:
        try:
            new = wrapper.__new__(wrapper, *exc.args)
            cls.__init__(new, *exc.args)  # e.g. OSError's errno and strerror
        except Exception:  # noqa: BLE001 - a constructor with other needs: plain fault
            new = None
    if new is None:
        new = DeviceFault.__new__(DeviceFault)
        Exception.__init__(new, str(exc))
    new.message = f"{cls.__name__}: {exc}" if str(exc) else cls.__name__
    new.code, new.device = None, device
    new.__cause__ = exc
    return new
