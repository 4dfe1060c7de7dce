"""Backend registry: (device kind, backend name) -> a lazily imported class.

Built-in backends are listed here as import paths, so importing vfd_hal imports no hardware
library and no pybullet. Third-party packages add backends through the entry-point group
`vfd_hal.backends`; an entry point's name is `<kind>.<backend>` (e.g. `ft.robotous-rft`) and
its value `package.module:Class`. A backend whose vendor library is missing fails only when
chosen, with an error that names the missing package.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
from dataclasses import dataclass, field
from typing import Any

from pydantic import ValidationError

from vfd_hal.device import KINDS, Device, DeviceContext
from vfd_hal.errors import BackendError

ENTRY_POINT_GROUP = "vfd_hal.backends"


@dataclass(frozen=True)
class BackendSpec:
    kind: str
    name: str
    target: str  # "package.module:Class"
    requires: tuple[str, ...] = ()  # import names the backend needs (beyond vfd-hal's own)
    origin: str = "built-in"
    summary: str = ""
    _ep: Any = field(default=None, compare=False, repr=False)


_BUILTIN: tuple[BackendSpec, ...] = (
    BackendSpec("arm", "mock", "vfd_sim.mock_backends:MockArm", (), summary="kinematic PA-10"),
    BackendSpec("arm", "pybullet", "vfd_sim.pybullet_backends:PyBulletArm", ("pybullet",),
                summary="PA-10 in PyBullet"),
    BackendSpec("arm", "pa10", "vfd_drivers.pa10.driver:PA10Arm", (),
                summary="PA-10 servo controller over ARCNET (or UDP)"),
    BackendSpec("camera", "mock", "vfd_sim.mock_backends:MockCamera", ("cv2",),
                summary="pinhole render of marks and laser rings"),
    BackendSpec("camera", "pybullet", "vfd_sim.pybullet_backends:PyBulletCamera", ("pybullet",),
                summary="eye-in-hand camera in PyBullet"),
    BackendSpec("camera", "photonfocus", "vfd_drivers.photonfocus.driver:PhotonfocusCamera",
                ("harvesters", "genicam"),
                summary="Photonfocus CameraLink via GenTL + clser"),
    BackendSpec("ft", "mock", "vfd_sim.mock_backends:MockForceTorque", (),
                summary="contact force from the scenario"),
    BackendSpec("ft", "pybullet", "vfd_sim.pybullet_backends:PyBulletForceTorque", ("pybullet",),
                summary="wrist joint reaction in PyBullet"),
    BackendSpec("ft", "ati-netcan", "vfd_drivers.ati_netcan.driver:AtiNetCanSensor", ("can",),
                summary="ATI Net CAN OEM over python-can"),
    BackendSpec("laser", "mock", "vfd_sim.mock_backends:MockLaser", (), summary="on/off flag"),
    BackendSpec("laser", "pybullet", "vfd_sim.pybullet_backends:PyBulletLaser", ("pybullet",),
                summary="laser rings in PyBullet"),
    BackendSpec("laser", "lasiris", "vfd_drivers.lasiris.driver:LasirisLaser", (),
                summary="LASIRIS SNF through a TTL line (gpiod or serial RTS/DTR)"),
)

# Plants: the wiring that feeds device emulators from a simulated world (hardware in the
# loop). Lazy import paths, like the backends, so that the core imports no simulator.
_PLANTS: dict[str, str] = {"hil": "vfd_sim.hil:install"}

_plugin_cache: list[BackendSpec] | None = None


def _plugins() -> list[BackendSpec]:
    global _plugin_cache
    if _plugin_cache is None:
        found: list[BackendSpec] = []
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            kind, _, name = ep.name.partition(".")
            if kind not in KINDS or not name:
                continue  # malformed names are reported by `vfd backends`
            dist = ep.dist.name if ep.dist is not None else "?"
            found.append(BackendSpec(kind, name, ep.value, (), origin=f"plugin ({dist})",
                                     _ep=ep))
        _plugin_cache = found
    return _plugin_cache


def refresh() -> None:
    """Forget cached entry points (after installing a plugin in a running process)."""
    global _plugin_cache
    _plugin_cache = None


def backends(kind: str | None = None) -> list[BackendSpec]:
    """Every known backend, built-in first, optionally for one kind."""
    specs = list(_BUILTIN) + _plugins()
    return [s for s in specs if kind is None or s.kind == kind]


def spec(kind: str, name: str) -> BackendSpec:
    if kind not in KINDS:
        raise BackendError(f"unknown device kind {kind!r}; kinds: {', '.join(KINDS)}")
    for s in backends(kind):
        if s.name == name:
            return s
    names = ", ".join(s.name for s in backends(kind))
    raise BackendError(f"unknown {kind} backend {name!r}; available: {names}")


def missing_requirements(s: BackendSpec) -> list[str]:
    return [m for m in s.requires if importlib.util.find_spec(m) is None]


def load(kind: str, name: str) -> type[Device]:
    """Import and return the backend class, or raise a BackendError that says why not."""
    s = spec(kind, name)
    missing = missing_requirements(s)
    if missing:
        raise BackendError(
            f"{kind} backend {name!r} needs the Python package(s) {', '.join(missing)}, "
            f"which are not installed here (pip install {' '.join(_pip_name(m) for m in missing)})"
        )
    module_name, _, attr = s.target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise BackendError(
            f"{kind} backend {name!r} ({s.target}) cannot load: missing package {exc.name!r}"
        ) from exc
    cls = getattr(module, attr, None)
    if cls is None:
        raise BackendError(f"{kind} backend {name!r}: {module_name} has no {attr!r}")
    if not (isinstance(cls, type) and issubclass(cls, KINDS[kind])):
        raise BackendError(
            f"{kind} backend {name!r}: {s.target} is not a {KINDS[kind].__name__} subclass"
        )
    cls.backend_name = name
    return cls


def load_plant(name: str):
    """The plant installer `name` (`install(context, device_params)`), imported on demand."""
    try:
        target = _PLANTS[name]
    except KeyError:
        raise BackendError(f"unknown plant {name!r}; plants: {', '.join(_PLANTS)}") from None
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def _pip_name(module: str) -> str:
    return {"cv2": "opencv-python-headless", "can": "python-can", "serial": "pyserial"}.get(
        module, module
    )


def make_params(cls: type[Device], params: dict[str, Any]):
    """Validate `params` against the backend's params model."""
    try:
        return cls.Params(**params)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            msg = "unknown parameter" if err["type"] == "extra_forbidden" else err["msg"]
            lines.append(f"{loc}: {msg}")
        raise BackendError(f"{cls.kind} backend {cls.backend_name!r}: " + "; ".join(lines)) from exc


def create(kind: str, backend: str, params: dict[str, Any] | None = None,
           context: DeviceContext | None = None) -> Device:
    """Build an (unconfigured) device."""
    cls = load(kind, backend)
    return cls(make_params(cls, params or {}), context or DeviceContext())


def open_device(kind: str, backend: str, *, context: DeviceContext | None = None,
                **params: Any) -> Device:
    """Build a device by kind and backend name; `with open_device(...) as dev:` runs it.

    The returned device is UNCONFIGURED; entering it as a context manager configures and
    activates it, leaving deactivates and closes it.
    """
    return create(kind, backend, params, context)
