"""labkit align and labkit mask against the simulator's truth."""

import json
import shutil

import cv2
import numpy as np
import pytest

from labkit.core import geometry as geo
from labkit.core.dataset import read_calib, read_poses
from labkit.core.options import RunOptions
from labkit.imaging.align import (
    AlignOptions,
    align_dataset,
    depth_points,
    maps_from_points,
    plane_points,
)
from labkit.imaging.mask import MaskOptions, mask_dataset
from labkit.imaging.refine import RefineConfig
from labkit.sim.score import score
from tests.conftest import run_cli, with_truth_products

QUIET = RunOptions(progress=False)


def test_align_and_mask_with_truth_poses(mini_masked):
    ds = mini_masked
    for seq in ("00", "01", "02", "03"):
        assert json.loads((ds / seq / "align_report.json").read_text())["mode"] == "depth"
    report = json.loads((ds / "mask_report.json").read_text())
    s = score(ds)
    for seq in ("00", "01", "02", "03"):
        assert s["align"][seq]["err_px_median"] <= 0.5
        assert s["align"][seq]["err_px_p95"] <= 1.5
        # The CAD is not the mock-up ('typical' realism: 0.2 % in scale, parts 1 mm off).
        assert s["masks"][seq]["iou_mean"] >= 0.98
    img = cv2.imread(str(ds / "03" / "masked" / "lwir" / "000000.png"),
                     cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(ds / "03" / "mask" / "000000.png"), 0) > 0
    # The background is the coldest the thermal camera saw: at most 0.1 % of the aligned
    # pixels it covered (non-zero) are colder, and the target is warmer.
    level = json.loads((ds / "03" / "masked" / "background.json").read_text())["lwir"]
    assert level == report["00"]["cold_space_level"] == report["03"]["cold_space_level"]
    aligned = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
               for f in sorted((ds / "03" / "lwir_aligned").glob("*.png"))[::7]]
    covered = np.concatenate([a[a > 0] for a in aligned])
    assert level > 1000 and np.mean(covered < level) <= 0.001
    assert img.dtype == np.uint16 and (img[~mask] == level).all() and img[mask].min() > level
    assert (ds / "reports" / "mask" / "03.png").is_file()
    assert (ds / "reports" / "align" / "03.png").is_file()
    assert (ds / "03" / "mask" / "skipped.csv").read_text().startswith("frame,reason")


def test_depth_mode_beats_plane_at_close_range(mini):
    """Sequence 01 is at 1.1 m: a plane at the target's range misplaces the arrays and the
    instruments, the per-pixel depth does not (truth correspondences as reference)."""
    truth = read_calib(mini / "truth" / "calib.yaml")
    p_rgb = read_poses(mini / "truth" / "01" / "poses.csv")
    p_lwir = read_poses(mini / "truth" / "01" / "poses_lwir.csv")
    rays = truth.rgb.pixel_rays()
    errs = {"depth": [], "plane": []}
    for i in (0, 20, 39):
        depth = cv2.imread(str(mini / "truth" / "01" / "depth" / f"{i:06d}.png"),
                           cv2.IMREAD_UNCHANGED).astype(float) * 1e-4
        on = depth > 0
        T = p_lwir.T_ct[i] @ geo.invert_transform(p_rgb.T_ct[i])
        true_uv = truth.lwir.project(geo.transform_points(T, rays[on] * depth[on, None]))
        for mode, pts in (("depth", depth_points(rays, depth, p_rgb.T_ct[i], p_lwir.T_ct[i],
                                                 truth.T_lwir_rgb)),
                          ("plane", plane_points(rays, truth.T_lwir_rgb, p_rgb.T_ct[i][2, 3]))):
            mx, my = maps_from_points(pts, truth.lwir)
            errs[mode].append(np.hypot(mx[on] - true_uv[:, 0], my[on] - true_uv[:, 1]))
    d, p = np.concatenate(errs["depth"]), np.concatenate(errs["plane"])
    assert np.median(d) < 0.05 and np.median(p) > 5 * np.median(d)


