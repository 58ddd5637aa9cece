"""``labkit ingest``: motion capture -> time offset, hand-eye, and a pose for every frame.

Frames (docs/dataset.md): ``M`` mocap world; ``rig`` the CameraRig rigid body; ``cam`` the
visible camera; ``bb`` the CalibBoard rigid body; ``board`` the target's object-point frame;
``body`` the Jason1 rigid body; ``cad`` the CAD frame.  Clocks: t_mocap = t_cam + offset
(+ drift t_cam with ``fit_drift``).

    T_cam_board(t) = inv(T_M_rig(t + d) T_rig_cam) T_M_bb(t + d) T_bb_board   (calibration)
    T_ct(t)        = inv(T_M_rig(t + d) T_rig_cam) T_M_body(t + d) T_body_cad (sequences)
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from labkit.core import covariance
from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.dataset import (
    PoseTrack,
    read_calib,
    read_frames,
    read_lab,
    write_calib,
    write_poses,
)
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_path, dataset_lock, write_json
from labkit.core.options import CadSpec, RunOptions, StepReport
from labkit.core.trajectory import write_tum
from labkit.mocap import tracks as mc
from labkit.mocap import uncertainty as unc
from labkit.mocap.motive import (
    MotiveTake,
    RigidBodyTrack,
    read_motive_csv,
    read_motive_header,
    take_start_s,
)

log = logging.getLogger(__name__)

MAX_PNP_RMS_PX = 2.0
# Calibration frames searched for board views for the time offset and hand-eye (every
# second frame of a 120 s capture at 10 Hz).  The hand-eye rotation is noise-limited, so
# every view narrows it, and its error grows with range (docs/ingest.md has the figures).
SYNC_FRAMES = 600


@dataclass(frozen=True)
class IngestOptions:
    """max_gap (s): longest mocap gap interpolated across; smooth_s (s): Savitzky-Golay
    window applied to rigid-body tracks; max_offset (s): coarse search range;
    time_offset: a known offset (s), skipping its estimation; fit_drift: also estimate a
    linear clock drift, t_mocap = (1 + drift) t_cam + offset (otherwise drift = 0);
    export_tum: also write SS/poses.tum and SS/poses_lwir.tum; rig_body, target_body: the
    Motive rigid bodies of the camera rig and the mock-up (None: the dataset's lab.yaml, else
    CameraRig and Jason1); take_clock: 'shared' (every take's times on one mocap clock, the
    calibration capture's) or 'start' (each take's times start at its own 0: they are moved
    onto the calibration take's clock by the difference of the takes' starts,
    :func:`labkit.mocap.motive.take_start_s`); cad: the mock-up's model, whose
    markers.json gives T_body_cad (default: the dataset's, lab.yaml's)."""

    max_gap: float = 0.1
    smooth_s: float = 0.25
    max_offset: float = 1.0
    time_offset: float | None = None
    fit_drift: bool = False
    export_tum: bool = False
    rig_body: str | None = None
    target_body: str | None = None
    take_clock: str = "shared"
    cad: CadSpec = CadSpec()


@dataclass
class SyncResult:
    time_offset: float
    time_offset_std: float
    coarse_offset: float | None
    T_rig_cam: np.ndarray
    rms_px: float
    per_view_rms_px: list[float]
    T_rig_cam_cv2: np.ndarray | None
    curve: tuple[np.ndarray, np.ndarray] | None = None
    views: int = 0
    time_drift: float = 0.0
    time_drift_std: float = float("nan")
    T_bb_board: np.ndarray = field(default_factory=lambda: np.eye(4))
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((12, 12)))
    extras: dict = field(default_factory=dict)
    # The same unknowns' covariance from the visible camera's intrinsics (calib.yaml's
    # std_intrinsics), which the solve holds fixed; None: calib.yaml states none.
    intrinsics_covariance: np.ndarray | None = None

    def std_mm_deg(self, block: slice) -> tuple[float, float]:
        """(translation mm, rotation deg): the largest 1-sigma of one transform's unknowns
        (``HAND_EYE`` for T_rig_cam, ``BOARD`` for T_bb_board)."""
        return _std_mm_deg(self.covariance[block, block], self.T_rig_cam
                           if block == HAND_EYE else None)


def _std_mm_deg(cov: np.ndarray, X: np.ndarray | None = None) -> tuple[float, float]:
    """(translation mm, rotation deg): the largest 1-sigma of a transform's 6 unknowns
    (rotation, translation) of covariance cov (6, 6).  X: the transform, where cov is of
    its own rotation vector and translation (T_rig_cam's, a half turn, where a rotation
    vector's components are not angles): then of the twist xi, X' = X Exp(xi)."""
    if X is not None:
        cov = covariance.param_to_right_twist(X, cov)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    return float(1000 * sd[3:].max()), float(np.degrees(sd[:3].max()))


def _marker_array(body: RigidBodyTrack) -> np.ndarray:
    if not body.markers:
        raise LabError(f"rigid body {body.name!r} has no 'Rigid Body Marker' columns: "
                          "export them from Motive (Rigid Body Markers: on)")
    return np.stack([body.markers[k] for k in body.markers], axis=1)  # (N, K, 3)


def tracked_body(take: MotiveTake, name: str) -> RigidBodyTrack:
    """The take's rigid body ``name`` with the samples its solve glitched on made invalid
    (:func:`tracks.solver_glitches`, from its labelled markers ``name:marker``; a take
    exported without labelled markers is used as it is)."""
    body = take.rigid_body(name)
    labelled = [take.markers.get(f"{body.name}:{m}") for m in body.markers]
    if not body.markers or any(m is None for m in labelled):
        return body
    bad = mc.solver_glitches(_marker_array(body), np.stack(labelled, axis=1))
    if not bad.any():
        return body
    log.info("%s: %s: %d samples where the solve does not fit its own markers (a ghost or "
             "a swapped label) are treated as gaps", take.path, name, bad.sum())
    pos, quat = body.position.copy(), body.quat.copy()
    pos[bad], quat[bad] = np.nan, np.nan
    return RigidBodyTrack(body.name, pos, quat, body.markers)


def body_to_model(body: RigidBodyTrack, model_markers: np.ndarray, what: str,
                  stride: int = 10, mocap: str | Path = "mocap.csv") -> tuple[np.ndarray, float]:
    """T_body_model (4, 4): from a rigid body's exported marker positions and the same
    markers' coordinates in a model frame (board.yaml, cad/markers.json), robustly averaged
    over frames.  Returns it and the fit RMS (m).  Units that disagree show up as a large
    RMS and are refused; ``what`` and ``mocap`` name the two files in the message."""
    if len(model_markers) < 3:
        raise LabError(f"{what}: {len(model_markers)} marker(s); tying rigid body "
                       f"{body.name!r} to the model needs at least 3 markers that are not "
                       "in a line: list them all with their coordinates")
    pts = _marker_array(body)
    T_M_body = body.T_world_body
    ok = np.flatnonzero(mc.valid_rows(T_M_body) & np.isfinite(pts).all((1, 2)))
    if len(ok) == 0:
        raise LabError(f"rigid body {body.name!r}: no frame with all markers seen")
    if pts.shape[1] < len(model_markers):
        raise LabError(f"{what}: {len(model_markers)} markers in the model but rigid body "
                          f"{body.name!r} has {pts.shape[1]}")
    perm = mc.match_markers(model_markers, pts[ok[0]])
    used = ok[::stride]
    seen = pts[used][:, perm]
    T, _ = geo.rigid_fit(model_markers, seen)
    rms = np.sqrt(np.mean(np.sum((geo.transform_points(T, model_markers) - seen) ** 2, -1), -1))
    estimates = geo.invert_transform(T_M_body[used]) @ T
    fit_rms = float(np.median(rms))
    spread = float(np.linalg.norm(model_markers - model_markers.mean(0), axis=1).mean())
    if fit_rms > 0.05 * spread + 0.003:
        ratio = np.linalg.norm(pts[ok[0], perm] - pts[ok[0], perm].mean(0), axis=1).mean() / \
            max(spread, 1e-9)
        raise LabError(f"{what}: the model's markers do not fit rigid body {body.name!r} "
                       f"of {mocap} (RMS {1000 * fit_rms:.1f} mm; the mocap markers are "
                       f"{ratio:.3g}x the model's size): check the Length Units of {mocap} "
                       f"and the units of {what}")
    T, _ = mc.mean_transform(estimates)
    return T, fit_rms


def _board_views(dataset: Path, calib, target, frames, run: RunOptions):
    from calib.core import board_pose
    from calib.pipeline import ENOUGH_VIEWS, detect_all, views_from_detections

    cap = dataset / "calib"
    stride = max(1, len(frames) // SYNC_FRAMES)
    idx = np.arange(0, len(frames), stride)
    paths = {str(cap / frames.rgb_file[i]): int(i) for i in idx}
    det = detect_all(list(paths), target, False, run.workers, "detect board",
                     run.progress, ENOUGH_VIEWS)
    views = views_from_detections(target, det, paths)
    if len(views) < 6:
        raise LabError(f"{cap}: the board was found in only {len(views)} visible frames "
                          "(at least 6 needed for the time offset and hand-eye)")
    rows = np.array(sorted(views))
    fits = [board_pose(calib.rgb, views[r]) for r in rows]
    # A view the calibrated camera cannot explain (a bad detection) would bias the solve.
    good = np.array([rms < MAX_PNP_RMS_PX for _, rms in fits])
    if (~good).any():
        log.info("dropped %d board views with PnP RMS > %g px", (~good).sum(), MAX_PNP_RMS_PX)
    rows = rows[good]
    T_cam_board = np.stack([T for (T, _), g in zip(fits, good, strict=True) if g])
    return rows, views, T_cam_board


# Unknowns of the joint solve: T_rig_cam, then the correction of T_bb_board, then the clock.
HAND_EYE, BOARD, CLOCK = slice(0, 6), slice(6, 12), 12
# A board rigid body the calibration capture pins down less well than this is refused: the
# poses of every sequence would inherit the ambiguity through T_rig_cam.
MAX_BOARD_STD_MM, MAX_BOARD_STD_DEG = 3.0, 0.3


def solve_sync(t_cam: np.ndarray, views: list, T_cam_board: np.ndarray, camera,
               t_m: np.ndarray, T_M_rig: np.ndarray, T_M_bb: np.ndarray,
               T_bb_board: np.ndarray, options: IngestOptions,
               camera_std: np.ndarray | None = None) -> SyncResult:
    """Time offset, T_rig_cam and T_bb_board from board views (t_cam (V,), camera-frame
    board poses, detections) against the rig's and the board's rigid-body tracks on the
    mocap clock (t_m): a coarse offset from the board's angular speed, a first hand-eye from
    the views' robust mean, then one joint least-squares solve of the board corners'
    reprojection (a robot-world hand-eye problem: the camera and the board's pattern are
    both unknown against their rigid bodies).  T_bb_board: the start, from the board's
    measured markers.  camera_std: the camera's intrinsics' standard deviations (calib.yaml's
    std_intrinsics), propagated into the result's ``intrinsics_covariance``."""
    coarse, curve = _coarse_offset(t_cam, T_cam_board, t_m, T_M_bb, options)
    d0 = coarse if options.time_offset is None else options.time_offset
    tracks = _SyncTracks(t_cam, t_m, T_M_rig, T_M_bb, options.max_gap)
    X0, keep = _initial_hand_eye(tracks, T_cam_board, T_bb_board, d0)
    tracks.t_cam = t_cam[keep]
    T_cam_board = T_cam_board[keep]
    views = [views[i] for i in keep]
    sol, free = _joint_sync(tracks, views, camera, X0, T_bb_board, d0, options)
    intrinsics_cov = None if camera_std is None else _intrinsics_covariance(
        lambda cam: _sync_residual(tracks, views, cam, T_bb_board, d0, free), camera, sol.x,
        camera_std, free)
    X = geo.make_transform(geo.axis_angle_to_matrix(sol.x[:3]), sol.x[3:6])
    Y = T_bb_board @ geo.make_transform(geo.axis_angle_to_matrix(sol.x[6:9]), sol.x[9:12])
    d, k = _clock(sol.x, free, d0)
    r = sol.fun.reshape(-1, 2)
    sizes = np.cumsum([0] + [len(v[0]) for v in views])
    cov = covariance.clustered_covariance(sol.jac, sol.fun, 2 * sizes)  # a view: its corners' u, v
    std = {key: float(np.sqrt(cov[CLOCK + i, CLOCK + i])) for i, key in enumerate(free)}
    per_view = [float(np.sqrt((r[sizes[i]:sizes[i + 1]] ** 2).sum(1).mean()))
                for i in range(len(views))]
    Tr, Tb, ok = tracks.at(d, k)
    result = SyncResult(float(d), std.get("offset", float("nan")), coarse, X,
                        float(np.sqrt((r**2).sum(1).mean())), per_view,
                        _cv2_hand_eye(T_cam_board, Tr, Tb @ Y, ok), curve, len(views),
                        time_drift=float(k), time_drift_std=std.get("drift", float("nan")),
                        T_bb_board=Y, covariance=cov, intrinsics_covariance=intrinsics_cov)
    mm, deg = result.std_mm_deg(BOARD)
    if not (mm <= MAX_BOARD_STD_MM and deg <= MAX_BOARD_STD_DEG):
        raise LabError(f"the calibration capture cannot tell the board's pattern from the "
                       f"camera rig (T_bb_board uncertain by {mm:.1f} mm, {deg:.2f} deg; at "
                       f"most {MAX_BOARD_STD_MM:g} mm, {MAX_BOARD_STD_DEG:g} deg): capture "
                       "it again turning the board about at least two different axes "
                       "(tilt it 20-30 deg left-right and up-down, and rotate it in its "
                       "plane) in front of the cameras")
    return result


def _coarse_offset(t_cam, T_cam_board, t_m, T_M_board, options: IngestOptions):
    """(coarse offset s, (candidates, correlation)) from the board's angular speed, the same
    in both frames since the rig is static; (None, None) when the offset is given."""
    if options.time_offset is not None:
        return None, None
    tc, w_cam = mc.angular_speed(t_cam, T_cam_board)
    tm, w_m = mc.angular_speed(t_m, T_M_board)
    # Clocks may count from different origins (epoch seconds against a take from 0): the
    # search of +-max_offset is centred on the best lag over the whole overlap when that
    # lies outside it, and on zero (as always) when it lies inside.
    centre = mc.global_time_offset(tc, w_cam, tm, w_m)
    if abs(centre) <= options.max_offset:
        centre = 0.0
    coarse, offs, corr = mc.coarse_time_offset(tc, w_cam, tm - centre, w_m,
                                               options.max_offset, 0.002)
    return coarse + centre, (offs + centre, corr)


class _SyncTracks:
    """The rig's and the board's mocap tracks at the board views' times under a clock
    model t_mocap = (1 + k) t_cam + d."""

    def __init__(self, t_cam, t_m, T_M_rig, T_M_board, max_gap: float):
        self.t_cam, self.t_m, self.max_gap = t_cam, t_m, max_gap
        self.T_M_rig, self.T_M_board = T_M_rig, T_M_board

    def at(self, d: float, k: float = 0.0):
        """(T_M_rig (V, 4, 4), T_M_board (V, 4, 4), both-tracked (V,) bool)."""
        tq = (1 + k) * self.t_cam + d
        Tr, ok_r = mc.interpolate_poses(self.t_m, self.T_M_rig, tq, self.max_gap)
        Tb, ok_b = mc.interpolate_poses(self.t_m, self.T_M_board, tq, self.max_gap)
        return Tr, Tb, ok_r & ok_b


def _mocap_cover(tracks: _SyncTracks, d0: float, what: str):
    """``tracks.at(d0)``, refused in one line when fewer than 6 of the times (``what``)
    have motion capture of both bodies around them."""
    Tr, Tb, ok = tracks.at(d0)
    t_cam, t_m = tracks.t_cam, tracks.t_m
    if ok.sum() < 6:
        raise LabError(f"only {ok.sum()} of the {len(t_cam)} {what} have motion capture of "
                       "both the rig and the board around them at a time offset of "
                       f"{1000 * d0:.1f} ms (6 needed): the mocap covers "
                       f"{t_m.min():.2f}-{t_m.max():.2f} s, the {what} need "
                       f"{t_cam.min() + d0:.2f}-{t_cam.max() + d0:.2f} s; wrong file, or "
                       "a wrong --time-offset?")
    return Tr, Tb, ok


def _initial_hand_eye(tracks: _SyncTracks, T_cam_board: np.ndarray, T_bb_board: np.ndarray,
                      d0: float):
    """(T_rig_cam from the views' robust mean, indices of the views that agree with it).
    Views whose single-view hand-eye disagrees with the others' (bad detection, fast
    motion) stay out of the joint solve."""
    Tr, Tb, ok = _mocap_cover(tracks, d0, "board views")
    X0, inlier = mc.mean_transform(geo.invert_transform(Tr[ok]) @ Tb[ok] @ T_bb_board @
                                   geo.invert_transform(T_cam_board[ok]))
    if np.linalg.norm(X0[:3, 3]) > 2.0:
        raise LabError(f"the camera is {np.linalg.norm(X0[:3, 3]):.2f} m from the "
                       "CameraRig rigid body: implausible for a rig; check the units of "
                       "mocap.csv and board.yaml")
    return X0, np.flatnonzero(ok)[inlier]


def _clock(x: np.ndarray, free: list[str], d0: float) -> tuple[float, float]:
    """(offset, drift) from the solve's unknowns (the offset as a change of d0, so that a
    clock counting from the epoch gets the same finite-difference step as one from zero);
    the fixed ones keep d0 and 0."""
    d = d0 + x[CLOCK + free.index("offset")] if "offset" in free else d0
    k = x[CLOCK + free.index("drift")] if "drift" in free else 0.0
    return d, k


# Unknowns' steps: 1e-6 rad and m for the transforms (scipy scales them by max(1, |x|), and
# the corrections start at 0), 0.1 ms of offset, 2e-6 (60 us over a 30 s capture) of drift.
_STEPS = {"transform": 1e-6, "offset": 1e-4, "drift": 2e-6}


def _sync_residual(tracks: _SyncTracks, views: list, camera, Y0: np.ndarray, d0: float,
                   free: list[str]):
    """The joint solve's residual function of its unknowns x (:func:`_joint_sync`): every
    board corner's reprojection error (px) through the mocap chain and ``camera``."""
    sizes = np.cumsum([0] + [len(v[0]) for v in views])
    P = np.concatenate([v[0] for v in views]).astype(np.float64)
    uv = np.concatenate([v[1] for v in views]).astype(np.float64)
    view_of = np.repeat(np.arange(len(views)), np.diff(sizes))

    def residual(x):
        X = geo.make_transform(geo.axis_angle_to_matrix(x[:3]), x[3:6])
        Y = Y0 @ geo.make_transform(geo.axis_angle_to_matrix(x[6:9]), x[9:12])
        Tr_, Tb_, ok_ = tracks.at(*_clock(x, free, d0))
        T_cb = np.tile(geo.make_transform(np.eye(3), [0.0, 0.0, 1.0]), (len(views), 1, 1))
        T_cb[ok_] = geo.invert_transform(Tr_[ok_] @ X) @ Tb_[ok_] @ Y
        p_cam = np.einsum("nij,nj->ni", T_cb[view_of, :3, :3], P) + T_cb[view_of, :3, 3]
        res = camera.project(p_cam) - uv
        res[~ok_[view_of]] = 0.0  # views that lost their mocap at this offset
        return res.ravel()

    return residual


def _joint_sync(tracks: _SyncTracks, views: list, camera, X0: np.ndarray,
                Y0: np.ndarray, d0: float, options: IngestOptions):
    """scipy least_squares over T_rig_cam (6), a correction of T_bb_board (6, in the board
    frame: T_bb_board = Y0 exp(x[6:12])) and the free clock terms; returns (solution,
    names of the free clock terms)."""
    free = [k for k, f in (("offset", options.time_offset is None),
                           ("drift", options.fit_drift)) if f]
    x0 = np.concatenate([geo.matrix_to_axis_angle(X0[:3, :3]), X0[:3, 3], np.zeros(6),
                         np.zeros(len(free))])
    sol = least_squares(_sync_residual(tracks, views, camera, Y0, d0, free), x0,
                        loss="soft_l1", f_scale=1.0, diff_step=_diff_steps(free))
    return sol, free


def _diff_steps(free: list[str]) -> np.ndarray:
    return np.r_[np.full(12, _STEPS["transform"]), [_STEPS[k] for k in free]]


def _intrinsics_covariance(residual_for, camera, x: np.ndarray, std: np.ndarray,
                           free: list[str]) -> np.ndarray:
    """(n, n) covariance of the joint solve's unknowns x (n,) from the camera's intrinsics,
    which the solve holds fixed: std (4 + len(dist),) the standard deviations of fx, fy,
    cx, cy (px) and of each distortion coefficient, taken as independent (OpenCV states no
    correlations).  To first order a change dc of the intrinsics moves the solution by
    dx = -J_x^+ J_c dc, the least-squares step that the changed residuals ask for (J_x,
    J_c: the residuals' derivatives, central differences).  A principal point off by d px
    turns T_rig_cam by about d / f rad, and every target r metres away moves r d / f
    sideways: the hand-eye absorbs what only perspective tells from a turned camera
    (docs/ingest.md).  residual_for: camera -> residual function of x; free: the clock
    terms among x (:func:`_joint_sync`)."""
    J_x = _central_jacobian(residual_for(camera), x,
                            _diff_steps(free) * np.maximum(1.0, np.abs(x)))
    c0 = np.r_[camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2], camera.dist]

    def at(c):
        K = np.array([[c[0], 0.0, c[2]], [0.0, c[1], c[3]], [0.0, 0.0, 1.0]])
        return residual_for(Camera(camera.width, camera.height, K, c[4:]))(x)

    J_c = _central_jacobian(at, c0, 1e-4 * np.maximum(1.0, np.abs(c0)))
    A = -np.linalg.lstsq(J_x, J_c, rcond=None)[0]
    return (A * np.asarray(std, np.float64) ** 2) @ A.T


