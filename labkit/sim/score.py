"""``labkit score``: compare whatever products a dataset has against its truth/.

Pure comparison functions plus one table builder.  Keys are stable (scripts depend on them);
a missing product gives None (JSON null), never an error.  Lengths mm, angles deg, times ms.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.dataset import read_calib, read_poses
from labkit.core.errors import LabError
from labkit.core.fileio import read_image
from labkit.core.options import StepReport


def camera_errors(est: Camera, true: Camera) -> dict[str, float]:
    """focal_err_pct (mean of fx, fy), pp_err_px, dist_err_px: the largest displacement over
    the image between the estimated and the true distortion (both applied with the true K to
    the true undistorted rays of a pixel grid)."""
    focal = 100 * np.mean(np.abs(np.diag(est.K)[:2] / np.diag(true.K)[:2] - 1))
    pp = float(np.linalg.norm(est.K[:2, 2] - true.K[:2, 2]))
    u, v = np.meshgrid(np.linspace(0, true.width - 1, 40), np.linspace(0, true.height - 1, 30))
    rays = true.undistort_pixels(np.stack([u.ravel(), v.ravel()], -1))
    p = np.column_stack([rays, np.ones(len(rays))])
    d = geo.project_points(p, true.K, est.dist) - geo.project_points(p, true.K, true.dist)
    return {"focal_err_pct": float(focal), "pp_err_px": pp,
            "dist_err_px": float(np.linalg.norm(d, axis=1).max())}


def transform_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error mm, rotation error deg) between (..., 4, 4) transforms."""
    dt = np.linalg.norm(T_est[..., :3, 3] - T_true[..., :3, 3], axis=-1) * 1000
    R = np.swapaxes(T_est[..., :3, :3], -1, -2) @ T_true[..., :3, :3]
    return dt, np.degrees(geo.rotation_angle(R))


def align_errors(dataset: Path, seq: str, truth) -> dict:
    """Thermal sampling positions chosen by ``labkit align`` at sampled target pixels against
    the true correspondences (truth depth and poses), in thermal pixels; pixels whose true
    correspondence falls outside the thermal image (close up, the visible camera sees more
    of the target) have none and are left out."""
    samples_path = dataset / seq / "lwir_aligned" / "samples.npy"
    if not samples_path.is_file():
        return {"err_px_median": None, "err_px_p95": None}
    samples = np.load(samples_path)
    p_rgb_true = read_poses(dataset / "truth" / seq / "poses.csv")
    p_lwir_true = read_poses(dataset / "truth" / seq / "poses_lwir.csv")
    index = {int(f): i for i, f in enumerate(p_rgb_true.frame)}
    rays = truth.rgb.pixel_rays()
    errs = []
    for f in np.unique(samples[:, 0]).astype(int):
        sm = samples[samples[:, 0] == f]
        depth = read_image(dataset / "truth" / seq / "depth" / f"{f:06d}.png").astype(float) * 1e-4
        u, v = sm[:, 1].astype(int), sm[:, 2].astype(int)
        z = depth[v, u]
        ok = z > 0
        i = index[f]
        T = p_lwir_true.T_ct[i] @ geo.invert_transform(p_rgb_true.T_ct[i])
        p_lwir = geo.transform_points(T, rays[v[ok], u[ok]] * z[ok, None])
        uv_true = truth.lwir.project(p_lwir)
        seen = (p_lwir[:, 2] > 0) & (uv_true >= 0).all(1) & \
            (uv_true < [truth.lwir.width, truth.lwir.height]).all(1)
        errs.append(np.linalg.norm(sm[ok, 3:5][seen] - uv_true[seen], axis=1))
    e = np.concatenate(errs) if errs else np.zeros(0)
    if e.size == 0:
        return {"err_px_median": None, "err_px_p95": None}
    return {"err_px_median": float(np.median(e)), "err_px_p95": float(np.percentile(e, 95))}


# The central 90 % of the spreads an honest sigma gives (honest_spread_band).
SPREAD_BAND_KEYS = ("normalised_error_spread_pos_p05", "normalised_error_spread_pos_p95",
                    "normalised_error_spread_att_p05", "normalised_error_spread_att_p95")


