"""How things move in the simulated laboratory: the turntable, the approaching rig and the
hand-held calibration board.

Frames: ``M`` the motion-capture world (Motive's, Y up), metres, the turntable spinning
about +Y; ``cad`` the mock-up's CAD frame; ``body`` the Jason1 rigid body; ``rig`` the
CameraRig rigid body; ``cam`` the visible camera (OpenCV); ``lwir`` the thermal camera;
``board`` the calibration target (OpenCV object-point frame: first inner corner at the
origin, x along columns, y along rows, z into the board).
"""

from __future__ import annotations

import numpy as np

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.sim.presets import SPIN_RATE
from labkit.sim.room import BoardSpec

TARGET_BASE = np.array([0.0, 1.0, 0.0])      # CAD origin (bus base) on the turntable, M frame
# Where the rig points, as a fraction of the model's height: Jason-1's bus centre, 0.3 m up
# its 0.65 m.
AIM_HEIGHT = 0.3 / 0.65
RIG_RISE = 0.05  # m at range scale 1: the rig's eye above the line it looks along
R_M_CAD0 = geo.axis_angle_to_matrix(np.array([-np.pi / 2, 0.0, 0.0]))  # cad z -> M y


def turntable_base(cad_bounds: np.ndarray) -> np.ndarray:
    """(3,) M frame, m: where a model's CAD origin sits on the turntable axis.  The mock-up
    stands on the turntable (at TARGET_BASE) on its lowest point, CAD +z up; Jason-1's
    origin is its bus base, so it sits at TARGET_BASE.  cad_bounds (2, 3), CAD frame, m."""
    return TARGET_BASE + np.array([0.0, -float(cad_bounds[0, 2]), 0.0])


def target_aim(cad_bounds: np.ndarray) -> np.ndarray:
    """(3,) M frame, m: where the rig points, AIM_HEIGHT of the model's height above the
    turntable top.  cad_bounds (2, 3), CAD frame, m."""
    height = float(cad_bounds[1, 2] - cad_bounds[0, 2])
    return TARGET_BASE + np.array([0.0, AIM_HEIGHT * height, 0.0])


def T_M_cad(t: np.ndarray, spin0: float, base: np.ndarray) -> np.ndarray:
    """(N, 4, 4) mock-up pose on the turntable at times t (s, true time), spin about +Y, its
    CAD origin at ``base`` (M frame, :func:`turntable_base`)."""
    ang = spin0 + SPIN_RATE * np.asarray(t, np.float64)
    R = geo.axis_angle_to_matrix(np.stack([np.zeros_like(ang), ang, np.zeros_like(ang)], -1))
    return geo.make_transform(R @ R_M_CAD0, base)


def T_M_cam_approach(t: np.ndarray, d0: float, d1: float, duration: float,
                     azimuth: float, aim: np.ndarray, rise: float) -> np.ndarray:
    """(N, 4, 4) visible-camera pose: on a horizontal straight line towards the target, from
    range d0 to d1 (m) over ``duration`` (constant range when d0 == d1), ``rise`` m above
    ``aim`` (M frame, :func:`target_aim`) and looking at it."""
    u = np.clip(np.asarray(t, np.float64) / max(duration, 1e-9), 0.0, 1.0)
    d = d0 + (d1 - d0) * u
    direction = np.array([np.sin(azimuth), 0.0, np.cos(azimuth)])
    out = np.empty((len(u), 4, 4))
    for i, di in enumerate(d):
        eye = aim + di * direction + np.array([0.0, rise, 0.0])
        out[i] = geo.invert_transform(geo.look_at(eye, aim, up=(0.0, 1.0, 0.0)))
    return out



def board_motion(t: np.ndarray, T_M_cam: np.ndarray, board: BoardSpec, camera: Camera,
                 rng: np.random.Generator) -> np.ndarray:
    """(N, 4, 4) T_M_board of a target moved by hand in front of a static camera: smooth
    random 6-DoF motion (sums of slow sinusoids) the way calibration guides ask for it:
    held so that its pattern fills about 60 % of ``camera``'s view (0.9 m +- 0.2 m for the
    9x6 chessboard in the visible camera), tilted up to ~45 deg, swept so that its corners
    reach the image borders."""
    t = np.asarray(t, np.float64)

    def wave(amp):
        f = rng.uniform(0.04, 0.25, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        w = rng.uniform(0.5, 1.0, 3)
        return amp * (w[None] * np.sin(2 * np.pi * f[None] * t[:, None] + ph[None])).sum(1) \
            / w.sum()

    # Only perspective separates the principal point from a rotation of the camera, so the
    # views that carry it are close and tilted (a board held farther leaves the principal
    # point's standard deviation wider: docs/calibration.md).  The sweeps take
    # the board to the image borders, which distortion needs, and out of the view at their
    # ends; half the frames show the whole board.
    pts = board.object_points()
    view = np.array([camera.width / camera.K[0, 0], camera.height / camera.K[1, 1]])
    z0 = float(np.max(np.ptp(pts[:, :2], axis=0) / view)) / 0.6
    x, y = wave(0.28 * view[0] * z0), wave(0.28 * view[1] * z0)
    z = z0 + wave(0.22 * z0)
    rx, ry, rz = wave(np.radians(45)), wave(np.radians(45)), wave(np.radians(25))
    centre = pts.mean(0)
    out = np.empty((len(t), 4, 4))
    for i in range(len(t)):
        R = geo.axis_angle_to_matrix(np.array([rx[i], ry[i], rz[i]]))
        T_cam_board = geo.make_transform(R, np.array([x[i] * z[i] / z0, y[i] * z[i] / z0,
                                                      z[i]]) - R @ centre)
        out[i] = T_M_cam @ T_cam_board
    return out

