"""Pre-flight and run-time health: a run that cannot work says so, by name.

A node watches what its part of the run needs — the controller the four marks and the
contact force, the detector the laser's rings — and reports through `RunEvent`s on
`vfd/<cell>/<node>/events` (the runner ends the run on a fatal one, with its kind as the
status; docs/summary.md lists them):

* `features`, `contact`, `rings` (info): first acquired, and again when regained after a
  loss warning;
* `features_lost`, `contact_lost`, `rings_lost` (warning): lost for `*_lost_warn_s`;
* `features_lost`, `contact_lost` (fatal): lost for `*_lost_fatal_s`, i.e. for good;
* `no_features`, `no_contact`, `no_rings` (fatal): not acquired within `*_timeout_s` of the
  watch starting (pre-flight), or a layout that cannot work (marks outside the view);
* `unreachable` (fatal): the tool stays farther than `path_error_m` from its planned
  position for `path_error_s`: the arm cannot follow the path (reach, joint limits).

`Watch` is the one timing rule behind all of them; `HealthMonitor` holds a node's watches
and its events. Everything runs on the node's clock (simulated time in lockstep), so the
same run gives the same events.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from vfd_hal.config import HealthConfig
from vfd_hal.messages import RunEvent
from vfd_hal.types import Header

Detail = str | Callable[[], str]


def _text(detail: Detail) -> str:
    return detail() if callable(detail) else detail


@dataclass
class Watch:
    """Something a run needs, acquired once and then kept: `update(t, ok)` says whether it
    is present at time t. Started (armed) by its first update."""

    name: str                     # "features", "contact", "rings"
    timeout_s: float              # to the first acquisition, from the first update
    warn_s: float                 # a loss this long is a warning ...
    fatal_s: float = math.inf     # ... and this long the end of the run
    armed_at: float | None = None
    acquired_at: float | None = None
    lost_since: float | None = None
    warned: bool = False

    @property
    def acquired(self) -> bool:
        return self.acquired_at is not None

    def update(self, t: float, ok: bool) -> tuple[str, str, str] | None:
        """(kind, severity, what happened) of the event due now, or None."""
        if self.armed_at is None:
            self.armed_at = t
        if self.acquired_at is None:
            if ok:
                self.acquired_at = t
                return self.name, "info", f"acquired after {t - self.armed_at:.2f} s"
            if t - self.armed_at > self.timeout_s:
                return f"no_{self.name}", "fatal", f"not within {self.timeout_s:g} s"
            return None
        if ok:
            lost, warned = self.lost_since, self.warned
            self.lost_since, self.warned = None, False
            if lost is not None and warned:
                return self.name, "info", f"regained after {t - lost:.2f} s"
            return None
        if self.lost_since is None:
            self.lost_since = t
        dur = t - self.lost_since
        if dur > self.fatal_s:
            return f"{self.name}_lost", "fatal", f"lost for {dur:.2f} s (limit {self.fatal_s:g} s)"
        if dur > self.warn_s and not self.warned:
            self.warned = True
            return f"{self.name}_lost", "warning", f"lost for {dur:.2f} s"
        return None


@dataclass
class HealthMonitor:
    """A node's watches and the events they raised. After a fatal event the monitor is
    `failed` and raises nothing more (the run is over)."""

    source: str
    config: HealthConfig = field(default_factory=HealthConfig)
    events: list[RunEvent] = field(default_factory=list)
    fatal: RunEvent | None = None
    _watches: dict[str, Watch] = field(default_factory=dict)
    _off_path_since: float | None = None
    _seq: int = 0

    @property
    def failed(self) -> bool:
        return self.fatal is not None

    def watch(self, name: str) -> Watch:
        """The watch of `name` ("features", "contact" or "rings"), made on first use with the
        timeouts of the config."""
        w = self._watches.get(name)
        if w is None:
            c = self.config
            w = {"features": lambda: Watch(name, c.features_timeout_s, c.features_lost_warn_s,
                                           c.features_lost_fatal_s),
                 "contact": lambda: Watch(name, c.contact_timeout_s, c.contact_lost_warn_s,
                                          c.contact_lost_fatal_s),
                 "rings": lambda: Watch(name, c.rings_timeout_s, c.features_lost_warn_s),
                 }[name]()
            self._watches[name] = w
        return w

    def emit(self, t: float, kind: str, detail: Detail, severity: str = "info"
             ) -> RunEvent | None:
        """Record an event (None once the run has failed)."""
        if self.failed:
            return None
        self._seq += 1
        ev = RunEvent(self.source, kind, _text(detail), severity,
                      Header(t, self._seq, self.source))
        self.events.append(ev)
        if ev.fatal:
            self.fatal = ev
        return ev

    def update(self, name: str, t: float, ok: bool, details: dict[str, Detail]
               ) -> RunEvent | None:
        """Feed a watch; `details` maps event kinds (e.g. "no_features", "features_lost",
        "features") to their sentence (or a callable making it, called only when due)."""
        if self.failed:
            return None
        due = self.watch(name).update(t, ok)
        if due is None:
            return None
        kind, severity, what = due
        text = _text(details.get(kind, ""))
        return self.emit(t, kind, f"{name} {what}: {text}" if text else f"{name} {what}",
                         severity)

    def path_error(self, t: float, error_m: float, detail: Detail) -> RunEvent | None:
        """The tool's distance from its planned position; too far for too long is fatal
        (`unreachable`)."""
        c = self.config
        if self.failed or not math.isfinite(error_m):
            return None
        if error_m <= c.path_error_m:
            self._off_path_since = None
            return None
        if self._off_path_since is None:
            self._off_path_since = t
        if t - self._off_path_since > c.path_error_s:
            return self.emit(t, "unreachable", detail, "fatal")
        return None
