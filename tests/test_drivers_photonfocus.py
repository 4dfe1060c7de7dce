"""Photonfocus camera driver: GenICam (SFNC) settings, image conversion, TLSimu for real.

The settings logic is checked against a recording stand-in node map (the write order SFNC
needs, fallback names, refusals) and against TLSimu's real node map (harvesters'
remote-device node map of the GenTL reference producer shipped in genicam 1.5.0), read back
through harvesters itself rather than through the driver.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from vfd_drivers.photonfocus import features
from vfd_drivers.photonfocus.driver import PhotonfocusCamera, tlsimu_path
from vfd_drivers.photonfocus.genicam_acq import GenTLAcquisition, RawFrame, fit_to, to_mono8
from vfd_hal import DeviceContext, open_device
from vfd_hal.device import State
from vfd_hal.errors import BackendError, DeviceFault, DeviceTimeout
from vfd_hal.testing import BackendContract

pytest.importorskip("harvesters")


def _wait_frames(cam, n: int, limit_s: float = 30.0):
    """Read until n distinct frames were seen (bounded wait, no timing assertion)."""
    seqs, deadline, img = [], time.monotonic() + limit_s, None
    while len(seqs) < n and time.monotonic() < deadline:
        img = cam.read()
        if img is not None and (not seqs or img.header.seq != seqs[-1]):
            seqs.append(img.header.seq)
        time.sleep(0.01)
    assert len(seqs) == n, f"only {len(seqs)} frames arrived"
    return seqs, img


# -- SFNC settings against a recording node map -----------------------------------------------
class FakeNode:
    def __init__(self, log, name, value, *, lo=None, hi=None, inc=None, options=None,
                 access=4):
        self._log, self._name, self._value, self._access = log, name, value, access
        if lo is not None:
            self.min, self.max = lo, hi
        if inc is not None:
            self.inc = inc
        if options is not None:
            self.symbolics = options

    def get_access_mode(self):
        return self._access

    @property
    def value(self):
        return self._value

    @value.setter
    def value(self, v):
        self._log.append((self._name, v))
        if isinstance(v, float):  # a camera rounds exposure to its 10 µs clock
            v = round(v / 10.0) * 10.0
        self._value = v

    def execute(self):
        self._log.append((self._name, "execute"))


class FakeNodeMap:
    def __init__(self, **nodes):
        self.log: list = []
        self.nodes = {}
        for name, spec in nodes.items():
            value, kw = spec if isinstance(spec, tuple) else (spec, {})
            self.nodes[name] = FakeNode(self.log, name, value, **kw)

    def has_node(self, name):
        return name in self.nodes

    def get_node(self, name):
        return self.nodes[name]


def full_camera() -> FakeNodeMap:
    """A node map with every feature the driver uses, SFNC 1.x exposure name."""
    return FakeNodeMap(
        PixelFormat=("Mono8", {"options": ("Mono8", "Mono10", "Mono12")}),
        Width=(752, {"lo": 16, "hi": 752, "inc": 16}), Height=(582, {"lo": 2, "hi": 582,
                                                                     "inc": 2}),
        OffsetX=(0, {"lo": 0, "hi": 736, "inc": 16}), OffsetY=(0, {"lo": 0, "hi": 580,
                                                                   "inc": 2}),
        ExposureAuto=("Continuous", {"options": ("Off", "Continuous")}),
        ExposureTimeAbs=(1000.0, {"lo": 10.0, "hi": 1e6}),
        AcquisitionFrameRateEnable=False, AcquisitionFrameRate=(30.0, {"lo": 1.0, "hi": 300.0}),
        TriggerSelector=("FrameStart", {"options": ("FrameStart",)}),
        TriggerMode=("Off", {"options": ("Off", "On")}),
        TriggerSource=("Software", {"options": ("Software", "Line1")}),
        TriggerSoftware=(None, {}))


def test_settings_go_to_the_nodes_in_sfnc_order():
    nm = full_camera()
    got = features.apply(features.NodeMap(nm), features.Settings(
        pixel_format="Mono12", width=320, height=240, offset_x=212, offset_y=170,
        exposure_us=2004.0, frame_rate_hz=100.0, trigger="hardware", trigger_source="Line1"))
    assert nm.log == [
        ("PixelFormat", "Mono12"),
        ("OffsetX", 0), ("OffsetY", 0),  # offsets first to 0: every step stays on the sensor
        ("Width", 320), ("Height", 240), ("OffsetX", 208), ("OffsetY", 170),  # 212 → 16 px grid
        ("ExposureAuto", "Off"), ("ExposureTimeAbs", 2004.0),  # the SFNC 1.x name
        ("AcquisitionFrameRateEnable", True), ("AcquisitionFrameRate", 100.0),
        ("TriggerSelector", "FrameStart"), ("TriggerMode", "On"), ("TriggerSource", "Line1")]
    assert got["ExposureTime"] == 2000.0 and got["OffsetX"] == 208


def test_free_run_is_set_and_software_trigger_fires():
    nm = full_camera()
    nm.nodes["TriggerMode"]._value = "On"
    features.apply(features.NodeMap(nm), features.Settings())
    assert nm.log == [("TriggerMode", "Off")]
    nodes = features.NodeMap(nm)
    features.apply(nodes, features.Settings(trigger="software"))
    nodes.execute("TriggerSoftware")
    assert nm.log[-3:] == [("TriggerMode", "On"), ("TriggerSource", "Software"),
                           ("TriggerSoftware", "execute")]


@pytest.mark.parametrize("settings, match", [
    (features.Settings(exposure_us=500.0), "`exposure_us` needs the GenICam feature "
     "ExposureTime / ExposureTimeAbs"),
    (features.Settings(width=64, height=64, offset_x=8, offset_y=0), "`offset_x` needs .*OffsetX"),
    (features.Settings(frame_rate_hz=50.0), "`frame_time_us` needs .*AcquisitionFrameRate"),
    (features.Settings(trigger="software"), "`trigger` needs .*TriggerMode"),
])
def test_a_missing_feature_refuses_before_anything_is_written(settings, match):
    nm = FakeNodeMap(Width=(640, {"lo": 8, "hi": 640, "inc": 8}),
                     Height=(480, {"lo": 8, "hi": 480, "inc": 8}))
    with pytest.raises(features.FeatureMissing, match=match) as info:
        features.apply(features.NodeMap(nm, "camera:photonfocus"), settings)
    assert "it offers: Width, Height" in str(info.value)
    assert nm.log == []


def test_read_only_node_and_rejected_values_are_clear():
    nm = full_camera()
    nm.nodes["ExposureTimeAbs"]._access = 3  # RO
    with pytest.raises(features.FeatureMissing, match="ExposureTime"):
        features.apply(features.NodeMap(nm), features.Settings(exposure_us=100.0))
    with pytest.raises(DeviceFault, match="cannot set PixelFormat to 'RGB8'.*Mono8, Mono10"):
        features.apply(features.NodeMap(full_camera()), features.Settings(pixel_format="RGB8"))
    with pytest.raises(DeviceFault, match="ExposureTime.* outside"):
        features.set_exposure(features.NodeMap(full_camera()), 5.0)


# -- image conversion -----------------------------------------------------------------------
def test_to_mono8_formats():
    rgb = np.array([255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255], dtype=np.uint8)
    assert to_mono8(rgb, "RGB8", 2, 2).tolist() == [[76, 150], [29, 255]]
    mono12 = np.array([4095, 2048, 16, 0], dtype=np.uint16)
    assert to_mono8(mono12, "Mono12", 2, 2).tolist() == [[255, 128], [1, 0]]
    with pytest.raises(DeviceFault, match="Mono10Packed"):
        to_mono8(rgb, "Mono10Packed", 2, 2)


def test_fit_to_crops_centre_or_resizes():
    img = np.arange(36, dtype=np.uint8).reshape(6, 6)
    assert fit_to(img, 2, 2).tolist() == [[14, 15], [20, 21]]
    assert fit_to(img, 12, 6).shape == (6, 12)


def test_drop_count_from_frame_id_gaps():
    cam = PhotonfocusCamera(PhotonfocusCamera.Params(emulator={}))
    for fid in (0, 1, 4, 5, 9):
        cam._to_image(RawFrame(np.zeros((2, 2), np.uint8), fid, 0, "Mono8"))
    assert (cam.stats.frames, cam.stats.id_gaps, cam.stats.dropped) == (5, 5, 5)


# -- harvesters against TLSimu, for real ----------------------------------------------------
def test_tlsimu_ships_with_genicam():
    assert tlsimu_path().name == "TLSimu.cti"


def test_gentl_underruns_are_counted():
    acq = GenTLAcquisition(tlsimu_path(), {"model": "TLSimuMono",
                                           "serial_number": "SN_InterfaceA_0"}, 5)
    acq.open()
    try:
        acq.start()
        first = acq.fetch(2.0)
        time.sleep(0.3)  # do not fetch: the 5 queued buffers fill and frames are lost
        assert acq.underruns() > 0
        later = acq.fetch(2.0)
        assert later.frame_id > first.frame_id
    finally:
        acq.close()


def test_camera_streams_tlsimu_frames_with_settings_in_its_node_map():
    with open_device("camera", "photonfocus", emulator={}, width=320, height=240,
                     pixel_format="Mono8", fx=400.0, fy=401.0, cx=160.0, cy=120.0,
                     frame_timeout_s=10.0) as cam:
        seqs, img = _wait_frames(cam, 5)
        assert seqs == sorted(seqs) and len(set(seqs)) == 5
        assert img.encoding == "mono8" and img.data.dtype == np.uint8
        assert (img.width, img.height) == (320, 240)
        assert img.intrinsics.fx == 400.0 and img.intrinsics.width == 320
        nm = cam.acquisition.ia.remote_device.node_map  # harvesters' own view
        assert (nm.Width.value, nm.Height.value, nm.PixelFormat.value) == (320, 240, "Mono8")
        assert nm.TriggerMode.value == "Off"
        assert cam.describe_settings()["Width"] == 320
        cam.deactivate()  # the fetch thread has stopped: its counters are final
        s = cam.stats
        assert s.frames >= 5 and s.dropped == max(s.id_gaps, s.underruns) >= 0
    assert cam.state is State.FINALIZED


@pytest.mark.parametrize("params, feature", [
    ({"exposure_us": 2000}, "ExposureTime"),
    ({"width": 320, "height": 240, "offset_x": 216}, "OffsetX"),
    ({"frame_time_us": 10_000}, "AcquisitionFrameRate"),
])
def test_tlsimu_lacks_features_and_says_so(params, feature):
    cam = open_device("camera", "photonfocus", emulator={}, **params)
    with pytest.raises(BackendError, match=f"needs the GenICam feature {feature}.*it offers: "
                                           "Width, Height, PixelFormat, TriggerMode"):
        cam.configure()
    assert cam.acquisition is None
    cam.close()


def test_software_trigger_through_tlsimu():
    with open_device("camera", "photonfocus", emulator={}, width=64, height=64,
                     trigger="software", frame_timeout_s=30.0) as cam:
        nm = cam.acquisition.ia.remote_device.node_map
        assert (nm.TriggerMode.value, nm.TriggerSource.value) == ("On", "Software")
        time.sleep(0.3)
        assert cam.read() is None  # no trigger, no frame
        cam.trigger()
        _, img = _wait_frames(cam, 1)
        assert (img.width, img.height) == (64, 64)
    with pytest.raises(BackendError, match=r"trigger\(\) needs trigger: software"):
        with open_device("camera", "photonfocus", emulator={}) as cam:
            cam.trigger()


def test_size_the_producer_cannot_set_is_resized():
    # TLSimu's Width moves in steps of 4: 322 is delivered as 320 and resized to 322
    with open_device("camera", "photonfocus", emulator={}, width=322, height=240,
                     frame_timeout_s=10.0) as cam:
        _, img = _wait_frames(cam, 2)
        assert (img.width, img.height) == (322, 240)
        assert cam.acquisition.ia.remote_device.node_map.Width.value == 320


def test_colour_producer_is_converted_to_mono8(tmp_path):
    calib = tmp_path / "cam.yaml"
    calib.write_text("camera_matrix: {rows: 3, cols: 3, data: [500, 0, 64, 0, 510, 48, 0, 0, 1]}"
                     "\nimage_width: 128\nimage_height: 96\n")
    with open_device("camera", "photonfocus", context=DeviceContext(base_dir=tmp_path),
                     emulator={}, device_serial="SN_InterfaceA_1", pixel_format="RGB8",
                     width=128, height=96, calibration="cam.yaml",
                     frame_timeout_s=10.0) as cam:
        _, img = _wait_frames(cam, 2)
        assert img.data.shape == (96, 128)
        assert (img.intrinsics.fx, img.intrinsics.fy, img.intrinsics.cx) == (500, 510, 64)
        assert cam.describe_settings()["PixelFormat"] == "RGB8"


def test_frame_timeout_faults_and_recovers():
    cam = open_device("camera", "photonfocus", emulator={}, width=64, height=64,
                      trigger="software", frame_timeout_s=3.0)
    cam.configure()
    cam.activate()  # software trigger and nobody triggers: the producer delivers nothing
    deadline = time.monotonic() + 10
    with pytest.raises(DeviceTimeout, match="no frame from TLSimu.cti within 3 s"):
        while time.monotonic() < deadline:
            assert cam.read() is None
            time.sleep(0.05)
    assert cam.state is State.FAULT
    cam.recover()
    cam.activate()
    cam.trigger()
    _wait_frames(cam, 1)
    cam.close()


def test_a_missing_producer_is_named():
    cam = open_device("camera", "photonfocus", cti="missing.cti",
                      context=DeviceContext(base_dir=Path("/nonexistent")))
    with pytest.raises(BackendError, match="/nonexistent/missing.cti does not exist"):
        cam.configure()


class TestPhotonfocusContract(BackendContract):
    """Bad params, failing hooks, leftovers (vfd_hal.testing) against TLSimu. TLSimu cannot
    be silenced or made to send garbage (its trigger mode is locked while it acquires): the
    frame timeout is tested above with a software trigger nobody fires."""

    KIND, BACKEND = "camera", "photonfocus"
    PARAMS = {"emulator": {}, "width": 64, "height": 64,
              "frame_timeout_s": 10.0}  # a fault threshold: generous on a loaded machine
    BAD_PARAMS = [({"emulator": None}, r"cti .* is required unless `emulator: \{\}`"),
                  ({"emulate": True}, "`emulate: true` is now `emulator: {}`"),
                  ({"emulator": {"producer": "x"}}, "emulator.producer: unknown parameter"),
                  ({"fx": 1.0}, "all of fx, fy, cx, cy"),
                  ({"clser_library": "/x.so"}, "clser_library"),
                  ({"width": None, "height": None, "offset_x": 4},
                   "offset_x/offset_y need width"),
                  ({"trigger": "sometimes"}, "trigger")]
