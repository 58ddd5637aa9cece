"""ChiNet's losses (the paper's Stage 1, 2 and 3 equations) with learned task weights."""

from __future__ import annotations

import torch
from torch import nn

from labkit.core import geometry as geo


class UncertaintyWeights(nn.Module):
    """Learned log standard deviations s of Kendall et al. (2018); one per task."""

    def __init__(self, n: int = 2):
        super().__init__()
        self.s = nn.Parameter(torch.zeros(n))


def stage1_loss(logits, labels, t_hat, t, w: UncertaintyWeights):
    """L_S1 = 1/2 CE exp(-2 s_a) + L_t exp(-2 s_t) + s_a + s_t, with L_t the range-
    normalised position error ||t - t_hat|| / ||t|| (means over the batch)."""
    ce = nn.functional.cross_entropy(logits.flatten(0, -2), labels.flatten())
    lt = ((t_hat - t).norm(dim=-1) / t.norm(dim=-1).clamp_min(1e-6)).mean()
    s_a, s_t = w.s[0], w.s[1]
    total = 0.5 * ce * torch.exp(-2 * s_a) + lt * torch.exp(-2 * s_t) + s_a + s_t
    return total, {"ce": float(ce.detach()), "pos_rel": float(lt.detach())}


def stage2_loss(r6_hat, r6, t_hat, t, w: UncertaintyWeights, position_scale: float = 1.0):
    """L_S2 = L_r exp(-2 s_r) + L_t exp(-2 s_t) + 2 (s_r + s_t), L_r = ||r6_hat - r6||,
    L_t = ||t_hat - t|| / position_scale (the training set's range scale, so the loss is the
    same for a 1:4 mock-up at 3 m and a full-size target at 30 m), means over frames.
    ``pos_m`` reports the error in metres."""
    lr = (r6_hat - r6).norm(dim=-1).mean()
    lt_m = (t_hat - t).norm(dim=-1).mean()
    lt = lt_m / position_scale
    s_r, s_t = w.s[0], w.s[1]
    total = lr * torch.exp(-2 * s_r) + lt * torch.exp(-2 * s_t) + 2 * (s_r + s_t)
    return total, {"rot6": float(lr.detach()), "pos_m": float(lt_m.detach())}


def temporal_loss(r6_hat, t_hat, r6, t, position_scale: float = 1.0):
    """Frame-to-frame consistency over windows: the predicted change from each frame to the
    next against the true change, ||dr6_hat - dr6|| + ||dt_hat - dt|| / position_scale,
    means over consecutive pairs.  r6 (B, W, 6), t (B, W, 3) metres, camera frame.  An
    error that stays constant over the window costs nothing here; a jump (an attitude flip
    to a symmetric pose, a range step) costs its size."""
    def step(x):
        return x[:, 1:] - x[:, :-1]

    lr = (step(r6_hat) - step(r6)).norm(dim=-1).mean()
    lt = (step(t_hat) - step(t)).norm(dim=-1).mean() / position_scale
    return lr + lt


# A predicted keypoint nearer than this fraction of the training set's range scale is
# projected as if there (0.1 m at the demo's 2.7 m).
MIN_DEPTH_FRACTION = 0.037


def stage3_loss(r6_hat, t_hat, r6, t, keypoints, K_input, huber_px: float = 10.0,
                min_depth: float = 0.1):
    """Keypoint reprojection error (pixels of the network input) between the true and the
    predicted pose, through the Huber function: the paper's plain distance for small
    errors, linear growth for the wild ones a poor start produces.

    keypoints (N, 3) metres, CAD frame; K_input (3, 3) the visible camera's pinhole matrix
    at the network's input size.  The projection is the pinhole model without distortion:
    at 1 m the solar-array tips lie far outside the image, where the lens's polynomial
    distortion model turns over and sends them thousands of pixels away; the pinhole keeps
    the loss a smooth measure of the pose error everywhere."""

    def project(r6_, t_):
        R = geo.sixd_to_matrix_torch(r6_)
        p = torch.einsum("...ij,nj->...ni", R, keypoints) + t_[..., None, :]
        p = torch.cat([p[..., :2], p[..., 2:].clamp_min(min_depth)], dim=-1)
        return geo.project_points_torch(p, K_input)

    err = (project(r6_hat, t_hat) - project(r6, t)).norm(dim=-1)
    loss = torch.nn.functional.huber_loss(err, torch.zeros_like(err), delta=huber_px)
    return loss / huber_px, {"reproj_px": float(err.mean().detach())}
