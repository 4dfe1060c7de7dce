"""ATI Net CAN OEM: protocol byte vectors, the driver against scripted sensors and its emulator.

Byte vectors follow the manual (ATI 9610-05-1030 §7.2 table 4.2; public copy in
mairacanal/modern-cpp-study-group, challenge-1-force-sensor-read/ati-netcanoem.pdf) and the
TRI driver (ToyotaResearchInstitute/tri_hardware_drivers, ati_netcanoem_ft_driver): ID =
(base_id << 4) | opcode, big-endian fields; SG reply A = uint16 status + int16 SG0, SG2, SG4
(DLC 8), SG reply B = int16 SG1, SG3, SG5 (DLC 6); matrix row = three frames (opcodes 2, 3, 4)
of two float32; counts = two uint32; unit codes = two bytes; firmware = uint8 major, uint8
minor, uint16 build; serial = 8 ASCII bytes.

Independent oracles: `ScriptedSensor` answers each request with frames written out here by
hand (float32 hex per IEEE 754; counts, units and gauges chosen so that the wrench in N and
N·m follows by mental arithmetic), or with frames copied from a candump of a real NETCANOEM
(sensor-log.txt in the same repository; base ID 0x7F). The emulator tests compare with the
physical wrench that was set, within the resolution of a Mini45-class sensor, not with the
emulator's own arithmetic.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

import vfd_hal
from vfd_drivers.ati_netcan import protocol as p
from vfd_drivers.ati_netcan.emulator import AtiNetCanEmulator
from vfd_hal.device import DeviceContext, State
from vfd_hal.emulation import CanEmulator, open_can_bus
from vfd_hal.errors import DeviceFault, DeviceTimeout, ParamsError
from vfd_hal.testing import BackendContract, EmulatorFaults

_counter = itertools.count()
T_OK = 2.0  # answer timeout where success is expected: holds on a loaded 2-core machine
F_TOL, T_TOL = 0.1, 0.005  # N, N·m: resolution of a 580 N / 20 N·m sensor on 16-bit gauges


@pytest.fixture
def channel(request) -> str:
    return f"ati-{request.node.name}-{next(_counter)}"


class ScriptedSensor(CanEmulator):
    """Answers request frames (ID, data hex) with literal reply frames; nothing computed."""

    thread_name = "ati-scripted-sensor"

    def __init__(self, channel: str, script: dict[tuple[int, str], list[tuple[int, str]]]):
        super().__init__(channel)
        self.script = {(i, bytes.fromhex(d)): [(ri, bytes.fromhex(rd)) for ri, rd in r]
                       for (i, d), r in script.items()}

    def _handle(self, msg):
        if msg is None or self.silent:
            return
        for rid, rdata in self.script.get((msg.arbitration_id, bytes(msg.data[:msg.dlc])), []):
            self.send_frame(rid, rdata)


def handshake(base: int, *, matrix_rows: list[list[str]], counts: str | None, units: str | None,
              firmware: str = "03 08 00 01", serial: str = "46 54 33 31 34 31 35 00"):
    """The configure exchange for a sensor at `base` (replies as hex strings)."""
    i = base << 4
    script = {(i | 0x6, "00"): [(i | 0x6, "00")],
              (i | 0x5, ""): [(i | 0x5, serial)],
              (i | 0xF, ""): [(i | 0xF, firmware)]}
    for r, row in enumerate(matrix_rows):
        script[(i | 0x2, f"{r:02x}")] = [(i | 0x2, row[0]), (i | 0x3, row[1]), (i | 0x4, row[2])]
    if counts is not None:
        script[(i | 0x7, "")] = [(i | 0x7, counts)]
    if units is not None:
        script[(i | 0x8, "")] = [(i | 0x8, units)]
    return script


# diag(50000, 50000, 100000, 3000, 3000, 1500) as float32 rows
DIAG_ROWS = [
    ["47435000 00000000", "00000000 00000000", "00000000 00000000"],
    ["00000000 47435000", "00000000 00000000", "00000000 00000000"],
    ["00000000 00000000", "47C35000 00000000", "00000000 00000000"],
    ["00000000 00000000", "00000000 453B8000", "00000000 00000000"],
    ["00000000 00000000", "00000000 00000000", "453B8000 00000000"],
    ["00000000 00000000", "00000000 00000000", "00000000 44BB8000"],
]
# status 0; SG0 200, SG2 1000, SG4 -800 | SG1 -100, SG3 400, SG5 2000
DIAG_SG = [(0x000, "0000 00C8 03E8 FCE0"), (0x001, "FF9C 0190 07D0")]


# -- protocol: byte vectors --------------------------------------------------------------
def test_can_id_is_base_shifted_by_four_or_opcode():
    assert p.can_id(10, p.READ_SG_A) == 0x0A0
    assert p.can_id(10, p.READ_FIRMWARE_VERSION) == 0x0AF
    assert p.can_id(0x20, p.RESET) == 0x20C  # the manual's example (§7.2)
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


def test_decode_counts_units_serial_firmware_calibration_vectors():
    assert p.decode_counts(p.Frame(0x0A7, bytes.fromhex("000F4240 000003E8"))) == (1_000_000,
                                                                                  1_000)
    assert p.decode_units(p.Frame(0x7F8, bytes.fromhex("02 03"))) == (2, 3)  # real capture
    assert p.decode_serial(p.Frame(0x0A5, b"FT123456")) == "FT123456"
    assert p.decode_firmware(p.Frame(0x0AF, bytes.fromhex("03 08 002A"))) == (3, 8, 42)
    assert p.decode_active_calibration(p.Frame(0x0A6, bytes([0x03]))) == 3


def test_unit_codes_give_si_factors():
    # the manual's codes; factors from the definitions 1 lbf = 4.4482216152605 N, 1 in =
    # 25.4 mm, 1 ft = 304.8 mm, 1 kgf = 9.80665 N
    assert p.si_scale(1, 1).tolist() == pytest.approx([4.4482216152605] * 3
                                                      + [0.1129848290276167] * 3)
    assert p.si_scale(2, 4).tolist() == pytest.approx([1.0] * 3 + [0.001] * 3)
    assert p.si_scale(5, 5)[[0, 3]].tolist() == pytest.approx([9.80665, 0.0980665])
    assert p.si_scale(3, 2)[[0, 3]].tolist() == pytest.approx([4448.2216152605,
                                                               1.3558179483314004])
    assert p.si_scale(6, 6)[[0, 3]].tolist() == pytest.approx([0.00980665, 1000.0])
    with pytest.raises(p.ProtocolError, match="force unit code 7"):
        p.si_scale(7, 3)
    with pytest.raises(p.ProtocolError, match="torque unit code 0"):
        p.si_scale(2, 0)


@pytest.mark.parametrize("frame_a, frame_b, message", [
    (p.Frame(0x0A0, bytes(7)), p.Frame(0x0A1, bytes(6)), "must carry 8 bytes, got 7"),
    (p.Frame(0x0A0, bytes(8)), p.Frame(0x0A1, bytes(8)), "must carry 6 bytes, got 8"),
    (p.Frame(0x0A0, bytes(8)), p.Frame(0x0A5, bytes(6)), "expected a reply with opcode 0x1"),
])
def test_decode_sg_rejects_wrong_layout(frame_a, frame_b, message):
    with pytest.raises(p.ProtocolError, match=message):
        p.decode_sg(frame_a, frame_b)


def test_decode_status_names_bits_and_critical_ones():
    assert p.decode_status(0) == []
    assert p.decode_status(0x8021) == ["WATCHDOG_RESET", "SUPPLY_VOLTAGE_TOO_LOW", "ANY_ERROR"]
    assert p.decode_status(1 << 9) == ["BIT9"]
    # manual table 4.3: bits 1-7, 11, 12 are critical (and 15, "any error")
    assert p.critical_status(0x4000) == 0  # CAN bus error: the data stay valid
    assert p.critical_status(0x4101) == 0  # + watchdog reset, invalid configuration
    assert p.critical_status(0x0040) == 0x0040 and p.critical_status(0x1800) == 0x1800
    assert p.critical_status(0x8000) == 0x8000


# -- the driver against scripted sensors (hand-written frames) ---------------------------
def test_wrench_from_hand_written_frames_with_distinct_counts_and_units(channel):
    # counts 1,000,000 per N and 1,000 per N·mm; units N (2), N·mm (4). Hand arithmetic:
    # Fx = 50000·200/1e6 = 10 N, Fy = 50000·(−100)/1e6 = −5 N, Fz = 100000·1000/1e6 = 100 N,
    # Tx = 3000·400/1000 = 1200 N·mm = 1.2 N·m, Ty = 3000·(−800)/1000 = −2.4 N·m,
    # Tz = 1500·2000/1000 = 3 N·m.
    script = handshake(0x0A, matrix_rows=DIAG_ROWS, counts="000F4240 000003E8", units="02 04")
    script[(0x0A0, "")] = [(0x0A0 | op, data) for op, data in DIAG_SG]
    with ScriptedSensor(channel, script):
        with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x0A, timeout_s=T_OK) as ft:
            assert (ft.serial, ft.firmware) == ("FT31415", (3, 8, 1))
            assert (ft.counts_per_force, ft.counts_per_torque) == (1_000_000, 1_000)
            assert (ft.force_unit, ft.torque_unit) == ("N", "N-mm")
            w = ft.read()
    np.testing.assert_allclose(w.force, [10.0, -5.0, 100.0], rtol=1e-12)
    np.testing.assert_allclose(w.torque, [1.2, -2.4, 3.0], rtol=1e-12)


def test_calibration_in_pounds_is_converted_to_newtons(channel):
    # matrix 1e6·I (float32 49742400), counts 1e6, units lbf / lbf·in: SG 10 is 10 lbf
    # (44.482216152605 N) on the force axes and 10 lbf·in (1.129848290276167 N·m) on torque.
    rows = [["49742400 00000000", "00000000 00000000", "00000000 00000000"],
            ["00000000 49742400", "00000000 00000000", "00000000 00000000"],
            ["00000000 00000000", "49742400 00000000", "00000000 00000000"],
            ["00000000 00000000", "00000000 49742400", "00000000 00000000"],
            ["00000000 00000000", "00000000 00000000", "49742400 00000000"],
            ["00000000 00000000", "00000000 00000000", "00000000 49742400"]]
    script = handshake(0x21, matrix_rows=rows, counts="000F4240 000F4240", units="01 01")
    script[(0x210, "")] = [(0x210, "0000 000A 000A 000A"), (0x211, "000A 000A 000A")]
    with ScriptedSensor(channel, script):
        with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x21, timeout_s=T_OK) as ft:
            w = ft.read()
    np.testing.assert_allclose(w.force, [44.482216152605] * 3, rtol=1e-9)
    np.testing.assert_allclose(w.torque, [1.129848290276167] * 3, rtol=1e-9)


# Frames of a real NETCANOEM (base ID 0x7F): matrix rows, counts, units, two SG replies.
REAL_ROWS = [
    ["41 A7 5F A6 40 04 D4 56", "C2 F7 7D BA 44 E4 EE B0", "42 C3 5E FE C4 F6 64 66"],
    ["42 4C FF 3C C5 0C 98 7D", "C1 49 E9 31 44 84 19 B3", "C2 C0 63 DC 44 8D 4C F2"],
    ["45 44 34 4C C0 91 79 6F", "45 45 A4 DD 42 C0 63 CC", "45 47 71 2D C2 A8 53 B5"],
    ["3F 54 C4 EF C1 40 85 C2", "42 38 07 FD 40 E6 98 BD", "C2 3A 43 29 40 DF DA A3"],
    ["C2 4E 15 E1 BD F6 E1 FC", "41 DB 1D 60 C1 10 10 4C", "41 CA B4 D1 41 20 56 D4"],
    ["3F 40 25 6A C1 DA D5 F4", "3F F8 5F 58 C1 CC ED 0E", "3F 9F F9 FC C1 DD 29 AD"],
]


def test_frames_of_a_real_sensor(channel):
    script = handshake(0x7F, matrix_rows=REAL_ROWS, counts="00 0F 42 40 00 0F 42 40",
                       units="02 03")
    # status 0x4000 (CAN bus error, not critical) in every reply of the capture
    script[(0x7F0, "")] = [(0x7F0, "40 00 00 12 FE 3A E6 A8"), (0x7F1, "04 FA FA 93 01 43")]
    with ScriptedSensor(channel, script):
        with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x7F, timeout_s=T_OK) as ft:
            w = ft.read()
            assert ft.last_status == 0x4000 and ft.status_warnings == ["CAN_BUS_ERROR"]
            assert ft.state is State.ACTIVE
    # C·(18, 1274, −454, −1389, −6488, 323) / 1e6 with the capture's matrix
    np.testing.assert_allclose(w.force, [-3.75515644, -3.33791561, -22.2494552], rtol=1e-6)
    np.testing.assert_allclose(w.torque, [0.25816553, -0.162167172, -0.0171750105], rtol=1e-5)


def test_unknown_unit_code_refuses_to_configure(channel):
    script = handshake(0x0A, matrix_rows=DIAG_ROWS, counts="000F4240 000003E8", units="07 03")
    with ScriptedSensor(channel, script):
        ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x0A, timeout_s=T_OK)
        with pytest.raises(DeviceFault, match="force unit code 7 .*cannot convert to N"):
            ft.configure()
        ft.close()


def test_old_firmware_needs_configured_units(channel):
    # firmware 3.6 answers neither counts nor units (manual §10.1: 1,000,000 for both)
    script = handshake(0x0A, matrix_rows=DIAG_ROWS, counts=None, units=None,
                       firmware="03 06 00 10")
    script[(0x0A0, "")] = [(0x0A0 | op, data) for op, data in DIAG_SG]
    with ScriptedSensor(channel, script):
        ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x0A, timeout_s=T_OK)
        with pytest.raises(DeviceFault, match="firmware 3.6.16 cannot report its units"):
            ft.configure()
        ft.close()
        with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x0A, timeout_s=T_OK, force_unit="N",
                                 torque_unit="N-mm") as ft:
            w = ft.read()
    # Fx = 50000·200/1e6 = 10 N; Tz = 1500·2000/1e6 N·mm = 0.003 N·m
    np.testing.assert_allclose(w.force, [10.0, -5.0, 100.0], rtol=1e-12)
    np.testing.assert_allclose(w.torque, [0.0012, -0.0024, 0.003], rtol=1e-12)


# -- driver against its emulator ---------------------------------------------------------
def test_driver_reads_the_emulated_wrench(channel):
    wrench = np.array([12.5, -4.0, 30.0, 0.8, -0.3, 0.05])
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={"wrench": wrench}, timeout_s=T_OK) as ft:
        assert ft.state is State.ACTIVE
        assert ft.serial == "FT27182" and ft.firmware == (3, 8, 1)
        assert (ft.force_unit, ft.torque_unit) == ("N", "N-mm")
        first = ft.read()
        assert np.all(np.abs(first.force - wrench[:3]) <= F_TOL)
        assert np.all(np.abs(first.torque - wrench[3:]) <= T_TOL)
        assert first.header.frame_id == "ft_sensor"
        ft.emulator.set_wrench([-100.0, 50.0, 0.0, -2.0, 1.5, 0.0])
        w = ft.read()
        assert np.all(np.abs(w.force - [-100.0, 50.0, 0.0]) <= F_TOL)
        assert np.all(np.abs(w.torque - [-2.0, 1.5, 0.0]) <= T_TOL)
        assert w.header.seq == first.header.seq + 1


@pytest.mark.parametrize("units", [(1, 1), (5, 5), (4, 6)])
def test_emulator_in_other_units_still_reads_si(channel, units):
    wrench = np.array([40.0, -25.0, 300.0, 5.0, -3.0, 1.0])
    with AtiNetCanEmulator(channel, force_unit=units[0], torque_unit=units[1]) as emu:
        emu.set_wrench(wrench)
        with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 timeout_s=T_OK) as ft:
            w = ft.read()
    assert np.all(np.abs(w.force - wrench[:3]) <= F_TOL)
    assert np.all(np.abs(w.torque - wrench[3:]) <= T_TOL)


def test_tare_removes_gauge_offset(channel):
    target = np.array([10.0, 0.0, -20.0, 0.0, 0.5, 0.0])
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={}, timeout_s=T_OK) as ft:
        emu = ft.emulator
        emu.gauge_offset = np.array([800.0, -650.0, 1200.0, 300.0, -900.0, 50.0])
        emu.set_wrench(target)
        before = ft.read()
        assert np.abs(before.force - target[:3]).max() > 10.0  # offset of ~1000 counts shows
        emu.set_wrench(np.zeros(6))
        bias = ft.tare(n_samples=20)
        assert np.all(np.abs(bias - emu.gauge_offset) <= 0.5)
        emu.set_wrench(target)
        after = ft.read()
        assert np.all(np.abs(after.force - target[:3]) <= F_TOL)
        assert np.all(np.abs(after.torque - target[3:]) <= T_TOL)
        ft.clear_bias()
        assert np.allclose(ft.bias, 0.0)


def test_external_emulator_with_wrench_source_and_base_id(channel):
    samples = iter(np.linspace(0.0, 50.0, 200))
    with AtiNetCanEmulator(channel, base_id=0x0A, serial="SN-EXT01",
                           wrench_source=lambda: [0.0, 0.0, next(samples), 0.0, 0.0, 0.0]) as emu:
        ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 base_id=0x0A, timeout_s=T_OK)
        with ft:
            assert ft.serial == "SN-EXT01"
            fz = [ft.read().force[2] for _ in range(3)]
        assert np.all(np.diff(fz) > 0)  # each read asks the source for a new sample
        assert emu.requests_served == 11 + 3  # handshake (manual §10.1 steps) + 3 reads
    assert not emu.running


def test_calibration_index_refused(channel):
    with AtiNetCanEmulator(channel, n_calibrations=1):
        ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 calibration=3, timeout_s=T_OK)
        with pytest.raises(DeviceFault, match="refused calibration 3"):
            ft.configure()
        ft.close()


def test_shared_wrench_source(channel):
    ctx = DeviceContext(shared={"ft.wrench_source": lambda: [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]})
    with vfd_hal.open_device("ft", "ati-netcan", context=ctx, interface="virtual",
                             channel=channel, emulator={"source": "shared"},
                             timeout_s=T_OK) as ft:
        np.testing.assert_allclose(ft.read().force, [1.0, 2.0, 3.0], atol=F_TOL)
    ft2 = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel + "b",
                              emulator={"source": "shared"}, timeout_s=T_OK)
    with pytest.raises(DeviceFault, match="context.shared\\['ft.wrench_source'\\]"):
        ft2.configure()
    ft2.close()


# -- faults ------------------------------------------------------------------------------
def test_a_reply_queued_before_the_deadline_survives_a_stall_of_the_drivers_thread(channel):
    """Both reply frames are queued, but the driver's thread stalls after taking the first
    one until past `timeout_s` (a starved process): the second still counts."""
    wrench = [3.0, 0.0, -20.0, 0.0, 0.25, 0.0]
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={"wrench": wrench}, timeout_s=0.5) as ft:
        ft.read()
        real = ft._bus.recv
        stalls = []

        def stalled(timeout=None):
            msg = real(timeout=timeout)
            if msg is not None and msg.arbitration_id & 0xF == p.READ_SG_A:
                time.sleep(2.0)  # 4 x timeout_s; the emulator queued part B meanwhile
                stalls.append(msg)
            return msg

        ft._bus.recv = stalled
        w = ft.read()
        assert len(stalls) == 1
        assert np.all(np.abs(w.force - wrench[:3]) <= F_TOL)
        assert np.all(np.abs(w.torque - wrench[3:]) <= T_TOL)
        ft._bus.recv = real
        ft.emulator.silence()  # and a reply that never came is still a timeout
        with pytest.raises(DeviceTimeout, match=r"no answer to read SG data within 500 ms "
                           r"\(0/2 frames\)"):
            ft.read()


def test_flood_on_the_sensor_ids_neither_breaks_reads_nor_recover(channel):
    # 5000 frames shaped like SG part B (opcode 1) that no request asked for: the emulator
    # ignores them, the driver must skip them, and recover() must empty its queue.
    attacker = open_can_bus("virtual", channel)
    try:
        with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                                 emulator={"wrench": (5.0, 0, 0, 0, 0, 0)},
                                 timeout_s=T_OK) as ft:
            junk = can.Message(arbitration_id=0x001, data=bytes(6), is_extended_id=False)
            for _ in range(5000):
                attacker.send(junk)
            assert abs(ft.read().force[0] - 5.0) <= F_TOL
            ft.fault("test: as after a timeout")
            for _ in range(5000):
                attacker.send(junk)
            ft.recover()
            assert ft.state is State.INACTIVE
            assert ft._bus.recv(timeout=0.0) is None
            assert abs(ft.read().force[0] - 5.0) <= F_TOL
    finally:
        attacker.shutdown()


def test_critical_status_bits_become_fault_with_names(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={}, timeout_s=T_OK) as ft:
        ft.emulator.set_status((1 << 5) | (1 << 11) | (1 << 15))
        with pytest.raises(DeviceFault) as info:
            ft.read()
        msg = str(info.value)
        assert "0x8820" in msg and info.value.code == 0x8820
        for name in ("SUPPLY_VOLTAGE_TOO_LOW", "TEMP_TOO_HIGH", "ANY_ERROR"):
            assert name in msg
        assert ft.state is State.FAULT and "TEMP_TOO_HIGH" in ft.fault_reason


def test_non_critical_status_is_a_warning(channel, caplog):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={"wrench": (0, 0, 7.0, 0, 0, 0)},
                             timeout_s=T_OK) as ft:
        ft.emulator.set_status(1 << 14)
        assert abs(ft.read().force[2] - 7.0) <= F_TOL
        assert ft.status_warnings == ["CAN_BUS_ERROR"] and ft.state is State.ACTIVE
        assert "0x4000" in caplog.text


def test_bus_error_frame_faults(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={}, timeout_s=T_OK) as ft:
        ft.emulator.bus_error_next(1)
        with pytest.raises(DeviceFault, match="CAN error frame"):
            ft.read()
        assert ft.state is State.FAULT


def test_tare_fault_enters_fault_state(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={}, timeout_s=T_OK) as ft:
        ft.emulator.silence()
        with pytest.raises(DeviceTimeout):
            ft.tare(n_samples=5)
        assert ft.state is State.FAULT


def test_no_sensor_on_bus_fails_configure(channel):
    ft = vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             timeout_s=0.2)
    with pytest.raises(DeviceTimeout, match="set active calibration"):
        ft.configure()
    assert ft.state is State.UNCONFIGURED  # a failed configure is undone (retry allowed)
    ft.close()
    assert ft.state is State.FINALIZED


class TestAtiNetCanContract(EmulatorFaults, BackendContract):
    """Silence, malformed frames, bad params, failing hooks, leftovers (vfd_hal.testing)."""

    KIND, BACKEND = "ft", "ati-netcan"
    PARAMS = {"interface": "virtual", "channel": "ati-contract", "emulator": {},
              "timeout_s": 1.0}
    BAD_PARAMS = [({"interface": "udp_multicast"}, "not loopback-only"),
                  ({"interface": "pcan", "emulator": {}}, "emulator needs interface"),
                  ({"base_id": 0x80}, "base_id"), ({"calibration": 16}, "calibration"),
                  ({"timeout_s": 0.0}, "timeout_s"), ({"force_unit": "stone"}, "force_unit")]


# -- the emulator in a process of its own (socketcand) -----------------------------------
def process_alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie waiting for its parent to reap it does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def wait_gone(pid: int, what: str) -> None:
    end = time.monotonic() + 30.0  # a loaded machine: the child must notice EOF and exit
    while process_alive(pid):
        assert time.monotonic() < end, f"{what}: emulator process {pid} still runs"
        time.sleep(0.05)


def test_process_emulator_serves_a_constant_wrench_over_socketcand(channel):
    # the default calibration is in N and N·mm: a driver that forgot the unit codes would
    # read the torques 1000x too large; values well inside the 580 N / 20 N·m ranges
    with vfd_hal.open_device("ft", "ati-netcan", interface="socketcand", channel="hil-ft",
                             emulator={"process": True,
                                       "wrench": [12.5, -4.0, 30.0, 0.8, -0.3, 0.05]},
                             timeout_s=T_OK) as ft:
        proc = ft.emulator
        assert proc.running and proc.pid != os.getpid()
        assert ft.identity()["bus"] == f"socketcand:hil-ft@127.0.0.1:{proc.port}"
        assert ft.serial == "FT27182" and ft.firmware == (3, 8, 1)
        for _ in range(3):
            w = ft.read()
            assert np.all(np.abs(w.force - [12.5, -4.0, 30.0]) <= F_TOL)
            assert np.all(np.abs(w.torque - [0.8, -0.3, 0.05]) <= T_TOL)
        bias = ft.tare(5)  # gauges (counts) of that wrench: tared, it reads zero
        assert np.any(np.abs(bias) > 100)
        w = ft.read()
        assert np.all(np.abs(w.force) <= F_TOL) and np.all(np.abs(w.torque) <= T_TOL)
    assert ft.emulator is None
    wait_gone(proc.pid, "closed driver")


def test_process_emulator_serves_the_shared_wrench_as_it_changes(channel):
    current = [[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]]
    ctx = DeviceContext(shared={"ft.wrench_source": lambda: current[0]})
    with vfd_hal.open_device("ft", "ati-netcan", context=ctx, interface="socketcand",
                             channel=channel[-16:], emulator={"process": True, "source":
                                                              "shared"},
                             timeout_s=T_OK) as ft:
        np.testing.assert_allclose(ft.read().force, [1.0, 2.0, 3.0], atol=F_TOL)
        current[0] = [-40.0, 0.0, 55.5, 1.25, 0.0, -0.75]
        w = ft.read()  # the value of the moment of the request, not an older one
        np.testing.assert_allclose(w.force, [-40.0, 0.0, 55.5], atol=F_TOL)
        np.testing.assert_allclose(w.torque, [1.25, 0.0, -0.75], atol=T_TOL)
    ft2 = vfd_hal.open_device("ft", "ati-netcan", interface="socketcand", channel="x",
                              emulator={"process": True, "source": "shared"}, timeout_s=T_OK)
    with pytest.raises(DeviceFault, match="context.shared\\['ft.wrench_source'\\]"):
        ft2.configure()
    ft2.close()


def test_a_dead_emulator_process_faults_the_read_within_its_timeout(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="socketcand", channel="dead",
                             emulator={"process": True, "wrench": [0, 0, 5.0, 0, 0, 0]},
                             timeout_s=0.5) as ft:
        ft.read()
        proc = ft.emulator
        os.kill(proc.pid, signal.SIGKILL)
        wait_gone(proc.pid, "killed")
        with pytest.raises(DeviceFault, match=r"emulator process \(pid \d+\) exited with code "
                           r"-9"):
            ft.read()
        assert ft.state is State.FAULT


_DRIVER_SCRIPT = """
import sys, time, vfd_hal
ft = vfd_hal.open_device("ft", "ati-netcan", interface="socketcand", channel="orphan",
                         emulator={"process": True}, timeout_s=2.0)
