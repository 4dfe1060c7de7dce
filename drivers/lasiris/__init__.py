"""LASIRIS laser through a TTL line (GPIO via gpiod, serial RTS/DTR via pyserial, emulator)."""

from vfd_drivers.lasiris.driver import LasirisLaser, LasirisParams

__all__ = ["LasirisLaser", "LasirisParams"]
