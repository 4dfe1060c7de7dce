"""The zenoh transport: a safe session config, key expressions and the `Bus`.

Safety defaults (DESIGN.md "Zenoh defaults"): peer mode; no listener at all unless asked
(one process needs none: zenoh routes between publishers and subscribers of one session
in-process); multicast scouting and gossip are always off, whatever the config says, so
that a session never discovers or announces itself on a network; every endpoint must be
loopback (tcp/127.0.0.1, tcp/[::1], tcp/localhost, unixsock-stream/…) unless the config
says `allow_remote: true`. For several processes the main process listens on
`DEFAULT_ENDPOINT` (tcp/127.0.0.1:7447) and the others connect to it.

Payloads are CDR (`vfd_hal.codec`) with the zenoh encoding ``application/cdr;<type name>``
(so a tool can decode a key it does not know). Our `Header.seq` (ROS 2 headers have none)
and the publishing `Bus`'s origin id travel in a 16-byte attachment ``<q seq><Q origin>``.

Delivery accounting for the lockstep scheduler: zenoh calls subscriber callbacks on its
own threads, after `put()` has returned. Each `put` counts the local subscriptions of the
same `Bus` whose key expression intersects the key; each callback wrapper of that `Bus`
decrements the count after the callback ran, for samples whose attachment carries this
`Bus`'s origin. `pending()` is the count; `wait_delivered()` blocks until it is 0.

Copies: zenoh-python's `ZBytes` exposes no buffer protocol, so `to_bytes()` copies the
payload once; decoding then copies nothing more for images (the array is a view on those
bytes).

zenoh-python 1.x API used: zenoh.Config.insert_json5/get_json, zenoh.open,
Session.declare_publisher/declare_subscriber(callback), Session.liveliness().declare_token,
KeyExpr.intersects, Sample.payload/attachment/encoding (https://zenoh-python.readthedocs.io,
and the package's own __init__.pyi).
"""

from __future__ import annotations

import hashlib
import ipaddress
import itertools
import json
import logging
import re
import socket
import struct
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator

from vfd_hal import codec
from vfd_hal.errors import VfdError
from vfd_hal.validation import FieldError

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_ATTACHMENT = struct.Struct("<qQ")
_bus_ids = itertools.count(1)


# --------------------------------------------------------------------------- keys


def _segment(value: str, what: str) -> str:
    if not value or any(c in value for c in "/*$?#") or value != value.strip():
        raise ValueError(f"{what} {value!r} must be one non-empty key segment "
                         "(no '/', '*', '$', '?', '#', no surrounding spaces)")
    return value


def key(cell: str, device: str, stream: str) -> str:
    """`vfd/<cell>/<device>/<stream>`; `stream` may have several segments (`cmd/twist`)."""
    _segment(cell, "cell")
    _segment(device, "device")
    for part in stream.split("/"):
        _segment(part, "stream segment")
    return f"vfd/{cell}/{device}/{stream}"


def alive_key(cell: str, node: str) -> str:
    """The liveliness token key of a node: `vfd/<cell>/alive/<node>`."""
    return f"vfd/{_segment(cell, 'cell')}/alive/{_segment(node, 'node')}"


# --------------------------------------------------------------------------- config


# zenoh 1.x link protocols (zenoh-link's ALL_SUPPORTED_LINKS): those with <host>:<port>,
# those local to the host, and those that reach another machine whatever their address.
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOST_PROTOCOLS = ("unixsock-stream", "unixpipe")
_LEAVES = {"vsock": "vsock reaches virtual machines (VMADDR_CID_ANY is not loopback)",
           "serial": "a serial line reaches another machine"}
_OTHER_PROTOCOLS = tuple(_LEAVES)
MAX_ENDPOINTS = 16