def _scored_rows(est, sigma) -> np.ndarray:
    """(N,) bool: the frames valid and with a stated sigma, which the spreads are over."""
    sig_p = sigma[["sigma_x_mm", "sigma_y_mm", "sigma_z_mm"]].to_numpy()
    sig_a = sigma["sigma_att_deg"].to_numpy()
    return est.valid & np.isfinite(sig_p).all(1) & (sig_p > 0).all(1) & (sig_a > 0)


def normalised_error_spread(est, true, sigma) -> tuple[float, float] | tuple[None, None]:
    """(position, attitude) RMS of the errors divided by their stated 1-sigma, over the
    camera axes and the frames both valid and with a sigma: about 1 when the uncertainty
    is honest, below 1 when it is pessimistic, above when it is optimistic.  est, true:
    PoseTrack; sigma: the poses_sigma.csv table (mm, deg)."""
    sig_p = sigma[["sigma_x_mm", "sigma_y_mm", "sigma_z_mm"]].to_numpy() / 1000
    sig_a = np.radians(sigma["sigma_att_deg"].to_numpy())
    ok = _scored_rows(est, sigma)
    if not ok.any():
        return None, None
    e_p = (est.T_ct[ok, :3, 3] - true.T_ct[ok, :3, 3]) / sig_p[ok]
    e_a = geo.matrix_to_axis_angle(est.T_ct[ok, :3, :3] @ np.swapaxes(true.T_ct[ok, :3, :3],
                                                                       1, 2)) / sig_a[ok, None]
    return float(np.sqrt(np.mean(e_p**2))), float(np.sqrt(np.mean(e_a**2)))


