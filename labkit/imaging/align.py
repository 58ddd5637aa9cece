"""``labkit align``: resample each thermal image onto the visible camera's pixel grid.

Modes (maps give, for every visible pixel, where to sample the thermal image):

* ``depth``: the target's depth rendered in the visible camera at the ground-truth pose;
  each target pixel is back-projected, taken into the target frame with the visible pose
  and into the thermal camera with the thermal pose *at the thermal exposure time*
  (poses_lwir.csv: software sync means the cameras did not expose together), then
  projected with the thermal intrinsics and distortion.  Other pixels use a fronto-parallel
  plane at the target's range, through the stereo extrinsics.
* ``plane``: every pixel on a fronto-parallel plane at ``--distance`` (homography).
* ``infinity``: rotation only (the plane at infinity).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.dataset import read_calib, read_frames, read_poses, thermal_name
from labkit.core.errors import LabError
from labkit.core.fileio import (
    atomic_dir,
    dataset_lock,
    read_image,
    read_thermal,
    write_image,
    write_json,
)
from labkit.core.image import to_uint8
from labkit.core.options import CadSpec, RunOptions, StepReport
from labkit.core.parallel import FramePool

log = logging.getLogger(__name__)

MODES = ("depth", "plane", "infinity")
SAMPLES_PER_FRAME = 300  # target pixels whose maps are kept for `labkit score`


def maps_from_points(p_lwir: np.ndarray, lwir: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) points in the thermal camera frame -> cv2.remap maps (float32)."""
    uv = lwir.project(p_lwir.reshape(-1, 3)).reshape(*p_lwir.shape[:2], 2)
    uv = np.nan_to_num(uv, nan=-1.0)
    return uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)


def plane_points(rays: np.ndarray, T_lwir_rgb: np.ndarray, distance: float) -> np.ndarray:
    """Thermal-frame points of the visible rays meeting the plane z = distance (m)."""
    return geo.transform_points(T_lwir_rgb, (rays * distance).reshape(-1, 3)).reshape(
        rays.shape)


def infinity_points(rays: np.ndarray, T_lwir_rgb: np.ndarray) -> np.ndarray:
    """Thermal-frame directions of the visible rays (rotation only)."""
    return (rays.reshape(-1, 3) @ T_lwir_rgb[:3, :3].T).reshape(rays.shape)


def depth_points(rays: np.ndarray, depth: np.ndarray, T_ct_rgb: np.ndarray,
                 T_ct_lwir: np.ndarray, T_lwir_rgb: np.ndarray) -> np.ndarray:
    """Thermal-frame points for every visible pixel: target pixels (depth > 0, m) follow the
    target from the visible exposure to the thermal one; the rest lie on a plane at the
    target's range, fixed in the room."""
    z_plane = float(T_ct_rgb[2, 3])
    pts = plane_points(rays, T_lwir_rgb, z_plane)
    on = depth > 0
    if on.any():
        p_rgb = rays[on] * depth[on, None]
        T = T_ct_lwir @ geo.invert_transform(T_ct_rgb)
        pts[on] = geo.transform_points(T, p_rgb)
    return pts


def mutual_information(a: np.ndarray, b: np.ndarray, bins: int = 32) -> float:
    """Mutual information (nats) of two equally shaped intensity samples."""
    if a.size < 10:
        return float("nan")
    h, _, _ = np.histogram2d(a.ravel(), b.ravel(), bins=bins)
    p = h / h.sum()
    px, py = p.sum(1, keepdims=True), p.sum(0, keepdims=True)
    nz = p > 0
    return float((p[nz] * np.log(p[nz] / (px @ py)[nz])).sum())


# ---------------------------------------------------------------------------------------------
_W: dict = {}


def _init(cfg: dict) -> None:
    _W.update(cfg=cfg, rays=cfg["rgb"].pixel_rays(), static={})


def _renderer():
    """The worker's renderer of the CAD, made on its first depth-mode frame (plane and
    infinity modes need no GL context)."""
    if "renderer" not in _W:
        from labkit.render import Renderer

        r = Renderer(_W["cfg"]["rgb"])
        r.add_object("target", _W["cfg"]["cad"].load())
        _W["renderer"] = r
    return _W["renderer"]


