"""Exports of a calibration for other tools: a Kalibr camchain and a ROS stereo pair of
camera_info YAMLs.  Lossless or loud: a lens Kalibr cannot hold exactly is refitted over the
image and the largest pixel difference is reported, or the export is refused."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.optimize import least_squares

from labkit.core.camera import Camera
from labkit.core.dataset import RigCalibration
from labkit.core.errors import LabError
from labkit.core.fileio import write_text

log = logging.getLogger(__name__)

KALIBR_MAX_PX = 1.0   # default: the largest refit difference an export may carry, pixels
EXACT_PX = 0.01       # dropping terms that move no pixel by more than this loses nothing
_GRID_STEP_PX = 4
_MINIMAX_ROUNDS = 6


@dataclass(frozen=True)
class KalibrCamera:
    """One camera as Kalibr holds it: model ``pinhole-radtan`` or ``pinhole-equi``,
    intrinsics (fx, fy, cx, cy), 4 distortion coefficients, and max_px: the largest
    difference from our model over the image (0 when nothing was dropped)."""

    distortion_model: str
    intrinsics: tuple[float, float, float, float]
    coeffs: tuple[float, float, float, float]
    max_px: float
    refit: bool


def _image_grid(cam: Camera) -> np.ndarray:
    """(N, 2) distorted pixels every few pixels over the whole image, corners included."""
    u = np.unique(np.r_[np.arange(0, cam.width, _GRID_STEP_PX), cam.width - 1]).astype(float)
    v = np.unique(np.r_[np.arange(0, cam.height, _GRID_STEP_PX), cam.height - 1]).astype(float)
    uu, vv = np.meshgrid(u, v)
    return np.c_[uu.ravel(), vv.ravel()]


def _project(model: str, params: np.ndarray, rays: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels of (N, 3) rays through Kalibr's ``model`` with params (fx, fy, cx, cy,
    4 coefficients), and their (2N, 8) Jacobian in that order (OpenCV's, rows u0, v0, u1,
    ...)."""
    K = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1.0]])
    if model == "radtan":  # columns: rvec, tvec, fx fy, cx cy, the coefficients
        uv, J = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, params[4:8])
        return uv.reshape(-1, 2), J[:, 6:14]
    # Kalibr's equidistant is OpenCV's fisheye (Kannala-Brandt k1..k4); its columns: fx fy,
    # cx cy, the coefficients, rvec, tvec, skew.
    uv, J = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                      params[4:8])
    return uv.reshape(-1, 2), J[:, :8]


def _minimax_fit(model: str, x0: np.ndarray, rays: np.ndarray, uv: np.ndarray
                 ) -> tuple[float, np.ndarray]:
    """(largest pixel difference, parameters) of the ``model`` that comes closest to the
    pixels ``uv`` of ``rays`` everywhere: least squares, then Lawson's reweighting (each
    point's weight grows with its residual), which drives the largest difference down."""
    w, x, best = np.ones(len(uv)), x0, (np.inf, x0)
    for _ in range(_MINIMAX_ROUNDS):
        sw = np.repeat(np.sqrt(w), 2)
        x = least_squares(lambda p, sw=sw: (_project(model, p, rays)[0] - uv).ravel() * sw, x,
                          jac=lambda p, sw=sw: _project(model, p, rays)[1] * sw[:, None],
                          x_scale="jac", method="lm").x
        r = np.linalg.norm(_project(model, x, rays)[0] - uv, axis=1)
        if r.max() < best[0]:
            best = (float(r.max()), x)
        w = w * r
        w *= len(w) / w.sum()
    return best


def kalibr_camera(cam: Camera, max_px: float = KALIBR_MAX_PX) -> KalibrCamera:
    """The camera in a model Kalibr has.  Kalibr's radtan takes k1, k2, p1, p2: when k3 (or
    k4-k6) move some pixel by more than EXACT_PX, both radtan and equidistant are fitted
    (intrinsics too) to our model's rays over the whole image, minimising the largest
    difference; radtan is kept if within ``max_px``, else equidistant if within it, else
    LabError says why."""
    uv = _image_grid(cam)
    rays = np.c_[cam.undistort_pixels(uv), np.ones(len(uv))]
    start = np.r_[cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]]
    dropped = np.r_[start, cam.dist[:4]]
    d0 = float(np.linalg.norm(_project("radtan", dropped, rays)[0] - uv, axis=1).max())
    if d0 <= EXACT_PX:
        return KalibrCamera("radtan", tuple(start), tuple(cam.dist[:4]), d0, False)
    fits = {model: _minimax_fit(model, x0, rays, uv)
            for model, x0 in (("radtan", dropped), ("equi", np.r_[start, np.zeros(4)]))}
    model = "radtan" if fits["radtan"][0] <= max_px else min(fits, key=lambda m: fits[m][0])
    err, x = fits[model]
    if err > max_px:
        raise LabError(f"Kalibr cannot hold this {cam.width}x{cam.height} lens: its k3-k6 "
                       f"move pixels by up to {d0:.2f} px, and the best 4-coefficient refit "
                       f"(radtan {fits['radtan'][0]:.2f} px, equidistant {fits['equi'][0]:.2f} "
                       f"px) is over {max_px:g} px off somewhere in the image; calibrate in "
                       "Kalibr itself, or allow more with --export-max-px")
    return KalibrCamera(model, tuple(x[:4]), tuple(x[4:8]), err, True)


