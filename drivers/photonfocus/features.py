"""Camera settings through the GenICam node map of the remote device, with SFNC names.

A CameraLink camera reaches GenICam through the frame grabber's GenTL producer: the
producer's CLProtocol module (GenICam CLProtocol) talks to the camera over the CameraLink
serial line and exposes the camera's features as the *remote device* node map, which
harvesters returns as `ImageAcquirer.remote_device.node_map`. Photonfocus' own serial
protocol is closed (its pfcam library wraps it: pyLabLib docs/devices/PhotonFocus.rst), so
the driver never writes the serial line itself: every setting goes through this node map.

Feature names are those of the GenICam Standard Features Naming Convention (SFNC 2.x):
`PixelFormat`; ROI `Width`, `Height`, `OffsetX`, `OffsetY` (offsets go to 0 first, then the
size, then the offsets, so that every step stays on the sensor); `ExposureAuto` = Off, then
`ExposureTime` (µs; `ExposureTimeAbs` of SFNC 1.x as a fallback name);
`AcquisitionFrameRateEnable` = True, then `AcquisitionFrameRate` (Hz;
`AcquisitionFrameRateAbs`); `TriggerSelector` = FrameStart, `TriggerMode`, `TriggerSource`;
`TriggerSoftware` (a command) for a software trigger.

A setting the configuration asks for must reach the camera: where the node map has no
writable node of that name (nor its fallback name), `apply()` raises `FeatureMissing`, a
BackendError that names the feature, the param that asked for it and the features the
device does offer. Integers snap to the node's increment and range (the driver then resizes
frames to the configured size and logs it); floats are accepted when the camera's read-back
is within 1 % (cameras round exposure to their clock). Nothing the configuration leaves
unset is touched.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from vfd_hal.errors import BackendError, DeviceFault

log = logging.getLogger(__name__)

RW, WO = 4, 2  # GenApi EAccessMode values that allow writing
SFNC_ALIASES = {"ExposureTime": ("ExposureTime", "ExposureTimeAbs"),
                "AcquisitionFrameRate": ("AcquisitionFrameRate", "AcquisitionFrameRateAbs")}
REPORTED = ("Width", "Height", "OffsetX", "OffsetY", "PixelFormat", "ExposureTime",
            "AcquisitionFrameRate", "TriggerMode", "TriggerSource")


class FeatureMissing(BackendError):
    """The camera's node map lacks a feature the configuration needs."""


@dataclass(frozen=True)
class Settings:
    """What the configuration asks for (None: leave the camera's value)."""

    pixel_format: str | None = None
    width: int | None = None
    height: int | None = None
    offset_x: int | None = None
    offset_y: int | None = None
    exposure_us: float | None = None
    frame_rate_hz: float | None = None
    trigger: str = "off"  # off | software | hardware
    trigger_source: str | None = None


def _access(node: Any) -> int:
    inner = getattr(node, "node", node)
    try:
        return int(inner.get_access_mode())
    except Exception:  # noqa: BLE001 - a node without access info: assume read/write
        return RW


class NodeMap:
    """A thin, checked view of a GenICam node map (harvesters' or any object with
    `has_node(name)` and `get_node(name)` returning nodes with `.value`)."""

    def __init__(self, node_map: Any, where: str = "") -> None:
        self.nm = node_map
        self.where = f"{where}: " if where else ""  # message prefix (the device adds its own)

    def has(self, name: str) -> bool:
        try:
            return bool(self.nm.has_node(name))
        except Exception:  # noqa: BLE001
            return False

    def writable(self, name: str) -> bool:
        return self.has(name) and _access(self.nm.get_node(name)) in (RW, WO)

    def get(self, name: str) -> Any:
        """The node's value, or None when the node is missing or unreadable."""
        if not self.has(name):
            return None
        try:
            return self.nm.get_node(name).value
        except Exception:  # noqa: BLE001 - not readable now
            return None

    def names(self) -> list[str]:
        """The features of the standard list that the device offers (for messages)."""
        known = ("Width", "Height", "OffsetX", "OffsetY", "PixelFormat", "ExposureTime",
                 "ExposureTimeAbs", "ExposureAuto", "AcquisitionFrameRate",
                 "AcquisitionFrameRateAbs", "TriggerSelector", "TriggerMode", "TriggerSource",
                 "TriggerSoftware")
        return [n for n in known if self.has(n)]

    def resolve(self, feature: str, param: str) -> str:
        """The writable node name for `feature` (or its SFNC fallback), else FeatureMissing."""
        for name in SFNC_ALIASES.get(feature, (feature,)):
            if self.writable(name):
                return name
        looked = " / ".join(SFNC_ALIASES.get(feature, (feature,)))
        raise FeatureMissing(
            f"{self.where}`{param}` needs the GenICam feature {looked}, which the camera's "
            f"node map does not offer as writable (it offers: "
            f"{', '.join(self.names()) or 'none of the standard features'}); remove "
            f"`{param}` from the config or use a camera and producer that have it")

    def set(self, name: str, value: Any) -> Any:
        """Write `value` (integers snapped to the node's increment/range); returns what
        the node reads back."""
        node = self.nm.get_node(name)
        try:
            if isinstance(value, int) and not isinstance(value, bool) and hasattr(node, "inc"):
                lo, hi, inc = int(node.min), int(node.max), max(1, int(node.inc))
                value = int(min(max(lo + round((value - lo) / inc) * inc, lo), hi))
            elif isinstance(value, float) and hasattr(node, "min"):
                if not float(node.min) <= value <= float(node.max):
                    raise ValueError(f"{value} outside [{node.min}, {node.max}]")
            elif isinstance(value, str) and hasattr(node, "symbolics"):
                options = tuple(node.symbolics)
                if value not in options:
                    raise ValueError(f"{value!r} is not one of {', '.join(options)}")
            node.value = value
            return node.value
        except Exception as exc:  # noqa: BLE001 - GenApi raises many types
            raise DeviceFault(f"{self.where}cannot set {name} to {value!r}: "
                              f"{type(exc).__name__}: {exc}") from exc

    def execute(self, name: str) -> None:
        try:
            self.nm.get_node(name).execute()
        except Exception as exc:  # noqa: BLE001
            raise DeviceFault(f"{self.where}{name} failed: {type(exc).__name__}: {exc}"
                              ) from exc


