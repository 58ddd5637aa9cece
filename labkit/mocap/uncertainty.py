"""Ground-truth uncertainty: each frame's pose covariance from the error sources of its chain

    T_ct(t) = inv(T_M_rig(t + d) X) T_M_body(t + d) Y,      X = T_rig_cam, Y = T_body_cad.

Every source is a small perturbation of one factor, moved to the camera frame with the
adjoint (:func:`geometry.adjoint`), so that T_ct' = Exp(eta) T_ct with eta = (omega, v):

* ``handeye``: X Exp(xi) gives eta = -xi (the camera frame is X's right-hand frame);
* ``body_cad``: Y Exp(xi) gives eta = Ad(T_ct) xi;
* ``sync``: the time offset's sigma times the target's twist in the camera frame;
* ``mocap``: Motive's per-sample noise of the rig (eta = -Ad(X^-1) xi) and of the body
  (eta = Ad(T_ct Y^-1) xi), after the smoothing of the tracks.
* ``stereo``: the thermal camera's only: T_lwir_rgb' = Exp(eps) T_lwir_rgb (calib.yaml's
  ``stereo.cov_lwir_rgb``) gives eta = eps in the thermal camera's frame; 0 for the visible
  camera, and where calib.yaml has no covariance.
* ``intrinsics``: the visible camera's only: the turn (and shift) of X that an error of its
  intrinsics gives the hand-eye solve, which holds them fixed (calib.yaml's
  ``std_intrinsics``, propagated by :func:`labkit.mocap.ingest.solve_sync`); as
  ``handeye``.  0 where calib.yaml states no standard deviations, and for the thermal
  camera, whose stereo extrinsics, solved from the visible camera's board poses, take the
  same turn back.

The sources are independent to first order, so the covariances add.  The target origin's
position error is omega x t + v, its attitude error omega.  ``SS/poses_sigma.csv`` (and
``SS/poses_lwir_sigma.csv``, the thermal camera's: the same sources at the thermal
exposures, moved by the stereo extrinsics with :func:`labkit.core.covariance.moved`, plus
the extrinsics' own error) keeps each source's per-axis variance (camera frame) so that a
later step (``labkit register``) can replace one of them; ``sigma_*`` are the totals.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy.signal import savgol_coeffs

from labkit.core import geometry as geo
from labkit.core.dataset import read_poses, read_table
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_path

SOURCES = ("handeye", "body_cad", "sync", "mocap", "stereo", "intrinsics")
# The sources whose error changes from frame to frame (Motive's noise, what the smoothing
# leaves of it); every other one is one error for the whole capture: a calibration, a
# transform, a time offset.  A sequence's normalised errors are then far from independent
# (labkit.sim.score.honest_spread_band).
PER_FRAME_SOURCES = ("mocap",)
# Sources that a poses_sigma.csv written before them lacks; such a table reads them as 0.
LATER_SOURCES = ("stereo", "intrinsics")
AXES = ("x", "y", "z")
SIGMA_COLUMNS = ["frame", "sigma_x_mm", "sigma_y_mm", "sigma_z_mm", "sigma_att_deg",
                 *[f"{s}_{a}_mm" for s in SOURCES for a in AXES],
                 *[f"{s}_att_deg" for s in SOURCES]]


def camera_errors(T_ct: np.ndarray, eta_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis variances of the target origin's position (N, 3) m^2 and of the attitude
    (N,) rad^2 (mean over axes) from camera-frame twist covariances (N, 6, 6) at T_ct
    (N, 4, 4)."""
    P = np.concatenate([-geo.skew(T_ct[:, :3, 3]), np.broadcast_to(np.eye(3),
                                                                   (len(T_ct), 3, 3))], 2)
    # Clipped: rounding can leave a zero variance a hair below zero.
    pos = np.clip(np.einsum("nij,njk,nik->ni", P, eta_cov, P), 0.0, None)
    att = np.clip(np.trace(eta_cov[:, :3, :3], axis1=1, axis2=2) / 3.0, 0.0, None)
    return pos, att


def handeye_eta(T_ct: np.ndarray, cov_xi: np.ndarray) -> np.ndarray:
    """(N, 6, 6): X Exp(xi), xi ~ cov_xi (6, 6) in the camera frame."""
    return np.broadcast_to(cov_xi, (len(T_ct), 6, 6)).copy()


