"""Covariances of least-squares solutions and of the poses they solve for, shared by
``labkit calibrate`` (the stereo extrinsics), ``labkit ingest`` (sync, hand-eye) and
``labkit register`` (T_body_cad).  Twists are (omega rad, v m), :mod:`labkit.core.geometry`'s
convention."""

from __future__ import annotations

import numpy as np

from labkit.core import geometry as geo


def dense_jacobian(jac) -> np.ndarray:
    """A least-squares Jacobian (scipy's sparse or dense) as a dense array."""
    return np.asarray(jac.todense() if hasattr(jac, "todense") else jac)


def clustered_covariance(jac, fun: np.ndarray, bounds: np.ndarray,
                         prior_rows: int = 0) -> np.ndarray:
    """Covariance of a least-squares solution whose residuals come in correlated clusters
    (rows bounds[i]:bounds[i + 1]: a board view's corners, a frame's outline samples, which
    share one mocap pose and timing error): the sandwich H^-1 (sum_c g_c g_c^T) H^-1
    C / (C - 1), H = J^T J, g_c = J_c^T r_c.  The last ``prior_rows`` rows, after the
    clusters, are a whitened Gaussian prior: in H, and in the middle as their own
    information J_p^T J_p.  Unknowns the data do not determine get infinite variance."""
    J = dense_jacobian(jac)
    H = J.T @ J
    scale = np.sqrt(np.clip(np.diag(H), 1e-300, None))
    w, V = np.linalg.eigh(H / np.outer(scale, scale))
    if w.min() < 1e-12 * w.max():
        return np.diag(np.full(len(H), np.inf))
    H_inv = (V / w) @ V.T / np.outer(scale, scale)
    G = np.stack([J[a:b].T @ fun[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)])
    n = len(G)
    J_prior = J[len(J) - prior_rows:] if prior_rows else J[:0]
    middle = G.T @ G * n / max(n - 1, 1) + J_prior.T @ J_prior
    return H_inv @ middle @ H_inv


def param_to_right_twist(X: np.ndarray, cov_params: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of xi with X' = X Exp(xi), from that of X's parameters
    (rotation vector, translation) as the solve uses them."""
    p0 = np.r_[geo.matrix_to_axis_angle(X[:3, :3]), X[:3, 3]]
    J = np.zeros((6, 6))
    h = 1e-7
    for i in range(6):
        p = p0.copy()
        p[i] += h
        Xp = geo.make_transform(geo.axis_angle_to_matrix(p[:3]), p[3:])
        D = geo.invert_transform(X) @ Xp
        J[:, i] = np.r_[geo.matrix_to_axis_angle(D[:3, :3]), D[:3, 3]] / h
    return J @ cov_params @ J.T


def moved(eta_cov: np.ndarray, T_ba: np.ndarray) -> np.ndarray:
    """(..., 6, 6) twist covariances of frame a, expressed in frame b, where T_ba (4, 4)
    takes points from a to b (T' = Exp(eta) T_a gives T_ba T' = Exp(Ad(T_ba) eta) T_ba T_a).
    Also a right twist made left: X Exp(xi) = Exp(Ad(X) xi) X, so moved(cov_xi, X)."""
    A = geo.adjoint(T_ba)
    return A @ eta_cov @ A.T
