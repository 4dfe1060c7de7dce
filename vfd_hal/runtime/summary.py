"""summary.json of a run (schema: docs/summary.md), the outputs beside it, and the one place
that turns what a run recorded into its status.

The same assembly serves a one-process run (`CellRun`) and a supervised multi-process run
(`Supervisor`): both pass the recorder, the per-node figures and the shutdown report.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from vfd_hal.recording import write_json_atomic
from vfd_hal.runtime.evaluation import actual_crossings, evaluate
from vfd_hal.runtime.recorder import Recorder
from vfd_hal.runtime.status import decide, exit_code


def _events(rec: Recorder, kind: str) -> list[dict]:
    return [{"t_s": round(e.t_s, 6), "alarm_t_s": round(e.header.stamp, 6),
             "position_m": [round(float(x), 6) for x in e.position],
             "glr": round(e.glr, 3),
             "jump_n": round(float(e.jump[-1]), 4) if len(e.jump) else None,
             "distance_px": None if math.isnan(e.distance_px) else round(e.distance_px, 3)}
            for e in rec.events if e.kind == kind]


def assemble(*, config: str, cfg, scenario, rec: Recorder, duration_s: float, wall_s: float,
             nodes: dict[str, dict], safety: list[dict], dropped: dict[str, Any],
             recording: dict | None, shutdown: dict, failure: str | None,
             lost: list[str], interrupted: bool, controller_ran: bool,
             extra: dict | None = None) -> dict[str, Any]:
    """The summary dict, keys in the documented order."""
    truth = scenario.ground_truth() if scenario is not None else []
    fused, force_only = _events(rec, "fused"), _events(rec, "force_only")
    match_mm = scenario.match_distance_mm if scenario is not None else 10.0
    with rec.lock:
        path = list(rec.path)
    crossings = (actual_crossings(scenario, path, scenario.base_transform())
                 if scenario is not None else None)
    with rec.lock:
        run_events = sorted(rec.run_events, key=lambda e: (e["t_s"] is None, e["t_s"] or 0.0))
    fatal = [e for e in run_events if e["severity"] == "fatal"]
    status, reason = decide(failure=failure, lost=lost, fatal=fatal, interrupted=interrupted,
                            events=run_events, controller_ran=controller_ran)
    summary: dict[str, Any] = {
        "config": config,
        "scenario": scenario.name if scenario is not None else None,
        "clock": cfg.clock,
        "seed": cfg.seed,
        "duration_s": round(duration_s, 6),
        "ground_truth": truth,
        "detections": fused,
        "force_only_alarms": force_only,
        "evaluation": {
            "match_distance_mm": match_mm,
            "crossing_t_s": crossings,
            "fused": evaluate(fused, truth, match_mm, crossings),
            "force_only": evaluate(force_only, truth, match_mm, crossings),
        },
        "lines": {"detected": sum(1 for m in rec.lines if m.kind == "detected"),
                  "tracked": sum(1 for m in rec.lines if m.kind == "tracked")},
        "nodes": nodes,
        "events": run_events,
        "safety": safety,
        "dropped_payloads": dropped,
        "recording": recording,
        "shutdown": shutdown,
        "status": status,
        "reason": reason,
        "exit_code": exit_code(status),
        "fault": failure,
        "wall_time_s": round(wall_s, 3),
        "real_time_factor": round(duration_s / wall_s, 3) if wall_s > 0 else None,
    }
    if extra:
        summary.update(extra)
    return summary


WALL_KEYS = ("wall_time_s", "real_time_factor", "processes")
WALL_NODE_KEYS = ("exec_p50_us", "exec_p99_us", "lateness_p50_us", "lateness_p99_us")


def without_wall_times(summary: dict) -> dict:
    """The summary minus the fields that measure wall time (for determinism checks)."""
    s = json.loads(json.dumps(summary))
    for k in WALL_KEYS:
        s.pop(k, None)
    for node in s.get("nodes", {}).values():
        for k in WALL_NODE_KEYS:
            node.pop(k, None)
    s.pop("config", None)
    return s


def write_outputs(run, summary: dict, out_dir: Path, plots: bool = True) -> list[Path]:
    """summary.json, wrench.csv (the force record `vfd analyze force` reads) and plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [out_dir / "summary.json"]
    write_json_atomic(written[0], summary)
    rec = run.recorder
    csv = rec.csv
    if csv is not None and csv.path.parent.resolve() == out_dir.resolve():
        csv.close()  # streamed during the run (the force record `vfd analyze force` reads)
        written.append(csv.path)
    elif rec.wrench:  # the force record, in the format `vfd analyze force` reads
        path = out_dir / "wrench.csv"
        rows = sorted(rec.wrench)
        with path.open("w") as f:
            f.write("t,fx,fy,fz,tx,ty,tz\n")
            f.writelines(",".join(f"{v:.9g}" for v in r) + "\n" for r in rows)
        written.append(path)
    if plots:
        from vfd_hal.runtime.plots import write_plots

        written += write_plots(run, summary, out_dir)
    return written
