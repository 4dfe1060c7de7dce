"""vfd-hal: hardware abstraction, real-time loop and the paper's discontinuity detector.

Importing vfd_hal imports no hardware library and no pybullet; backends load lazily when
chosen (see `vfd_hal.registry`).
"""

from vfd_hal.device import Arm, Camera, DeviceContext, ForceTorqueSensor, Laser, State
from vfd_hal.errors import (
    BackendError,
    ConfigError,
    DeviceFault,
    DeviceTimeout,
    InputError,
    LifecycleError,
    ParamsError,
    VfdError,
)
from vfd_hal.registry import open_device

__version__ = "0.1.0"

__all__ = [
    "Arm", "Camera", "ForceTorqueSensor", "Laser", "DeviceContext", "State", "open_device",
    "VfdError", "ConfigError", "BackendError", "LifecycleError", "DeviceFault",
    "DeviceTimeout", "InputError", "ParamsError", "__version__",
]
