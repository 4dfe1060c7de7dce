"""`vfd probe`: every backend answers with its figures, nothing moves, silence is a timeout."""

from __future__ import annotations

import importlib.util
import json
import uuid

import cv2
import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS, SCENARIO
from vfd_hal.cli.main import main
from vfd_hal.config import load_config
from vfd_hal.device import Arm, Camera
from vfd_hal.probe import probe_config, probe_device


@pytest.fixture
def no_arm_writes(monkeypatch):
    """Records every write to any arm (there must be none)."""
    calls = []
    orig = Arm.write

    def spy(self, command):
        calls.append(command)
        return orig(self, command)

    monkeypatch.setattr(Arm, "write", spy)
    return calls


def _config(tmp_path, **devices) -> str:
    """A mock cell config with some devices replaced."""
    data = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    data["scenario"] = str(SCENARIO)
    for name, dev in devices.items():
        data["devices"][name] = dev
    path = tmp_path / f"cell-{uuid.uuid4().hex[:6]}.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_mock_cell_every_device_ok_with_its_figures_and_the_arm_never_commanded(
        tmp_path, no_arm_writes):
    loaded = load_config(CONFIGS / "mock.yaml")
    res = {r.device: r for r in probe_config(loaded, duration_s=0.5, frame_dir=tmp_path)}
    assert [r.verdict for r in res.values()] == ["ok"] * 4, [r.reason for r in res.values()]
    assert no_arm_writes == []
    arm = res["arm"]
    assert arm.samples >= 5 and arm.rate_hz > 0 and arm.jitter_ms is not None
    assert arm.identity["units"]["position"] == "rad"
    assert arm.last_sample["moved_rad"] == 0.0
    assert len(arm.last_sample["position_rad"]) == 7
    assert res["ft"].identity["units"] == {"force": "N", "torque": "N·m"}
    assert len(res["ft"].last_sample["force_n"]) == 3
    cam = res["camera"]
    frame = cv2.imread(cam.frame_path, cv2.IMREAD_UNCHANGED)
    assert frame.shape == (240, 320) and frame.dtype == np.uint8
    assert cam.last_sample["grey_mean"] == pytest.approx(float(frame.mean()), abs=0.01)
    assert res["laser"].last_sample == {"type": "LaserState", "on": False}  # never switched on


@pytest.mark.skipif(importlib.util.find_spec("pybullet") is None, reason="needs pybullet")
def test_pybullet_cell_answers(tmp_path, no_arm_writes):
    loaded = load_config(CONFIGS / "sim.yaml")
    res = probe_config(loaded, ("arm", "camera"), duration_s=0.5, frame_dir=tmp_path)
    assert [r.verdict for r in res] == ["ok", "ok"], [r.reason for r in res]
    assert no_arm_writes == []
    assert res[0].last_sample["moved_rad"] < 1e-3
    assert cv2.imread(res[1].frame_path).shape[:2] == (240, 320)


def test_real_drivers_against_their_emulators(tmp_path, no_arm_writes):
    """configs/hil.yaml's drivers (PA-10 over UDP, ATI Net CAN over socketcand, LASIRIS on
    an emulated line): identity from the devices' own answers, rates, and no motion."""
    loaded = load_config(CONFIGS / "hil.yaml")
    # the emulator in this process, so that the test can look at it; timeouts that a busy
    # 2-core machine cannot trip (stalls of 0.5 s were seen under load)
    arm = loaded.device_params["arm"]
    loaded.device_params["arm"] = arm.model_copy(update={
        "emulator": arm.emulator.model_copy(update={"process": False, "watchdog_s": 2.0}),
        "timeout_s": 2.0, "command_timeout_s": 2.0})
    loaded.device_params["ft"] = loaded.device_params["ft"].model_copy(
        update={"timeout_s": 2.0})
    seen = {}

    def keep(dev):
        seen["q0"] = dev.emulator.model.q.copy()
        seen["emulator"] = dev.emulator

    res = {r.device: r for r in probe_config(loaded, ("arm", "ft", "laser"), duration_s=0.6,
                                             after_configure={"arm": keep})}
    for r in res.values():
        assert r.verdict == "ok", r.reason
    assert no_arm_writes == []
    np.testing.assert_array_equal(seen["emulator"].model.q, seen["q0"])  # not one count moved
    arm = res["arm"]
    assert arm.identity["status"]["alarms"] == []
    assert len(arm.identity["status"]["axes"]) == 7
    assert arm.device_rate_hz > 0 and arm.identity["cycles"] > 0  # the controller's counter
    ft = res["ft"].identity
    # what the emulated sensor answered at configure (drivers/ati_netcan/emulator.py defaults)
    assert (ft["serial"], ft["firmware"], ft["calibration"]) == ("FT27182", "3.8.1", 0)
    assert ft["counts_per_force"] == 1_000_000 and ft["counts_per_torque"] == 1_000
    assert ft["units"]["calibration"] == {"force": "N", "torque": "N-mm"}  # ATI code names
    assert ft["status"] == {"word": "0x0000", "bits": [], "critical": False}
    assert res["laser"].identity["status"] == {"commanded_on": False, "line_level": 0}


