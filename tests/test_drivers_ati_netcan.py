"""ATI Net CAN OEM: protocol byte vectors, the driver against its emulator, fault injection.

Byte vectors follow the frame layout of the public TRI driver
(ToyotaResearchInstitute/tri_hardware_drivers, ati_netcanoem_ft_driver/src/
ati_netcanoem_ft_driver/ati_netcanoem_ft_driver.cpp and its header): ID =
(base_id << 4) | opcode, big-endian fields; SG reply A = uint16 status + int16 SG0, SG2, SG4
(DLC 8), SG reply B = int16 SG1, SG3, SG5 (DLC 6); matrix row = three frames (opcodes 2, 3, 4)
of two float32; counts = two uint32; firmware = uint8 major, uint8 minor, uint16 build;
serial = 8 ASCII bytes. Base ID 10 is the example of that driver's README
(`sensor_base_can_id:=10`). The source has no literal hex dumps, so each vector below is
written out by hand from that layout (float32 hex per IEEE 754).
"""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import numpy as np
import pytest

import vfd_hal
from vfd_drivers.ati_netcan import protocol as p
from vfd_drivers.ati_netcan.emulator import AtiNetCanEmulator
from vfd_hal.device import DeviceContext, State
from vfd_hal.errors import BackendError, DeviceFault, DeviceTimeout

_counter = itertools.count()
T_OK = 1.0  # generous answer timeout where success is expected (shared, loaded CI cores)


@pytest.fixture
def channel(request) -> str:
    return f"ati-{request.node.name}-{next(_counter)}"


def quantization_bound(emu: AtiNetCanEmulator) -> np.ndarray:
    """Worst-case wrench error from rounding each gauge to an integer (±0.5 count)."""
    counts = p.counts_vector(emu.counts_per_force, emu.counts_per_torque)
    return 0.5 * np.abs(emu.calibration).sum(axis=1) / counts + 1e-9


# -- protocol: byte vectors --------------------------------------------------------------
def test_can_id_is_base_shifted_by_four_or_opcode():
    assert p.can_id(10, p.READ_SG_A) == 0x0A0
    assert p.can_id(10, p.READ_FIRMWARE_VERSION) == 0x0AF
    assert p.can_id(0x7F, 0xF) == 0x7FF
    with pytest.raises(ValueError, match="base_id"):
        p.can_id(0x80, 0)
    assert p.request_matrix_row(10, 4) == p.Frame(0x0A2, bytes([0x04]))
    assert p.request_set_calibration(10, 3) == p.Frame(0x0A6, bytes([0x03]))
    assert p.request_sg(10) == p.Frame(0x0A0, b"")


def test_decode_sg_vector():
    # status 0, SG0 300, SG2 -200, SG4 32767
    a = p.Frame(0x0A0, bytes.fromhex("0000 012C FF38 7FFF"))
    # SG1 1, SG3 -32768, SG5 -1
    b = p.Frame(0x0A1, bytes.fromhex("0001 8000 FFFF"))
    status, gauges = p.decode_sg(a, b)
    assert status == 0
    np.testing.assert_array_equal(gauges, [300, 1, -200, -32768, 32767, -1])
    assert p.encode_sg(10, 0, gauges) == [a, b]


def test_decode_matrix_row_vector():
    frames = [p.Frame(0x0A2, bytes.fromhex("3F800000 C0200000")),   # 1.0, -2.5
              p.Frame(0x0A3, bytes.fromhex("00000000 42C80000")),   # 0.0, 100.0
              p.Frame(0x0A4, bytes.fromhex("BF000000 3E800000"))]   # -0.5, 0.25
    row = p.decode_matrix_row(frames)
    np.testing.assert_array_equal(row, [1.0, -2.5, 0.0, 100.0, -0.5, 0.25])
    assert p.encode_matrix_row(10, row) == frames


def test_decode_counts_serial_firmware_calibration_vectors():
    assert p.decode_counts(p.Frame(0x0A7, bytes.fromhex("000F4240 00002710"))) == (1_000_000,
                                                                                  10_000)
    assert p.decode_serial(p.Frame(0x0A5, b"FT123456")) == "FT123456"
    assert p.decode_firmware(p.Frame(0x0AF, bytes.fromhex("02 01 002A"))) == (2, 1, 42)
    assert p.decode_active_calibration(p.Frame(0x0A6, bytes([0x03]))) == 3


@pytest.mark.parametrize("frame_a, frame_b, message", [
    (p.Frame(0x0A0, bytes(7)), p.Frame(0x0A1, bytes(6)), "must carry 8 bytes, got 7"),
    (p.Frame(0x0A0, bytes(8)), p.Frame(0x0A1, bytes(8)), "must carry 6 bytes, got 8"),
    (p.Frame(0x0A0, bytes(8)), p.Frame(0x0A5, bytes(6)), "expected a reply with opcode 0x1"),
])
def test_decode_sg_rejects_wrong_layout(frame_a, frame_b, message):
    with pytest.raises(p.ProtocolError, match=message):
        p.decode_sg(frame_a, frame_b)


