"""Trajectory files other tools use: TUM (``t tx ty tz qx qy qz qw``, as evo reads) and a
plain pose CSV (t, x, y, z, qx, qy, qz, qw with stated length units) for other mocap systems.
Quaternions are converted to/from our (w, x, y, z) here, at the boundary.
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
    ok = track.valid & np.isfinite(track.T_ct).all((1, 2))
    t, q = geo.transform_to_pose(track.T_ct[ok])
    arr = np.column_stack([track.t[ok], t, q[:, [1, 2, 3, 0]]])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, arr, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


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
