"""Per-frame 6-DoF refinement of ground-truth poses against the images (``labkit mask --refine``).

Motion-capture ground truth carries hand-eye, marker and sync errors of millimetres and tenths
of a degree: at 3.8 m a 0.25 deg hand-eye error moves the target by 2 px.  The CAD model is
rendered at the mocap pose in both cameras; its occluding contours (the silhouette and depth
jumps inside it, such as an array in front of the bus) are sampled as 3-D points on the model;
each is matched to the strongest image edge along its 2-D normal (the moving-edges search of
model-based trackers: Harris's RAPiD, Drummond & Cipolla 2002, ViSP); then one correction
shared by both cameras minimises the robust point-to-edge distances plus a prior that keeps
it near the mocap pose.  Rounds with shrinking search ranges, each re-rendering at the
current pose.  A correction is kept only if it brings the rendered contours closer to the
image edges (measured with the first, widest search: no truth needed).

The errors a refinement can undo (hand-eye, T_body_cad, sync) change slowly while edge noise
does not, so the corrections of evenly spaced frames are pooled by a running median and
interpolated to every frame (:func:`pool_corrections`).  Image edges also sit a fraction of
a pixel off the true outline (shading at grazing faces, the optics; 0.3-0.5 px on the
simulator): a correction that moves the outline by less than that is not evidence of a pose
error, so the rotation and the translation of each pooled correction are shrunk by
``min_shift_px`` of the outline motion each causes (soft thresholding, :func:`shrink`).
Good mocap poses are therefore left as they are, and only errors the images clearly show
are corrected.

The correction ``x = (omega, v)`` (rad, m) acts on a camera-from-target pose as
``R' = exp(omega) R, t' = t + v``: a rotation about the target origin and a translation, both
in the visible camera's frame.  The thermal camera sees the same correction through the
stereo extrinsics.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.errors import LabError
from labkit.core.fileio import read_image
from labkit.core.options import CadSpec, RunOptions
from labkit.core.parallel import run_frames
from labkit.sim.score import transform_errors


@dataclass(frozen=True)
class RefineConfig:
    """search_px: half-length of the edge search along the normal in each round (visible
    pixels; the thermal search scales with its focal length).  search_mm: the first round's
    search also covers this much mocap error at the target's range (20 mm is 15 px at 1.1 m),
    and rounds of half the length each lead down to search_px[0].  prior_mm, prior_deg: 1-sigma
    of the mocap error the prior allows across the line of sight and in attitude;
    prior_range_mm: along it.  Edges barely see range (at 3.8 m a 1 px bias in the edges of
    a 100 px target is 76 mm of range) while mocap measures it well, so the prior holds it.
    edge_px: soft-L1 scale of the edge residuals.
    edge_bias_px: prior 1-sigma of each camera's edge bias: image edges sit inside or
    outside the true outline by a fraction of a pixel that depends on the optics and the
    shading at grazing angles (on the simulator 0.3-0.5 px inside); a free offset along the
    normals per camera absorbs it, so it is not read as range.
    max_points: contour samples per camera.  min_gain: a frame's correction is accepted
    when it brings the edge distance below this fraction of what it was.  samples: frames
    refined per sequence (evenly spaced); window: refined frames in the running median
    (1 = independent frames);
    min_shift_px: outline motion (visible px) a pooled correction is shrunk by.
    apply_rotation: apply the fitted attitude correction too.  Off by default: the attitude
    is fitted (so that it does not bias the translation) but not applied, because on the
    simulator the edges of a 1:4 Jason-1 at 1.1-3.8 m give it to 0.1-0.3 deg per frame with
    a bias of the same size, while the mocap attitude is good to 0.03 deg."""

    search_px: tuple[float, ...] = (6.0, 3.0, 1.5)
    search_mm: float = 20.0
    prior_mm: float = 20.0
    prior_range_mm: float = 3.0
    prior_deg: float = 0.5
    edge_px: float = 0.5
    edge_bias_px: float = 2.0
    max_points: int = 300
    min_gain: float = 0.8
    samples: int = 300
    window: int = 15
    min_shift_px: float = 0.5
    apply_rotation: bool = False


def apply_correction(x: np.ndarray, T_ct: np.ndarray) -> np.ndarray:
    """(..., 6) corrections (omega rad, v m; visible camera frame) applied to (..., 4, 4)
    T_ct, the two broadcast against each other."""
    x = np.asarray(x, np.float64)
    T_ct = np.asarray(T_ct, np.float64)
    T = np.array(np.broadcast_to(T_ct, np.broadcast_shapes(x.shape[:-1], T_ct.shape[:-2])
                                 + (4, 4)))
    T[..., :3, :3] = geo.axis_angle_to_matrix(x[..., :3]) @ T_ct[..., :3, :3]
    T[..., :3, 3] = T_ct[..., :3, 3] + x[..., 3:]
    return T


def normalised_grey(image: np.ndarray) -> np.ndarray:
    """(H, W[, 3]) image -> (H, W) float32 grey levels, 0 at the image's 1st percentile and
    1 at its 99.9th: the same edges whatever the bit depth, gain or exposure."""
    g = image.astype(np.float32)
    if g.ndim == 3:
        g = cv2.cvtColor(g, cv2.COLOR_BGR2GRAY)
    lo, hi = np.percentile(g, (1, 99.9))
    return ((g - lo) / max(hi - lo, 1e-6)).astype(np.float32)


def edge_gradients(image: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """(H, W[, 3]) image -> (H, W, 2) float32 gradient (d/du, d/dv) of its
    :func:`normalised_grey` levels blurred by ``sigma`` px."""
    return grey_gradients(normalised_grey(image), sigma)


def grey_gradients(grey: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """(H, W) float32 grey levels -> (H, W, 2) float32 gradient (d/du, d/dv), blurred by
    ``sigma`` px."""
    g = cv2.GaussianBlur(grey, (0, 0), sigma)
    return np.dstack([cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
                      cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)])


def contour_samples(depth: np.ndarray, camera: Camera, T_cam_target: np.ndarray,
                    max_points: int, border: int = 3, jump: float = 0.03):
    """Occluding-contour samples of a rendered depth map.

    depth: (H, W) float32 m (0 = background) rendered by ``camera`` at ``T_cam_target``.
    A contour pixel is the nearer side of a depth jump larger than ``jump`` (relative) to a
    4-neighbour; background counts as far away.  Returns points (N, 3) float64 m, target
    frame; uv (N, 2) their pixels; normals (N, 2) unit, pointing from the nearer surface
    into what lies behind.  Pixels within ``border`` of the image edge are left out (the
    image frame is not an edge of the model).
    """
    hit = depth > 0
    if not hit.any():
        return np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2))
    log_d = np.log(np.where(hit, depth, 2.0 * depth.max() + 1.0)).astype(np.float32)
    edge = np.zeros(depth.shape, bool)
    step = np.log1p(jump)
    dx = log_d[:, 1:] - log_d[:, :-1]
    dy = log_d[1:, :] - log_d[:-1, :]
    edge[:, :-1] |= dx > step
    edge[:, 1:] |= dx < -step
    edge[:-1, :] |= dy > step
    edge[1:, :] |= dy < -step
    edge &= hit
    edge[:border], edge[-border:], edge[:, :border], edge[:, -border:] = False, False, False, False
    v, u = np.nonzero(edge)
    if len(u) > max_points:
        keep = np.linspace(0, len(u) - 1, max_points).round().astype(int)
        u, v = u[keep], v[keep]
    smooth = cv2.GaussianBlur(log_d, (0, 0), 1.5)
    n = np.stack([cv2.Sobel(smooth, cv2.CV_32F, 1, 0)[v, u],
                  cv2.Sobel(smooth, cv2.CV_32F, 0, 1)[v, u]], -1).astype(np.float64)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-6
    u, v, n = u[ok], v[ok], n[ok] / norm[ok, None]
    uv = np.stack([u, v], -1).astype(np.float64)
    rays = np.column_stack([camera.undistort_pixels(uv), np.ones(len(uv))])
    p_cam = rays * depth[v, u, None]
    return geo.transform_points(geo.invert_transform(T_cam_target), p_cam), uv, n


def match_edges(grad: np.ndarray, uv: np.ndarray, normals: np.ndarray, search_px: float,
                step: float = 0.5, min_strength: float = 0.01, strong: float = 0.5,
                interpolation: int = cv2.INTER_LINEAR):
    """Strongest image edge along each normal.

    grad: (H, W, 2) from :func:`edge_gradients`.  uv (N, 2), normals (N, 2): contour
    samples.  Along offsets in [-search_px, search_px], the peaks of |grad . n| at least
    ``strong`` times the largest one are candidates and the nearest wins (an interior edge
    of high contrast must not pull a silhouette away), refined to sub-pixel with a parabola.
    ``interpolation``: how the gradient is sampled along the normal.  Linear interpolation
    between pixel centres makes a peak that lies between two of them (any sharp edge) a
    plateau, and the parabola then finds the search's grid, up to a quarter of a pixel off
    the edge; ``cv2.INTER_CUBIC`` finds it to 0.06 px (``labkit register
    --subpixel-edges``).
    Returns edge positions (N, 2) px and a (N,) bool mask of samples that found a peak above
    ``min_strength`` inside the range.
    """
    offsets = np.arange(-search_px, search_px + 1e-9, step)
    pos = uv[:, None, :] + offsets[None, :, None] * normals[:, None, :]
    mx, my = pos[..., 0].astype(np.float32), pos[..., 1].astype(np.float32)
    gx = cv2.remap(grad[..., 0], mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT)
    gy = cv2.remap(grad[..., 1], mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT)
    resp = np.abs(gx * normals[:, None, 0] + gy * normals[:, None, 1]).astype(np.float64)
    peak = np.zeros(resp.shape, bool)
    peak[:, 1:-1] = (resp[:, 1:-1] >= resp[:, :-2]) & (resp[:, 1:-1] >= resp[:, 2:])
    peak &= resp >= np.maximum(strong * resp.max(1, keepdims=True), min_strength)
    k = np.where(peak, np.abs(offsets)[None], np.inf).argmin(1)
    rows = np.arange(len(uv))
    inner = peak[rows, k]
    kc = np.clip(k, 1, len(offsets) - 2)
    a, b, c = resp[rows, kc - 1], resp[rows, kc], resp[rows, kc + 1]
    den = a - 2 * b + c
    frac = np.where(den < -1e-12, 0.5 * (a - c) / np.where(den < -1e-12, den, -1.0), 0.0)
    s = offsets[kc] + np.clip(frac, -0.5, 0.5) * step
    ok = inner
    return uv + s[:, None] * normals, ok


@dataclass
class View:
    """One camera's evidence for the correction.  camera: its intrinsics.  T_view_rgb:
    (4, 4) visible camera -> this camera (identity for the visible one).  T_rgb_target:
    (4, 4) target pose in the visible camera frame at this camera's exposure, before
    correction.  grad: (H, W, 2) from :func:`edge_gradients` of this camera's raw image."""

    camera: Camera
    T_view_rgb: np.ndarray
    T_rgb_target: np.ndarray
    grad: np.ndarray

    def pose(self, x: np.ndarray) -> np.ndarray:
        """(..., 4, 4) camera-from-target of this view under corrections x (..., 6)."""
        return self.T_view_rgb @ apply_correction(x, self.T_rgb_target)


