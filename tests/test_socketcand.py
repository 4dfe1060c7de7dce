"""vfd_hal/socketcand.py against python-can's own socketcand client (an independent
implementation of the protocol: the oracle), and against hand-written protocol lines from
linux-can/socketcand doc/protocol.md; vfd_hal/shared_vector.py across two processes."""

from __future__ import annotations

import contextlib
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from vfd_hal.shared_vector import SharedVector
from vfd_hal.socketcand import SocketcandServerBus

T_OK = 5.0  # a wait that succeeds: holds on a loaded 2-core machine


class Served:
    """A server bus whose `recv()` runs in a thread (it accepts and reads clients there);
    the frames clients sent land in `inbox`."""

    def __init__(self, channel: str = "vfd-test") -> None:
        self.bus = SocketcandServerBus(channel)
        self.inbox: queue.Queue[can.Message] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.02)
            if msg is not None:
                self.inbox.put(msg)

    def client(self, channel: str | None = None) -> can.BusABC:
        return can.Bus(interface="socketcand", host="127.0.0.1", port=self.bus.port,
                       channel=channel or self.bus.channel)

    @contextlib.contextmanager
    def raw(self) -> Iterator[tuple[socket.socket, list[bytes]]]:
        """A plain TCP client past the server's greeting (checked): (socket, `read_line`'s
        buffer); closed on exit."""
        s, buf = socket.create_connection(("127.0.0.1", self.bus.port), timeout=T_OK), []
        try:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            assert read_line(s, buf) == "< hi >"
            yield s, buf
        finally:
            s.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(T_OK)
        self.bus.shutdown()


@pytest.fixture
def served():
    s = Served()
    yield s
    s.close()


def read_line(sock: socket.socket, buf: list[bytes]) -> str:
    """The next `< … >` the server sent (`buf` keeps what came after it)."""
    data = buf[0] if buf else b""
    while b">" not in data:
        chunk = sock.recv(4096)
        if not chunk:
            raise EOFError(data)
        data += chunk
    end = data.index(b">") + 1
    buf[:] = [data[end:]]
    return data[:end].decode("ascii")


def wait_for(cond, what: str) -> None:
    end = time.monotonic() + T_OK
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"not within {T_OK} s: {what}")
        time.sleep(0.01)


def test_python_cans_client_sends_frames_to_the_server(served):
    client = served.client()
    try:
        client.send(can.Message(arbitration_id=0x123, data=b"\x01\xf1", is_extended_id=False))
        client.send(can.Message(arbitration_id=0x1AAAAAAA, data=b"", is_extended_id=True))
        client.send(can.Message(arbitration_id=0x7FF, data=bytes(range(0xF8, 0x100)),
                                is_extended_id=False))
        got = [served.inbox.get(timeout=T_OK) for _ in range(3)]
    finally:
        client.shutdown()
    assert [(m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data)) for m in got] == [
        (0x123, False, 2, b"\x01\xf1"), (0x1AAAAAAA, True, 0, b""),
        (0x7FF, False, 8, b"\xf8\xf9\xfa\xfb\xfc\xfd\xfe\xff")]


def test_the_server_sends_frames_python_cans_client_parses(served):
    client = served.client()
    try:
        wait_for(lambda: served.bus.clients == 1, "the client connected")
        sent = [can.Message(arbitration_id=0x020, data=b"\x1a\x22\x03\x44", is_extended_id=False),
                can.Message(arbitration_id=0x18FF0102, data=b"\x00", is_extended_id=True),
                can.Message(arbitration_id=0x7, data=b"", is_extended_id=False)]
        for m in sent:
            served.bus.send(m)
        served.bus.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=b"\0" * 8))
        got = [client.recv(timeout=T_OK) for _ in range(4)]
    finally:
        client.shutdown()
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got[:3]] == [
        (0x020, False, b"\x1a\x22\x03\x44"), (0x18FF0102, True, b"\x00"), (0x7, False, b"")]
    assert not any(m.is_error_frame for m in got[:3])
    assert got[3].is_error_frame and got[3].arbitration_id == 0x004


def test_the_protocol_lines_are_socketcands(served):
    """Literal lines from doc/protocol.md and src/state_raw.c: greeting, open, rawmode, the
    frame format (3-digit ID, padded upper-case data without spaces), echo, errors."""
    with served.raw() as (s, buf):
        s.sendall(b"< open vfd-test >")
        assert read_line(s, buf) == "< ok >"
        s.sendall(b"< rawmode >")
        assert read_line(s, buf) == "< ok >"
        s.sendall(b"< echo >")
        assert read_line(s, buf) == "< echo >"
        served.bus.send(can.Message(timestamp=23.424242, arbitration_id=0x123,
                                    data=b"\x1a\x22\x03\x44", is_extended_id=False))
        assert read_line(s, buf) == "< frame 123 23.424242 1A220344 >"
        served.bus.send(can.Message(timestamp=1.5, arbitration_id=0x1AAAAAAA, data=b"",
                                    is_extended_id=True))
        assert read_line(s, buf) == "< frame 1AAAAAAA 1.500000  >"  # socketcand: two spaces
        s.sendall(b"< subscribe 0 0 123 >")  # BCM subscriptions are not offered
        assert read_line(s, buf) == "< error unknown command >"
        # two commands in one segment, split across the next: ID 1, no data; ID 0x1F1
        s.sendall(b"< send 1 0 >< send 1f1 2 a")
        s.sendall(b" ff >")
        a, b = served.inbox.get(timeout=T_OK), served.inbox.get(timeout=T_OK)
        assert (a.arbitration_id, bytes(a.data), b.arbitration_id, bytes(b.data)) == (
            0x1, b"", 0x1F1, b"\x0a\xff")


