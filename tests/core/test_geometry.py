"""Geometry conventions against independent references: scipy.spatial.transform and OpenCV."""

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation, Slerp

from labkit.core import geometry as geo

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 0.1)
batch_quats = arrays(np.float64, (5, 4), elements=finite).filter(
    lambda q: (np.linalg.norm(q, axis=1) > 0.1).all())


def scipy_rot(q_wxyz):
    return Rotation.from_quat(np.asarray(q_wxyz)[..., [1, 2, 3, 0]])


@given(batch_quats)
def test_quat_to_matrix_matches_scipy(q):
    np.testing.assert_allclose(geo.quat_to_matrix(q), scipy_rot(q).as_matrix(), atol=1e-12)


@given(batch_quats)
def test_matrix_to_quat_round_trip_and_sign(q):
    R = scipy_rot(q).as_matrix()
    q2 = geo.matrix_to_quat(R)
    assert (q2[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q2, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_matrix(q2), R, atol=1e-10)
    assert np.all(geo.quat_angle(q2, q) < 1e-6)


def test_matrix_to_quat_near_pi_rotations():
    for axis in np.eye(3):
        R = Rotation.from_rotvec(axis * (np.pi - 1e-9)).as_matrix()
        np.testing.assert_allclose(geo.quat_to_matrix(geo.matrix_to_quat(R)), R, atol=1e-9)


@given(quats, quats)
def test_quat_multiply_composes_rotations(q1, q2):
    R = geo.quat_to_matrix(geo.quat_multiply(q1, q2))
    np.testing.assert_allclose(R, (scipy_rot(q1) * scipy_rot(q2)).as_matrix(), atol=1e-10)


@given(quats, quats)
def test_quat_angle_matches_scipy_and_double_cover(q1, q2):
    ref = (scipy_rot(q1).inv() * scipy_rot(q2)).magnitude()
    assert geo.quat_angle(q1, q2) == pytest.approx(ref, abs=2e-6)
    assert geo.quat_angle(q1, -q1) == pytest.approx(0.0, abs=1e-6)
    R1, R2 = geo.quat_to_matrix(q1), geo.quat_to_matrix(q2)
    assert geo.rotation_angle(R1.T @ R2) == pytest.approx(ref, abs=1e-8)


@given(arrays(np.float64, (6, 3), elements=st.floats(-3.0, 3.0)))
def test_axis_angle_matches_scipy(rv):
    np.testing.assert_allclose(geo.axis_angle_to_matrix(rv),
                               Rotation.from_rotvec(rv).as_matrix(), atol=1e-10)
    back = geo.matrix_to_axis_angle(geo.axis_angle_to_matrix(rv))
    np.testing.assert_allclose(geo.axis_angle_to_matrix(back),
                               Rotation.from_rotvec(rv).as_matrix(), atol=1e-9)


@given(quats, quats, st.floats(0.0, 1.0))
def test_slerp_matches_scipy(q0, q1, u):
    # Half a turn apart, both ways round are the shorter arc: neither answer is wrong.
    assume(geo.quat_angle(q0, q1) < np.pi - 1e-6)
    ref = Slerp([0.0, 1.0], Rotation.concatenate([scipy_rot(q0), scipy_rot(q1)]))([u])
    got = geo.slerp(q0, q1, u)
    assert geo.quat_angle(got, ref.as_quat()[0, [3, 0, 1, 2]]) < 1e-6


@given(batch_quats)
def test_sixd_round_trip_is_first_two_columns(q):
    R = geo.quat_to_matrix(q)
    r6 = geo.matrix_to_sixd(R)
    np.testing.assert_array_equal(r6[:, :3], R[:, :, 0])
    np.testing.assert_array_equal(r6[:, 3:], R[:, :, 1])
    np.testing.assert_allclose(geo.sixd_to_matrix(r6), R, atol=1e-10)


@settings(max_examples=30)
@given(arrays(np.float64, (4, 6), elements=finite).filter(
    lambda a: (np.linalg.norm(np.cross(a[:, :3], a[:, 3:]), axis=1) > 0.05).all()))
def test_sixd_gram_schmidt_gives_rotations_numpy_and_torch(r6):
    import torch

    R = geo.sixd_to_matrix(r6)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)
    Rt = geo.sixd_to_matrix_torch(torch.tensor(r6)).numpy()
    np.testing.assert_allclose(Rt, R, atol=1e-10)


