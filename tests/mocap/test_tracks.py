"""Pose-track math: interpolation across gaps, smoothing, time offset, robust averaging,
marker matching (against scipy)."""


import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from labkit.core import geometry as geo
from labkit.mocap import tracks as mc


def test_interpolation_never_crosses_gaps_and_matches_scipy():
    t = np.arange(0, 2, 1 / 120)
    rv = np.stack([np.zeros_like(t), 0.5 * t, 0.1 * t], 1)
    T = geo.make_transform(geo.axis_angle_to_matrix(rv), np.stack([t, -t, 2 * t], 1))
    T[50:100] = np.nan  # a 0.42 s gap
    T[150:152] = np.nan  # a short dropout
    q = np.linspace(0, 1.9, 300)
    Tq, ok = mc.interpolate_poses(t, T, q, max_gap=0.1)
    in_gap = (q > t[49]) & (q < t[100])
    assert not ok[in_gap].any()
    assert ok[(q > t[152]) & (q < 1.9)].all() and ok[q < t[49]].all()
    good = np.isfinite(T).all((1, 2))
    ref = Slerp(t[good], Rotation.from_matrix(T[good, :3, :3]))(q[ok]).as_matrix()
    np.testing.assert_allclose(Tq[ok, :3, :3], ref, atol=1e-9)
    np.testing.assert_allclose(Tq[ok, :3, 3], np.stack([q[ok], -q[ok], 2 * q[ok]], 1),
                               atol=1e-9)


def test_smoothing_keeps_steady_motion_and_gaps():
    rng = np.random.default_rng(0)
    t = np.arange(0, 3, 1 / 120)
    ang = 0.1 * t
    T_true = geo.make_transform(geo.axis_angle_to_matrix(np.stack([0 * t, ang, 0 * t], 1)),
                                np.stack([0.05 * t, 0 * t, 1 + 0 * t], 1))
    T = T_true.copy()
    T[:, :3, 3] += rng.normal(0, 0.001, (len(t), 3))
    T[100:130] = np.nan
    S = mc.smooth_poses(t, T, 0.25)
    assert np.isnan(S[100:130]).all()
    ok = np.isfinite(S).all((1, 2))
    err_raw = np.linalg.norm(T[ok, :3, 3] - T_true[ok, :3, 3], axis=1).mean()
    err = np.linalg.norm(S[ok, :3, 3] - T_true[ok, :3, 3], axis=1).mean()
    assert err < err_raw / 3
    np.testing.assert_allclose(S[ok, :3, :3], T_true[ok, :3, :3], atol=1e-6)


def test_coarse_offset_and_robust_mean_and_marker_matching():
    t = np.arange(0, 20, 0.05)
    sig = np.sin(0.7 * t) + 0.5 * np.sin(2.3 * t + 1)
    d, _, _ = mc.coarse_time_offset(t, sig, t + 0.137, sig, max_offset=1.0, step=0.001)
    assert d == pytest.approx(0.137, abs=0.002)
    rng = np.random.default_rng(1)
    T0 = geo.make_transform(geo.axis_angle_to_matrix(np.array([0.1, 0.2, 0.3])), [1, 2, 3])
    noisy = np.stack([geo.make_transform(geo.axis_angle_to_matrix(rng.normal(0, 1e-3, 3)),
                                         rng.normal(0, 1e-3, 3)) @ T0 for _ in range(30)])
    noisy[:4, :3, 3] += 0.5  # outliers
    T, keep = mc.mean_transform(noisy)
    assert not keep[:4].any() and np.linalg.norm(T[:3, 3] - T0[:3, 3]) < 1e-3
    model = rng.normal(size=(5, 3))
    perm = np.array([3, 0, 4, 1, 2])
    measured = np.empty_like(model)
    measured[perm] = model @ geo.axis_angle_to_matrix(np.array([0.3, 0, 1])).T + 2
    np.testing.assert_array_equal(mc.match_markers(model, measured), perm)


def test_global_offset_reaches_clocks_with_different_origins():
    rng = np.random.default_rng(3)
    t = np.arange(0, 60, 0.02)
    sig = np.convolve(rng.normal(size=len(t)), np.ones(25) / 25, mode="same")  # aperiodic
    # The camera counts from 1.7e9 s (epoch), the mocap from 0: t_mocap = t_cam + d.
    d = -1.7e9 + 12.345
    t_cam = t[500:2500] - d
    got = mc.global_time_offset(t_cam, sig[500:2500], t, sig, step=0.01)
    assert got == pytest.approx(d, abs=0.02)
