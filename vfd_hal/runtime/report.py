"""The short human report that `vfd run` prints at the end."""

from __future__ import annotations

from pathlib import Path


def print_report(summary: dict, files: list[Path]) -> None:
    ev = summary["evaluation"]
    print(f"status: {summary['status']}" + (f" ({summary['reason']})" if summary["reason"] else ""))
    print(f"simulated {summary['duration_s']:.2f} s in {summary['wall_time_s']:.1f} s wall "
          f"(real-time factor {summary['real_time_factor']})")
    for g in summary["ground_truth"]:
        x, y, _ = g["position_m"]
        print(f"ground truth: discontinuity at ({1e3 * x:.1f}, {1e3 * y:.1f}) mm, "
              f"t = {g['t_s']:.3f} s")
    for name, key in (("fused detections", "fused"), ("force-only alarms", "force_only")):
        e = ev[key]
        err = ", ".join(f"{v:.1f}" for v in e["localization_error_mm"]) or "-"
        print(f"{name:18s}: TP {e['tp']}  FP {e['fp']}  FN {e['fn']}  error (mm): {err}")
    for d in summary["detections"]:
        x, y, _ = d["position_m"]
        print(f"  detection t = {d['t_s']:.3f} s at ({1e3 * x:.1f}, {1e3 * y:.1f}) mm, "
              f"GLR {d['glr']:.0f}")
    for s in summary["safety"]:
        print(f"  safety: {s['kind']} at {s['t_s']:.3f} s: {s['detail']}")
    for e in summary["events"]:
        if e["severity"] != "info":
            print(f"  {e['severity']}: {e['source']} {e['kind']} at {e['t_s']} s: {e['detail']}")
    print("nodes:  " + "  ".join(
        f"{n} {v['cycles']}×{v['rate_hz']:g}Hz " + (
            "(remote)" if v.get("remote") else f"exec p50 {v['exec_p50_us']:.0f}µs")
        for n, v in summary["nodes"].items()))
    for f in files:
        print(f"wrote {f}")
