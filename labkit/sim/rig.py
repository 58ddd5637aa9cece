"""The simulated rig, drawn per dataset: the two cameras, their stereo pose, timing and
clock, and where Motive puts a rigid body's frame.

Frames: ``M`` the motion-capture world (Motive's, Y up), metres, the turntable spinning
about +Y; ``cad`` the mock-up's CAD frame; ``body`` the Jason1 rigid body; ``rig`` the
CameraRig rigid body; ``cam`` the visible camera (OpenCV); ``lwir`` the thermal camera;
``board`` the calibration target (OpenCV object-point frame: first inner corner at the
origin, x along columns, y along rows, z into the board).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.sim.presets import Preset


@dataclass
class Rig:
    """The true rig.  Cameras; T_lwir_rgb (4, 4); lwir_lag (s) thermal minus visible
    exposure; jitter (s) per-frame std of either exposure time; time_offset (s) and
    time_drift (dimensionless), t_mocap = (1 + time_drift) t_cam + time_offset in every
    capture; T_rig_cam, T_body_cad (4, 4); rig markers (cam frame)."""

    rgb: Camera
    lwir: Camera
    T_lwir_rgb: np.ndarray
    lwir_lag: float
    jitter: float
    time_offset: float
    rig_markers_cam: np.ndarray
    T_rig_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_body_cad: np.ndarray = field(default_factory=lambda: np.eye(4))
    time_drift: float = 0.0


def _scaled_camera(size, scale, fx, cx_off, cy_off, dist) -> Camera:
    W, H = round(size[0] * scale), round(size[1] * scale)
    f = fx * scale
    K = [[f, 0, (W - 1) / 2 + cx_off * scale], [0, f * 1.0015, (H - 1) / 2 + cy_off * scale],
         [0, 0, 1]]
    return Camera(W, H, K, dist)


def draw_rig(preset: Preset, rng: np.random.Generator) -> Rig:
    """Draw a plausible visible-thermal rig: focal lengths within a few %, small principal
    point offsets and distortion, 4-6 cm baseline, 0.3-1.5 deg relative rotation."""
    rgb = _scaled_camera(preset.rgb_size, preset.scale, 820 * rng.uniform(0.98, 1.02),
                         rng.uniform(-4, 4), rng.uniform(-4, 4),
                         [-0.22 + rng.normal(0, 0.02), 0.12 + rng.normal(0, 0.02),
                          rng.normal(0, 5e-4), rng.normal(0, 5e-4), -0.03])
    lwir = _scaled_camera(preset.lwir_size, preset.scale, 700 * rng.uniform(0.98, 1.02),
                          rng.uniform(-5, 5), rng.uniform(-5, 5),
                          [-0.30 + rng.normal(0, 0.02), 0.15 + rng.normal(0, 0.02),
                           rng.normal(0, 5e-4), rng.normal(0, 5e-4), -0.05])
    axis = rng.normal(size=3)
    angle = np.radians(rng.uniform(0.3, 1.5))
    R = geo.axis_angle_to_matrix(axis / np.linalg.norm(axis) * angle)
    centre = np.array([rng.uniform(0.04, 0.06), rng.normal(0, 0.003), rng.normal(0, 0.003)])
    T_lwir_rgb = geo.make_transform(R, -R @ centre)
    markers = np.array([[-0.18, -0.09, -0.08], [0.20, -0.10, -0.05],
                        [0.05, -0.12, 0.16], [-0.10, -0.08, 0.21]])
    return Rig(rgb, lwir, T_lwir_rgb, lwir_lag=rng.uniform(0.010, 0.030), jitter=0.002,
               time_offset=rng.uniform(0.02, 0.08), rig_markers_cam=markers)


def body_frame(markers_world: np.ndarray) -> np.ndarray:
    """T_M_body of a rigid body as Motive defines it at creation: origin at the marker
    centroid, axes aligned with the world's."""
    return geo.make_transform(np.eye(3), markers_world.mean(0))


def exposure_times(n: int, rate: float, rig: Rig, rng: np.random.Generator,
                   t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera-clock exposure times (s) of n frames: software-triggered at ``rate`` with
    per-frame jitter; the thermal camera lags by rig.lwir_lag."""
    k = np.arange(n) / rate + t0
    t_rgb = k + rng.normal(0, rig.jitter, n)
    t_lwir = k + rig.lwir_lag + rng.normal(0, rig.jitter, n)
    return t_rgb, t_lwir



BLUR_SAMPLES = 4  # instants a blurred exposure is rendered at


def shutter_samples(exposure_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (K,) s from the exposure's time stamp, weights (K,) summing to 1) of a
    visible exposure integrating the light evenly from -exposure/2 to +exposure/2 (the
    stamp is the exposure's middle); empty for 0 (an instantaneous exposure)."""
    if exposure_s <= 0:
        return np.zeros(0), np.zeros(0)
    k = (np.arange(BLUR_SAMPLES) + 0.5) / BLUR_SAMPLES
    return (k - 0.5) * exposure_s, np.full(BLUR_SAMPLES, 1.0 / BLUR_SAMPLES)


def bolometer_samples(tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The same for a microbolometer of thermal time constant tau: its reading is the
    scene's radiance over the past, weighted by exp(-s / tau) (s seconds before the stamp),
    sampled over 0-3 tau (95 % of the weight); the image lags its stamp by about 0.8 tau.
    Empty for 0."""
    if tau_s <= 0:
        return np.zeros(0), np.zeros(0)
    s = (np.arange(BLUR_SAMPLES) + 0.5) * 3.0 * tau_s / BLUR_SAMPLES
    w = np.exp(-s / tau_s)
    return -s, w / w.sum()