@given(batch_quats, arrays(np.float64, (5, 3), elements=finite))
def test_se3_invert_and_transform(q, t):
    T = geo.pose_to_transform(t, q)
    np.testing.assert_allclose(geo.invert_transform(T) @ T, np.broadcast_to(np.eye(4), T.shape),
                               atol=1e-10)
    p = np.array([[0.1, 0.2, 0.3], [1.0, -2.0, 0.5]])
    ref = np.stack([scipy_rot(qi).apply(p) + ti for qi, ti in zip(q, t, strict=True)])
    np.testing.assert_allclose(geo.transform_points(T, np.broadcast_to(p, (5, 2, 3))), ref,
                               atol=1e-10)
    t2, q2 = geo.transform_to_pose(T)
    np.testing.assert_allclose(t2, t)
    assert np.all(geo.quat_angle(q2, q) < 1e-6)


dists = st.sampled_from([
    np.zeros(5),
    np.array([-0.28, 0.12, 0.001, -0.0005, -0.02]),
    np.array([0.1, -0.05, -0.002, 0.001, 0.01]),
    np.array([-0.3, 0.1, 0.001, 0.001, -0.01, 0.05, 0.01, 0.001]),
])


@given(arrays(np.float64, (20, 3), elements=st.floats(-0.6, 0.6)), dists,
       st.floats(300, 1500))
def test_projection_matches_cv2_projectPoints(xyz, dist, f):
    p = xyz + np.array([0.0, 0.0, 2.0])
    K = np.array([[f, 0.0, 320.3], [0, f * 1.01, 240.7], [0, 0, 1]])
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(geo.project_points(p, K, dist), ref.reshape(-1, 2), atol=1e-7)


def test_projection_torch_twin_matches_numpy():
    import torch

    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, (10, 3)) + [0, 0, 2]
    K = np.array([[800.0, 0, 371], [0, 805, 245], [0, 0, 1]])
    dist = [-0.28, 0.12, 0.001, -0.0005, -0.02]
    got = geo.project_points_torch(torch.tensor(p), K, dist).numpy()
    np.testing.assert_allclose(got, geo.project_points(p, K, dist), atol=1e-9)


def test_points_behind_camera_project_to_nan():
    uv = geo.project_points(np.array([[0.0, 0.0, -1.0]]), np.eye(3))
    assert np.isnan(uv).all()


@given(batch_quats.map(lambda q: q[0]), arrays(np.float64, (3,), elements=finite),
       st.floats(0.5, 2.0))
def test_rigid_fit_recovers_transform_like_scipy(q, t, s):
    rng = np.random.default_rng(1)
    src = rng.normal(size=(12, 3))
    R = geo.quat_to_matrix(q)
    dst = s * src @ R.T + t
    T, s_hat = geo.rigid_fit(src, dst, with_scale=True)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-8)
    np.testing.assert_allclose(T[:3, 3], t, atol=1e-8)
    assert s_hat == pytest.approx(s, rel=1e-9)
    # Independent rotation estimate from scipy on the centred point sets.
    ref, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))
    np.testing.assert_allclose(T[:3, :3], ref.as_matrix(), atol=1e-8)


def test_rigid_fit_of_a_batch_is_each_fit_on_its_own():
    """Many fits at once (a marker set seen at every mocap sample), each with its own NaN
    rows and weights: what a fit of each alone gives."""
    rng = np.random.default_rng(3)
    src = rng.normal(size=(5, 3))
    q = rng.normal(size=(7, 4))
    R = geo.quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    dst = 1.2 * np.einsum("kij,nj->kni", R, src) + rng.normal(size=(7, 1, 3))
    dst += rng.normal(0, 0.01, dst.shape)
    dst[2, 1] = np.nan
    w = rng.uniform(0.5, 2.0, (7, 5))
    T, s = geo.rigid_fit(src, dst, w, with_scale=True)
    assert T.shape == (7, 4, 4) and s.shape == (7,)
    for k in range(7):
        Tk, sk = geo.rigid_fit(src, dst[k], w[k], with_scale=True)
        np.testing.assert_allclose(T[k], Tk, atol=1e-12)
        assert s[k] == pytest.approx(sk, rel=1e-12)
    dst[4, :3] = np.nan  # one fit of the batch with two points left
    with pytest.raises(ValueError):
        geo.rigid_fit(src, dst)


def test_rigid_fit_ignores_nan_rows_and_rejects_too_few():
    src = np.random.default_rng(2).normal(size=(6, 3))
    dst = src + [1.0, 2.0, 3.0]
    dst[2] = np.nan
    T, _ = geo.rigid_fit(src, dst)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3], atol=1e-12)
    with pytest.raises(ValueError):
        geo.rigid_fit(src[:2], dst[:2])