def test_decode_status_names_bits():
    assert p.decode_status(0) == []
    assert p.decode_status(0x8021) == ["WATCHDOG_RESET", "SUPPLY_VOLTAGE_TOO_LOW", "ANY_ERROR"]
    assert p.decode_status(1 << 9) == ["BIT9"]


def test_wrench_and_gauges_are_inverse():
    rng = np.random.default_rng(3)
    matrix = np.eye(6) * 50.0 + rng.standard_normal((6, 6))
    bias = rng.uniform(-100, 100, 6)
    wrench = np.array([5.0, -3.0, 12.0, 0.2, -0.1, 0.05])
    gauges = p.gauges_from_wrench(matrix, wrench, bias, 1e4, 1e5)
    np.testing.assert_allclose(p.wrench_from_gauges(matrix, gauges, bias, 1e4, 1e5), wrench,
                               rtol=1e-10, atol=1e-12)


# -- driver against its emulator ---------------------------------------------------------
def test_driver_reads_identity_and_wrench(channel):
    wrench = (12.5, -4.0, 30.0, 0.8, -0.3, 0.05)
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulate=True, timeout_s=T_OK, emulator_wrench=wrench) as ft:
        emu = ft.emulator
        assert ft.state is State.ACTIVE
        assert ft.serial == emu.serial and ft.firmware == emu.firmware
        np.testing.assert_array_equal(ft.calibration_matrix, emu.calibration)
        assert (ft.counts_per_force, ft.counts_per_torque) == (emu.counts_per_force,
                                                               emu.counts_per_torque)
        bound = quantization_bound(emu)
        first = ft.read()
        got = np.concatenate([first.force, first.torque])
        assert np.all(np.abs(got - wrench) <= bound)
        assert first.header.frame_id == "ft_sensor"
        emu.set_wrench([-100.0, 50.0, 0.0, -2.0, 1.5, 0.0])
        w = ft.read()
        got = np.concatenate([w.force, w.torque])
        assert np.all(np.abs(got - [-100.0, 50.0, 0.0, -2.0, 1.5, 0.0]) <= bound)
        assert w.header.seq == first.header.seq + 1


def test_tare_removes_gauge_offset(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulate=True, timeout_s=T_OK) as ft:
        emu = ft.emulator
        emu.gauge_offset = np.array([800.0, -650.0, 1200.0, 300.0, -900.0, 50.0])
        bound = quantization_bound(emu)
        emu.set_wrench([10.0, 0.0, -20.0, 0.0, 0.5, 0.0])
        before = ft.read()
        err_before = np.abs(np.concatenate([before.force, before.torque])
                            - [10.0, 0.0, -20.0, 0.0, 0.5, 0.0])
        assert np.any(err_before > 10 * bound)  # the offset is visible untared
        emu.set_wrench(np.zeros(6))
        bias = ft.tare(n_samples=20)
        assert np.all(np.abs(bias - emu.gauge_offset) <= 0.5)
        emu.set_wrench([10.0, 0.0, -20.0, 0.0, 0.5, 0.0])
        after = ft.read()
        got = np.concatenate([after.force, after.torque])
        assert np.all(np.abs(got - [10.0, 0.0, -20.0, 0.0, 0.5, 0.0]) <= 2 * bound)
        ft.clear_bias()
        assert np.allclose(ft.bias, 0.0)


def test_external_emulator_with_wrench_source_and_base_id(channel):
    samples = iter(np.linspace(0.0, 50.0, 200))
    with AtiNetCanEmulator(channel, base_id=0x0A, serial="SN-EXT01",
                           wrench_source=lambda: [0.0, 0.0, next(samples), 0.0, 0.0, 0.0]) as emu:
        ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x0A)
        with ft:
            assert ft.serial == "SN-EXT01"
            fz = [ft.read().force[2] for _ in range(3)]
        assert np.all(np.diff(fz) > 0)  # each read asks the source for a new sample
        assert emu.requests_served >= 3 + 10
    assert not emu.running


def test_calibration_index_refused(channel):
    with AtiNetCanEmulator(channel, n_calibrations=1):
        ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 calibration=3)
        with pytest.raises(DeviceFault, match="refused calibration 3"):
            ft.configure()
        ft.close()


