"""Zenoh transport: safe config, keys, the Bus (round trip, delivery accounting, malformed
payloads), two sessions over loopback TCP, liveliness, and `vfd echo`."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
from pydantic import ValidationError

from vfd_hal.cli.main import main as vfd_main
from vfd_hal.messages import DetectionEvent
from vfd_hal.transport import Bus, TransportConfig, alive_key, key
from vfd_hal.types import Header, Image, LaserState, Wrench


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def bus():
    b = Bus(cell="t")
    yield b
    b.close()


def _wrench(i: int) -> Wrench:
    return Wrench(np.array([1.0, 2.0, 3.0]) * i, np.array([-0.5, 0.25, 0.125]),
                  Header(10.0 + i * 1e-3, i, "ft_sensor"))


# ------------------------------------------------------------------ keys and config


def test_keys() -> None:
    assert key("cell1", "ft", "wrench") == "vfd/cell1/ft/wrench"
    assert key("cell1", "arm", "cmd/twist") == "vfd/cell1/arm/cmd/twist"
    assert alive_key("cell1", "detector") == "vfd/cell1/alive/detector"
    for bad in ("", "a/b", "*", "x y ".strip() + " "):
        with pytest.raises(ValueError):
            key(bad, "ft", "wrench")
    with pytest.raises(ValueError):
        key("c", "ft", "cmd//twist")


def _cfg_json(cfg: TransportConfig, path: str):
    return json.loads(cfg.zenoh_config().get_json(path))


def test_default_config_is_peer_without_listener_and_scouting_off() -> None:
    cfg = TransportConfig()
    assert cfg.mode == "peer" and cfg.listen == [] and cfg.connect == []
    assert _cfg_json(cfg, "mode") == "peer"
    assert _cfg_json(cfg, "listen/endpoints") == []
    assert _cfg_json(cfg, "scouting/multicast/enabled") is False
    assert _cfg_json(cfg, "scouting/gossip/enabled") is False


def test_scouting_is_off_even_for_remote_configs_and_cannot_be_configured() -> None:
    cfg = TransportConfig(mode="client", connect=["tcp/10.0.0.5:7447"], allow_remote=True)
    assert _cfg_json(cfg, "connect/endpoints") == ["tcp/10.0.0.5:7447"]
    assert _cfg_json(cfg, "scouting/multicast/enabled") is False
    assert _cfg_json(cfg, "scouting/gossip/enabled") is False
    with pytest.raises(ValidationError, match="Extra inputs"):
        TransportConfig(scouting={"multicast": {"enabled": True}})


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/127.0.0.2:1", "tcp/[::1]:7447", "tcp/localhost:7447",
    "udp/127.0.0.1:7447", "unixsock-stream//tmp/vfd.sock",
])
def test_loopback_endpoints_accepted(endpoint) -> None:
    assert TransportConfig(listen=[endpoint], connect=[endpoint]).listen == [endpoint]


@pytest.mark.parametrize("endpoint", [
    "tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.20:7447", "tcp/example.com:7447",
])
def test_non_loopback_endpoints_need_allow_remote(endpoint) -> None:
    for field in ("listen", "connect"):
        with pytest.raises(ValidationError, match="not loopback.*allow_remote"):
            TransportConfig(**{field: [endpoint]})
        assert getattr(TransportConfig(**{field: [endpoint]}, allow_remote=True), field) == [
            endpoint]


@pytest.mark.parametrize("endpoint,match", [
    ("127.0.0.1:7447", "protocol"), ("tcp/127.0.0.1", "no port")])
def test_malformed_endpoints(endpoint, match) -> None:
    with pytest.raises(ValidationError, match=match):
        TransportConfig(connect=[endpoint])


def test_client_mode_needs_connect() -> None:
    with pytest.raises(ValidationError, match="client needs"):
        TransportConfig(mode="client")


# ------------------------------------------------------------------ one bus


def test_round_trip_in_one_process(bus: Bus) -> None:
    got: list[Wrench] = []
    bus.subscribe("vfd/t/ft/wrench", Wrench, got.append)
    pub = bus.publisher(bus.key("ft", "wrench"), Wrench)
    for i in range(1, 6):
        pub.put(_wrench(i))
    assert bus.wait_delivered(5.0)
    assert bus.pending() == 0
    assert [m.header.seq for m in got] == [1, 2, 3, 4, 5]  # seq travels in the attachment
    for i, m in enumerate(got, start=1):
        ref = _wrench(i)
        np.testing.assert_array_equal(m.force, ref.force)
        np.testing.assert_array_equal(m.torque, ref.torque)
        assert abs(m.header.stamp - ref.header.stamp) <= 1e-9
        assert m.header.frame_id == "ft_sensor"
    assert bus.stats()["vfd/t/ft/wrench"].received == 5


def test_pending_counts_every_matching_local_subscription(bus: Bus) -> None:
    """A local put is delivered on the publishing thread, before put returns (zenoh's
    direct callbacks: no thread hop, the lockstep barrier finds nothing left to wait for);
    while it is, pending() counts each matching subscription not yet served."""
    seen: list[tuple[str, int]] = []
    publisher_thread = threading.get_ident()

    def record(name: str):
        def cb(m: object) -> None:
            assert threading.get_ident() == publisher_thread
            seen.append((name, bus.pending()))
        return cb

    bus.subscribe("vfd/t/ft/wrench", Wrench, record("exact"))
    bus.subscribe("vfd/t/**", Wrench, record("wild"))
    bus.subscribe("vfd/t/camera/image", Image, record("image"))  # does not match: not counted
    pub = bus.publisher("vfd/t/ft/wrench", Wrench)
    for i in range(3):
        pub.put(_wrench(i))
        assert bus.pending() == 0  # delivered to both before put returned
    assert sorted(n for n, _ in seen) == ["exact"] * 3 + ["wild"] * 3
    # per put: the first callback sees both deliveries outstanding, the second its own
    assert [p for _, p in seen] == [2, 1] * 3
    assert bus.wait_delivered(0.0)


def test_malformed_payload_is_counted_dropped_and_does_not_stop_delivery(bus: Bus,
                                                                       caplog) -> None:
    got: list[Wrench] = []
    bus.subscribe("vfd/t/ft/wrench", Wrench, got.append)
    # Foreign garbage without an encoding, garbage that claims to be a wrench, and another
    # type from this bus (its encoding names it): all dropped, each counted by reason.
    bus.session.put("vfd/t/ft/wrench", b"\x00\x01\x00\x00garbage")
    bus.session.put("vfd/t/ft/wrench", b"\x00\x01\x00\x00garbage",
                    encoding="application/cdr;geometry_msgs/msg/WrenchStamped")
    bus.publisher("vfd/t/ft/wrench", LaserState).put(LaserState(True, Header(1.0)))
    bus.publisher("vfd/t/ft/wrench", LaserState).put(LaserState(False, Header(2.0)))
    bus.publisher("vfd/t/ft/wrench", Wrench).put(_wrench(7))
    assert bus.wait_delivered(5.0)  # dropped local messages are accounted for too
    assert [m.header.seq for m in got] == [7]
    st = bus.stats()["vfd/t/ft/wrench"]
    assert (st.received, st.malformed, st.wrong_type, st.callback_errors) == (1, 1, 3, 0)
    warnings = [r for r in caplog.records if "malformed" in r.getMessage()]
    assert len(warnings) == 1  # logged once per key, then only counted


def test_non_finite_device_values_are_dropped_and_counted(bus: Bus, caplog) -> None:
    """A wrench with NaN or Inf (a sensor fault, a bad driver) never reaches a node: it is
    counted as `non_finite` and named once in the log; finite ones around it arrive."""
    got: list[Wrench] = []
    bus.subscribe("vfd/t/ft/wrench", Wrench, got.append)
    pub = bus.publisher("vfd/t/ft/wrench", Wrench)
    h = lambda i: Header(10.0 + i * 1e-3, i, "ft_sensor")  # noqa: E731
    pub.put(_wrench(1))
    pub.put(Wrench(np.array([0.0, np.nan, 1.0]), np.zeros(3), h(2)))
    pub.put(Wrench(np.zeros(3), np.array([0.0, 0.0, -np.inf]), h(3)))
    big = np.full(3, np.finfo(np.float64).max)  # finite, though their sum overflows
    pub.put(Wrench(big, big, h(4)))
    pub.put(_wrench(5))
    assert bus.wait_delivered(5.0)
    assert [m.header.seq for m in got] == [1, 4, 5]
    st = bus.stats()["vfd/t/ft/wrench"]
    assert (st.received, st.non_finite) == (3, 2)
    msgs = [r.getMessage() for r in caplog.records if "non_finite" in r.getMessage()]
    assert len(msgs) == 1 and "NaN/Inf in force" in msgs[0]


def test_callback_exceptions_are_counted_not_raised(bus: Bus) -> None:
    seen: list[int] = []

    def flaky(m: Wrench) -> None:
        seen.append(m.header.seq)
        if m.header.seq % 2:
            raise RuntimeError("boom")

    bus.subscribe("vfd/t/ft/wrench", Wrench, flaky)
    pub = bus.publisher("vfd/t/ft/wrench", Wrench)
    for i in range(1, 5):
        pub.put(_wrench(i))
    assert bus.wait_delivered(5.0)
    assert seen == [1, 2, 3, 4]
    st = bus.stats()["vfd/t/ft/wrench"]
    assert (st.received, st.callback_errors) == (4, 2)


def test_publisher_checks_the_message_type(bus: Bus) -> None:
    from vfd_hal.codec import CodecError

    pub = bus.publisher("vfd/t/ft/wrench", Wrench)
    with pytest.raises(CodecError, match="got LaserState"):
        pub.put(LaserState(True))
    assert bus.pending() == 0


@pytest.mark.parametrize("accounting", [False, True])
def test_commands_and_events_are_never_dropped_streams_may_be(accounting: bool) -> None:
    """On the wall clock a congested link drops a stream's sample (its next one replaces
    it) but blocks a command, a detection or a run event, in a priority queue of their own;
    lockstep never drops anything."""
    import zenoh

    from vfd_hal.messages import DetectionEvent, RunEvent
    from vfd_hal.types import LaserCommand, Twist

    with Bus(cell="t", accounting=accounting) as b:
        for cls, must in ((LaserCommand, True), (DetectionEvent, True), (RunEvent, True),
                          (Wrench, False), (Twist, False), (Image, False)):
            z = b.publisher(f"vfd/t/x/{cls.__name__.lower()}", cls)._pub
            blocks = must or accounting
            assert z.congestion_control == (zenoh.CongestionControl.BLOCK if blocks
                                            else zenoh.CongestionControl.DROP), cls
            assert z.priority == (zenoh.Priority.INTERACTIVE_HIGH if must
                                  else zenoh.Priority.DEFAULT), cls


def test_liveliness_token(bus: Bus) -> None:
    bus.declare_alive("detector")
    replies = list(bus.session.liveliness().get("vfd/t/alive/**", timeout=2.0))
    assert [str(r.ok.key_expr) for r in replies] == ["vfd/t/alive/detector"]


# ------------------------------------------------------------------ two sessions


def _publish_until(pub, make, done: threading.Event, limit_s: float = 10.0) -> None:
    """Put repeatedly (the TCP link and the remote subscription come up asynchronously)."""
    t_end = time.monotonic() + limit_s
    i = 0
    while not done.is_set() and time.monotonic() < t_end:
        i += 1
        pub.put(make(i))
        time.sleep(0.02)


def test_two_sessions_over_loopback_tcp() -> None:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    main = Bus(TransportConfig(listen=[ep]), cell="t")
    other = Bus(TransportConfig(connect=[ep]), cell="t")
    try:
        got: list[DetectionEvent] = []
        done = threading.Event()

        def on_event(m: DetectionEvent) -> None:
            got.append(m)
            done.set()

        other.subscribe("vfd/t/detector/event", DetectionEvent, on_event)
        pub = main.publisher("vfd/t/detector/event", DetectionEvent)
        _publish_until(pub, lambda i: DetectionEvent(
            "fused", 1.25, 1500.0, np.array([0.0, 0.0, 4.5]), np.array([0.1, 0.2, 0.3]),
            2.5, Header(1.25, i, "base")), done)
        assert done.is_set()
        m = got[0]
        assert m.kind == "fused" and m.t_s == 1.25 and m.glr == 1500.0
        assert m.position.tolist() == [0.1, 0.2, 0.3] and m.distance_px == 2.5
        assert m.header.seq >= 1
        # Remote deliveries never touch the publisher's local accounting.
        assert main.pending() == 0 and other.pending() == 0
    finally:
        other.close()
        main.close()


def test_vfd_echo_prints_messages(capsys) -> None:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    main = Bus(TransportConfig(listen=[ep]), cell="t")
    done = threading.Event()
    pub = main.publisher("vfd/t/ft/wrench", Wrench)
    feeder = threading.Thread(target=_publish_until, args=(pub, _wrench, done))
    feeder.start()
    try:
        rc = vfd_main(["echo", "vfd/t/**", "--connect", ep, "--count", "3",
                       "--duration", "10"])
    finally:
        done.set()
        feeder.join()
        main.close()
    assert rc == 0
    out = capsys.readouterr()
    lines = [ln for ln in out.out.splitlines() if ln.startswith("vfd/t/ft/wrench")]
    assert len(lines) == 3
    assert "WrenchStamped" in lines[0] and "frame=ft_sensor" in lines[0]
    assert "3 messages (0 malformed)" in out.err


def test_vfd_echo_rejects_remote_endpoint(capsys) -> None:
    assert vfd_main(["echo", "vfd/t/**", "--connect", "tcp/10.1.2.3:7447"]) == 2
    assert "not loopback" in capsys.readouterr().err


def test_client_that_cannot_connect_fails_with_transport_error() -> None:
    from vfd_hal.errors import VfdError
    from vfd_hal.transport import TransportError, open_session

    port = _free_port()  # nothing listens there
    with pytest.raises(TransportError, match=f"tcp/127.0.0.1:{port}") as info:
        open_session(TransportConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
    assert isinstance(info.value, VfdError)


def test_a_bus_left_open_does_not_keep_the_interpreter_alive():
    """zenoh's callback threads are not daemons: an unclosed session used to hang exit."""
    import subprocess
    import sys

    code = ("from vfd_hal.transport import Bus, TransportConfig\n"
            "from vfd_hal.types import Wrench\n"
            "b = Bus(TransportConfig(), cell='exit')\n"
            "b.subscribe('vfd/exit/**', Wrench, lambda m: None)\n"
            "b.session.declare_subscriber('vfd/exit/raw/**', lambda s: None)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
