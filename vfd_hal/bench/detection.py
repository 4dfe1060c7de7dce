"""`vfd bench detection`: detection quality of the whole cell over a suite of scenarios.

Every scenario file of the suite (default configs/scenarios/suite/) is run end to end in
lockstep — the cell config of the chosen backend (configs/mock.yaml or configs/sim.yaml)
with its scenario swapped — one after another or in `--jobs` worker processes. Each run is
scored by the runner's own evaluation (vfd_hal.runtime.evaluation: a detection within the
scenario's `match_distance_mm` of the ground-truth crossing is a TP), fused detections and
force-only alarms side by side:

* precision = TP / (TP + FP), recall = TP / (TP + FN); null where the denominator is 0
  (e.g. recall on the flat scenario, which has no ground truth);
* localisation error (mm) of the TPs: median and max; detection delay (ms, detection time
  minus the moment the tool tip actually crossed the line, from the arm's measured poses)
  and alarm delay (when the cell knew, minus the same moment) of the TPs: medians.

The overall row pools the counts (micro-average) and the TPs' errors and delays of every
scenario that produced a summary (status ok or fault); a scenario that could not run at all
(status error: bad file, exception) is listed but not pooled. Output: a table on stdout, or
with --json one JSON document (durations name their unit). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from vfd_hal.config import LoadedConfig, load_config

HELP = "detection precision/recall/localisation/delay over a scenario suite (fused vs force)"
_REPO = Path(__file__).resolve().parents[2]
DEFAULT_SUITE = _REPO / "configs" / "scenarios" / "suite"
BACKEND_CONFIGS = {"mock": _REPO / "configs" / "mock.yaml",
                   "pybullet": _REPO / "configs" / "sim.yaml"}
PATHS = ("fused", "force_only")


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--suite", type=Path, default=None,
                     help="folder of scenario YAML files (default: configs/scenarios/suite)")
    src.add_argument("--random", type=int, default=None, metavar="N",
                     help="draw N scenarios from the documented ranges instead "
                          "(vfd_hal.bench.random_suite; docs/benchmarks.md)")
    p.add_argument("--seed", type=int, default=0,
                   help="with --random: the suite's seed (scenario i of a seed is the same "
                        "whatever N)")
    p.add_argument("--write", type=Path, default=None, metavar="DIR",
                   help="with --random: write the drawn scenario files here (default: a "
                        "temporary folder), to re-run one by hand with `vfd run` or --suite")
    p.add_argument("--backend", choices=sorted(BACKEND_CONFIGS), default="mock",
                   help="mock → configs/mock.yaml, pybullet → configs/sim.yaml")
    p.add_argument("--config", type=Path, default=None,
                   help="cell config to use instead of the backend's (its scenario is replaced)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--json", action="store_true", help="print only the JSON document")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON document here")
    p.add_argument("--summaries", type=Path, default=None, metavar="DIR",
                   help="write each run's summary.json as DIR/<scenario file stem>.json")


# -- running ---------------------------------------------------------------------------------
def with_scenario(loaded: LoadedConfig, scenario_path: str | Path,
                  cell: str | None = None) -> LoadedConfig:
    """A copy of `loaded` that runs `scenario_path` (validated here) instead of its own
    scenario, optionally under another cell name (the key prefix on the bus)."""
    from vfd_hal.scenario import load_scenario

    path = Path(scenario_path).resolve()
    load_scenario(path)  # errors name the file, line and key
    model = loaded.model.model_copy(update={"scenario": str(path)}
                                    | ({"cell": cell} if cell else {}))
    return dataclasses.replace(loaded, model=model, scenario_path=path)


def suite_files(suite: Path) -> list[Path]:
    """The suite's scenario files, sorted by name."""
    if not suite.is_dir():
        raise FileNotFoundError(f"suite folder not found: {suite}")
    files = sorted([*suite.glob("*.yaml"), *suite.glob("*.yml")])
    if not files:
        raise FileNotFoundError(f"no scenario files (*.yaml) in {suite}")
    return files


