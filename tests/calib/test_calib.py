"""Calibration: real OpenCV sample images, the simulator's truth, and bad input."""

import glob
import json

import cv2
import numpy as np
import pytest
import yaml

from calib import CalibError
from calib.detect import detect
from calib.pipeline import calibrate_dataset, calibrate_generic
from calib.targets import parse_target, read_board_yaml
from labkit.core.camera import Camera
from labkit.core.dataset import read_calib
from labkit.core.errors import LabError
from labkit.core.options import RunOptions
from labkit.sim.score import score
from tests.conftest import TEST_DATA, run_cli

STEREO = TEST_DATA / "opencv_stereo"


def test_target_specs():
    t = parse_target("chessboard:9x6:0.025")
    assert (t.cols, t.rows, t.size) == (9, 6, 0.025)
    obj = t.object_points()
    assert obj.shape == (54, 3) and obj[1, 0] == pytest.approx(0.025) and obj[9, 1] > 0
    a = parse_target("acircles:4x11:0.04").object_points()
    assert a.shape == (44, 3) and a[4, 0] == pytest.approx(0.04)  # second row offset
    c = parse_target("charuco:5x7:0.04:0.03:DICT_4X4_50")
    assert c.object_points().shape == (24, 3)
    for bad in ("chessboard:9x6", "box:9x6:1", "chessboard:9y6:1", "chessboard:1x6:1",
                "charuco:5x7:0.04:0.05:DICT_4X4_50", "chessboard:9x6:-1"):
        with pytest.raises(CalibError):
            parse_target(bad)


