"""Robotous RFT plugin: byte vectors, entry-point discovery, driver against its emulator.

Byte vectors follow Robotous' packet library RFT_IF_PACKET_Rev1.2 (command codes 0x0A/0x0B/
0x0C, 8-byte command field, 16-byte response = command byte + six big-endian int16 + overload
byte, force divider 50, torque divider 2000) and the frame split of CANOpenRobotController's
RobotousRFT.h ("RespH: [0x0B, Fx_u, Fx_l, Fy_u, Fy_l, Fz_u, Fz_l, Tx_u], RespL: [Tx_l, Ty_u,
Ty_l, Tz_u, Tz_l, OL_status, 0x00, 0x00]"). The sources carry no literal dumps, so the hex
below is written out by hand from that layout.
"""

from __future__ import annotations

import importlib.metadata
import itertools
import time
from pathlib import Path

import numpy as np
import pytest
from vfd_robotous_rft import protocol as p
from vfd_robotous_rft.emulator import RftEmulator

import vfd_hal
from vfd_hal import registry
from vfd_hal.device import State
from vfd_hal.errors import DeviceFault, DeviceTimeout
from vfd_hal.testing import BackendContract, EmulatorFaults

_counter = itertools.count()
T_OK = 2.0  # answer timeout where success is expected: holds on a loaded 2-core machine
F_RES, T_RES = 0.5 / p.FORCE_DIVIDER, 0.5 / p.TORQUE_DIVIDER  # rounding bound per axis

# Fx 1 N, Fy -2 N, Fz 10 N, Tx 0.5 N·m, Ty -0.1 N·m, Tz 0, no overload, answer to 0x0B.
FRAME_1 = bytes.fromhex("0B 0032 FF9C 01F4 03")
FRAME_2 = bytes.fromhex("E8 FF38 0000 00 0000")


@pytest.fixture
def channel(request) -> str:
    return f"rft-{request.node.name}-{next(_counter)}"


def wait_until(predicate, limit_s: float = 2.0) -> bool:
    """Poll a condition set by the emulator thread (a wait, not a timing assertion)."""
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def read_for(device, limit_s: float) -> None:
    """Read repeatedly for at most `limit_s` (a fault ends it early)."""
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        device.read()


# -- protocol ----------------------------------------------------------------------------
def test_command_fields():
    assert p.command(p.CMD_FT_ONCE) == bytes.fromhex("0A 00 00 00 00 00 00 00")
    assert p.command(p.CMD_FT_CONT) == bytes.fromhex("0B 00 00 00 00 00 00 00")
    assert p.command(p.CMD_FT_CONT_STOP) == bytes.fromhex("0C 00 00 00 00 00 00 00")


def test_decode_ft_vector():
    sample = p.decode_ft(p.join_response(FRAME_1, FRAME_2))
    assert sample.command == p.CMD_FT_CONT and sample.overload == 0
    np.testing.assert_array_equal(sample.force, [1.0, -2.0, 10.0])
    np.testing.assert_array_equal(sample.torque, [0.5, -0.1, 0.0])
    field = p.encode_ft(p.CMD_FT_CONT, [1.0, -2.0, 10.0], [0.5, -0.1, 0.0])
    assert p.split_response(field) == (FRAME_1, FRAME_2)


def test_decode_with_other_dividers_and_text_vector():
    # the same frames with a model whose dividers are 100 counts/N and 1000 counts/N·m
    sample = p.decode_ft(p.join_response(FRAME_1, FRAME_2), 100.0, 1000.0)
    np.testing.assert_array_equal(sample.force, [0.5, -1.0, 5.0])
    np.testing.assert_array_equal(sample.torque, [1.0, -0.2, 0.0])
    # product name response: code 0x01, then 15 ASCII bytes "RFT60-HA01" zero-padded
    field = bytes.fromhex("01 52 46 54 36 30 2D 48" "41 30 31 00 00 00 00 00")
    assert p.decode_text(field, p.CMD_GET_PRODUCT_NAME) == "RFT60-HA01"
    assert p.encode_text(p.CMD_GET_PRODUCT_NAME, "RFT60-HA01") == field


