"""The authenticated, authorised bus: mutual TLS with the cell's certificates and the
router's access control (vfd_hal.keys, vfd_hal.runtime.acl), on loopback."""

from __future__ import annotations

import socket
import stat
import time

import pytest

from vfd_hal import keys
from vfd_hal.errors import VfdError
from vfd_hal.runtime.acl import access_control
from vfd_hal.transport import Bus, TransportConfig
from vfd_hal.types import Header, Twist


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cell_keys(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys") / "c1"
    keys.init_keys(d, "c1")
    return d


@pytest.fixture
def router(cell_keys):
    ep = f"tls/127.0.0.1:{_port()}"
    bus = Bus(TransportConfig(listen=[ep]), cell="c1", mode="router",
              credential=keys.credential(cell_keys, "supervisor"),
              access_control=access_control("c1", "estop"))
    yield bus, ep
    bus.close()


def _client(cell_keys, ep: str, ident: str, directory=None) -> Bus:
    return Bus(TransportConfig(mode="client", connect=[ep]), cell="c1",
               credential=keys.credential(directory or cell_keys, ident))


def _wait(pred, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_private_keys_are_0600_and_the_folder_0700(cell_keys):
    assert stat.S_IMODE(cell_keys.stat().st_mode) == 0o700
    for ident in keys.IDENTITIES + ("ca",):
        assert stat.S_IMODE((cell_keys / f"{ident}.key").stat().st_mode) == 0o600
    (cell_keys / "operator.key").chmod(0o644)
    try:
        with pytest.raises(keys.KeysError, match="readable by others"):
            keys.credential(cell_keys, "operator")
    finally:
        (cell_keys / "operator.key").chmod(0o600)


def test_only_the_controller_commands_the_arm(router, cell_keys):
    bus, ep = router
    got: list[Twist] = []
    bus.subscribe("vfd/c1/arm/cmd/twist", Twist, got.append)
    controller = _client(cell_keys, ep, "controller")
    intruders = [_client(cell_keys, ep, who) for who in ("operator", "camera", "detector")]
    try:
        time.sleep(0.5)  # routes in place
        for i, who in enumerate(intruders):
            pub = who.publisher("vfd/c1/arm/cmd/twist", Twist)
            for k in range(5):  # forged twists: the arm would leave its path
                pub.put(Twist([0.05, 0, 0], [0, 0, 0], Header(1.0, 100 * i + k, "base")))
        pub = controller.publisher("vfd/c1/arm/cmd/twist", Twist)
        for k in range(5):
            pub.put(Twist([0.001, 0, 0], [0, 0, 0], Header(2.0, k, "base")))
        assert _wait(lambda: len(got) >= 5)
        time.sleep(0.3)
        assert [m.linear[0] for m in got] == [0.001] * 5  # none of the 15 forged ones
    finally:
        for b in (controller, *intruders):
            b.close()


def test_device_streams_only_from_their_device_and_the_estop_from_the_operator(
        router, cell_keys):
    bus, ep = router
    wrenches, estops = [], []
    bus.subscribe("vfd/c1/ft/wrench", None, wrenches.append)
    bus.subscribe("vfd/c1/estop", None, estops.append)
    ft, controller, operator = (_client(cell_keys, ep, n) for n in ("ft", "controller",
                                                                     "operator"))
    try:
        time.sleep(0.5)
        controller.session.put("vfd/c1/ft/wrench", b"forged 100 N")
        controller.session.put("vfd/c1/estop", b"forged e-stop")
        ft.session.put("vfd/c1/ft/wrench", b"real")
        operator.session.put("vfd/c1/estop", b"press")
        assert _wait(lambda: len(wrenches) >= 1 and len(estops) >= 1)
        time.sleep(0.3)
        assert [bytes(s.payload.to_bytes()) for s in wrenches] == [b"real"]
        assert [bytes(s.payload.to_bytes()) for s in estops] == [b"press"]
    finally:
        for b in (ft, controller, operator):
            b.close()


def test_a_foreign_certificate_or_none_cannot_connect(router, tmp_path):
    _, ep = router
    other = tmp_path / "other"
    keys.init_keys(other, "c1", ("controller",))  # a valid-looking cert from another CA
    with pytest.raises(VfdError, match="cannot open a zenoh client session"):
        _client(None, ep, "controller", directory=other)
    with pytest.raises(VfdError, match="cannot open a zenoh client session"):
        Bus(TransportConfig(mode="client", connect=[ep.replace("tls/", "tcp/")]), cell="c1")