def _plain_opencv_rms(pattern: str) -> float:
    """Calibration RMS as OpenCV's own sample computes it (classic detector + cornerSubPix)."""
    obj = parse_target("chessboard:9x6:1.0").object_points()
    objs, imgs = [], []
    for f in sorted(glob.glob(pattern)):
        g = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(g, (9, 6))
        assert ok
        c = cv2.cornerSubPix(g, c, (11, 11), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        objs.append(obj)
        imgs.append(c)
    return cv2.calibrateCamera(objs, imgs, (640, 480), None, None)[0]


def test_real_opencv_stereo_pairs(tmp_path):
    out = tmp_path / "calib.yaml"
    report = calibrate_generic(str(STEREO / "left*.jpg"), "chessboard:9x6:1.0", out,
                               cam1=str(STEREO / "right*.jpg"), run=RunOptions(progress=False))
    for cam, side in (("rgb", "left"), ("lwir", "right")):
        det = report[cam]["detection"]
        assert len(det) == 13 and all(v == "raw" for v in det.values())
        # Our corners (findChessboardCornersSB) fit at least as well as OpenCV's sample.
        assert report[cam]["rms_px"] <= _plain_opencv_rms(str(STEREO / f"{side}*.jpg")) + 0.05
    assert len(report["stereo"]["views"]) == 13
    assert report["stereo"]["baseline"] == pytest.approx(3.35, abs=0.05)
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("rgb").getNode("K").mat().shape == (3, 3)
    assert np.linalg.norm(fs.getNode("stereo").getNode("t_lwir_rgb").mat()) == \
        pytest.approx(3.35, abs=0.05)
    # The dataset tools read it; the pairs came by the numbers in the names (left01 with
    # right01, ...), and the Kalibr / ROS exports work in generic mode too.
    assert read_calib(out).rgb.width == 640
    r = run_cli(["labkit.apps.cli", "calibrate", "--cam0", str(STEREO / "left*.jpg"), "--cam1",
                 str(STEREO / "right*.jpg"), "--target", "chessboard:9x6:1.0", "--out",
                 str(tmp_path / "pair.yaml"), "--export", "ros", "-q"])
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rgb_camera_info.yaml").is_file()


def test_one_camera_generic_mode_and_corrupt_images(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for f in sorted(STEREO.glob("left*.jpg")):
        (imgs / f.name).write_bytes(f.read_bytes())
    (imgs / "left99.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "left.yaml"
    r = run_cli(["labkit.apps.cli", "calibrate", "--cam0", str(imgs / "*.jpg"), "--target",
                 "chessboard:9x6:1.0", "--out", str(out), "-q"])
    assert r.returncode == 0, r.stderr
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("camera_matrix").mat()[0, 0] > 0
    report = json.loads((tmp_path / "left_report.json").read_text())
    assert report["cam0"]["detection"]["left99.jpg"].startswith("unreadable")


def test_too_few_views_is_an_error_and_writes_nothing(tmp_path):
    out = tmp_path / "x.yaml"
    r = run_cli(["labkit.apps.cli", "calibrate", "--cam0", str(STEREO / "left0[1-3].jpg"),
                 "--target", "chessboard:9x6:1.0", "--out", str(out), "-q"])
    assert r.returncode == 2 and "usable views" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()
    r = run_cli(["labkit.apps.cli", "calibrate", "--cam0", str(tmp_path / "*.png"), "--target",
                 "chessboard:9x6:1.0", "--out", str(out)])
    assert r.returncode == 2 and "no files match" in r.stderr


def test_canonical_order_survives_a_half_turn():
    img = cv2.imread(str(STEREO / "left01.jpg"))
    t = parse_target("chessboard:9x6:1.0")
    a = detect(img, t).corners
    b = detect(cv2.rotate(img, cv2.ROTATE_180), t).corners
    h, w = img.shape[:2]
    b_back = np.column_stack([w - 1 - b[:, 0], h - 1 - b[:, 1]])
    np.testing.assert_allclose(b_back, a, atol=0.5)


def test_stray_chessboard_corners_are_found_and_repaired():
    """A corner moved into a square (the classic detector's stray on boards that fill the
    image) is flagged by grid_outliers and refined back onto the corner by
    repair_chessboard_corners; a real OpenCV sample image and its cv2 corners."""
    from calib.detect import _subpix, grid_outliers, repair_chessboard_corners, to_uint8

    gray = to_uint8(cv2.imread(str(STEREO / "left01.jpg")))
    t = parse_target("chessboard:9x6:1.0")
    ok, ref = cv2.findChessboardCorners(gray, t.pattern_size)
    ref = _subpix(gray, ref, 5)
    assert not grid_outliers(ref, t)[0].any()
    moved = ref.copy()
    step = np.linalg.norm(ref[1] - ref[0])
    moved[[0, 22, 23]] += 0.5 * step  # into the squares, two of them neighbours
    bad, _ = grid_outliers(moved, t)
    assert set(np.flatnonzero(bad)) == {0, 22, 23}
    repaired = repair_chessboard_corners(gray, moved, t, 5)
    np.testing.assert_allclose(repaired, ref, atol=0.05)
    # A stray whose neighbours place it off the image is not refined (cv2 would raise).
    shifted = ref - ref[0] + [-0.4 * step, 60.0]
    shifted[0] += [0.6 * step, 0.0]
    assert grid_outliers(shifted, t)[0][0]
    assert repair_chessboard_corners(gray, shifted, t, 5) is None


def test_smooth_grid_prefilter_never_passes_a_stray():
    """The shortcut that skips grid_outliers must not hide a stray: any one corner of a real
    image's grid moved by grid_outliers' own tolerance (0.2 of a square), in any direction,
    makes the grid not smooth."""
    from calib.detect import _smooth_grid, _subpix, to_uint8

    t = parse_target("chessboard:9x6:1.0")
    smooth = []
    for path in sorted(glob.glob(str(STEREO / "*.jpg"))):
        gray = to_uint8(cv2.imread(path))
        ok, ref = cv2.findChessboardCorners(gray, t.pattern_size)
        if not ok:
            continue
        ref = _subpix(gray, ref, 5).reshape(-1, 2)
        smooth.append(_smooth_grid(ref, t, 0.1))
        step = np.linalg.norm(ref[1] - ref[0])
        for i in range(len(ref)):
            for angle in np.arange(0, 2 * np.pi, np.pi / 4):
                moved = ref.copy()
                moved[i] += 0.2 * step * np.array([np.cos(angle), np.sin(angle)])
                assert not _smooth_grid(moved, t, 0.1), (path, i, angle)
    assert sum(smooth) >= len(smooth) // 3  # and it does skip the check on clean grids


def test_sb_corners_are_refined_to_unbiased_positions(mini, monkeypatch):
    """findChessboardCornersSB's accuracy-mode corners sit ~0.1 px off the true corners on
    average (a shift, not noise); the exhaustive chain refines them like the classic ones.
    The classic detector is made to fail so that the chain falls back to SB.  Truth: the
    simulator's board poses projected through its true camera."""
    import calib.detect

    monkeypatch.setattr(calib.detect.cv2, "findChessboardCorners", lambda *a, **k: (False, None))
    from labkit.core import geometry as geo
    from labkit.core.dataset import read_calib, read_frames, read_poses

    cap = mini / "calib"
    t, _, _ = read_board_yaml(cap / "board.yaml")
    cam = read_calib(mini / "truth" / "calib.yaml").rgb
    truth = read_poses(mini / "truth" / "calib" / "poses.csv")
    frames = read_frames(cap / "frames.csv")
    obj = t.object_points().astype(np.float64)
    offsets = {"sb": [], "refined": []}
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
    for i in range(0, len(frames), 2):
        image = cv2.imread(str(cap / frames.rgb_file[i]), cv2.IMREAD_UNCHANGED)
        ok, sb = cv2.findChessboardCornersSB(calib.detect.to_uint8(image), t.pattern_size,
                                             flags=flags)
        found = detect(image, t, chain="exhaustive")
        if not ok or found is None:
            continue
        sb, refined = sb.reshape(-1, 2), found.corners
        uv = cam.project(geo.transform_points(truth.T_ct[i], obj))
        for name, c in (("sb", sb), ("refined", refined)):
            nearest = np.linalg.norm(c[:, None] - uv[None], axis=2).argmin(1)
            offsets[name].append(c - uv[nearest])
    assert len(offsets["sb"]) >= 20
    shift = {k: np.linalg.norm(np.concatenate(v).mean(0)) for k, v in offsets.items()}
    assert shift["sb"] > 0.05
    assert shift["refined"] < 0.4 * shift["sb"]


def test_thermal_target_detected_with_reported_paths(mini):
    t = parse_target("chessboard:9x6:0.06")
    paths = []
    for f in sorted((mini / "calib" / "lwir").glob("*.png"))[::8]:
        d = detect(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), t, thermal=True)
        paths.append(d.path if d else None)
    assert sum(p is not None for p in paths) >= 4


def _assert_mini_bounds(s):
    """mini is half resolution with 8 s of capture, so its bounds are looser than the city
    preset's (docs/calibration.md has those figures)."""
    assert s["calib"]["rgb"]["focal_err_pct"] < 0.5
    assert s["calib"]["rgb"]["pp_err_px"] < 3.0
    assert s["calib"]["lwir"]["focal_err_pct"] < 1.5
    assert s["calib"]["stereo"]["rot_err_deg"] < 0.5
    assert s["calib"]["stereo"]["trans_err_mm"] < 15.0


def test_dataset_mode_against_truth(mini_ingested, tmp_path):
    mini_copy = mini_ingested  # calibrated with the default options
    report = json.loads((mini_copy / "calib_report.json").read_text())
    assert report["stereo"]["lwir_target_polarity"] == "inverted"
    s = score(mini_copy)
    _assert_mini_bounds(s)
    assert s["calib"]["rgb"]["rms_px"] < 0.3
    assert s["calib"]["lwir"]["rms_px"] < 0.5
    for png in ("per_view_error", "residuals", "coverage", "rectified_pair"):
        assert (mini_copy / "reports" / "calib" / f"{png}.png").is_file()
    calib = read_calib(mini_copy / "calib.yaml")
    # Each camera's intrinsics' standard deviations, as the report names them, go into
    # calib.yaml for ingest to propagate (std_intrinsics, OpenCV's order).
    for cam in ("rgb", "lwir"):
        std = report[cam]["std"]
        assert list(std)[:4] == ["fx", "fy", "cx", "cy"]
        np.testing.assert_array_equal(calib.std_intrinsics[cam], list(std.values()))
    # The stereo extrinsics' stated sigma against their true error, per component (one
    # capture: a bound, not a spread; an optimistic covariance fails it).
    from labkit.core import geometry as geo

    D = calib.T_lwir_rgb @ geo.invert_transform(read_calib(mini_copy / "truth" /
                                                           "calib.yaml").T_lwir_rgb)
    eps = np.r_[geo.matrix_to_axis_angle(D[:3, :3]), D[:3, 3]]
    z = eps / np.sqrt(np.diag(calib.stereo_cov))
    assert np.abs(z).max() < 4
    assert max(report["stereo"]["std_rot_deg"]) < 0.1
    assert max(report["stereo"]["std_trans_mm"]) < 2.0
    from calib.export import export

    # This thermal lens (k3 extrapolated where the board never went) has no 4-coefficient
    # fit within 1 px of it everywhere: refused, unless the user allows more.
    with pytest.raises(LabError, match="Kalibr cannot hold"):
        export(calib, "kalibr", tmp_path / "k")
    (path,), notes = export(calib, "kalibr", tmp_path / "k", max_px=10.0)
    chain = yaml.safe_load(path.read_text())
    assert any(n.startswith("lwir: refitted") for n in notes)
    assert chain["cam0"]["intrinsics"][0] == pytest.approx(calib.rgb.K[0, 0], rel=0.01)
    np.testing.assert_allclose(chain["cam1"]["T_cn_cnm1"], calib.T_lwir_rgb)
    info = yaml.safe_load(export(calib, "ros", tmp_path / "r")[0][1].read_text())
    assert info["image_width"] == calib.lwir.width


# Columns cut off the left of the mini capture's thermal images, so that the board runs
# off about a third of them (it never does in the capture as simulated).
CROP = 45


def _cropped_lwir(dataset):
    """The true thermal camera of images with CROP columns cut off their left side."""
    cam = read_calib(dataset / "truth" / "calib.yaml").lwir
    K = cam.K.copy()
    K[0, 2] -= CROP
    return Camera(cam.width - CROP, cam.height, K, cam.dist)


def _truth_margins(dataset, target, cam):
    """frame -> smallest distance (px) of the board's corners from the border of ``cam``'s
    image at the simulator's true thermal poses (negative: off the image)."""
    from labkit.core import geometry as geo
    from labkit.core.dataset import read_poses

    track = read_poses(dataset / "truth" / "calib" / "poses_lwir.csv")
    obj = target.object_points().astype(np.float64)
    out = {}
    for f, T in zip(track.frame, track.T_ct, strict=True):
        uv = cam.project(geo.transform_points(T, obj))
        out[int(f)] = min(uv.min(), cam.width - 1 - uv[:, 0].max(),
                          cam.height - 1 - uv[:, 1].max())
    return out


def test_thermal_prediction_matches_truth(mini):
    """Exact visible corners of the truth pose, through the true visible camera and stereo,
    give the thermal margins that projecting the truth thermal pose gives."""
    from calib.core import image_margin, predict_in_other_camera
    from labkit.core import geometry as geo
    from labkit.core.dataset import read_poses

    t, _, _ = read_board_yaml(mini / "calib" / "board.yaml")
    truth = read_calib(mini / "truth" / "calib.yaml")
    lwir = _cropped_lwir(mini)
    track = read_poses(mini / "truth" / "calib" / "poses.csv")
    obj = t.object_points()
    expected = _truth_margins(mini, t, lwir)
    diff = []
    for f, T in zip(track.frame, track.T_ct, strict=True):
        uv = truth.rgb.project(geo.transform_points(T, obj.astype(np.float64)))
        got = image_margin(predict_in_other_camera(truth.rgb, lwir, truth.T_lwir_rgb,
                                                   (obj, uv.astype(np.float32))), lwir)
        diff.append(got - expected[int(f)])
    # The thermal exposure is a few ms after the visible one: the board moves a little.
    assert np.median(np.abs(diff)) < 1.0
    assert min(expected.values()) < -10 and max(expected.values()) > 10


def test_thermal_frames_skipped_only_where_the_board_runs_off(mini_copy, monkeypatch):
    """Thermal images cropped so the board runs off a third of them: with a small probe,
    the frames not searched are ones where the truth puts the board off the image, and
    every sixth searched frame gives what a full search gives.  The fast chain only: the
    exhaustive one on the misses would search the same frames again, at the most cost
    (which frames it gets: the next test)."""
    import calib.pipeline as pipeline
    from labkit.core.dataset import read_frames

    monkeypatch.setattr(pipeline, "ENOUGH_VIEWS", 0)
    cap = mini_copy / "calib"
    for png in (cap / "lwir").glob("*.png"):
        cv2.imwrite(str(png), cv2.imread(str(png), cv2.IMREAD_UNCHANGED)[:, CROP:])
    t, _, _ = read_board_yaml(cap / "board.yaml")
    frames = read_frames(cap / "frames.csv")
    cam_rgb = read_calib(mini_copy / "truth" / "calib.yaml").rgb
    rgb_paths = {str(cap / r.rgb_file): int(r.frame) for r in frames.itertuples()}
    det_rgb = {p: {"detection": detect(cv2.imread(p, cv2.IMREAD_UNCHANGED), t, chain="fast")}
               for p in rgb_paths}
    views_rgb = pipeline.views_from_detections(t, det_rgb, rgb_paths)
    lwir_file = dict(zip(frames.frame, frames.lwir_file, strict=True))
    lwir_paths = {str(cap / lwir_file[f]): f for f in sorted(views_rgb)}
    det = pipeline._detect_thermal(lwir_paths, t, cam_rgb, views_rgb, 2, False, probe_views=40)
    margins = _truth_margins(mini_copy, t, _cropped_lwir(mini_copy))
    skipped = [f for p, f in lwir_paths.items() if "skipped" in det[p]]
    assert len(skipped) >= 5 and all(margins[f] < 2.0 for f in skipped)
    searched = [p for p in lwir_paths if "skipped" not in det[p]]
    assert len(searched) >= 10
    for p in searched[::6]:
        full = detect(cv2.imread(p, cv2.IMREAD_UNCHANGED), t, thermal=True, chain="fast")
        found = det[p]["detection"]
        assert (found is None) == (full is None)
        if found is not None:
            np.testing.assert_array_equal(found.corners, full.corners)


def test_the_exhaustive_chain_searches_only_the_misses_that_were_searched(monkeypatch):
    """After the fast chain: the exhaustive one gets the frames it missed, not the found
    ones, the unreadable ones or those the thermal probe skipped, and only while fewer
    than ``enough`` were found."""
    import calib.pipeline as pipeline

    calls = []
    monkeypatch.setattr(pipeline, "_detect_pass", lambda paths, *a: calls.append(paths) or {})
    out = {"found": {"detection": object(), "error": None},
           "missed": {"detection": None, "error": None},
           "unreadable": {"detection": None, "error": "cannot read"},
           "off": {"detection": None, "error": None, "skipped": "runs off"}}
    board = parse_target("chessboard:9x6:0.03")
    pipeline._exhaustive_on_misses(out, board, True, 1, "detect", False, 2)
    pipeline._exhaustive_on_misses(out, board, True, 1, "detect", False, 1)
    assert calls == [["missed"]]


@pytest.mark.integration  # synthesizes its own capture
def test_simulated_circle_grid_calibrates(tmp_path):
    """labkit synth --board acircles: the heated circle grid comes out in board.yaml, both
    cameras find it (the thermal one with inverted polarity: warm, bright discs) and the
    calibration meets the chessboard's mini bounds."""
    from labkit import sim
    from labkit.core.options import RunOptions
    from labkit.sim.synth import SynthOptions, synthesize

    preset = sim.Preset("acircles", 0.5, 10.0, 0.05, 8.0, max_seconds=0.5)
    ds = synthesize(tmp_path, SynthOptions(preset=preset, seed=4, board="acircles"),
                    run=RunOptions(workers=2, progress=False)).dataset
    board = yaml.safe_load((ds / "calib" / "board.yaml").read_text())
    assert (board["target"], board["cols"], board["rows"]) == ("acircles", 4, 11)
    t = parse_target("acircles:4x11:0.05")
    found = [detect(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), t, thermal=True)
             for f in sorted((ds / "calib" / "lwir").glob("*.png"))[::10]]
    assert any(d is not None and "inv" in d.path for d in found)
    calibrate_dataset(ds, run=RunOptions(progress=False))
    _assert_mini_bounds(score(ds))


def test_many_views_seed_select_and_reject():
    """calibrate_mono_selected on 150 synthetic views (0.1 px noise), 6 of them corrupted:
    the corrupted ones are rejected whether or not the seed subset held them, and the
    intrinsics agree with the truth and with cv2.calibrateCamera on every clean view."""
    from calib import core
    from labkit.core import geometry as geo
    from labkit.core.camera import Camera

    rng = np.random.default_rng(7)
    true = Camera(744, 490, np.array([[820.0, 0, 371.5], [0, 821.0, 244.0], [0, 0, 1]]),
                  np.array([-0.2, 0.1, 0.0005, -0.0003, 0.0]))
    obj = parse_target("chessboard:9x6:0.06").object_points()
    views, bad = {}, set(range(3, 150, 25))
    while len(views) < 150:
        R = geo.axis_angle_to_matrix(rng.normal(0, 0.5, 3) + [np.pi, 0, 0])
        t = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(0.6, 1.2)])
        T = geo.make_transform(R, t - R @ obj.mean(0))
        uv = true.project(geo.transform_points(T, obj))
        if not ((uv > 5).all() and (uv < [739, 485]).all()):
            continue
        uv = uv + rng.normal(0, 0.1, uv.shape)
        if len(views) in bad:
            uv = uv + rng.normal(0, 4.0, uv.shape)
        views[len(views)] = (obj, uv)
    mono, chosen = core.calibrate_mono_selected(views, (744, 490), max_views=40, seed_views=30)
    assert bad <= set(mono.rejected) and not bad & set(chosen)
    assert len(chosen) == 40
    clean = [k for k in views if k not in bad]
    ref = cv2.calibrateCamera([views[k][0].astype(np.float32) for k in clean],
                              [views[k][1].astype(np.float32) for k in clean], (744, 490),
                              None, None)[1]
    np.testing.assert_allclose(mono.camera.K, true.K, atol=1.0)
    np.testing.assert_allclose(mono.camera.K, ref, atol=1.0)


