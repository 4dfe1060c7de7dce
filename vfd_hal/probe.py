"""`vfd probe`: does each device of a cell answer, and how? (the first step of bring-up)

For each device the probe opens the configured backend, configures and activates it, then
only reads, at the device's configured rate, for a few seconds; it never writes a
command (the arm gets no twist, the laser stays off). It reports:

* identity: `Device.identity()` — model, serial, firmware, calibration index, units and the
  latest status and fault bits, as far as the device tells them;
* rate and jitter of the distinct samples it got (a sample is new when its header's
  stamp or sequence number changed), the device's own counter rate where the header
  carries one (PA-10 cycles, camera frame ids), and the time a read takes;
* the last sample (joints and tool pose, wrench, frame statistics, laser state), and for
  a camera that frame as a PNG;
* a verdict: `ok`; `timeout` (the device did not answer: a configure or read timed out,
  or no new sample came for the device's `timeout_ms`); `fault` (the device reported a
  fault, or the arm's joints moved although nothing commanded them); `error` (the backend
  cannot be opened here: missing package, bad params, wrong state).

The probe runs devices one after the other on wall time; simulated backends share one
world as in `vfd run`, and configs whose drivers emulate their devices get the same
hardware-in-the-loop plant.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vfd_hal import registry
from vfd_hal.config import LoadedConfig
from vfd_hal.device import Device, DeviceContext, State
from vfd_hal.emulation import emulates
from vfd_hal.errors import BackendError, DeviceFault, DeviceTimeout, LifecycleError
from vfd_hal.types import ArmState, Image, LaserState, Wrench

DEVICES = ("arm", "ft", "camera", "laser")
ARM_STILL_RAD = 0.01  # joints moving more than this (0.57°) unbidden fail the probe
SLOW_FRACTION = 0.9   # a rate below this fraction of the configured one is a warning


@dataclass
class ProbeResult:
    """What the probe found out about one device (see the module docstring)."""

    device: str
    backend: str
    verdict: str = "ok"
    reason: str | None = None
    identity: dict[str, Any] = field(default_factory=dict)
    requested_rate_hz: float = 0.0
    duration_s: float = 0.0
    reads: int = 0
    samples: int = 0
    rate_hz: float | None = None
    interval_ms: dict[str, float] | None = None
    jitter_ms: float | None = None
    device_rate_hz: float | None = None
    read_ms: dict[str, float] | None = None
    last_sample: dict[str, Any] | None = None
    frame_path: str | None = None
    state: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.verdict == "ok"

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def line(self) -> str:
        """The one-line verdict."""
        head = f"{self.device:7s} {self.backend:12s} {self.verdict.upper():8s}"
        if not self.ok:
            return f"{head} {self.reason}"
        parts = [f"{self.rate_hz:.1f} Hz" if self.rate_hz is not None else "no rate"]
        if self.warnings:
            parts.append(f"{len(self.warnings)} warning(s)")
        if self.jitter_ms is not None:
            parts.append(f"jitter {self.jitter_ms:.2f} ms")
        if self.device_rate_hz is not None:
            parts.append(f"device counter {self.device_rate_hz:.1f} Hz")
        ident = self.identity
        for k in ("model", "serial", "firmware"):
            if ident.get(k):
                parts.append(f"{k} {ident[k]}" if k != "model" else str(ident[k]))
        return f"{head} " + ", ".join(parts)


def _stats_ms(x: np.ndarray) -> dict[str, float]:
    return {"median": round(float(np.median(x)) * 1e3, 3),
            "p99": round(float(np.percentile(x, 99)) * 1e3, 3),
            "max": round(float(np.max(x)) * 1e3, 3)}


def _rounded(v: np.ndarray, nd: int = 6) -> list[float]:
    return [round(float(x), nd) for x in np.asarray(v).ravel()]


def summarize_sample(sample: Any) -> dict[str, Any]:
    """A JSON-able digest of one sample of any device kind."""
    if isinstance(sample, ArmState):
        j = sample.joints
        return {"type": "ArmState", "joints": list(j.name), "position_rad": _rounded(j.position),
                "velocity_rad_s": _rounded(j.velocity), "effort": _rounded(j.effort, 4),
                "tool_position_m": _rounded(sample.tool_pose.position),
                "tool_orientation_xyzw": _rounded(sample.tool_pose.orientation),
                "frame": sample.tool_pose.header.frame_id or sample.header.frame_id}
    if isinstance(sample, Wrench):
        return {"type": "Wrench", "force_n": _rounded(sample.force, 4),
                "torque_nm": _rounded(sample.torque, 5),
                "frame": sample.header.frame_id}
    if isinstance(sample, Image):
        d = np.asarray(sample.data)
        out = {"type": "Image", "width": sample.width, "height": sample.height,
               "encoding": sample.encoding, "seq": sample.header.seq,
               "grey_min": int(d.min()), "grey_mean": round(float(d.mean()), 2),
               "grey_max": int(d.max())}
        if sample.intrinsics is not None:
            k = sample.intrinsics
            out["intrinsics_px"] = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}
        return out
    if isinstance(sample, LaserState):
        return {"type": "LaserState", "on": bool(sample.on)}
    return {"type": type(sample).__name__, "repr": repr(sample)[:200]}


def _sample_key(sample: Any) -> tuple[float, int] | None:
    h = getattr(sample, "header", None)
    return None if h is None else (float(h.stamp), int(h.seq))


def _identity(dev: Device) -> dict[str, Any]:
    try:
        ident = dev.identity()
    except Exception as exc:  # noqa: BLE001 - the probe reports, it does not crash
        return {"backend": dev.describe(), "identity_error": f"{type(exc).__name__}: {exc}"}
    return ident if isinstance(ident, dict) else {"identity": repr(ident)}


def probe_device(dev: Device, name: str, backend: str, *, rate_hz: float, duration_s: float,
                 timeout_s: float, frame_dir: Path | None = None,
                 after_configure: Callable[[Device], None] | None = None,
                 sleep: Callable[[float], None] = time.sleep,
                 now: Callable[[], float] = time.monotonic) -> ProbeResult:
    """Configure, activate and read `dev` for `duration_s` at `rate_hz`; never write.

    `after_configure` (tests) runs once the device is active, before the readings.
    The device is deactivated and closed whatever happens.
    """
    res = ProbeResult(name, backend, requested_rate_hz=rate_hz)
    try:
        _run_probe(dev, res, rate_hz, duration_s, timeout_s, frame_dir, after_configure,
                   sleep, now)
    except DeviceTimeout as exc:
        res.verdict, res.reason = "timeout", str(exc)
    except DeviceFault as exc:
        res.verdict, res.reason = "fault", str(exc)
    except (BackendError, LifecycleError) as exc:
        res.verdict, res.reason = "error", str(exc)
    except Exception as exc:  # noqa: BLE001 - any backend failure is a verdict, not a crash
        res.verdict, res.reason = "error", f"{type(exc).__name__}: {exc}"
    finally:
        res.state = dev.state.value
        if not res.identity and dev.state is not State.UNCONFIGURED:
            res.identity = _identity(dev)
        try:
            dev.deactivate()
        except Exception as exc:  # noqa: BLE001
            if res.ok:
                res.verdict, res.reason = "fault", f"deactivate failed: {exc}"
        finally:
            dev.close()
    if not res.identity:
        res.identity = {"backend": dev.describe()}
    return res


def _run_probe(dev, res, rate_hz, duration_s, timeout_s, frame_dir, after_configure,
               sleep, now) -> None:
    dev.configure()
    dev.activate()
    if after_configure is not None:
        after_configure(dev)
    period = 1.0 / rate_hz
    t_start = now()
    t_end = t_start + duration_s
    last_new = t_start
    prev_key: tuple[float, int] | None = None
    stamps: list[float] = []
    seqs: list[int] = []
    read_s: list[float] = []
    first: Any = None
    last: Any = None
    deadline = t_start
    while True:
        t0 = now()
        if t0 >= t_end:
            break
        sample = dev.read()
        t1 = now()
        res.reads += 1
        read_s.append(t1 - t0)
        key = _sample_key(sample) if sample is not None else None
        if sample is not None and (key is None or key != prev_key):
            prev_key = key
            stamps.append(t1)
            if key is not None:
                seqs.append(key[1])
            last_new = t1
            if first is None:
                first = sample
            last = sample
        elif t1 - last_new > timeout_s:
            what = "no sample yet" if last is None else "no new sample"
            raise DeviceTimeout(f"{dev.describe()}: {what} for {1e3 * (t1 - last_new):.0f} ms "
                                f"(timeout {1e3 * timeout_s:.0f} ms) after {res.reads} reads")
        deadline += period
        delay = deadline - now()
        if delay > 0:
            sleep(delay)
        else:
            deadline = now()  # late: do not burst to catch up
    res.duration_s = round(now() - t_start, 3)
    res.samples = len(stamps)
    res.identity = _identity(dev)
    if read_s:
        res.read_ms = _stats_ms(np.asarray(read_s))
    if len(stamps) >= 2:
        dt = np.diff(np.asarray(stamps))
        res.rate_hz = round((len(stamps) - 1) / (stamps[-1] - stamps[0]), 2)
        res.interval_ms = _stats_ms(dt)
        res.jitter_ms = round(float(np.std(dt)) * 1e3, 3)
        if len(seqs) >= 2 and seqs[-1] > seqs[0] and all(np.diff(seqs) >= 0):
            res.device_rate_hz = round((seqs[-1] - seqs[0]) / (stamps[-1] - stamps[0]), 2)
        if res.rate_hz < SLOW_FRACTION * rate_hz:
            res.warnings.append(
                f"{res.rate_hz:.1f} Hz of the {rate_hz:g} Hz configured (read() takes "
                f"{res.read_ms['median']:.2f} ms median, {res.read_ms['p99']:.2f} ms p99)")
    if last is None:
        raise DeviceTimeout(f"{dev.describe()}: no sample in {duration_s:g} s of reading")
    res.last_sample = summarize_sample(last)
    if isinstance(last, Image) and frame_dir is not None:
        res.frame_path = str(save_frame(last, frame_dir / f"{res.device}.png"))
    if isinstance(first, ArmState) and isinstance(last, ArmState):
        moved = float(np.max(np.abs(last.joints.position - first.joints.position)))
        res.last_sample["moved_rad"] = round(moved, 6)
        if moved > ARM_STILL_RAD:
            raise DeviceFault(f"{dev.describe()}: the joints moved by {math.degrees(moved):.2f}° "
                              f"during the probe although nothing commanded them (brakes, "
                              f"gravity compensation or another client driving the arm?)")


def save_frame(img: Image, path: Path) -> Path:
    """Write a frame as PNG (grey, or colour converted from RGB); the path written."""
    import cv2

    data = np.asarray(img.data)
    if data.ndim == 3 and img.encoding.lower().startswith("rgb"):
        data = cv2.cvtColor(data, cv2.COLOR_RGB2BGR)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), data):
        raise OSError(f"cannot write {path}")
    return path


def cell_context(loaded: LoadedConfig, clock: Callable[[], float]) -> DeviceContext:
    """The DeviceContext `vfd run` gives a cell's devices: scenario, base folder, seed, and
    the hardware-in-the-loop plant when a driver emulates its device."""
    scenario = None
    if loaded.scenario_path is not None:
        from vfd_hal.scenario import load_scenario

        scenario = load_scenario(loaded.scenario_path)
    ctx = DeviceContext(clock=clock, scenario=scenario, base_dir=loaded.base_dir,
                        seed=loaded.model.seed)
    if scenario is not None and any(emulates(p) for p in loaded.device_params.values()):
        registry.load_plant("hil")(ctx, loaded.device_params)
    return ctx


def probe_config(loaded: LoadedConfig, devices: tuple[str, ...] = DEVICES, *,
                 duration_s: float = 3.0, rate_hz: float | None = None,
                 timeout_ms: float | None = None, frame_dir: Path | None = None,
                 context: DeviceContext | None = None,
                 after_configure: dict[str, Callable[[Device], None]] | None = None,
                 laser_on: bool = False) -> list[ProbeResult]:
    """Probe the named devices of a cell config, one after the other.

    Rates and read timeouts default to the config's (`rate_hz`, `timeout_ms` per device;
    the timeout is at least three periods). `laser_on`: while the camera is probed the
    laser is switched on (to see the rings; the only command a probe can send) and off
    again afterwards, whatever happens.
    """
    t0 = time.monotonic()
    ctx = context or cell_context(loaded, lambda: time.monotonic() - t0)
    out = []
    for name in devices:
        dc = getattr(loaded.model.devices, name)
        rate = rate_hz or dc.rate_hz
        timeout_s = max((timeout_ms or dc.timeout_ms) * 1e-3, 3.0 / rate)
        try:
            cls = registry.load(name, dc.backend)
            dev = cls(loaded.device_params[name], ctx)
        except Exception as exc:  # noqa: BLE001 - cannot even build it: an error verdict
            out.append(ProbeResult(name, dc.backend, "error", f"{exc}", requested_rate_hz=rate))
            continue
        laser = _laser_on(loaded, ctx) if laser_on and name == "camera" else None
        try:
            out.append(probe_device(dev, name, dc.backend, rate_hz=rate, duration_s=duration_s,
                                    timeout_s=timeout_s, frame_dir=frame_dir,
                                    after_configure=(after_configure or {}).get(name)))
        finally:
            if laser is not None:
                laser.close()  # the laser's safe state: off
        if laser is not None:
            out[-1].warnings.append("taken with the laser on")
    return out


def _laser_on(loaded: LoadedConfig, ctx: DeviceContext) -> Device:
    """The config's laser, active and emitting (the caller closes it: off)."""
    from vfd_hal.types import LaserCommand

    dc = loaded.model.devices.laser
    laser = registry.load("laser", dc.backend)(loaded.device_params["laser"], ctx)
    try:
        laser.configure()
        laser.activate()
        laser.write(LaserCommand(True))
    except BaseException:
        laser.close()
        raise
    return laser
