"""Online augmentation: photometric changes and camera-rotation perturbations.

A rotation R_p of the camera about its centre moves every image point by the homography
H = K R_p K^-1 and changes the label to T_ct' = R_p T_ct.  The warp uses the pinhole K of
the network input (the small residual lens distortion is ignored for these small angles).

A zoom by s about the image of the target origin moves the target along its line of sight
to t / s with R unchanged (the viewing direction in the target frame is kept).  It is exact
for the target origin and weak-perspective for the rest: a point at depth offset d from the
origin lands off by about (s - 1) d / z of its distance from the origin's image, a few
percent of the target's image size for the 1:4 mock-up at 2-4 m.  It breaks the link
between attitude and range that a handful of training sequences otherwise teaches.
"""

from __future__ import annotations

import cv2
import numpy as np

from labkit.core import geometry as geo


def rotation_homography(K: np.ndarray, R_p: np.ndarray) -> np.ndarray:
    """(3, 3) H = K R_p K^-1 of a pure camera rotation R_p."""
    return K @ R_p @ np.linalg.inv(K)


def perturb_rotation(rgb: np.ndarray, lwir: np.ndarray, T_ct: np.ndarray, K: np.ndarray,
                     max_deg: float, rng: np.random.Generator, lwir_background: float = 0.0):
    """Warp both images by a random camera rotation (<= max_deg) and rotate the label; what
    comes in at the borders is background (black, and ``lwir_background`` in the thermal)."""
    axis = rng.normal(size=3)
    R_p = geo.axis_angle_to_matrix(axis / np.linalg.norm(axis) *
                                   np.radians(rng.uniform(0, max_deg)))
    H = rotation_homography(K, R_p)
    size = (rgb.shape[1], rgb.shape[0])
    rgb = cv2.warpPerspective(rgb, H, size, flags=cv2.INTER_LINEAR)
    lwir = cv2.warpPerspective(lwir, H, size, flags=cv2.INTER_LINEAR,
                               borderValue=float(lwir_background))
    return rgb, lwir, geo.make_transform(R_p, np.zeros(3)) @ T_ct


def zoom(rgb: np.ndarray, lwir: np.ndarray, T_ct: np.ndarray, K: np.ndarray, s: float,
         lwir_background: float = 0.0):
    """Scale both images by s about the target origin's image; label t -> t / s.  Borders
    as in :func:`perturb_rotation`."""
    u0 = K @ (T_ct[:3, 3] / T_ct[2, 3])
    M = np.array([[s, 0, (1 - s) * u0[0]], [0, s, (1 - s) * u0[1]]])
    size = (rgb.shape[1], rgb.shape[0])
    rgb = cv2.warpAffine(rgb, M, size, flags=cv2.INTER_LINEAR)
    lwir = cv2.warpAffine(lwir, M, size, flags=cv2.INTER_LINEAR,
                          borderValue=float(lwir_background))
    T = T_ct.copy()
    T[:3, 3] /= s
    return rgb, lwir, T


def photometric(rgb: np.ndarray, lwir: np.ndarray, cfg: dict, rng: np.random.Generator,
                lwir_scale: float = 2000.0, lwir_background: float = 0.0):
    """Brightness/contrast, Gaussian blur, Gaussian noise (thermal: in units of the input's
    ``lwir_scale``), pixel dropout (to background), a visible tone curve (gamma drawn
    log-uniform in [1 / (1 + 'rgb_gamma'), 1 + 'rgb_gamma']: above 1 the dark surfaces, such
    as solar panels out of the floodlight, sink towards the background while the bright
    ones stay) and, with probability 'rgb_drop_p', a black visible image (the thermal
    unchanged: a frame the visible camera cannot see, as in eclipse).  The thermal contrast
    scales about ``lwir_background``, so the masked background keeps its level."""
    rgb = rgb.astype(np.float32)
    lwir = lwir.astype(np.float32)
    b = cfg.get("brightness", 0.0)
    c = cfg.get("contrast", 0.0)
    rgb = (rgb - 128) * rng.uniform(1 - c, 1 + c) + 128 + rng.uniform(-b, b) * 255
    lwir = (lwir - lwir_background) * rng.uniform(1 - c / 4, 1 + c / 4) + lwir_background
    if rng.random() < cfg.get("blur_p", 0.0):
        s = rng.uniform(0.3, 1.2)
        rgb = cv2.GaussianBlur(rgb, (0, 0), s)
        lwir = cv2.GaussianBlur(lwir, (0, 0), s)
    n = cfg.get("noise", 0.0)
    if n > 0:
        rgb += rng.normal(0, n * 255, rgb.shape).astype(np.float32)
        lwir += rng.normal(0, n * lwir_scale, lwir.shape).astype(np.float32)
    p = cfg.get("dropout_p", 0.0)
    if p > 0:
        drop = rng.random(rgb.shape[:2]) < p
        rgb[drop] = 0
        lwir[drop] = lwir_background
    # The tone curve and the blanking are drawn last, so that the other draws are the
    # same with and without them.
    g = cfg.get("rgb_gamma", 0.0)
    if g > 0:
        gamma = float(np.exp(rng.uniform(-np.log1p(g), np.log1p(g))))
        rgb = 255.0 * (np.clip(rgb, 0, 255) / 255.0) ** gamma
    if cfg.get("rgb_drop_p", 0.0) > 0 and rng.random() < cfg["rgb_drop_p"]:
        rgb[:] = 0
    return (np.clip(rgb, 0, 255).astype(np.uint8),
            np.clip(lwir, 0, 65535).astype(np.uint16))


def augment(rgb, lwir, T_ct, K, cfg: dict, rng: np.random.Generator,
            scale: float | None = None, lwir_scale: float = 2000.0,
            lwir_background: float = 0.0):
    """All augmentations, as configured: 'zoom' z draws a log-uniform scale in
    [1 / (1 + z), 1 + z] unless ``scale`` is given; 'rot_deg' 0 disables the rotation.
    lwir_background: the masked thermal background's value (kept by every step)."""
    z = cfg.get("zoom", 0.0)
    if scale is None and z > 0:
        scale = float(np.exp(rng.uniform(-np.log1p(z), np.log1p(z))))
    if scale is not None and scale != 1.0:
        rgb, lwir, T_ct = zoom(rgb, lwir, T_ct, K, scale, lwir_background)
    if cfg.get("rot_deg", 0.0) > 0:
        rgb, lwir, T_ct = perturb_rotation(rgb, lwir, T_ct, K, cfg["rot_deg"], rng,
                                           lwir_background)
    rgb, lwir = photometric(rgb, lwir, cfg, rng, lwir_scale, lwir_background)
    return rgb, lwir, T_ct
