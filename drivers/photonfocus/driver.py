"""Photonfocus CameraLink camera: images and settings through GenTL / GenICam (harvesters).

Image path: the frame grabber's GenTL producer (`cti`, relative paths resolve against
`DeviceContext.base_dir`) opened with harvesters (`vfd_drivers.photonfocus.genicam_acq`); a
background thread fetches every frame (timeout `frame_timeout_s`) and keeps the latest,
converted to mono8. `read()` returns that latest frame as an `Image` (None before the
first); a frame timeout or a fetch error is raised by the next `read()` and faults the
camera. Dropped frames: the larger of the frame-id gaps and GenTL's underrun count.

Settings: pixel format, ROI (width, height, offset_x, offset_y), exposure, frame time and
trigger go through the remote device's GenICam node map with SFNC names
(`vfd_drivers.photonfocus.features`): the standard path for a CameraLink camera, whose
grabber's producer reaches it by GenICam CLProtocol over the CameraLink serial line.
Photonfocus' own serial protocol is not public, so the driver writes no raw serial bytes.
A setting the config asks for and the camera's node map lacks refuses to configure with a
message naming the feature and what the device offers. Where the camera rounds the size to
its increment, frames are centre-cropped (larger) or resized (smaller) to the configured
size, so downstream code always sees `width` × `height`.

`emulator: {}` uses TLSimu.cti from the genicam 1.5.0 wheel (the GenTL reference producer:
Width, Height, PixelFormat, TriggerMode, TriggerSource, TriggerSoftware; no offsets, no
exposure, no frame rate).
Intrinsics: `fx, fy, cx, cy` or `calibration` (YAML/JSON with those keys, or
`camera_matrix` as 9 numbers / 3 × 3 rows / OpenCV's {rows, cols, data}).
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import Field, model_validator

from vfd_drivers.photonfocus import features
from vfd_drivers.photonfocus.genicam_acq import GenTLAcquisition, RawFrame, fit_to
from vfd_hal.device import Camera, Params
from vfd_hal.emulation import EmulatorParams, moved_to_emulator
from vfd_hal.errors import BackendError, DeviceFault
from vfd_hal.types import CameraIntrinsics, Header, Image

log = logging.getLogger(__name__)

TLSIMU_MONO = {"model": "TLSimuMono", "serial_number": "SN_InterfaceA_0"}


def tlsimu_path() -> Path:
    """TLSimu.cti inside the installed genicam wheel (shipped by genicam 1.5.0 only)."""
    try:
        import genicam
    except ModuleNotFoundError as exc:
        raise BackendError("`emulator` needs the Python package 'genicam' (pip install "
                           "genicam==1.5.0)") from exc
    path = Path(genicam.__file__).parent / "TLSimu.cti"
    if not path.is_file():
        raise BackendError(f"{path} is missing: TLSimu.cti ships in genicam 1.5.0 only "
                           f"(installed: {getattr(genicam, '__version__', '?')})")
    return path


class PhotonfocusEmulatorParams(EmulatorParams):
    """GenTL's reference producer TLSimu in place of the frame grabber's: it has no
    settings of its own (`emulator: {}`)."""


class PhotonfocusParams(Params):
    cti: str | None = Field(None, description="the frame grabber's GenTL producer (.cti)")
    emulator: PhotonfocusEmulatorParams | None = Field(
        None, description="use TLSimu.cti (genicam 1.5.0) as producer (unless `cti` is "
        "given) and its mono camera (unless `device_serial` / `device_index` say otherwise); "
        "absent or null: the frame grabber's producer")
    device_serial: str | None = Field(None, description="GenTL device serial number; else "
                                      "device_index")
    device_index: int = Field(0, ge=0, description="GenTL device index")
    width: int | None = Field(None, gt=0, description="ROI width, px (GenICam Width)")
    height: int | None = Field(None, gt=0, description="ROI height, px (GenICam Height)")
    offset_x: int = Field(0, ge=0, description="ROI offset, px (GenICam OffsetX)")
    offset_y: int = Field(0, ge=0, description="ROI offset, px (GenICam OffsetY)")
    exposure_us: float | None = Field(None, gt=0, description="exposure, µs (ExposureTime)")
    frame_time_us: float | None = Field(None, gt=0, description="frame period, µs "
                                        "(AcquisitionFrameRate = 1e6 / frame_time_us)")
    pixel_format: str = Field("Mono8", description="GenICam PixelFormat")
    trigger: Literal["off", "software", "hardware"] = Field(
        "off", description="off: free run; software: frames on trigger(); hardware: on "
        "trigger_source")
    trigger_source: str | None = Field(None, description="GenICam TriggerSource (default "
                                       "Software, or Line1 for hardware)")
    fx: float | None = Field(None, description="focal length x, px (or give calibration)")
    fy: float | None = Field(None, description="focal length y, px")
    cx: float | None = Field(None, description="principal point x, px")
    cy: float | None = Field(None, description="principal point y, px")
    calibration: str | None = Field(None, description="intrinsics file (YAML/JSON)")
    frame_timeout_s: float = Field(1.0, gt=0, description="fault after this long without "
                                   "a frame")
    num_buffers: int = Field(8, ge=1, description="GenTL buffers")
    frame_id: str = Field("camera", description="frame_id of the published images")

    moved_keys = moved_to_emulator()

    @model_validator(mode="after")
    def _check(self):
        if self.emulator is None and not self.cti:
            raise ValueError("cti (the frame grabber's GenTL producer .cti) is required "
                             "unless `emulator: {}` (TLSimu) is given")
        given = [k for k in ("fx", "fy", "cx", "cy") if getattr(self, k) is not None]
        if given and len(given) != 4:
            raise ValueError(f"give all of fx, fy, cx, cy or none (got {given})")
        if given and self.calibration:
            raise ValueError("give either fx/fy/cx/cy or calibration, not both")
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height or neither")
        if self.width is None and (self.offset_x or self.offset_y):
            raise ValueError("offset_x/offset_y need width and height")
        return self


@dataclass(slots=True)
class AcquisitionStats:
    frames: int = 0
    dropped: int = 0
    last_frame_id: int | None = None
    id_gaps: int = 0
    underruns: int = 0


def load_calibration(path: Path) -> dict[str, float]:
    """fx, fy, cx, cy (and width/height if present) from a YAML or JSON file: a vfd-hal
    calibration file (`vfd calibrate camera`; its camera section), or a plain mapping."""
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise BackendError(f"camera calibration {path}: cannot read: {exc}") from exc
    if not isinstance(data, dict):
        raise BackendError(f"camera calibration {path}: expected a mapping")
    if str(data.get("format", "")).startswith("vfd-calibration/"):
        from vfd_hal.calibration import load_calibration as load_vfd

        cam = load_vfd(path).camera  # validated; errors name the file, line and key
        if cam is None:
            raise BackendError(f"camera calibration {path}: has no camera section")
        return {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                "width": float(cam.width), "height": float(cam.height)}
    out: dict[str, float] = {}
    if "camera_matrix" in data:
        m = data["camera_matrix"]
        if isinstance(m, dict):
            m = m.get("data")
        k = np.asarray(m, dtype=float).reshape(-1) if m is not None else np.zeros(0)
        if k.size != 9:
            raise BackendError(f"camera calibration {path}: camera_matrix needs 9 numbers")
        out.update(fx=k[0], fy=k[4], cx=k[2], cy=k[5])
    else:
        missing = [key for key in ("fx", "fy", "cx", "cy") if key not in data]
        if missing:
            raise BackendError(f"camera calibration {path}: missing {missing} "
                               f"(or give camera_matrix)")
        out.update({key: float(data[key]) for key in ("fx", "fy", "cx", "cy")})
    for key in ("width", "height", "image_width", "image_height"):
        if key in data:
            out[key.removeprefix("image_")] = float(data[key])
    return out


class PhotonfocusCamera(Camera):
    """Photonfocus MV-D752 class camera on a CameraLink grabber (see module docstring)."""

    Params = PhotonfocusParams

    def __init__(self, params=None, context=None):
        super().__init__(params, context)
        self.acquisition: GenTLAcquisition | None = None
        self.nodes: features.NodeMap | None = None
        self.applied: dict[str, Any] = {}  # what the camera's nodes read back after configure
        self.stats = AcquisitionStats()
        self._calib: dict[str, float] | None = None
        self._intrinsics: dict[tuple[int, int], CameraIntrinsics] = {}
        self._latest: Image | None = None
        self._error: DeviceFault | None = None
        self._frame_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._underruns0 = 0

    # -- helpers ---------------------------------------------------------------------------
    def _path(self, p: str) -> Path:
        path = Path(p).expanduser()
        return path if path.is_absolute() else Path(self.context.base_dir) / path

    def _selector(self) -> int | dict[str, str]:
        if self.params.device_serial:
            return {"serial_number": self.params.device_serial}
        if self.params.emulator is not None and self.params.device_index == 0:
            return dict(TLSIMU_MONO)
        return self.params.device_index

    def target_size(self) -> tuple[int, int] | None:
        p = self.params
        return (p.width, p.height) if p.width is not None else None

    def intrinsics_for(self, width: int, height: int) -> CameraIntrinsics | None:
        if self._calib is None:
            return None
        cached = self._intrinsics.get((width, height))
        if cached is None:
            c = self._calib
            cal_w, cal_h = c.get("width"), c.get("height")
            if cal_w is not None and (int(cal_w), int(cal_h or 0)) != (width, height):
                raise DeviceFault(f"calibration is for {int(cal_w)}×"
                                  f"{int(cal_h or 0)} but frames are {width}×{height}")
            cached = CameraIntrinsics(width, height, c["fx"], c["fy"], c["cx"], c["cy"])
            self._intrinsics[(width, height)] = cached
        return cached

    # -- lifecycle hooks -------------------------------------------------------------------
    def _on_configure(self) -> None:
        p = self.params
        if p.calibration:
            self._calib = load_calibration(self._path(p.calibration))
        elif p.fx is not None:
            self._calib = {"fx": p.fx, "fy": p.fy, "cx": p.cx, "cy": p.cy}
        self._open_acquisition()  # a failure is undone by the base class (_on_close)
        self._apply_settings()

    def _open_acquisition(self) -> None:
        p = self.params
        cti = tlsimu_path() if p.emulator is not None and not p.cti else self._path(p.cti or "")
        self.acquisition = GenTLAcquisition(cti, self._selector(), p.num_buffers)
        self.acquisition.open()
        self.nodes = features.NodeMap(self.acquisition.node_map)

    def _apply_settings(self) -> None:
        p = self.params
        assert self.nodes is not None
        wanted = features.Settings(
            pixel_format=p.pixel_format, width=p.width, height=p.height,
            offset_x=p.offset_x if p.width is not None else None,
            offset_y=p.offset_y if p.width is not None else None,
            exposure_us=p.exposure_us,
            frame_rate_hz=None if p.frame_time_us is None else 1e6 / p.frame_time_us,
            trigger=p.trigger, trigger_source=p.trigger_source)
        self.applied = features.apply(self.nodes, wanted)
        if p.width is not None and (self.applied.get("Width"), self.applied.get("Height")) != (
                p.width, p.height):
            log.info("%s: the camera delivers %s×%s; frames are fitted to %d×%d",
                     self.describe(), self.applied.get("Width"), self.applied.get("Height"),
                     p.width, p.height)

    def _on_activate(self) -> None:
        assert self.acquisition is not None
        self.stats = AcquisitionStats()
        self._error = None
        self._latest = None
        self._stop.clear()
        try:
            self.acquisition.start()
        except Exception as exc:  # noqa: BLE001
            raise DeviceFault(f"cannot start acquisition: {exc}") from exc
        self._underruns0 = self.acquisition.underruns()
        self._thread = threading.Thread(target=self._fetch_loop, name="photonfocus-fetch",
                                        daemon=True)
        self._thread.start()

    def _stop_streaming(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.acquisition is not None:
            self.acquisition.stop()

    def _on_deactivate(self) -> None:
        self._stop_streaming()

    def _on_recover(self) -> None:
        self._stop_streaming()
        self._error = None

    def _on_close(self) -> None:
        self._release()

    def _release(self) -> None:
        self._stop_streaming()
        try:
            if self.acquisition is not None:
                self.acquisition.close()
        finally:
            self.acquisition = None
            self.nodes = None

    # -- frames ----------------------------------------------------------------------------
    def _fetch_loop(self) -> None:
        acq = self.acquisition
        assert acq is not None
        while not self._stop.is_set():
            try:
                raw = acq.fetch(self.params.frame_timeout_s, self._stop)
                if raw is None:
                    return
                image = self._to_image(raw)
            except DeviceFault as exc:
                with self._frame_lock:
                    self._error = exc
                return
            with self._frame_lock:
                self._latest = image

    def _to_image(self, raw: RawFrame) -> Image:
        s = self.stats
        if s.last_frame_id is not None and raw.frame_id > s.last_frame_id + 1:
            s.id_gaps += raw.frame_id - s.last_frame_id - 1
        s.last_frame_id = raw.frame_id
        s.frames += 1
        s.underruns = self.acquisition.underruns() - self._underruns0 if self.acquisition else 0
        # Both are lower bounds of the true loss (ids may be assigned after host-side loss);
        # adding them could count one lost frame twice.
        s.dropped = max(s.id_gaps, s.underruns)
        data = raw.image
        size = self.target_size()
        if size is not None:
            data = fit_to(data, *size)
        h, w = data.shape[:2]
        return Image(data, "mono8", self.intrinsics_for(w, h),
                     Header(self.context.now(), raw.frame_id, self.params.frame_id))

    def _read(self) -> Image | None:
        with self._frame_lock:
            if self._error is not None:
                raise self._error
            return self._latest

    # -- runtime control -------------------------------------------------------------------
    def _require_nodes(self) -> features.NodeMap:
        if self.nodes is None:
            raise BackendError(f"{self.describe()}: not configured")
        return self.nodes

    def set_exposure_us(self, us: float) -> float:
        """Change the exposure now (GenICam ExposureTime); returns what the camera reports."""
        with self._lock:
            return self._guard(features.set_exposure, self._require_nodes(), float(us))

    def trigger(self) -> None:
        """One software trigger (GenICam TriggerSoftware); needs `trigger: software`."""
        with self._lock:
            if self.params.trigger != "software":
                raise BackendError(f"{self.describe()}: trigger() needs trigger: software "
                                   f"(configured: {self.params.trigger})")
            self._guard(self._require_nodes().execute, "TriggerSoftware")

    def identity(self) -> dict[str, Any]:
        """The GenTL device's SFNC identity nodes, the settings read back from its node map,
        the intrinsics and the acquisition counters."""
        out: dict[str, Any] = {**super().identity(), "emulated": self.params.emulator is not None,
                               "pixel_format": self.params.pixel_format}
        nm = self.nodes
        if nm is not None:  # the remote device's SFNC identity features, where it has them
            for key, node in (("vendor", "DeviceVendorName"), ("model", "DeviceModelName"),
                              ("serial", "DeviceSerialNumber"),
                              ("firmware", "DeviceFirmwareVersion")):
                try:
                    if nm.has(node):
                        out[key] = str(nm.get(node))
                except Exception:  # noqa: BLE001 - identity reports what the producer has
                    pass
        try:
            out.update(self.describe_settings())
        except Exception as exc:  # noqa: BLE001 - identity never raises
            out["settings_error"] = f"{type(exc).__name__}: {exc}"
        out["intrinsics_px"] = dict(self._calib) if self._calib is not None else None
        out["units"] = {"image": "mono8 grey levels", "exposure": "µs"}
        s = self.stats
        out["status"] = {"frames": s.frames, "dropped": s.dropped, "underruns": s.underruns,
                         "error": str(self._error) if self._error is not None else None}
        return out

    def describe_settings(self) -> dict[str, Any]:
        """The standard features' values the camera reports now (for logs and tests)."""
        return {} if self.nodes is None else features.report(self.nodes)
