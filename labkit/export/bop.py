"""BOP scenes (the BOP toolkit's ``bop_datasets_format.md``, scene-wise layout).

One scene per sequence, ``SPLIT/NNNNNN/`` with NNNNNN the sequence number (its position in
the dataset when the name is not a number); image ids are our frame numbers.  BOP cameras are
pinhole, so the images and masks are undistorted into the visible camera's
:meth:`labkit.core.camera.Camera.pinhole_inside` view (same size, no black border), and that
K is every image's ``cam_K``.  The thermal frame is the aligned one (``SS/lwir_aligned/``,
already in the visible camera), so ``gray/`` shares the scene's masks and poses.

Units: ``cam_t_m2c`` in mm, ``cam_R_m2c`` row-major; the model ``models/obj_000001.ply`` in mm
in our CAD frame (its origin is the CAD's, not the centre of its bounding box).  There is no
depth; ``depth_scale`` is 1 and every silhouette pixel counts as valid.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import pdist

from labkit.core.dataset import read_calib, read_frames, sequences, thermal_name
from labkit.core.errors import LabError
from labkit.core.fileio import read_image, read_thermal, write_image, write_json
from labkit.core.options import CadSpec, RunOptions
from labkit.core.parallel import run_frames
from labkit.export.sources import gt_poses

log = logging.getLogger(__name__)
OBJ_ID = 1
_W: dict = {}


def scene_id(dataset: Path, seq: str) -> int:
    """A sequence's BOP scene id: its number, else its position among the sequences."""
    return int(seq) if seq.isdigit() else sequences(dataset).index(seq)


def hull_points(vertices: np.ndarray) -> np.ndarray:
    """(M, 3) the vertices on the convex hull of (N, 3) ``vertices`` (all of them when the
    model is flat): the candidates for a diameter and for a projected outline."""
    v = np.asarray(vertices, np.float64)
    try:
        return v[ConvexHull(v).vertices]
    except (QhullError, ValueError):
        return v


def model_info(vertices_mm: np.ndarray) -> dict:
    """models_info.json's entry for (N, 3) model vertices in mm: diameter (the largest
    distance between two vertices), the 3D bounding box as min_* and size_*, and no
    symmetries."""
    v = np.asarray(vertices_mm, np.float64)
    hull = hull_points(v)
    lo, hi = v.min(0), v.max(0)
    return {"diameter": float(pdist(hull).max()) if len(hull) > 1 else 0.0,
            "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2]),
            "symmetries_discrete": [], "symmetries_continuous": []}


def _write_models(cad_spec: CadSpec, folder: Path) -> tuple[np.ndarray, list[str]]:
    """models/obj_000001.ply (ASCII, mm, vertex normals and colours) and models_info.json;
    returns the model's hull vertices (CAD frame, m) and any warnings."""
    cad = cad_spec.load()
    parts = []
    for name, part in cad.parts.items():
        part = part.copy()
        rgb = np.asarray(cad.colours.get(name, (0.7, 0.7, 0.7)), np.float64)[:3]
        part.visual = trimesh.visual.ColorVisuals(
            part, vertex_colors=np.tile(np.r_[np.round(rgb * 255), 255], (len(part.vertices), 1))
            .astype(np.uint8))
        parts.append(part)
    mesh = trimesh.util.concatenate(parts)
    found = []
    if not mesh.is_watertight:
        found.append(f"{cad.path}: the mesh is not watertight; models_info's diameter is "
                     "computed from its vertices")
    mesh_mm = mesh.copy()
    mesh_mm.apply_scale(1000.0)
    folder.mkdir(parents=True)
    ply = trimesh.exchange.ply.export_ply(mesh_mm, encoding="ascii", vertex_normal=True)
    (folder / f"obj_{OBJ_ID:06d}.ply").write_bytes(ply)
    write_json(folder / "models_info.json", {str(OBJ_ID): model_info(mesh_mm.vertices)})
    return hull_points(mesh.vertices), found


