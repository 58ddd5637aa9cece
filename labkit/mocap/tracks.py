"""Motion-capture math: interpolation across gaps, smoothing, time offset, robust averaging.

Pure functions on arrays.  Pose tracks are (N, 4, 4) float64 transforms with NaN rows where
the motion-capture system lost the body; times are seconds on the track's own clock.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.signal import savgol_filter

from labkit.core import geometry as geo
from labkit.core.errors import LabError


def valid_rows(T: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of an (N, 4, 4) track that are finite."""
    return np.isfinite(T).all(axis=(1, 2))


def interpolate_poses(t_src: np.ndarray, T_src: np.ndarray, t_query: np.ndarray,
                      max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``t_query`` (M,) from a track (N,) / (N, 4, 4): SLERP for rotation, linear
    for position, between the nearest valid samples before and after each query.

    A query is invalid (NaN pose, False) when either neighbour is missing or the two are
    more than ``max_gap`` s apart: an occlusion gap is never interpolated across.
    """
    ok = valid_rows(T_src)
    t_ok, T_ok = np.asarray(t_src, np.float64)[ok], T_src[ok]
    t_query = np.asarray(t_query, np.float64)
    out = np.full((len(t_query), 4, 4), np.nan)
    if len(t_ok) < 2:
        return out, np.zeros(len(t_query), bool)
    i1 = np.searchsorted(t_ok, t_query, side="left")
    i1 = np.clip(i1, 1, len(t_ok) - 1)
    i0 = i1 - 1
    exact = t_ok[np.minimum(i1, len(t_ok) - 1)] == t_query
    i0 = np.where(exact, i1, i0)
    t0, t1 = t_ok[i0], t_ok[i1]
    inside = (t_query >= t0) & (t_query <= t1)
    good = inside & ((t1 - t0) <= max_gap)
    span = np.where(t1 > t0, t1 - t0, 1.0)
    u = np.clip((t_query - t0) / span, 0.0, 1.0)
    p0, q0 = geo.transform_to_pose(T_ok[i0])
    p1, q1 = geo.transform_to_pose(T_ok[i1])
    T = geo.pose_to_transform(p0 + u[:, None] * (p1 - p0), geo.slerp(q0, q1, u))
    out[good] = T[good]
    return out, good


def smooth_poses(t: np.ndarray, T: np.ndarray, window_s: float, order: int = 2) -> np.ndarray:
    """Savitzky-Golay smoothing of a uniformly sampled track, segment by segment (gaps stay
    gaps).  Rotation is smoothed as sign-continuous quaternions, then renormalised; a local
    polynomial of ``order`` keeps steady rotation and translation unbiased."""
    t = np.asarray(t, np.float64)
    out = T.copy()
    if len(t) < 3 or window_s <= 0:
        return out
    dt = np.median(np.diff(t))
    win = int(round(window_s / dt)) | 1
    ok = valid_rows(T)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    for s, e in zip(edges[::2], edges[1::2], strict=True):
        n = e - s
        w = min(win, n if n % 2 else n - 1)
        if w <= order:
            continue
        p, q = geo.transform_to_pose(T[s:e])
        flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))
        q[1:] *= flip[:, None]
        p = savgol_filter(p, w, order, axis=0)
        q = geo.quat_normalize(savgol_filter(q, w, order, axis=0))
        out[s:e] = geo.pose_to_transform(p, q)
    return out


def angular_speed(t: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(times (K,), angular speed (K,) rad/s) between consecutive valid samples, at their
    midpoints."""
    ok = valid_rows(T)
    t, R = np.asarray(t, np.float64)[ok], T[ok, :3, :3]
    dR = np.swapaxes(R[:-1], 1, 2) @ R[1:]
    dt = np.diff(t)
    return (t[:-1] + t[1:]) / 2, geo.rotation_angle(dR) / np.where(dt > 0, dt, np.inf)


def coarse_time_offset(t_a: np.ndarray, signal_a: np.ndarray, t_b: np.ndarray,
                       signal_b: np.ndarray, max_offset: float = 1.0, step: float = 0.005
                       ) -> tuple[float, np.ndarray, np.ndarray]:
    """Offset d maximising the normalised correlation of signal_a(t) with signal_b(t + d).

    Both signals (e.g. angular speed of the same body seen by the camera and by the mocap)
    are resampled onto a common grid.  Returns (d, candidate offsets, correlation curve).
    """
    lo = max(t_a.min(), t_b.min() + max_offset)
    hi = min(t_a.max(), t_b.max() - max_offset)
    if hi - lo < 4 * max_offset:
        raise LabError("the camera and mocap recordings overlap too little to estimate the "
                          "time offset (need several seconds of common motion)")
    grid = np.arange(lo, hi, step)
    a = np.interp(grid, t_a, signal_a)
    a = (a - a.mean()) / (a.std() + 1e-12)
    offsets = np.arange(-max_offset, max_offset + step / 2, step)
    corr = np.empty(len(offsets))
    for i, d in enumerate(offsets):
        b = np.interp(grid + d, t_b, signal_b)
        corr[i] = np.mean(a * (b - b.mean()) / (b.std() + 1e-12))
    return float(offsets[np.argmax(corr)]), offsets, corr


def global_time_offset(t_a: np.ndarray, signal_a: np.ndarray, t_b: np.ndarray,
                       signal_b: np.ndarray, step: float = 0.01, min_overlap: float = 0.5
                       ) -> float:
    """Offset d (signal_a(t) ~ signal_b(t + d)) over every lag at which the two recordings
    overlap by at least ``min_overlap`` of the shorter one: FFT cross-correlation
    (``scipy.signal.correlate``) of the standardised signals on uniform grids, normalised by
    the number of overlapping samples.  For clocks with different origins (a camera's epoch
    seconds, a take that starts at 0), where a search of a second around zero cannot
    reach; :func:`coarse_time_offset` refines it."""
    from scipy import signal

    def grid(t, s):
        g = np.arange(t.min(), t.max(), step)
        v = np.interp(g, t, s)
        return g, (v - v.mean()) / (v.std() + 1e-12)

    ga, a = grid(t_a, signal_a)
    gb, b = grid(t_b, signal_b)
    if min(len(a), len(b)) < 10:
        raise LabError("the camera and mocap recordings are too short to estimate the time "
                       "offset (need several seconds of common motion)")
    corr = signal.correlate(b, a, mode="full", method="fft")
    count = signal.correlate(np.ones(len(b)), np.ones(len(a)), mode="full", method="fft")
    lags = signal.correlation_lags(len(b), len(a), mode="full")
    ok = count >= min_overlap * min(len(a), len(b))
    score = np.where(ok, corr / np.maximum(count, 1), -np.inf)
    return float(gb[0] - ga[0] + lags[int(np.argmax(score))] * step)


def mean_transform(Ts: np.ndarray, reject_sigmas: float = 3.0, iterations: int = 3
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Robust average of (N, 4, 4) estimates of one transform: chordal mean rotation
    (eigenvector of summed quaternion outer products) and mean translation, dropping
    estimates more than ``reject_sigmas`` robust deviations away, repeatedly.  Returns
    (T (4, 4), inlier mask (N,))."""
    Ts = Ts[valid_rows(Ts)]
    if len(Ts) == 0:
        raise LabError("no estimates to average")
    keep = np.ones(len(Ts), bool)
    for _ in range(iterations):
        _, q = geo.transform_to_pose(Ts[keep])
        w, v = np.linalg.eigh(q.T @ q)
        q_mean = v[:, -1]
        t_mean = np.median(Ts[keep, :3, 3], axis=0)
        T = geo.pose_to_transform(t_mean, q_mean)
        dt = np.linalg.norm(Ts[:, :3, 3] - t_mean, axis=1)
        dr = geo.rotation_angle(np.swapaxes(Ts[:, :3, :3], 1, 2) @ T[:3, :3])
        new = np.ones(len(Ts), bool)
        for d in (dt, dr):
            mad = 1.4826 * np.median(np.abs(d[keep] - np.median(d[keep]))) + 1e-12
            new &= d <= np.median(d[keep]) + reject_sigmas * max(mad, 1e-9)
        if new.sum() < 1 or (new == keep).all():
            keep = new if new.any() else keep
            break
        keep = new
    _, q = geo.transform_to_pose(Ts[keep])
    q_mean = np.linalg.eigh(q.T @ q)[1][:, -1]
    return geo.pose_to_transform(Ts[keep, :3, 3].mean(0), q_mean), keep


def match_markers(model: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Index permutation p such that measured[p[i]] is model marker i, found by comparing
    all pairwise distances (markers are placed asymmetrically).  model, measured: (K, 3),
    K <= 8; NaN rows in ``measured`` are ignored."""
    K = len(model)
    if K > 8:
        raise LabError("marker matching by distances supports up to 8 markers")
    dm = np.linalg.norm(model[:, None] - model[None], axis=-1)
    dx = np.linalg.norm(measured[:, None] - measured[None], axis=-1)
    best, best_cost = None, np.inf
    for perm in itertools.permutations(range(len(measured)), K):
        cost = np.nansum(np.abs(dx[np.ix_(perm, perm)] - dm))
        if cost < best_cost:
            best, best_cost = np.array(perm), cost
    return best


def solver_glitches(expected: np.ndarray, measured: np.ndarray, floor_m: float = 0.002,
                    sigmas: float = 8.0) -> np.ndarray:
    """(N,) bool: samples where a rigid body's solve does not fit its own labelled markers.

    expected: (N, K, 3) m, the solved marker positions (Motive's "Rigid Body Marker"
    columns); measured: (N, K, 3) m, the labelled markers (NaN where unseen).  When the
    solver takes a ghost reflection or a swapped label for a marker the pose jumps by
    millimetres and that marker sits far from where the pose puts it.  A sample is a glitch
    when its worst marker is off by more than ``sigmas`` robust deviations above the
    median, and by more than ``floor_m`` (the jitter itself is a few tenths of a mm)."""
    err = np.linalg.norm(expected - measured, axis=-1)
    worst = np.where(np.isfinite(err).any(1), np.nanmax(np.where(np.isfinite(err), err, -1.0),
                                                        axis=1), np.nan)
    seen = np.isfinite(worst)
    if not seen.any():
        return np.zeros(len(err), bool)
    med = np.median(worst[seen])
    mad = 1.4826 * np.median(np.abs(worst[seen] - med))
    return seen & (worst > max(med + sigmas * mad, floor_m))