def edge_residuals(x: np.ndarray, view: View, points: np.ndarray, normals: np.ndarray,
                   edges: np.ndarray) -> np.ndarray:
    """(..., N) signed distances (px) along the normal from each matched edge to its
    projected contour point (positive: the image edge lies inside the rendered contour),
    for corrections x (..., 6)."""
    uv = view.camera.project(geo.transform_points(view.pose(x), points))
    return ((uv - edges) * normals).sum(-1)


def forward_difference_jacobian(batch_fun, y: np.ndarray) -> np.ndarray:
    """(M, P) Jacobian of ``batch_fun`` ((K, P) -> (K, M)) at y (P,) by forward differences,
    with scipy's default step for them (sqrt(eps) * max(1, |y|), sign of y), all P + 1
    evaluations in one call: a residual function on a few hundred points costs numpy's
    per-call overhead far more than its arithmetic."""
    h = np.sqrt(np.finfo(np.float64).eps) * np.where(y >= 0, 1.0, -1.0) * np.maximum(
        1.0, np.abs(y))
    h = (y + h) - y  # the step as represented, as scipy takes it
    f = batch_fun(np.vstack([y, y + np.diag(h)]))
    return ((f[1:] - f[0]) / h[:, None]).T


def soft_l1(r: np.ndarray) -> np.ndarray:
    """Residuals whose squares sum to the soft-L1 cost 2 (sqrt(1 + r^2) - 1): robust for the
    edges while the prior, outside this, stays quadratic (scipy's ``loss`` would apply to
    both)."""
    return np.sign(r) * np.sqrt(2.0 * (np.sqrt(1.0 + r * r) - 1.0))