def body_cad_eta(T_ct: np.ndarray, cov_xi: np.ndarray) -> np.ndarray:
    """(N, 6, 6): Y Exp(xi), xi ~ cov_xi (6, 6) in the CAD frame."""
    A = geo.adjoint(T_ct)
    return A @ cov_xi @ np.swapaxes(A, 1, 2)


def sync_eta(t: np.ndarray, T_ct: np.ndarray, valid: np.ndarray, sigma_s: float) -> np.ndarray:
    """(N, 6, 6): a time offset error of ``sigma_s`` seconds times the target's twist in
    the camera frame (from the track itself, central differences over valid frames)."""
    out = np.zeros((len(T_ct), 6, 6))
    idx = np.flatnonzero(valid)
    if len(idx) < 2 or not np.isfinite(sigma_s) or sigma_s == 0:
        return out
    Tv, tv = T_ct[idx], t[idx]
    nxt, prv = np.r_[1:len(idx), len(idx) - 1], np.r_[0, 0:len(idx) - 1]
    dt = (tv[nxt] - tv[prv])[:, None]
    # The camera-frame twist: omega from R(t + dt) R(t - dt)^T, and v such that the
    # origin's velocity omega x t + v is the track's own.
    D = Tv[nxt, :3, :3] @ np.swapaxes(Tv[prv, :3, :3], 1, 2)
    omega = geo.matrix_to_axis_angle(D) / dt
    v = (Tv[nxt, :3, 3] - Tv[prv, :3, 3]) / dt - np.cross(omega, Tv[:, :3, 3])
    twist = np.concatenate([omega, v], 1)
    out[idx] = sigma_s**2 * np.einsum("ni,nj->nij", twist, twist)
    return out


