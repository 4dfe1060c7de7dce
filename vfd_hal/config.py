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

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from vfd_hal.calibration import NOMINAL, Calibration, load_calibration
from vfd_hal.control.visual_force import ControlConfig
from vfd_hal.errors import BackendError, ConfigError
from vfd_hal.fusion.force import ForceDetectorConfig
from vfd_hal.fusion.gate import GateConfig
from vfd_hal.fusion.light import LightConfig
from vfd_hal.task import READY_CLEARANCE_M, TaskConfig
from vfd_hal.transport import TransportConfig
from vfd_hal.yamlio import Locator, load_yaml, validate


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DeviceConfig(_Model):
    backend: str = Field(description="backend name, see `vfd backends`")
    rate_hz: float = Field(gt=0, description="rate at which the device node runs")
    timeout_ms: float = Field(100.0, gt=0, description="no sample for this long faults the node")
    params: dict[str, Any] = {}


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


class ControllerConfig(_Model):
    rate_hz: float = Field(100.0, gt=0)
    control: ControlConfig = ControlConfig()
    feature_threshold: int = Field(
        32, ge=1, le=254, description="the grey marks are the blobs darker than this")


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


class HealthConfig(_Model):
    """Pre-flight and run-time health checks (`vfd_hal.health`): how long a run may go
    without what it needs before it is reported, and when it is given up. Times in s,
    forces as a fraction of the task's contact force F_d."""

    view_margin_px: float = Field(
        2.0, ge=0, description="pre-flight: every mark must lie this far inside the image, "
        "whole, from the ready pose and all along the planned path")
    ready_clearance_m: float = Field(
        READY_CLEARANCE_M, ge=0, description="the ready pose holds the tool tip this far "
        "above the path's start (the simulated arms start at the default)")
    features_timeout_s: float = Field(
        1.0, gt=0, description="the four marks must be seen within this time of the first "
        "image, else `no_features`")
    features_lost_warn_s: float = Field(
        0.2, gt=0, description="marks not all seen for this long: a `features_lost` warning")
    features_lost_fatal_s: float = Field(
        1.0, gt=0, description="... for this long: the run ends `features_lost`")
    contact_timeout_s: float = Field(
        2.0, gt=0, description="contact must be reached within this time of the first "
        "command, else `no_contact`")
    contact_fraction: float = Field(
        0.5, gt=0, le=1, description="in contact when the force reaches this fraction of F_d")
    contact_lost_fraction: float = Field(
        0.2, ge=0, lt=1, description="contact lost when the force falls below this fraction "
        "of F_d (below `contact_fraction`: a hysteresis)")
    contact_lost_warn_s: float = Field(
        0.2, gt=0, description="contact lost for this long: a `contact_lost` warning")
    contact_lost_fatal_s: float = Field(
        2.0, gt=0, description="... for this long: the run ends `contact_lost`")
    rings_timeout_s: float = Field(
        1.0, gt=0, description="with the laser on, its rings must be seen within this time, "
        "else `no_rings`")
    path_error_m: float = Field(
        0.01, gt=0, description="the tool farther than this from its planned position ...")
    path_error_s: float = Field(
        1.0, gt=0, description="... for this long: the arm cannot follow the path, "
        "`unreachable`")

    @model_validator(mode="after")
    def _ordered(self) -> HealthConfig:
        if self.features_lost_fatal_s < self.features_lost_warn_s:
            raise ValueError("features_lost_fatal_s must be ≥ features_lost_warn_s")
        if self.contact_lost_fatal_s < self.contact_lost_warn_s:
            raise ValueError("contact_lost_fatal_s must be ≥ contact_lost_warn_s")
        if self.contact_lost_fraction >= self.contact_fraction:
            raise ValueError("contact_lost_fraction must be < contact_fraction")
        return self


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
    health: HealthConfig = HealthConfig()
    task: TaskConfig | None = Field(
        None, description="the marks, path and contact force (base frame) for a cell "
        "without a scenario; with both, this one is used (vfd_hal.task)")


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
