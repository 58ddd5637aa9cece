"""Calibration of the visible-thermal camera pair: target detection, intrinsics, stereo."""

from labkit.core.errors import LabError


class CalibError(LabError):
    """The one exception type of the calib package: unusable images or too few views."""


__all__ = ["CalibError"]