def track_noise(t: np.ndarray, T_raw: np.ndarray, T_smooth: np.ndarray, window_s: float
                ) -> np.ndarray:
    """(6,) per-axis variances (omega rad^2, v m^2, body frame) of a smoothed rigid-body
    track's remaining noise, from the raw track's scatter about the smoothed one.  For a
    Savitzky-Golay filter with centre weight h0, raw - smooth has variance s^2 (1 - h0)
    and smooth keeps s^2 h0."""
    ok = np.isfinite(T_raw).all((1, 2)) & np.isfinite(T_smooth).all((1, 2))
    if ok.sum() < 10:
        return np.zeros(6)
    D = geo.invert_transform(T_smooth[ok]) @ T_raw[ok]
    xi = np.concatenate([geo.matrix_to_axis_angle(D[:, :3, :3]), D[:, :3, 3]], 1)
    mad = 1.4826 * np.median(np.abs(xi - np.median(xi, 0)), 0)
    win = int(round(window_s / np.median(np.diff(t)))) | 1
    if win <= 2:
        return mad**2
    h0 = savgol_coeffs(win, 2)[win // 2]
    return mad**2 / (1 - h0) * h0


def mocap_eta(T_ct: np.ndarray, X: np.ndarray, Y: np.ndarray, rig_var: np.ndarray,
              body_var: np.ndarray) -> np.ndarray:
    """(N, 6, 6): the rig's and the body's track noise (per-axis variances (6,), each in
    its body frame) in the camera frame."""
    A_rig = geo.adjoint(geo.invert_transform(X))
    A_body = geo.adjoint(T_ct @ geo.invert_transform(Y))
    return (A_rig @ np.diag(rig_var) @ A_rig.T)[None] + \
        A_body @ np.diag(body_var) @ np.swapaxes(A_body, 1, 2)


def sigma_table(frame: np.ndarray, T_ct: np.ndarray, valid: np.ndarray,
                etas: dict[str, np.ndarray]) -> pd.DataFrame:
    """The poses_sigma.csv table (SIGMA_COLUMNS) from each source's camera-frame twist
    covariance (N, 6, 6); NaN on invalid frames."""
    cols: dict = {"frame": frame}
    pos_total, att_total = np.zeros((len(T_ct), 3)), np.zeros(len(T_ct))
    T = np.where(valid[:, None, None], T_ct, np.eye(4))
    per_source = {}
    for s in SOURCES:
        pos, att = camera_errors(T, etas[s])
        per_source[s] = (pos, att)
        pos_total += pos
        att_total += att
    _fill(cols, pos_total, att_total, per_source)
    df = pd.DataFrame(cols)[SIGMA_COLUMNS]
    df.loc[~valid, SIGMA_COLUMNS[1:]] = np.nan
    return df


def _fill(cols: dict, pos_total, att_total, per_source) -> None:
    for k, a in enumerate(AXES):
        cols[f"sigma_{a}_mm"] = 1000 * np.sqrt(pos_total[:, k])
    cols["sigma_att_deg"] = np.degrees(np.sqrt(att_total))
    for s, (pos, att) in per_source.items():
        for k, a in enumerate(AXES):
            cols[f"{s}_{a}_mm"] = 1000 * np.sqrt(pos[:, k])
        cols[f"{s}_att_deg"] = np.degrees(np.sqrt(att))


def error_budget(sigma: pd.DataFrame, T_ct: np.ndarray, valid: np.ndarray,
                 body_cad_from: str = "markers") -> dict:
    """One sequence's ground-truth error budget: at its median range (m), each source's
    and the total 1-sigma of the position (mm, RMS over the axes) and of the attitude (deg),
    medians over the valid frames, the source that dominates the position, and where
    T_body_cad came from (``body_cad_from``: "markers", the marker fit of ingest, or
    "images", labkit register)."""
    ok = valid & np.isfinite(sigma["sigma_x_mm"].to_numpy())
    if not ok.any():
        return {}

    def rms(prefix):
        return float(np.median(np.sqrt(np.mean([sigma[f"{prefix}_{a}_mm"].to_numpy()[ok] ** 2
                                                for a in AXES], axis=0))))

    out = {"range_m": float(np.median(np.linalg.norm(T_ct[ok, :3, 3], axis=1))),
           "total_mm": rms("sigma"),
           "total_deg": float(np.median(sigma["sigma_att_deg"].to_numpy()[ok])),
           "sources_mm": {src: rms(src) for src in SOURCES},
           "sources_deg": {src: float(np.median(sigma[f"{src}_att_deg"].to_numpy()[ok]))
                           for src in SOURCES}}
    out["dominant"] = max(out["sources_mm"], key=out["sources_mm"].get)
    out["body_cad_from"] = body_cad_from
    return out


# What to do about the source that dominates a ground truth above GOAL_MM or GOAL_DEG.
GOAL_MM, GOAL_DEG = 1.5, 0.1
ADVICE = {"handeye": "a longer calibration capture with the board closer and more tilted "
                     "narrows T_rig_cam",
          "body_cad": "run labkit register (T_body_cad from the images), or measure the "
                      "mock-up's markers better",
          "sync": "hardware-trigger the cameras or give --time-offset",
          "mocap": "more markers, further apart, on the rig and the mock-up",
          "stereo": "more calibration views that both cameras see, closer and tilted",
          "intrinsics": "more calibration views of the visible camera, close, tilted and "
                        "reaching its image corners, narrow its principal point (labkit "
                        "calibrate)"}
# labkit register has already run: what narrows a T_body_cad registered from the images.
REGISTERED_BODY_CAD_ADVICE = ("T_body_cad is registered from the images already: sharper "
                              "images of the mock-up (focus, exposure, full resolution) or a "
                              "CAD closer to the mock-up narrow it")


def budget_lines(budget: dict | None) -> list[str]:
    """A sequence's error budget as report lines: the total, each source, and advice when
    the total misses GOAL_MM / GOAL_DEG."""
    if not budget:
        return []
    parts = ", ".join(f"{k} {x:.2f}" for k, x in budget["sources_mm"].items())
    lines = [f"    ground truth at {budget['range_m']:.2f} m: +- {budget['total_mm']:.2f} mm, "
             f"{budget['total_deg']:.3f} deg (1 sigma; mm by source: {parts}; "
             f"{budget['dominant']} dominates)"]
    if budget["total_mm"] > GOAL_MM or budget["total_deg"] > GOAL_DEG:
        worst = budget["dominant"] if budget["total_mm"] > GOAL_MM else \
            max(budget["sources_deg"], key=budget["sources_deg"].get)
        advice = REGISTERED_BODY_CAD_ADVICE if worst == "body_cad" and \
            budget.get("body_cad_from") == "images" else ADVICE[worst]
        lines.append(f"    not resolved to {GOAL_MM:g} mm, {GOAL_DEG:g} deg: {advice}")
    return lines


def write_sigma(path: str | Path, table: pd.DataFrame) -> None:
    with atomic_path(path) as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")


def read_sigma(path: str | Path) -> pd.DataFrame:
    """poses_sigma.csv (SIGMA_COLUMNS: mm and deg, 1 sigma, camera frame).  A table that
    ingest wrote before a source of LATER_SOURCES existed reads with that source at 0."""
    table = read_table(Path(path), [c for c in SIGMA_COLUMNS
                                    if not c.startswith(tuple(f"{s}_" for s in LATER_SOURCES))])
    for col in SIGMA_COLUMNS:
        if col not in table.columns:
            table[col] = 0.0
    return table


def rewrite_sigma_body_cad(seq_dir: Path, cov_xi: np.ndarray, stem: str = "poses"
                           ) -> dict | None:
    """Replace the ``body_cad`` source of SS/STEM_sigma.csv (poses: the visible camera's,
    poses_lwir: the thermal camera's) by the covariance (6, 6) of a new T_body_cad (CAD
    frame) and recompute the totals; returns the sequence's new :func:`error_budget` (None
    for a sequence without the file, left as it is)."""
    path = seq_dir / f"{stem}_sigma.csv"
    if not path.is_file():
        return None
    table = read_sigma(path)
    track = read_poses(seq_dir / f"{stem}.csv")
    if len(track) != len(table) or (track.frame != table.frame.to_numpy()).any():
        raise LabError(f"{path}: its frames are not those of {stem}.csv: run labkit ingest "
                       "again")
    T = np.where(track.valid[:, None, None], track.T_ct, np.eye(4))
    pos, att = camera_errors(T, body_cad_eta(T, cov_xi))
    per_source = {}
    for s in SOURCES:
        if s == "body_cad":
            per_source[s] = (pos, att)
        else:
            per_source[s] = (np.stack([(table[f"{s}_{a}_mm"].to_numpy() / 1000) ** 2
                                       for a in AXES], 1),
                             np.radians(table[f"{s}_att_deg"].to_numpy()) ** 2)
    cols: dict = {"frame": table.frame.to_numpy()}
    _fill(cols, sum(p for p, _ in per_source.values()), sum(a for _, a in per_source.values()),
          per_source)
    out = pd.DataFrame(cols)[SIGMA_COLUMNS]
    out.loc[~track.valid, SIGMA_COLUMNS[1:]] = np.nan
    write_sigma(path, out)
    return error_budget(out, track.T_ct, track.valid, body_cad_from="images")


def marker_fit_covariance(model_markers: np.ndarray, fit_rms_m: float) -> np.ndarray:
    """(6, 6) covariance of T_body_model Exp(xi) (model frame) from a rigid fit of K model
    markers (K, 3) m with RMS residual ``fit_rms_m``: the markers' per-axis error is
    s^2 = K rms^2 / (3K - 6); the rotation about the markers' centroid c is known to
    s^2 (sum_k [p_k - c]x^T [p_k - c]x)^-1 and the centroid to s^2 / K.  About the model
    origin, v = dc - omega x c."""
    K = len(model_markers)
    s2 = K * fit_rms_m**2 / max(3 * K - 6, 1)
    c = model_markers.mean(0)
    S = geo.skew(model_markers - c)
    cov_w = s2 * np.linalg.inv(np.einsum("kji,kjl->il", S, S))
    M = np.zeros((6, 6))  # (omega, dc) -> (omega, v)
    M[:3, :3] = np.eye(3)
    M[3:, :3] = geo.skew(c)  # v = dc - omega x c = dc + c x omega
    M[3:, 3:] = np.eye(3)
    cov = np.zeros((6, 6))
    cov[:3, :3] = cov_w
    cov[3:, 3:] = s2 / K * np.eye(3)
    return M @ cov @ M.T