def test_malformed_send_lines_are_dropped_and_counted(served):
    with served.raw() as (s, buf):
        s.sendall(b"< open vfd-test >< rawmode >")
        assert [read_line(s, buf), read_line(s, buf)] == ["< ok >", "< ok >"]
        bad = [b"< send 123 2 01 >",  # DLC 2, one byte
               b"< send xyz 1 00 >",  # not hex
               b"< send 800 0 >",  # a standard ID above 0x7FF
               b"< send 123 9 1 2 3 4 5 6 7 8 9 >",  # DLC above 8
               b"< send 123 1 100 >",  # a byte above 0xFF
               b"< send >"]
        for line in bad:
            s.sendall(line)
        s.sendall(b"< send 124 1 aa >")
        msg = served.inbox.get(timeout=T_OK)
        assert (msg.arbitration_id, bytes(msg.data)) == (0x124, b"\xaa")
        assert served.inbox.empty()
        assert served.bus.malformed == len(bad)


def test_a_wrong_bus_name_is_refused_and_the_connection_closed(served):
    with served.raw() as (s, buf):
        s.sendall(b"< open can9 >")
        assert read_line(s, buf) == "< error could not open bus >"
        s.settimeout(T_OK)
        assert s.recv(16) == b""  # closed by the server
    with pytest.raises(can.CanError, match="could not open bus"):
        served.client("can9")


def test_a_client_closing_is_dropped_and_the_next_one_served(served):
    first = served.client()
    wait_for(lambda: served.bus.clients == 1, "the first client connected")
    first.shutdown()
    wait_for(lambda: served.bus.clients == 0, "the closed client dropped")
    second = served.client()
    try:
        served.bus.send(can.Message(arbitration_id=0x55, data=b"\x05", is_extended_id=False))
        msg = second.recv(timeout=T_OK)
        assert (msg.arbitration_id, bytes(msg.data)) == (0x55, b"\x05")
    finally:
        second.shutdown()


def test_a_frame_from_one_client_reaches_the_others(served):
    a, b = served.client(), served.client()
    try:
        wait_for(lambda: served.bus.clients == 2, "both clients connected")
        a.send(can.Message(arbitration_id=0x321, data=b"\x09\x08", is_extended_id=False))
        msg = b.recv(timeout=T_OK)
        assert (msg.arbitration_id, bytes(msg.data)) == (0x321, b"\x09\x08")
        assert served.inbox.get(timeout=T_OK).arbitration_id == 0x321
        assert a.recv(timeout=0.2) is None  # a bus does not echo a frame to its sender
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("host, why", [("0.0.0.0", "not loopback"), ("192.168.1.10", "not "
                                       "loopback"), ("localhost", "not an IP address")])
def test_only_loopback_addresses_are_served(host, why):
    with pytest.raises(ValueError, match=f"socketcand server: bind address '{host}' is {why}"):
        SocketcandServerBus("x", host=host)


def test_ipv6_loopback_is_served():
    try:
        bus = SocketcandServerBus("x", host="::1")
    except OSError as exc:  # no IPv6 on this host
        pytest.skip(f"no ::1 here: {exc}")
    try:
        assert bus.url == f"socketcand://[::1]:{bus.port}"
        with socket.create_connection(("::1", bus.port), timeout=T_OK) as s:
            bus.recv(timeout=0.5)  # accepts and greets
            assert s.recv(16) == b"< hi >"
    finally:
        bus.shutdown()


# -- shared vector -----------------------------------------------------------------------
_WRITER = """
import sys, time
from vfd_hal.shared_vector import SharedVector
v = SharedVector(6, sys.argv[1])
print("attached", flush=True)
k = 0
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    k += 1
    v.write([k, -k, 2 * k, k, k, 3 * k])
    t = time.perf_counter() + 20e-6  # 50 kHz: 50x the F/T sensor's rate, yet readable
    while time.perf_counter() < t:
        pass
v.close()
print(k, flush=True)
"""


def test_a_shared_vector_crosses_processes_whole():
    """A writer in another process stores (k, -k, 2k, k, k, 3k) every 20 µs; every
    copy the reader takes is one whole write (the seqlock), and the sequence only grows."""
    with SharedVector(6) as v:
        name = v.name
        assert v.read() == (0, pytest.approx(np.zeros(6)))
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, v.name, "1.0"],
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "attached"
        last, reads = 0, 0
        while proc.poll() is None:
            seq, w = v.read()
            reads += 1
            assert seq >= last
            last = seq
            if seq:
                k = w[0]
                np.testing.assert_array_equal(w, [k, -k, 2 * k, k, k, 3 * k])
                assert k == seq  # the k-th write is sequence k
        written = int(proc.stdout.read().strip())
        assert proc.wait() == 0 and v.read()[0] == written
        assert reads > 100
    with pytest.raises(FileNotFoundError):
        SharedVector(6, name)  # the owner removed it; the writer did not keep it alive
