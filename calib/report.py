"""Calibration plots a person looks at: per-view errors, residuals, coverage, rectified pair."""

from __future__ import annotations

from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from labkit.core.dataset import RigCalibration  # noqa: E402
from labkit.core.fileio import atomic_path, write_image  # noqa: E402
from labkit.core.image import to_uint8  # noqa: E402


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


def write_plots(folder: Path, calib: RigCalibration, report: dict, mono: dict,
                pair: tuple[np.ndarray, np.ndarray]) -> list[Path]:
    """Write per_view_error.png, residuals.png, coverage.png and rectified_pair.png."""
    folder = Path(folder)
    written = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
    for ax, name in zip(axes, ("rgb", "lwir"), strict=True):
        pv = report[name]["per_view_rms_px"]
        ax.bar(range(len(pv)), list(pv.values()), color="tab:blue")
        ax.axhline(report[name]["rms_px"], color="k", ls="--", lw=1, label="overall RMS")
        ax.set_title(f"{name}: reprojection RMS per view")
        ax.set_xlabel("view")
        ax.set_ylabel("px")
        ax.legend()
    written.append(folder / "per_view_error.png")
    _save(fig, written[-1])

    fig, axes = plt.subplots(1, 2, figsize=(9, 4.2))
    for ax, name in zip(axes, ("rgb", "lwir"), strict=True):
        result, views = mono[name]
        cam = calib.camera(name)
        res = []
        for k, T in result.poses.items():
            obj, img = views[k]
            uv = cam.project((obj.astype(np.float64) @ T[:3, :3].T) + T[:3, 3])
            res.append(uv - img)
        res = np.concatenate(res)
        ax.scatter(res[:, 0], res[:, 1], s=2, alpha=0.4)
        lim = max(np.abs(res).max(), 0.1)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: residuals (px)")
    written.append(folder / "residuals.png")
    _save(fig, written[-1])

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, name in zip(axes, ("rgb", "lwir"), strict=True):
        im = ax.imshow(np.asarray(report[name]["coverage"]["heatmap"]), cmap="viridis")
        ax.set_title(f"{name}: corners per image cell")
        fig.colorbar(im, ax=ax)
    written.append(folder / "coverage.png")
    _save(fig, written[-1])

    written.append(folder / "rectified_pair.png")
    write_image(written[-1], rectified_pair(calib, *pair))
    return written


def rectified_pair(calib: RigCalibration, rgb: np.ndarray, lwir: np.ndarray) -> np.ndarray:
    """Visible and thermal images rectified side by side at the visible resolution, with
    horizontal epipolar lines: corresponding points lie on the same line."""
    size = calib.rgb.size
    # The thermal image is first resampled to the visible size so both share one canvas.
    sx, sy = size[0] / calib.lwir.width, size[1] / calib.lwir.height
    K1 = np.diag([sx, sy, 1.0]) @ calib.lwir.K
    lwir8 = cv2.resize(to_uint8(lwir), size, interpolation=cv2.INTER_LINEAR)
    R0, R1, P0, P1, *_ = cv2.stereoRectify(calib.rgb.K, calib.rgb.dist, K1, calib.lwir.dist,
                                           size, calib.R_lwir_rgb,
                                           calib.t_lwir_rgb.reshape(3, 1), alpha=0)
    m0 = cv2.initUndistortRectifyMap(calib.rgb.K, calib.rgb.dist, R0, P0, size, cv2.CV_32FC1)
    m1 = cv2.initUndistortRectifyMap(K1, calib.lwir.dist, R1, P1, size, cv2.CV_32FC1)
    a = cv2.remap(rgb if rgb.ndim == 3 else cv2.cvtColor(to_uint8(rgb), cv2.COLOR_GRAY2BGR),
                  *m0, cv2.INTER_LINEAR)
    b = cv2.cvtColor(cv2.remap(lwir8, *m1, cv2.INTER_LINEAR), cv2.COLOR_GRAY2BGR)
    out = np.hstack([a, b])
    for y in range(20, out.shape[0], 30):
        cv2.line(out, (0, y), (out.shape[1] - 1, y), (0, 255, 0), 1, cv2.LINE_AA)
    return out
