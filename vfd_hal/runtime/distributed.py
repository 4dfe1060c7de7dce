"""Lockstep across processes: a coordinator runs most nodes, a worker runs one node.

Protocol (all on zenoh, `vfd_msgs/msg/ClockTick`):

* the worker declares its node's subscriptions, then its liveliness token
  `vfd/<cell>/alive/<node>`; the coordinator waits for that token before the first tick;
* at each tick where the remote node is due, the coordinator puts a tick on
  `vfd/<cell>/clock/tick/<node>` (stamp = simulated time) and waits for the worker's
  acknowledgement on `vfd/<cell>/clock/ack/<node>`;
* the worker steps its node at that time, then acknowledges;
* both the tick and the acknowledgement carry how many messages their sender has put on each
  of its keys so far, and the receiver first waits until it has received that many on the
  keys it subscribes to: zenoh delivers large (fragmented) messages on another thread than
  small ones, so arrival order alone does not prove that earlier messages are in. Nodes
  read only messages stamped before their step (see `vfd_hal.runtime.node.Inbox`), so the
  run is the same as in one process;
* a tick with a negative stamp ends the worker;
* each side watches the other's liveliness token (the worker's `vfd/<cell>/alive/<node>`,
  the coordinator's `vfd/<cell>/alive/coordinator`): when it goes (killed, stopped, link
  down), the waiting side raises `PeerLost` at once instead of waiting for a timeout, and
  the run stops safely with status `node_lost` and its summary.

With the wall clock there are no ticks: the worker runs its node at its own rate.
"""

from __future__ import annotations

import threading
import time

import zenoh

from vfd_hal.errors import VfdError
from vfd_hal.messages import ClockTick
from vfd_hal.transport import KeyStats, alive_key
from vfd_hal.types import Header

_NONE = KeyStats()


class PeerLost(VfdError):
    """A process of a split run stopped answering (killed, stopped, or its link is down)."""

ACK_TIMEOUT_S = 10.0
JOIN_TIMEOUT_S = 60.0
LOST_GRACE_S = 1.0  # a vanished coordinator's stop tick may arrive after its token's end


def _tick(bus, t: float, node: str) -> ClockTick:
    pubs = [p for p in bus.publishers if not p.key.startswith(f"vfd/{bus.cell}/clock/")]
    return ClockTick(Header(t, 0, node), [p.key for p in pubs], [p.count for p in pubs])


def _wait_received(bus, tick: ClockTick, timeout_s: float, lost=lambda: None) -> None:
    """Block until this bus has received, on every key it listens to, what the sender put
    (PeerLost if `lost()` names a reason first)."""
    wanted = [(k, c) for k, c in zip(tick.keys, tick.counts, strict=True)
              if any(sub.ke.intersects(zenoh.KeyExpr(k)) for sub in bus._subs)]
    deadline = time.monotonic() + timeout_s
    while True:
        stats = bus.stats()
        if all(stats.get(k, _NONE).arrived >= c for k, c in wanted):
            return
        why = lost()
        if why:
            raise PeerLost(why)
        if time.monotonic() > deadline:
            missing = [k for k, c in wanted if stats.get(k, _NONE).arrived < c]
            raise PeerLost(f"lockstep: messages on {', '.join(missing)} did not arrive "
                           f"within {timeout_s:.0f} s")
        time.sleep(20e-6)


def tick_key(cell: str, node: str) -> str:
    return f"vfd/{cell}/clock/tick/{node}"


def ack_key(cell: str, node: str) -> str:
    return f"vfd/{cell}/clock/ack/{node}"


COORDINATOR = "coordinator"


class TokenWatch:
    """Follows liveliness tokens; `lost()` names the first that was seen and then went."""

    def __init__(self, bus, cell: str, names, on_change) -> None:
        import zenoh

        self._state = {n: "unseen" for n in names}
        self._lock = threading.Lock()

        def on_token(sample) -> None:
            n = str(sample.key_expr).rsplit("/", 1)[-1]
            with self._lock:
                if n not in self._state:
                    return
                if sample.kind == zenoh.SampleKind.DELETE:
                    if self._state[n] == "alive":
                        self._state[n] = "lost"
                else:
                    self._state[n] = "alive"
            on_change()

        self._sub = bus.session.liveliness().declare_subscriber(
            f"vfd/{cell}/alive/*", on_token, history=True)

    def lost(self, name: str | None = None) -> str | None:
        with self._lock:
            for n, st in self._state.items():
                if st == "lost" and (name is None or n == name):
                    return f"node {n!r}: its process went away (liveliness token lost)"
        return None