def check_endpoint(endpoint: str, allow_remote: bool = False) -> str:
    """`endpoint` if it is a well-formed zenoh endpoint this cell may use; else ValueError.

    `<protocol>/<address>[?<metadata>][#<config>]`: the protocol one zenoh knows; for
    tcp/udp/tls/quic/ws the address is `host:port` with a port in 1–65535 and, without
    `allow_remote`, a loopback host (127.0.0.0/8, ::1, or `localhost` when it resolves only
    to those); unixsock-stream and unixpipe name a local path; vsock and serial leave the
    host, so they need `allow_remote`. Multicast addresses are refused always.
    """
    if not isinstance(endpoint, str) or not endpoint or len(endpoint) > 256 or \
            any(c.isspace() or not c.isprintable() for c in endpoint):
        raise ValueError(f"endpoint {endpoint!r} must be 1–256 printable characters, no spaces")
    proto, sep, rest = endpoint.partition("/")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if not sep or not address:
        raise ValueError(f"endpoint {endpoint!r} is not <protocol>/<address> "
                         "(e.g. tcp/127.0.0.1:7447)")
    known = _IP_PROTOCOLS + _HOST_PROTOCOLS + _OTHER_PROTOCOLS
    if proto not in known:
        raise ValueError(f"endpoint {endpoint!r}: unknown protocol {proto!r} "
                         f"(zenoh knows {', '.join(known)})")
    if proto in _HOST_PROTOCOLS:
        return endpoint
    if proto in _OTHER_PROTOCOLS:
        if not allow_remote:
            raise ValueError(f"endpoint {endpoint!r}: {_LEAVES[proto]}; it needs "
                             "`allow_remote: true`")
        return endpoint
    host, colon, port = address.rpartition(":")
    if not colon or not re.fullmatch(r"[0-9]{1,5}", port) or not host:
        raise ValueError(f"endpoint {endpoint!r} has no port: {proto} needs <host>:<port> "
                         "(e.g. tcp/127.0.0.1:7447)")
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"endpoint {endpoint!r}: port {port} is not in 1–65535")
    bracketed = host.startswith("[") and host.endswith("]")
    host = host[1:-1] if bracketed else host
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        ip = None
        if bracketed or not _HOSTNAME.match(host):
            raise ValueError(f"endpoint {endpoint!r}: {host!r} is not an IP address or a "
                             "host name") from None
    else:
        if ip.version == 6 and not bracketed:
            raise ValueError(f"endpoint {endpoint!r}: write an IPv6 address in brackets, "
                             f"e.g. {proto}/[{host}]:{port}")
        if ip.is_multicast:
            raise ValueError(f"endpoint {endpoint!r}: multicast addresses are not allowed")
    if allow_remote:
        return endpoint
    if ip is not None and ip.is_loopback:
        return endpoint
    if ip is None and host.lower() == "localhost" and _resolves_to_loopback(host):
        return endpoint
    why = " (a host name other than localhost may resolve to any host)" if ip is None else ""
    raise ValueError(f"endpoint {endpoint!r} is not loopback{why}; reaching other hosts "
                     "needs `allow_remote: true`")


_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?$")


def _resolves_to_loopback(host: str) -> bool:
    """`localhost` is loopback by RFC 6761, unless /etc/hosts says otherwise."""
    try:
        infos = socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
    except OSError:
        return False
    return bool(infos) and all(
        ipaddress.ip_address(info[4][0].split("%", 1)[0]).is_loopback for info in infos)