def prior_whitening(t_cam_target: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """(6, 6) W with ``W @ x`` the prior residuals of correction x: attitude in prior_deg,
    translation in prior_mm across and prior_range_mm along the line of sight to the target
    origin ``t_cam_target`` (3,) m."""
    los = t_cam_target / np.linalg.norm(t_cam_target)
    basis = np.linalg.svd(np.eye(3) - np.outer(los, los))[0][:, :2]
    W = np.zeros((6, 6))
    W[:3, :3] = np.eye(3) / np.radians(cfg.prior_deg)
    W[3, 3:] = los / (cfg.prior_range_mm * 1e-3)
    W[4:, 3:] = basis.T / (cfg.prior_mm * 1e-3)
    return W


def refine_pose(views: list[View], render_depth, cfg: RefineConfig) -> dict:
    """Refine one frame.

    views: the cameras (visible first).  render_depth(i, T_cam_target) -> (H, W) depth of
    view i.  Returns x (6,) (zeros when rejected), x_fit (the fitted correction either way),
    accepted (the fit brought the edge distance below ``min_gain`` of what it was), evidence
    (contour points were matched at all), edge_px_before / edge_px_after (median |edge
    distance| px, less each camera's bias, with the widest search) and the edge bias of each
    camera (px).
    """
    scale = [v.camera.K[0, 0] / views[0].camera.K[0, 0] for v in views]
    W = prior_whitening(views[0].T_rgb_target[:3, 3], cfg)

    def evidence(x, search):
        out = []
        for i, v in enumerate(views):
            T = v.pose(x)
            pts, uv, n = contour_samples(render_depth(i, T), v.camera, T, cfg.max_points)
            edges, ok = match_edges(v.grad, uv, n, search * scale[i])
            out.append((v, pts[ok], n[ok], edges[ok]))
        return out

    def distance(x, ev):
        # Each camera's median offset is the edge bias, not a misalignment.
        r = [edge_residuals(x, v, p, n, e) for v, p, n, e in ev if len(p)]
        r = np.concatenate([np.abs(ri - np.median(ri)) for ri in r]) if r else np.zeros(0)
        return float(np.median(r)) if r.size else np.inf

    x_scale = np.array([np.radians(cfg.prior_deg)] * 3 + [cfg.prior_mm * 1e-3] * 3
                       + [cfg.edge_bias_px] * len(views))
    x0 = np.zeros(6)
    widest = cfg.search_mm * 1e-3 * views[0].camera.K[0, 0] / views[0].T_rgb_target[2, 3]
    wider = []
    while widest > cfg.search_px[0]:
        wider.append(widest)
        widest /= 2.0
    searches = wider + list(cfg.search_px)
    before = distance(x0, evidence(x0, searches[0]))
    y = np.zeros(6 + len(views))
    for search in searches:
        ev = evidence(y[:6], search)
        if sum(len(p) for _, p, _, _ in ev) < 12:
            break

        def residuals(y, ev=ev):  # (..., P) unknowns -> (..., M)
            r = np.concatenate([edge_residuals(y[..., :6], v, p, n, e) - y[..., 6 + i, None]
                                for i, (v, p, n, e) in enumerate(ev)], axis=-1)
            return np.concatenate([soft_l1(r / cfg.edge_px), y[..., :6] @ W.T,
                                   y[..., 6:] / cfg.edge_bias_px], axis=-1)

        y = least_squares(residuals, y, jac=lambda y: forward_difference_jacobian(residuals, y),
                          x_scale=x_scale, method="trf").x
    x = y[:6]
    after = distance(x, evidence(x, searches[0]))
    # Any fit lowers the distance a little; a real pose error lowers it a lot.
    accepted = bool(np.isfinite(after) and after < cfg.min_gain * before)
    return {"x": x if accepted else x0, "x_fit": x, "accepted": accepted,
            "evidence": bool(np.isfinite(before)),
            "edge_px_before": before, "edge_px_after": after,
            "edge_bias_px": y[6:].tolist()}


def outline_shift_px(camera: Camera, T_cam_target: np.ndarray, x: np.ndarray,
                     points: np.ndarray) -> float:
    """RMS image motion (px) of model points (M, 3) m, target frame, seen by ``camera`` at
    (4, 4) ``T_cam_target`` when correction x (6,) is applied."""
    before = camera.project(geo.transform_points(T_cam_target, points))
    after = camera.project(geo.transform_points(apply_correction(x, T_cam_target), points))
    return float(np.sqrt(((after - before) ** 2).sum(1).mean()))


def pool_corrections(sampled: np.ndarray, x: np.ndarray, n_frames: int,
                     window: int) -> np.ndarray:
    """Per-frame corrections from those of refined frames.

    sampled: (K,) increasing frame rows that were refined; x: (K, 6) their corrections (zeros
    where the images asked for none), NaN rows where the images gave no evidence.  Running
    median over ``window`` refined frames (NaN ones left out), then linear interpolation to
    rows 0..n_frames-1 (constant beyond the ends).  Returns (n_frames, 6); zeros when no
    refined frame gave evidence.
    """
    ok = np.isfinite(x).all(1)
    out = np.zeros((n_frames, 6))
    if not ok.any():
        return out
    h = max(window, 1) // 2
    rows, xs = sampled[ok], x[ok]
    med = np.stack([np.median(xs[max(0, k - h): k + h + 1], axis=0) for k in range(len(xs))])
    for j in range(6):
        out[:, j] = np.interp(np.arange(n_frames), rows, med[:, j])
    return out


def shrink(x: np.ndarray, camera: Camera, T_cam_target: np.ndarray, points: np.ndarray,
           min_shift_px: float, parts=(slice(0, 3), slice(3, 6))) -> np.ndarray:
    """(6,) correction x with its rotation and its translation each scaled by
    max(0, 1 - min_shift_px / s), s being the outline motion (px, :func:`outline_shift_px`
    of ``points`` seen by ``camera`` at ``T_cam_target``) that part alone causes: soft
    thresholding of what the edges cannot tell.  Separately, because they are seen
    separately: at 3.8 m a 0.25 deg attitude error moves a 1:4 Jason-1's outline by 0.2 px,
    a 12 mm offset by 2.6 px.  ``parts``: the slices of x that may be non-zero."""
    out = np.zeros(6)
    for part in parts:
        xp = np.zeros(6)
        xp[part] = x[part]
        shift = outline_shift_px(camera, T_cam_target, xp, points)
        if shift > min_shift_px:
            out[part] = x[part] * (1.0 - min_shift_px / shift)
    return out


# ---------------------------------------------------------------------------------------------
# A sequence: refined frames in worker processes, then pooling in this one
# ---------------------------------------------------------------------------------------------
_W: dict = {}


def _init(cfg: dict) -> None:
    from labkit.render import Renderer

    cad = cfg["cad"].load()
    renderers = [Renderer(cfg["rgb"]), Renderer(cfg["lwir"])]
    for r in renderers:
        r.add_object("target", cad)
    _W.update(cfg=cfg, renderers=renderers)


def _close() -> None:
    for r in _W.pop("renderers"):
        r.close()


def _refine_frame(task: dict) -> dict:
    cfg, renderers = _W["cfg"], _W["renderers"]
    images = []
    for path, camera, flags in ((task["rgb"], cfg["rgb"], cv2.IMREAD_COLOR),
                                (task["lwir"], cfg["lwir"], cv2.IMREAD_UNCHANGED)):
        img = read_image(path, flags)
        if img.shape[:2] != (camera.height, camera.width):
            raise LabError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, calib.yaml "
                              f"says {camera.width}x{camera.height}")
        images.append(img)
    T_lwir_rgb = cfg["T_lwir_rgb"]
    views = [View(cfg["rgb"], np.eye(4), task["T_rgb"], edge_gradients(images[0])),
             View(cfg["lwir"], T_lwir_rgb, geo.invert_transform(T_lwir_rgb) @ task["T_lwir"],
                  edge_gradients(images[1]))]
    res = refine_pose(views, lambda i, T: renderers[i].render({"target": T}).depth,
                      cfg["config"])
    return {"row": task["row"], **res}