def _bbox(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """BOP's (x, y, w, h) with w = max - min, as the toolkit's ``calc_2d_bbox``."""
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def gt_info(mask: np.ndarray, T_ct: np.ndarray, K: np.ndarray, hull_m: np.ndarray) -> dict:
    """scene_gt_info.json's entry for one object: mask (H, W) bool in the pinhole view,
    T_ct (4, 4) m, K (3, 3) of that view, hull_m (M, 3) model hull points (CAD frame, m).
    bbox_obj covers the silhouette beyond the image border too (projected hull points)."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    n = len(xs)
    if n == 0:
        return {"bbox_obj": [-1] * 4, "bbox_visib": [-1] * 4, "px_count_all": 0,
                "px_count_valid": 0, "px_count_visib": 0, "visib_fract": 0.0}
    bbox_visib = _bbox(xs, ys)
    bbox_obj = bbox_visib
    if xs.min() == 0 or ys.min() == 0 or xs.max() == w - 1 or ys.max() == h - 1:
        p = hull_m @ T_ct[:3, :3].T + T_ct[:3, 3]
        p = p[p[:, 2] > 1e-6]
        uv = np.round(p[:, :2] / p[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2])
        bbox_obj = _bbox(np.r_[uv[:, 0], xs], np.r_[uv[:, 1], ys])
    return {"bbox_obj": bbox_obj, "bbox_visib": bbox_visib, "px_count_all": n,
            "px_count_valid": n, "px_count_visib": n, "visib_fract": 1.0}


def _init(cfg: dict) -> None:
    _W.update(cfg)


def _frame(task: dict) -> dict:
    cfg = _W
    mx, my = cfg["map_x"], cfg["map_y"]
    size = mx.shape
    scene, name = Path(task["scene"]), f"{task['frame']:06d}"
    mask = read_image(task["mask"], cv2.IMREAD_GRAYSCALE)
    if mask.shape != size:
        raise LabError(f"{task['mask']}: mask is {mask.shape[1]}x{mask.shape[0]}, the visible "
                       f"camera is {size[1]}x{size[0]}")
    mask = cv2.remap(mask, mx, my, cv2.INTER_NEAREST) > 127
    for d in ("mask", "mask_visib"):
        write_image(scene / d / f"{name}_{0:06d}.png", mask.astype(np.uint8) * 255, atomic=False)
    for key, folder, read in (("rgb", "rgb", lambda p: read_image(p, cv2.IMREAD_COLOR)),
                              ("lwir", "gray", read_thermal)):
        if key in task:
            img = read(task[key])
            if img.shape[:2] != size:
                raise LabError(f"{task[key]}: image is {img.shape[1]}x{img.shape[0]}, the "
                               f"visible camera is {size[1]}x{size[0]}")
            write_image(scene / folder / f"{name}.png",
                        cv2.remap(img, mx, my, cv2.INTER_LINEAR), atomic=False)
    return gt_info(mask, task["T"], cfg["K"], cfg["hull"])


def _scene_tasks(dataset: Path, seq: str, scene: Path, modality: str) -> tuple[list, dict]:
    """The frames of one sequence to export (valid pose and a mask) and scene_gt.json."""
    d = dataset / seq
    if not (d / "mask").is_dir():
        raise LabError(f"{d / 'mask'}: not found; BOP needs masks: run `labkit mask --data "
                       f"{dataset}` first")
    if modality != "rgb" and not (d / "lwir_aligned").is_dir():
        raise LabError(f"{d / 'lwir_aligned'}: not found; run `labkit align --data {dataset}` "
                       "first")
    frames = read_frames(d / "frames.csv")
    poses = gt_poses(dataset, seq)
    if len(poses) != len(frames):
        raise LabError(f"{d / 'poses.csv'}: {len(poses)} rows for {len(frames)} frames")
    tasks, scene_gt = [], {}
    for i in np.flatnonzero(poses.valid):
        mask = d / "mask" / Path(frames.rgb_file[i]).name
        if not mask.is_file():
            raise LabError(f"{mask}: missing for frame {frames.frame[i]} with a valid pose; "
                           f"rerun `labkit mask --data {dataset}`")
        task = {"frame": int(frames.frame[i]), "scene": str(scene), "mask": str(mask),
                "T": poses.T_ct[i]}
        if modality != "lwir":
            task["rgb"] = str(d / frames.rgb_file[i])
        if modality != "rgb":
            task["lwir"] = str(d / "lwir_aligned" / thermal_name(frames.lwir_file[i]))
        tasks.append(task)
        T = poses.T_ct[i]
        scene_gt[str(task["frame"])] = [{"cam_R_m2c": T[:3, :3].ravel().tolist(),
                                         "cam_t_m2c": (T[:3, 3] * 1000.0).tolist(),
                                         "obj_id": OBJ_ID}]
    return tasks, scene_gt


def write_bop(dataset: Path, splits: dict[str, list[str]], out: Path, modality: str,
              cad: CadSpec, run: RunOptions) -> dict:
    """Write the BOP dataset into ``out``; returns the manifest's content."""
    calib = read_calib(dataset / "calib.yaml")
    pinhole, map_x, map_y = calib.rgb.pinhole_inside()
    hull, found = _write_models(cad, out / "models")
    K = pinhole.K
    write_json(out / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": 1.0,
                                     "fx": K[0, 0], "fy": K[1, 1], "height": pinhole.height,
                                     "width": pinhole.width})
    cfg = {"map_x": map_x, "map_y": map_y, "K": K, "hull": hull}
    counts: dict[str, dict[str, int]] = {}
    scenes: dict[str, str] = {}
    for split, seqs in splits.items():
        counts[split] = {}
        for s in seqs:
            sid = f"{scene_id(dataset, s):06d}"
            scene = out / split / sid
            tasks, scene_gt = _scene_tasks(dataset, s, scene, modality)
            for d in ("mask", "mask_visib", *(["rgb"] if modality != "lwir" else []),
                      *(["gray"] if modality != "rgb" else [])):
                (scene / d).mkdir(parents=True)
            infos = run_frames(_init, _frame, tasks, cfg, run.workers, f"bop {s}",
                               progress=run.progress)
            cam = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
            write_json(scene / "scene_gt.json", scene_gt)
            write_json(scene / "scene_camera.json", {k: cam for k in scene_gt})
            write_json(scene / "scene_gt_info.json",
                       {k: [info] for k, info in zip(scene_gt, infos, strict=True)})
            counts[split][s] = len(tasks)
            scenes[f"{split}/{sid}"] = s
    return {"splits": counts, "scenes": scenes, "cam_K": K.tolist(),
            "source_camera": {"K": calib.rgb.K.tolist(), "dist": calib.rgb.dist.tolist()},
            "warnings": found}
