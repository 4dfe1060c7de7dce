"""Photonfocus CameraLink camera: GenTL (harvesters) image path, clser register control."""

from vfd_drivers.photonfocus.driver import PhotonfocusCamera, PhotonfocusParams

__all__ = ["PhotonfocusCamera", "PhotonfocusParams"]
