"""Calibration of the visible-thermal camera pair: target detection, intrinsics, stereo."""


class CalibError(Exception):
    """The one exception type of the calib package: unusable images or too few views."""


__all__ = ["CalibError"]
