"""Photonfocus camera driver: register protocol, clser, emulator, and TLSimu for real."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from vfd_drivers.photonfocus import registers as reg
from vfd_drivers.photonfocus.clser import ClSerialPort, InProcessPort
from vfd_drivers.photonfocus.driver import PhotonfocusCamera, tlsimu_path
from vfd_drivers.photonfocus.emulator import ClRegisterFileEmulator
from vfd_drivers.photonfocus.genicam_acq import GenTLAcquisition, RawFrame, fit_to, to_mono8
from vfd_hal import DeviceContext, open_device
from vfd_hal.device import State
from vfd_hal.errors import BackendError, DeviceFault, DeviceTimeout

pytest.importorskip("harvesters")


def _wait_frames(cam, n: int, limit_s: float = 10.0):
    """Read until n distinct frames were seen (bounded wait, no timing assertion)."""
    seqs, deadline, img = [], time.monotonic() + limit_s, None
    while len(seqs) < n and time.monotonic() < deadline:
        img = cam.read()
        if img is not None and (not seqs or img.header.seq != seqs[-1]):
            seqs.append(img.header.seq)
        time.sleep(0.01)
    assert len(seqs) == n, f"only {len(seqs)} frames arrived"
    return seqs, img


# -- register protocol: byte vectors ---------------------------------------------------------
def test_write_telegram_matches_documented_example():
    # Imperx manual example: write 0x11223344 to register 0x0410
    assert reg.encode_write(0x0410, 0x11223344) == bytes.fromhex("57 04 10 11 22 33 44")
    assert reg.encode_read(0x0410) == bytes.fromhex("52 04 10")
    assert reg.decode_read_reply(bytes.fromhex("06 11 22 33 44")) == 0x11223344
    reg.decode_write_reply(b"\x06")


@pytest.mark.parametrize("reply, match", [
    (bytes.fromhex("15 01"), r"NAK 0x1 \(invalid command\)"),
    (bytes.fromhex("15 02"), "camera receive timeout"),
    (bytes.fromhex("15 7f"), "unknown error code"),
    (bytes.fromhex("3f 00"), "first byte 0x3f is neither ACK nor NAK"),
    (bytes.fromhex("06 11 22"), "3 bytes, expected 5"),
    (b"", "empty"),
])
def test_bad_read_replies_are_faults(reply, match):
    with pytest.raises(DeviceFault, match=match):
        reg.decode_read_reply(reply)


def test_encode_rejects_out_of_range_fields():
    with pytest.raises(ValueError, match="16 bits"):
        reg.encode_read(0x10000)
    with pytest.raises(ValueError, match="32 bits"):
        reg.encode_write(0x10, 2**32)


def test_register_map_overrides_are_checked():
    m = reg.RegisterMap.from_params({"exposure": 0x3000, "time_unit_us": 0.5})
    assert (m.exposure, m.time_unit_us, m.width) == (0x3000, 0.5, 0x0200)
    with pytest.raises(ValueError, match="unknown register name"):
        reg.RegisterMap.from_params({"gain": 1})
    with pytest.raises(ValueError, match="16 bits"):
        reg.RegisterMap.from_params({"width": 0x12345})


# -- emulator over the in-process clser port ------------------------------------------------
def test_emulator_round_trips_settings():
    emu = ClRegisterFileEmulator()
    client = reg.RegisterClient(emu.port())
    assert client.model_id() == 0x0752
    assert client.set_frame_time_us(10_000) == 10_000
    assert client.set_exposure_us(2_500) == 2_500
    assert emu.registers[emu.regmap.exposure] == 2_500
    roi = reg.Roi(320, 240, 216, 171)
    assert client.set_roi(roi) == roi
    # moving a large ROI back to the origin works because offsets are cleared first
    assert client.set_roi(reg.Roi(752, 582, 0, 0)) == reg.Roi(752, 582, 0, 0)


def test_emulator_time_unit_scales_counts():
    regmap = reg.RegisterMap(time_unit_us=0.5)
    emu = ClRegisterFileEmulator(regmap)
    client = reg.RegisterClient(emu.port(), regmap)
    assert client.set_exposure_us(1000.0) == 1000.0
    assert emu.registers[regmap.exposure] == 2000


def test_emulator_parses_split_and_joined_telegrams():
    emu = ClRegisterFileEmulator()
    data = reg.encode_write(0x0100, 1234) + reg.encode_read(0x0100)
    out = b"".join(emu.feed(bytes([b])) for b in data)
    assert out == bytes.fromhex("06") + bytes.fromhex("06 00 00 04 d2")
    assert emu.feed(data) == out
    assert emu.feed(b"\x99\x57\x01") == bytes.fromhex("15 01")  # chunk dropped after NAK


@pytest.mark.parametrize("address, value, match", [
    (0x0100, 5, "value out of range"),  # exposure below 10 µs
    (0x0100, 20_000, "value out of range"),  # exposure longer than the 10 ms frame time
    (0x0200, 800, "value out of range"),  # wider than the 752-pixel sensor
    (0x0000, 1, "read-only"),
    (0x0F00, 1, "unknown register address"),
])
def test_emulator_refuses_bad_writes(address, value, match):
    client = reg.RegisterClient(ClRegisterFileEmulator().port())
    with pytest.raises(DeviceFault, match=match):
        client.write(address, value)


@pytest.mark.parametrize("fault, exc, match", [
    ("silent", DeviceTimeout, "no complete reply"),
    ("truncated", DeviceTimeout, "got 1 of 4 bytes"),
    ("garbage", DeviceFault, "malformed"),
    ("nak", DeviceFault, "receive timeout"),
])
def test_serial_faults_become_device_faults(fault, exc, match):
    emu = ClRegisterFileEmulator()
    port = emu.port()
    client = reg.RegisterClient(port)
    emu.fault = fault
    with pytest.raises(exc, match=match):
        client.read(0x0100)
    emu.fault = None
    port.flush()
    assert client.read(0x0100) == 1000  # healthy again after the fault is gone


def test_in_process_port_times_out_without_reply():
    port = InProcessPort(lambda data: b"")
    port.write(b"\x52\x00\x00", 50)
    with pytest.raises(DeviceTimeout, match="got 0 of 1 bytes"):
        port.read(1, 50)


# -- the ctypes clser binding against a compiled stand-in library -----------------------------
FAKE_CLSER = r"""
#include <string.h>
static char buf[256]; static unsigned n = 0; static int in_use[2];
int clGetNumSerialPorts(unsigned *p) { *p = 2; return 0; }
int clSerialInit(unsigned i, void **ref) {
    if (i > 1) return -10005; if (in_use[i]) return -10003;
    in_use[i] = 1; *ref = (void *)(buf + i); return 0; }
