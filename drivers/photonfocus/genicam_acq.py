"""Image acquisition through a GenTL producer (.cti) with harvesters, and mono8 conversion.

harvesters 1.4 API used (checked against the installed harvesters/core.py):
`Harvester().add_file(cti)`, `.update()`, `.device_info_list`, `.create(selector)` → an
ImageAcquirer with `.remote_device.node_map`, `.num_buffers`, `.start()`, `.stop()`,
`.try_fetch(timeout=s)` (None on timeout), `.data_streams[0].module.num_underrun`
(GenTL STREAM_INFO_NUM_UNDERRUN: frames lost because no buffer was queued) and
`.destroy()`; a buffer's `.module.frame_id`, `.timestamp_ns`, `.payload.components[0]`
with `.data` (a view into the GenTL buffer, copied here before the buffer is re-queued),
`.width`, `.height`, `.data_format`; `buffer.queue()` hands it back to the producer.

The remote device's node map (`node_map`) is written by `vfd_drivers.photonfocus.features`
with SFNC names. TLSimu.cti (the GenTL reference producer shipped in the genicam 1.5.0
wheel) has Width, Height, PixelFormat, TriggerMode, TriggerSource and TriggerSoftware but
no OffsetX/Y, ExposureTime or AcquisitionFrameRate.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vfd_hal.errors import BackendError, DeviceFault, DeviceTimeout

log = logging.getLogger(__name__)

# GenICam Bayer names give the colour of the first two pixels of the first row; OpenCV's
# give the second and third pixel of the second row, so the names swap pairwise.
_BAYER_TO_GRAY = {
    "BayerRG8": cv2.COLOR_BayerBG2GRAY,
    "BayerBG8": cv2.COLOR_BayerRG2GRAY,
    "BayerGR8": cv2.COLOR_BayerGB2GRAY,
    "BayerGB8": cv2.COLOR_BayerGR2GRAY,
}
_COLOR_TO_GRAY = {
    "RGB8": cv2.COLOR_RGB2GRAY,
    "BGR8": cv2.COLOR_BGR2GRAY,
    "RGBa8": cv2.COLOR_RGBA2GRAY,
    "BGRa8": cv2.COLOR_BGRA2GRAY,
}
_MONO_BITS = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono14": 14, "Mono16": 16}


def to_mono8(data: np.ndarray, pixel_format: str, width: int, height: int) -> np.ndarray:
    """A frame of `pixel_format` as a (height, width) uint8 array (a new array)."""
    if pixel_format in _MONO_BITS:
        img = np.asarray(data).reshape(height, width)
        shift = _MONO_BITS[pixel_format] - 8
        return (img >> shift).astype(np.uint8) if shift else img.astype(np.uint8, copy=True)
    if pixel_format in _COLOR_TO_GRAY:
        img = np.asarray(data, dtype=np.uint8).reshape(height, width, -1)
        return cv2.cvtColor(img, _COLOR_TO_GRAY[pixel_format])
    if pixel_format in _BAYER_TO_GRAY:
        img = np.asarray(data, dtype=np.uint8).reshape(height, width)
        return cv2.cvtColor(img, _BAYER_TO_GRAY[pixel_format])
    raise DeviceFault(f"pixel format {pixel_format!r} cannot be converted to mono8; supported: "
                      f"{sorted([*_MONO_BITS, *_COLOR_TO_GRAY, *_BAYER_TO_GRAY])}")


def fit_to(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Centre-crop a larger frame to width × height; resize when it is smaller in any axis."""
    h, w = img.shape[:2]
    if (w, h) == (width, height):
        return img
    if w >= width and h >= height:
        y0, x0 = (h - height) // 2, (w - width) // 2
        return np.ascontiguousarray(img[y0:y0 + height, x0:x0 + width])
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)


@dataclass(slots=True)
class RawFrame:
    """One fetched frame, already mono8 and owned by Python."""

    image: np.ndarray
    frame_id: int
    timestamp_ns: int
    pixel_format: str


class GenTLAcquisition:
    """One GenTL device opened through harvesters."""

    def __init__(self, cti: str | Path, selector: int | dict[str, str] = 0,
                 num_buffers: int = 8) -> None:
        self.cti = Path(cti)
        self.selector = selector
        self.num_buffers = num_buffers
        self._h: Any = None
        self.ia: Any = None

    def open(self) -> None:
        if not self.cti.is_file():
            raise BackendError(f"GenTL producer {self.cti} does not exist")
        from harvesters.core import Harvester

        self._h = Harvester()
        try:
            self._h.add_file(str(self.cti), check_existence=True)
            self._h.update()
            devices = self._h.device_info_list
            if not devices:
                raise DeviceFault(f"GenTL producer {self.cti.name} lists no device")
            self.ia = self._h.create(self.selector)
        except DeviceFault:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - harvesters/genicam raise many types
            self.close()
            raise DeviceFault(f"cannot open GenTL device {self.selector!r} through "
                              f"{self.cti.name}: {type(exc).__name__}: {exc}") from exc
        self.ia.num_buffers = max(self.num_buffers, self.ia.min_num_buffers)

    # -- nodes -----------------------------------------------------------------------------
    @property
    def node_map(self):
        return self.ia.remote_device.node_map

    # -- streaming -------------------------------------------------------------------------
    def start(self) -> None:
        self.ia.start()

    def stop(self) -> None:
        if self.ia is not None and self.ia.is_acquiring():
            self.ia.stop()

    def underruns(self) -> int:
        try:
            return int(self.ia.data_streams[0].module.num_underrun)
        except Exception:  # noqa: BLE001 - optional GenTL info; not every producer has it
            return 0

    def fetch(self, timeout_s: float, stop: threading.Event | None = None) -> RawFrame | None:
        """Next frame; None if `stop` was set meanwhile; DeviceTimeout after `timeout_s`.

        Polls in 50 ms slices so that a stop request is seen quickly.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            if stop is not None and stop.is_set():
                return None
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeout(f"no frame from {self.cti.name} within "
                                    f"{timeout_s:g} s")
            try:
                buf = self.ia.try_fetch(timeout=min(0.05, left))
            except Exception as exc:  # noqa: BLE001
                raise DeviceFault(f"fetch from {self.cti.name} failed: "
                                  f"{type(exc).__name__}: {exc}") from exc
            if buf is None:
                continue
            try:
                comp = buf.payload.components[0]
                fmt = str(comp.data_format)
                image = to_mono8(comp.data, fmt, int(comp.width), int(comp.height))
                return RawFrame(image, int(buf.module.frame_id), int(buf.timestamp), fmt)
            finally:
                buf.queue()

    def close(self) -> None:
        try:
            self.stop()
            if self.ia is not None:
                self.ia.destroy()
        finally:
            self.ia = None
            if self._h is not None:
                self._h.reset()
                self._h = None