class TransportConfig(BaseModel):
    """The `transport:` section of a cell config.

    `listen`/`connect` are zenoh endpoints (`check_endpoint`). There is deliberately no key
    for scouting or gossip: they are always off.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list, max_length=MAX_ENDPOINTS)
    connect: list[str] = Field(default_factory=list, max_length=MAX_ENDPOINTS)
    allow_remote: StrictBool = False

    @model_validator(mode="after")
    def _check_endpoints(self) -> TransportConfig:
        for field in ("listen", "connect"):
            for i, e in enumerate(getattr(self, field)):
                try:
                    check_endpoint(e, self.allow_remote)
                except ValueError as exc:
                    raise FieldError((field, i), str(exc)) from None
        if self.mode == "client" and not self.connect:
            raise FieldError(("connect",), "mode client needs at least one `connect` endpoint")
        return self

    @property
    def endpoints(self) -> list[str]:
        """Where a tool attaching to this cell connects: its listeners, then its connects."""
        return list(dict.fromkeys(self.listen + self.connect))

    @classmethod
    def attaching(cls, endpoints: list[str], allow_remote: bool, what: str) -> TransportConfig:
        """A peer that connects to `endpoints` (`vfd echo`, `view`, `bridge`); a bad endpoint
        is an InputError blamed on `what` (the option or key it came from)."""
        from vfd_hal.errors import InputError

        try:
            return cls(connect=endpoints, allow_remote=allow_remote)
        except ValueError as exc:  # pydantic's ValidationError is a ValueError
            raise InputError(f"{what}: {exc}") from exc

    def zenoh_config(self, *, mode: str | None = None, credential: Any = None,
                     access_control: dict | None = None,
                     lease_ms: int | None = None) -> zenoh.Config:
        """The zenoh config: our endpoints, and scouting/gossip forced off.

        `mode` overrides the config's (the supervisor's session is a `router`);
        `credential` (a `vfd_hal.keys.Credential`) turns on mutual TLS with the cell's CA for
        `tls/` endpoints, both listening and connecting; `access_control` is a zenoh ACL
        (see `vfd_hal.runtime.acl`); `lease_ms` bounds how long a silent link stays up."""
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(mode or self.mode))
        c.insert_json5("listen/endpoints", json.dumps(self.listen))
        c.insert_json5("connect/endpoints", json.dumps(self.connect))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        if credential is not None:
            c.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": str(credential.ca),
                "listen_certificate": str(credential.cert),
                "listen_private_key": str(credential.key),
                "connect_certificate": str(credential.cert),
                "connect_private_key": str(credential.key),
                "enable_mtls": True,
            }))
        if access_control is not None:
            c.insert_json5("access_control", json.dumps(access_control))
        if lease_ms is not None:
            # how long a silent link (a cut cable: no FIN, no RST) takes to be declared dead,
            # and with it every liveliness token that came over it
            c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
            c.insert_json5("transport/link/tx/keep_alive", "4")
        return c


class TransportError(VfdError):
    """A zenoh session cannot be opened (e.g. a client cannot reach its router/peer)."""


def open_session(cfg: TransportConfig | None = None, **secure: Any) -> zenoh.Session:
    """Open a zenoh session with the safe defaults; `TransportError` if zenoh refuses.

    `secure` passes `mode`, `credential` and `access_control` to
    `TransportConfig.zenoh_config`. A peer whose `connect` endpoints are not up yet opens
    anyway and keeps retrying in the background; a client fails at once.
    """
    cfg = cfg or TransportConfig()
    try:
        return zenoh.open(cfg.zenoh_config(**secure))
    except zenoh.ZError as exc:
        raise TransportError(f"cannot open a zenoh {cfg.mode} session (listen {cfg.listen}, "
                             f"connect {cfg.connect}): {exc}") from exc


# --------------------------------------------------------------------------- bus


DROP_REASONS = ("malformed", "wrong_type", "non_finite", "stale", "future", "out_of_order",
                "callback_errors")


@dataclass(slots=True)
class KeyStats:
    """Per received key: messages delivered, and those dropped by reason.

    malformed: the payload does not decode; wrong_type: its encoding names another type
    (or none); non_finite: NaN/Inf in a device stream or command; stale / future: stamped
    more than `max_age_s` before / `max_future_s` after the receiver's clock; out_of_order:
    stamped before the last accepted message on that key; callback_errors: the subscriber
    raised."""

    received: int = 0
    malformed: int = 0
    wrong_type: int = 0
    non_finite: int = 0
    stale: int = 0
    future: int = 0
    out_of_order: int = 0
    callback_errors: int = 0

    def drops(self) -> dict[str, int]:
        return {r: getattr(self, r) for r in DROP_REASONS if getattr(self, r)}

    @property
    def arrived(self) -> int:
        """Every message that reached the subscription, delivered or dropped."""
        return self.received + sum(getattr(self, r) for r in DROP_REASONS)


@dataclass(frozen=True, slots=True)
class StampPolicy:
    """Which stamps a subscription accepts, against the receiving node's clock `now()`."""

    now: Callable[[], float]
    max_age_s: float = 0.25
    max_future_s: float = 0.05


