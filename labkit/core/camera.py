"""Camera intrinsics: a small dataclass over the conventions of :mod:`labkit.geometry`."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from labkit.core import geometry as geo
from labkit.core.errors import LabError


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
            raise LabError(f"camera image size must be positive, got {self.width}x{self.height}")
        if not (np.isfinite(K).all() and np.isfinite(dist).all()):
            raise LabError("camera intrinsics contain NaN or infinity")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise LabError(f"camera focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
        if dist.size not in (4, 5, 8):
            raise LabError(f"distortion needs 4, 5 or 8 coefficients, got {dist.size}")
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

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) unit-depth rays (x/z, y/z, 1), camera frame, of every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        xy = self.undistort_pixels(np.stack([u.ravel(), v.ravel()], -1))
        return np.concatenate([xy, np.ones((len(xy), 1))], 1).reshape(self.height, self.width, 3)

    def pinhole_cover(self, supersample: float = 1.0, margin_px: float = 2.0
                      ) -> tuple[Camera, np.ndarray, np.ndarray]:
        """An ideal pinhole camera, ``supersample`` times this one's focal length, whose image
        covers every distorted pixel of this one, and the ``cv2.remap`` maps ((H, W) float32
        each) that resample a pinhole image into this camera exactly.

        The pinhole principal point sits a whole number of pixels from the (scaled) output
        one, so near the optical axis the maps hit pixel centres and nearest-neighbour
        sampling of masks and part ids is unbiased.
        """
        xy = self.pixel_rays()[..., :2].reshape(-1, 2)
        if not np.isfinite(xy).all():
            raise LabError("the lens distortion cannot be inverted over the image")
        f = self.K[0, 0] * supersample
        fy = self.K[1, 1] * supersample
        cx = self.K[0, 2] * supersample
        cy = self.K[1, 2] * supersample
        x0 = -(cx + np.ceil(-xy[:, 0].min() * f + margin_px - cx))
        y0 = -(cy + np.ceil(-xy[:, 1].min() * fy + margin_px - cy))
        x1, y1 = xy[:, 0].max() * f + margin_px, xy[:, 1].max() * fy + margin_px
        Wr, Hr = int(np.ceil(x1 - x0)) + 1, int(np.ceil(y1 - y0)) + 1
        if Wr * Hr > 64e6:
            raise LabError(f"the undistorted view would be {Wr}x{Hr} px: is the distortion "
                           "plausible?")
        K = np.array([[f, 0.0, -x0], [0, fy, -y0], [0, 0, 1.0]])
        map_x = (K[0, 0] * xy[:, 0] + K[0, 2]).reshape(self.height, self.width)
        map_y = (K[1, 1] * xy[:, 1] + K[1, 2]).reshape(self.height, self.width)
        return (Camera(Wr, Hr, K, np.zeros(5)), map_x.astype(np.float32),
                map_y.astype(np.float32))

    def pinhole_inside(self) -> tuple[Camera, np.ndarray, np.ndarray]:
        """An ideal pinhole camera of this one's size whose every pixel sees through this
        one's image (no black border), and the ``cv2.remap`` maps ((H, W) float32 each,
        distorted pixel coordinates) that resample this camera's image into it.

        Starts from ``cv2.getOptimalNewCameraMatrix`` with alpha 0, whose sparse border
        samples can leave a sliver outside the image under strong distortion; the pinhole
        is then zoomed about the image centre until every map sample lies on the image."""
        size = self.size
        K, _ = cv2.getOptimalNewCameraMatrix(self.K, self.dist, size, 0.0, size)
        centre = np.array([(self.width - 1) / 2, (self.height - 1) / 2])
        for _ in range(200):
            map_x, map_y = cv2.initUndistortRectifyMap(self.K, self.dist, None, K, size,
                                                       cv2.CV_32FC1)
            if (map_x.min() >= 0 and map_y.min() >= 0 and map_x.max() <= self.width - 1
                    and map_y.max() <= self.height - 1):
                return Camera(self.width, self.height, K, np.zeros(5)), map_x, map_y
            K = K.copy()
            K[:2, :2] *= 1.002
            K[:2, 2] = centre + (K[:2, 2] - centre) * 1.002
        raise LabError("no pinhole view lies inside the image: is the distortion plausible?")