def test_overload_bits_and_saturation():
    field = p.encode_ft(p.CMD_FT_ONCE, [0, 0, 0], [0, 0, 0], overload=0x28)
    assert p.decode_ft(field).overloaded_axes() == ["Fx", "Fz"]
    big = p.decode_ft(p.encode_ft(p.CMD_FT_ONCE, [1e4, -1e4, 0], [0, 0, 0]))
    np.testing.assert_array_equal(big.force[:2], [32767 / 50, -32768 / 50])


@pytest.mark.parametrize("first, second, message", [
    (FRAME_1[:7], FRAME_2, "frame 1 must carry 8 bytes, got 7"),
    (FRAME_1, FRAME_2 + b"\x00", "frame 2 must carry 8 bytes, got 9"),
])
def test_join_rejects_wrong_lengths(first, second, message):
    with pytest.raises(p.ProtocolError, match=message):
        p.join_response(first, second)


def test_decode_rejects_other_command():
    with pytest.raises(p.ProtocolError, match="got command 0x02"):
        p.decode_ft(p.encode_text(p.CMD_GET_SERIAL_NUMBER, "X"))
    assert p.decode_text(p.encode_text(0x02, "RFT-123"), 0x02) == "RFT-123"


# -- discovery through the entry point ---------------------------------------------------
def test_found_through_entry_point_only():
    eps = importlib.metadata.entry_points(group=registry.ENTRY_POINT_GROUP)
    assert [e.value for e in eps if e.name == "ft.robotous-rft"] == [
        "vfd_robotous_rft.driver:RobotousRft"]
    spec = registry.spec("ft", "robotous-rft")
    assert spec.origin.startswith("plugin")
    cls = registry.load("ft", "robotous-rft")
    assert cls.__name__ == "RobotousRft" and issubclass(cls, vfd_hal.ForceTorqueSensor)


# -- driver against its emulator ---------------------------------------------------------
def test_open_device_reads_emulated_wrench(channel):
    wrench = (4.2, -1.3, 25.0, 0.25, -0.05, 0.011)
    with vfd_hal.open_device("ft", "robotous-rft", interface="virtual", channel=channel,
                             emulator={"wrench": wrench}, timeout_s=T_OK) as ft:
        assert ft.state is State.ACTIVE
        assert wait_until(lambda: ft.emulator.streaming)
        w = ft.read()
        assert np.all(np.abs(w.force - wrench[:3]) <= F_RES)
        assert np.all(np.abs(w.torque - wrench[3:]) <= T_RES)
        ft.emulator.set_wrench([-10.0, 0.0, 5.0, 0.0, 0.1, 0.0])
        assert wait_until(lambda: abs(ft.read().force[0] + 10.0) <= F_RES)
        emulator = ft.emulator
        ft.deactivate()
        assert wait_until(lambda: not emulator.streaming)
        once = ft.read()  # INACTIVE: one-shot request 0x0A
        assert abs(once.force[2] - 5.0) <= F_RES
    assert not emulator.running


def test_custom_ids_and_identity_with_external_emulator(channel):
    values = iter(np.arange(1.0, 100.0))
    with RftEmulator(channel, command_id=0x70, response_ids=(0x71, 0x72),
                     wrench_source=lambda: [0.0, 0.0, next(values), 0.0, 0.0, 0.0],
                     product="RFT60-HA01", serial="SN00427", firmware="REV2.0"):
        ft = vfd_hal.open_device("ft", "robotous-rft", interface="virtual", channel=channel,
                                 command_id=0x70, response_ids=(0x71, 0x72), timeout_s=T_OK)
        ft.configure()
        identity = (ft.product_name, ft.serial, ft.firmware)
        fz = [ft.read().force[2] for _ in range(3)]
        ft.close()
    assert identity == ("RFT60-HA01", "SN00427", "REV2.0")
    assert fz == [1.0, 2.0, 3.0]