@pytest.mark.integration
def test_lateral_std_predicts_the_pose_error_at_range():
    """core.lateral_std_per_metre: over 40 calibrations of the same 40 views with fresh
    0.15 px corner noise, a target 4 m away solved by cv2.solvePnP under each calibrated
    camera (points in the true camera frame) moves sideways by the spread that the
    calibrations' principal-point standard deviation predicts."""
    from calib import core
    from labkit.core import geometry as geo
    from labkit.core.camera import Camera

    rng = np.random.default_rng(3)
    true = Camera(744, 490, np.array([[820.0, 0, 371.5], [0, 821.0, 244.0], [0, 0, 1]]),
                  np.array([-0.2, 0.1, 0.0005, -0.0003, 0.0]))
    obj = parse_target("chessboard:9x6:0.06").object_points()
    poses = []
    while len(poses) < 40:
        R = geo.axis_angle_to_matrix(rng.normal(0, 0.4, 3) + [np.pi, 0, 0])
        T = geo.make_transform(R, np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(0.7, 1.1)])
                               - R @ obj.mean(0))
        uv = true.project(geo.transform_points(T, obj))
        if (uv > 5).all() and (uv < [739, 485]).all():
            poses.append(uv)
    far = np.array([[x, y, 4.0 + z] for x in (-0.3, 0.3) for y in (-0.2, 0.2) for z in (0, 0.5)])
    far_uv = true.project(far)
    offsets, predicted = [], []
    for _ in range(40):
        views = {i: (obj, uv + rng.normal(0, 0.15, uv.shape)) for i, uv in enumerate(poses)}
        mono = core.calibrate_mono(views, (744, 490))
        ok, rvec, tvec = cv2.solvePnP(far, far_uv, mono.camera.K, mono.camera.dist,
                                      flags=cv2.SOLVEPNP_SQPNP)
        centre = cv2.Rodrigues(rvec)[0] @ far.mean(0) + tvec.ravel()
        offsets.append((centre - far.mean(0))[:2])
        predicted.append(4.0 * core.lateral_std_per_metre(mono))
    spread, expected = np.std(offsets, axis=0), np.mean(predicted, axis=0)
    np.testing.assert_allclose(spread, expected, rtol=0.35)


