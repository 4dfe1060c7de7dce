"""`vfd calibrate truth CONFIG`: a simulated cell's true geometry, in the calibration format.

A simulated camera backend knows what it renders with: its intrinsics, the camera's mount
on the flange, the tool and sensor mounts of the arm model and the laser's rings. It says
so through an optional `true_calibration()` method (the built-in `mock` and `pybullet`
cameras have it; a plugin's simulated camera can add it). The file it gives is complete
(every section), so a config naming it runs on exactly the simulated truth — the same
code path a real cell's measured files take.
"""

from __future__ import annotations

import time

from vfd_hal import registry
from vfd_hal.calibration import Calibration
from vfd_hal.config import LoadedConfig
from vfd_hal.errors import InputError


def true_calibration(loaded: LoadedConfig) -> Calibration:
    """The true calibration of the config's (simulated) camera and cell."""
    from vfd_hal.probe import cell_context

    dc = loaded.model.devices.camera
    cls = registry.load("camera", dc.backend)
    if not callable(getattr(cls, "true_calibration", None)):
        raise InputError(f"{loaded.path}: camera backend {dc.backend!r} does not know a true "
                         f"calibration (a real camera must be calibrated: `vfd calibrate "
                         f"camera`, `hand-eye`, `laser`); truth needs a simulated camera "
                         f"such as mock or pybullet")
    t0 = time.monotonic()
    dev = cls(loaded.device_params["camera"], cell_context(loaded, lambda: time.monotonic() - t0))
    try:
        dev.configure()
        cal = dev.true_calibration()
    finally:
        dev.close()
    if not isinstance(cal, Calibration):
        raise InputError(f"camera backend {dc.backend!r}: true_calibration() returned "
                         f"{type(cal).__name__}, not a Calibration")
    return cal
