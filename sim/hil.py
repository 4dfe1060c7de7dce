"""The plant of a hardware-in-the-loop run: the real drivers talk to device emulators, and
the emulators are fed by the mock cell's models.

* The PA-10 emulator integrates the commanded joint speeds (it is the arm); it starts at the
  scenario's start configuration (`context.shared["pa10.emulate_q0"]`). The driver shares
  the joints of the emulator's latest reply (`context.shared["pa10.joints"]`).
* The mock world takes its joints from there instead of integrating them.
* The ATI Net CAN emulator serves the contact wrench of the mock world
  (`context.shared["ft.wrench_source"]`), which the driver then reads over CAN.
* The laser driver switches an emulated TTL line; the mock camera draws the rings while
  that line is on.
* In a supervised multi-process run each process has its own copy of this plant: where the
  arm or the laser runs in another process, its joints / its on-off state come from the
  bus (`arm/state`, `laser/state`: `context.shared["pa10.joints"]`, `["laser.on"]`, set by
  vfd_hal.runtime.runner), as the real devices are coupled by the physical world.
* The camera stays the mock renderer (a GenTL simulator producer cannot show this scene);
  the photonfocus driver runs against TLSimu in its own tests.
"""

from __future__ import annotations

import numpy as np

from vfd_sim.world import shared_world, start_configuration


def install(context, device_params: dict) -> None:
    """Wire the emulators of this process to the scenario's models."""
    world = shared_world(context)
    laser = device_params.get("laser")
    spec = getattr(laser, "line", "")
    if "laser.on" in context.shared:  # the laser is in another process: its laser/state
        world.laser_source = context.shared["laser.on"]
    elif spec.startswith("emulated:"):
        from vfd_drivers.lasiris.emulator import get_line

        name, active_low = spec.partition(":")[2], laser.active_low
        world.laser_source = lambda: get_line(name).level != active_low
    context.shared["pa10.emulate_q0"] = start_configuration(context.scenario)

    def joints() -> tuple[np.ndarray, np.ndarray]:
        source = context.shared.get("pa10.joints")
        state = source() if source is not None else None
        if state is None:  # the arm is not up yet: hold the start configuration
            return world.q, np.zeros(7)
        return state

    world.q_source = joints

    def wrench() -> np.ndarray:
        force, torque = world.sensor_wrench(context.now())
        return np.concatenate([force, torque])

    context.shared["ft.wrench_source"] = wrench
