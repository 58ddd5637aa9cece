"""What a render is made of and gives back, independent of the GL backend."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class RenderResult:
    """One rendered frame in the distorted camera.

    colour: (H, W, 3) uint8 or None.  depth: (H, W) float32 metres along the optical axis
    (z in the camera frame), 0 where nothing was hit.  mask: (H, W) bool, True on any
    object.  parts: (H, W) uint16 part id (0 background) or None.
    """

    depth: np.ndarray | None
    mask: np.ndarray
    colour: np.ndarray | None = None
    parts: np.ndarray | None = None


@dataclass(frozen=True)
class Light:
    """A light for colour renders.  kind: 'directional' | 'point' | 'spot'.  T_cam_light:
    (4, 4) pose in the OpenCV camera frame; the light shines along its +z axis.  colour: RGB
    in [0, 1]; intensity: pyrender units (W for point/spot, lux for directional)."""

    kind: str
    T_cam_light: np.ndarray
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 3.0
    inner_cone: float = 0.0
    outer_cone: float = np.pi / 4


def area_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor`` x ``factor`` blocks: a render at ``Camera.scaled(factor)`` becomes
    the sensor image, each pixel integrating the light over its area (edges antialiased,
    pixel centres kept)."""
    if factor == 1:
        return img
    h, w = img.shape[0] // factor, img.shape[1] // factor
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