def run_scenario(config_path: str, scenario_path: str, index: int = 0) -> dict[str, Any]:
    """Run one scenario of the suite; never raises (a failure becomes status "error")."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"file": str(scenario_path), "name": Path(scenario_path).stem}
    try:
        from vfd_hal.runtime.runner import CellRun
        from vfd_hal.scenario import load_scenario

        sc = load_scenario(scenario_path)
        row.update(name=sc.name, kind=describe(sc))
        loaded = load_config(config_path)
        # a cell name of its own keeps concurrent runs apart should the transport connect
        loaded = with_scenario(loaded, scenario_path, cell=f"{loaded.model.cell}-bench{index}")
        cell = CellRun(loaded, progress=False)
        summary = cell.run()
    except Exception as exc:  # noqa: BLE001 - one broken scenario must not stop the suite
        row.update(kind=row.get("kind", "?"), status="error", fault=f"{type(exc).__name__}: "
                   f"{exc}", traceback=traceback.format_exc(limit=3), summary=None,
                   wall_time_s=round(time.perf_counter() - t0, 3))
        return row
    events = summary.get("events")
    if events is None:  # a runner that does not list the nodes' health events yet
        events = [{"t_s": round(e.header.stamp, 6), "source": e.source, "kind": e.kind,
                   "severity": e.severity, "detail": e.detail}
                  for n in ("controller", "detector") if n in cell.nodes
                  for e in cell.nodes[n].health.events]
    status, fault = summary["status"], summary["fault"]
    fatal = next((e for e in events if e["severity"] == "fatal"), None)
    if status == "ok" and fatal is not None:  # a run that could not work is never ok
        status, fault = fatal["kind"], fatal["detail"]
    row.update(status=status, fault=fault, summary=summary, events=events,
               wall_time_s=round(time.perf_counter() - t0, 3))
    return row


def describe(sc) -> str:
    """Short label: the kind and what the tool meets along its path (step height change
    from start to end, crease angle, or flat)."""
    d = sc.surface.discontinuity
    if d.kind == "flat":
        label = "flat"
    elif d.kind == "step":
        surf = sc.surface_model()
        (x0, y0), (x1, y1) = sc.path.start_m, sc.path.end_m
        dz = 1e3 * float(surf.height(x1, y1) - surf.height(x0, y0))
        label = f"step {dz:+g}mm"
    else:
        label = f"crease {d.angle_deg:+g}deg"
    return label + (" +patch" if sc.surface.patches else "")


def run_suite(config_path: Path, files: list[Path], jobs: int = 1,
              progress: ProgressBar | None = None) -> list[dict[str, Any]]:
    """Run every file; rows in the order of `files`."""
    rows: list[dict[str, Any] | None] = [None] * len(files)
    if jobs <= 1:
        for i, f in enumerate(files):
            if progress:
                progress.start(f.stem)
            rows[i] = run_scenario(str(config_path), str(f), i)
            if progress:
                progress.finished(rows[i])
        return rows  # type: ignore[return-value]
    # spawn: each worker builds its own zenoh session and threads (fork would copy locks)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(run_scenario, str(config_path), str(f), i): i
                   for i, f in enumerate(files)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                rows[i] = fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker died (e.g. killed)
                rows[i] = {"file": str(files[i]), "name": files[i].stem, "kind": "?",
                           "status": "error", "fault": f"worker: {exc}", "summary": None,
                           "wall_time_s": None}
            if progress:
                progress.finished(rows[i])
    return rows  # type: ignore[return-value]


class ProgressBar:
    """A bar on stderr, one step per finished item (a scenario, an image): rewritten in
    place on a terminal, else one line per `every` finished items (and at the last)."""

    WIDTH = 24

    def __init__(self, total: int, stream=None, enabled: bool = True,
                 every: int = 1) -> None:
        # sys.stderr of the moment, not of the import (a test's capture may have replaced it)
        stream = sys.stderr if stream is None else stream
        self.total, self.stream, self.enabled = total, stream, enabled
        self.every = max(int(every), 1)
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.done = 0
        self.t0 = time.perf_counter()

    def _line(self, note: str) -> str:
        filled = round(self.WIDTH * self.done / max(self.total, 1))
        bar = "#" * filled + "-" * (self.WIDTH - filled)
        wall = time.perf_counter() - self.t0
        return f"[{bar}] {self.done}/{self.total} {wall:6.1f} s  {note}"

    def _emit(self, note: str, final: bool) -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r\033[K" + self._line(note) + ("\n" if final else ""))
            self.stream.flush()
        else:
            print(self._line(note), file=self.stream, flush=True)

    def start(self, name: str) -> None:
        if self.tty:
            self._emit(f"running {name}", final=False)

    def finished(self, row: dict) -> None:
        self.done += 1
        last = self.done == self.total
        if not self.tty and not last and self.done % self.every:
            return
        note = f"{row['name']}: {row['status']} ({row.get('wall_time_s') or 0:.1f} s)"
        self._emit(note, final=not self.tty or last)


# -- scoring ---------------------------------------------------------------------------------
def _ratio(num: int, den: int) -> float | None:
    return round(num / den, 4) if den else None


def _median(xs: list[float]) -> float | None:
    return round(statistics.median(xs), 3) if xs else None


def metrics(ev: dict) -> dict[str, Any]:
    """Precision, recall, localisation error and delay from one evaluation block
    ({tp, fp, fn, localization_error_mm, delay_ms}, as in the runner's summary)."""
    tp, fp, fn = int(ev["tp"]), int(ev["fp"]), int(ev["fn"])
    err, delay = list(ev["localization_error_mm"]), list(ev["delay_ms"])
    alarm = list(ev.get("alarm_delay_ms", []))
    return {"tp": tp, "fp": fp, "fn": fn,
            "precision": _ratio(tp, tp + fp), "recall": _ratio(tp, tp + fn),
            "localization_error_mm": {"median": _median(err),
                                      "max": round(max(err), 3) if err else None,
                                      "values": err},
            "delay_ms": {"median": _median(delay), "values": delay},
            "alarm_delay_ms": {"median": _median(alarm), "values": alarm}}


def score(row: dict) -> dict[str, Any]:
    """The JSON entry of one scenario (without the raw summary)."""
    out = {k: row.get(k) for k in ("name", "file", "kind", "status", "fault", "wall_time_s")}
    s = row.get("summary")
    if s is None:
        out.update(sim_time_s=None, ground_truth=None, fused=None, force_only=None)
        return out
    out.update(sim_time_s=s["duration_s"], ground_truth=len(s["ground_truth"]),
               real_time_factor=s.get("real_time_factor"))
    for p in PATHS:
        out[p] = metrics(s["evaluation"][p])
    return out


def overall(entries: list[dict]) -> dict[str, Any]:
    """Pooled counts, errors and delays over the scenarios that produced a summary."""
    scored = [e for e in entries if e.get("fused") is not None]
    out: dict[str, Any] = {
        "scenarios": len(entries),
        "ok": sum(e["status"] == "ok" for e in entries),
        "failed": [e["name"] for e in entries if e["status"] != "ok"],
        "pooled": len(scored)}
    for p in PATHS:
        ev = {"tp": 0, "fp": 0, "fn": 0, "localization_error_mm": [], "delay_ms": [],
              "alarm_delay_ms": []}
        for e in scored:
            m = e[p]
            for k in ("tp", "fp", "fn"):
                ev[k] += m[k]
            for k in ("localization_error_mm", "delay_ms", "alarm_delay_ms"):
                ev[k] += m[k]["values"]
        out[p] = metrics(ev)
    return out


def report(rows: list[dict], *, backend: str, config: Path, suite: Path, jobs: int,
           wall_s: float) -> dict[str, Any]:
    entries = [score(r) for r in rows]
    return {"bench": "detection", "backend": backend, "config": str(config),
            "suite": str(suite), "jobs": jobs, "scenarios": entries,
            "overall": overall(entries), "wall_time_s": round(wall_s, 3)}


# -- table -----------------------------------------------------------------------------------
def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def _cells(name: str, kind: str, m: dict[str, Any]) -> list[str]:
    cells = [name, kind]
    for p in PATHS:
        q = m.get(p)
        if q is None:
            cells += ["-"] * 5
            continue
        alarm = q.get("alarm_delay_ms", {}).get("median")
        cells += [f"{_f(q['precision'])}/{_f(q['recall'])}",
                  f"{q['tp']}/{q['fp']}/{q['fn']}",
                  f"{_f(q['localization_error_mm']['median'], '{:.1f}')}/"
                  f"{_f(q['localization_error_mm']['max'], '{:.1f}')}",
                  _f(q["delay_ms"]["median"], "{:.0f}"), _f(alarm, "{:.0f}")]
    return cells


def format_table(doc: dict[str, Any]) -> str:
    head = ["scenario", "kind", "fused P/R", "TP/FP/FN", "loc mm med/max", "delay ms",
            "alarm ms", "force P/R", "TP/FP/FN", "loc mm med/max", "delay ms", "alarm ms",
            "status"]
    body = [_cells(e["name"], e["kind"], e) + [e["status"]] for e in doc["scenarios"]]
    o = doc["overall"]
    body.append(_cells("OVERALL", f"{o['pooled']} runs", o) + [f"{o['ok']}/{o['scenarios']} ok"])
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]

    def line(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if i < 2 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(r, widths, strict=True))).rstrip()

    rule = "-" * len(line(head))
    lines = [line(head), rule, *map(line, body[:-1]), rule, line(body[-1])]
    for e in doc["scenarios"]:
        if e["fault"]:
            lines.append(f"{e['name']}: {e['status']}: {e['fault']}")
    lines.append(f"backend {doc['backend']} ({doc['config']}), {o['scenarios']} scenarios, "
                 f"{doc['wall_time_s']:.1f} s wall, {doc['jobs']} job(s)")
    return "\n".join(lines)


