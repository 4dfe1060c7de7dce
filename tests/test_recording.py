"""`vfd run --record`: every message of the run in a ROS 2 bag (MCAP storage)."""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from rosbags.rosbag2 import Reader

from tests.paths import CONFIGS, ROOT
from tests.runcell import mock_cell
from vfd_hal.cli.main import main
from vfd_hal.config import load_config
from vfd_hal.errors import VfdError
from vfd_hal.recording import BagInfo, read_bag, restore_config, scan_bag, typestore


def test_a_recorded_run_opens_as_a_ros2_bag(tmp_path):
    cell = mock_cell(duration_s=0.5, small_camera=True)
    cell.record_path = tmp_path / "bag"
    s = cell.run()
    assert s["status"] == "ok"
    assert s["recording"]["messages"] > 1500
    store = typestore()
    with Reader(tmp_path / "bag") as bag:
        counts = {c.topic: (c.msgtype, c.msgcount) for c in bag.connections}
        assert counts["/vfd/cell1/ft/wrench"] == ("geometry_msgs/msg/WrenchStamped", 501)
        assert counts["/vfd/cell1/detector/glr"][0] == "vfd_msgs/msg/GlrSample"
        assert counts["/vfd/cell1/camera/image"] == ("sensor_msgs/msg/Image", 51)
        first = next(raw for conn, _, raw in bag.messages() if conn.topic.endswith("ft/wrench"))
        m = store.deserialize_cdr(first, "geometry_msgs/msg/WrenchStamped")
    t0, *f = cell.recorder.wrench[0][:4]
    assert np.allclose([m.wrench.force.x, m.wrench.force.y, m.wrench.force.z], f)
    # the MCAP file itself carries ros2msg schemas, as Foxglove and ros2 bag expect
    mcap_file = next((tmp_path / "bag").glob("*.mcap"))
    with mcap_file.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    encodings = {sc.encoding for sc in summary.schemas.values()}
    assert encodings == {"ros2msg"}
    assert {ch.message_encoding for ch in summary.channels.values()} == {"cdr"}


def test_recording_never_overwrites(tmp_path):
    (tmp_path / "bag").mkdir()
    cell = mock_cell(duration_s=0.1, small_camera=True)
    cell.record_path = tmp_path / "bag"
    with pytest.raises(VfdError, match="exists already"):
        cell.run()


# --------------------------------------------------------------------------- crash safety


