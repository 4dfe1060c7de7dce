"""`vfd replay`: a recorded bag fed back through the detector (and the controller).

The recorded run is configs/mock.yaml (mock devices publish the same streams on the same keys
as the PyBullet ones, so the bag has the same topics as one from configs/sim.yaml; the slow
test at the end replays a configs/sim.yaml bag too). The oracles are the recorded run's own
outputs in the bag (its GLR samples, lines, events and twists) and its summary.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.paths import CONFIGS
from vfd_hal import codec
from vfd_hal.cli.main import main
from vfd_hal.recording import read_bag

GLR = "/vfd/cell1/detector/glr"
EVENT = "/vfd/cell1/detector/event"
LINE = "/vfd/cell1/detector/line"


def _record(config: Path, out: Path) -> dict:
    assert main(["run", str(config), "--record", "--out", str(out), "--quiet",
                 "--no-plots"]) == 0
    return json.loads((out / "summary.json").read_text())


def _replay(bag: Path, out: Path, *extra: str) -> tuple[int, dict]:
    rc = main(["replay", str(bag), "--out", str(out), "--quiet", *extra])
    return rc, json.loads((out / "summary.json").read_text())


def _decoded(bag: Path, topic: str) -> list:
    return [codec.decode(m.type_name, m.data) for m in read_bag(bag) if m.topic == topic]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    summary = _record(CONFIGS / "mock.yaml", out)
    assert summary["status"] == "ok" and summary["evaluation"]["fused"]["tp"] == 1
    return out / "bag", summary


@pytest.fixture(scope="module")
def replayed(recorded, tmp_path_factory):
    bag, _ = recorded
    out = tmp_path_factory.mktemp("replay")
    rc, summary = _replay(bag, out, "--controller")
    assert rc == 0
    return out, summary


def test_a_replay_finds_the_recorded_detections(recorded, replayed):
    _, original = recorded
    out, s = replayed
    assert s["status"] == "ok"
    assert s["detections"] == original["detections"]
    assert s["force_only_alarms"] == original["force_only_alarms"]
    assert s["evaluation"] == original["evaluation"]
    assert s["lines"] == original["lines"]
    assert s["duration_s"] == original["duration_s"]
    r = s["replay"]
    assert r["complete"] and r["end_of_bag_reached"] and r["truncated"] is None
    assert r["streams"] == ["arm/pose", "arm/state", "camera/image", "camera/info",
                            "ft/wrench", "laser/state"]
    # the same outputs as `vfd run`: the summary, the force record and the plots
    for name in ("force_glr.png", "camera_lines.png", "tool_path.png", "wrench.csv"):
        assert (out / name).stat().st_size > 0


def test_the_controller_replays_open_loop_to_the_recorded_twists(replayed):
    c = replayed[1]["replay"]["controller"]
    assert c["twists"] == c["recorded"] == c["matched_stamps"] > 700
    assert c["max_abs_diff"] == 0.0


def test_the_replayed_glr_samples_are_the_recorded_ones(recorded, tmp_path):
    """Lockstep replay is exact: the GLR statistic of every wrench sample, bit for bit."""
    bag, _ = recorded
    # record the replay itself: its detector output is then in a bag of its own
    out = tmp_path / "again"
    from vfd_hal.recording import BagRecorder
    from vfd_hal.replay import ReplayRun

    run = ReplayRun(bag, progress=False)
    run.on_built.append(lambda r: BagRecorder(r.bus.session, "cell1", out))
    run.run()
    a = [(g.header.stamp, g.glr, g.alarm) for g in _decoded(bag, GLR)]
    b = [(g.header.stamp, g.glr, g.alarm) for g in _decoded(out, GLR)]
    assert len(a) == len(b) > 7000 and a == b
    assert [(m.kind, m.p1.tolist(), m.p2.tolist()) for m in _decoded(bag, LINE)] == [
        (m.kind, m.p1.tolist(), m.p2.tolist()) for m in _decoded(out, LINE)]


def test_changed_detector_parameters_change_the_result(recorded, tmp_path):
    """The point of replay: tune the detector on recorded data."""
    bag, original = recorded
    recorded_glr = _decoded(bag, GLR)
    peak = max(g.glr for g in recorded_glr)
    data = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    data["scenario"] = str(CONFIGS / data["scenario"])
    data["detector"]["force"]["threshold"] = 2 * peak  # above anything the run saw
    cfg = tmp_path / "tuned.yaml"
    cfg.write_text(yaml.safe_dump(data))
    rc, s = _replay(bag, tmp_path / "out", "--config", str(cfg), "--no-plots")
    assert rc == 0
    assert original["force_only_alarms"] and s["force_only_alarms"] == []
    assert s["detections"] == [] and s["evaluation"]["fused"]["fn"] == 1


def test_a_truncated_bag_replays_up_to_its_last_complete_chunk(recorded, tmp_path, capfd):
    bag, _ = recorded
    data = next(bag.glob("*.mcap")).read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "cut.mcap").write_bytes(data[: int(len(data) * 0.85)])
    rc, s = _replay(cut, tmp_path / "out", "--no-plots")
    err = capfd.readouterr().err
    assert rc == 0
    assert "incomplete" in err and "last complete chunk" in err
    r = s["replay"]
    assert not r["complete"] and r["truncated"] and r["end_of_bag_reached"]
    end = s["duration_s"]
    assert 3.0 < end < 7.5
    # every event the recorded run emitted before the cut is found again, and no other
    events = [e for e in _decoded(bag, EVENT) if e.header.stamp < end - 1e-3]
    got = s["force_only_alarms"] + s["detections"]
    assert sorted(round(e.t_s, 6) for e in events) == sorted(e["t_s"] for e in got)


def test_a_bag_without_a_config_needs_one(tmp_path, capsys):
    from vfd_hal.recording import BagWriter

    w = BagWriter(tmp_path / "bare", flush_s=0)
    w.close()
    assert main(["replay", str(tmp_path / "bare"), "--out", str(tmp_path / "o")]) == 2
    assert "no message" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "no such bag" in capsys.readouterr().err


@pytest.mark.slow
def test_a_pybullet_bag_replays_to_the_same_detections(tmp_path):
    original = _record(CONFIGS / "sim.yaml", tmp_path / "sim")
    rc, s = _replay(tmp_path / "sim" / "bag", tmp_path / "replay", "--no-plots")
    assert rc == 0
    assert s["detections"] == original["detections"] and original["detections"]
    assert s["force_only_alarms"] == original["force_only_alarms"]
    assert s["lines"] == original["lines"]