# -- entry point -----------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    config = args.config or BACKEND_CONFIGS[args.backend]
    if args.jobs < 1:
        print("vfd bench detection: --jobs must be ≥ 1", file=sys.stderr)
        return 2
    if args.random is not None and args.random < 1:
        print("vfd bench detection: --random must be ≥ 1", file=sys.stderr)
        return 2
    if args.random is None and args.write is not None:
        print("vfd bench detection: --write needs --random", file=sys.stderr)
        return 2
    tmp = None
    try:
        loaded = load_config(config)  # fail early on a broken cell config, before any run
        if args.random is not None:
            from vfd_hal.bench import random_suite

            folder = args.write
            if folder is None:
                tmp = tempfile.TemporaryDirectory(prefix="vfd-random-")
                folder = Path(tmp.name)
            K, w, h = random_suite.cell_camera(loaded)
            files = random_suite.write_suite(folder, args.random, args.seed, K, w, h,
                                             loaded.geometry.T_tool_camera())
            suite, source = folder, (f"random suite seed {args.seed} ("
                                     f"{random_suite.describe_ranges()})")
        else:
            suite = args.suite or DEFAULT_SUITE
            files, source = suite_files(suite), str(suite)
    except Exception as exc:  # noqa: BLE001 - a usage error, reported in one line
        print(f"vfd bench detection: {exc}", file=sys.stderr)
        return 2
    print(f"vfd bench detection: {len(files)} scenarios from {source}, backend "
          f"{args.backend}, {args.jobs} job(s)", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        rows = run_suite(config, files, args.jobs, ProgressBar(len(files)))
    finally:
        if tmp is not None:
            tmp.cleanup()
    doc = report(rows, backend=args.backend, config=config, suite=suite, jobs=args.jobs,
                 wall_s=time.perf_counter() - t0)
    if args.random is not None:
        doc["random"] = {"n": args.random, "seed": args.seed,
                         "written": str(args.write) if args.write is not None else None}
    if args.summaries is not None:
        args.summaries.mkdir(parents=True, exist_ok=True)
        for f, r in zip(files, rows, strict=True):
            if r.get("summary") is not None:
                (args.summaries / f"{f.stem}.json").write_text(
                    json.dumps(r["summary"], indent=2) + "\n")
    text = json.dumps(doc, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text if args.json else format_table(doc))
    return 0 if doc["overall"]["ok"] == len(files) else 1