def kalibr_camchain(calib: RigCalibration, topics=("/rgb/image_raw", "/lwir/image_raw"),
                    max_px: float = KALIBR_MAX_PX) -> tuple[str, list[str]]:
    """Kalibr camchain YAML (cam0 visible, cam1 thermal with T_cn_cnm1 = T_lwir_rgb) and a
    note per refitted camera."""
    doc, notes = {}, []
    for i, (name, cam) in enumerate((("rgb", calib.rgb), ("lwir", calib.lwir))):
        k = kalibr_camera(cam, max_px)
        entry = {"camera_model": "pinhole", "intrinsics": [float(v) for v in k.intrinsics],
                 "distortion_model": "radtan" if k.distortion_model == "radtan" else
                 "equidistant", "distortion_coeffs": [float(v) for v in k.coeffs],
                 "resolution": [cam.width, cam.height], "rostopic": topics[i]}
        if i == 1:
            entry["T_cn_cnm1"] = calib.T_lwir_rgb.tolist()
        doc[f"cam{i}"] = entry
        if k.refit:
            notes.append(f"{name}: refitted as pinhole-{entry['distortion_model']} (Kalibr "
                         f"has no k3-k6): largest difference {k.max_px:.3f} px over the image")
    head = "".join(f"# {n}\n" for n in notes)
    return head + yaml.safe_dump(doc, sort_keys=False), notes


def _camera_info(cam: Camera, name: str, R: np.ndarray, P: np.ndarray) -> str:
    model = "rational_polynomial" if cam.dist.size == 8 else "plumb_bob"
    doc = {"image_width": cam.width, "image_height": cam.height, "camera_name": name,
           "camera_matrix": {"rows": 3, "cols": 3, "data": cam.K.ravel().tolist()},
           "distortion_model": model,
           "distortion_coefficients": {"rows": 1, "cols": int(cam.dist.size),
                                       "data": cam.dist.tolist()},
           "rectification_matrix": {"rows": 3, "cols": 3, "data": R.ravel().tolist()},
           "projection_matrix": {"rows": 3, "cols": 4, "data": P.ravel().tolist()}}
    return yaml.safe_dump(doc, sort_keys=False)


def ros_stereo_info(calib: RigCalibration) -> tuple[dict[str, str], list[str]]:
    """camera_info YAMLs (camera_calibration_parsers format) of the pair as
    stereo_image_proc expects them: rectification R and projection P from
    ``cv2.stereoRectify`` (visible = left/first, thermal = right/second; P2's Tx = -fx * B),
    rectified at the visible camera's size.  Returns {name: yaml} and notes."""
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        calib.rgb.K, calib.rgb.dist, calib.lwir.K, calib.lwir.dist, calib.rgb.size,
        calib.R_lwir_rgb, calib.t_lwir_rgb.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0)
    notes = []
    if calib.rgb.size != calib.lwir.size:
        notes.append(f"the cameras' sizes differ ({calib.rgb.width}x{calib.rgb.height} and "
                     f"{calib.lwir.width}x{calib.lwir.height}): both are rectified onto the "
                     "visible size, and stereo_image_proc's disparity needs equal sizes "
                     "(resize the thermal stream first)")
    return ({"rgb": _camera_info(calib.rgb, "rgb", R1, P1),
             "lwir": _camera_info(calib.lwir, "lwir", R2, P2)}, notes)


def export(calib: RigCalibration, fmt: str, folder: Path,
           max_px: float = KALIBR_MAX_PX) -> tuple[list[Path], list[str]]:
    """Write the export files of ``fmt`` ('kalibr' or 'ros') into ``folder``; returns the
    paths and the notes a person should read (refits, size mismatches)."""
    folder = Path(folder)
    if fmt == "kalibr":
        text, notes = kalibr_camchain(calib, max_px=max_px)
        paths = [folder / "camchain.yaml"]
        write_text(paths[0], text)
        return paths, notes
    infos, notes = ros_stereo_info(calib)
    paths = []
    for name, text in infos.items():
        paths.append(folder / f"{name}_camera_info.yaml")
        write_text(paths[-1], text)
    return paths, notes