def _static_maps(mode: str):
    """The remap of plane or infinity mode, the same for every frame."""
    cfg = _W["cfg"]
    if mode not in _W["static"]:
        pts = (plane_points(_W["rays"], cfg["T_lwir_rgb"], cfg["distance"]) if mode == "plane"
               else infinity_points(_W["rays"], cfg["T_lwir_rgb"]))
        _W["static"][mode] = maps_from_points(pts, cfg["lwir"])
    return _W["static"][mode]


def _close() -> None:
    if "renderer" in _W:
        _W.pop("renderer").close()


def _align_frame(task: dict) -> dict:
    cfg = _W["cfg"]
    lwir = read_thermal(task["lwir_path"])
    if lwir.shape[:2] != (cfg["lwir"].height, cfg["lwir"].width):
        raise LabError(f"{task['lwir_path']}: image is {lwir.shape[1]}x{lwir.shape[0]}, "
                          f"calib.yaml says {cfg['lwir'].width}x{cfg['lwir'].height}")
    mask = None
    if task["mode"] == "depth":
        if task["T_rgb"] is None:
            map_x, map_y = maps_from_points(plane_points(_W["rays"], cfg["T_lwir_rgb"],
                                                         task["fallback_distance"]),
                                            cfg["lwir"])
        else:
            depth = _renderer().render({"target": task["T_rgb"]}).depth.astype(np.float64)
            mask = depth > 0
            map_x, map_y = maps_from_points(depth_points(_W["rays"], depth, task["T_rgb"],
                                                         task["T_lwir"], cfg["T_lwir_rgb"]),
                                            cfg["lwir"])
    else:
        map_x, map_y = _static_maps(task["mode"])
    aligned = cv2.remap(lwir, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    write_image(Path(task["out"]) / task["name"], aligned, atomic=False)
    out = {"frame": task["frame"], "mi": float("nan")}
    rgb = read_image(task["rgb_path"], cv2.IMREAD_GRAYSCALE)
    region = mask if mask is not None and mask.sum() > 50 else np.ones(rgb.shape, bool)
    out["mi"] = mutual_information(rgb[region].astype(np.float64),
                                   aligned[region].astype(np.float64))
    if mask is not None and mask.any():
        rng = np.random.default_rng(task["frame"])
        vv, uu = np.nonzero(mask)
        pick = rng.choice(len(uu), min(SAMPLES_PER_FRAME, len(uu)), replace=False)
        out["samples"] = np.column_stack([uu[pick], vv[pick], map_x[vv[pick], uu[pick]],
                                          map_y[vv[pick], uu[pick]]]).astype(np.float32)
    if task["preview"]:
        out["preview"] = (rgb, aligned)
    return out


def checker_blend(rgb_gray: np.ndarray, thermal: np.ndarray, tile: int = 40) -> np.ndarray:
    """Checkerboard of the visible image and the aligned thermal one (8-bit, 3 channels)."""
    t8 = to_uint8(thermal)
    yy, xx = np.mgrid[0:rgb_gray.shape[0], 0:rgb_gray.shape[1]]
    checker = ((yy // tile + xx // tile) % 2).astype(bool)
    vis = cv2.cvtColor(rgb_gray, cv2.COLOR_GRAY2BGR)
    th = cv2.applyColorMap(t8, cv2.COLORMAP_INFERNO)
    return np.where(checker[..., None], th, vis)


@dataclass(frozen=True)
class AlignOptions:
    """mode: 'depth', 'plane' or 'infinity' (None: depth where poses exist, else plane);
    distance (m): the plane's, for plane mode and for frames without a pose; cad: the
    target model for depth mode."""

    mode: str | None = None
    distance: float = 2.0
    cad: CadSpec = CadSpec()


class AlignReport(StepReport):
    """Per sequence: mode, frames, mutual_information_mean (visible vs aligned thermal on the
    target, nats; needs no truth)."""

    def summary(self) -> str:
        lines = []
        for s, r in self.content.items():
            mi = r["mutual_information_mean"]
            lines.append(f"{s}: {r['frames']} frames aligned ({r['mode']}), mutual information "
                         f"{'n/a' if mi is None else f'{mi:.3f}'} -> "
                         f"{self.dataset / s / 'lwir_aligned'}")
        return "\n".join(lines)


def align_dataset(dataset: str | Path, *, options: AlignOptions | None = None,
                  run: RunOptions | None = None) -> AlignReport:
    """Write SS/lwir_aligned/ (16-bit), SS/align_report.json and reports/align/SS.png for
    each sequence."""
    options, run = options or AlignOptions(), run or RunOptions()
    dataset = Path(dataset)
    with dataset_lock(dataset, "align"), run.sequence_step(dataset) as each_sequence:
        calib = read_calib(dataset / "calib.yaml")
        cfg = {"rgb": calib.rgb, "lwir": calib.lwir, "T_lwir_rgb": calib.T_lwir_rgb,
               "distance": options.distance, "cad": options.cad.resolve(dataset)}
        with FramePool(_init, cfg, run.workers, _close) as pool:
            report = each_sequence(lambda s: _align_one(dataset, s, options, pool, run))
        return AlignReport(report, dataset)


def _align_one(dataset: Path, s: str, options: AlignOptions, pool: FramePool,
               run: RunOptions) -> dict:
    seq = dataset / s
    frames = read_frames(seq / "frames.csv")
    mode, poses, poses_l = _plan_sequence(seq, frames, options)
    results = _align_sequence(seq, frames, mode, poses, poses_l, options, pool, run)
    return _write_sequence(dataset, seq, s, mode, results)


def _plan_sequence(seq: Path, frames, options: AlignOptions):
    """(mode, visible poses, thermal poses) of one sequence; poses None outside depth mode."""
    have_poses = (seq / "poses.csv").is_file() and (seq / "poses_lwir.csv").is_file()
    mode = options.mode or ("depth" if have_poses else "plane")
    if mode not in MODES:
        raise LabError(f"--mode must be one of {', '.join(MODES)}")
    if mode == "depth" and not have_poses:
        raise LabError(f"{seq}: no poses.csv / poses_lwir.csv for --mode depth (run "
                       "`labkit ingest`), or use --mode plane")
    if mode != "depth":
        return mode, None, None
    poses, poses_l = read_poses(seq / "poses.csv"), read_poses(seq / "poses_lwir.csv")
    if len(poses) != len(frames):
        raise LabError(f"{seq / 'poses.csv'}: {len(poses)} rows for {len(frames)} frames")
    return mode, poses, poses_l


def _align_sequence(seq: Path, frames, mode: str, poses, poses_l, options: AlignOptions,
                    pool: FramePool, run: RunOptions) -> list[dict]:
    """Every frame aligned into a fresh SS/lwir_aligned/; returns the per-frame results."""
    median_range = float(np.nanmedian(poses.T_ct[poses.valid, 2, 3])) \
        if poses is not None and poses.valid.any() else options.distance
    with atomic_dir(seq / "lwir_aligned") as out:
        tasks = []
        for i in range(len(frames)):
            ok = poses is not None and poses.valid[i] and poses_l.valid[i]
            tasks.append({"frame": int(frames.frame[i]), "mode": mode,
                          "name": thermal_name(frames.lwir_file[i]),
                          "lwir_path": str(seq / frames.lwir_file[i]),
                          "rgb_path": str(seq / frames.rgb_file[i]), "out": str(out),
                          "T_rgb": poses.T_ct[i] if ok else None,
                          "T_lwir": poses_l.T_ct[i] if ok else None,
                          "fallback_distance": median_range,
                          "preview": i == len(frames) // 2})
        return pool.map(_align_frame, tasks, f"align {seq.name}", progress=run.progress)


def _write_sequence(dataset: Path, seq: Path, name: str, mode: str, results: list[dict]
                    ) -> dict:
    """samples.npy (for `labkit score`), align_report.json and the preview; returns the
    sequence's report."""
    mi = np.array([r["mi"] for r in results])
    samples = [np.column_stack([np.full(len(r["samples"]), r["frame"]), r["samples"]])
               for r in results if "samples" in r]
    if samples:
        np.save(seq / "lwir_aligned" / "samples.npy", np.concatenate(samples))
    rep = {"mode": mode, "frames": len(results),
           "mutual_information_mean": float(np.nanmean(mi)) if np.isfinite(mi).any()
           else None,
           "mutual_information_note": "visible vs aligned thermal on the target (nats); "
                                      "higher is better aligned; needs no truth"}
    write_json(seq / "align_report.json", rep)
    prev = next(r["preview"] for r in results if "preview" in r)
    write_image(dataset / "reports" / "align" / f"{name}.png", checker_blend(*prev))
    return rep