def _central_jacobian(fun, p: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(M, n) derivatives of fun: (n,) -> (M,) at p by central differences of steps (n,)."""
    return np.stack([(fun(p + e) - fun(p - e)) / (2 * h)
                     for e, h in zip(np.diag(steps), steps, strict=True)], 1)


def _cv2_hand_eye(T_cam_board, T_M_rig, T_M_board, ok) -> np.ndarray | None:
    """Cross-check with cv2.calibrateRobotWorldHandEye for a static rig: the board plays the
    'camera', the camera plays the 'world', the mocap world is the 'base' and the board's
    rigid body the 'gripper' (T_board_cam T_cam_M = T_board_bb T_bb_M).  Returns T_rig_cam."""
    ok = ok & mc.valid_rows(T_cam_board)
    if ok.sum() < 3:
        return None
    A = geo.invert_transform(T_cam_board[ok])          # world2cam: T_board_cam
    B = geo.invert_transform(T_M_board[ok])            # base2gripper: T_board_M
    def split(T):
        return ([np.ascontiguousarray(x[:3, :3]) for x in T],
                [x[:3, 3].reshape(3, 1).copy() for x in T])

    try:
        R_bw, t_bw, _, _ = cv2.calibrateRobotWorldHandEye(*split(A), *split(B))
    except cv2.error as e:
        log.warning("cv2.calibrateRobotWorldHandEye failed (%s); no cross-check", e.msg)
        return None
    T_cam_M = geo.make_transform(R_bw, np.asarray(t_bw).ravel())
    T_M_rig, _ = mc.mean_transform(T_M_rig[ok])
    return geo.invert_transform(T_M_rig) @ geo.invert_transform(T_cam_M)


def _camera_track(t_m: np.ndarray, T_rig: np.ndarray, T_body: np.ndarray, t_cam: np.ndarray,
                  sync: SyncResult, T_body_cad: np.ndarray, options: IngestOptions, what: str,
                  camera: str):
    """T_ct (N, 4, 4) of one camera (``camera``: its name in messages) at its timestamps
    t_cam (N,) s, camera clock, and valid (N,) bool; NaN where invalid.  t_m, T_rig,
    T_body: the take's times and smoothed rig and body tracks."""
    X = sync.T_rig_cam
    tq = (1 + sync.time_drift) * t_cam + sync.time_offset
    if tq.max() < t_m.min() or tq.min() > t_m.max():
        raise LabError(f"{what}: the mocap covers {t_m.min():.2f}-{t_m.max():.2f} s but the "
                          f"frames need {tq.min():.2f}-{tq.max():.2f} s (mocap clock): wrong "
                          "file, or a wrong --time-offset?")
    outside = (tq < t_m.min()) | (tq > t_m.max())
    if outside.any():
        log.warning("%s: the mocap covers %.2f-%.2f s but %d %s frames fall outside it "
                    "(the frames span %.2f-%.2f s, mocap clock): they are marked invalid",
                    what, t_m.min(), t_m.max(), outside.sum(), camera, tq.min(), tq.max())
    Tr, ok_r = mc.interpolate_poses(t_m, T_rig, tq, options.max_gap)
    Tb, ok_b = mc.interpolate_poses(t_m, T_body, tq, options.max_gap)
    ok = ok_r & ok_b
    T = np.full((len(tq), 4, 4), np.nan)
    T[ok] = geo.invert_transform(Tr[ok] @ X) @ Tb[ok] @ T_body_cad
    return T, ok


class IngestReport(StepReport):
    """ingest_report.json: the time offset (and drift), the hand-eye solve and its cv2
    cross-check, T_body_cad, and per sequence its frame counts."""

    def summary(self) -> str:
        r = self.content
        std = r["time_offset_std_s"]
        lines = [f"time offset (mocap - camera): {1000 * r['time_offset_s']:.2f} ms"
                 + (f" +- {1000 * std:.2f} ms" if std == std else " (given)")
                 + f"; hand-eye RMS {r['sync_rms_px']:.3f} px over {r['sync_views']} board "
                 "views"]
        if r["time_drift_std_ppm"] == r["time_drift_std_ppm"]:  # fitted (NaN when not)
            lines.append(f"clock drift: {r['time_drift_ppm']:.1f} +- "
                         f"{r['time_drift_std_ppm']:.1f} ppm")
        if "cv2_hand_eye_difference" in r:
            d = r["cv2_hand_eye_difference"]
            lines.append(f"cv2.calibrateRobotWorldHandEye agrees to {d['trans_mm']:.2f} mm, "
                         f"{d['rot_deg']:.3f} deg")
        from_intrinsics = r.get("T_rig_cam_intrinsics_std_mm_deg")
        if from_intrinsics is None:
            lines.append("calib.yaml states no standard deviations of the visible camera's "
                         "intrinsics (std_intrinsics): their error is not in the sigma below "
                         "(labkit calibrate states them; docs/real_lab.md)")
        else:
            lines.append("the visible camera's intrinsics (calib.yaml's std_intrinsics) leave "
                         f"T_rig_cam uncertain by +- {from_intrinsics[0]:.2f} mm, "
                         f"{from_intrinsics[1]:.3f} deg (the 'intrinsics' source below)")
        mm, deg = r["T_bb_board_std_mm_deg"]
        lines.append(f"board pattern against its rigid body (T_bb_board) solved to +- "
                     f"{mm:.2f} mm, {deg:.3f} deg")
        for s, v in r["sequences"].items():
            lines.append(f"{s}: {v['frames']} frames, {v['invalid_frames']} invalid -> "
                         f"{self.dataset / s / 'poses.csv'}")
            lines += unc.budget_lines(v.get("error_budget"))
        if r.get("T_body_cad_source") == "markers":
            lines.append("T_body_cad is the marker fit: run labkit register to register it "
                         "from the images")
        return "\n".join(lines)


def ingest(dataset: str | Path, *, options: IngestOptions | None = None,
           run: RunOptions | None = None) -> IngestReport:
    """Solve the time offset and hand-eye transforms from the calibration capture and
    T_body_cad from the mock-up's markers, then write every sequence's poses.csv and
    poses_lwir.csv, calib.yaml's mocap section, reports/ingest/ and ingest_report.json."""
    options, run = options or IngestOptions(), run or RunOptions()
    dataset = Path(dataset)
    lab = read_lab(dataset)
    options = dataclasses.replace(options, rig_body=options.rig_body or lab.rig_body,
                                  target_body=options.target_body or lab.target_body)
    with dataset_lock(dataset, "ingest"):
        calib = read_calib(dataset / "calib.yaml")
        sync, board_fit = _solve_calibration_capture(dataset, calib, options, run)
        seqs = run.sequences(dataset)
        takes = {s: read_motive_csv(dataset / s / "mocap.csv") for s in seqs}
        shifts = _take_shifts(dataset, takes, options.take_clock)
        bodies = {s: (tracked_body(t, options.rig_body), tracked_body(t, options.target_body))
                  for s, t in takes.items()}
        body_cad = _solve_body_cad(dataset, takes, bodies, options)
        tracks = {s: _sequence_tracks(dataset, s, takes[s].time + shifts[s], *bodies[s], calib,
                                      sync, body_cad, options) for s in seqs}
        report = _report(sync, board_fit, body_cad, tracks)
        report["take_clock"] = options.take_clock
        report["take_shift_s"] = shifts
        # Everything is solved: write.
        calib.time_offset, calib.time_drift = sync.time_offset, sync.time_drift
        calib.T_rig_cam, calib.T_body_cad = sync.T_rig_cam, body_cad[0]
        write_calib(dataset / "calib.yaml", calib)
        for s, trk in tracks.items():
            write_poses(dataset / s / "poses.csv", trk.rgb)
            write_poses(dataset / s / "poses_lwir.csv", trk.lwir)
            unc.write_sigma(dataset / s / "poses_sigma.csv", trk.sigma)
            unc.write_sigma(dataset / s / "poses_lwir_sigma.csv", trk.sigma_lwir)
            if options.export_tum:
                write_tum(dataset / s / "poses.tum", trk.rgb)
                write_tum(dataset / s / "poses_lwir.tum", trk.lwir)
        write_json(dataset / "ingest_report.json", report)
        _plots(dataset / "reports" / "ingest", sync, tracks)
        return IngestReport(report, dataset)


def _take_shifts(dataset: Path, takes: dict, take_clock: str) -> dict[str, float]:
    """Per sequence, what to add to its take's times to put them on the calibration take's
    clock: 0 for a shared clock; the take's start minus the calibration take's when each
    take starts at its own 0 (both starts from the same source: Motive's frame counter, or
    else the wall clock)."""
    if take_clock == "shared":
        return dict.fromkeys(takes, 0.0)
    if take_clock != "start":
        raise LabError(f"take clock {take_clock!r}: shared or start")
    calib_csv = dataset / "calib" / "mocap.csv"
    ref_header = read_motive_header(calib_csv)
    ref, how = take_start_s(ref_header, calib_csv)
    out = {}
    for s, take in takes.items():
        start, how_s = take_start_s(take.header, take.path)
        if how_s == how:
            out[s] = float(start - ref)
        else:  # one has the frame counter, the other not: compare the wall clocks
            wall = [take_start_s({**h, "Capture Start Frame": "0"}, where)[0]
                    for h, where in ((take.header, take.path), (ref_header, calib_csv))]
            out[s] = float(wall[0] - wall[1])
    return out


def _solve_calibration_capture(dataset: Path, calib, options: IngestOptions,
                               run: RunOptions) -> tuple[SyncResult, float]:
    """The time offset and T_rig_cam from calib/ (board views against the board's and the
    rig's rigid bodies); returns them and the board's marker fit RMS (m)."""
    from calib.targets import read_board_yaml

    cap = dataset / "calib"
    target, board_markers, board_body = read_board_yaml(cap / "board.yaml")
    if not board_markers:
        raise LabError(f"{cap / 'board.yaml'}: no 'markers' (the board's mocap marker "
                       "positions in the board frame) to tie it to the mocap")
    frames = read_frames(cap / "frames.csv")
    take = read_motive_csv(cap / "mocap.csv")
    rig, board = tracked_body(take, options.rig_body), tracked_body(take, board_body)
    T_bb_board, board_fit = body_to_model(board, np.stack(list(board_markers.values())),
                                          str(cap / "board.yaml"), mocap=cap / "mocap.csv")
    T_M_rig = mc.smooth_poses(take.time, rig.T_world_body, options.smooth_s)
    T_M_bb = mc.smooth_poses(take.time, board.T_world_body, options.smooth_s)
    if options.time_offset is not None:  # a given offset is checked before the board search
        try:
            _mocap_cover(_SyncTracks(frames.t_rgb.to_numpy(), take.time, T_M_rig, T_M_bb,
                                     options.max_gap), options.time_offset, "frames")
        except LabError as e:
            raise LabError(f"{cap / 'mocap.csv'}: {e}") from None
    rows, views, T_cam_board = _board_views(dataset, calib, target, frames, run)
    t_cam = frames.t_rgb.to_numpy()[rows]
    try:
        sync = solve_sync(t_cam, [views[r] for r in rows], T_cam_board, calib.rgb, take.time,
                          T_M_rig, T_M_bb, T_bb_board, options,
                          calib.std_intrinsics.get("rgb"))
    except LabError as e:
        raise LabError(f"{cap / 'mocap.csv'}: {e}") from None
    return sync, board_fit


def _solve_body_cad(dataset: Path, takes: dict, bodies: dict, options: IngestOptions
                    ) -> tuple[np.ndarray, np.ndarray]:
    """T_body_cad (4, 4): the mock-up's markers in the CAD frame (cad/markers.json) fitted
    to its rigid body in every sequence (bodies: sequence -> (rig, mock-up) tracks),
    robustly averaged; and its covariance (6, 6), CAD frame, from the fits' residuals (the
    markers' measurement error shows there)."""
    spec = options.cad.resolve(dataset)
    cad_path = Path(spec.path)
    cad = spec.load() if cad_path.is_file() else None
    if cad is None or len(cad.markers) == 0:
        raise LabError(f"{cad_path.parent}: need {cad_path.name} and markers.json (the "
                       "mock-up's marker positions in the CAD frame) for T_body_cad")
    fits = [body_to_model(bodies[s][1], cad.markers, str(cad_path.parent / "markers.json"),
                          mocap=take.path) for s, take in takes.items()]
    T_body_cad, _ = mc.mean_transform(np.stack([T for T, _ in fits]))
    rms = float(np.median([r for _, r in fits]))
    return T_body_cad, unc.marker_fit_covariance(cad.markers, rms)


@dataclass
class SequenceTracks:
    """One sequence's products: the visible and thermal pose tracks at each camera's
    exposures, and their uncertainty (poses_sigma.csv's and poses_lwir_sigma.csv's
    tables)."""

    rgb: PoseTrack
    lwir: PoseTrack
    sigma: pd.DataFrame
    sigma_lwir: pd.DataFrame


def _sequence_tracks(dataset: Path, s: str, t_m: np.ndarray, rig: RigidBodyTrack,
                     body: RigidBodyTrack, calib, sync: SyncResult,
                     body_cad: tuple[np.ndarray, np.ndarray], options: IngestOptions
                     ) -> SequenceTracks:
    """t_m: the take's times; rig, body: its rigid bodies (:func:`tracked_body`)."""
    fr = read_frames(dataset / s / "frames.csv")
    what = str(dataset / s / "mocap.csv")
    T_body_cad = body_cad[0]
    T_rig = mc.smooth_poses(t_m, rig.T_world_body, options.smooth_s)
    T_body = mc.smooth_poses(t_m, body.T_world_body, options.smooth_s)
    T_rgb, ok_rgb = _camera_track(t_m, T_rig, T_body, fr.t_rgb.to_numpy(), sync, T_body_cad,
                                  options, what, "visible")
    T_lw, ok_lw = _camera_track(t_m, T_rig, T_body, fr.t_lwir.to_numpy(), sync, T_body_cad,
                                options, what, "thermal")
    if not ok_rgb.any():
        raise LabError(f"{what}: no frame of sequence {s} has motion capture of both "
                       f"{options.rig_body} and {options.target_body}")
    noise = (unc.track_noise(t_m, rig.T_world_body, T_rig, options.smooth_s),
             unc.track_noise(t_m, body.T_world_body, T_body, options.smooth_s))
    rgb = PoseTrack(fr.frame.to_numpy(), fr.t_rgb.to_numpy(), T_rgb, ok_rgb)
    # The thermal track is the visible camera's at the thermal exposures, moved by the
    # stereo extrinsics; so are its error sources, and the extrinsics add their own.
    lwir_in_rgb = PoseTrack(fr.frame.to_numpy(), fr.t_lwir.to_numpy(), T_lw, ok_lw)
    L = calib.T_lwir_rgb
    lwir = PoseTrack(lwir_in_rgb.frame, lwir_in_rgb.t,
                     np.where(ok_lw[:, None, None], L @ T_lw, T_lw), ok_lw)
    etas_lwir = {k: covariance.moved(v, L)
                 for k, v in _error_sources(lwir_in_rgb, sync, body_cad, noise).items()}
    if calib.stereo_cov is not None:
        etas_lwir["stereo"] = np.broadcast_to(calib.stereo_cov, (len(fr), 6, 6)).copy()
    # The stereo extrinsics were solved from the visible camera's board poses, so they absorb
    # the turn that its intrinsics give the hand-eye, and the thermal poses lose it again.
    etas_lwir["intrinsics"] = np.zeros((len(fr), 6, 6))
    return SequenceTracks(
        rgb, lwir,
        unc.sigma_table(rgb.frame, rgb.T_ct, rgb.valid,
                        _error_sources(rgb, sync, body_cad, noise)),
        unc.sigma_table(lwir.frame, lwir.T_ct, lwir.valid, etas_lwir))


def _error_sources(track: PoseTrack, sync: SyncResult, body_cad: tuple[np.ndarray, np.ndarray],
                   noise: tuple[np.ndarray, np.ndarray]) -> dict[str, np.ndarray]:
    """Each source's camera-frame twist covariance (N, 6, 6) along a visible-camera track
    (:mod:`labkit.mocap.uncertainty`); noise: the rig's and the body's track noise."""
    T = np.where(track.valid[:, None, None], track.T_ct, np.eye(4))
    offset_std = sync.time_offset_std if np.isfinite(sync.time_offset_std) else 0.0
    T_body_cad, cov_body_cad = body_cad
    intrinsics = np.zeros((6, 6)) if sync.intrinsics_covariance is None else \
        sync.intrinsics_covariance[HAND_EYE, HAND_EYE]
    return {"handeye": unc.handeye_eta(T, covariance.param_to_right_twist(
                sync.T_rig_cam, sync.covariance[HAND_EYE, HAND_EYE])),
            "body_cad": unc.body_cad_eta(T, cov_body_cad),
            "sync": unc.sync_eta(track.t, T, track.valid, offset_std),
            "mocap": unc.mocap_eta(T, sync.T_rig_cam, T_body_cad, *noise),
            "stereo": np.zeros((len(T), 6, 6)),
            "intrinsics": unc.handeye_eta(T, covariance.param_to_right_twist(
                sync.T_rig_cam, intrinsics))}


def _report(sync: SyncResult, board_fit: float, body_cad: tuple, tracks: dict) -> dict:
    T_body_cad = body_cad[0]
    board_mm, board_deg = sync.std_mm_deg(BOARD)
    hand_mm, hand_deg = sync.std_mm_deg(HAND_EYE)
    report = {"time_offset_s": sync.time_offset, "time_offset_std_s": sync.time_offset_std,
              "time_drift_ppm": 1e6 * sync.time_drift,
              "time_drift_std_ppm": 1e6 * sync.time_drift_std,
              "coarse_time_offset_s": sync.coarse_offset, "sync_rms_px": sync.rms_px,
              "sync_views": sync.views, "board_marker_fit_rms_m": board_fit,
              "T_rig_cam": sync.T_rig_cam.tolist(),
              "T_rig_cam_cv2_calibrateRobotWorldHandEye":
                  None if sync.T_rig_cam_cv2 is None else sync.T_rig_cam_cv2.tolist(),
              "T_rig_cam_std_mm_deg": [hand_mm, hand_deg],
              "T_rig_cam_intrinsics_std_mm_deg": None if sync.intrinsics_covariance is None
              else _std_mm_deg(sync.intrinsics_covariance[HAND_EYE, HAND_EYE],
                               sync.T_rig_cam),
              "T_bb_board": sync.T_bb_board.tolist(),
              "T_bb_board_std_mm_deg": [board_mm, board_deg],
              "T_body_cad": T_body_cad.tolist(), "T_body_cad_source": "markers",
              "T_body_cad_covariance": body_cad[1].tolist(),
              "sequences": {}}
    if sync.T_rig_cam_cv2 is not None:
        dt = np.linalg.norm(sync.T_rig_cam_cv2[:3, 3] - sync.T_rig_cam[:3, 3])
        dr = geo.rotation_angle(sync.T_rig_cam_cv2[:3, :3].T @ sync.T_rig_cam[:3, :3])
        report["cv2_hand_eye_difference"] = {"trans_mm": float(1000 * dt),
                                             "rot_deg": float(np.degrees(dr))}
    for s, trk in tracks.items():
        report["sequences"][s] = {"frames": int(len(trk.rgb)),
                                  "invalid_frames": int((~trk.rgb.valid).sum()),
                                  "invalid_frames_lwir": int((~trk.lwir.valid).sum()),
                                  "error_budget": unc.error_budget(trk.sigma, trk.rgb.T_ct,
                                                                   trk.rgb.valid)}
    return report


def _plots(folder: Path, sync: SyncResult, tracks: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig, name):
        with atomic_path(folder / name) as tmp:
            fig.savefig(tmp, dpi=110, bbox_inches="tight")
        plt.close(fig)

    if sync.curve is not None:
        fig, ax = plt.subplots(figsize=(7, 3))
        ax.plot(sync.curve[0] * 1000, sync.curve[1])
        ax.axvline(sync.time_offset * 1000, color="r", ls="--",
                   label=f"fine {1000 * sync.time_offset:.2f} ms")
        ax.set_xlabel("mocap - camera offset (ms)")
        ax.set_ylabel("angular speed correlation")
        ax.legend()
        save(fig, "offset_search.png")
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.bar(range(len(sync.per_view_rms_px)), sync.per_view_rms_px)
    ax.set_xlabel("board view")
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_title("hand-eye + time offset residuals per view")
    save(fig, "handeye_residuals.png")
    for s, trk in ((s, v.rgb) for s, v in tracks.items()):
        fig, axes = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
        t = trk.t - trk.t[0]
        rng = np.linalg.norm(trk.T_ct[:, :3, 3], axis=1)
        ang = np.full(len(trk), np.nan)
        ok = trk.valid
        if ok.any():
            R0 = trk.T_ct[np.flatnonzero(ok)[0], :3, :3]
            ang[ok] = np.degrees(geo.rotation_angle(np.swapaxes(R0, 0, 1) @ trk.T_ct[ok, :3, :3]))
        axes[0].plot(t, rng)
        axes[0].set_ylabel("range (m)")
        axes[0].ticklabel_format(axis="y", useOffset=False)  # the range itself, not +3.816
        axes[1].plot(t, ang)
        axes[1].set_ylabel("rotation from first frame (deg)")
        axes[1].set_xlabel("time (s)")
        for ax in axes:
            bad = ~ok
            edges = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(int), [0]])))
            for a, b in zip(edges[::2], edges[1::2], strict=True):
                ax.axvspan(t[a], t[min(b, len(t) - 1)], color="r", alpha=0.2)
        axes[0].set_title(f"sequence {s}: invalid spans shaded")
        save(fig, f"trajectory_{s}.png")
