"""Cell configs: one YAML file names, per device, a backend and its params, plus the clock,
the scenario, the transport, the detector, the controller and the safety limits.

Validation happens in two passes, both reporting `file:line: key.path: message`:
1. the file against `CellConfig` (unknown keys are errors);
2. each device's `params` against its backend's own params model (loaded lazily).
Relative paths (the scenario, any `*_path`/`cti` params) resolve against the config's folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from vfd_hal.calibration import NOMINAL, Calibration, load_calibration
from vfd_hal.control.visual_force import ControlConfig
from vfd_hal.errors import BackendError, ConfigError
from vfd_hal.fusion.force import ForceDetectorConfig
from vfd_hal.fusion.gate import GateConfig
from vfd_hal.fusion.light import LightConfig
from vfd_hal.runtime.realtime import RealtimeConfig
from vfd_hal.transport import TransportConfig
from vfd_hal.yamlio import Locator, load_yaml, validate


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DeviceConfig(_Model):
    backend: str = Field(description="backend name, see `vfd backends`")
    rate_hz: float = Field(gt=0, description="rate at which the device node runs")
    timeout_ms: float = Field(100.0, gt=0, description="no sample for this long faults the node")
    params: dict[str, Any] = {}
    realtime: RealtimeConfig = RealtimeConfig()


class DevicesConfig(_Model):
    arm: DeviceConfig
    ft: DeviceConfig
    camera: DeviceConfig
    laser: DeviceConfig


class DetectorConfig(_Model):
    rate_hz: float = Field(1000.0, gt=0)
    force: ForceDetectorConfig = ForceDetectorConfig()
    light: LightConfig = LightConfig()
    gate: GateConfig = GateConfig()
    contact_point_px: tuple[float, float] | None = Field(
        None, description="p_c; default: the tool tip projected by the camera mount")
    tracking: Literal["measured", "desired"] = Field(
        "measured", description="move the line by the homography between the features of "
        "consecutive images (measured) or, as the paper, from the current to the next "
        "desired features (desired)")
    realtime: RealtimeConfig = RealtimeConfig()


class ControllerConfig(_Model):
    rate_hz: float = Field(100.0, gt=0)
    control: ControlConfig = ControlConfig()
    feature_threshold: int = Field(
        32, ge=1, le=254, description="the grey marks are the blobs darker than this")
    realtime: RealtimeConfig = RealtimeConfig()


class SupervisorConfig(_Model):
    """How a wall-clock run is split into processes and supervised."""

    processes: Literal["auto", "one", "per-node"] = Field(
        "auto", description="auto: a process per real-time node on the wall clock, one "
        "process on the sim clock; one: every node in this process (threads); per-node")
    start_timeout_s: float = Field(30.0, gt=0, le=600,
                                   description="a node process must be up within this")
    stop_timeout_s: float = Field(5.0, gt=0, le=60,
                                  description="a node process must exit within this")
    max_clock_skew_ms: float = Field(
        5.0, gt=0, le=100, description="refuse a node whose clock offset to the supervisor "
        "is known less well than this")
    keys_dir: str | None = Field(
        None, description="the cell's credentials (vfd keys init); default "
        "$VFD_KEYS_DIR/<cell> or ~/.local/share/vfd/keys/<cell>")
    listen: str = Field("tls/127.0.0.1:0", description="the supervisor's router endpoint "
                        "(port 0: a free port, passed to the node processes)")


class SafetyConfig(_Model):
    watchdog_ms: float = Field(50.0, gt=0, description="no fresh command → zero velocity, hold")
    max_linear_mps: float = Field(0.05, gt=0)
    max_angular_rps: float = Field(0.3, gt=0)
    force_warn_n: float = Field(30.0, gt=0)
    force_stop_n: float = Field(60.0, gt=0, description="protective stop above this |F|")
    estop_key: str = Field("estop", description="stream under vfd/<cell>/ that stops the arm")

    @field_validator("force_stop_n")
    @classmethod
    def _stop_above_warn(cls, v: float, info) -> float:
        warn = info.data.get("force_warn_n")
        if warn is not None and v <= warn:
            raise ValueError(f"must be > force_warn_n ({warn})")
        return v


class CellConfig(_Model):
    cell: str = Field("cell1", pattern=r"^[A-Za-z0-9_-]+$")
    clock: Literal["sim", "wall"] = "sim"
    seed: int = 0
    duration_s: float | None = Field(None, gt=0, description="default: the scenario's path")
    scenario: str | None = Field(None, description="scenario file (relative to this file)")
    calibration: list[str] = Field(
        default_factory=list, description="calibration files (relative to this file), "
        "merged in order over the nominal cell geometry")

    @field_validator("calibration", mode="before")
    @classmethod
    def _one_or_many(cls, v):
        return [v] if isinstance(v, str) else v
    transport: TransportConfig = TransportConfig()
    devices: DevicesConfig
    detector: DetectorConfig = DetectorConfig()
    controller: ControllerConfig = ControllerConfig()
    safety: SafetyConfig = SafetyConfig()
    supervisor: SupervisorConfig = SupervisorConfig()


@dataclass
class LoadedConfig:
    """A validated cell config with its origin, resolved paths and backend params."""

    path: Path
    model: CellConfig
    locator: Locator
    scenario_path: Path | None
    device_params: dict[str, Any]  # device name -> validated backend params model
    geometry: Calibration = NOMINAL  # nominal mounts with the calibration files merged in

    @property
    def base_dir(self) -> Path:
        return self.path.parent


def resolve(base: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else (base / p).resolve()


def load_config(path: str | Path, *, load_backends: bool = True) -> LoadedConfig:
    """Read and validate a cell config (and its scenario and backend params)."""
    path = Path(path)
    data, loc = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError("a cell config must be a mapping", file=str(path), line=1)
    model = validate(CellConfig, data, loc, path)
    base = path.parent
    scenario_path = None
    if model.scenario is not None:
        scenario_path = resolve(base, model.scenario)
        if not scenario_path.is_file():
            raise ConfigError(f"scenario file not found: {scenario_path}", file=str(path),
                              line=loc.line(("scenario",)), key="scenario")
        from vfd_hal.scenario import load_scenario  # validates the scenario file itself

        load_scenario(scenario_path)
    geometry = NOMINAL
    for i, name in enumerate(model.calibration):
        cal_path = resolve(base, name)
        if not cal_path.is_file():
            raise ConfigError(f"calibration file not found: {cal_path}", file=str(path),
                              line=loc.line(("calibration", i)), key=f"calibration.{i}")
        geometry = geometry.merged(load_calibration(cal_path))
    params: dict[str, Any] = {}
    if load_backends:
        from vfd_hal import registry

        for name in ("arm", "ft", "camera", "laser"):
            dev: DeviceConfig = getattr(model.devices, name)
            prefix = ("devices", name)
            try:
                cls = registry.load(name, dev.backend)
            except BackendError as exc:
                raise ConfigError(str(exc), file=str(path), line=loc.line(prefix + ("backend",)),
                                  key=".".join(prefix + ("backend",))) from None
            params[name] = validate(cls.Params, dev.params, loc, path, prefix + ("params",))
    return LoadedConfig(path, model, loc, scenario_path, params, geometry)
