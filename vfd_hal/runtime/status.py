"""Run statuses and exit codes: one table (docs/summary.md shows it).

A run is `ok` only when it did its job. Everything else has a named status, a `reason` in
summary.json, a message on stderr and a non-zero exit code. Precedence when several apply:
the first of `fault`, `node_lost`, a fatal event's kind, `interrupted`, then the end-of-run
verdicts (`no_features`, `no_contact`: the controller never reported features / contact).
"""

from __future__ import annotations

STATUSES: dict[str, tuple[int, str]] = {
    "ok": (0, "the run did its job"),
    "fault": (1, "a device or node failed (the reason names it); the arm stopped, laser off"),
    "config": (2, "the config, a scenario or a calibration file is invalid"),
    "node_lost": (3, "a node process died or stopped answering (its liveliness token went)"),
    "no_features": (4, "the camera never saw the four marks (pre-flight or during the run)"),
    "no_contact": (5, "the tool never reached contact with the surface"),
    "features_lost": (6, "the marks were lost for longer than health.features_lost_fatal_s"),
    "contact_lost": (7, "contact was lost for longer than health.contact_lost_fatal_s"),
    "unreachable": (8, "the path is outside the arm's reach or joint limits"),
    "no_rings": (9, "the laser is on but its rings are not in view"),
    "clock": (10, "a node's clock could not be synchronised with the supervisor's"),
    "protective_stop": (11, "|F| exceeded safety.force_stop_n: the arm stopped (latched)"),
    "estop": (12, "the e-stop was pressed (a message on the e-stop key): the arm stopped"),
    "interrupted": (130, "stopped by Ctrl-C or SIGTERM; the arm stopped, laser off"),
}
FAILED_EXIT = 1  # a status not in the table

REQUIRED_EVENTS = (("features", "no_features"), ("contact", "no_contact"))
"""The controller must report these (RunEvent kinds) for a run to be `ok`."""


def exit_code(status: str) -> int:
    return STATUSES.get(status, (FAILED_EXIT, ""))[0]


def decide(*, failure: str | None, lost: list[str], fatal: list[dict], interrupted: bool,
           events: list[dict], controller_ran: bool) -> tuple[str, str | None]:
    """(status, reason) of a finished run; see the module docstring for the precedence."""
    if failure:
        return "fault", failure
    if lost:
        return "node_lost", "; ".join(lost)
    if fatal:
        first = fatal[0]
        return first["kind"], f"{first['source']}: {first['detail']}"
    if interrupted:
        return "interrupted", "stopped by the operator (Ctrl-C / SIGTERM)"
    if controller_ran:
        kinds = {e["kind"] for e in events if e["source"] == "controller"}
        for needed, status in REQUIRED_EVENTS:
            if needed not in kinds:
                return status, (f"the controller never reported `{needed}`: "
                                + STATUSES[status][1])
    return "ok", None