@pytest.mark.skipif(importlib.util.find_spec("harvesters") is None, reason="needs harvesters")
def test_photonfocus_against_tlsimu(tmp_path):
    """TLSimu as the GenTL producer (its GenICam node map); the camera's intrinsics from a
    `vfd calibrate camera` file."""
    from vfd_hal.calibration import Calibration, CameraCalibration, save_calibration

    save_calibration(Calibration(camera=CameraCalibration(
        width=320, height=240, fx=401.5, fy=402.5, cx=158.0, cy=121.0)), tmp_path / "cam.yaml")
    cfg = _config(tmp_path, camera={"backend": "photonfocus", "rate_hz": 20, "timeout_ms": 2000,
                                    "params": {"emulator": {}, "width": 320, "height": 240,
                                               "calibration": str(tmp_path / "cam.yaml")}})
    (r,) = probe_config(load_config(cfg), ("camera",), duration_s=1.0, frame_dir=tmp_path)
    assert r.verdict == "ok", r.reason
    assert "TLSimu" in r.identity["model"] or r.identity["vendor"]
    assert r.identity["Width"] == 320 and r.identity["Height"] == 240
    assert r.last_sample["intrinsics_px"] == {"fx": 401.5, "fy": 402.5, "cx": 158.0,
                                              "cy": 121.0}
    assert r.device_rate_hz is not None and r.device_rate_hz > 0  # from the frame ids
    assert cv2.imread(r.frame_path, cv2.IMREAD_UNCHANGED).shape == (240, 320)


def test_wrong_can_channel_is_a_timeout_and_a_non_zero_exit(tmp_path, capsys):
    cfg = _config(tmp_path, ft={"backend": "ati-netcan", "rate_hz": 100, "params": {
        "interface": "virtual", "channel": f"nobody-{uuid.uuid4().hex[:8]}", "timeout_s": 0.05}})
    rc = main(["probe", cfg, "ft", "--duration", "0.3", "--out", str(tmp_path)])
    out, err = capsys.readouterr()
    assert rc == 1
    verdict = out.strip().splitlines()[-1]
    assert verdict.split()[:3] == ["ft", "ati-netcan", "TIMEOUT"]
    assert "no answer to set active calibration within 50 ms" in verdict
    assert "ft timeout" in err


def test_emulator_told_to_go_silent_mid_probe_is_a_timeout(tmp_path):
    cfg = _config(tmp_path, ft={"backend": "ati-netcan", "rate_hz": 100, "params": {
        "interface": "virtual", "channel": f"quiet-{uuid.uuid4().hex[:8]}", "emulator": {},
        "timeout_s": 0.5}})
    (r,) = probe_config(load_config(cfg), ("ft",), duration_s=0.3,
                        after_configure={"ft": lambda dev: dev.emulator.silence()})
    assert r.verdict == "timeout"
    assert "no answer to read SG data" in r.reason
    assert r.identity["serial"] == "FT27182"  # what it said before it went quiet
    assert r.state == "fault"


def test_silent_pa10_controller_is_a_timeout(tmp_path, no_arm_writes):
    cfg = _config(tmp_path, arm={"backend": "pa10", "rate_hz": 50, "params": {
        "link": "udp://127.0.0.1:0", "emulator": {"watchdog_s": 2.0}, "timeout_s": 0.3}})

    def hush(dev):
        dev.emulator.silence()

    (r,) = probe_config(load_config(cfg), ("arm",), duration_s=1.0,
                        after_configure={"arm": hush})
    assert r.verdict == "timeout", r.reason
    assert "no valid reply for 300 ms" in r.reason
    assert no_arm_writes == []


class _BlindCamera(Camera):
    """Configures fine and never delivers a frame."""

    def _read(self):
        return None


def test_camera_without_frames_is_a_timeout_naming_the_wait():
    r = probe_device(_BlindCamera(), "camera", "blind", rate_hz=50, duration_s=0.5,
                     timeout_s=0.1)
    assert r.verdict == "timeout"
    assert "no sample yet for" in r.reason and "(timeout 100 ms)" in r.reason
    assert r.state == "active"


def test_json_document_and_exit_code(tmp_path, capsys):
    rc = main(["probe", str(CONFIGS / "mock.yaml"), "laser", "--duration", "0.3", "--json",
               "--out", str(tmp_path)])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["ok"] is True
    (dev,) = doc["devices"]
    assert dev["device"] == "laser" and dev["verdict"] == "ok" and dev["samples"] >= 2


def test_bad_config_is_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: x\ndevices: {}\n")
    assert main(["probe", str(bad)]) == 2
    assert "bad.yaml" in capsys.readouterr().err


def test_laser_on_shows_the_rings_to_the_camera_and_goes_off_after(tmp_path, no_arm_writes):
    loaded = load_config(CONFIGS / "mock.yaml")
    import time

    from vfd_hal.probe import cell_context

    t0 = time.monotonic()
    ctx = cell_context(loaded, lambda: time.monotonic() - t0)
    (dark,) = probe_config(loaded, ("camera",), duration_s=0.2, frame_dir=tmp_path / "a",
                           context=ctx)
    (lit,) = probe_config(loaded, ("camera",), duration_s=0.2, frame_dir=tmp_path / "b",
                          context=ctx, laser_on=True)
    # the mock surface and marks stay below grey 70; the rings are drawn at 230
    assert dark.last_sample["grey_max"] < 70 and lit.last_sample["grey_max"] > 200
    assert ctx.shared["mock_world"].laser_on is False      # off again
    assert "taken with the laser on" in lit.warnings and no_arm_writes == []
