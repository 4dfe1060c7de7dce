"""The two links to a PA-10 controller: raw ARCNET on Linux, or one UDP datagram per frame.

Both carry the same bytes: the frame a Linux ARCNET packet socket hands over, i.e. the
4-byte ARCNET hard header and the payload (see protocol.py and its sources).

`open_link("arcnet://arc0")` opens an AF_PACKET socket on the ARCNET interface, the way the
mhipa10arc driver does (packet socket, ETH_P_ALL, bound to the device; arcnetio.cpp). It has
not been run against hardware here: no ARCNET card is attached. Its receive path is tested
with a stand-in socket. It keeps only frames whose source byte is the controller's node ID
and whose destination is the host's (`controller_id`, `host_id`); frames our own socket
sends come back to ETH_P_ALL listeners marked PACKET_OUTGOING and are skipped.

`open_link("udp://127.0.0.1:PORT")` sends each frame as one datagram on a *connected* UDP
socket, so the kernel delivers only datagrams from the controller's address and port. It is
for the emulator, tests and remote set-ups (a gateway next to the controller). Any address
that is not loopback needs `allow_remote=True`.

Both links bound their work per call: `recv` ends at its deadline whatever arrives, and
`drain` drops at most `DRAIN_MAX` queued frames, so a flood cannot stretch the 2 ms command
cycle without limit.
"""

from __future__ import annotations

import ipaddress
import select
import socket
import time
from urllib.parse import urlparse

from vfd_drivers.pa10.protocol import CONTROLLER_ID, HOST_ID
from vfd_hal.errors import DeviceFault

ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4
DRAIN_MAX = 32  # frames dropped at most per drain() call
RECV_SIZE = 4096


class Link:
    """Send one frame; receive one frame with a timeout (None on timeout)."""

    description = ""

    def send(self, frame: bytes) -> None:
        raise NotImplementedError

    def recv(self, timeout: float) -> bytes | None:
        raise NotImplementedError

    def drain(self, max_frames: int = DRAIN_MAX) -> int:
        """Drop up to `max_frames` frames already queued (stale replies); returns how many."""
        n = 0
        while n < max_frames and self.recv(0.0) is not None:
            n += 1
        return n

    def close(self) -> None:
        raise NotImplementedError


class _SocketLink(Link):
    """A non-blocking datagram socket: one frame per datagram, receive with a timeout."""

    sock: socket.socket

    def _send(self, frame: bytes) -> None:
        raise NotImplementedError

    def _accept(self, data: bytes, addr) -> bool:
        """Whether a datagram is a frame from the controller."""
        raise NotImplementedError

    def send(self, frame: bytes) -> None:
        try:
            self._send(frame)
        except OSError as exc:
            raise DeviceFault(f"PA-10 link {self.description}: send failed: {exc}") from exc

    def recv(self, timeout: float) -> bytes | None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                data, addr = self.sock.recvfrom(RECV_SIZE)
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                select.select([self.sock], [], [], remaining)
                continue
            except ConnectionRefusedError:  # ICMP port unreachable from an earlier send
                if deadline - time.monotonic() <= 0:
                    return None
                continue
            except OSError as exc:
                raise DeviceFault(f"PA-10 link {self.description}: receive failed: {exc}") from exc
            if self._accept(data, addr):
                return data
            if deadline - time.monotonic() <= 0:
                return None  # a stream of foreign frames cannot hold us past the deadline

    def close(self) -> None:
        self.sock.close()


class UdpLink(_SocketLink):
    def __init__(self, host: str, port: int, *, allow_remote: bool = False) -> None:
        try:
            addr = ipaddress.ip_address(socket.gethostbyname(host))
        except (OSError, ValueError) as exc:
            raise DeviceFault(
                f"PA-10 link udp://{host}:{port}: cannot resolve {host!r}: {exc}") from exc
        if not addr.is_loopback and not allow_remote:
            raise DeviceFault(f"PA-10 link udp://{host}:{port} is not a loopback address; set "
                              "allow_remote: true to reach another host")
        self.peer = (str(addr), port)
        self.description = f"udp://{addr}:{port}"
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(("127.0.0.1" if addr.is_loopback else "0.0.0.0", 0))
            self.sock.connect(self.peer)  # the kernel drops datagrams from anyone else
        except OSError as exc:
            self.sock.close()
            raise DeviceFault(f"PA-10 link {self.description}: cannot open: {exc}") from exc
        self.sock.setblocking(False)
        self.local = self.sock.getsockname()

    def _send(self, frame: bytes) -> None:
        self.sock.send(frame)

    def _accept(self, data: bytes, addr) -> bool:
        return addr[:2] == self.peer


class ArcnetLink(_SocketLink):
    """Raw ARCNET frames through a Linux packet socket (`sock` only for tests)."""

    def __init__(self, interface: str, *, controller_id: int = CONTROLLER_ID,
                 host_id: int = HOST_ID, sock: socket.socket | None = None) -> None:
        self.description = f"arcnet://{interface}"
        self.interface = interface
        self.controller_id, self.host_id = controller_id, host_id
        if sock is None:
            if not hasattr(socket, "AF_PACKET"):
                raise DeviceFault("PA-10 link arcnet:// needs Linux packet sockets (AF_PACKET)")
            try:
                sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW,
                                     socket.htons(ETH_P_ALL))
                sock.bind((interface, ETH_P_ALL))
            except PermissionError as exc:
                raise DeviceFault(f"PA-10 link {self.description}: raw sockets need "
                                  f"CAP_NET_RAW (run as root or setcap): {exc}") from exc
            except OSError as exc:
                raise DeviceFault(f"PA-10 link {self.description}: cannot open the ARCNET "
                                  f"interface: {exc}") from exc
        self.sock = sock
        self.sock.setblocking(False)

    def _send(self, frame: bytes) -> None:
        self.sock.send(frame)

    def _accept(self, data: bytes, addr) -> bool:
        # our own transmissions come back to ETH_P_ALL listeners: skip them
        if isinstance(addr, tuple) and len(addr) > 2 and addr[2] == PACKET_OUTGOING:
            return False
        # only the controller's frames to us (hard header: source, destination)
        return len(data) >= 2 and data[0] == self.controller_id and data[1] == self.host_id


def open_link(url: str, *, allow_remote: bool = False, controller_id: int = CONTROLLER_ID,
              host_id: int = HOST_ID) -> Link:
    """Open `arcnet://IFACE` or `udp://HOST:PORT`."""
    u = urlparse(url)
    if u.scheme == "udp":
        if not u.hostname or u.port is None:
            raise DeviceFault(f"PA-10 link {url!r}: expected udp://HOST:PORT")
        return UdpLink(u.hostname, u.port, allow_remote=allow_remote)
    if u.scheme == "arcnet":
        iface = u.netloc or u.path.lstrip("/")
        if not iface:
            raise DeviceFault(f"PA-10 link {url!r}: expected arcnet://INTERFACE, e.g. arc0")
        return ArcnetLink(iface, controller_id=controller_id, host_id=host_id)
    raise DeviceFault(f"PA-10 link {url!r}: scheme must be arcnet:// or udp://")
