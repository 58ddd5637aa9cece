"""Camera intrinsics: a small dataclass over the conventions of :mod:`labkit.geometry`."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from labkit import geometry as geo
from labkit.errors import LabkitError


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV lens distortion.

    width, height: image size in pixels.  K: (3, 3) float64 intrinsics (pixels; integer pixel
    coordinates are pixel centres, as in OpenCV).  dist: (5,) or (8,) float64 OpenCV
    coefficients (k1, k2, p1, p2, k3[, k4, k5, k6]).
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        K = np.asarray(self.K, np.float64).reshape(3, 3)
        dist = np.asarray(self.dist, np.float64).ravel()
        if self.width <= 0 or self.height <= 0:
            raise LabkitError(f"camera image size must be positive, got {self.width}x{self.height}")
        if not (np.isfinite(K).all() and np.isfinite(dist).all()):
            raise LabkitError("camera intrinsics contain NaN or infinity")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise LabkitError(f"camera focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
        if dist.size not in (4, 5, 8):
            raise LabkitError(f"distortion needs 4, 5 or 8 coefficients, got {dist.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, the order OpenCV functions take."""
        return self.width, self.height

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """(..., N, 3) camera-frame points (m) -> (..., N, 2) distorted pixel coordinates."""
        return geo.project_points(p_cam, self.K, self.dist)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels -> (N, 2) normalised undistorted coordinates (x/z, y/z).

        Iterates to 1e-12 so the inverse is exact to far below a pixel, even far off-axis.
        """
        uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xy = cv2.undistortPoints(uv, self.K, self.dist, R=None, P=None, criteria=crit)
        return xy.reshape(-1, 2)

    def scaled(self, factor: float) -> Camera:
        """The same camera imaging at ``factor`` times the resolution (pixel centres kept)."""
        S = np.diag([factor, factor, 1.0])
        K = S @ self.K
        # Pixel centres: u' + 0.5 = factor * (u + 0.5).
        K[0, 2] = factor * (self.K[0, 2] + 0.5) - 0.5
        K[1, 2] = factor * (self.K[1, 2] + 0.5) - 0.5
        return Camera(round(self.width * factor), round(self.height * factor), K, self.dist)