def _record_then_kill(tmp_path: Path, min_bytes: int = 3_000_000) -> Path:
    """`vfd run --record` killed with SIGKILL once its bag holds `min_bytes`."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vfd_hal.cli.main", "run", str(CONFIGS / "mock.yaml"),
         "--duration", "60", "--out", str(out), "--record", "--no-plots", "--quiet"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    mcap_path = out / "bag" / "bag.mcap"
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if (mcap_path.exists() and mcap_path.stat().st_size >= min_bytes
                    and (out / "summary.json").exists()):
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return out / "bag"


def test_a_bag_killed_mid_run_is_readable_and_repairable(tmp_path):
    bag = _record_then_kill(tmp_path)
    _check_partial_outputs(bag.parent)
    with pytest.raises(Exception):  # noqa: B017 - the standard reader refuses a cut bag
        with Reader(bag):
            pass
    info = scan_bag(bag)
    assert not info.complete and info.truncated
    assert info.config is not None and "scenario.yaml" in info.config
    # lockstep at 1 kHz: the wrench stamps are 0, 1, 2 ... ms; the crash may only cut a tail
    stamps = [m.stamp_ns for m in read_bag(bag) if m.topic == "/vfd/cell1/ft/wrench"]
    assert len(stamps) > 200
    assert stamps == [k * 1_000_000 for k in range(len(stamps))]
    fixed = tmp_path / "fixed"
    assert main(["bag", "repair", str(bag), "--out", str(fixed)]) == 0
    store = typestore()
    with Reader(fixed) as r:  # now a complete rosbag2 that rosbags opens
        assert r.message_count == info.messages
        conns = [c for c in r.connections if c.topic == "/vfd/cell1/ft/wrench"]
        msgs = list(r.messages(connections=conns))
    assert [t for _, t, _ in msgs] == stamps
    last = store.deserialize_cdr(msgs[-1][2], "geometry_msgs/msg/WrenchStamped")
    assert last.header.stamp.sec * 10**9 + last.header.stamp.nanosec == stamps[-1]
    assert scan_bag(fixed).complete


def test_cutting_a_bag_anywhere_keeps_every_complete_chunk(tmp_path):
    cell = mock_cell(duration_s=0.6, small_camera=True)
    cell.record_path = tmp_path / "bag"
    assert cell.run()["status"] == "ok"
    full = next((tmp_path / "bag").glob("*.mcap"))
    data = full.read_bytes()
    # the oracle: the chunk index of the complete file, read by mcap's own indexed reader
    with full.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4  # small chunks
    per_chunk = [sum(1 for _ in _messages_in(data, c)) for c in chunks]
    everything = [(m.topic, m.stamp_ns, m.data) for m in read_bag(full)]
    rng = np.random.default_rng(7)
    for cut in sorted(rng.integers(0, len(data), 12)):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        info = BagInfo(part)
        got = [(m.topic, m.stamp_ns, m.data) for m in read_bag(part, info)]
        expected = sum(n for c, n in zip(chunks, per_chunk, strict=True)
                       if c.chunk_start_offset + c.chunk_length <= cut)
        assert len(got) == expected, cut
        assert set(got) <= set(everything)  # nothing invented, nothing altered
        assert info.truncated or cut == 0


def _messages_in(data: bytes, chunk_index):
    s = ReadDataStream(io.BytesIO(data[chunk_index.chunk_start_offset + 9:
                                       chunk_index.chunk_start_offset
                                       + chunk_index.chunk_length]))
    return (r for r in breakup_chunk(Chunk.read(s)) if isinstance(r, Message))


def test_the_bag_carries_its_config(tmp_path):
    cell = mock_cell(duration_s=0.1, small_camera=True)
    cell.record_path = tmp_path / "bag"
    cell.run()
    info = scan_bag(tmp_path / "bag")
    restored = load_config(restore_config(info.config, tmp_path), load_backends=False)
    original = load_config(CONFIGS / "mock.yaml", load_backends=False)
    assert restored.model == original.model.model_copy(
        update={"scenario": "scenario.yaml"})
    assert restored.scenario_path.read_text() == original.scenario_path.read_text()


def _check_partial_outputs(out: Path) -> None:
    """What a killed run leaves: the summary as of its last checkpoint, and the force
    record up to its last flush, gap-free from the start."""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "running" and summary["duration_s"] > 0
    rows = np.loadtxt(out / "wrench.csv", delimiter=",", skiprows=1, ndmin=2)
    assert np.allclose(rows[:, 0], 1e-3 * np.arange(len(rows)))  # 1 kHz, no gap
    assert len(rows) >= summary["nodes"]["ft"]["cycles"] - 2  # flushed with the summary


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_caught_signal_ends_the_run_in_order_with_its_outputs(tmp_path, sig):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vfd_hal.cli.main", "run", str(CONFIGS / "mock.yaml"),
         "--duration", "60", "--out", str(out), "--no-plots", "--quiet"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "summary.json").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert (out / "summary.json").exists(), "no partial summary was written"
        partial = json.loads((out / "summary.json").read_text())
        assert partial["status"] == "running"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["signal"] == sig.name
    assert s["shutdown"] == {"arm_stopped": True, "laser_off": True, "errors": []}
    assert partial["duration_s"] <= s["duration_s"] < 60
    rows = np.loadtxt(out / "wrench.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(rows) == s["nodes"]["ft"]["cycles"]  # complete: every sample of the run
