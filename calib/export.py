"""Exports of a calibration for other tools: Kalibr camchain and ROS camera_info YAML."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from labkit.core.camera import Camera
from labkit.core.dataset import RigCalibration
from labkit.core.fileio import write_text


def _intrinsics(cam: Camera) -> list[float]:
    return [float(cam.K[0, 0]), float(cam.K[1, 1]), float(cam.K[0, 2]), float(cam.K[1, 2])]


def kalibr_camchain(calib: RigCalibration, topics=("/rgb/image_raw", "/lwir/image_raw")) -> str:
    """Kalibr camchain YAML: pinhole-radtan per camera, cam1.T_cn_cnm1 = T_lwir_rgb.
    Kalibr's radtan has k1, k2, p1, p2 only; k3 (if non-zero) is reported in a comment."""
    doc = {}
    for i, cam in enumerate((calib.rgb, calib.lwir)):
        entry = {"camera_model": "pinhole", "intrinsics": _intrinsics(cam),
                 "distortion_model": "radtan",
                 "distortion_coeffs": [float(v) for v in cam.dist[:4]],
                 "resolution": [cam.width, cam.height], "rostopic": topics[i]}
        if i == 1:
            entry["T_cn_cnm1"] = calib.T_lwir_rgb.tolist()
        doc[f"cam{i}"] = entry
    k3 = {n: float(c.dist[4]) for n, c in (("rgb", calib.rgb), ("lwir", calib.lwir))
          if c.dist.size > 4 and abs(c.dist[4]) > 0}
    head = f"# k3 not representable in Kalibr radtan: {k3}\n" if k3 else ""
    return head + yaml.safe_dump(doc, sort_keys=False)


def ros_camera_info(cam: Camera, name: str) -> str:
    """ROS camera_info YAML (camera_calibration_parsers format), plumb_bob or
    rational_polynomial."""
    P = np.hstack([cam.K, np.zeros((3, 1))])
    model = "rational_polynomial" if cam.dist.size == 8 else "plumb_bob"
    doc = {"image_width": cam.width, "image_height": cam.height, "camera_name": name,
           "camera_matrix": {"rows": 3, "cols": 3, "data": cam.K.ravel().tolist()},
           "distortion_model": model,
           "distortion_coefficients": {"rows": 1, "cols": int(cam.dist.size),
                                       "data": cam.dist.tolist()},
           "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
           "projection_matrix": {"rows": 3, "cols": 4, "data": P.ravel().tolist()}}
    return yaml.safe_dump(doc, sort_keys=False)


def export(calib: RigCalibration, fmt: str, folder: Path) -> list[Path]:
    """Write the export files of ``fmt`` ('kalibr' or 'ros') into ``folder``."""
    folder = Path(folder)
    if fmt == "kalibr":
        paths = [folder / "camchain.yaml"]
        write_text(paths[0], kalibr_camchain(calib))
    else:
        paths = [folder / f"{n}_camera_info.yaml" for n in ("rgb", "lwir")]
        for p, n in zip(paths, ("rgb", "lwir"), strict=True):
            write_text(p, ros_camera_info(calib.camera(n), n))
    return paths