def test_bundle_adjustment_matches_opencv_calibration():
    """core.refine_intrinsics, started from a 10-view calibration, lands on
    cv2.calibrateCameraExtended's solution over all 80 views (0.3 px noise): the same
    intrinsics, distortion, standard deviations and RMS."""
    from calib import core
    from labkit.core import geometry as geo
    from labkit.core.camera import Camera

    rng = np.random.default_rng(11)
    true = Camera(744, 490, np.array([[820.0, 0, 371.5], [0, 821.0, 244.0], [0, 0, 1]]),
                  np.array([-0.25, 0.12, 0.0006, -0.0002, -0.03]))
    obj = parse_target("chessboard:9x6:0.06").object_points()
    views = {}
    while len(views) < 80:
        R = geo.axis_angle_to_matrix(rng.normal(0, 0.4, 3) + [np.pi, 0, 0])
        T = geo.make_transform(R, np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(0.7, 1.2)])
                               - R @ obj.mean(0))
        uv = true.project(geo.transform_points(T, obj))
        if (uv > 5).all() and (uv < [739, 485]).all():
            views[len(views)] = (obj, uv + rng.normal(0, 0.3, uv.shape))
    start = core.calibrate_mono({k: views[k] for k in range(10)}, (744, 490))
    poses = {k: core.board_pose(start.camera, v)[0] for k, v in views.items()}
    ba = core.refine_intrinsics(start.camera, views, poses)
    ref = core.calibrate_mono(views, (744, 490), reject_factor=1e9)
    np.testing.assert_allclose(ba.camera.K, ref.camera.K, atol=1e-4)
    np.testing.assert_allclose(ba.camera.dist, ref.camera.dist, atol=2e-5)
    np.testing.assert_allclose(ba.std, ref.std, rtol=1e-3)
    assert ba.rms == pytest.approx(ref.rms, rel=1e-6)
    assert abs(ba.camera.K[0, 2] - start.camera.K[0, 2]) > 0.05  # it did move


