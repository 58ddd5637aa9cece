"""Read a pose file in any format ``labkit export`` writes (and BOP's results CSV), telling
the format from the file itself, so ``chinet-eval --predictions`` takes any of them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from labkit.core import geometry as geo
from labkit.core.dataset import POSES_COLUMNS, read_poses
from labkit.core.errors import LabError
from labkit.core.trajectory import read_euroc, read_kitti, read_tum

KNOWN = ("poses.csv", "TUM", "KITTI (with sequences/SEQ/times.txt or times.txt)", "EuRoC CSV",
         "BOP scene_gt.json", "BOP results CSV", "SPEED+ label JSON")


@dataclass
class Trajectory:
    """Poses T (N, 4, 4) camera-from-target (m), keyed by time t (N,) s (camera clock) or
    by frame (N,) int; the other key is None.  fmt: the format it was read as."""

    T: np.ndarray
    t: np.ndarray | None
    frame: np.ndarray | None
    fmt: str


def _unknown(path: Path, why: str) -> LabError:
    return LabError(f"{path}: cannot tell its pose format ({why}); expected one of: "
                    f"{', '.join(KNOWN)}")


def _first_data_line(path: Path) -> str:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.strip() and not line.lstrip().startswith("#"):
                    return line
    except OSError as e:
        raise LabError(f"{path}: cannot read ({e.strerror})") from None
    raise _unknown(path, "no data lines")


def _kitti_times(path: Path) -> Path:
    for times in (path.parent.parent / "sequences" / path.stem / "times.txt",
                  path.with_name(f"{path.stem}_times.txt"), path.with_name("times.txt")):
        if times.is_file():
            return times
    raise LabError(f"{path}: KITTI poses carry no times; put them beside it as "
                   f"{path.stem}_times.txt or times.txt, or in ../sequences/{path.stem}/times.txt")


def _from_rt(R: np.ndarray, t_m: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t_m
    return T


def _check_rotations(path: Path, R: np.ndarray, keys) -> None:
    if not len(R):
        return
    err = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max((1, 2))
    bad = np.flatnonzero((err > 1e-6) | (np.linalg.det(R) < 0))
    if bad.size:
        raise LabError(f"{path}: entry {keys[bad[0]]}: the rotation is not orthonormal")


def _read_bop_gt(path: Path, doc: dict, obj_id: int) -> Trajectory:
    frames, R, t = [], [], []
    for im_id, objs in doc.items():
        for o in objs:
            if o.get("obj_id") == obj_id:
                frames.append(int(im_id))
                R.append(np.asarray(o["cam_R_m2c"], np.float64).reshape(3, 3))
                t.append(np.asarray(o["cam_t_m2c"], np.float64).reshape(3) / 1000.0)
    R = np.asarray(R).reshape(-1, 3, 3)
    _check_rotations(path, R, frames)
    return Trajectory(_from_rt(R, np.asarray(t).reshape(-1, 3)), None,
                      np.asarray(frames, np.int64), "bop")


def _read_speedplus(path: Path, labels: list, seq: str | None) -> Trajectory:
    frames, q, t = [], [], []
    for i, lab in enumerate(labels):
        try:
            stem = Path(lab["filename"]).stem
            prefix, _, number = stem.rpartition("_")
            if seq is not None and prefix != seq:
                continue
            frames.append(int(number))
            q.append(np.asarray(lab["q_vbs2tango_true"], np.float64).reshape(4))
            t.append(np.asarray(lab["r_Vo2To_vbs_true"], np.float64).reshape(3))
        except (KeyError, ValueError, TypeError):
            raise LabError(f"{path}: label {i}: needs filename SEQ_NNNNNN.ext, "
                           "q_vbs2tango_true (4) and r_Vo2To_vbs_true (3)") from None
    q = np.asarray(q).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(n - 1) > 1e-3)
    if bad.size:
        raise LabError(f"{path}: label for frame {frames[bad[0]]}: quaternion norm "
                       f"{n[bad[0]]:.4f} is not 1")
    return Trajectory(geo.pose_to_transform(np.asarray(t).reshape(-1, 3), q / n[:, None]),
                      None, np.asarray(frames, np.int64), "speedplus")


def _read_json(path: Path, seq: str | None, obj_id: int) -> Trajectory:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise _unknown(path, f"not JSON: {e}") from None
    if isinstance(doc, dict) and doc and all(
            isinstance(v, list) and v and isinstance(v[0], dict) and "cam_R_m2c" in v[0]
            for v in doc.values()):
        return _read_bop_gt(path, doc, obj_id)
    if isinstance(doc, list) and doc and isinstance(doc[0], dict) and \
            "q_vbs2tango_true" in doc[0]:
        return _read_speedplus(path, doc, seq)
    raise _unknown(path, "JSON that is neither a BOP scene_gt nor a SPEED+ label list")


def _read_bop_results(path: Path, scene: int | None, obj_id: int) -> Trajectory:
    df = pd.read_csv(path)
    if scene is not None:
        df = df[df.scene_id == scene]
    df = df[df.obj_id == obj_id].sort_values("score", ascending=False, kind="stable")
    df = df.drop_duplicates("im_id")  # the best-scored estimate of each image
    try:
        R = np.array([np.array(r.split(), np.float64).reshape(3, 3) for r in df.R])
        t = np.array([np.array(v.split(), np.float64).reshape(3) for v in df.t]) / 1000.0
    except ValueError:
        raise LabError(f"{path}: R needs 9 and t 3 space-separated numbers per row") from None
    R = R.reshape(-1, 3, 3)
    _check_rotations(path, R, list(df.im_id))
    return Trajectory(_from_rt(R, t.reshape(-1, 3)), None, df.im_id.to_numpy(np.int64),
                      "bop-results")


def read_trajectory(path: str | Path, seq: str | None = None, obj_id: int = 1) -> Trajectory:
    """The poses in ``path``, whatever the format.  seq: the sequence being evaluated (SPEED+
    labels hold several; BOP results name scenes by number); obj_id: the BOP object."""
    path = Path(path)
    if not path.is_file():
        raise LabError(f"{path}: no such file")
    if path.suffix.lower() == ".json":
        return _read_json(path, seq, obj_id)
    head = _first_data_line(path).strip()
    if path.suffix.lower() == ".csv":
        cols = [c.strip() for c in head.split(",")]
        if cols[:len(POSES_COLUMNS)] == POSES_COLUMNS:
            track = read_poses(path)
            ok = track.valid
            return Trajectory(track.T_ct[ok], track.t[ok], None, "poses.csv")
        if {"scene_id", "im_id", "obj_id", "R", "t"} <= set(cols):
            return _read_bop_results(path, int(seq) if seq and seq.isdigit() else None, obj_id)
        if len(cols) >= 8:
            t, T = read_euroc(path)
            return Trajectory(T, t, None, "euroc")
        raise _unknown(path, f"a CSV whose first row has {len(cols)} fields")
    n = len(head.split())
    if n == 8:
        t, T = read_tum(path)
        return Trajectory(T, t, None, "tum")
    if n == 12:
        t, T = read_kitti(path, _kitti_times(path))
        return Trajectory(T, t, None, "kitti")
    raise _unknown(path, f"its first row has {n} fields")
