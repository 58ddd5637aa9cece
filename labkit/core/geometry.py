"""The project's geometry conventions, in one place.

Every other module imports these; none redefines them.

Frames and units
    * Camera frame: OpenCV optical frame, x right, y down, z forward (along the optical axis).
    * Units: metres, seconds and radians inside the code; degrees appear only in reports.
    * ``T_a_b`` is a (4, 4) float64 homogeneous transform taking points from frame ``b`` into
      frame ``a``: ``p_a = T_a_b @ p_b``.  ``T_ct`` (alias ``T_cam_target``) takes points from
      the target (CAD model) frame into the camera frame; its translation is the target origin
      in camera coordinates.
    * Quaternions are (w, x, y, z), unit norm, Hamilton product, and ``quat_to_matrix(q)``
      rotates vectors (active rotation).  Files store them with w >= 0 (``quat_canonical``).
      Other orders (Motive's X,Y,Z,W, TUM's x y z w) are converted at the I/O boundary only.
    * 6D rotation representation (Zhou et al., CVPR 2019): the first two COLUMNS of R,
      stacked as (R[:, 0], R[:, 1]) -> (6,).  Back to R by Gram-Schmidt.
    * Lens distortion: OpenCV's model, coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
    * Small pose perturbations (uncertainty): a twist xi = (omega, v), rotation first, rad
      and m; ``T Exp(xi)`` perturbs T in its own (right-hand) frame, ``Exp(xi) T`` in the
      left-hand one, and ``adjoint(A)`` moves a twist across: A Exp(xi) = Exp(Ad_A xi) A.

All numpy functions broadcast over leading dimensions.  The ``*_torch`` twins exist only where
training needs gradients; they import torch lazily so the lab tools do not pay for it.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quat_to_matrix",
    "skew",
    "adjoint",
    "matrix_to_quat",
    "quat_canonical",
    "quat_normalize",
    "quat_multiply",
    "quat_conjugate",
    "quat_angle",
    "rotation_angle",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "slerp",
    "matrix_to_sixd",
    "sixd_to_matrix",
    "sixd_to_matrix_torch",
    "make_transform",
    "invert_transform",
    "transform_points",
    "pose_to_transform",
    "transform_to_pose",
    "look_at",
    "distort_normalized",
    "project_points",
    "project_points_torch",
    "rigid_fit",
]

_EPS = 1e-12


# ---------------------------------------------------------------------------------------------
# Quaternions (w, x, y, z)
# ---------------------------------------------------------------------------------------------
def quat_normalize(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions scaled to unit norm."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions with w >= 0 (the sign written to files)."""
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices (normalised first)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(R.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0.

    Uses the largest-diagonal branch (Shepperd's method) so it is stable for every rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    cand = np.stack(
        [
            np.stack([1 + trace, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                      R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22,
                      R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0],
                      1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                      R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    best = np.argmax(np.stack([trace, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(q)


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product q1 (x) q2 of (..., 4) quaternions: R(q1 q2) = R(q1) R(q2)."""
    w1, x1, y1, z1 = np.moveaxis(np.asarray(q1, np.float64), -1, 0)
    w2, x2, y2, z2 = np.moveaxis(np.asarray(q2, np.float64), -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """(..., 4) conjugate (the inverse of a unit quaternion)."""
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation between (..., 4) quaternions: 2 arccos |<q1, q2>|.

    Equal to the paper's 2 arccos |(q1^-1 (x) q2)_w|; q and -q give zero (double cover).
    """
    d = np.abs(np.sum(quat_normalize(q1) * quat_normalize(q2), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of (..., 3, 3) matrices, accurate for small angles too."""
    R = np.asarray(R, np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.linalg.norm(axis, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis * angle, rad) -> (..., 3, 3) matrices (Rodrigues)."""
    rotvec = np.asarray(rotvec, np.float64)
    theta = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = theta / 2.0
    # sin(half)/theta stays finite at zero through its series.
    small = theta < 1e-8
    scale = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    q = np.concatenate([np.cos(half), rotvec * scale], axis=-1)
    return quat_to_matrix(q)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrices -> (..., 3) rotation vectors, angle in [0, pi]."""
    q = matrix_to_quat(R)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return q[..., 1:] * scale


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation from q0 (u=0) to q1 (u=1) along the shorter arc.

    q0, q1: (..., 4); u: (...,) or scalar in [0, 1].  Returns (..., 4) unit quaternions.
    """
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    u = np.asarray(u, np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-9
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(near, u, np.sin(u * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


# ---------------------------------------------------------------------------------------------
# 6D rotation representation: first two columns of R
# ---------------------------------------------------------------------------------------------
def matrix_to_sixd(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6) = (R[:, 0], R[:, 1]) (the first two columns, column-major)."""
    R = np.asarray(R, np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def sixd_to_matrix(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns; b3 = b1 x b2."""
    r6 = np.asarray(r6, np.float64)
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), _EPS)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def sixd_to_matrix_torch(r6):
    """Torch twin of :func:`sixd_to_matrix`: (..., 6) tensor -> (..., 3, 3), differentiable."""
    import torch

    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=_EPS)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = torch.nn.functional.normalize(a2, dim=-1, eps=_EPS)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


# ---------------------------------------------------------------------------------------------
# SE(3)
# ---------------------------------------------------------------------------------------------
def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) homogeneous transform."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrix: skew(a) @ b = a x b."""
    v = np.asarray(v, np.float64)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def adjoint(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6, 6) adjoint for twists (omega, v): T Exp(xi) T^-1 =
    Exp(adjoint(T) xi)."""
    T = np.asarray(T, np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = skew(t) @ R
    return A


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms: T_b_a from T_a_b."""
    T = np.asarray(T, np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply (..., 4, 4) T_a_b to (..., N, 3) points in frame b -> (..., N, 3) in frame a."""
    T = np.asarray(T, np.float64)
    p = np.asarray(p, np.float64)
    return p @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def pose_to_transform(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(..., 3) translation (m) and (..., 4) quaternion (w, x, y, z) -> (..., 4, 4)."""
    return make_transform(quat_to_matrix(q), t)


def transform_to_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) -> ((..., 3) translation, (..., 4) quaternion w, x, y, z with w >= 0)."""
    T = np.asarray(T, np.float64)
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3])


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_cam_world (4, 4) of an OpenCV camera at ``eye`` looking at ``target`` (world, m),
    image 'up' towards world ``up``."""
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], axis=1)
    T = np.eye(4)
    T[:3, :3] = R_world_cam.T
    T[:3, 3] = -R_world_cam.T @ eye
    return T


# ---------------------------------------------------------------------------------------------
# Pinhole projection with OpenCV distortion
# ---------------------------------------------------------------------------------------------
def _dist8(dist) -> np.ndarray:
    d = np.zeros(8)
    if dist is not None:
        d_in = np.asarray(dist, np.float64).ravel()
        if d_in.size not in (0, 4, 5, 8):
            raise ValueError(f"distortion needs 4, 5 or 8 coefficients, got {d_in.size}")
        d[: d_in.size] = d_in
    return d


def distort_normalized(xy: np.ndarray, dist) -> np.ndarray:
    """Apply OpenCV distortion to (..., 2) normalised image coordinates (x/z, y/z)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = _dist8(dist)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def project_points(p_cam: np.ndarray, K: np.ndarray, dist=None) -> np.ndarray:
    """Project (..., N, 3) camera-frame points (m) to (..., N, 2) pixels (OpenCV model).

    Like cv2.projectPoints, only fx, fy, cx, cy of K are used (no skew).  Points behind the
    camera (z <= 0) give NaN rather than a misleading pixel.
    """
    p_cam = np.asarray(p_cam, np.float64)
    K = np.asarray(K, np.float64)
    z = p_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p_cam[..., :2] / np.where(z > 0, z, np.nan)[..., None]
    xy = distort_normalized(xy, dist)
    u = K[0, 0] * xy[..., 0] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


def project_points_torch(p_cam, K, dist=None):
    """Torch twin of :func:`project_points` for (..., N, 3) tensors; differentiable.

    z is clamped at 1 mm so a wildly wrong early prediction cannot produce inf gradients.
    """
    import torch

    xy = p_cam[..., :2] / p_cam[..., 2:3].clamp_min(1e-3)
    if dist is not None:
        k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in _dist8(dist))
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        xy = torch.stack([xd, yd], dim=-1)
    K = torch.as_tensor(K, dtype=p_cam.dtype, device=p_cam.device)
    u = K[0, 0] * xy[..., 0] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return torch.stack([u, v], dim=-1)


# ---------------------------------------------------------------------------------------------
# Rigid fit
# ---------------------------------------------------------------------------------------------
def rigid_fit(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
              with_scale: bool = False) -> tuple[np.ndarray, float | np.ndarray]:
    """Least-squares T (..., 4, 4) and scale s with dst ~= s R src + t (Kabsch / Umeyama
    1991), one fit per leading index.

    src, dst: (..., N, 3) corresponding points (broadcast against each other), N >= 3 not
    collinear in each fit; weights: (..., N) >= 0.  Rows with NaN in either set are
    ignored.  Returns (T_dst_src, s): s is a float for one fit, (...,) for many, and 1
    unless ``with_scale``.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    shape = np.broadcast_shapes(src.shape, dst.shape)
    w = np.ones(shape[:-1]) if weights is None else \
        np.broadcast_to(np.asarray(weights, np.float64), shape[:-1])
    ok = np.isfinite(src).all(-1) & np.isfinite(dst).all(-1) & (w > 0)
    if (ok.sum(-1) < 3).any():
        raise ValueError("rigid fit needs at least 3 finite point pairs")
    w = np.where(ok, w, 0.0)
    w = w / w.sum(-1, keepdims=True)
    src, dst = np.where(ok[..., None], src, 0.0), np.where(ok[..., None], dst, 0.0)
    mu_s = np.einsum("...n,...nk->...k", w, src)
    mu_d = np.einsum("...n,...nk->...k", w, dst)
    xs, xd = src - mu_s[..., None, :], dst - mu_d[..., None, :]
    cov = np.einsum("...n,...ni,...nj->...ij", w, xd, xs)
    U, S, Vt = np.linalg.svd(cov)
    d = np.ones(S.shape)
    d[..., 2] = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    R = (U * d[..., None, :]) @ Vt
    if with_scale:
        s = (S * d).sum(-1) / np.einsum("...n,...n->...", w, (xs**2).sum(-1))
    else:
        s = np.ones(shape[:-2])
    t = mu_d - s[..., None] * np.einsum("...ij,...j->...i", R, mu_s)
    return make_transform(R, t), (float(s) if s.ndim == 0 else s)