int clSerialWrite(void *ref, char *b, unsigned *size, unsigned t) {
    memcpy(buf + n, b, *size); n += *size; return 0; }
int clSerialRead(void *ref, char *b, unsigned *size, unsigned t) {
    unsigned k = *size < n ? *size : n; memcpy(b, buf, k); memmove(buf, buf + k, n - k);
    n -= k; int short_read = k < *size; *size = k; return short_read ? -10004 : 0; }
void clSerialClose(void *ref) { in_use[(char *)ref - buf] = 0; }
"""


@pytest.fixture(scope="module")
def fake_clser(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to build the stand-in clser library")
    d = tmp_path_factory.mktemp("clser")
    (d / "fake.c").write_text(FAKE_CLSER)
    lib = d / "libclserfake.so"
    subprocess.run([cc, "-shared", "-fPIC", "-o", str(lib), str(d / "fake.c")], check=True)
    return lib


def test_ctypes_binding_loops_back(fake_clser):
    port = ClSerialPort(fake_clser, 0)
    port.write(bytes.fromhex("57 04 10 11 22 33 44"), 100)
    assert port.read(3, 100) == bytes.fromhex("57 04 10")
    assert port.read(4, 100) == bytes.fromhex("11 22 33 44")
    port.write(b"\x06\x01", 100)
    with pytest.raises(DeviceTimeout, match="got 2 of 3 bytes"):
        port.read(3, 100)
    with pytest.raises(DeviceFault, match="port in use"):
        ClSerialPort(fake_clser, 0)
    with pytest.raises(DeviceFault, match=r"index 2 out of range \(2 port"):
        ClSerialPort(fake_clser, 2)
    port.close()
    ClSerialPort(fake_clser, 0).close()  # free again after close


def test_ctypes_binding_rejects_non_clser_library():
    with pytest.raises(BackendError, match="cannot load"):
        ClSerialPort("/nonexistent/libclser.so")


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
    cam = PhotonfocusCamera(PhotonfocusCamera.Params(emulate=True))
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


def test_camera_streams_tlsimu_frames():
    with open_device("camera", "photonfocus", emulate=True, width=320, height=240,
                     exposure_us=2000, frame_time_us=10_000,
                     fx=400.0, fy=401.0, cx=160.0, cy=120.0) as cam:
        seqs, img = _wait_frames(cam, 5)
        assert seqs == sorted(seqs) and len(set(seqs)) == 5
        assert img.encoding == "mono8" and img.data.dtype == np.uint8
        assert (img.width, img.height) == (320, 240)
        assert img.intrinsics.fx == 400.0 and img.intrinsics.width == 320
        s = cam.stats
        assert s.frames >= 5 and s.dropped == max(s.id_gaps, s.underruns) >= 0
        settings = cam.describe_settings()
        assert settings["exposure_us"] == 2000 and settings["frame_time_us"] == 10_000
        assert settings["roi"] == reg.Roi(320, 240, 0, 0)
        assert (settings["gentl_Width"], settings["gentl_Height"]) == (320, 240)
        assert cam.set_exposure_us(3000) == 3000
        assert cam.emulator.registers[cam.emulator.regmap.exposure] == 3000
    assert cam.state is State.FINALIZED


def test_size_the_producer_cannot_set_is_resized():
    # TLSimu's Width moves in steps of 4: 322 is delivered as 320 and resized to 322
    with open_device("camera", "photonfocus", emulate=True, width=322, height=240) as cam:
        _, img = _wait_frames(cam, 2)
        assert (img.width, img.height) == (322, 240)
        assert cam.describe_settings()["gentl_Width"] == 320


def test_colour_producer_is_converted_to_mono8(tmp_path):
    calib = tmp_path / "cam.yaml"
    calib.write_text("camera_matrix: {rows: 3, cols: 3, data: [500, 0, 64, 0, 510, 48, 0, 0, 1]}"
                     "\nimage_width: 128\nimage_height: 96\n")
    with open_device("camera", "photonfocus", context=DeviceContext(base_dir=tmp_path),
                     emulate=True, device_serial="SN_InterfaceA_1", pixel_format="RGB8",
                     width=128, height=96, calibration="cam.yaml") as cam:
        _, img = _wait_frames(cam, 2)
        assert img.data.shape == (96, 128)
        assert (img.intrinsics.fx, img.intrinsics.fy, img.intrinsics.cx) == (500, 510, 64)
        assert cam.describe_settings()["gentl_PixelFormat"] == "RGB8"


def test_frame_timeout_faults_and_recovers():
    cam = open_device("camera", "photonfocus", emulate=True, width=64, height=64,
                      frame_timeout_s=0.3)
    cam.configure()
    # software trigger and nobody triggers: the producer delivers nothing
    assert cam.acquisition.set_node("TriggerMode", "On")
    cam.activate()
    deadline = time.monotonic() + 10
    with pytest.raises(DeviceTimeout, match="no frame from TLSimu.cti within 0.3 s"):
        while time.monotonic() < deadline:
            assert cam.read() is None
            time.sleep(0.05)
    assert cam.state is State.FAULT
    cam.recover()
    assert cam.acquisition.set_node("TriggerMode", "Off")
    cam.activate()
    _wait_frames(cam, 2)
    cam.close()


def test_serial_fault_at_runtime_faults_the_camera():
    cam = open_device("camera", "photonfocus", emulate=True, width=64, height=64)
    cam.configure()
    cam.emulator.fault = "garbage"
    with pytest.raises(DeviceFault, match="malformed"):
        cam.set_exposure_us(500)
    assert cam.state is State.FAULT
    cam.close()


def test_bad_params_are_clear():
    with pytest.raises(BackendError, match="cti .* is required unless emulate"):
        open_device("camera", "photonfocus")
    with pytest.raises(BackendError, match="all of fx, fy, cx, cy"):
        open_device("camera", "photonfocus", emulate=True, fx=1.0)
    with pytest.raises(BackendError, match="unknown register name"):
        open_device("camera", "photonfocus", emulate=True, registers={"gain": 2})
    cam = open_device("camera", "photonfocus", cti="missing.cti",
                      context=DeviceContext(base_dir=Path("/nonexistent")))
    with pytest.raises(BackendError, match="/nonexistent/missing.cti does not exist"):
        cam.configure()
