"""Photonfocus CameraLink camera: images through GenTL (harvesters), control through clser.

Image path: the frame grabber's GenTL producer (`cti`, relative paths resolve against
`DeviceContext.base_dir`) opened with harvesters (`drivers.photonfocus.genicam_acq`); a
background thread fetches every frame (timeout `frame_timeout_s`) and keeps the latest,
converted to mono8. `read()` returns that latest frame as an `Image` (None before the
first); a frame timeout or a fetch error is raised by the next `read()` and faults the
camera. Dropped frames: the larger of the frame-id gaps and GenTL's underrun count.

Control path: exposure, frame time and ROI are written to the camera's registers over the
CameraLink serial link (`drivers.photonfocus.registers` over `drivers.photonfocus.clser`;
param `clser_library` = the grabber's clser .dll/.so) and read back. The grabber side gets
the same Width/Height through its GenICam nodes (and ExposureTime where it has it); when
there is no serial link the offsets go to the producer's OffsetX/OffsetY instead. Where
the producer cannot deliver the configured size, frames are centre-cropped (larger) or
resized (smaller) to it, so downstream code always sees `width` × `height`.

`emulate: true` uses TLSimu.cti from the genicam 1.5.0 wheel as the producer and
`drivers.photonfocus.emulator.ClRegisterFileEmulator` as the camera on the serial link.
Intrinsics: `fx, fy, cx, cy` or `calibration` (YAML/JSON with those keys, or
`camera_matrix` as 9 numbers / 3 × 3 rows / OpenCV's {rows, cols, data}).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import Field, model_validator

from vfd_drivers.photonfocus.clser import ClSerialPort, SerialPort
from vfd_drivers.photonfocus.emulator import ClRegisterFileEmulator
from vfd_drivers.photonfocus.genicam_acq import GenTLAcquisition, RawFrame, fit_to
from vfd_drivers.photonfocus.registers import RegisterClient, RegisterMap, Roi
from vfd_hal.device import Camera, Params
from vfd_hal.errors import BackendError, DeviceFault
from vfd_hal.types import CameraIntrinsics, Header, Image

log = logging.getLogger(__name__)

TLSIMU_MONO = {"model": "TLSimuMono", "serial_number": "SN_InterfaceA_0"}


def tlsimu_path() -> Path:
    """TLSimu.cti inside the installed genicam wheel (shipped by genicam 1.5.0 only)."""
    try:
        import genicam
    except ModuleNotFoundError as exc:
        raise BackendError("emulate: true needs the Python package 'genicam' (pip install "
                           "genicam==1.5.0)") from exc
    path = Path(genicam.__file__).parent / "TLSimu.cti"
    if not path.is_file():
        raise BackendError(f"{path} is missing: TLSimu.cti ships in genicam 1.5.0 only "
                           f"(installed: {getattr(genicam, '__version__', '?')})")
    return path


class PhotonfocusParams(Params):
    cti: str | None = None
    emulate: bool = False
    device_serial: str | None = None  # GenTL device serial number; else device_index
    device_index: int = Field(0, ge=0)
    clser_library: str | None = None
    serial_index: int = Field(0, ge=0)
    baudrate: int | None = None
    serial_timeout_ms: int = Field(200, gt=0)
    registers: dict[str, float] | None = None  # RegisterMap overrides (addresses, unit)
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    offset_x: int = Field(0, ge=0)
    offset_y: int = Field(0, ge=0)
    exposure_us: float | None = Field(None, gt=0)
    frame_time_us: float | None = Field(None, gt=0)
    pixel_format: str = "Mono8"
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    calibration: str | None = None
    frame_timeout_s: float = Field(1.0, gt=0)
    num_buffers: int = Field(8, ge=1)
    frame_id: str = "camera"

    @model_validator(mode="after")
    def _check(self):
        if not self.emulate and not self.cti:
            raise ValueError("cti (the frame grabber's GenTL producer .cti) is required "
                             "unless emulate: true")
        given = [k for k in ("fx", "fy", "cx", "cy") if getattr(self, k) is not None]
        if given and len(given) != 4:
            raise ValueError(f"give all of fx, fy, cx, cy or none (got {given})")
        if given and self.calibration:
            raise ValueError("give either fx/fy/cx/cy or calibration, not both")
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height or neither")
        RegisterMap.from_params(self.registers)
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
        self.registers: RegisterClient | None = None
        self.emulator: ClRegisterFileEmulator | None = None
        self.stats = AcquisitionStats()
        self._port: SerialPort | None = None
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
        if self.params.emulate and self.params.device_index == 0:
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
                raise DeviceFault(f"{self.describe()}: calibration is for {int(cal_w)}×"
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
        try:
            self._open_serial()
            self._open_acquisition()
            self._apply_settings()
        except BaseException:
            self._release()
            raise

    def _open_serial(self) -> None:
        p = self.params
        regmap = RegisterMap.from_params(p.registers)
        if p.emulate:
            self.emulator = ClRegisterFileEmulator(regmap)
            self._port = self.emulator.port()
        elif p.clser_library:
            self._port = ClSerialPort(self._path(p.clser_library), p.serial_index, p.baudrate)
        else:
            log.info("%s: no clser_library: camera registers are not set over CameraLink "
                     "serial", self.describe())
            return
        self.registers = RegisterClient(self._port, regmap, p.serial_timeout_ms)
        model = self.registers.model_id()  # proves the camera answers
        log.info("%s: camera model id %#06x on the serial link", self.describe(), model)

    def _open_acquisition(self) -> None:
        p = self.params
        cti = tlsimu_path() if p.emulate and not p.cti else self._path(p.cti or "")
        self.acquisition = GenTLAcquisition(cti, self._selector(), p.num_buffers)
        self.acquisition.open()

    def _apply_settings(self) -> None:
        p, acq, regs = self.params, self.acquisition, self.registers
        assert acq is not None
        acq.set_node("PixelFormat", p.pixel_format)
        if regs is not None:
            if p.frame_time_us is not None and p.frame_time_us < regs.exposure_us():
                # The camera refuses a frame time shorter than the exposure: order matters.
                order = [("exposure", p.exposure_us), ("frame_time", p.frame_time_us)]
            else:
                order = [("frame_time", p.frame_time_us), ("exposure", p.exposure_us)]
            for name, value in order:
                if value is not None:
                    setter = regs.set_exposure_us if name == "exposure" else regs.set_frame_time_us
                    got = setter(value)
                    if abs(got - value) > regs.regmap.time_unit_us:
                        raise DeviceFault(f"{self.describe()}: {name} set to {value} µs but "
                                          f"the camera reports {got} µs")
            if p.width is not None:
                want = Roi(p.width, p.height, p.offset_x, p.offset_y)
                got_roi = regs.set_roi(want)
                if got_roi != want:
                    raise DeviceFault(f"{self.describe()}: ROI {want} reads back as {got_roi}")
        if p.width is not None:
            acq.set_node("Width", p.width)
            acq.set_node("Height", p.height)
            if regs is None:
                acq.set_node("OffsetX", p.offset_x)
                acq.set_node("OffsetY", p.offset_y)
        if p.exposure_us is not None and not acq.set_node("ExposureTime", float(p.exposure_us)):
            if regs is None:
                raise BackendError(f"{self.describe()}: exposure_us is set but there is no "
                                   f"serial link (clser_library) and the GenTL device has no "
                                   f"writable ExposureTime node")

    def _on_activate(self) -> None:
        assert self.acquisition is not None
        self.stats = AcquisitionStats()
        self._error = None
        self._latest = None
        self._stop.clear()
        try:
            self.acquisition.start()
        except Exception as exc:  # noqa: BLE001
            raise DeviceFault(f"{self.describe()}: cannot start acquisition: {exc}") from exc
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
        if self._port is not None:
            self._port.flush()

    def _on_close(self) -> None:
        self._release()

    def _release(self) -> None:
        self._stop_streaming()
        try:
            if self.acquisition is not None:
                self.acquisition.close()
        finally:
            self.acquisition = None
            if self._port is not None:
                self._port.close()
                self._port = None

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
    def set_exposure_us(self, us: float) -> float:
        """Change the exposure now (serial registers and/or GenICam node); returns it."""
        with self._lock:
            if self.registers is not None:
                return self._guard(self.registers.set_exposure_us, us)
            if self.acquisition is not None and self.acquisition.set_node("ExposureTime",
                                                                          float(us)):
                return float(self.acquisition.get_node("ExposureTime"))
            raise BackendError(f"{self.describe()}: no way to set the exposure (no serial "
                               f"link, no ExposureTime node)")

    def identity(self) -> dict[str, Any]:
        """The GenTL device's SFNC identity nodes, the camera's model id over the serial
        link, the settings read back, the intrinsics and the acquisition counters."""
        out: dict[str, Any] = {**super().identity(), "emulated": self.params.emulate,
                               "pixel_format": self.params.pixel_format}
        acq = self.acquisition
        if acq is not None and acq.ia is not None:
            for key, node in (("vendor", "DeviceVendorName"), ("model", "DeviceModelName"),
                              ("serial", "DeviceSerialNumber"),
                              ("firmware", "DeviceFirmwareVersion")):
                try:
                    value = acq.get_node(node)
                except Exception:  # noqa: BLE001 - identity reports what the producer has
                    value = None
                if value is not None:
                    out[key] = str(value)
        try:
            if self.registers is not None:
                out["camera_model_id"] = f"0x{self.registers.model_id():04X}"
            out.update({k: (dataclasses.asdict(v) if isinstance(v, Roi) else v)
                        for k, v in self.describe_settings().items()})
        except Exception as exc:  # noqa: BLE001 - identity never raises
            out["settings_error"] = f"{type(exc).__name__}: {exc}"
        out["intrinsics_px"] = dict(self._calib) if self._calib is not None else None
        out["units"] = {"image": "mono8 grey levels", "exposure": "µs"}
        s = self.stats
        out["status"] = {"frames": s.frames, "dropped": s.dropped, "underruns": s.underruns,
                         "error": str(self._error) if self._error is not None else None}
        return out

    def describe_settings(self) -> dict[str, Any]:
        """What the camera and the producer report now (for logs and `vfd check`)."""
        out: dict[str, Any] = {}
        if self.registers is not None:
            roi = self.registers.roi()
            out.update(exposure_us=self.registers.exposure_us(),
                       frame_time_us=self.registers.frame_time_us(), roi=roi)
        if self.acquisition is not None:
            for node in ("Width", "Height", "PixelFormat", "ExposureTime"):
                out[f"gentl_{node}"] = self.acquisition.get_node(node)
        return out