# Wire types that must arrive even on a congested wall-clock link: commands (the laser's,
# the e-stop's), detections and run events. Streams (wrench, pose, joints, images, GLR,
# lines, the controller's twists) may lose a sample under congestion: the next replaces it.
MUST_ARRIVE = frozenset({"vfd_msgs/msg/LaserCommand", "vfd_msgs/msg/DetectionEvent",
                         "vfd_msgs/msg/RunEvent"})


class Publisher:
    """Encodes messages of one type and puts them on one key."""

    def __init__(self, bus: Bus, key_expr: str, msg_type: type | str) -> None:
        self.bus, self.key = bus, key_expr
        self.type_name = codec.type_name(msg_type)
        self._cls = codec.message_class(msg_type)
        self._ke = zenoh.KeyExpr(key_expr)
        must_arrive = self.type_name in MUST_ARRIVE
        self._pub = bus.session.declare_publisher(
            self._ke, encoding=zenoh.Encoding.APPLICATION_CDR.with_schema(self.type_name),
            # lockstep never drops (the barrier counts every message); on the wall clock a
            # congested link drops a stream's sample instead of blocking: its next sample
            # replaces it, and a blocked router would stall every other link behind a dead
            # one (seen: a cut link to another host froze the local nodes' keep-alives).
            # Commands and events are rare and have no next sample: they block, in a
            # priority queue of their own that a congested stream cannot fill.
            congestion_control=(zenoh.CongestionControl.BLOCK if bus.accounting or must_arrive
                                else zenoh.CongestionControl.DROP),
            priority=(zenoh.Priority.INTERACTIVE_HIGH if must_arrive
                      else zenoh.Priority.DEFAULT),
            express=True)  # no batching: latency over throughput
        self.count = 0  # messages put (lets a lockstep peer check it received them all)
        self._local: tuple[int, int] = (-1, 0)  # (the bus's subscription version, matches)

    def _local_matches(self) -> int:
        """Local subscriptions this key reaches (recounted only when they change)."""
        bus = self.bus
        version, n = self._local
        if version != bus._subs_version:
            with bus._cv:
                n = sum(1 for s in bus._subs if s.ke.intersects(self._ke))
                self._local = (bus._subs_version, n)
        return n

    def put(self, msg: Any) -> None:
        if type(msg) is not self._cls:
            raise codec.CodecError(f"{self.key}: publisher of {self.type_name} got "
                                   f"{type(msg).__name__}")
        payload = codec.encode(msg)
        bus = self.bus
        attachment = _ATTACHMENT.pack(msg.header.seq, bus.origin)
        if not bus.accounting:
            self._pub.put(payload, attachment=attachment)
            self.count += 1
            return
        n = self._local_matches()
        bus._expect(n)
        try:
            self._pub.put(payload, attachment=attachment)
        except BaseException:
            bus._delivered(n)
            raise
        self.count += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


def direct_callback(fn: Callable[[zenoh.Sample], Any]) -> zenoh.handlers.Callback:
    """`fn` as a zenoh callback run on the thread that delivers the sample: for a put in
    this session the publisher's own thread, before put returns; for a remote one zenoh's
    receiving thread. zenoh-python's default (indirect) hands each sample to a Python
    thread of its own first: one thread wake-up and one interpreter-lock hand-over per
    delivery, measured as 35 % of a lockstep run's wall time (`vfd bench sim`). Callbacks
    run this way must be short (decode, check, enqueue), as the Bus's are. A Bus uses them
    in lockstep (`Bus(direct_callbacks=...)` chooses).
    (zenoh.handlers.Callback(..., indirect=False), zenoh-python >= 1.4, marked unstable.)"""
    return zenoh.handlers.Callback(fn, indirect=False)