ft.configure(); ft.activate(); ft.read()
print(ft.emulator.pid, flush=True)
time.sleep(600)
"""


def test_the_emulator_process_dies_with_the_drivers_process():
    """kill -9 of the driver's process closes the emulator's stdin: it exits by itself."""
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER_SCRIPT], stdout=subprocess.PIPE,
                              text=True)
    try:
        child = int(driver.stdout.readline())
        assert process_alive(child)
    finally:
        driver.kill()
        driver.wait()
    wait_gone(child, "driver's process killed")


@pytest.mark.parametrize("params, match", [
    ({"interface": "virtual", "emulator": {"process": True}},
     "emulator.process: true needs interface socketcand"),
    ({"interface": "socketcand", "emulator": {}},
     "emulator needs interface virtual or socketcan .* or `emulator: {process: true}` with "
     "interface socketcand"),
    ({"interface": "socketcand", "port": 29536, "emulator": {"process": True}},
     "port: leave it out with `emulator: {process: true}`"),
    ({"interface": "socketcand"}, "interface socketcand needs `port`"),
    ({"interface": "socketcand", "host": "10.0.0.2", "port": 29536},
     "host: the socketcand server's address '10.0.0.2' is not loopback"),
    ({"interface": "virtual", "port": 29536}, "host and port are for interface socketcand"),
    ({"interface": "socketcand", "channel": "a-bus-name-of-17c", "emulator": {"process": True}},
     "channel 'a-bus-name-of-17c': a socketcand bus name has at most 16 characters"),
])
def test_socketcand_params_refuse_nonsense(params, match):
    with pytest.raises(ParamsError, match=match):
        vfd_hal.open_device("ft", "ati-netcan", **params)


# -- socketcan ---------------------------------------------------------------------------
VCAN = Path("/sys/class/net/vcan0")


@pytest.mark.skipif(not VCAN.exists(), reason="no vcan0 interface here (create one with "
                    "`ip link add dev vcan0 type vcan && ip link set up vcan0`)")
def test_socketcan_vcan_round_trip():
    wrench = np.array([3.0, -2.0, 25.0, 0.1, 0.0, -0.2])
    with vfd_hal.open_device("ft", "ati-netcan", interface="socketcan", channel="vcan0",
                             base_id=0x21, emulator={"wrench": wrench},
                             timeout_s=T_OK) as ft:
        w = ft.read()
        assert np.all(np.abs(w.force - wrench[:3]) <= F_TOL)
        assert np.all(np.abs(w.torque - wrench[3:]) <= T_TOL)


# -- prefetch ------------------------------------------------------------------------------
def _prefetching(channel: str, current: list, prefetch_s: float):
    """A prefetching driver against the in-process emulator serving `current[0]`."""
    ctx = DeviceContext(shared={"ft.wrench_source": lambda: current[0]})
    return vfd_hal.open_device("ft", "ati-netcan", context=ctx, interface="virtual",
                               channel=channel, emulator={"source": "shared"},
                               timeout_s=T_OK, prefetch_s=prefetch_s)


def test_prefetch_serves_the_answer_to_the_request_sent_after_the_last_read(channel):
    current = [[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]]
    with _prefetching(channel, current, 0.5) as ft:
        served = ft.emulator.requests_served
        first = ft.read()                      # nothing outstanding: asked and answered now
        np.testing.assert_allclose(first.force, [1.0, 2.0, 3.0], atol=F_TOL)
        t_after_first = ft.context.now()
        time.sleep(0.05)                       # the next request, sent then, is answered
        current[0] = [-40.0, 0.0, 55.5, 1.25, 0.0, -0.75]
        w = ft.read()                          # that answer: the wrench of its request
        np.testing.assert_allclose(w.force, [1.0, 2.0, 3.0], atol=F_TOL)
        assert first.header.stamp <= w.header.stamp <= t_after_first   # the request's time
        w = ft.read()
        np.testing.assert_allclose(w.force, [-40.0, 0.0, 55.5], atol=F_TOL)
        np.testing.assert_allclose(w.torque, [1.25, 0.0, -0.75], atol=T_TOL)
        time.sleep(0.05)
        assert ft.emulator.requests_served == served + 3 + 1   # one more, sent after the 3rd


def test_prefetch_asks_afresh_when_the_outstanding_request_is_too_old(channel):
    current = [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
    with _prefetching(channel, current, 0.01) as ft:
        ft.read()
        time.sleep(0.1)                        # 10 × prefetch_s: that answer is stale
        current[0] = [7.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        before = ft.context.now()
        w = ft.read()
        assert abs(w.force[0] - 7.0) <= F_TOL and w.header.stamp >= before


def test_prefetch_times_out_when_the_sensor_stops_answering(channel):
    with vfd_hal.open_device("ft", "ati-netcan", interface="virtual", channel=channel,
                             emulator={"wrench": [0, 0, 9.0, 0, 0, 0]}, timeout_s=0.2,
                             prefetch_s=1.0) as ft:
        ft.read()
        time.sleep(0.05)                       # the outstanding request is answered
        ft.emulator.silence()
        assert abs(ft.read().force[2] - 9.0) <= F_TOL   # that answer
        with pytest.raises(DeviceTimeout, match=r"no answer to read SG data within 200 ms"):
            ft.read()                          # the request sent after it: none