SAMPLE_COLUMNS = ("frame", "accepted", "edge_px_before", "edge_px_after", "wx_rad", "wy_rad",
                  "wz_rad", "vx_m", "vy_m", "vz_m")


@dataclass
class RefinedTrack:
    """T_rgb, T_lwir: (N, 4, 4) refined camera-from-target poses of the visible and thermal
    exposures (rows whose mocap pose is invalid are left as they were); report: what
    changed (see :func:`refine_track`); samples: one row per refined frame, columns
    ``SAMPLE_COLUMNS`` (the fitted correction in rad and m, accepted or not)."""

    T_rgb: np.ndarray
    T_lwir: np.ndarray
    report: dict
    samples: list


def refine_track(seq: Path, frames, poses, poses_lwir, calib, *, cad: CadSpec,
                 config: RefineConfig | None = None, run: RunOptions | None = None
                 ) -> RefinedTrack:
    """Refine one sequence's mocap poses against its raw images.

    frames: its frames.csv table; poses, poses_lwir: its PoseTrack of each camera; calib:
    the RigCalibration.  ``config.samples`` evenly spaced valid frames are refined (both
    cameras), their corrections pooled (:func:`pool_corrections`) and shrunk by
    ``config.min_shift_px`` of outline motion, rotation and translation each
    (:func:`shrink`).  The report gives the refined and accepted frame counts, the median
    edge distance before / after on the accepted frames (px), the frames changed, and the
    pose change (mm, deg: mean, max).
    """
    config, run = config or RefineConfig(), run or RunOptions()
    ok = poses.valid & poses_lwir.valid
    valid = np.flatnonzero(ok)
    sampled = valid[np.unique(np.linspace(0, len(valid) - 1, min(config.samples, len(valid)))
                              .round().astype(int))] if len(valid) else valid
    tasks = [{"row": int(r), "rgb": str(seq / frames.rgb_file[r]),
              "lwir": str(seq / frames.lwir_file[r]), "T_rgb": poses.T_ct[r],
              "T_lwir": poses_lwir.T_ct[r]} for r in sampled]
    cfg = {"rgb": calib.rgb, "lwir": calib.lwir, "T_lwir_rgb": calib.T_lwir_rgb,
           "cad": cad, "config": config}
    results = run_frames(_init, _refine_frame, tasks, cfg, run.workers, f"refine {seq.name}",
                         progress=run.progress, close=_close)
    x = np.array([r["x"] if r["evidence"] else np.full(6, np.nan) for r in results]
                 ).reshape(-1, 6)
    pooled = pool_corrections(sampled, x, len(poses), config.window)
    mesh = cad.load().mesh
    points = mesh.vertices[np.linspace(0, len(mesh.vertices) - 1, 200).round().astype(int)]
    T_rgb, T_lwir = poses.T_ct.copy(), poses_lwir.T_ct.copy()
    R_inv = geo.invert_transform(calib.T_lwir_rgb)
    changed = []
    parts = (slice(0, 3), slice(3, 6)) if config.apply_rotation else (slice(3, 6),)
    for r in valid:
        xr = shrink(pooled[r], calib.rgb, poses.T_ct[r], points, config.min_shift_px, parts)
        if xr.any():
            changed.append(r)
            T_rgb[r] = apply_correction(xr, poses.T_ct[r])
            T_lwir[r] = calib.T_lwir_rgb @ apply_correction(xr, R_inv @ poses_lwir.T_ct[r])
    dt, dr = transform_errors(T_rgb[valid], poses.T_ct[valid])
    acc = [r for r in results if r["accepted"]]
    report = {
        "refined_frames": len(results), "accepted_frames": len(acc),
        "edge_px_before_median": float(np.median([r["edge_px_before"] for r in acc]))
        if acc else None,
        "edge_px_after_median": float(np.median([r["edge_px_after"] for r in acc]))
        if acc else None,
        "changed_frames": len(changed), "valid_frames": int(len(valid)),
        "pose_change_mm_mean": float(dt.mean()) if len(dt) else 0.0,
        "pose_change_mm_max": float(dt.max()) if len(dt) else 0.0,
        "pose_change_deg_mean": float(dr.mean()) if len(dr) else 0.0,
        "pose_change_deg_max": float(dr.max()) if len(dr) else 0.0,
        "config": asdict(config)}
    rows = [[int(frames.frame[r["row"]]), int(r["accepted"]), r["edge_px_before"],
             r["edge_px_after"], *r["x_fit"]] for r in results]
    return RefinedTrack(T_rgb, T_lwir, report, rows)
