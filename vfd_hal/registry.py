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
from vfd_hal.errors import BackendError, ParamsError
from vfd_hal.validation import FieldError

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
                summary="Photonfocus CameraLink via GenTL, GenICam SFNC features"),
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

_plugin_cache: tuple[list[BackendSpec], list[tuple[str, str]]] | None = None


def _scan_plugins() -> tuple[list[BackendSpec], list[tuple[str, str]]]:
    """Accepted plugin backends, and the rejected entry points with the reason."""
    builtin = {(s.kind, s.name) for s in _BUILTIN}
    found: list[BackendSpec] = []
    rejected: list[tuple[str, str]] = []
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = ep.dist.name if ep.dist is not None else "?"
        label = f"{ep.name} = {ep.value} ({dist})"
        kind, dot, name = ep.name.partition(".")
        if not dot or not name or not kind:
            rejected.append((label, "name must be <kind>.<backend>, e.g. ft.my-sensor"))
            continue
        if kind not in KINDS:
            rejected.append((label, f"unknown kind {kind!r} (kinds: {', '.join(KINDS)})"))
            continue
        if ":" not in ep.value:
            rejected.append((label, "value must be package.module:Class"))
            continue
        if (kind, name) in builtin:
            # A plugin may not replace a built-in: `open_device` would silently give one or
            # the other. Publish it under another name.
            rejected.append((label, f"shadows the built-in backend {kind}.{name}"))
            continue
        twin = next((s for s in found if (s.kind, s.name) == (kind, name)), None)
        if twin is not None:
            rejected.append((label, f"{kind}.{name} is already provided by {twin.origin}"))
            continue
        found.append(BackendSpec(kind, name, ep.value, (), origin=f"plugin ({dist})", _ep=ep))
    return found, rejected


def _plugins() -> list[BackendSpec]:
    global _plugin_cache
    if _plugin_cache is None:
        _plugin_cache = _scan_plugins()
    return _plugin_cache[0]


def rejected_plugins() -> list[tuple[str, str]]:
    """Entry points of the `vfd_hal.backends` group that were refused, with the reason."""
    _plugins()
    assert _plugin_cache is not None
    return list(_plugin_cache[1])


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
    """Import and return the backend class.

    Raises:
        BackendError: unknown kind or backend, missing vendor package, or a target that is
            not a subclass of the kind's interface.
    """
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
    """Validate `params` against the backend's params model.

    Raises:
        ParamsError: naming each bad parameter.
    """
    try:
        return cls.Params(**params)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = tuple(err["loc"])
            msg = "unknown parameter" if err["type"] == "extra_forbidden" else err["msg"]
            origin = err.get("ctx", {}).get("error")
            if isinstance(origin, FieldError):  # a validator blamed a key below the model
                loc, msg = loc + origin.loc, str(origin)
            lines.append(f"{'.'.join(str(p) for p in loc)}: {msg}" if loc else msg)
        name = getattr(cls, "backend_name", cls.__name__)
        raise ParamsError(f"{cls.kind} backend {name!r}: " + "; ".join(lines)) from exc


def summary_of(s: BackendSpec, cls: type[Device] | None = None) -> str:
    """The one-line description of a backend: the registry's, else the class's `summary`,
    else the first line of its docstring."""
    if s.summary:
        return s.summary
    if cls is None:
        return ""
    declared = getattr(cls, "summary", "")
    if isinstance(declared, str) and declared.strip():
        return declared.strip()
    doc = (cls.__doc__ or "").strip().splitlines()
    return doc[0].strip() if doc else ""


def params_reference(cls: type[Device]) -> list[dict[str, Any]]:
    """Every param of a backend: name (dotted for nested models), type, default, range,
    description, from its pydantic model."""
    return _model_fields(cls.Params, "")


def _model_fields(model, prefix: str) -> list[dict[str, Any]]:
    import annotated_types as at
    from pydantic import BaseModel

    rows = []
    for name, f in model.model_fields.items():
        ann = f.annotation
        nested = _nested_model(ann)
        bounds = []
        for m in f.metadata:
            for attr, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
                v = getattr(m, attr, None)
                if v is not None and isinstance(m, (at.Ge, at.Gt, at.Le, at.Lt, at.Interval)):
                    bounds.append(f"{sym} {v}")
        default = None if f.is_required() else f.get_default(call_default_factory=True)
        if isinstance(default, BaseModel):
            default = default.model_dump(mode="json")
        rows.append({"name": prefix + name, "type": _type_name(ann),
                     "required": f.is_required(), "default": default,
                     "range": ", ".join(bounds), "description": f.description or ""})
        if nested is not None:
            rows += _model_fields(nested, f"{prefix}{name}.")
    return rows


def _nested_model(ann):
    import typing

    from pydantic import BaseModel

    for a in (ann, *typing.get_args(ann)):
        if isinstance(a, type) and issubclass(a, BaseModel):
            return a
    return None


def _type_name(ann) -> str:
    import types
    import typing

    if ann is type(None):
        return "None"
    if isinstance(ann, type):
        return ann.__name__
    origin = typing.get_origin(ann)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(ann))
    if origin in (typing.Union, types.UnionType):  # a nested model by its name, not its path
        return " | ".join(_type_name(a) for a in typing.get_args(ann))
    return str(ann).replace("typing.", "")


def create(kind: str, backend: str, params: dict[str, Any] | None = None,
           context: DeviceContext | None = None) -> Device:
    """Build an (unconfigured) device.

    Raises:
        BackendError: unknown backend or missing package; ParamsError: bad params.
    """
    cls = load(kind, backend)
    return cls(make_params(cls, params or {}), context or DeviceContext())


def open_device(kind: str, backend: str, *, context: DeviceContext | None = None,
                **params: Any) -> Device:
    """Build a device by kind and backend name; `with open_device(...) as dev:` runs it.

    The returned device is UNCONFIGURED; entering it as a context manager configures and
    activates it, leaving deactivates and closes it.

    Raises:
        BackendError: the kind or backend is unknown, or its vendor package is missing.
        ParamsError: a param is unknown or invalid (the message names each one).
    """
    return create(kind, backend, params, context)