class RemoteNodes:
    """Coordinator side: ticks remote nodes and waits for their acknowledgements."""

    def __init__(self, bus, cell: str, names: tuple[str, ...]) -> None:
        self.bus, self.cell, self.names = bus, cell, names
        self._pubs = {n: bus.publisher(tick_key(cell, n), ClockTick) for n in names}
        self._acked: dict[str, int] = {n: -1 for n in names}
        self._acks: dict[str, ClockTick] = {}
        self._cv = threading.Condition()
        for n in names:
            bus.subscribe(ack_key(cell, n), ClockTick, self._on_ack)
        self.cycles: dict[str, int] = {n: 0 for n in names}
        self.watch = TokenWatch(bus, cell, names, self._wake)
        bus.declare_alive(COORDINATOR)

    def _wake(self) -> None:
        with self._cv:
            self._cv.notify_all()

    def _on_ack(self, m: ClockTick) -> None:
        with self._cv:
            self._acks[m.header.frame_id] = m
            self._acked[m.header.frame_id] = int(round(m.header.stamp * 1e9))
            self._cv.notify_all()

    def wait_joined(self, timeout_s: float = JOIN_TIMEOUT_S) -> None:
        """Block until every remote node's liveliness token is visible."""
        deadline = time.monotonic() + timeout_s
        for n in self.names:
            k = alive_key(self.cell, n)
            while True:
                replies = list(self.bus.session.liveliness().get(k, timeout=1.0))
                if any(r.ok is not None for r in replies):
                    break
                if time.monotonic() > deadline:
                    raise PeerLost(
                        f"remote node {n!r} did not join within {timeout_s:.0f} s: start it "
                        f"with `vfd run CONFIG --node {n}` (connecting to this process)")
        time.sleep(0.2)  # let the worker's subscriptions propagate before the first tick

    def step(self, name: str, t_ns: int) -> None:
        self._pubs[name].put(_tick(self.bus, t_ns * 1e-9, name))
        with self._cv:
            ok = self._cv.wait_for(lambda: self._acked[name] >= t_ns or self.watch.lost(name),
                                   timeout=ACK_TIMEOUT_S)
            ack = self._acks.get(name)
        why = self.watch.lost(name)
        if why:
            raise PeerLost(why)
        if not ok:
            raise PeerLost(f"node {name!r} (remote) did not acknowledge t = {t_ns * 1e-9:.3f} s "
                           f"within {ACK_TIMEOUT_S:.0f} s")
        _wait_received(self.bus, ack, ACK_TIMEOUT_S, lambda: self.watch.lost(name))
        self.cycles[name] += 1

    def stop(self) -> None:
        for name, pub in self._pubs.items():
            pub.put(ClockTick(Header(-1.0, 0, name)))


def run_worker(node, bus, clock, cell: str, stop_event: threading.Event,
               idle_timeout_s: float = JOIN_TIMEOUT_S) -> None:
    """Worker side of lockstep: step `node` on each tick until told to stop."""
    ticks: list[ClockTick] = []
    cv = threading.Condition()

    def on_tick(m: ClockTick) -> None:
        with cv:
            ticks.append(m)
            cv.notify_all()

    def wake() -> None:
        with cv:
            cv.notify_all()

    watch = TokenWatch(bus, cell, (COORDINATOR,), wake)
    bus.subscribe(tick_key(cell, node.name), ClockTick, on_tick)
    ack = bus.publisher(ack_key(cell, node.name), ClockTick)
    bus.declare_alive(node.name)
    while not stop_event.is_set():
        with cv:
            if not cv.wait_for(lambda: ticks or stop_event.is_set() or watch.lost(),
                               timeout=idle_timeout_s):
                raise PeerLost(f"node {node.name!r}: no tick from the coordinator for "
                               f"{idle_timeout_s:.0f} s")
            if stop_event.is_set():
                return
            if not ticks:  # its last words (the stop tick) may still be on their way
                cv.wait_for(lambda: ticks, timeout=LOST_GRACE_S)
            if not ticks:
                raise PeerLost(f"node {node.name!r}: the coordinator went away")
            tick = ticks.pop(0)
        t = tick.header.stamp
        if t < 0:
            return
        _wait_received(bus, tick, ACK_TIMEOUT_S, watch.lost)
        clock.set_ns(int(round(t * 1e9)))
        t0 = time.perf_counter_ns()
        node.step(t)
        node.stats.record(0, time.perf_counter_ns() - t0, False)
        ack.put(_tick(bus, t, node.name))
