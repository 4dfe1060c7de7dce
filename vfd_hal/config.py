"""Cell configs: one YAML file names, per device, a backend and its params, plus the clock,
the scenario, the transport, the detector, the controller and the safety limits.

Validation happens in two passes, both reporting `file:line: key.path: message`:
1. the file against `CellConfig` (unknown keys are errors);
2. each device's `params` against its backend's own params model (loaded lazily).
Relative paths (the scenario, any `*_path`/`cti` params) resolve against the config's folder.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from vfd_hal.calibration import NOMINAL, Calibration, load_calibration
from vfd_hal.control.visual_force import ControlConfig
from vfd_hal.errors import BackendError, ConfigError
from vfd_hal.fusion.force import ForceDetectorConfig
from vfd_hal.fusion.gate import GateConfig
from vfd_hal.fusion.light import LightConfig
from vfd_hal.fusion.tracking import LineMapConfig
from vfd_hal.runtime.realtime import RealtimeConfig
from vfd_hal.task import READY_CLEARANCE_M, TaskConfig
from vfd_hal.transport import TransportConfig, check_endpoint
from vfd_hal.validation import (
    FINITE,
    SEED_MAX,
    Bounds,
    FieldError,
    check_bounds,
    regular_file_problem,
)
from vfd_hal.yamlio import Locator, load_yaml, validate

# Bounds a real cell needs (docs/config-limits.md); every number is also finite.
RATE_HZ = {"ge": 0.1, "le": 10_000.0}  # 10 s to 0.1 ms periods; the ATI Net F/T streams 7 kHz
MAX_DURATION_S = 3600.0                # a run records every sample in memory
FORCE_LIMIT_N = 500.0                  # far above what the PA-10 (10 kg payload) pushes
SEGMENT = re.compile(r"[A-Za-z0-9_-]{1,64}")  # one literal zenoh key segment


# The detector's and the controller's own models (vfd_hal/fusion, vfd_hal/control) accept
# what their algorithms can compute with; a cell config keeps them within these bounds too.
_PX, _COUNT, _PLACE = (0.0, 65535.0), (0, 1_000_000), (-2.0, 2.0)
CONTROL_BOUNDS: Bounds = {
    "lambda_v": (0.0, 100.0),          # 1/s; λ·dt < 2 keeps a 100 Hz loop stable up to 200
    "lambda_f": (0.0, 0.1),            # m/s per N
    "force_desired_n": (0.1, FORCE_LIMIT_N),
    "max_linear_mps": (0.0, 1.0),
    "max_angular_rps": (0.0, math.pi),
    "feature_depth_m": (0.01, 10.0),
    "align_gain": (0.0, 100.0),
    "approach_mps": (0.0, 1.0),
    "approach_below_fraction": (0.0, 1.0),
    "normal_min_force_n": (0.0, FORCE_LIMIT_N),
    "normal_max_tilt_deg": (0.0, 90.0),
}
FORCE_BOUNDS: Bounds = {
    "rate_hz": (RATE_HZ["ge"], RATE_HZ["le"]),
    "dt": (1 / RATE_HZ["le"], 1 / RATE_HZ["ge"]),
    "window": (2, 10_000),
    "threshold": (0.0, 1e9),
    "process_noise": (0.0, 1e6),
    "measurement_noise": (0.0, FORCE_LIMIT_N),
    "noise_warmup": (10, _COUNT[1]),
    "noise_floor": (0.0, FORCE_LIMIT_N),
    "rearm_fraction": (0.0, 1.0),
    "refractory_s": (0.0, MAX_DURATION_S),
}
LINE_MAP_BOUNDS: Bounds = {
    "along_tol_m": (0.0, 1.0), "angle_tol_deg": (0.0, 90.0), "min_support": (1, 10_000),
    "same_discontinuity_m": (0.0, 1.0),
    "min_crossing_deg": (0.0, 90.0), "behind_m": (0.0, 10.0), "keep": (10, 100_000),
    "confirm_within_s": (0.0, 60.0),
}
GATE_BOUNDS: Bounds = {
    "distance_px": _PX, "segment_margin_px": _PX, "max_crossing_px": _PX,
    "time_tolerance_s": (0.0, 60.0), "max_lookback_s": (0.0, 60.0),
    "zone_threshold_fraction": (0.0, 1.0), "max_tool_distance_m": (0.0, 1.0),
}
LIGHT_BOUNDS: Bounds = {
    "blur_ksize": (1, 255), "blur_sigma": (0.0, 255.0), "threshold": (0, 254),
    "min_contrast": (1, 254),
    "min_contour_px": _COUNT, "dp_epsilon_px": _PX, "min_polyline_points": _COUNT,
    "min_ring_extent_px": _PX, "tangent_step": (1, 10_000), "baseline_halfwidth": (2, 10_000),
    "corner_excess_deg": (0.0, 360.0), "nms_radius": (1, 10_000),
    "theta_halfwidth": (2, 10_000), "border_px": _PX, "link_distance_px": _PX,
    "link_angle_deg": (0.0, 90.0), "inlier_px": _PX, "gap_min_px": _PX, "gap_max_px": _PX,
    "laser_side": (-1e3, 1e3), "ransac_max_points": _COUNT, "ransac_pairs": _COUNT,
    "ransac_seed": (0, SEED_MAX), "min_cluster_points": _COUNT, "min_span_px": _PX,
    "max_residual_px": _PX, "merge_angle_deg": (0.0, 180.0), "merge_distance_px": _PX,
    "laser_offset_m": _PLACE, "laser_axis": (-1e3, 1e3), "ring_half_angles_deg": (0.0, 90.0),
    "crease_min_rings": (1, 1000), "crease_rays": (8, 100_000),
    "crease_plane_tol_px": _PX, "crease_min_angle_deg": (0.0, 90.0),
}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", **FINITE)


def _key_segment(value: str) -> str:
    if not SEGMENT.fullmatch(value):
        raise ValueError(f"{value[:70]!r} is not one literal key segment: 1–64 letters, digits, "
                         "'_' or '-' (no '/', no wildcards)")
    return value


class DeviceConfig(_Model):
    backend: str = Field(max_length=64, description="backend name, see `vfd backends`")
    rate_hz: float = Field(description="rate at which the device node runs", **RATE_HZ)
    timeout_ms: float = Field(100.0, ge=0.1, le=60_000.0,
                              description="no sample for this long faults the node")
    params: dict[str, Any] = {}
    realtime: RealtimeConfig = RealtimeConfig()


class DevicesConfig(_Model):
    arm: DeviceConfig
    ft: DeviceConfig
    camera: DeviceConfig
    laser: DeviceConfig


_Pixel = Annotated[float, Field(ge=-65535.0, le=65535.0)]
_SECONDS = {"gt": 0, "le": MAX_DURATION_S}


class DetectorConfig(_Model):
    rate_hz: float = Field(1000.0, **RATE_HZ)
    force: ForceDetectorConfig = ForceDetectorConfig()
    light: LightConfig = LightConfig()
    gate: GateConfig = GateConfig()
    line_map: LineMapConfig = LineMapConfig()
    contact_point_px: tuple[_Pixel, _Pixel] | None = Field(
        None, description="p_c; default: the tool tip projected by the camera mount")
    tracking: Literal["measured", "desired"] = Field(
        "measured", description="move the line by the homography between the features of "
        "consecutive images (measured) or, as the paper, from the current to the next "
        "desired features (desired)")
    realtime: RealtimeConfig = RealtimeConfig()

    @model_validator(mode="after")
    def _bounds(self) -> DetectorConfig:
        check_bounds(self.force, FORCE_BOUNDS, ("force",))
        check_bounds(self.light, LIGHT_BOUNDS, ("light",))
        check_bounds(self.gate, GATE_BOUNDS, ("gate",))
        check_bounds(self.line_map, LINE_MAP_BOUNDS, ("line_map",))
        return self


class ControllerConfig(_Model):
    rate_hz: float = Field(100.0, **RATE_HZ)
    control: ControlConfig = ControlConfig()
    feature_threshold: int = Field(
        32, ge=1, le=254, description="the grey marks are the blobs darker than this")
    max_force_age_ms: float = Field(
        50.0, gt=0, le=1000, description="the arm is held (zero twist) while the newest F/T "
        "sample is older than this: a stalled sensor or a starved process would have the "
        "force loop push on with a stale force")
    on_discontinuity: Literal["continue", "stop"] = Field(
        "continue", description="after the first fused detection: continue along the path "
        "(the paper's task), or stop: back off `retract_m` from the contact (half along its "
        "force, half up the tool axis) and hold there until the run ends (a step or crease "
        "rising ahead is not pushed into)")
    retract_m: float = Field(0.005, ge=0, le=0.05, description="on_discontinuity: stop: "
                             "how far the tool backs off the surface (0: hold where it is)")
    retract_speed_mps: float = Field(0.01, gt=0, le=0.05,
                                     description="on_discontinuity: stop: its speed")
    realtime: RealtimeConfig = RealtimeConfig()

    @model_validator(mode="after")
    def _bounds(self) -> ControllerConfig:
        check_bounds(self.control, CONTROL_BOUNDS, ("control",))
        return self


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
    allow_remote: StrictBool = Field(False, description="let `listen` be a non-loopback "
                                     "address (nodes on other hosts)")
    external: list[Literal["ft", "camera", "laser", "arm", "detector", "controller"]] = Field(
        default_factory=list, description="nodes started elsewhere (`vfd node`, e.g. on "
        "another host): the supervisor waits for them instead of starting them")
    link_lease_ms: int = Field(10000, ge=100, le=60000, description="zenoh's lease: a "
                               "silent link is closed after this")
    heartbeat_timeout_s: float = Field(
        2.0, ge=0.3, le=60, description="a node process whose 10 Hz heartbeat stops for "
        "this long (a cut link, a frozen process) is lost")

    @model_validator(mode="after")
    def _loopback_unless_allowed(self) -> SupervisorConfig:
        # port 0 (a free port, chosen at start) is checked as any other port
        listen = self.listen[:-2] + ":1" if self.listen.endswith(":0") else self.listen
        try:
            check_endpoint(listen, self.allow_remote)
        except ValueError as exc:
            raise FieldError(("listen",), str(exc)) from None
        return self


class SafetyConfig(_Model):
    watchdog_ms: float = Field(50.0, ge=1.0, le=1000.0,
                               description="no fresh command → zero velocity, hold")
    max_linear_mps: float = Field(0.05, gt=0, le=1.0)
    max_angular_rps: float = Field(0.3, gt=0, le=math.pi)
    force_warn_n: float = Field(30.0, gt=0, le=FORCE_LIMIT_N)
    force_stop_n: float = Field(60.0, gt=0, le=FORCE_LIMIT_N,
                                description="protective stop above this |F|")
    estop_key: str = Field("estop", description="stream vfd/<cell>/<estop_key> that stops "
                           "the arm: one literal key segment")

    @field_validator("estop_key")
    @classmethod
    def _one_segment(cls, v: str) -> str:
        return _key_segment(v)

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
        2.0, ge=0, le=1000.0, description="pre-flight: every mark must lie this far inside "
        "the image, whole, from the ready pose and all along the planned path")
    ready_clearance_m: float = Field(
        READY_CLEARANCE_M, ge=0, le=1.0, description="the ready pose holds the tool tip this "
        "far above the path's start (the simulated arms start at the default)")
    features_timeout_s: float = Field(
        1.0, **_SECONDS, description="the four marks must be seen within this time of the "
        "first image, else `no_features`")
    features_lost_warn_s: float = Field(
        0.2, **_SECONDS, description="marks not all seen for this long: a `features_lost` "
        "warning")
    features_lost_fatal_s: float = Field(
        1.0, **_SECONDS, description="... for this long: the run ends `features_lost`")
    contact_timeout_s: float = Field(
        2.0, **_SECONDS, description="contact must be reached within this time of the first "
        "command, else `no_contact`")
    contact_fraction: float = Field(
        0.5, gt=0, le=1, description="in contact when the force reaches this fraction of F_d")
    contact_lost_fraction: float = Field(
        0.2, ge=0, lt=1, description="contact lost when the force falls below this fraction "
        "of F_d (below `contact_fraction`: a hysteresis)")
    contact_lost_warn_s: float = Field(
        0.2, **_SECONDS, description="contact lost for this long: a `contact_lost` warning")
    contact_lost_fatal_s: float = Field(
        2.0, **_SECONDS, description="... for this long: the run ends `contact_lost`")
    rings_timeout_s: float = Field(
        1.0, **_SECONDS, description="with the laser on, its rings must be seen within this "
        "time, else `no_rings`")
    path_error_m: float = Field(
        0.01, gt=0, le=10.0, description="the tool farther than this from its planned "
        "position ...")
    path_error_s: float = Field(
        1.0, **_SECONDS, description="... for this long: the arm cannot follow the path, "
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
    cell: str = Field("cell1", description="zenoh keys are vfd/<cell>/…: one key segment")
    clock: Literal["sim", "wall"] = "sim"
    seed: int = Field(0, ge=0, le=SEED_MAX)
    duration_s: float | None = Field(None, gt=0, le=MAX_DURATION_S,
                                     description="default: the scenario's path")
    scenario: str | None = Field(None, min_length=1, max_length=4096,
                                 description="scenario file (relative to this file)")
    calibration: list[Annotated[str, Field(min_length=1, max_length=4096)]] = Field(
        default_factory=list, max_length=16, description="calibration files (relative to "
        "this file), merged in order over the nominal cell geometry")

    @field_validator("cell")
    @classmethod
    def _one_segment(cls, v: str) -> str:
        return _key_segment(v)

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
    health: HealthConfig = HealthConfig()
    task: TaskConfig | None = Field(
        None, description="the marks, path and contact force (base frame) for a cell "
        "without a scenario; with both, this one is used (vfd_hal.task)")

    @model_validator(mode="after")
    def _watchdog_above_command_period(self) -> CellConfig:
        period_ms = 1e3 / self.controller.rate_hz
        if self.safety.watchdog_ms <= period_ms:
            raise FieldError(("safety", "watchdog_ms"), (
                f"must be longer than the controller's command period ({period_ms:g} ms at "
                f"controller.rate_hz {self.controller.rate_hz:g}): the arm would stop between "
                "any two commands"))
        return self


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


def _named_file(path: Path, loc: Locator, key: tuple, value: str, what: str) -> Path:
    """The file that `key` of the config at `path` names; ConfigError at that key if it is
    not a readable regular file."""
    where = {"file": str(path), "line": loc.line(key), "key": ".".join(map(str, key))}
    try:
        target = resolve(path.parent, value)
    except (OSError, RuntimeError, ValueError) as exc:  # ~nosuchuser, a symlink loop, NUL
        raise ConfigError(f"bad {what} path {value!r}: {exc}", **where) from None
    problem = regular_file_problem(target)
    if problem is not None:
        raise ConfigError(f"{what} file {target}: {problem}", **where)
    return target


def load_config(path: str | Path, *, load_backends: bool = True) -> LoadedConfig:
    """Read and validate a cell config (and its scenario and backend params)."""
    path = Path(path)
    data, loc = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError("a cell config must be a mapping", file=str(path), line=1)
    model = validate(CellConfig, data, loc, path)
    scenario_path = None
    if model.scenario is not None:
        scenario_path = _named_file(path, loc, ("scenario",), model.scenario, "scenario")
        from vfd_hal.scenario import load_scenario  # validates the scenario file itself

        scenario = load_scenario(scenario_path)
        limit = model.safety.max_linear_mps
        if scenario.path.speed_mps > limit:
            raise ConfigError(
                f"the scenario's path speed ({scenario.path.speed_mps:g} m/s, {scenario_path})"
                f" is above this limit ({limit:g} m/s): the arm could not follow the path",
                file=str(path), line=loc.line(("safety", "max_linear_mps")),
                key="safety.max_linear_mps")
    geometry = NOMINAL
    for i, name in enumerate(model.calibration):
        cal_path = _named_file(path, loc, ("calibration", i), name, "calibration")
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
