"""`vfd echo KEY`: print decoded messages on a key expression and their rate.

The message type comes from the sample's zenoh encoding (``application/cdr;<type>``, as
every `vfd_hal.transport.Publisher` sets it), else from the stream name in the key
(`STREAM_TYPES`). Wildcards are allowed (``vfd/cell1/**``). By default it joins a run
over tcp/127.0.0.1:7447 (`vfd_hal.transport.DEFAULT_ENDPOINT`); `--config` connects to
the endpoints of that cell config instead, `--connect` to the given ones.
"""

from __future__ import annotations

import argparse
import queue
import sys
import time
from collections import Counter
from typing import Any

import numpy as np
import zenoh

from vfd_hal import codec
from vfd_hal.errors import InputError
from vfd_hal.messages import CameraInfo, DetectionEvent, GlrSample, LineObservation
from vfd_hal.transport import DEFAULT_ENDPOINT, TransportConfig, open_session
from vfd_hal.types import Image, JointState, LaserCommand, LaserState, Pose, Twist, Wrench

#: `<device>/<stream>` (the key after `vfd/<cell>/`) → message class.
STREAM_TYPES: dict[str, type] = {
    "ft/wrench": Wrench,
    "arm/state": JointState,
    "arm/pose": Pose,
    "arm/cmd/twist": Twist,
    "camera/image": Image,
    "camera/info": CameraInfo,
    "laser/cmd": LaserCommand,
    "laser/state": LaserState,
    "detector/glr": GlrSample,
    "detector/line": LineObservation,
    "detector/event": DetectionEvent,
}


def add_parser(sub) -> None:
    p = sub.add_parser("echo", help="print decoded messages on a zenoh key and their rate",
                       description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("key", metavar="KEY", help="key expression, e.g. vfd/cell1/ft/wrench or "
                   "vfd/cell1/**")
    p.add_argument("--config", metavar="CONFIG", help="cell config: connect to its endpoints")
    p.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help=f"zenoh endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow non-loopback endpoints (an explicit choice)")
    p.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.set_defaults(func=run)


def type_for(key_expr: str, encoding: str) -> type | None:
    """The message class of a sample: from its encoding schema, else its stream name."""
    _, sep, schema = encoding.partition(";")
    if sep and schema in codec.MESSAGE_TYPES:
        return codec.MESSAGE_TYPES[schema]
    parts = key_expr.split("/")
    if len(parts) >= 4 and parts[0] == "vfd":
        return STREAM_TYPES.get("/".join(parts[2:]))
    return None


def _v(a: np.ndarray) -> str:
    return "[" + " ".join(f"{x:.4g}" for x in a) + "]"


def summary(msg: Any) -> str:
    """One line describing a message (an image's summary, not its pixels)."""
    h = msg.header
    head = f"seq={h.seq} t={h.stamp:.6f}" + (f" frame={h.frame_id}" if h.frame_id else "")
    if isinstance(msg, Wrench):
        body = f"force={_v(msg.force)} torque={_v(msg.torque)}"
    elif isinstance(msg, Twist):
        body = f"linear={_v(msg.linear)} angular={_v(msg.angular)}"
    elif isinstance(msg, Pose):
        body = f"position={_v(msg.position)} orientation={_v(msg.orientation)}"
    elif isinstance(msg, JointState):
        body = f"{len(msg.name)} joints position={_v(msg.position)}"
    elif isinstance(msg, Image):
        d = msg.data
        peak = int(d.max()) if d.size else 0
        body = (f"{msg.width}x{msg.height} {msg.encoding} {d.nbytes} B "
                f"mean={float(d.mean()) if d.size else 0.0:.1f} max={peak}")
    elif isinstance(msg, CameraInfo):
        k = msg.intrinsics
        body = f"{k.width}x{k.height} fx={k.fx:.2f} fy={k.fy:.2f} cx={k.cx:.2f} cy={k.cy:.2f}"
    elif isinstance(msg, LaserState | LaserCommand):
        body = f"on={msg.on}"
    elif isinstance(msg, GlrSample):
        body = (f"glr={msg.glr:.4g} threshold={msg.threshold:.4g} alarm={msg.alarm} "
                f"jump={_v(msg.jump)} jump_time={msg.jump_time:.6f}")
    elif isinstance(msg, LineObservation):
        body = (f"{msg.kind} valid={msg.valid} p1={_v(msg.p1)} p2={_v(msg.p2)} "
                f"residual={msg.residual_px:.3g}px")
    elif isinstance(msg, DetectionEvent):
        body = (f"{msg.kind} t={msg.t_s:.6f} glr={msg.glr:.4g} position={_v(msg.position)} "
                f"distance={msg.distance_px:.3g}px")
    else:
        body = repr(msg)
    return f"{head} {body}"


def transport_for(args: argparse.Namespace) -> TransportConfig:
    """Peer, no listener, connecting to --connect, the config's endpoints, or the default."""
    allow_remote = args.allow_remote
    if args.connect:
        endpoints = list(args.connect)
    elif args.config:
        from vfd_hal.config import load_config

        t = load_config(args.config, load_backends=False).model.transport
        endpoints = t.endpoints or [DEFAULT_ENDPOINT]
        allow_remote = allow_remote or t.allow_remote
    else:
        endpoints = [DEFAULT_ENDPOINT]
    return TransportConfig.attaching(endpoints, allow_remote, "--connect")


def run(args: argparse.Namespace) -> int:
    try:
        ke = zenoh.KeyExpr(args.key)
    except zenoh.ZError as exc:
        raise InputError(f"KEY {args.key!r} is not a valid key expression: {exc}") from exc
    cfg = transport_for(args)
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(sample: zenoh.Sample) -> None:
        # Zenoh's thread: hand the raw sample over, decode and print on the main thread.
        try:
            att = sample.attachment
            inbox.put((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes(),
                       att.to_bytes() if att is not None else None))
        except Exception as exc:  # never raise into zenoh
            inbox.put(("?", "", b"", repr(exc).encode()))

    session = open_session(cfg)
    total, malformed = 0, 0
    window: Counter[str] = Counter()
    t0 = t_rate = time.monotonic()
    try:
        sub = session.declare_subscriber(ke, on_sample)
        print(f"# listening on {args.key} via {', '.join(cfg.connect)} (Ctrl-C to stop)",
              file=sys.stderr)
        while True:
            now = time.monotonic()
            if args.duration is not None and now - t0 >= args.duration:
                break
            if args.count is not None and total >= args.count:
                break
            if now - t_rate >= 1.0:
                for k, n in sorted(window.items()):
                    print(f"# rate {k}: {n / (now - t_rate):.1f} Hz")
                window.clear()
                t_rate = now
            try:
                k, enc, payload, att = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            total += 1
            window[k] += 1
            cls = type_for(k, enc)
            if cls is None:
                print(f"{k} ? {len(payload)} B (unknown type, encoding {enc!r})")
                continue
            try:
                msg = codec.decode(cls, payload)
            except codec.CodecError as exc:
                malformed += 1
                print(f"{k} MALFORMED {exc}")
                continue
            if att is not None and len(att) == 16:
                msg.header.seq = int.from_bytes(att[:8], "little", signed=True)
            print(f"{k} {codec.type_name(cls).rsplit('/', 1)[-1]} {summary(msg)}", flush=False)
        sub.undeclare()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
        elapsed = time.monotonic() - t0
        print(f"# {total} messages ({malformed} malformed) in {elapsed:.1f} s", file=sys.stderr)
    return 0