def test_shared_wrench_source(channel):
    ctx = DeviceContext(shared={"ft.wrench_source": lambda: [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]})
    with vfd_hal.open_device("ft", "ati-netcan", context=ctx, interface="virtual",
                             channel=channel, emulate=True, timeout_s=T_OK,
                             emulator_source="shared") as ft:
        np.testing.assert_allclose(ft.read().force, [1.0, 2.0, 3.0],
                                   atol=float(quantization_bound(ft.emulator)[:3].max()))
    ft2 = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel + "b",
                              emulate=True, timeout_s=T_OK, emulator_source="shared")
    with pytest.raises(DeviceFault, match="context.shared\\['ft.wrench_source'\\]"):
        ft2.configure()
    ft2.close()


# -- faults ------------------------------------------------------------------------------
def test_silence_times_out_and_faults_then_recovers(channel):
    ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulate=True, timeout_s=0.1)
    with ft:
        ft.emulator.silence()
        with pytest.raises(DeviceTimeout, match="no answer to read SG data within 100 ms"):
            ft.read()
        assert ft.state is State.FAULT
        with pytest.raises(DeviceTimeout):
            ft.recover()  # the sensor is still silent: stays in FAULT
        assert ft.state is State.FAULT
        ft.emulator.resume()
        ft.recover()
        assert ft.state is State.INACTIVE
        ft.activate()
        assert np.allclose(ft.read().force, 0.0, atol=0.1)


def test_status_bits_become_fault_with_names(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulate=True, timeout_s=T_OK) as ft:
        ft.emulator.set_status((1 << 5) | (1 << 11) | (1 << 15))
        with pytest.raises(DeviceFault) as info:
            ft.read()
        msg = str(info.value)
        assert "0x8820" in msg
        for name in ("SUPPLY_VOLTAGE_TOO_LOW", "TEMP_TOO_HIGH", "ANY_ERROR"):
            assert name in msg
        assert ft.state is State.FAULT and "TEMP_TOO_HIGH" in ft.fault_reason


def test_malformed_frame_faults(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulate=True, timeout_s=T_OK) as ft:
        ft.emulator.malform_next(1)
        with pytest.raises(DeviceFault, match="malformed frame.*must carry 8 bytes, got 7"):
            ft.read()
        assert ft.state is State.FAULT


def test_bus_error_frame_faults(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulate=True, timeout_s=T_OK) as ft:
        ft.emulator.bus_error_next(1)
        with pytest.raises(DeviceFault, match="CAN error frame"):
            ft.read()
        assert ft.state is State.FAULT


def test_tare_fault_enters_fault_state(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulate=True, timeout_s=0.02) as ft:
        ft.emulator.silence()
        with pytest.raises(DeviceTimeout):
            ft.tare(n_samples=5)
        assert ft.state is State.FAULT


def test_no_sensor_on_bus_fails_configure(channel):
    ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             timeout_s=0.02)
    with pytest.raises(DeviceTimeout, match="set active calibration"):
        ft.configure()
    assert ft.state is State.UNCONFIGURED  # a failed configure is undone (retry allowed)
    ft.close()
    assert ft.state is State.FINALIZED


@pytest.mark.parametrize("params, message", [
    ({"interface": "udp_multicast"}, "not loopback-only"),
    ({"interface": "pcan", "emulate": True}, "emulate: true needs interface"),
    ({"base_id": 0x80}, "base_id"),
    ({"calibration": 16}, "calibration"),
    ({"timeout_s": 0.0}, "timeout_s"),
    ({"bogus": 1}, "bogus"),
])
def test_bad_params_are_named(params, message):
    with pytest.raises(BackendError, match=message):
        vfd_hal.open_device("ft", "ati-netcan", **params)


def test_close_leaves_no_threads(channel):
    before = {t.ident for t in threading.enumerate()}
    for i in range(3):
        with vfd_hal.open_device("ft", "ati-netcan", interface="virtual",
                                 channel=f"{channel}-{i}", emulate=True, timeout_s=T_OK) as ft:
            ft.read()
    leftover = [t for t in threading.enumerate()
                if t.ident not in before and t.name == "ati-netcan-emulator"]
    assert leftover == []


# -- socketcan ---------------------------------------------------------------------------
VCAN = Path("/sys/class/net/vcan0")


@pytest.mark.skipif(not VCAN.exists(), reason="no vcan0 interface here (create one with "
                    "`ip link add dev vcan0 type vcan && ip link set up vcan0`)")
def test_socketcan_vcan_round_trip():
    wrench = (3.0, -2.0, 25.0, 0.1, 0.0, -0.2)
    with vfd_hal.open_device("ft", "ati-netcan", interface="socketcan", channel="vcan0",
                             base_id=0x21, emulate=True, timeout_s=T_OK,
                             emulator_wrench=wrench) as ft:
        w = ft.read()
        got = np.concatenate([w.force, w.torque])
        assert np.all(np.abs(got - wrench) <= quantization_bound(ft.emulator))