class _Fanout:
    """One zenoh subscriber per key expression of a Bus, shared by every subscription on it.

    zenoh calls Python once per zenoh subscriber, and that call is the expensive part of a
    local delivery (measured here: a put reaching one subscriber 12 µs, four subscribers on
    the same key 160 µs). So the Bus declares one per key expression, checks and decodes
    each sample once per message type and hands the same decoded message to each of its
    subscriptions (read-only by convention: nodes copy what they keep changing).
    """

    def __init__(self, bus: Bus, key_expr: str) -> None:
        self.bus, self.key = bus, key_expr
        self.subs: tuple[Subscription, ...] = ()  # replaced, never mutated: no lock to read
        self._sub = bus.session.declare_subscriber(
            zenoh.KeyExpr(key_expr),
            direct_callback(self._on_sample) if bus.direct else self._on_sample)

    def _check(self, sub: Subscription, sample: zenoh.Sample, k: str, cache: dict):
        """The decoded message for `sub`'s type, or (reason, detail) to drop it."""
        name = sub.type_name
        if name in cache:
            return cache[name]
        enc = sample.encoding
        if enc != sub._encoding_obj and str(enc) != sub._encoding:
            # the type travels in the encoding: a Twist payload (same layout as a Wrench)
            # on a wrench key is not a wrench
            out = ("wrong_type", f"encoding {str(enc)!r}, expected {sub._encoding!r}")
        else:
            if "payload" not in cache:
                cache["payload"] = sample.payload.to_bytes()
            try:
                msg, bad = codec.decode_checked(name, cache["payload"])
            except codec.CodecError as exc:
                out = ("malformed", str(exc))
            else:
                out = ("non_finite", f"NaN/Inf in {', '.join(bad)}") if bad else msg
        cache[name] = out
        return out

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a zenoh thread: nothing may escape from here.
        bus = self.bus
        subs = self.subs
        local, seq = False, 0
        try:
            k = str(sample.key_expr)
            att = sample.attachment
            if att is not None:
                raw = att.to_bytes()
                if len(raw) == _ATTACHMENT.size:
                    seq, origin = _ATTACHMENT.unpack(raw)
                    local = origin == bus.origin
        except Exception:  # noqa: BLE001 - a bug here: log, never raise into zenoh
            log.exception("%s: subscription wrapper failed", self.key)
            return
        cache: dict = {}
        for sub in subs:
            try:
                sub._deliver(sample, k, seq, self, cache)
            except Exception:  # noqa: BLE001 - never raise into zenoh
                log.exception("%s: subscription wrapper failed", self.key)
            finally:
                if local and bus.accounting:
                    bus._delivered(1)

    def undeclare(self) -> None:
        self._sub.undeclare()


class Subscription:
    """A decoded subscription; `undeclare()` stops it."""

    def __init__(self, bus: Bus, key_expr: str, msg_type: type | str | None,
                 callback: Callable[[Any], None], stamps: StampPolicy | None = None) -> None:
        self.bus, self.key = bus, key_expr
        self.type_name = codec.type_name(msg_type) if msg_type is not None else None
        self._encoding = (f"application/cdr;{self.type_name}" if self.type_name is not None
                          else None)
        self._encoding_obj = (zenoh.Encoding(self._encoding) if self._encoding is not None
                              else None)
        self.callback = callback
        self.stamps = stamps
        self._last_stamp: dict[str, float] = {}
        self.ke = zenoh.KeyExpr(key_expr)
        self._warned: set[tuple[str, str]] = set()

    def _drop(self, k: str, reason: str, detail: str) -> None:
        self.bus._count(k, reason)
        self._warn_once(k, reason, f"{k}: dropping a message ({reason}: {detail}); further "
                        "ones are only counted")

    def _deliver(self, sample: zenoh.Sample, k: str, seq: int, fanout: _Fanout,
                 cache: dict) -> None:
        bus = self.bus
        if self.type_name is None:  # raw: any payload (e.g. the e-stop)
            bus._count(k, "received")
            self.callback(sample)
            return
        msg = fanout._check(self, sample, k, cache)
        if isinstance(msg, tuple):
            self._drop(k, *msg)
            return
        if self.stamps is not None and not self._stamp_ok(k, msg.header.stamp):
            return
        msg.header.seq = seq
        bus._received(k)
        try:
            self.callback(msg)
        except Exception:  # noqa: BLE001 - a node's callback: count, log once
            bus._count(k, "callback_errors")
            if ("error", k) not in self._warned:
                self._warned.add(("error", k))
                log.exception("%s: subscriber callback raised; further errors are "
                              "only counted", k)

    def _stamp_ok(self, k: str, stamp: float) -> bool:
        pol = self.stamps
        now = pol.now()
        if stamp < now - pol.max_age_s:
            self._drop(k, "stale", f"stamped {now - stamp:.3f} s before now")
            return False
        if stamp > now + pol.max_future_s:
            self._drop(k, "future", f"stamped {stamp - now:.3f} s after now")
            return False
        last = self._last_stamp.get(k)
        if last is not None and stamp < last:
            self._drop(k, "out_of_order", f"stamped {last - stamp:.6f} s before the last one")
            return False
        self._last_stamp[k] = stamp
        return True

    def _warn_once(self, k: str, what: str, message: str) -> None:
        if (what, k) not in self._warned:
            self._warned.add((what, k))
            log.warning(message)

    def undeclare(self) -> None:
        self.bus._forget(self)


