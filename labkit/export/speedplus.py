"""SPEED+ (the ESA/Stanford spacecraft pose estimation challenge): ``camera.json``,
``images/`` and one label list per split (``train.json``, ``validation.json``, ``test.json``).

A label is ``{"filename", "q_vbs2tango_true", "r_Vo2To_vbs_true"}``.  In SPEED+'s own
utilities a point of the target ("Tango") frame reaches the camera ("vbs") frame as
``p_vbs = quat2dcm(q)^T p_tango + r`` with ``quat2dcm`` the passive direction-cosine matrix of
a scalar-first quaternion, so ``quat2dcm(q)^T`` is the Hamilton rotation matrix of ``q``: q is
our ``T_ct`` quaternion (w, x, y, z) and r its translation in metres.  The camera frame is
OpenCV's, as ours.

The images are the camera's own (distorted; ``distCoeffs`` holds OpenCV's coefficients), one
camera per export: the visible camera with SS/poses.csv, or the thermal with its own
intrinsics and SS/poses_lwir.csv.  SPEED+ gives the focal length in metres with the pixel
pitch ``ppx``, ``ppy``; a lab's pitch is not in calib.yaml, so ``fx``, ``fy`` are in pixels
with ``ppx = ppy = 1`` (``fx / ppx`` is then the focal length in pixels, as its readers
compute it) and ``cameraMatrix`` is K.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from labkit.core import geometry as geo
from labkit.core.dataset import read_calib, read_frames
from labkit.core.errors import LabError
from labkit.core.fileio import write_json
from labkit.export.sources import gt_poses


def image_name(seq: str, frame: int, suffix: str) -> str:
    """The file name of a sequence's frame in images/ (``SEQ_NNNNNN.png``)."""
    return f"{seq}_{frame:06d}{suffix}"


def camera_json(width: int, height: int, K: np.ndarray, dist: np.ndarray) -> dict:
    return {"Nu": int(width), "Nv": int(height), "ppx": 1.0, "ppy": 1.0,
            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "ccx": float(K[0, 2]),
            "ccy": float(K[1, 2]), "cameraMatrix": np.asarray(K).tolist(),
            "distCoeffs": np.asarray(dist).tolist()}


def write_speedplus(dataset: Path, splits: dict[str, list[str]], out: Path,
                    camera: str) -> dict:
    """Write camera.json, images/ and the split label files into ``out``; returns the
    manifest's content."""
    cam = read_calib(dataset / "calib.yaml").camera(camera)
    write_json(out / "camera.json", camera_json(cam.width, cam.height, cam.K, cam.dist))
    (out / "images").mkdir()
    counts: dict[str, dict[str, int]] = {}
    for split, seqs in splits.items():
        labels, counts[split] = [], {}
        for s in seqs:
            frames = read_frames(dataset / s / "frames.csv")
            poses = gt_poses(dataset, s, camera)
            if len(poses) != len(frames):
                raise LabError(f"{dataset / s}: {len(poses)} poses for {len(frames)} frames")
            files = frames[f"{camera}_file"]
            ok = np.flatnonzero(poses.valid)
            t, q = geo.transform_to_pose(poses.T_ct[ok]) if ok.size else (None, None)
            for k, i in enumerate(ok):
                src = dataset / s / files[i]
                name = image_name(s, int(frames.frame[i]), src.suffix)
                try:
                    shutil.copyfile(src, out / "images" / name)
                except OSError as e:
                    raise LabError(f"{src}: cannot copy ({e.strerror})") from None
                labels.append({"filename": name, "q_vbs2tango_true": q[k].tolist(),
                               "r_Vo2To_vbs_true": t[k].tolist()})
            counts[split][s] = len(ok)
        write_json(out / f"{split}.json", labels)
    return {"splits": counts}
