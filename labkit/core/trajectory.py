"""Trajectory files other tools use, each read back by the same module: TUM
(``t tx ty tz qx qy qz qw``), KITTI odometry (12 numbers per line, the 3x4 ``[R | t]`` row by
row, with the times in a separate one-column file), EuRoC/ASL ground-truth CSV
(``#timestamp [ns], p_x, p_y, p_z [m], q_w, q_x, q_y, q_z``), as evo reads them all, and a
plain pose CSV (t, x, y, z, qx, qy, qz, qw with stated length units) for other mocap systems.
Quaternions are converted to/from our (w, x, y, z) here, at the boundary.

A track's pose is ``T_ct``: the target in the camera frame, not a camera in a world frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from labkit.core import geometry as geo
from labkit.core.cad import UNITS
from labkit.core.dataset import PoseTrack
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_path


def write_tum(path: str | Path, track: PoseTrack) -> None:
    """Valid rows of a track as a TUM file (times in seconds, metres)."""
    t, T = _valid_rows(track)
    xyz, q = geo.transform_to_pose(T)
    arr = np.column_stack([t, xyz, q[:, [1, 2, 3, 0]]])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, arr, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def _valid_rows(track: PoseTrack) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,) s, T (N, 4, 4)) of the rows with a trustworthy pose."""
    ok = track.valid & np.isfinite(track.T_ct).all((1, 2))
    return track.t[ok], track.T_ct[ok]


def write_kitti(path: str | Path, times_path: str | Path, track: PoseTrack) -> None:
    """Valid rows as a KITTI odometry pose file (3x4 ``[R | t]`` row-major, metres) and its
    times file (one time per line, seconds, camera clock)."""
    t, T = _valid_rows(track)
    with atomic_path(path) as tmp:
        tmp.write_text("".join(" ".join(map(repr, row)) + "\n"
                               for row in T[:, :3, :].reshape(-1, 12).tolist()))
    with atomic_path(times_path) as tmp:
        np.savetxt(tmp, t, fmt="%.9f")


def write_euroc(path: str | Path, track: PoseTrack) -> None:
    """Valid rows as an EuRoC/ASL ground-truth CSV: integer nanoseconds, position (m),
    quaternion w, x, y, z."""
    t, T = _valid_rows(track)
    xyz, q = geo.transform_to_pose(T)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],"
                "q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n")
        for ti, p, qi in zip(np.round(t * 1e9).astype(np.int64), xyz, q, strict=True):
            f.write(",".join([str(ti), *map(repr, [*p.tolist(), *qi.tolist()])]) + "\n")


def _finish(path: Path, t: np.ndarray, xyz: np.ndarray, q_xyzw: np.ndarray):
    if len(t) == 0:
        raise LabError(f"{path}: no poses")
    bad = np.flatnonzero(~(np.isfinite(t) & np.isfinite(xyz).all(1) & np.isfinite(q_xyzw).all(1)))
    if bad.size:
        raise LabError(f"{path}: row {bad[0] + 1} has a missing or non-numeric value")
    n = np.linalg.norm(q_xyzw, axis=1)
    bad = np.flatnonzero(np.abs(n - 1) > 1e-3)
    if bad.size:
        raise LabError(f"{path}: row {bad[0] + 1}: quaternion norm {n[bad[0]]:.4f} is not 1")
    if np.any(np.diff(t) < 0):
        raise LabError(f"{path}: timestamps must not decrease")
    return t, geo.pose_to_transform(xyz, q_xyzw[:, [3, 0, 1, 2]])


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM file -> (t (N,) s, T (N, 4, 4)).  '#' lines are comments."""
    path = Path(path)
    try:
        arr = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as e:
        raise LabError(f"{path}: not a TUM trajectory ({e})") from None
    if arr.shape[1] != 8:
        raise LabError(f"{path}: TUM rows need 8 values (t tx ty tz qx qy qz qw), got "
                          f"{arr.shape[1]}")
    return _finish(path, arr[:, 0], arr[:, 1:4], arr[:, 4:8])


def read_pose_csv(path: str | Path, units: str = "m") -> tuple[np.ndarray, np.ndarray]:
    """CSV with columns t, x, y, z, qx, qy, qz, qw (header required; ``units`` of x, y, z)."""
    path = Path(path)
    if units not in UNITS:
        raise LabError(f"units must be one of {', '.join(UNITS)}")
    cols = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    try:
        df = pd.read_csv(path)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as e:
        raise LabError(f"{path}: not a readable CSV ({e})") from None
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise LabError(f"{path}: missing column(s) {', '.join(missing)}; expected "
                          f"{','.join(cols)}")
    arr = df[cols].apply(pd.to_numeric, errors="coerce").to_numpy(np.float64)
    return _finish(path, arr[:, 0], arr[:, 1:4] * UNITS[units], arr[:, 4:8])


def _load_numbers(path: Path, what: str, delimiter=None) -> np.ndarray:
    try:
        return np.loadtxt(path, comments="#", ndmin=2, delimiter=delimiter)
    except (OSError, ValueError) as e:
        raise LabError(f"{path}: not a {what} ({e})") from None


def read_kitti(path: str | Path, times_path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI pose file and its times file -> (t (N,) s, T (N, 4, 4))."""
    path, times_path = Path(path), Path(times_path)
    arr = _load_numbers(path, "KITTI pose file")
    if arr.shape[1] != 12:
        raise LabError(f"{path}: KITTI rows need 12 values (a 3x4 [R | t]), got {arr.shape[1]}")
    t = _load_numbers(times_path, "times file (one time per line)")
    if t.shape[1] != 1 or len(t) != len(arr):
        raise LabError(f"{times_path}: needs one time per line for each of the {len(arr)} "
                       f"poses of {path.name}, has {len(t)} line(s) of {t.shape[1]} value(s)")
    T = np.tile(np.eye(4), (len(arr), 1, 1))
    T[:, :3, :] = arr.reshape(-1, 3, 4)
    R = T[:, :3, :3]
    bad = np.flatnonzero(np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max((1, 2)) > 1e-6)
    if bad.size:
        raise LabError(f"{path}: row {bad[0] + 1}: the rotation is not orthonormal")
    xyz, q = geo.transform_to_pose(T)
    return _finish(path, t[:, 0], xyz, q[:, [1, 2, 3, 0]])


def read_euroc(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC/ASL CSV (ns, p, q w x y z, further columns ignored) -> (t (N,) s, T (N, 4, 4))."""
    path = Path(path)
    arr = _load_numbers(path, "EuRoC CSV", delimiter=",")
    if arr.shape[1] < 8:
        raise LabError(f"{path}: EuRoC rows need at least 8 values (ns, p_x, p_y, p_z, q_w, "
                       f"q_x, q_y, q_z), got {arr.shape[1]}")
    return _finish(path, arr[:, 0] * 1e-9, arr[:, 1:4], arr[:, [5, 6, 7, 4]])