_OPEN_BUSES: weakref.WeakSet = weakref.WeakSet()


def close_open_buses() -> None:
    for bus in list(_OPEN_BUSES):
        try:
            bus.close()
        except Exception:  # noqa: BLE001 - shutting down: close what can be closed
            pass


# A session still open at interpreter exit keeps zenoh's (non-daemon) callback threads alive,
# and Python joins those before it runs atexit handlers: the process would never exit. This
# hook runs before that join (it is what concurrent.futures uses for the same reason).
threading._register_atexit(close_open_buses)


class Bus:
    """One zenoh session with typed publishers/subscribers and delivery accounting.

    `Bus(cfg)` opens (and owns) a session; `Bus(session=s)` wraps an existing one.
    """

    def __init__(self, cfg: TransportConfig | None = None, *, cell: str = "cell1",
                 session: zenoh.Session | None = None, accounting: bool = True,
                 direct_callbacks: bool | None = None, **secure: Any) -> None:
        self.cell = _segment(cell, "cell")
        self._owns = session is None
        self.session = open_session(cfg, **secure) if session is None else session
        # Unique per Bus, across processes: the session id is random per session.
        zid = str(self.session.info.zid()).encode()
        digest = hashlib.blake2b(zid + str(next(_bus_ids)).encode(), digest_size=8).digest()
        self.origin = int.from_bytes(digest, "little")
        self._subs: list[Subscription] = []
        self._fanouts: dict[str, _Fanout] = {}
        self._subs_version = 0
        # the lockstep barrier's delivery accounting; wall-clock runs need none of it
        self.accounting = accounting
        # direct callbacks (see direct_callback) by default in lockstep, where a step's puts
        # are delivered before the barrier anyway; on the wall clock zenoh's threaded
        # callbacks, the configuration the node processes were verified with under load
        self.direct = accounting if direct_callbacks is None else bool(direct_callbacks)
        self._stats: dict[str, KeyStats] = {}
        self._pending = 0
        self._cv = threading.Condition()
        self._declare_lock = threading.Lock()  # zenoh (un)declarations; callbacks never take it
        self._stats_lock = threading.Lock()
        self._tokens: dict[str, Any] = {}
        self.publishers: list[Publisher] = []
        _OPEN_BUSES.add(self)  # closed at interpreter exit if the owner forgets

    # -- accounting (called by Publisher / Subscription)
    def _expect(self, n: int) -> None:
        if n:
            with self._cv:
                self._pending += n

    def _delivered(self, n: int) -> None:
        if n:
            with self._cv:
                self._pending -= n
                if self._pending <= 0:
                    self._cv.notify_all()

    def _count(self, k: str, what: str) -> None:
        # Callbacks may run on several zenoh threads at once.
        with self._stats_lock:
            st = self._stats.get(k)
            if st is None:
                st = self._stats[k] = KeyStats()
            setattr(st, what, getattr(st, what) + 1)

    def _received(self, k: str) -> None:
        with self._stats_lock:
            st = self._stats.get(k)
            if st is None:
                st = self._stats[k] = KeyStats()
            st.received += 1

    def _forget(self, sub: Subscription) -> None:
        with self._declare_lock:
            gone = None
            with self._cv:
                if sub in self._subs:
                    self._subs.remove(sub)
                    self._subs_version += 1
                fan = self._fanouts.get(sub.key)
                if fan is not None:
                    fan.subs = tuple(s for s in fan.subs if s is not sub)
                    if not fan.subs:
                        gone = self._fanouts.pop(sub.key)
            if gone is not None:
                gone.undeclare()  # outside _cv, which a callback delivering may be waiting for

    # -- public API
    def key(self, device: str, stream: str) -> str:
        return key(self.cell, device, stream)

    def publisher(self, key_expr: str, msg_type: type | str) -> Publisher:
        """A publisher of `msg_type` (class or wire type name) on a concrete key."""
        pub = Publisher(self, key_expr, msg_type)
        self.publishers.append(pub)
        return pub

    def subscribe(self, key_expr: str, msg_type: type | str | None,
                  callback: Callable[[Any], None], *,
                  stamps: StampPolicy | None = None) -> Subscription:
        """Call `callback(msg)` for each message on `key_expr` (wildcards allowed).

        Bad input is data, not a fault: a payload whose encoding names another type, that
        does not decode, that carries NaN/Inf in a device stream or command, or (with
        `stamps`) whose stamp is stale, in the future or older than the last one on its key
        is dropped, counted per key and reason (`stats()`, `dropped()`) and logged once;
        exceptions from `callback` likewise. None of it ever reaches zenoh or the node.
        `msg_type=None` subscribes raw: `callback(sample)` for any payload.
        """
        sub = Subscription(self, key_expr, msg_type, callback, stamps)
        # zenoh declares outside _cv: a callback that another thread's put is running (and
        # that zenoh may hold its routing tables for) can be waiting for _cv
        with self._declare_lock:
            fan = self._fanouts.get(key_expr)
            if fan is None:
                fan = _Fanout(self, key_expr)
            with self._cv:
                self._fanouts[key_expr] = fan
                self._subs.append(sub)
                self._subs_version += 1
                fan.subs = fan.subs + (sub,)
        return sub

    def declare_alive(self, node: str) -> Any:
        """Declare the liveliness token `vfd/<cell>/alive/<node>` (held until close)."""
        k = alive_key(self.cell, node)
        if k not in self._tokens:
            self._tokens[k] = self.session.liveliness().declare_token(k)
        return self._tokens[k]

    def token_alive(self, key_expr: str, timeout_s: float = 1.0) -> bool:
        """Whether a liveliness token on `key_expr` exists now (a liveliness query).

        A token's DELETE alone is not proof that its owner went: when a router loses one
        face it may undeclare and redeclare the tokens it forwards to its other faces (seen
        with zenoh 1.10 when a link to another host is cut), so watchers confirm with this.
        """
        try:
            replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
            return any(r.ok is not None for r in replies)
        except Exception:  # noqa: BLE001 - a closing session: nothing is alive for us
            return False

    def pending(self) -> int:
        """Messages put by this Bus and not yet handled by its own subscriptions."""
        with self._cv:
            return self._pending

    def wait_delivered(self, timeout_s: float) -> bool:
        """Block until `pending()` is 0; False if `timeout_s` passed first.

        Sleeps on a condition variable: spinning (even yielding the GIL with sleep(0))
        measured 3-4x slower, because it fights the zenoh callback thread for the GIL.
        """
        with self._cv:
            return self._cv.wait_for(lambda: self._pending <= 0, timeout=timeout_s)

    def stats(self) -> dict[str, KeyStats]:
        """Per received key: a snapshot of its `KeyStats`."""
        import copy

        with self._stats_lock:
            return {k: copy.copy(s) for k, s in self._stats.items()}

    def dropped(self) -> dict[str, dict[str, int]]:
        """Per key with drops: the count of each reason (summary.json `dropped_payloads`)."""
        return {k: d for k, s in sorted(self.stats().items()) if (d := s.drops())}

    def close(self) -> None:
        _OPEN_BUSES.discard(self)
        for tok in self._tokens.values():
            tok.undeclare()
        self._tokens.clear()
        for sub in list(self._subs):
            sub.undeclare()
        if self._owns and not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