def apply(nm: NodeMap, s: Settings) -> dict[str, Any]:
    """Write `s` to the camera in SFNC order; returns what the nodes read back."""
    # check every requested feature first: a config is refused before anything changes
    plan: list[tuple[str, str]] = []
    if s.pixel_format is not None:
        plan.append(("PixelFormat", "pixel_format"))
    for feature, param, value in (("Width", "width", s.width), ("Height", "height", s.height),
                                  ("OffsetX", "offset_x", s.offset_x),
                                  ("OffsetY", "offset_y", s.offset_y)):
        if value is not None and not (feature.startswith("Offset") and value == 0
                                      and not nm.has(feature)):
            plan.append((feature, param))
    if s.exposure_us is not None:
        plan.append(("ExposureTime", "exposure_us"))
    if s.frame_rate_hz is not None:
        plan.append(("AcquisitionFrameRate", "frame_time_us"))
    if s.trigger != "off" or nm.has("TriggerMode"):
        plan.append(("TriggerMode", "trigger"))
    if s.trigger != "off":
        plan.append(("TriggerSource", "trigger_source"))
    if s.trigger == "software":
        plan.append(("TriggerSoftware", "trigger"))
    names = {feature: nm.resolve(feature, param) for feature, param in plan}

    got: dict[str, Any] = {}
    if "PixelFormat" in names:
        got["PixelFormat"] = nm.set("PixelFormat", s.pixel_format)
    for off in ("OffsetX", "OffsetY"):
        if off in names:
            nm.set(off, 0)
    for feature, value in (("Width", s.width), ("Height", s.height),
                           ("OffsetX", s.offset_x), ("OffsetY", s.offset_y)):
        if feature in names:
            got[feature] = nm.set(feature, int(value))
            if got[feature] != value:
                log.info("%s%s is %s (asked %s: the node's increment/range)", nm.where,
                         feature, got[feature], value)
    if s.exposure_us is not None:
        if nm.writable("ExposureAuto"):
            nm.set("ExposureAuto", "Off")
        got["ExposureTime"] = _set_float(nm, names["ExposureTime"], float(s.exposure_us))
    if s.frame_rate_hz is not None:
        if nm.writable("AcquisitionFrameRateEnable"):
            nm.set("AcquisitionFrameRateEnable", True)
        got["AcquisitionFrameRate"] = _set_float(nm, names["AcquisitionFrameRate"],
                                                 float(s.frame_rate_hz))
    if "TriggerMode" in names:
        if s.trigger != "off" and nm.writable("TriggerSelector"):
            nm.set("TriggerSelector", "FrameStart")
        got["TriggerMode"] = nm.set("TriggerMode", "Off" if s.trigger == "off" else "On")
    if "TriggerSource" in names:
        source = s.trigger_source or ("Software" if s.trigger == "software" else "Line1")
        got["TriggerSource"] = nm.set("TriggerSource", source)
    return got


def set_exposure(nm: NodeMap, us: float) -> float:
    """Write ExposureTime (µs) now; returns what the camera reports."""
    return _set_float(nm, nm.resolve("ExposureTime", "exposure_us"), us)


def _set_float(nm: NodeMap, name: str, value: float) -> float:
    got = float(nm.set(name, value))
    if abs(got - value) > 0.01 * abs(value):
        raise DeviceFault(f"{nm.where}{name} set to {value:g} but the camera reports "
                          f"{got:g}")
    return got


def report(nm: NodeMap) -> dict[str, Any]:
    """The standard features' current values (those the device has)."""
    out = {}
    for feature in REPORTED:
        for name in SFNC_ALIASES.get(feature, (feature,)):
            if nm.has(name):
                out[feature] = nm.get(name)
                break
    return out
