"""The paper's pose error metrics and summary statistics (pure functions on arrays)."""

from __future__ import annotations

import numpy as np

from eval import EvalError
from labkit.core import geometry as geo

SUMMARY_KEYS = ("dt_mean_m", "dt_median_m", "dtr_mean", "dtr_median", "range_bias",
                "dq_mean_deg", "dq_median_deg", "esa_mean", "frames", "excluded_frames")


def frame_errors(T_est: np.ndarray, T_gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame errors of (N, 4, 4) estimated vs ground-truth T_ct.

    dt = ||t_hat - t|| (m); dtr = dt / ||t|| (-); dq = 2 arccos |(q_hat^-1 (x) q)_w| (deg);
    esa = dtr + dq in radians (the ESA pose score of SPEED/SPEED+); dr = (||t_hat|| - ||t||)
    / ||t|| (-), signed: the part of dtr along the line of sight (range), which a network
    that misjudges the target's apparent size gets wrong while its bearing is right.
    """
    dt = np.linalg.norm(T_est[:, :3, 3] - T_gt[:, :3, 3], axis=1)
    rng = np.linalg.norm(T_gt[:, :3, 3], axis=1)
    dtr = dt / rng
    dr = np.linalg.norm(T_est[:, :3, 3], axis=1) / rng - 1.0
    _, q_est = geo.transform_to_pose(T_est)
    _, q_gt = geo.transform_to_pose(T_gt)
    dq = geo.quat_angle(q_est, q_gt)
    return {"dt": dt, "dtr": dtr, "dr": dr, "dq": np.degrees(dq), "esa": dtr + dq}


def summarize(errors: dict[str, np.ndarray], excluded: int) -> dict[str, float]:
    """The summary row of the paper's table (means and medians), the ESA score and the range
    bias (mean signed dr: above 0 the estimates are too far)."""
    if len(errors["dt"]) == 0:
        raise EvalError("no frame with valid ground truth to evaluate")
    return {"dt_mean_m": float(np.mean(errors["dt"])),
            "dt_median_m": float(np.median(errors["dt"])),
            "dtr_mean": float(np.mean(errors["dtr"])),
            "dtr_median": float(np.median(errors["dtr"])),
            "range_bias": float(np.mean(errors["dr"])),
            "dq_mean_deg": float(np.mean(errors["dq"])),
            "dq_median_deg": float(np.median(errors["dq"])),
            "esa_mean": float(np.mean(errors["esa"])),
            "frames": int(len(errors["dt"])), "excluded_frames": int(excluded)}


def associate(t_gt: np.ndarray, t_est: np.ndarray, max_diff: float) -> tuple[np.ndarray,
                                                                          np.ndarray]:
    """Match each ground-truth time to the nearest estimate within ``max_diff`` s (as evo
    associates trajectories).  Returns (gt indices, estimate indices)."""
    if len(t_est) == 0:
        raise EvalError("the predictions are empty")
    order = np.argsort(t_est)
    ts = t_est[order]
    j = np.clip(np.searchsorted(ts, t_gt), 1, len(ts) - 1) if len(ts) > 1 else \
        np.zeros(len(t_gt), int)
    cand = np.stack([j - 1, j], 1) if len(ts) > 1 else j[:, None]
    cand = np.clip(cand, 0, len(ts) - 1)
    d = np.abs(ts[cand] - t_gt[:, None])
    best = cand[np.arange(len(t_gt)), np.argmin(d, 1)]
    ok = np.abs(ts[best] - t_gt) <= max_diff
    if not ok.any():
        raise EvalError(f"no prediction lies within {max_diff} s of any ground-truth "
                        f"timestamp (ground truth {t_gt.min():.3f}-{t_gt.max():.3f} s, "
                        f"predictions {ts.min():.3f}-{ts.max():.3f} s): another clock?")
    return np.flatnonzero(ok), order[best[ok]]


# Nearest training attitude (deg) that bounds each coverage class: within the first, a frame
# repeats a training view; beyond the last (or with no training frame at its range) the
# network has to extrapolate.
COVERAGE_EDGES_DEG = (10.0, 30.0)
COVERAGE_CLASSES = ("near", "between", "far")
COVERAGE_RANGE_TOL = 0.15  # a training frame counts at a test frame's range within this factor


def training_coverage(T_ct: np.ndarray, T_train: np.ndarray,
                      range_tol: float = COVERAGE_RANGE_TOL) -> np.ndarray:
    """(N,) deg: for each of the (N, 4, 4) T_ct, the attitude difference to the nearest of
    the (M, 4, 4) training T_ct whose range is within a factor 1 +- ``range_tol`` of its
    own; inf where no training frame is at that range.  Poses only, so any lab's capture
    gets it: how far a test frame lies from what the network was shown."""
    if len(T_train) == 0:
        return np.full(len(T_ct), np.inf)
    r = np.linalg.norm(T_ct[:, :3, 3], axis=1)
    r_train = np.linalg.norm(T_train[:, :3, 3], axis=1)
    _, q = geo.transform_to_pose(T_ct)
    _, q_train = geo.transform_to_pose(T_train)
    near_range = np.abs(np.log(r_train[None, :] / r[:, None])) <= np.log1p(range_tol)
    angle = np.degrees(geo.quat_angle(q[:, None, :], q_train[None, :, :]))  # (N, M)
    return np.where(near_range, angle, np.inf).min(axis=1)


def coverage_summary(errors: dict[str, np.ndarray], nearest_deg: np.ndarray) -> dict:
    """Per coverage class (:data:`COVERAGE_CLASSES`, split at :data:`COVERAGE_EDGES_DEG`)
    of the frames' nearest training attitude: frames, dtr_mean, dq_mean_deg, range_bias
    (NaN for a class without frames)."""
    cls = np.searchsorted(np.asarray(COVERAGE_EDGES_DEG), nearest_deg, side="right")
    out = {}
    for k, name in enumerate(COVERAGE_CLASSES):
        sel = cls == k
        out[name] = {"frames": int(sel.sum()),
                     **{key: float(np.mean(errors[e][sel])) if sel.any() else float("nan")
                        for key, e in (("dtr_mean", "dtr"), ("dq_mean_deg", "dq"),
                                       ("range_bias", "dr"))}}
    return out
