"""Calibration math: pure functions on arrays (no file I/O).

Views are keyed by an id (a frame index or a file stem); each view holds (N, 3) float32
target points (board frame) and their (N, 2) float32 pixels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from calib import CalibError
from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.covariance import clustered_covariance, moved, param_to_right_twist

log = logging.getLogger(__name__)

View = tuple[np.ndarray, np.ndarray]  # (object points (N, 3), image points (N, 2))
MIN_VIEWS = 6
MIN_POINTS = 6


@dataclass
class MonoCalibration:
    """One camera.  rms: overall reprojection RMS (px); std: standard deviations of
    (fx, fy, cx, cy, k1, k2, p1, p2, k3[, k4, k5, k6]); per_view_rms: id -> px; poses:
    id -> T_cam_board (4, 4) of the used views; rejected: id -> reason."""

    camera: Camera
    rms: float
    std: np.ndarray
    per_view_rms: dict
    poses: dict
    rejected: dict = field(default_factory=dict)


@dataclass
class StereoCalibration:
    """T_lwir_rgb as R (3, 3), t (3,): p_cam1 = R p_cam0 + t.  rms (px) over both cameras;
    per_view_rms: id -> px; method: how it was solved.  cov: (6, 6) covariance of eta
    with T' = Exp(eta) T (camera 1's frame; rad, m), each view's residuals a correlated
    cluster; None where the solver gives none.  time_offset_s: camera 1's exposure minus
    its time stamp, fitted from a moving board (an uncooled microbolometer's image lags its
    stamp by about its time constant); None where it was not fitted.  rejected: id -> why
    a view was left out."""

    R: np.ndarray
    t: np.ndarray
    rms: float
    per_view_rms: dict
    views: list
    method: str
    cov: np.ndarray | None = None
    time_offset_s: float | None = None
    time_offset_std_s: float | None = None
    rejected: dict = field(default_factory=dict)


def _flags(rational: bool) -> int:
    return cv2.CALIB_RATIONAL_MODEL if rational else 0


def _views_over_limit(per_view: dict, reject_factor: float, reject_floor_px: float,
                     where: str = "") -> dict:
    """{id: reason} of the views whose RMS (``per_view``: id -> px) exceeds
    max(reject_factor x median, reject_floor_px), the outlier rule of every solve here;
    ``where`` names the solve in the reason."""
    med = float(np.median(list(per_view.values())))
    limit = max(reject_factor * med, reject_floor_px)
    return {k: f"view RMS {r:.3f} px{where} > {limit:.3f} px ({reject_factor:g} x median "
               f"{med:.3f} px)" for k, r in per_view.items() if r > limit}


def calibrate_mono(views: dict, size: tuple[int, int], rational: bool = False,
                   reject_factor: float = 3.0, reject_floor_px: float = 0.5,
                   min_views: int = MIN_VIEWS) -> MonoCalibration:
    """Intrinsics by ``cv2.calibrateCameraExtended`` with iterative outlier rejection: while
    the worst view's RMS exceeds max(reject_factor x median, reject_floor_px), drop it and
    recalibrate.  size: (width, height).  Raises CalibError below ``min_views`` views."""
    views = {k: v for k, v in views.items() if len(v[0]) >= MIN_POINTS}
    rejected: dict = {}
    while True:
        if len(views) < min_views:
            raise CalibError(f"only {len(views)} usable views (at least {min_views} needed): "
                             "capture more views of the whole target")
        keys = list(views)
        obj = [views[k][0].astype(np.float32) for k in keys]
        img = [views[k][1].astype(np.float32).reshape(-1, 1, 2) for k in keys]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
            obj, img, size, None, None, flags=_flags(rational), criteria=crit)
        per_view = per_view.ravel()
        over = _views_over_limit(dict(enumerate(per_view)), reject_factor, reject_floor_px)
        if not over:
            break
        worst = max(over, key=lambda i: per_view[i])
        log.info("rejected view %s: %s", keys[worst], over[worst])
        rejected[keys[worst]] = over[worst]
        del views[keys[worst]]
    n_dist = 8 if rational else 5
    cam = Camera(size[0], size[1], K, dist.ravel()[:n_dist])
    poses = {k: geo.make_transform(cv2.Rodrigues(r)[0], t.ravel())
             for k, r, t in zip(keys, rvecs, tvecs, strict=True)}
    std = std_in.ravel()[: 4 + n_dist]
    return MonoCalibration(cam, float(rms), std, dict(zip(keys, per_view.tolist(), strict=True)),
                           poses, rejected)


def _project_with_jacobian(obj, rvec, tvec, K, dist):
    uv, J = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return uv.reshape(-1, 2), J


def refine_intrinsics(camera: Camera, views: dict, poses: dict, max_iterations: int = 50
                      ) -> MonoCalibration:
    """Bundle adjustment of one camera's intrinsics and every view's board pose, at a cost
    linear in the view count.

    The same model and reprojection error as ``cv2.calibrateCamera`` (fx, fy, cx, cy and the
    camera's 5 or 8 distortion coefficients; a 6-DoF pose per view), solved by
    Levenberg-Marquardt on the Schur complement: each view's pose block is eliminated, so
    each step solves one small intrinsics system instead of OpenCV's dense one over every
    pose (cubic in the view count).  Jacobians from
    ``cv2.projectPoints``.  camera: the starting intrinsics; views: id -> (obj (N, 3), img
    (N, 2)); poses: id -> starting T_cam_board (4, 4).  std: the intrinsics' standard
    deviations (reprojection variance times the inverse of the Schur complement, OpenCV's
    definition), in the order of ``MonoCalibration.std``.
    """
    keys = list(views)
    obj = [np.ascontiguousarray(views[k][0], np.float64).reshape(-1, 1, 3) for k in keys]
    img = [np.asarray(views[k][1], np.float64).reshape(-1, 2) for k in keys]
    rvec = np.array([cv2.Rodrigues(poses[k][:3, :3])[0].ravel() for k in keys])
    tvec = np.array([poses[k][:3, 3] for k in keys])
    K, dist = camera.K.copy(), camera.dist.copy()
    n_c = 4 + len(dist)

    def unpack(c):
        return np.array([[c[0], 0, c[2]], [0, c[1], c[3]], [0, 0, 1.0]]), c[4:]

    def residuals(K, dist, rvec, tvec):
        return [img[i] - _project_with_jacobian(obj[i], rvec[i], tvec[i], K, dist)[0]
                for i in range(len(keys))]

    def cost(res):
        return sum(float((r ** 2).sum()) for r in res)

    c = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dist])
    lam = 1e-3
    res = residuals(K, dist, rvec, tvec)
    err = cost(res)
    for _ in range(max_iterations):
        U = np.zeros((n_c, n_c))
        g_c = np.zeros(n_c)
        V, W, g_p = [], [], []
        for i in range(len(keys)):
            _, J = _project_with_jacobian(obj[i], rvec[i], tvec[i], K, dist)
            e = res[i].ravel()
            Jp, Jc = J[:, :6], J[:, 6:6 + n_c]
            U += Jc.T @ Jc
            g_c += Jc.T @ e
            V.append(Jp.T @ Jp)
            W.append(Jc.T @ Jp)
            g_p.append(Jp.T @ e)
        V, W, g_p = np.array(V), np.array(W), np.array(g_p)
        while True:
            Vd = V + lam * np.einsum("nii->ni", V)[:, :, None] * np.eye(6)
            Vinv = np.linalg.inv(Vd)
            WV = W @ Vinv
            S = U + lam * np.diag(np.diag(U)) - np.einsum("nij,nkj->ik", WV, W)
            rhs = g_c - np.einsum("nij,nj->i", WV, g_p)
            dc = np.linalg.solve(S, rhs)
            dp = np.einsum("nij,nj->ni", Vinv, g_p - np.einsum("nji,j->ni", W, dc))
            c_new = c + dc
            K_new, dist_new = unpack(c_new)
            r_new, t_new = rvec + dp[:, :3], tvec + dp[:, 3:]
            res_new = residuals(K_new, dist_new, r_new, t_new)
            err_new = cost(res_new)
            if err_new < err:
                break
            lam *= 10
            if lam > 1e8:
                break
        if err_new >= err:
            break
        converged = (err - err_new) < 1e-12 * err
        c, K, dist, rvec, tvec, res, err = c_new, K_new, dist_new, r_new, t_new, res_new, err_new
        lam = max(lam / 10, 1e-9)
        if converged:
            break
    n_pts = sum(len(r) for r in res)
    # Covariance of the intrinsics at the solution: the undamped Schur complement.
    U = np.zeros((n_c, n_c))
    for i in range(len(keys)):
        _, J = _project_with_jacobian(obj[i], rvec[i], tvec[i], K, dist)
        Jp, Jc = J[:, :6], J[:, 6:6 + n_c]
        U += Jc.T @ Jc - (Jc.T @ Jp) @ np.linalg.solve(Jp.T @ Jp, Jp.T @ Jc)
    sigma2 = err / max(2 * n_pts - n_c - 6 * len(keys), 1)
    std = np.sqrt(np.diag(np.linalg.inv(U)) * sigma2)
    per_view = {k: float(np.sqrt((r ** 2).sum(1).mean())) for k, r in zip(keys, res,
                                                                             strict=True)}
    out_poses = {k: geo.make_transform(cv2.Rodrigues(rvec[i])[0], tvec[i])
                 for i, k in enumerate(keys)}
    return MonoCalibration(Camera(camera.width, camera.height, K, dist),
                           float(np.sqrt(err / n_pts)), std, per_view, out_poses)


def evenly_spaced(keys: list, count: int) -> list:
    """At most ``count`` of ``keys``, evenly spaced, first one included."""
    return keys[::-(-len(keys) // count)] if keys else keys


def calibrate_mono_selected(views: dict, size: tuple[int, int], rational: bool = False,
                            max_views: int = 2000, seed_views: int = 60,
                            reject_factor: float = 3.0, reject_floor_px: float = 0.5
                            ) -> tuple[MonoCalibration, list]:
    """Intrinsics from every good view of a large capture, at a cost linear in the views.

    cv2's calibration solves one dense system over every view's pose, so its cost grows
    with the cube of the view count.  So: a seed
    calibration (``calibrate_mono``) on at most ``seed_views`` evenly spaced views; every
    view's pose and RMS under the seed camera (``board_pose``); views above
    max(reject_factor x median, reject_floor_px) rejected; at most ``max_views``
    (``select_diverse_views``) refined together by ``refine_intrinsics``, which rejects the
    worst view and refines again while it exceeds the same limit.  Each view's corner noise
    is independent, so every view narrows the principal point, which the pose error at
    range follows (``lateral_std_per_metre``).  Returns the calibration and the ids used.
    """
    keys = [k for k, v in views.items() if len(v[0]) >= MIN_POINTS]
    if len(keys) <= seed_views:
        mono = calibrate_mono({k: views[k] for k in keys}, size, rational, reject_factor,
                              reject_floor_px)
        return mono, list(mono.per_view_rms)
    seed = calibrate_mono({k: views[k] for k in evenly_spaced(keys, seed_views)}, size,
                          rational, reject_factor, reject_floor_px)
    poses, rms = {}, {}
    for k in keys:
        try:
            poses[k], rms[k] = board_pose(seed.camera, views[k])
        except CalibError:
            rms[k] = np.inf
    rejected = _views_over_limit(rms, reject_factor, reject_floor_px,
                                " under the seed calibration")
    kept = [k for k in poses if k not in rejected]
    chosen = select_diverse_views({k: poses[k] for k in kept},
                                  {k: views[k][1] for k in kept}, size, max_views)
    camera = seed.camera
    while True:
        if len(chosen) < MIN_VIEWS:
            raise CalibError(f"only {len(chosen)} usable views (at least {MIN_VIEWS} needed): "
                             "capture more views of the whole target")
        mono = refine_intrinsics(camera, {k: views[k] for k in chosen},
                                 {k: poses[k] for k in chosen})
        per_view = mono.per_view_rms
        over = _views_over_limit(per_view, reject_factor, reject_floor_px)
        if not over:
            break
        worst = max(over, key=per_view.get)
        rejected[worst] = over[worst]
        log.info("rejected view %s: %s", worst, rejected[worst])
        chosen.remove(worst)
        camera, poses = mono.camera, {**poses, **mono.poses}
    mono.rejected = rejected
    return mono, chosen


def lateral_std_per_metre(mono: MonoCalibration) -> np.ndarray:
    """(2,) float64, metres sideways (x, y) per metre of range: the pose error that the
    principal point's standard deviation implies.  To first order, a principal point off by
    d px is the camera turned by d / f rad (only perspective tells the two apart), and the
    hand-eye solve absorbs that turn, so a target r metres away inherits r d / f sideways."""
    K = mono.camera.K
    return np.array([mono.std[2] / K[0, 0], mono.std[3] / K[1, 1]])


def board_pose(camera: Camera, view: View) -> tuple[np.ndarray, float]:
    """(T_cam_board (4, 4), reprojection RMS px) of one planar view: IPPE (both solutions
    of the planar ambiguity, the better kept), refined by Levenberg-Marquardt."""
    obj, img = view
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, camera.K, camera.dist,
                                                flags=cv2.SOLVEPNP_IPPE)
    if not n:
        raise CalibError("PnP failed on a view")
    best = int(np.argmin(np.asarray(errs).ravel()))
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvecs[best].copy(),
                                      tvecs[best].copy())
    T = geo.make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    uv = camera.project(geo.transform_points(T, obj.astype(np.float64)))
    return T, float(np.sqrt(((uv - img) ** 2).sum(1).mean()))


def predict_in_other_camera(cam0: Camera, cam1: Camera, T_1_0: np.ndarray, view: View
                            ) -> np.ndarray:
    """(N, 2) pixels in camera 1 of a camera-0 view's target points, through the target
    pose from camera 0 (:func:`board_pose`) and T_1_0 (4, 4), camera-1-from-camera-0 (m);
    NaN for points behind camera 1."""
    T_0_target, _ = board_pose(cam0, view)
    p1 = geo.transform_points(T_1_0 @ T_0_target, view[0].astype(np.float64))
    uv = cam1.project(p1)
    uv[p1[:, 2] <= 0] = np.nan
    return uv


def image_margin(uv: np.ndarray, camera: Camera) -> float:
    """Smallest distance (px) of points (N, 2) from the image border, negative when some
    fall outside it (-inf if any is NaN)."""
    if np.isnan(uv).any():
        return -np.inf
    return float(min(uv.min(), camera.width - 1 - uv[:, 0].max(),
                     camera.height - 1 - uv[:, 1].max()))


def interpolate_pose(times: np.ndarray, poses: np.ndarray, t: float) -> np.ndarray:
    """Pose at time t from 2 or 3 samples (k, 4, 4) at ``times``: linear/SLERP for 2,
    quadratic (Lagrange, rotation in rotation-vector space about the middle sample) for 3."""
    times = np.asarray(times, np.float64)
    if len(times) == 2:
        u = (t - times[0]) / (times[1] - times[0])
        p0, q0 = geo.transform_to_pose(poses[0])
        p1, q1 = geo.transform_to_pose(poses[1])
        return geo.pose_to_transform(p0 + u * (p1 - p0), geo.slerp(q0, q1, u))
    ref = poses[len(poses) // 2, :3, :3]
    rv = geo.matrix_to_axis_angle(ref.T @ poses[:, :3, :3])
    w = np.array([np.prod([(t - times[j]) / (times[i] - times[j])
                           for j in range(len(times)) if j != i]) for i in range(len(times))])
    R = ref @ geo.axis_angle_to_matrix(w @ rv)
    return geo.make_transform(R, w @ poses[:, :3, 3])


def stereo_fixed_intrinsics(cam0: Camera, cam1: Camera, views0: dict, views1: dict
                            ) -> StereoCalibration:
    """Extrinsics with both intrinsics fixed (``cv2.stereoCalibrateExtended``) over the
    views both cameras saw (common point ids).  Cameras may differ in resolution."""
    keys = [k for k in views0 if k in views1]
    obj, img0, img1, used = [], [], [], []
    for k in keys:
        (o0, i0), (o1, i1) = views0[k], views1[k]
        common, a, b = np.intersect1d(_ids(o0), _ids(o1), return_indices=True)
        if len(common) < MIN_POINTS:
            continue
        obj.append(o0[a].astype(np.float32))
        img0.append(i0[a].astype(np.float32).reshape(-1, 1, 2))
        img1.append(i1[b].astype(np.float32).reshape(-1, 1, 2))
        used.append(k)
    if len(used) < 3:
        raise CalibError(f"only {len(used)} views seen by both cameras at once (3 needed)")
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    res = cv2.stereoCalibrateExtended(obj, img0, img1, cam0.K, cam0.dist, cam1.K, cam1.dist,
                                      cam0.size, np.eye(3), np.zeros((3, 1)),
                                      flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit)
    rms, R, T, per_view = res[0], res[5], res[6], res[11]
    per_view = np.sqrt((np.asarray(per_view) ** 2).mean(1))
    return StereoCalibration(R, T.ravel(), float(rms), dict(zip(used, per_view.tolist(),
                                                                strict=True)),
                             used, "cv2.stereoCalibrate (intrinsics fixed)")


def _ids(obj: np.ndarray) -> np.ndarray:
    """Stable ids of object points (their rounded coordinates), to match partial views."""
    return np.round(obj[:, 0] * 1e5).astype(np.int64) * 1_000_003 + \
        np.round(obj[:, 1] * 1e5).astype(np.int64)


# Half-spacing (s) of the board poses about camera 1's stamp from which the motion-compensated
# stereo solve takes the board's velocity and acceleration.
LAG_STEP_S = 0.005
# 1-sigma (s) of the prior that keeps camera 1's time offset defined when the board is still.
LAG_PRIOR_S = 0.1


def stereo_motion_compensated(cam1: Camera, board_in_cam0: dict, views1: dict,
                              init: StereoCalibration, refine_intrinsics: bool = True,
                              reject_factor: float = 3.0, reject_floor_px: float = 2.0
                              ) -> tuple[StereoCalibration, Camera]:
    """Refine T_cam1_cam0 when the two cameras exposed at different times.

    board_in_cam0: id -> (3, 4, 4) T_cam0_board at camera 1's time stamp - LAG_STEP_S, at the
    stamp and at + LAG_STEP_S (interpolated from neighbouring camera-0 frames by the
    caller); views1: id -> camera-1 view.  Minimises the camera-1 reprojection error (robust
    soft-L1 loss) from ``init``, with camera 1's exposure time offset from its stamp as an
    unknown: a thermal camera's image is the bolometer's recent past, and a moving board
    tells that lag apart from the extrinsics (as Kalibr's camera-IMU time shift).  With
    ``refine_intrinsics`` camera 1's intrinsics are refined jointly: the board poses from
    camera 0 then fix camera 1's scale, which its own views determine less well (a 1 % focal
    error is 1 % of the board distance in depth).  Views whose camera-1 RMS exceeds
    max(reject_factor x median, reject_floor_px) are dropped and the rest solved again (the
    solution's ``rejected``): one camera's view can be consistent on its own and not with
    the other camera's (a board numbered from its other end in one of them, or found a row
    or two off).  The floor is higher than :func:`calibrate_mono`'s: a fast-moving board's
    residuals here also carry the error of its interpolated pose, and those views are the
    ones that tell the thermal lag apart.  Returns the solution and camera 1.
    """
    keys = [k for k in views1 if k in board_in_cam0]
    rejected: dict = {}
    while True:
        if len(keys) < 3:
            raise CalibError(f"only {len(keys)} views for the motion-compensated stereo solve")
        stereo, cam = _stereo_motion_compensated_once(cam1, board_in_cam0, views1, keys,
                                                      init, refine_intrinsics)
        over = _views_over_limit(stereo.per_view_rms, reject_factor, reject_floor_px,
                                " in the stereo solve")
        if not over:
            stereo.rejected = rejected
            return stereo, cam
        for k, reason in over.items():
            log.info("rejected stereo view %s: %s", k, reason)
        rejected.update(over)
        keys = [k for k in keys if k not in rejected]


def _stereo_motion_compensated_once(cam1: Camera, board_in_cam0: dict, views1: dict,
                                    keys: list, init: StereoCalibration,
                                    refine_intrinsics: bool
                                    ) -> tuple[StereoCalibration, Camera]:
    """One solve of :func:`stereo_motion_compensated` over the views ``keys``."""
    # Board points in camera 0 about the stamp: p(dt) = p0 + dt v + dt^2 a / 2.
    P3 = np.stack([np.concatenate([geo.transform_points(board_in_cam0[k][i],
                                                        views1[k][0].astype(np.float64))
                                   for k in keys]) for i in range(3)])
    h = LAG_STEP_S
    P0, V, A = P3[1], (P3[2] - P3[0]) / (2 * h), (P3[2] - 2 * P3[1] + P3[0]) / h ** 2
    uv = np.concatenate([views1[k][1].astype(np.float64) for k in keys])
    n_dist = cam1.dist.size

    def unpack(x):
        T = geo.make_transform(geo.axis_angle_to_matrix(x[:3]), x[3:6])
        if not refine_intrinsics:
            return T, x[6], cam1.K, cam1.dist
        K = np.array([[x[7], 0, x[9]], [0, x[8], x[10]], [0, 0, 1.0]])
        return T, x[6], K, x[11:11 + n_dist]

    def residual(x):
        T, dt, K, dist = unpack(x)
        P = P0 + dt * V + 0.5 * dt * dt * A
        reproj = (geo.project_points(geo.transform_points(T, P), K, dist) - uv).ravel()
        return np.r_[reproj, dt / LAG_PRIOR_S]

    x0 = np.concatenate([geo.matrix_to_axis_angle(init.R), init.t, [0.0]])
    if refine_intrinsics:
        x0 = np.concatenate([x0, cam1.K[[0, 1, 0, 1], [0, 1, 2, 2]], cam1.dist])
    # scipy's robust loss applies to the prior's residual too; it stays in the loss's
    # quadratic part for any lag under about LAG_PRIOR_S.
    sol = least_squares(residual, x0, loss="soft_l1", f_scale=1.0, x_scale="jac")
    T, dt, K, dist = unpack(sol.x)
    r = sol.fun[:-1].reshape(-1, 2)
    sizes = np.cumsum([0] + [len(views1[k][0]) for k in keys])
    # A view's corners share camera 0's error of its board pose: one cluster per view.
    cov_all = clustered_covariance(sol.jac, sol.fun, 2 * sizes, prior_rows=1)
    cov = moved(param_to_right_twist(T, cov_all[:6, :6]), T)
    cov = cov if np.isfinite(cov).all() else None  # the views do not determine it
    dt_std = float(np.sqrt(cov_all[6, 6])) if np.isfinite(cov_all[6, 6]) else None
    per_view = {k: float(np.sqrt((r[sizes[i]:sizes[i + 1]] ** 2).sum(1).mean()))
                for i, k in enumerate(keys)}
    method = ("motion-compensated least squares (camera-0 board poses interpolated to "
              "camera-1 exposure times, camera-1 time offset fitted" +
              (", camera-1 intrinsics refined)" if refine_intrinsics else ")"))
    return (StereoCalibration(T[:3, :3], T[:3, 3], float(np.sqrt((r**2).sum(1).mean())),
                              per_view, keys, method, cov, float(dt), dt_std),
            Camera(cam1.width, cam1.height, K, dist))


def select_diverse_views(poses: dict, corners: dict, size: tuple[int, int], count: int
                         ) -> list:
    """Greedy farthest-point selection of ``count`` views, balancing pose diversity (board
    normal direction and distance) and image coverage (new 8x6 grid cells reached).

    poses: id -> T_cam_board; corners: id -> (N, 2) pixels.  Returns the chosen ids.
    """
    keys = list(poses)
    if len(keys) <= count:
        return keys
    feats = np.array([np.concatenate([poses[k][:3, 2], [np.log(poses[k][2, 3])]])
                      for k in keys])
    cells = []
    for k in keys:
        c = corners[k]
        gx = np.clip((c[:, 0] / size[0] * 8).astype(int), 0, 7)
        gy = np.clip((c[:, 1] / size[1] * 6).astype(int), 0, 5)
        cells.append(set((gy * 8 + gx).tolist()))
    chosen = [int(np.argmax([len(c) for c in cells]))]
    covered = set(cells[chosen[0]])
    dmin = np.linalg.norm(feats - feats[chosen[0]], axis=1)
    while len(chosen) < count:
        gain = np.array([len(c - covered) for c in cells], np.float64)
        score = dmin / (dmin.max() + 1e-12) + 0.5 * gain / max(gain.max(), 1.0)
        score[chosen] = -1
        i = int(np.argmax(score))
        chosen.append(i)
        covered |= cells[i]
        dmin = np.minimum(dmin, np.linalg.norm(feats - feats[i], axis=1))
    return [keys[i] for i in chosen]


def coverage(corners: list[np.ndarray], size: tuple[int, int], grid=(8, 6)) -> dict:
    """Fraction of a grid over the image that corners reached, and how close they came to
    each border (px)."""
    pts = np.concatenate(corners) if corners else np.zeros((0, 2))
    gx = np.clip((pts[:, 0] / size[0] * grid[0]).astype(int), 0, grid[0] - 1)
    gy = np.clip((pts[:, 1] / size[1] * grid[1]).astype(int), 0, grid[1] - 1)
    hits = np.zeros(grid[::-1], int)
    np.add.at(hits, (gy, gx), 1)
    margin = {"left": float(pts[:, 0].min()) if len(pts) else float("nan"),
              "right": float(size[0] - 1 - pts[:, 0].max()) if len(pts) else float("nan"),
              "top": float(pts[:, 1].min()) if len(pts) else float("nan"),
              "bottom": float(size[1] - 1 - pts[:, 1].max()) if len(pts) else float("nan")}
    return {"cells_fraction": float((hits > 0).mean()), "border_margin_px": margin,
            "heatmap": hits.tolist()}
