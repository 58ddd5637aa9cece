"""labkit score's normalised error of T_body_cad against its stated covariance."""

import numpy as np
from scipy.spatial.transform import Rotation

from labkit.sim.score import body_cad_normalised_errors


def _transform(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_body_cad_normalised_error_is_taken_in_the_cad_frame():
    # The estimate is turned far from the identity, and the stated sigma differs per axis,
    # so an error taken in the body frame (T_true T_est^-1) instead of the CAD frame would
    # be whitened by the wrong axes' sigma.
    T_est = _transform([0.4, -1.9, 0.7], [0.3, -0.1, 1.2])
    e_att, e_pos = np.array([2e-3, -1e-3, 5e-4]), np.array([1e-3, 0.0, -2e-3])
    T_true = T_est @ _transform(e_att, e_pos)
    sd_att, sd_pos = np.array([1e-3, 4e-3, 2e-3]), np.array([5e-4, 1e-3, 2e-3])
    cov = np.diag(np.r_[sd_att, sd_pos] ** 2)
    pos, att = body_cad_normalised_errors(T_est, T_true, cov)
    assert np.isclose(att, np.sqrt(np.mean((e_att / sd_att) ** 2)), rtol=1e-6)
    assert np.isclose(pos, np.sqrt(np.mean((e_pos / sd_pos) ** 2)), rtol=1e-6)
    # ...and the body frame's value would differ, so the check above tells the frames apart.
    body_frame = np.sqrt(np.mean((T_est[:3, :3] @ e_att / sd_att) ** 2))
    assert not np.isclose(body_frame, att, rtol=0.05)


def test_a_correlated_covariance_whitens_the_error_as_a_whole():
    # Attitude errors along the direction the covariance stretches cost little; across it, a lot.
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-6 + np.eye(6) * 1e-9
    w, V = np.linalg.eigh(cov[:3, :3])
    along, across = V[:, -1] * np.sqrt(w[-1]), V[:, 0] * np.sqrt(w[0])
    T = np.eye(4)
    for e, expected in ((along, 1 / np.sqrt(3)), (across, 1 / np.sqrt(3))):
        _, att = body_cad_normalised_errors(T, _transform(e, [0, 0, 0]), cov)
        assert np.isclose(att, expected, rtol=1e-3)