def honest_spread_band(sigma, probability: float = 0.9, draws: int = 2000, seed: int = 0
                       ) -> tuple[float, float, float, float]:
    """(position low, high, attitude low, high): the central ``probability`` interval of
    :func:`normalised_error_spread` that an honest sigma gives on one sequence.  sigma: its
    poses_sigma.csv rows (the frames scored; per-source columns, mm and deg).  Most sources
    are one error for the whole capture (``uncertainty.PER_FRAME_SOURCES`` are not), so
    the spread is not near 1 but one draw: with a single such source it is chi with 3
    degrees of freedom over sqrt(3), 0.34-1.62 at 90 %.  Drawn (Monte Carlo, ``draws``,
    fixed ``seed``): each capture-wide source one standard normal per camera axis, shared
    by every frame, weighted by its share of that frame's sigma (exact where a source's
    sigma is the same on the three axes, as a constant error turning with the target
    keeps its length); each per-frame source independent per frame and axis."""
    from labkit.mocap.uncertainty import AXES, PER_FRAME_SOURCES, SOURCES

    rng = np.random.default_rng(seed)
    tail = (1 - probability) / 2
    out = []
    for total, source_columns in (
            ([f"sigma_{a}_mm" for a in AXES], lambda s: [f"{s}_{a}_mm" for a in AXES]),
            (["sigma_att_deg"] * 3, lambda s: [f"{s}_att_deg"] * 3)):
        sig = sigma[total].to_numpy(float)  # (N, 3)
        share = {s: sigma[source_columns(s)].to_numpy(float) / sig for s in SOURCES}
        shared = np.stack([share[s] for s in SOURCES if s not in PER_FRAME_SOURCES])  # (K, N, 3)
        own = np.sqrt(sum(share[s] ** 2 for s in PER_FRAME_SOURCES))  # (N, 3)
        shared, own = shared.astype(np.float32), own.astype(np.float32)
        spreads = []
        for chunk in np.array_split(np.arange(draws), max(1, draws // 250)):
            z = rng.standard_normal((len(chunk), shared.shape[0], 3), dtype=np.float32)
            e = np.einsum("knd,bkd->bnd", shared, z) + own * rng.standard_normal(
                (len(chunk), *own.shape), dtype=np.float32)
            spreads.append(np.sqrt(np.mean(e ** 2, axis=(1, 2))))
        out += list(np.quantile(np.concatenate(spreads), [tail, 1 - tail]))
    return tuple(float(v) for v in out)


def body_cad_normalised_errors(T_est: np.ndarray, T_true: np.ndarray, cov: np.ndarray
                               ) -> tuple[float, float]:
    """(position, attitude) normalised error of one T_body_cad (4, 4) against the truth's:
    sqrt(e^T C^-1 e / 3) for each half of the error e = (omega, v) of T_true = T_est Exp(e),
    CAD frame, with cov (6, 6) the stated covariance of that e (ingest's marker fit or
    register's).  About 1 on average over captures when the covariance is honest; one
    capture is one draw (of a chi distribution with 3 degrees of freedom, over sqrt(3)).
    """
    D = geo.invert_transform(T_est) @ T_true
    e_att, e_pos = geo.matrix_to_axis_angle(D[:3, :3]), D[:3, 3]
    att = e_att @ np.linalg.solve(cov[:3, :3], e_att) / 3
    pos = e_pos @ np.linalg.solve(cov[3:, 3:], e_pos) / 3
    return float(np.sqrt(pos)), float(np.sqrt(att))


def _stated_body_cad_covariance(dataset: Path, T_body_cad: np.ndarray) -> np.ndarray | None:
    """The covariance the step that wrote calib.yaml's T_body_cad stated for it: labkit
    register's when its report has that transform, else labkit ingest's marker fit."""
    for name, cov_key in (("register_report.json", "covariance_T_body_cad"),
                          ("ingest_report.json", "T_body_cad_covariance")):
        path = dataset / name
        if not path.is_file():
            continue
        report = json.loads(path.read_text())
        if "T_body_cad" in report and cov_key in report and \
                np.allclose(np.array(report["T_body_cad"]), T_body_cad, atol=1e-9):
            return np.array(report[cov_key])
    return None


def _pose_errors(est_path: Path, true_path: Path) -> dict:
    """Translation (mm) and rotation (deg) error statistics of a poses.csv against the
    truth's, over its valid rows, and the normalised error spreads when the stated
    uncertainty (poses_sigma.csv beside it) is there; None values when the file does not
    exist."""
    row = dict.fromkeys(("trans_err_mm_mean", "trans_err_mm_median", "trans_err_mm_max",
                         "rot_err_deg_mean", "rot_err_deg_median", "rot_err_deg_max",
                         "invalid_frames", "normalised_error_spread_pos",
                         "normalised_error_spread_att", *SPREAD_BAND_KEYS))
    if not est_path.is_file():
        return row
    est_p, true_p = read_poses(est_path), read_poses(true_path)
    if len(est_p) != len(true_p):
        raise LabError(f"{est_path}: {len(est_p)} rows, truth has {len(true_p)}")
    ok = est_p.valid
    dt, dr = transform_errors(est_p.T_ct[ok], true_p.T_ct[ok])
    if ok.any():
        row.update(trans_err_mm_mean=float(dt.mean()), trans_err_mm_median=float(np.median(dt)),
                   trans_err_mm_max=float(dt.max()), rot_err_deg_mean=float(dr.mean()),
                   rot_err_deg_median=float(np.median(dr)), rot_err_deg_max=float(dr.max()))
    row["invalid_frames"] = int((~ok).sum())
    sigma_path = est_path.with_name(est_path.stem + "_sigma.csv")
    if sigma_path.is_file():
        from labkit.mocap.uncertainty import read_sigma

        sigma = read_sigma(sigma_path)
        pos, att = normalised_error_spread(est_p, true_p, sigma)
        row.update(normalised_error_spread_pos=pos, normalised_error_spread_att=att)
        scored = _scored_rows(est_p, sigma)
        if scored.any():
            row.update(zip(SPREAD_BAND_KEYS, honest_spread_band(sigma[scored]), strict=True))
    return row


def score(dataset: str | Path) -> ScoreReport:
    """Every score row, nested by product (None where the product is missing)."""
    dataset = Path(dataset)
    truth_dir = dataset / "truth"
    if not (truth_dir / "calib.yaml").is_file():
        raise LabError(f"{dataset}: no truth/calib.yaml; `labkit score` needs a simulated "
                          "dataset (labkit synth)")
    truth = read_calib(truth_dir / "calib.yaml")
    cam_keys = ("focal_err_pct", "pp_err_px", "dist_err_px", "rms_px")
    out: dict = {"calib": {m: dict.fromkeys(cam_keys) for m in ("rgb", "lwir")},
                 "sync": {"time_offset_err_ms": None, "time_drift_err_ppm": None},
                 "handeye": dict.fromkeys(("rig_cam_trans_err_mm", "rig_cam_rot_err_deg",
                                           "body_cad_trans_err_mm", "body_cad_rot_err_deg",
                                           "bb_board_trans_err_mm", "bb_board_rot_err_deg",
                                           "body_cad_normalised_error_pos",
                                           "body_cad_normalised_error_att")),
                 "poses": {}, "poses_lwir": {}, "masks": {}, "align": {}}
    out["calib"]["stereo"] = {"rot_err_deg": None, "trans_err_mm": None}
    if (dataset / "calib.yaml").is_file():
        est = read_calib(dataset / "calib.yaml")
        for m in ("rgb", "lwir"):
            out["calib"][m].update(camera_errors(est.camera(m), truth.camera(m)))
            out["calib"][m]["rms_px"] = est.extras.get(f"{m}_rms_px")
        dt, dr = transform_errors(est.T_lwir_rgb, truth.T_lwir_rgb)
        out["calib"]["stereo"] = {"rot_err_deg": float(dr), "trans_err_mm": float(dt)}
        if est.time_offset is not None:
            out["sync"]["time_offset_err_ms"] = abs(est.time_offset - truth.time_offset) * 1e3
        if est.time_drift is not None:
            out["sync"]["time_drift_err_ppm"] = abs(est.time_drift
                                                    - (truth.time_drift or 0.0)) * 1e6
        for key, attr in (("rig_cam", "T_rig_cam"), ("body_cad", "T_body_cad")):
            if getattr(est, attr) is not None:
                dt, dr = transform_errors(getattr(est, attr), getattr(truth, attr))
                out["handeye"][f"{key}_trans_err_mm"] = float(dt)
                out["handeye"][f"{key}_rot_err_deg"] = float(dr)
        cov = None if est.T_body_cad is None or truth.T_body_cad is None else \
            _stated_body_cad_covariance(dataset, est.T_body_cad)
        if cov is not None:
            pos, att = body_cad_normalised_errors(est.T_body_cad, truth.T_body_cad, cov)
            out["handeye"]["body_cad_normalised_error_pos"] = pos
            out["handeye"]["body_cad_normalised_error_att"] = att
    lab_truth, ingest_report = truth_dir / "lab.json", dataset / "ingest_report.json"
    if lab_truth.is_file() and ingest_report.is_file():
        est_bb = json.loads(ingest_report.read_text()).get("T_bb_board")
        if est_bb is not None:
            dt, dr = transform_errors(np.array(est_bb),
                                      np.array(json.loads(lab_truth.read_text())["T_bb_board"]))
            out["handeye"]["bb_board_trans_err_mm"] = float(dt)
            out["handeye"]["bb_board_rot_err_deg"] = float(dr)
    truth_seqs = sorted(p.name for p in truth_dir.iterdir()
                        if p.name != "calib" and (p / "poses.csv").is_file())
    for seq in truth_seqs:
        out["poses"][seq] = _pose_errors(dataset / seq / "poses.csv",
                                         truth_dir / seq / "poses.csv")
        out["poses_lwir"][seq] = _pose_errors(dataset / seq / "poses_lwir.csv",
                                              truth_dir / seq / "poses_lwir.csv")
        if (dataset / seq / "poses_refined.csv").is_file():
            out.setdefault("poses_refined", {})[seq] = _pose_errors(
                dataset / seq / "poses_refined.csv", truth_dir / seq / "poses.csv")
        iou = []
        for f in sorted((dataset / seq / "mask").glob("*.png")):
            t = read_image(truth_dir / seq / "mask" / f.name) > 0
            e = read_image(f) > 0
            iou.append((t & e).sum() / max((t | e).sum(), 1))
        out["masks"][seq] = ({"iou_mean": float(np.mean(iou)), "iou_min": float(np.min(iou))}
                             if iou else {"iou_mean": None, "iou_min": None})
        out["align"][seq] = align_errors(dataset, seq, truth)
    return ScoreReport(out, dataset)


class ScoreReport(StepReport):
    """The scores, nested by product: calib (rgb, lwir, stereo), sync, handeye, poses (and
    poses_refined), poses_lwir, masks, align.  ``summary()`` is the Markdown table ``labkit score``
    prints."""

    def summary(self) -> str:
        return format_table(self.content)


def format_table(result: dict) -> str:
    """The score as a Markdown table: one row per leaf key."""
    lines = ["| product | value |", "|---|---|"]

    def walk(prefix, node):
        for k, v in node.items():
            key = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                walk(key, v)
            else:
                val = "missing" if v is None else (f"{v:.4g}" if isinstance(v, float) else v)
                lines.append(f"| {key} | {val} |")

    walk("", result)
    return "\n".join(lines)
