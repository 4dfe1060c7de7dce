"""`vfd analyze force FILE.csv`: the Kalman + GLR jump detector on a recorded force file.

CSV: a header row, then one sample per row. Columns `t,fz` or `t,fx,fy,fz,tx,ty,tz`
(s, N, N·m; names case-insensitive, any order, other columns ignored), any sample rate,
strictly increasing t. A malformed file raises InputError "FILE:LINE: what" (exit code 2).

--json prints only this document on stdout:
    {"file": str, "samples": int, "rate_hz": float, "axes": "z"|"xyz", "threshold": float,
     "measurement_noise": [σ per axis, N], "detectable_jump": [N per axis],
     "alarms": [{"t", "jump_time", "jump", "glr", "t_peak", "jump_vector"}, ...]}
(`t` where GLR crossed U, `glr` the episode's peak, `jump_time`/`jump` estimated at the peak).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
from array import array
from pathlib import Path

import numpy as np

from vfd_hal.errors import InputError
from vfd_hal.fusion.force import ForceAnalysis, ForceDetectorConfig, analyze_record
from vfd_hal.validation import read_regular_file

WRENCH_COLUMNS = ("fx", "fy", "fz", "tx", "ty", "tz")


def add_parser(sub) -> None:
    p = sub.add_parser("force", help="Kalman + GLR force jump detection on a CSV file",
                       description="Detect force jumps (paper §III) in a CSV with columns "
                       "t,fz or t,fx,fy,fz,tx,ty,tz.")
    add_arguments(p)
    p.set_defaults(func=run)


def _positive_finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number > 0")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="CSV file (header: t,fz or t,fx,fy,fz,tx,ty,tz)")
    p.add_argument("--threshold", type=_positive_finite, default=None, metavar="U",
                   help="GLR threshold U (default 1000)")
    p.add_argument("--axes", choices=("z", "xyz"), default="z",
                   help="forces to filter (xyz needs fx, fy columns)")
    p.add_argument("--window", type=int, default=None, help="hypothesised jump times, samples")
    p.add_argument("--model", choices=("level", "velocity"), default="level",
                   help="Kalman model of the force")
    p.add_argument("--json", action="store_true", help="print only a JSON document")
    p.add_argument("--plot", metavar="OUT.png", help="plot f_z and GLR vs time with U")


MAX_CSV_BYTES = 64 << 20  # 64 MiB: about a million wrench rows, 17 min at 1 kHz


def read_force_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """(t, forces, names): forces is (N, 1) [fz] or (N, 6) [fx..tz]. InputError if malformed.

    Only a regular file of at most MAX_CSV_BYTES is read (not a FIFO, /dev/zero, …)."""
    path = str(path)
    raw = read_regular_file(path, MAX_CSV_BYTES, lambda msg: InputError(f"{path}: cannot read: "
                                                                         f"{msg}"))
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise InputError(f"{path}:{line}: not UTF-8 text (byte 0x{raw[exc.start]:02x})") from None
    del raw
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    values, lines = array("d"), array("q")  # samples row by row; their line numbers
    try:
        for r in reader:
            n = reader.line_num
            if not any(c.strip() for c in r):
                continue
            if header is None:
                header, hline = r, n
                names, wanted, cols = _columns(path, hline, header)
                continue
            if len(r) != len(names):
                raise InputError(f"{path}:{n}: {len(r)} cells, header has {len(names)}")
            for j, c in enumerate(cols):
                cell = r[c].strip()
                try:
                    v = float(cell)
                except ValueError:
                    raise InputError(f"{path}:{n}: column {wanted[j]}: not a number: "
                                     f"{cell[:40]!r}") from None
                if not math.isfinite(v):
                    raise InputError(f"{path}:{n}: column {wanted[j]}: not finite: {cell!r}")
                values.append(v)
            lines.append(n)
    except csv.Error as exc:  # e.g. a field larger than csv.field_size_limit()
        raise InputError(f"{path}:{reader.line_num}: not CSV: {exc}") from None
    if header is None:
        raise InputError(f"{path}: empty file (expected a header t,fz or t,fx,fy,fz,tx,ty,tz)")
    data = np.frombuffer(values, dtype=np.float64).reshape(-1, len(wanted))
    if len(data) < 3:
        raise InputError(f"{path}: {len(data)} data rows, need at least 3")
    bad = np.flatnonzero(np.diff(data[:, 0]) <= 0)
    if bad.size:
        n = lines[int(bad[0]) + 1]
        raise InputError(f"{path}:{n}: t = {data[bad[0] + 1, 0]!r} is not after the previous "
                         f"t = {data[bad[0], 0]!r} (time must increase strictly)")
    return data[:, 0], data[:, 1:], wanted[1:]


def _columns(path: str, hline: int, header: list[str]):
    """(names, wanted columns, their indices) from the header row."""
    names = [c.strip().lower() for c in header]
    if "t" not in names or "fz" not in names:
        missing = [c for c in ("t", "fz") if c not in names]
        raise InputError(f"{path}:{hline}: missing column(s) {', '.join(missing)} "
                         f"in header {header[:20]}")
    if any(c in names for c in WRENCH_COLUMNS if c != "fz"):
        absent = [c for c in WRENCH_COLUMNS if c not in names]
        if absent:
            raise InputError(f"{path}:{hline}: wrench columns need all of "
                             f"{','.join(WRENCH_COLUMNS)}; missing {', '.join(absent)}")
        wanted = ("t",) + WRENCH_COLUMNS
    else:
        wanted = ("t", "fz")
    return names, wanted, [names.index(c) for c in wanted]


def _document(path: str, t: np.ndarray, res: ForceAnalysis) -> dict:
    m = res.series.model
    return {
        "file": path,
        "samples": int(len(t)),
        "rate_hz": 1.0 / res.config.period_s,
        "axes": res.config.axes,
        "threshold": res.config.threshold,
        "measurement_noise": [float(s) for s in m.sigma],
        "detectable_jump": [float(v) for v in np.sqrt(res.config.threshold / m.C[-1])],
        "alarms": [a.as_dict() for a in res.alarms],
    }


def _print_table(doc: dict) -> None:
    print(f"{doc['file']}: {doc['samples']} samples at {doc['rate_hz']:.6g} Hz, "
          f"axes {doc['axes']}, U = {doc['threshold']:g}, sigma = "
          f"{', '.join(f'{s:.4g}' for s in doc['measurement_noise'])} N, smallest detectable "
          f"jump {', '.join(f'{s:.3g}' for s in doc['detectable_jump'])} N")
    alarms = doc["alarms"]
    print(f"{len(alarms)} alarm(s)")
    if alarms:
        print(f"{'t [s]':>12} {'jump_time [s]':>14} {'jump [N]':>10} {'glr':>12}")
        for a in alarms:
            print(f"{a['t']:12.6f} {a['jump_time']:14.6f} {a['jump']:10.4f} {a['glr']:12.1f}")


def plot(path: str, t: np.ndarray, fz: np.ndarray, res: ForceAnalysis) -> None:
    """f_z and GLR against time with the threshold U (as the paper's Fig. 1 and 8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_f, ax_g) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    ax_f.plot(t, fz, lw=0.7)
    ax_f.set_ylabel("f_z [N]")
    ax_g.plot(t, res.series.glr, lw=0.7, label="GLR")
    ax_g.axhline(res.config.threshold, color="r", ls="--", lw=1,
                 label=f"U = {res.config.threshold:g}")
    for a in res.alarms:
        ax_f.axvline(a.jump_time, color="r", lw=0.6, alpha=0.6)
        ax_g.plot([a.t], [res.config.threshold], "rv")
    ax_g.set_ylabel("GLR")
    ax_g.set_xlabel("t [s]")
    ax_g.legend(loc="upper right")
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise InputError(f"{path}: cannot write plot: {exc}") from exc
    finally:
        plt.close(fig)


def run(args: argparse.Namespace) -> int:
    t, forces, names = read_force_csv(args.file)
    if args.axes == "xyz" and names == ("fz",):
        raise InputError(f"{args.file}: --axes xyz needs columns fx,fy,fz,tx,ty,tz")
    params: dict = {"axes": args.axes, "model": args.model}
    if args.threshold is not None:
        params["threshold"] = args.threshold
    if args.window is not None:
        params["window"] = args.window
    try:
        cfg = ForceDetectorConfig(**params)
    except ValueError as exc:
        raise InputError(f"bad detector parameter: {exc}") from exc
    res = analyze_record(t, forces if forces.shape[1] == 6 else forces[:, 0], cfg)
    doc = _document(args.file, t, res)
    if args.plot:
        plot(args.plot, t, forces[:, names.index("fz")], res)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        _print_table(doc)
        if args.plot:
            print(f"plot: {args.plot}")
    return 0
