"""The live view: a real WebSocket client subscribes, decodes and checks values against the run.

The raw topics are decoded with rosbags' own ROS 2 definitions (and, for the project's
messages, from the schema text the server advertised), the Foxglove ones with protobuf from
the FileDescriptorSet the server advertised: what Foxglove itself does.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from tests.foxglove_client import FoxgloveClient
from tests.paths import CONFIGS
from tests.runcell import mock_cell
from vfd_hal.errors import InputError
from vfd_hal.viz.live import LiveView, ViewContext, check_host, view_on_build

CELL = "/vfd/cell1"
WRENCH, GLR, IMAGE = f"{CELL}/ft/wrench", f"{CELL}/detector/glr", f"{CELL}/camera/image"
CONTACT, ANNOT = f"{CELL}/view/contact_force", f"{CELL}/view/image_annotations"
SCENE, LOG = f"{CELL}/view/scene", f"{CELL}/view/log"
WATCHED = [WRENCH, GLR, IMAGE, CONTACT, ANNOT, SCENE, LOG]


def _store_with(client: FoxgloveClient, topic: str):
    """A rosbags typestore that knows the type advertised on `topic` (from its schema)."""
    c = client.by_topic()[topic]
    assert c["encoding"] == "cdr" and c["schemaEncoding"] == "ros2msg"
    store = get_typestore(Stores.ROS2_HUMBLE)
    first = c["schema"].split("=" * 80)[0]  # the type's own text; dependencies follow
    store.register(get_types_from_msg(first, c["schemaName"]))
    return store


@pytest.fixture(scope="module")
def watched():
    """The mock experiment with a live view on an ephemeral port, watched from the start."""
    cell = mock_cell()
    view_on_build(cell, port=0)
    box: dict = {}
    subscribed = threading.Event()

    def watch(run) -> None:  # runs once the run is built, after the view hook
        view = run._attached[0]
        client = FoxgloveClient(view.url)
        client.wait_for_topics(WATCHED)
        client.subscribe(WATCHED)
        client.collect_in_background()
        box["client"], box["view"] = client, view
        subscribed.set()

    cell.on_built.append(watch)
    summary = cell.run()  # the view closes at the end: the server closes the connection
    assert subscribed.is_set()
    box["client"].join()
    return cell, summary, box["client"], box["view"]


def test_the_wrench_and_contact_force_are_the_runs(watched):
    cell, _, client, _ = watched
    record = {round(w[0] * 1e9): w[1:] for w in cell.recorder.wrench}
    store = get_typestore(Stores.ROS2_HUMBLE)
    got = client.payloads(WRENCH)
    assert len(got) > 500
    for log_time, payload in got:
        m = store.deserialize_cdr(payload, "geometry_msgs/msg/WrenchStamped")
        stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        assert stamp == log_time
        f, t = m.wrench.force, m.wrench.torque
        assert [f.x, f.y, f.z, t.x, t.y, t.z] == list(record[stamp])
    contact = client.payloads(CONTACT)
    assert len(contact) > 500
    for log_time, payload in contact:
        assert json.loads(payload)["contact_force_n"] == -record[log_time][2]
    assert max(json.loads(p)["contact_force_n"] for _, p in contact) > 5.0  # in contact


def test_the_glr_statistic_and_its_threshold(watched):
    cell, _, client, _ = watched
    store = _store_with(client, GLR)
    recorded = {round(t * 1e9): (g, a) for t, g, a in cell.recorder.glr}
    got = [store.deserialize_cdr(p, "vfd_msgs/msg/GlrSample") for _, p in client.payloads(GLR)]
    assert len(got) > 500
    for m in got:
        assert m.threshold == cell.cfg.detector.force.threshold == 500
        stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        assert (m.glr, m.alarm) == recorded[stamp]


def test_the_scene_shows_the_tool_path_and_the_detection(watched):
    cell, summary, client, _ = watched
    SceneUpdate = client.protobuf_class(SCENE)
    updates = [SceneUpdate.FromString(p) for _, p in client.payloads(SCENE)]
    assert updates
    last = {e.id: e for e in updates[-1].entities}
    fused = [e for e in cell.recorder.events if e.kind == "fused"]
    assert len(fused) == 1 == len(summary["detections"])
    shown = [e for k, e in last.items() if k.startswith("detection/")]
    assert len(shown) == len(cell.recorder.events)
    positions = [np.array([s.pose.position.x, s.pose.position.y, s.pose.position.z])
                 for e in shown for s in e.spheres]
    assert any(np.allclose(p, fused[0].position, atol=1e-12) for p in positions)
    # the path's points are poses of the run, moved from the base into the world frame
    path = np.array([[p.x, p.y, p.z] for p in last["tool_path"].lines[0].points])
    poses = np.array([p[1:] for p in cell.recorder.path]) + cell._base_to_world()[:3, 3]
    assert len(path) > 50
    assert np.min(np.linalg.norm(poses[None, :, :] - path[:, None, :], axis=2), axis=1).max() \
        < 1e-9
    truth = [e for k, e in last.items() if k.startswith("ground_truth/")]
    assert len(truth) == len(summary["ground_truth"]) == 1


def test_the_image_annotations_draw_the_rings_and_the_lines(watched):
    cell, _, client, _ = watched
    ImageAnnotations = client.protobuf_class(ANNOT)
    store = get_typestore(Stores.ROS2_HUMBLE)
    images = {t: store.deserialize_cdr(p, "sensor_msgs/msg/Image")
              for t, p in client.payloads(IMAGE)}
    annotated = [(t, ImageAnnotations.FromString(p)) for t, p in client.payloads(ANNOT)]
    assert len(annotated) >= 3
    det = cell.nodes["detector"]
    lines = {round(m.header.stamp * 1e9): m for m in cell.recorder.lines}
    points_on_rings = 0
    seen_line = False
    for t, a in annotated:
        # p_c, where the detector has it
        assert [(c.position.x, c.position.y) for c in a.circles] == [tuple(det.p_c)]
        for pa in a.points:
            if pa.type == 4:  # LINE_LIST: the detector's line, from the bus
                seen_line = True
                ends = [(p.x, p.y) for p in pa.points]
                m = [m for s, m in lines.items() if s <= t]
                assert ends in [[tuple(x.p1), tuple(x.p2)] for x in m]
            elif pa.type == 1 and t in images:  # POINTS: interest points lie on the rings
                img = images[t]
                gray = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width)
                for p in pa.points:
                    u, v = int(round(p.x)), int(round(p.y))
                    assert gray[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3].max() > 70
                    points_on_rings += 1
    assert seen_line and points_on_rings > 20


def test_the_log_tells_the_detection_and_time_follows_the_run(watched):
    cell, _, client, _ = watched
    Log = client.protobuf_class(LOG)
    texts = [Log.FromString(p).message for _, p in client.payloads(LOG)]
    assert any(t.startswith("fused detection at t = ") for t in texts), texts
    assert client.times and max(client.times) <= round(cell.clock.now() * 1e9)
    assert client.times == sorted(client.times)


def test_the_shipped_layout_uses_the_views_topics(watched):
    _, _, client, _ = watched
    layout = json.loads((CONFIGS / "foxglove" / "vfd.json").read_text())
    text = json.dumps(layout)
    topics = set(client.by_topic())
    used = {t for t in topics if f'"{t}' in text}
    referenced = {w.strip('"').split(".")[0] for w in text.replace(",", " ").split()
                  if w.strip('"').startswith("/vfd/")}
    assert referenced and referenced <= topics, referenced - topics
    assert {WRENCH, GLR, IMAGE, CONTACT, ANNOT, SCENE, LOG} <= used


def test_a_view_attached_over_zenoh():
    """`vfd view` side: a session of its own, connected to a running cell's listener."""
    import socket

    from vfd_hal.config import load_config
    from vfd_hal.transport import TransportConfig, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    cell = mock_cell(duration_s=1.0, small_camera=True, listen=[endpoint])
    box: dict = {}

    def attach(run) -> None:
        session = open_session(TransportConfig(connect=[endpoint]))
        ctx = ViewContext.from_config(load_config(CONFIGS / "mock.yaml", load_backends=False))
        view = LiveView(session, "cell1", ctx, port=0)
        client = FoxgloveClient(view.url)
        client.wait_for_topics([WRENCH])
        client.subscribe([WRENCH])
        client.collect_in_background()
        box.update(session=session, view=view, client=client)

    cell.on_built.append(attach)
    cell.run()
    box["view"].close()
    box["session"].close()
    box["client"].join()
    record = {round(w[0] * 1e9): w[1:] for w in cell.recorder.wrench}
    store = get_typestore(Stores.ROS2_HUMBLE)
    got = box["client"].payloads(WRENCH)
    assert got, "no wrench reached the view over zenoh"
    for log_time, payload in got:
        m = store.deserialize_cdr(payload, "geometry_msgs/msg/WrenchStamped")
        assert m.wrench.force.z == record[log_time][2]


def test_the_view_serves_loopback_only(capsys):
    assert check_host("127.0.0.1", False) == "127.0.0.1"
    assert check_host("::1", False) == "::1"
    with pytest.raises(InputError, match="not a loopback"):
        check_host("0.0.0.0", False)
    from vfd_hal.cli.main import main

    assert main(["view", "tcp/127.0.0.1:7447", "--host", "192.168.1.5"]) == 2
    assert "--allow-remote" in capsys.readouterr().err
