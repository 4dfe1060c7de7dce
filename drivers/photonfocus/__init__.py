"""Photonfocus CameraLink camera: images and GenICam (SFNC) settings through GenTL / harvesters."""

from vfd_drivers.photonfocus.driver import PhotonfocusCamera, PhotonfocusParams

__all__ = ["PhotonfocusCamera", "PhotonfocusParams"]
