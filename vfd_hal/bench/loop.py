"""`vfd bench loop`: the 1 kHz wall-clock loop, and sample → detection latency through zenoh.

Loop: ``WallClock.sleep_until_ns`` at 1 kHz for ``--seconds`` (60 s by default), once with pure
sleeps (``spin_s = 0``, the runtime's default when node threads share the interpreter lock)
and once with sleep + spin (``--spin-us``, 200 µs by default). Every cycle runs one
``ForceJumpDetector.update`` (the 1 kHz work of the runtime). Deadlines advance as in
``Scheduler._node_loop``: a step that ends after its next deadline skips the cycles it
missed instead of running them back to back. Reported: cycles, missed deadlines (a cycle
that *started* after its next deadline, i.e. lateness ≥ one period), skipped deadlines,
overruns (a step that *ended* after its next deadline), wake-up lateness p50/p99/max and
step time p50/p99. DESIGN.md budget: no missed deadline in 60 s on an idle machine.

Latency: a sensor loop publishes ``Wrench`` samples on ``vfd/<cell>/ft/wrench`` at 1 kHz
(f_z: 10 N + seeded noise σ, a ±``--jump-n`` step every ``--jump-every`` samples). The
detector subscribes, runs ``ForceJumpDetector.update`` in its subscription callback and
publishes a ``GlrSample`` on ``vfd/<cell>/detector/glr`` for every sample and a
``DetectionEvent`` (``force_only``) on ``vfd/<cell>/detector/event`` on every alarm. Both
carry the sample's header: ``stamp`` = ``time.monotonic_ns()`` when the sensor built the
sample (before encoding), ``seq`` = the sample index. A receiver subscribed to both
computes ``monotonic_ns() − stamp`` after decoding, so each figure covers encode, two zenoh
hops, the codec and the detector. CLOCK_MONOTONIC is one system-wide clock on Linux, so
stamps compare across processes. One process: sensor, detector and receiver on one ``Bus``
(no listener: zenoh routes inside the session). Two processes: the parent (sensor and
receiver) listens on tcp/127.0.0.1:<free port>, the detector runs in a child process that
connects to it.

Baseline, measured in the same run and in the same topology: the detector is replaced by a
bare zenoh echo (``declare_subscriber`` callback → ``put`` on another key; zenoh's threaded
callbacks, as a wall-clock Bus runs its own), with raw bytes
(seq, stamp) padded to the size of the encoded ``Wrench``, no codec and no ``Bus``; every
``--jump-every``-th sample it also puts on a second key first (raw bytes the size of an
encoded ``DetectionEvent``), so its events run at the detector's event rate: a key used a few
times a second is delivered slower than one used at 1 kHz (see `Echo`). Ratios are pipeline ÷
baseline, p50 by p50 and p99 by p99: both outputs against the 1 kHz pongs
(``ratio_to_baseline``), and the events against the echo's events
(``ratio_to_same_rate_echo``; ``meets_budget`` reads the first: a few dozen events make a
noisy p99). The runtime's ``DetectorNode`` drains
its inbox at its own step instead of in the callback, which adds up to one period of its
rate on top of these figures.

Before each measurement the sender publishes warm-up samples (negative ``seq``, not
counted) until the first answer comes back, so zenoh's routes are in place both ways.

zenoh-python 1.x API: Session.declare_publisher(key, congestion_control, express),
Publisher.put, Session.declare_subscriber(key, callback), Sample.payload.to_bytes()
(https://zenoh-python.readthedocs.io). CLOCK_MONOTONIC: clock_gettime(2).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from vfd_hal import codec
from vfd_hal.errors import InputError
from vfd_hal.fusion.force import ForceDetectorConfig, ForceJumpDetector
from vfd_hal.messages import DetectionEvent, GlrSample
from vfd_hal.runtime.clock import WallClock
from vfd_hal.runtime.scheduler import period_ns
from vfd_hal.transport import (
    Bus,
    TransportConfig,
    TransportError,
    direct_callback,
    key,
    open_session,
)
from vfd_hal.types import Header, Wrench

HELP = "1 kHz wall-clock loop, and sensor sample → detection latency through zenoh (JSON)"
RATE_HZ = 1000.0
LATENCY_BUDGET_RATIO = 1.5  # DESIGN.md: sample → detection event p99 ≤ 1.5 × bare zenoh echo
BASE_FORCE_N = 10.0
NOISE_N = 0.2
WINDOW = 100
WARMUP_EXTRA = 50  # samples sent after the first answer, still not counted
WARMUP_TIMEOUT_S = 15.0
DRAIN_TIMEOUT_S = 2.0
_RAW = struct.Struct("<qq")  # baseline payload head: seq, stamp (monotonic ns)
_REPO = Path(__file__).resolve().parents[2]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=None,
                   help="duration of each 1 kHz loop variant, s (default 60; --quick 0.5)")
    p.add_argument("--samples", type=int, default=None,
                   help="sensor samples per latency measurement "
                        "(default 10000 = 10 s; --quick 600)")
    p.add_argument("--spin-us", type=float, default=200.0,
                   help="spin before each deadline in the sleep+spin loop variant, µs")
    p.add_argument("--jump-every", type=int, default=250,
                   help="a force step every N samples, so detection events occur")
    p.add_argument("--jump-n", type=float, default=6.0, help="size of the force steps, N")
    p.add_argument("--cell", default="bench", help="cell name in the keys")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true",
                   help="short run: 0.5 s loops, 600 samples (unless given)")


# --------------------------------------------------------------------------- statistics


def _pct(us: np.ndarray) -> dict[str, float]:
    if us.size == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
    return {"p50_us": round(float(np.percentile(us, 50)), 2),
            "p99_us": round(float(np.percentile(us, 99)), 2),
            "max_us": round(float(us.max()), 2)}


def _ratio(a: float, b: float) -> float:
    return round(a / b, 3) if b > 0 and np.isfinite(a) and np.isfinite(b) else float("nan")


# --------------------------------------------------------------------------- 1 kHz loop


def _detector(window: int = WINDOW) -> ForceJumpDetector:
    return ForceJumpDetector(ForceDetectorConfig(rate_hz=RATE_HZ, window=window,
                                                 measurement_noise=NOISE_N))


def bench_loop(seconds: float, spin_s: float, seed: int) -> dict[str, Any]:
    """One 1 kHz loop on the wall clock; one detector update per cycle."""
    if seconds <= 0:
        raise InputError(f"--seconds must be > 0, got {seconds}")
    p = period_ns(RATE_HZ)
    clock = WallClock(spin_s=spin_s)
    det = _detector()
    n_max = int(seconds * RATE_HZ) + 2
    forces = BASE_FORCE_N + np.random.default_rng(seed).normal(0.0, NOISE_N, n_max)
    late = np.empty(n_max, dtype=np.int64)
    exe = np.empty(n_max, dtype=np.int64)
    cycles = overruns = skipped = 0
    deadline = clock.now_ns() + p
    end_ns = deadline + int(round(seconds * 1e9))
    first = deadline
    while deadline <= end_ns:
        late[cycles] = clock.sleep_until_ns(deadline)
        t0 = clock.now_ns()
        det.update(t0 * 1e-9, forces[cycles])
        t1 = clock.now_ns()
        exe[cycles] = t1 - t0
        cycles += 1
        overruns += int(t1 > deadline + p)
        deadline += p
        if t1 > deadline:  # as the scheduler: skip the missed cycles, do not bunch up
            n_skip = (t1 - deadline) // p + 1
            skipped += int(min(n_skip, max(0, (end_ns - deadline) // p + 1)))  # within run
            deadline += n_skip * p
    late, exe = late[:cycles], exe[:cycles]
    lat_stats = _pct(late / 1e3)
    exe_stats = _pct(exe / 1e3)
    missed = int((late >= p).sum())
    return {
        "spin_us": round(spin_s * 1e6, 1),
        "seconds": seconds,
        "deadlines": int((end_ns - first) // p + 1),
        "cycles": cycles,
        "missed_deadlines": missed,
        "skipped_deadlines": skipped,
        "overruns": overruns,
        "lateness_p50_us": lat_stats["p50_us"],
        "lateness_p99_us": lat_stats["p99_us"],
        "lateness_max_us": lat_stats["max_us"],
        "exec_p50_us": exe_stats["p50_us"],
        "exec_p99_us": exe_stats["p99_us"],
        "meets_budget": missed == 0,
    }


def bench_bare_loop(seconds: float) -> dict[str, Any]:
    """The baseline: a bare Python 1 kHz loop (time.sleep to each deadline, no work, no
    runtime code), measured in the same run, so that what the runtime's loop misses can be
    told apart from what this machine's scheduler misses by itself."""
    p = period_ns(RATE_HZ)
    n_max = int(seconds * RATE_HZ) + 2
    late = np.empty(n_max, dtype=np.int64)
    mono = time.monotonic_ns
    deadline = mono() + p
    end_ns = deadline + int(round(seconds * 1e9))
    first, cycles = deadline, 0
    while deadline <= end_ns:
        rem = deadline - mono()
        if rem > 0:
            time.sleep(rem * 1e-9)
        now = mono()
        while now < deadline:
            now = mono()
        late[cycles] = now - deadline
        cycles += 1
        deadline += p
        if now > deadline:
            deadline += ((now - deadline) // p + 1) * p
    late = late[:cycles]
    st = _pct(late / 1e3)
    return {"seconds": seconds, "deadlines": int((end_ns - first) // p + 1), "cycles": cycles,
            "missed_deadlines": int((late >= p).sum()), "lateness_p50_us": st["p50_us"],
            "lateness_p99_us": st["p99_us"], "lateness_max_us": st["max_us"]}


# --------------------------------------------------------------------------- signals


@dataclass(frozen=True)
class Signal:
    """The sensor's f_z stream: noise plus a ±jump step every `every` samples."""

    forces: np.ndarray
    every: int

    @classmethod
    def make(cls, n: int, every: int, jump_n: float, seed: int) -> Signal:
        if n < 1:
            raise InputError(f"--samples must be >= 1, got {n}")
        if every < 2 * WINDOW:
            raise InputError(f"--jump-every must be >= {2 * WINDOW} samples (twice the GLR "
                             f"window, so the detector re-arms between steps), got {every}")
        k = np.arange(n)
        noise = np.random.default_rng(seed).normal(0.0, NOISE_N, n)
        return cls(BASE_FORCE_N + noise + jump_n * ((k // every) % 2), every)

    @property
    def jumps(self) -> int:
        return (len(self.forces) - 1) // self.every


class Latencies:
    """Receive-side record: latency (ns) per sample index; negative indices are warm-up."""

    def __init__(self, n: int) -> None:
        self.ns = np.full(n, -1, dtype=np.int64)
        self.events: list[int] = []
        self.warm = threading.Event()
        self.extra = 0  # answers for indices seen twice or out of range

    def record(self, seq: int, stamp_ns: int) -> None:
        now = time.monotonic_ns()
        if seq < 0:
            self.warm.set()
        elif seq < self.ns.size and self.ns[seq] < 0:
            self.ns[seq] = now - stamp_ns
        else:
            self.extra += 1

    def record_event(self, stamp_ns: int) -> None:
        self.events.append(time.monotonic_ns() - stamp_ns)

    @property
    def received(self) -> int:
        return int((self.ns >= 0).sum())

    def wait_all(self, timeout_s: float, events: int = 0) -> None:
        """Wait until every sample and at least `events` events came back, or the timeout."""
        end = time.monotonic() + timeout_s
        while (self.received < self.ns.size or len(self.events) < events) and \
                time.monotonic() < end:
            time.sleep(0.01)


def _sensor_loop(send: Callable[[int, int], None], n: int, done: Callable[[], bool]) -> None:
    """Call send(seq, stamp_ns) at 1 kHz: warm-up (seq < 0) until `done()`, then 0..n-1."""
    clock = WallClock(spin_s=0.0)  # other threads need the interpreter lock: sleep only
    p = period_ns(RATE_HZ)
    deadline = clock.now_ns()
    warm, extra = 0, 0
    t_end = time.monotonic() + WARMUP_TIMEOUT_S
    while extra < WARMUP_EXTRA:
        if time.monotonic() > t_end:
            raise TransportError(f"no answer to warm-up samples within {WARMUP_TIMEOUT_S} s: "
                               "the subscriber side is not reachable")
        deadline += p
        clock.sleep_until_ns(deadline)
        warm += 1
        send(-warm, time.monotonic_ns())
        if done():
            extra += 1
    for seq in range(n):
        deadline += p
        clock.sleep_until_ns(deadline)
        send(seq, time.monotonic_ns())


@contextlib.contextmanager
def _switch_interval(s: float) -> Iterator[None]:
    # As Scheduler.run_wall: hand the interpreter lock over every 0.5 ms, not every 5 ms.
    old = sys.getswitchinterval()
    sys.setswitchinterval(s)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


# --------------------------------------------------------------------------- sides


def _raw_payload(seq: int, stamp_ns: int, size: int) -> bytes:
    head = _RAW.pack(seq, stamp_ns)
    return head + bytes(max(0, size - len(head)))


def _wrench_size() -> int:
    return len(codec.encode(Wrench(np.zeros(3), np.zeros(3), Header(0.0, 0, "ft"))))


def _event_size() -> int:
    return len(codec.encode(DetectionEvent("force_only", 0.0, 0.0, np.zeros(3), np.zeros(3),
                                           header=Header(0.0, 0, "world"))))


def _publisher(session: zenoh.Session, k: str) -> zenoh.Publisher:
    # The same QoS as vfd_hal.transport.Publisher, so the baseline differs by codec/Bus only.
    return session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                                     express=True)


def _handler(fn: Callable[[zenoh.Sample], None], direct: bool) -> Any:
    return direct_callback(fn) if direct else fn  # a bare callable: zenoh's default, indirect


class Echo:
    """Bare zenoh echo: every payload on bench/ping is put back unchanged on bench/pong, and
    with `event_every` > 0 the payload of every `event_every`-th sample (seq > 0, a multiple)
    also on bench/event first, padded to an encoded `DetectionEvent`'s size: the detector's
    two outputs at their own rates. A key used a few times a second is slower to deliver than
    one used at 1 kHz (zenoh's delivery thread for it sleeps between samples: measured here,
    a bare echo at 4 Hz p50 180 µs, at 1 kHz 40 µs), so events are compared with events.

    `close()` undeclares the publisher only once no callback is inside its `put`: a late
    ping (a warm-up one, delivered after the measurement had all its pongs) would otherwise
    be putting on it from a zenoh thread, and zenoh-python refuses to undeclare an object
    in use ("RuntimeError: Already borrowed", seen in CI)."""

    def __init__(self, session: zenoh.Session, cell: str, direct: bool = False,
                 event_every: int = 0) -> None:
        self._pub = _publisher(session, key(cell, "bench", "pong"))
        self._every = event_every
        self._event_pub = _publisher(session, key(cell, "bench", "event")) if event_every \
            else None
        self._event_size = _event_size()
        self._lock = threading.Lock()
        self._closed = False
        self._sub = session.declare_subscriber(key(cell, "bench", "ping"),
                                               _handler(self._on_ping, direct))

    def _on_ping(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        with self._lock:
            if self._closed:
                return
            if self._event_pub is not None:
                seq = _RAW.unpack_from(raw)[0]
                if seq > 0 and seq % self._every == 0:  # first, as the detector does
                    self._event_pub.put(raw + bytes(max(0, self._event_size - len(raw))))
            self._pub.put(raw)

    def close(self) -> None:
        self._sub.undeclare()
        with self._lock:
            self._closed = True
        self._pub.undeclare()
        if self._event_pub is not None:
            self._event_pub.undeclare()


def start_detector(bus: Bus) -> ForceJumpDetector:
    """The detector side: wrench in, a GlrSample per sample and a DetectionEvent per alarm."""
    det = _detector()
    glr_pub = bus.publisher(bus.key("detector", "glr"), GlrSample)
    event_pub = bus.publisher(bus.key("detector", "event"), DetectionEvent)
    threshold = det.config.threshold
    nowhere = np.full(3, np.nan)  # no arm in this bench: the tool position is unknown

    def on_wrench(w: Wrench) -> None:
        h = w.header
        g = det.update(h.stamp, w.force)
        if g.alarm and h.seq >= 0:  # the event first, as the runtime's DetectorNode does
            t_event = g.jump_time if np.isfinite(g.jump_time) else h.stamp
            event_pub.put(DetectionEvent("force_only", t_event, g.glr,
                                         np.atleast_1d(g.jump_vector), nowhere,
                                         header=Header(h.stamp, h.seq, "world")))
        glr_pub.put(GlrSample(g.glr, g.jump_time, np.atleast_1d(g.jump_vector), g.alarm,
                              threshold, Header(h.stamp, h.seq, "ft")))

    bus.subscribe(bus.key("ft", "wrench"), Wrench, on_wrench)
    return det


def measure_baseline(session: zenoh.Session, cell: str, n: int, direct: bool = False,
                     event_every: int = 0) -> dict[str, Any]:
    """Bare put → echo → subscriber latency, raw bytes the size of an encoded Wrench; with
    `event_every` (the echo's too) also that of the echo's events (`Echo`)."""
    rec = Latencies(n)
    size = _wrench_size()

    def on_pong(sample: zenoh.Sample) -> None:
        seq, stamp = _RAW.unpack_from(sample.payload.to_bytes())
        rec.record(seq, stamp)

    def on_event(sample: zenoh.Sample) -> None:
        rec.record_event(_RAW.unpack_from(sample.payload.to_bytes())[1])

    subs = [session.declare_subscriber(key(cell, "bench", "pong"), _handler(on_pong, direct))]
    events = (n - 1) // event_every if event_every else 0
    if event_every:
        subs.append(session.declare_subscriber(key(cell, "bench", "event"),
                                               _handler(on_event, direct)))
    pub = _publisher(session, key(cell, "bench", "ping"))
    try:
        _sensor_loop(lambda seq, st: pub.put(_raw_payload(seq, st, size)), n, rec.warm.is_set)
        rec.wait_all(DRAIN_TIMEOUT_S, events=events)
    finally:
        for s in subs:
            s.undeclare()
        pub.undeclare()
    got = rec.ns[rec.ns >= 0]
    out = {"path": "put → bare echo → subscriber callback", "payload_bytes": size,
           "sent": n, "received": int(got.size), "lost": n - int(got.size),
           **_pct(got / 1e3)}
    if event_every:
        ev = np.asarray(rec.events, dtype=np.float64)
        out["event"] = {"every": event_every, "payload_bytes": _event_size(), "sent": events,
                        "received": int(ev.size), **_pct(ev / 1e3)}
    return out


def measure_pipeline(bus: Bus, signal: Signal) -> dict[str, Any]:
    """Sensor → detector → receiver latencies: per sample (GlrSample) and per event."""
    n = len(signal.forces)
    rec = Latencies(n)

    def stamp_ns(stamp_s: float) -> int:
        return int(round(stamp_s * 1e9))

    subs = [bus.subscribe(bus.key("detector", "glr"), GlrSample,
                          lambda m: rec.record(m.header.seq, stamp_ns(m.header.stamp))),
            bus.subscribe(bus.key("detector", "event"), DetectionEvent,
                          lambda m: rec.record_event(stamp_ns(m.header.stamp)))]
    pub = bus.publisher(bus.key("ft", "wrench"), Wrench)
    zeros = np.zeros(3)
    base = np.array([0.0, 0.0, BASE_FORCE_N])

    def send(seq: int, st: int) -> None:
        force = base if seq < 0 else np.array([0.0, 0.0, signal.forces[seq]])
        pub.put(Wrench(force, zeros, Header(st * 1e-9, seq, "ft")))

    try:
        _sensor_loop(send, n, rec.warm.is_set)
        # Events come on their own key, possibly on another zenoh thread: wait for one per
        # injected step (the expected outcome); extra (false) ones arriving later are missed.
        rec.wait_all(DRAIN_TIMEOUT_S, events=signal.jumps)
    finally:
        for s in subs:
            s.undeclare()
        pub.undeclare()
    got = rec.ns[rec.ns >= 0]
    ev = np.asarray(rec.events, dtype=np.float64)
    return {
        "sample_to_glr": {"sent": n, "received": int(got.size), "lost": n - int(got.size),
                          **_pct(got / 1e3)},
        "sample_to_event": {"jumps_injected": signal.jumps, "events": int(ev.size),
                            **_pct(ev / 1e3)},
    }


def _with_ratios(baseline: dict[str, Any], pipeline: dict[str, Any]) -> dict[str, Any]:
    """Pipeline ÷ baseline, p50 by p50 and p99 by p99: against the echo's 1 kHz pongs
    (`ratio_to_baseline`) and, for the events, against the echo's events at the same rate
    (`ratio_to_same_rate_echo`, if the baseline has them)."""
    def ratio(p: dict, b: dict) -> dict[str, float]:
        return {q: _ratio(p[f"{q}_us"], b[f"{q}_us"]) for q in ("p50", "p99")}

    out = {"baseline": baseline, **pipeline,
           "ratio_to_baseline": {name: ratio(pipeline[name], baseline)
                                 for name in ("sample_to_glr", "sample_to_event")}}
    if "event" in baseline:
        out["ratio_to_same_rate_echo"] = {
            "sample_to_glr": out["ratio_to_baseline"]["sample_to_glr"],
            "sample_to_event": ratio(pipeline["sample_to_event"], baseline["event"])}
    return out


def bench_one_process(cell: str, signal: Signal) -> dict[str, Any]:
    """All on one session without a listener: zenoh delivers inside the process."""
    with _switch_interval(5e-4):
        session = open_session(TransportConfig())
        try:
            # the baseline with the callbacks of a wall-clock Bus (zenoh's threaded ones);
            # beside it, for reference, the same echo with direct callbacks (a lockstep Bus's)
            every = signal.every
            echo = Echo(session, cell, direct=False, event_every=every)
            baseline = measure_baseline(session, cell, len(signal.forces), direct=False,
                                        event_every=every)
            echo.close()
            echo = Echo(session, cell, direct=True, event_every=every)
            direct = measure_baseline(session, cell, len(signal.forces), direct=True,
                                      event_every=every)
            echo.close()
            with Bus(cell=cell, session=session, accounting=False) as bus:  # as on the wall clock
                start_detector(bus)
                pipeline = measure_pipeline(bus, signal)
        finally:
            session.close()
    out = _with_ratios(baseline, pipeline)
    out["baseline_direct_callbacks"] = direct
    out["ratio_to_direct_baseline"] = _with_ratios(direct, pipeline)["ratio_to_baseline"]
    # the budget against the 1 kHz echo: the same-rate one has a few dozen events, whose
    # p99 is their maximum (one slow wake-up of the echo's event thread would pass the flag)
    ratio = out["ratio_to_baseline"]["sample_to_event"]["p99"]
    out["budget_event_p99_ratio"] = LATENCY_BUDGET_RATIO
    out["meets_budget"] = bool(np.isfinite(ratio) and ratio <= LATENCY_BUDGET_RATIO)
    return out


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_main(endpoint: str, cell: str, event_every: int = 0) -> None:
    """The child process: detector and bare echo, connected to `endpoint`, until stdin EOF."""
    with Bus(TransportConfig(connect=[endpoint]), cell=cell, accounting=False) as bus:
        echo = Echo(bus.session, cell, event_every=event_every)
        start_detector(bus)
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        sys.stdin.read()  # the parent closes our stdin to stop us (or dies)
        echo.close()


def bench_two_processes(cell: str, signal: Signal) -> dict[str, Any]:
    """Sensor and receiver here, listening on loopback; detector and echo in a child."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(_REPO), env.get("PYTHONPATH")]))
    code = (f"from vfd_hal.bench.loop import child_main; "
            f"child_main({endpoint!r}, {cell!r}, {signal.every})")
    with _switch_interval(5e-4), Bus(TransportConfig(listen=[endpoint]), cell=cell,
                                     accounting=False) as bus:
        child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, env=env, text=True)
        try:
            line = child.stdout.readline()
            if line.strip() != "ready":
                raise TransportError(f"detector process did not start (exit code "
                                   f"{child.wait(5)}); see its stderr above")
            baseline = measure_baseline(bus.session, cell, len(signal.forces),
                                        event_every=signal.every)
            pipeline = measure_pipeline(bus, signal)
        finally:
            child.stdin.close()
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
    return {"endpoint": endpoint, **_with_ratios(baseline, pipeline)}


# --------------------------------------------------------------------------- entry


def run(args: argparse.Namespace) -> int:
    d_seconds, d_samples = (0.5, 600) if args.quick else (60.0, 10000)
    seconds = d_seconds if args.seconds is None else args.seconds
    samples = d_samples if args.samples is None else args.samples
    # Check every argument before the first measurement starts.
    if seconds <= 0:
        raise InputError(f"--seconds must be > 0, got {seconds}")
    if args.spin_us < 0:
        raise InputError(f"--spin-us must be >= 0, got {args.spin_us}")
    if not np.isfinite(args.jump_n) or args.jump_n <= 0:
        raise InputError(f"--jump-n must be a positive force in N, got {args.jump_n}")
    signal = Signal.make(samples, args.jump_every, args.jump_n, args.seed)
    doc = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "zenoh": _zenoh_version(), "load_avg_1m": round(os.getloadavg()[0], 2)},
        "loop_1khz": {
            "rate_hz": RATE_HZ,
            "work": "ForceJumpDetector.update per cycle",
            "bare_python_loop": bench_bare_loop(seconds),
            "sleep": bench_loop(seconds, 0.0, args.seed),
            "sleep_spin": bench_loop(seconds, args.spin_us * 1e-6, args.seed),
        },
        "latency": {
            "rate_hz": RATE_HZ,
            "samples": samples,
            "jump_every": args.jump_every,
            "jump_n": args.jump_n,
            "one_process": bench_one_process(args.cell, signal),
            "two_processes": bench_two_processes(args.cell, signal),
        },
    }
    loops = doc["loop_1khz"]
    bare = loops["bare_python_loop"]["missed_deadlines"]
    loops["no_worse_than_bare_loop"] = {  # DESIGN: vs a bare Python loop in the same run
        v: loops[v]["missed_deadlines"] <= bare for v in ("sleep", "sleep_spin")}
    doc["machine"]["load_avg_1m_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(doc, indent=2))
    return 0


def _zenoh_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("eclipse-zenoh")
    except PackageNotFoundError:
        return "unknown"