@pytest.mark.parametrize("lag_s", [0.0, -0.0085])
def test_motion_compensated_stereo_finds_the_thermal_lag(lag_s):
    """core.stereo_motion_compensated: a board swept past the rig, the second camera's
    views made where the board was lag_s after their stamps (a bolometer shows the past):
    the fitted time offset is the lag, and the extrinsics are the true ones.  One more view
    has the second camera's corners numbered from the board's other end (consistent on its
    own, not with the first camera): it is rejected, and the rest fit to their noise."""
    from calib import core
    from labkit.core import geometry as geo

    rng = np.random.default_rng(5)
    cam1 = Camera(640, 512, np.array([[700.0, 0, 320.0], [0, 700.0, 256.0], [0, 0, 1]]),
                  np.zeros(5))
    T_1_0 = geo.make_transform(geo.axis_angle_to_matrix(np.radians([0.5, -1.0, 0.3])),
                               np.array([0.045, 0.002, -0.001]))
    obj = parse_target("chessboard:9x6:0.05").object_points().astype(np.float64)
    centre = obj.mean(0)

    def board(t, k):
        # Each sweep has its own direction and spin (about 0.4 m/s and 40 deg/s).
        d = rng_dirs[k]
        R = geo.axis_angle_to_matrix(np.r_[np.pi, 0, 0] + spins[k] * t)
        return geo.make_transform(R, np.array([0.0, 0.0, 1.2]) + d * t - R @ centre)

    rng_dirs = [rng.normal(size=3) * 0.25 for _ in range(30)]
    spins = [rng.normal(size=3) * 0.4 for _ in range(30)]
    board_in_cam0, views1 = {}, {}
    for k in range(30):
        t1 = rng.uniform(-0.2, 0.2)
        board_in_cam0[k] = np.stack([board(t1 + d, k) for d in
                                     (-core.LAG_STEP_S, 0.0, core.LAG_STEP_S)])
        uv = cam1.project(geo.transform_points(T_1_0 @ board(t1 + lag_s, k), obj))
        views1[k] = (obj, uv + rng.normal(0, 0.05, uv.shape))
    board_in_cam0["turned"], views1["turned"] = board_in_cam0[0], (obj, views1[0][1][::-1])
    init = core.StereoCalibration(geo.axis_angle_to_matrix(np.radians([0.4, -0.8, 0.2])),
                                  T_1_0[:3, 3] + 0.003, 0.0, {}, [], "init")
    stereo, _ = core.stereo_motion_compensated(cam1, board_in_cam0, views1, init,
                                               refine_intrinsics=False)
    assert list(stereo.rejected) == ["turned"] and "turned" not in stereo.views
    assert stereo.rms < 0.1
    assert abs(stereo.time_offset_s - lag_s) < 3e-4
    assert stereo.time_offset_std_s < 1e-3
    T = geo.make_transform(stereo.R, stereo.t)
    rot_err = np.degrees(np.linalg.norm(geo.matrix_to_axis_angle(T[:3, :3] @ T_1_0[:3, :3].T)))
    assert rot_err < 0.01 and np.linalg.norm(T[:3, 3] - T_1_0[:3, 3]) < 2e-4