def test_bad_input(mini_copy):
    r = run_cli(["labkit.apps.cli", "mask", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "labkit calibrate" in r.stderr  # no calib.yaml yet
    with_truth_products(mini_copy)
    r = run_cli(["labkit.apps.cli", "mask", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "labkit align" in r.stderr
    (mini_copy / "03" / "poses.csv").unlink()
    r = run_cli(["labkit.apps.cli", "align", "--data", str(mini_copy), "--seq", "03", "-q",
                 "--mode", "depth"])
    assert r.returncode == 2 and "labkit ingest" in r.stderr
    assert not (mini_copy / "03" / "lwir_aligned").exists()
    r = run_cli(["labkit.apps.cli", "align", "--data", str(mini_copy), "--seq", "01", "-q"])
    assert r.returncode == 0, r.stderr
    r = run_cli(["labkit.apps.cli", "mask", "--data", str(mini_copy), "--seq", "01", "-q",
                 "--cad-units", "mm"])
    assert r.returncode == 2 and "never overlaps" in r.stderr and "Traceback" not in r.stderr
    assert not (mini_copy / "01" / "mask").exists()


@pytest.mark.parametrize("mode", ["plane", "infinity"])
def test_plane_and_infinity_modes_need_no_poses(mini_copy, mode):
    shutil.copy(mini_copy / "truth" / "calib.yaml", mini_copy / "calib.yaml")
    rep = align_dataset(mini_copy, options=AlignOptions(mode=mode, distance=3.8),
                        run=RunOptions(seqs=["00"], progress=False))
    assert rep["00"]["mode"] == mode
    assert len(list((mini_copy / "00" / "lwir_aligned").glob("*.png"))) == 40


def _offset_poses(ds, x, seqs):
    """Apply one 6-DoF correction x (rad, m; visible camera frame) to the poses of both
    cameras: a mocap error the way a hand-eye or T_body_cad error makes it."""
    from labkit.core.dataset import write_poses
    from labkit.imaging.refine import apply_correction

    calib = read_calib(ds / "calib.yaml")
    rgb_from_lwir = geo.invert_transform(calib.T_lwir_rgb)
    for s in seqs:
        p, pl = read_poses(ds / s / "poses.csv"), read_poses(ds / s / "poses_lwir.csv")
        p.T_ct[p.valid] = apply_correction(x, p.T_ct[p.valid])
        pl.T_ct[pl.valid] = calib.T_lwir_rgb @ apply_correction(
            x, rgb_from_lwir @ pl.T_ct[pl.valid])
        write_poses(ds / s / "poses.csv", p)
        write_poses(ds / s / "poses_lwir.csv", pl)


def test_refine_undoes_a_mocap_offset_and_leaves_true_poses_alone(mini_masked, tmp_path):
    seqs = ["00", "01"]  # 3.8 m and 1.1 m
    ds = shutil.copytree(mini_masked, tmp_path / "CITY")  # aligned on truth poses
    # Every fourth frame refined on the true poses, every second on the offset ones (the
    # CLI run below refines them all): fewer renders.
    quarter = MaskOptions(refine=True, refine_config=RefineConfig(samples=10))
    half = MaskOptions(refine=True, refine_config=RefineConfig(samples=20))
    rep = mask_dataset(ds, options=quarter, run=RunOptions(seqs=seqs, progress=False))
    s = score(ds)
    for seq in seqs:  # true poses: the images show no error, so nothing moves
        assert rep[seq]["refine"]["refined_frames"] == min(10, rep[seq]["masked"])
        assert s["poses_refined"][seq]["trans_err_mm_mean"] < 0.3
        assert s["poses_refined"][seq]["rot_err_deg_mean"] < 0.01
    _offset_poses(ds, np.r_[np.radians([0.15, -0.2, 0.0]), [0.0096, 0.0072, 0.0]], seqs)
    mask_dataset(ds, run=RunOptions(seqs=seqs, progress=False))
    before = score(ds)
    r = run_cli(["labkit.apps.cli", "mask", "--data", str(ds), "--seq", "01", "--refine",
                 "-q"])
    assert r.returncode == 0, r.stderr
    assert "01: refine accepted" in r.stdout
    assert (ds / "01" / "poses_refined_lwir.csv").is_file()
    assert (ds / "01" / "mask" / "refine.csv").read_text().startswith("frame,accepted")
    mask_dataset(ds, options=half, run=RunOptions(seqs=["00"], progress=False))
    after = score(ds)
    for seq in seqs:
        b, a = before["poses"][seq], after["poses_refined"][seq]
        assert b["trans_err_mm_mean"] > 11.0
        assert a["trans_err_mm_mean"] < 0.5 * b["trans_err_mm_mean"]
        assert a["rot_err_deg_mean"] <= b["rot_err_deg_mean"] + 0.005
        assert after["masks"][seq]["iou_mean"] > before["masks"][seq]["iou_mean"] + 0.02


def test_pooling_and_shrinking_of_corrections():
    from labkit.core.camera import Camera
    from labkit.imaging.refine import outline_shift_px, pool_corrections, shrink

    x = np.zeros((7, 6))
    x[:, 3] = 0.01
    x[3, 3] = 0.5  # one wild frame: the median ignores it
    x[5] = np.nan  # rejected frame
    pooled = pool_corrections(np.arange(0, 14, 2), x, 14, 5)
    np.testing.assert_allclose(pooled[:, 3], 0.01)
    assert not pool_corrections(np.arange(3), np.full((3, 6), np.nan), 5, 3).any()
    cam = Camera(744, 490, np.array([[800.0, 0, 372], [0, 800, 245], [0, 0, 1]]))
    T = geo.make_transform(np.eye(3), np.array([0.0, 0.0, 4.0]))
    points = np.random.default_rng(0).uniform(-0.3, 0.3, (200, 3))
    v = np.r_[0, 0, 0, 0.010, 0, 0]  # 10 mm across the line of sight at 4 m: 2 px
    assert outline_shift_px(cam, T, v, points) == pytest.approx(2.0, rel=0.05)
    np.testing.assert_allclose(shrink(v, cam, T, points, 0.5), v * (1 - 0.5 / 2.0), rtol=0.05)
    tiny = np.r_[np.radians(0.1), 0, 0, 0.010, 0, 0]  # the rotation moves the outline 0.1 px
    out = shrink(tiny, cam, T, points, 0.5)
    assert (out[:3] == 0).all() and out[3] > 0


def test_the_batched_jacobian_is_the_derivative():
    """forward_difference_jacobian against the analytic Jacobian of a small nonlinear
    function, and exact (to rounding) for an affine one."""
    from labkit.imaging.refine import forward_difference_jacobian

    def f(Y):  # (K, 2) -> (K, 3)
        return np.stack([np.sin(Y[:, 0]) * Y[:, 1], Y[:, 1] ** 2, np.exp(Y[:, 0])], 1)

    y = np.array([0.3, -1.7])
    J = np.array([[np.cos(y[0]) * y[1], np.sin(y[0])], [0.0, 2 * y[1]], [np.exp(y[0]), 0.0]])
    np.testing.assert_allclose(forward_difference_jacobian(f, y), J, atol=1e-6)
    A = np.random.default_rng(1).normal(size=(5, 4))
    np.testing.assert_allclose(forward_difference_jacobian(lambda Y: Y @ A.T + 2.0,
                                                           np.full(4, 1e-3)), A, atol=1e-6)