def test_a_reader_slower_than_the_stream_gets_the_current_sample(channel):
    # 200 Hz stream (the sensor's default) read at about 50 Hz for 1 s. Sample k carries
    # Fz = k N. Every response the emulator had finished sending before a read began is in
    # the driver's queue, so the read must return one at least that new: no timing bound.
    count = itertools.count(1)
    with RftEmulator(channel, rate_hz=200.0,
                     wrench_source=lambda: [0.0, 0.0, float(next(count)), 0.0, 0.0, 0.0]) as emu:
        with vfd_hal.open_device("ft", "robotous-rft", interface="virtual", channel=channel,
                                 timeout_s=T_OK) as ft:
            lags = []
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                sent_before = emu.samples_sent
                k = round(ft.read().force[2])
                lags.append(sent_before - k)
                time.sleep(0.02)
    assert len(lags) >= 10
    assert max(lags) <= 0, f"reads lagged the stream by up to {max(lags)} samples"


def test_samples_are_stamped_at_arrival(channel):
    with vfd_hal.open_device("ft", "robotous-rft", interface="virtual", channel=channel,
                             emulator={}, timeout_s=T_OK) as ft:
        emu = ft.emulator
        assert wait_until(lambda: emu.samples_sent > 3)
        emu.silence()
        last = -1
        while emu.samples_sent != last:  # until the stream has really stopped
            last = emu.samples_sent
            time.sleep(0.05)
        quiet_since = time.monotonic()
        time.sleep(0.2)
        w = ft.read()  # newest sample is < timeout_s old: served, with its arrival time
        assert w.header.stamp <= quiet_since
        assert time.monotonic() - w.header.stamp >= 0.2


def test_overload_faults_with_axes(channel):
    with vfd_hal.open_device("ft", "robotous-rft", interface="virtual", channel=channel,
                             emulator={}, timeout_s=T_OK) as ft:
        ft.emulator.set_overload(0x24)
        with pytest.raises(DeviceFault, match=r"overload on Fx, Tx \(status 0x24\)"):
            read_for(ft, 2.0)
        assert ft.state is State.FAULT


def test_no_sensor_times_out(channel):
    ft = vfd_hal.open_device("ft", "robotous-rft", interface="virtual", channel=channel,
                             timeout_s=0.2)
    with pytest.raises(DeviceTimeout, match="no response to command 0x01"):
        ft.configure()
    ft.close()


class TestRobotousRftContract(EmulatorFaults, BackendContract):
    """Silence, malformed frames, bad params, failing hooks, leftovers (vfd_hal.testing),
    found through the entry point only."""

    KIND, BACKEND, PLUGIN = "ft", "robotous-rft", True
    PARAMS = {"interface": "virtual", "channel": "rft-contract", "emulator": {},
              "timeout_s": 1.0}
    BAD_PARAMS = [({"interface": "udp_multicast"}, "not loopback-only"),
                  ({"response_ids": (1, 1)}, "two different"),
                  ({"command_id": 0x01}, "must differ"),
                  ({"interface": "kvaser", "emulator": {}}, "emulator needs interface"),
                  ({"emulator": {"rate_hz": 0}}, "emulator.rate_hz"),
                  ({"emulate": True}, "`emulate` moved to `emulator`"),
                  ({"emulator_wrench": (1, 2, 3, 0, 0, 0)},
                   "`emulator_wrench` moved to `emulator: {wrench: …}`"),
                  ({"emulator_rate_hz": 100},
                   "`emulator_rate_hz` moved to `emulator: {rate_hz: …}`")]


@pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(),
                    reason="no vcan0 interface here (ip link add dev vcan0 type vcan)")
def test_socketcan_vcan():
    with vfd_hal.open_device("ft", "robotous-rft", interface="socketcan", channel="vcan0",
                             command_id=0x50, response_ids=(0x51, 0x52),
                             emulator={"wrench": (1, 2, 3, 0, 0, 0)}, timeout_s=T_OK) as ft:
        assert np.all(np.abs(ft.read().force - [1, 2, 3]) <= F_RES)
