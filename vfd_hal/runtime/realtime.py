"""Real-time settings of a node process: CPU affinity, SCHED_FIFO, garbage collector, memory.

What the project does by itself (per node, from the config's `realtime:` block):

* `cpus`: `os.sched_setaffinity` (e.g. keep the arm's process on an isolated core);
* `priority`: SCHED_FIFO at that priority (1–99) via `os.sched_setscheduler`; needs
  CAP_SYS_NICE or an rtprio limit (`/etc/security/limits.conf`: `@realtime - rtprio 90`);
* `gc`: `freeze` (default: `gc.freeze()` after start-up, so the objects built so far are
  never scanned again and collections stay short) or `disable` (no automatic collection in
  the hot loop; the node collects nothing itself, so use it only for short runs) or
  `default`;
* `lock_memory`: `mlockall(MCL_CURRENT | MCL_FUTURE)` (no page faults from swapping); needs
  CAP_IPC_LOCK or a memlock limit.

What it cannot do: a PREEMPT_RT kernel, `isolcpus=`/`nohz_full=` boot parameters and IRQ
affinity are the machine's; docs/realtime.md says how. Where a setting is not permitted the
node runs anyway and the reason is reported (never silently).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import threading
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

MCL_CURRENT, MCL_FUTURE = 1, 2
THREAD_STACK_LOCKED = 512 * 1024


class RealtimeConfig(BaseModel):
    """The `realtime:` block of a node in a cell config."""

    model_config = ConfigDict(extra="forbid")

    cpus: list[int] | None = Field(None, description="CPU affinity (core numbers)")
    priority: int | None = Field(None, ge=1, le=99, description="SCHED_FIFO priority")
    gc: Literal["default", "freeze", "disable"] = Field(
        "freeze", description="garbage collector in the hot loop")
    lock_memory: bool = Field(False, description="mlockall the process's memory")


def apply(cfg: RealtimeConfig) -> dict[str, str]:
    """Apply what is permitted; returns {setting: "ok" | the reason it was not applied}."""
    out: dict[str, str] = {}
    if cfg.cpus:
        try:
            os.sched_setaffinity(0, set(cfg.cpus))
            out["cpus"] = "ok"
        except (OSError, ValueError) as exc:
            out["cpus"] = f"not applied: {exc}"
    if cfg.priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.priority))
            out["priority"] = "ok"
        except PermissionError:
            out["priority"] = ("not applied: SCHED_FIFO needs CAP_SYS_NICE or an rtprio limit "
                               "(limits.conf: '@realtime - rtprio 90')")
        except OSError as exc:
            out["priority"] = f"not applied: {exc}"
    if cfg.lock_memory:
        # with MCL_FUTURE every new thread's stack is faulted in and locked at creation,
        # while the creating thread holds the interpreter lock: the default 8 MiB stacks
        # stalled a 2 ms driver thread for tens of ms; 512 KiB is ample for our threads
        threading.stack_size(THREAD_STACK_LOCKED)
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            out["lock_memory"] = "ok"
        else:
            err = ctypes.get_errno()
            out["lock_memory"] = (f"not applied: mlockall: {os.strerror(err)} (needs "
                                  "CAP_IPC_LOCK or a memlock limit)")
    return out


def enter_hot_loop(cfg: RealtimeConfig) -> None:
    """Called once start-up is done, right before the node's loop starts."""
    # no gc.collect() here: a full collection holds the interpreter lock for tens of ms,
    # long enough for a driver thread of this process to miss its device's watchdog
    if cfg.gc == "freeze":
        gc.freeze()  # a list splice: the objects built so far are never scanned again
    elif cfg.gc == "disable":
        gc.disable()
