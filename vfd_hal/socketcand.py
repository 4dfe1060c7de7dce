"""A socketcand server as a python-can bus: a CAN emulator's side of a loopback TCP link.

`SocketcandServerBus` is a `can.BusABC`: a `vfd_hal.emulation.CanEmulator` opens it as its
bus and serves, from its own process, drivers that open python-can's client interface
`socketcand` (`can.Bus(interface="socketcand", host=..., port=..., channel=...)`). Frames a
client sends come out of `recv()`; `send()` writes a frame to every client in RAW mode. It
exists because this project's emulators need a CAN bus between two processes on one host
without a kernel vcan device (python-can's `virtual` bus is one process only, and
`udp_multicast` leaves the loopback interface): no maintained Python socketcand *server*
is published (PyPI has the client in python-can, no server), so the few commands below are
written here.

The protocol is the socketcand daemon's (linux-can/socketcand, doc/protocol.md and the
states in src/state_nobus.c, src/state_raw.c), restricted to what a RAW-mode client uses;
what python-can's client sends and parses (python-can 4.6, can/interfaces/socketcand/
socketcand.py) was checked line by line:

* On connect the server says ``< hi >``. python-can compares the first `recv()` with it
  exactly, so nothing else may be sent before the client speaks.
* ``< open CHANNEL >`` → ``< ok >`` (mode BCM) if CHANNEL is this bus' channel, else
  ``< error could not open bus >`` and the connection is closed (as socketcand does).
* ``< rawmode >`` → ``< ok >`` (mode RAW); ``< bcmmode >`` → ``< ok >`` back to BCM.
  ``< echo >`` is echoed. BCM's cyclic jobs and subscriptions (add/update/delete/filter/
  subscribe) are not offered: they and every other command get ``< error unknown command >``.
* ``< send ID DLC B0 B1 … >`` (BCM and RAW): ID hex, 8 digits = extended (socketcand's
  rule), DLC 0–8, data bytes in hex. A malformed send is dropped and counted (`malformed`,
  `last_malformed`), as socketcand only logs its "Syntax error in send command".
* To a RAW client: ``< frame ID SECS.USECS DATA >`` with ID as 3 (standard) or 8 (extended)
  upper-case hex digits — python-can decides standard/extended by that length — and DATA
  upper-case hex without spaces (socketcand's format: an empty frame is ``< frame 123
  1.000000  >``, two spaces, which python-can's parser needs); an error frame is
  ``< error CLASS SECS.USECS >`` (python-can turns it into an error frame); a remote frame
  is not sent (socketcand does not either).
* A frame one client sends goes to the other RAW clients too (a bus), never back to it.

Loopback only: the bind address must be a literal loopback address (127.0.0.0/8 or ::1;
python-can's client connects over IPv4 only, so use 127.0.0.1 for it). Sockets are
TCP_NODELAY (a reply of two frames must not wait for the client's delayed ACK). A client
that does not read for `send_timeout_s` is disconnected, so it cannot stall the emulator.

One thread serves: `recv()` accepts connections and reads commands itself (no helper
thread), and `send()` may be called from any thread (one lock per write). Frames that the
serving thread itself sends (an emulator's replies, sent from its handler between two
`recv()` calls) are written together when it calls `recv()` again, in one TCP segment: a
reply of two frames then wakes the client once, not twice. Frames sent from any other
thread are written at once.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections import deque

import can

from vfd_hal.emulation import check_loopback

log = logging.getLogger(__name__)

NO_BUS, BCM, RAW = "no-bus", "bcm", "raw"
_MAX_COMMAND = 4096  # bytes of an unterminated command before the client is cut off


class _Client:
    def __init__(self, sock: socket.socket, peer) -> None:
        self.sock, self.peer = sock, peer
        self.state = NO_BUS
        self.buf = b""
        self.lock = threading.Lock()


class SocketcandServerBus(can.BusABC):
    """A CAN bus served to socketcand clients on `host`:`port` (0: a free port).

    `channel` is the bus name clients must open. `port` and `url` (``socketcand://HOST:PORT``)
    tell where it listens once constructed.
    """

    def __init__(self, channel: str = "vcan0", host: str = "127.0.0.1", port: int = 0, *,
                 max_clients: int = 8, send_timeout_s: float = 1.0, **kwargs) -> None:
        check_loopback(host, "socketcand server: bind address")
        if not channel or len(channel) > 16 or any(c.isspace() or c in "<>" for c in channel):
            # socketcand: "canbus may be at maximum 16 characters long"
            raise ValueError(f"socketcand server: channel {channel!r} must be 1-16 characters "
                             f"without spaces or '<' '>'")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
            self._listener.listen(max_clients)
        except OSError:
            self._listener.close()
            raise
        self._listener.setblocking(False)
        self.host, self.port = host, self._listener.getsockname()[1]
        self.max_clients, self.send_timeout_s = max_clients, send_timeout_s
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._clients: dict[socket.socket, _Client] = {}
        self._clients_lock = threading.Lock()
        self._inbox: deque[can.Message] = deque()
        self._serving: int | None = None  # ident of the thread that last called recv()
        self._outbox: list[str] = []  # the serving thread's frames, written at its next recv
        self.malformed = 0  # `< send >` commands dropped as malformed
        self.last_malformed = ""
        self.channel_info = f"socketcand server {channel} on {self.url}"
        super().__init__(channel=channel, **kwargs)
        self.channel = channel

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"socketcand://{host}:{self.port}"

    @property
    def clients(self) -> int:
        """Connected clients (any mode)."""
        with self._clients_lock:
            return len(self._clients)

    # -- python-can bus --------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._serving = threading.get_ident()
        self._flush()
        end = None if timeout is None else time.monotonic() + timeout
        while not self._inbox:
            remaining = None if end is None else max(0.0, end - time.monotonic())
            events = self._sel.select(remaining)
            for key, _ in events:
                if key.data is None:
                    self._accept()
                else:
                    self._read(key.data)
            if not events and remaining is not None and remaining <= 0.0:
                return None, False
        return self._inbox.popleft(), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Write `msg` to every client in RAW mode (none connected: the frame is lost, as on
        a bus with no other node)."""
        line = format_frame(msg)
        if line is None:
            return
        if threading.get_ident() == self._serving:
            self._outbox.append(line)  # written at this thread's next recv() (see above)
            return
        self._broadcast(line)

    def flush(self) -> None:
        """Write what the serving thread sent since its last `recv()` (for a serving thread
        that stops receiving; `recv()` and `shutdown()` do it by themselves)."""
        if threading.get_ident() == self._serving:
            self._flush()

    def _flush(self) -> None:
        if self._outbox:
            lines, self._outbox = "".join(self._outbox), []
            self._broadcast(lines)

    def _broadcast(self, text: str) -> None:
        with self._clients_lock:
            targets = [c for c in self._clients.values() if c.state == RAW]
        for client in targets:
            self._write(client, text)

    def shutdown(self) -> None:
        self._flush()
        with self._clients_lock:
            clients = list(self._clients.values())
        for client in clients:
            self._drop(client)
        try:
            self._sel.unregister(self._listener)
        except (KeyError, ValueError):
            pass
        self._listener.close()
        self._sel.close()
        super().shutdown()

    # -- connections -----------------------------------------------------------------------
    def _accept(self) -> None:
        try:
            sock, peer = self._listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(self.send_timeout_s)
        client = _Client(sock, peer)
        with self._clients_lock:
            full = len(self._clients) >= self.max_clients
            if not full:
                self._clients[sock] = client
        if full:
            log.warning("socketcand server %s: refusing %s, %d clients already", self.url,
                        peer, self.max_clients)
            sock.close()
            return
        self._sel.register(sock, selectors.EVENT_READ, client)
        self._write(client, "< hi >")

    def _drop(self, client: _Client) -> None:
        with self._clients_lock:
            if self._clients.pop(client.sock, None) is None:
                return
        try:
            self._sel.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()

    def _write(self, client: _Client, line: str) -> None:
        try:
            with client.lock:
                client.sock.sendall(line.encode("ascii"))
        except OSError as exc:  # gone, or not reading for send_timeout_s
            log.info("socketcand server %s: dropping client %s (%s)", self.url, client.peer,
                     exc)
            self._drop(client)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except OSError:
            data = b""
        if not data:  # the client closed
            self._drop(client)
            return
        client.buf += data
        while client.sock in self._clients:
            start = client.buf.find(b"<")
            if start < 0:
                client.buf = b""
                return
            end = client.buf.find(b">", start)
            if end < 0:
                client.buf = client.buf[start:]
                if len(client.buf) > _MAX_COMMAND:
                    log.warning("socketcand server %s: %s sent %d bytes without '>'",
                                self.url, client.peer, len(client.buf))
                    self._drop(client)
                return
            command = client.buf[start + 1:end].decode("ascii", "replace")
            client.buf = client.buf[end + 1:]
            self._command(client, command.split())

    def _command(self, client: _Client, words: list[str]) -> None:
        op = words[0] if words else ""
        if client.state == NO_BUS:
            if op == "open" and len(words) == 2:
                if words[1] == self.channel:
                    client.state = BCM
                    self._write(client, "< ok >")
                else:
                    self._write(client, "< error could not open bus >")
                    self._drop(client)
                return
        elif op == "rawmode" and client.state != RAW or op == "bcmmode" and client.state != BCM:
            client.state = RAW if op == "rawmode" else BCM
            self._write(client, "< ok >")
            return
        elif op == "echo" and len(words) == 1:
            self._write(client, "< echo >")
            return
        elif op == "send":
            msg = parse_send(words)
            if msg is None:
                self.malformed += 1
                self.last_malformed = "< " + " ".join(words) + " >"
                log.debug("socketcand server %s: malformed %s", self.url, self.last_malformed)
                return
            self._inbox.append(msg)
            line = format_frame(msg)
            with self._clients_lock:
                others = [c for c in self._clients.values() if c.state == RAW and c is not client]
            for other in others:
                self._write(other, line)
            return
        self._write(client, "< error unknown command >")


def parse_send(words: list[str]) -> can.Message | None:
    """The frame of a ``< send ID DLC B… >`` command split into words; None if malformed."""
    if len(words) < 3:
        return None
    try:
        can_id, dlc = int(words[1], 16), int(words[2], 10)
        data = bytes(int(b, 16) for b in words[3:])
    except ValueError:  # not hex / decimal, or a byte > 0xFF
        return None
    extended = len(words[1]) == 8
    if dlc > 8 or len(data) != dlc or can_id > (0x1FFFFFFF if extended else 0x7FF):
        return None
    return can.Message(timestamp=time.time(), arbitration_id=can_id, is_extended_id=extended,
                       data=data, dlc=dlc, is_rx=True)


def format_frame(msg: can.Message) -> str | None:
    """The line a RAW client receives for `msg` (None for a remote frame: not sent)."""
    secs, usecs = divmod(round((msg.timestamp or time.time()) * 1e6), 1_000_000)
    stamp = f"{secs}.{usecs:06d}"
    if msg.is_error_frame:
        return f"< error {msg.arbitration_id & 0x1FFFFFFF:03X} {stamp} >"
    if msg.is_remote_frame:
        return None
    ident = (f"{msg.arbitration_id & 0x1FFFFFFF:08X}" if msg.is_extended_id
             else f"{msg.arbitration_id & 0x7FF:03X}")
    return f"< frame {ident} {stamp} {bytes(msg.data[:msg.dlc]).hex().upper()} >"
