"""`labkit ingest` against the simulator's truth, its refusals, clock drift."""

import shutil

import cv2
import numpy as np
import pytest

from labkit.core.camera import Camera
from labkit.core.dataset import RigCalibration, read_calib, read_poses, write_calib
from labkit.core.errors import LabError
from labkit.core.options import RunOptions
from labkit.mocap.motive import read_motive_csv
from labkit.sim.score import score
from tests.conftest import run_cli


def _truth_intrinsics(dataset, stereo_cov=None):
    """calib.yaml with the true cameras and stereo but no mocap results, so ingest is scored
    on its own (calibration has its own tests); stereo_cov: the stereo covariance it says."""
    t = read_calib(dataset / "truth" / "calib.yaml")
    write_calib(dataset / "calib.yaml", RigCalibration(t.rgb, t.lwir, t.R_lwir_rgb,
                                                       t.t_lwir_rgb, stereo_cov=stereo_cov))


def test_ingest_against_truth(mini_copy):
    from labkit.mocap.ingest import IngestOptions, ingest

    # A stereo covariance as calibrate states one, small (the extrinsics here are exact,
    # and the spreads below would drop): 0.002 deg about each thermal camera axis, 0.02 /
    # 0.03 / 0.05 mm along them.
    stereo_cov = np.diag(np.r_[np.full(3, np.radians(0.002)), 2e-5, 3e-5, 5e-5] ** 2)
    _truth_intrinsics(mini_copy, stereo_cov)
    report = ingest(mini_copy, options=IngestOptions(export_tum=True),
                    run=RunOptions(progress=False))
    s = score(mini_copy)
    from labkit.core import geometry as geo
    from labkit.mocap.uncertainty import read_sigma

    for stem, att in (("poses", 0.0), ("poses_lwir", 0.002)):
        table = read_sigma(mini_copy / "03" / f"{stem}_sigma.csv")
        ok = np.isfinite(table.sigma_x_mm)
        np.testing.assert_allclose(table.stereo_att_deg[ok], att, atol=1e-9)
        if att:  # the target's position error: omega x t + v (t: its position, m)
            t = read_poses(mini_copy / "03" / "poses_lwir.csv").T_ct[ok.to_numpy(), :3, 3]
            P = np.concatenate([-geo.skew(t), np.broadcast_to(np.eye(3), (len(t), 3, 3))], 2)
            expect = 1000 * np.sqrt(np.einsum("nij,jk,nik->ni", P, stereo_cov, P))
            np.testing.assert_allclose(table[["stereo_x_mm", "stereo_y_mm", "stereo_z_mm"]]
                                       .to_numpy()[ok], expect, rtol=1e-4)
    # The mini capture has 'typical' lab realism: the board's and the mock-up's markers are
    # off by 1.5 mm against board.yaml and markers.json, and Motive glitches now and then.
    assert s["sync"]["time_offset_err_ms"] < 1.5
    assert report["time_offset_std_s"] < 0.001
    assert s["handeye"]["rig_cam_trans_err_mm"] < 2.0
    assert s["handeye"]["rig_cam_rot_err_deg"] < 0.1
    # T_bb_board is solved, not taken from the markers: the goals hold.
    assert s["handeye"]["bb_board_trans_err_mm"] < 1.0
    assert s["handeye"]["bb_board_rot_err_deg"] < 0.05
    # T_body_cad from the markers alone: as good as their measurement, and honest about it.
    cov = np.array(report["T_body_cad_covariance"])
    sd_mm, sd_deg = 1000 * np.sqrt(np.diag(cov)[3:]).max(), np.degrees(np.sqrt(np.diag(cov)[:3])
                                                                      .max())
    assert s["handeye"]["body_cad_trans_err_mm"] < 3 * np.sqrt(3) * sd_mm
    assert s["handeye"]["body_cad_rot_err_deg"] < 3 * np.sqrt(3) * sd_deg
    for seq in ("00", "01", "02", "03"):
        assert s["poses"][seq]["trans_err_mm_median"] < 5.0
        assert s["poses"][seq]["rot_err_deg_median"] < 0.6
        assert 0.5 < s["poses"][seq]["normalised_error_spread_pos"] < 2.0
        assert 0.5 < s["poses"][seq]["normalised_error_spread_att"] < 2.0
        # The thermal camera's poses and their stated uncertainty (poses_lwir_sigma.csv).
        assert s["poses_lwir"][seq]["trans_err_mm_median"] < 5.0
        assert 0.5 < s["poses_lwir"][seq]["normalised_error_spread_pos"] < 2.0
        assert 0.5 < s["poses_lwir"][seq]["normalised_error_spread_att"] < 2.0
        budget = report["sequences"][seq]["error_budget"]
        assert budget["dominant"] in ("handeye", "body_cad", "mocap")
        assert (mini_copy / seq / "poses_sigma.csv").is_file()
    assert report["cv2_hand_eye_difference"]["trans_mm"] < 20
    # Every frame whose mocap time falls in a long Jason1 gap is invalid.
    from labkit.core.dataset import read_frames

    calib = read_calib(mini_copy / "calib.yaml")
    for seq in ("00", "01", "02", "03"):
        take = read_motive_csv(mini_copy / seq / "mocap.csv")
        lost = ~take.rigid_body("Jason1").valid
        edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]])))
        tq = read_frames(mini_copy / seq / "frames.csv").t_rgb.to_numpy() + calib.time_offset
        poses = read_poses(mini_copy / seq / "poses.csv")
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if take.time[min(b, len(lost) - 1)] - take.time[max(a - 1, 0)] > 0.1:
                inside = (tq > take.time[max(a - 1, 0)]) & (tq < take.time[min(b, len(lost) - 1)])
                assert not poses.valid[inside].any()
        assert (mini_copy / seq / "poses_lwir.csv").is_file()
        assert (mini_copy / seq / "poses.tum").is_file()
    assert (mini_copy / "reports" / "ingest" / "offset_search.png").is_file()


def test_a_principal_point_off_by_its_stated_std_is_the_intrinsics_source(mini_copy):
    """The visible camera's cx 1 px off, and calib.yaml saying so (std_intrinsics: cx 1 px,
    nothing else): the hand-eye absorbs the turn, so each target r metres away is r / fx
    off sideways (camera x), as the geometry of a principal point says; the intrinsics
    source that ingest propagates through its solve states the same, and nothing of it
    for the thermal poses, whose stereo extrinsics (the truth's here) ingest does not
    solve."""
    from labkit.mocap.ingest import ingest
    from labkit.mocap.uncertainty import read_sigma

    _truth_intrinsics(mini_copy)
    calib = read_calib(mini_copy / "calib.yaml")
    K = calib.rgb.K.copy()
    K[0, 2] += 1.0
    calib.rgb = Camera(calib.rgb.width, calib.rgb.height, K, calib.rgb.dist)
    calib.std_intrinsics = {"rgb": np.r_[0.0, 0.0, 1.0, 0.0, np.zeros(calib.rgb.dist.size)]}
    write_calib(mini_copy / "calib.yaml", calib)
    report = ingest(mini_copy, run=RunOptions(progress=False))
    mm, deg = report["T_rig_cam_intrinsics_std_mm_deg"]
    # The turn is mostly about the camera's y axis: its largest component, below 1 / fx.
    assert 0.8 < deg / np.degrees(1.0 / K[0, 0]) < 1.02
    for seq in ("00", "03"):
        est = read_poses(mini_copy / seq / "poses.csv")
        true = read_poses(mini_copy / "truth" / seq / "poses.csv")
        ok = est.valid & true.valid
        r = np.linalg.norm(true.T_ct[ok, :3, 3], axis=1)
        sideways = 1000 * r / K[0, 0]  # mm
        err = 1000 * (est.T_ct[ok, :3, 3] - true.T_ct[ok, :3, 3])
        # The marker-fit T_body_cad adds its own millimetre or two: the medians compare.
        assert np.median(np.abs(err[:, 0])) == pytest.approx(np.median(sideways), rel=0.35)
        stated = read_sigma(mini_copy / seq / "poses_sigma.csv")[ok]
        np.testing.assert_allclose(stated.intrinsics_x_mm, sideways, rtol=0.1)
        assert (stated.intrinsics_y_mm < 0.2 * sideways).all()
        lwir = read_sigma(mini_copy / seq / "poses_lwir_sigma.csv")
        assert np.nanmax(lwir.intrinsics_x_mm) == 0.0
    assert "leave T_rig_cam uncertain by" in report.summary()


def test_takes_that_restart_at_zero_are_placed_by_their_start_times(mini_copy):
    """A continuous camera clock and Motive takes that each start at 0: each sequence's
    camera times run on by DELTA s, and its take's Capture Start Time says it began DELTA s
    after the calibration take.  With --take-clock start the poses are the truth's; with
    one shared clock the frames fall outside the take, and ingest says so."""
    import datetime

    from labkit.core.dataset import read_frames, write_frames
    from labkit.mocap.ingest import IngestOptions, ingest

    _truth_intrinsics(mini_copy)
    calib_start = read_motive_csv(mini_copy / "calib" / "mocap.csv").header[
        "Capture Start Time"]
    t0 = datetime.datetime.strptime(calib_start, "%Y-%m-%d %I.%M.%S.%f %p")
    delta = {"00": 400.25, "01": 1130.5, "02": 2003.125, "03": 2900.0}
    for seq, d in delta.items():
        frames = read_frames(mini_copy / seq / "frames.csv")
        frames["t_rgb"] += d
        frames["t_lwir"] += d
        write_frames(mini_copy / seq / "frames.csv", frames)
        take = mini_copy / seq / "mocap.csv"
        at = t0 + datetime.timedelta(seconds=d)
        head, rest = take.read_text().split("\n", 1)
        cells = head.split(",")
        cells[cells.index("Capture Start Time") + 1] = at.strftime(
            "%Y-%m-%d %I.%M.%S.") + f"{at.microsecond // 1000:03d} " + at.strftime("%p")
        take.write_text(",".join(cells) + "\n" + rest)
    with pytest.raises(LabError, match="the mocap covers"):
        ingest(mini_copy, run=RunOptions(progress=False, seqs=["00"]))
    report = ingest(mini_copy, options=IngestOptions(take_clock="start"),
                    run=RunOptions(progress=False))
    assert report["take_shift_s"] == pytest.approx(delta, abs=1e-3)
    s = score(mini_copy)
    for seq in delta:
        assert s["poses"][seq]["trans_err_mm_median"] < 5.0
        assert s["poses"][seq]["rot_err_deg_median"] < 0.6


def test_ingest_bad_input(mini_copy, tmp_path):
    _truth_intrinsics(mini_copy)
    mocap = mini_copy / "03" / "mocap.csv"
    mocap.write_text(mocap.read_text().replace("Jason1", "Jason2"))
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "rigid bodies: CameraRig, Jason2" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (mini_copy / "00" / "poses.csv").exists()  # nothing half-written
    board = mini_copy / "calib" / "board.yaml"
    import yaml

    doc = yaml.safe_load(board.read_text())
    doc["markers"] = {k: [1000 * v for v in xyz] for k, xyz in doc["markers"].items()}
    board.write_text(yaml.safe_dump(doc))
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "units" in r.stderr
    shutil.rmtree(mini_copy / "calib.yaml", ignore_errors=True)
    (mini_copy / "calib.yaml").unlink()
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "labkit calibrate" in r.stderr


def test_mocap_that_misses_frames_or_the_capture_is_named(mini_copy):
    """A sequence's mocap that ends early: its frames past the end are invalid, with a
    warning naming the file; a calibration capture the mocap does not cover (a wrong
    --time-offset), and one without board views: one clear error each, nothing written."""
    _truth_intrinsics(mini_copy)
    mocap = mini_copy / "03" / "mocap.csv"
    lines = mocap.read_text().splitlines(keepends=True)
    mocap.write_text("".join(lines[:len(lines) // 3]))
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(mini_copy), "-q"])
    assert r.returncode == 0, r.stderr
    assert f"{mocap}: the mocap covers" in r.stderr and "visible frames fall outside" in r.stderr
    track = read_poses(mini_copy / "03" / "poses.csv")
    t_mocap = track.t + read_calib(mini_copy / "calib.yaml").time_offset
    last = float(lines[len(lines) // 3 - 1].split(",")[1])
    assert not track.valid[t_mocap > last].any() and track.valid[t_mocap < last - 0.1].mean() > 0.5
    for s in ("00", "01", "02", "03"):
        (mini_copy / s / "poses.csv").unlink()
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(mini_copy), "-q", "--time-offset",
                 "30"])
    assert r.returncode == 2 and "calib/mocap.csv: only 0 of the" in r.stderr
    assert "wrong --time-offset" in r.stderr and "Traceback" not in r.stderr
    assert "frames have motion capture" in r.stderr  # checked before the board search
    blank = np.zeros_like(cv2.imread(str(next((mini_copy / "calib" / "rgb").glob("*.png")))))
    for f in (mini_copy / "calib" / "rgb").glob("*.png"):
        cv2.imwrite(str(f), blank)
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "the board was found in only 0 visible frames" in r.stderr
    assert not list(mini_copy.glob("*/poses.csv"))


@pytest.mark.integration  # synthesizes its own capture
def test_clock_drift_is_simulated_and_fitted(tmp_path):
    """A mocap clock 400 ppm fast (t_mocap = (1 + k) t_cam + offset) over a 12 s calibration
    capture: ingest without --fit-drift is off by milliseconds; with it, the drift and the
    offset come back and the sequences' poses get better."""
    from labkit import sim
    from labkit.core.options import RunOptions
    from labkit.mocap.ingest import IngestOptions, ingest
    from labkit.sim.synth import SynthOptions, synthesize

    preset = sim.Preset("drift", 0.5, 10.0, 0.05, 12.0, max_seconds=1.0)
    ds = synthesize(tmp_path, SynthOptions(preset=preset, seed=5, clock_drift_ppm=400),
                    run=RunOptions(workers=2, progress=False)).dataset
    assert read_calib(ds / "truth" / "calib.yaml").time_drift == pytest.approx(400e-6)
    scores = {}
    for fit in (False, True):
        _truth_intrinsics(ds)
        report = ingest(ds, options=IngestOptions(fit_drift=fit), run=RunOptions(progress=False))
        scores[fit] = score(ds)
    assert scores[False]["sync"]["time_offset_err_ms"] > 1.0
    assert scores[True]["sync"]["time_offset_err_ms"] < 1.0
    assert scores[True]["sync"]["time_drift_err_ppm"] < 100
    # The std treats each board view's corners as one correlated cluster (they share its
    # mocap pose and timing), so it is wider than an independent-corner one would say.
    assert report["time_drift_std_ppm"] < 100
    assert scores[True]["sync"]["time_drift_err_ppm"] < 3 * report["time_drift_std_ppm"]
    assert read_calib(ds / "calib.yaml").time_drift == pytest.approx(
        report["time_drift_ppm"] * 1e-6)
    for seq in ("02", "03"):  # the moving rig: a clock error is a pose error
        assert (scores[True]["poses"][seq]["trans_err_mm_median"]
                < scores[False]["poses"][seq]["trans_err_mm_median"])


def test_camera_clock_from_another_origin_is_found_without_time_offset(mini_copy):
    """A camera that stamps epoch-like seconds while the takes count from 0: the coarse
    search over the whole overlap finds the offset that +-1 s around zero cannot."""
    from labkit.core.dataset import read_frames, write_frames
    from labkit.mocap.ingest import IngestOptions, ingest

    _truth_intrinsics(mini_copy)
    shift = 1234.5
    for capture in ("calib", "00", "01", "02", "03"):
        f = read_frames(mini_copy / capture / "frames.csv")
        f["t_rgb"] += shift
        f["t_lwir"] += shift
        write_frames(mini_copy / capture / "frames.csv", f)
    report = ingest(mini_copy, options=IngestOptions(), run=RunOptions(progress=False))
    truth = read_calib(mini_copy / "truth" / "calib.yaml")
    assert report["time_offset_s"] == pytest.approx(truth.time_offset - shift, abs=1e-3)
    s = score(mini_copy)
    for seq in ("00", "01", "02", "03"):
        assert s["poses"][seq]["trans_err_mm_median"] < 5.0


def test_fewer_than_three_markers_is_one_clear_refusal():
    from labkit.core.errors import LabError
    from labkit.mocap.ingest import body_to_model
    from labkit.mocap.motive import RigidBodyTrack

    n = 10
    body = RigidBodyTrack("Jason1", np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                          {"M1": np.zeros((n, 3)), "M2": np.ones((n, 3))})
    with pytest.raises(LabError, match=r"markers.json: 2 marker\(s\).*at least 3 markers"):
        body_to_model(body, np.array([[0.0, 0, 0], [1.0, 1, 1]]), "cad/markers.json")


@pytest.mark.integration
def test_poor_lab_realism_is_reported_as_not_resolved(tmp_path):
    """A poor lab (markers 4 mm off, a mock-up 0.5 % off its CAD's scale, a Motive glitch
    every few seconds): ingest runs, every sequence's summary says that its ground truth
    is not resolved to 1.5 mm and 0.1 deg, which source dominates and what to do, and the
    sigma it states is honest about errors that large (the simulator's truth).  Its images
    are point-sampled and unblurred: ingest reads the board's corners and the mocap, and
    the test is one synth the cheaper."""
    from labkit.sim.synth import SynthOptions, synthesize

    dataset = synthesize(tmp_path, SynthOptions(preset="mini", seed=3, lab_realism="poor",
                                                exposure_ms=0, lwir_tau_ms=0,
                                                calib_supersample=1),
                         run=RunOptions(workers=1, progress=False)).dataset
    _truth_intrinsics(dataset)
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(dataset), "-q"])
    assert r.returncode == 0, r.stderr
    s = score(dataset)
    for seq in ("00", "01", "02", "03"):
        block = r.stdout.split(f"{seq}: ")[1].split("\n    not resolved")[0]
        assert "dominates" in block
        advice = r.stdout.split(f"{seq}: ")[1].split("not resolved to 1.5 mm, 0.1 deg: ")[1]
        assert advice.split("\n")[0].strip()
        poses = s["poses"][seq]
        assert poses["trans_err_mm_median"] > 1.5 or poses["rot_err_deg_median"] > 0.1
        assert 0.5 < poses["normalised_error_spread_pos"] < 2.0
        assert 0.5 < poses["normalised_error_spread_att"] < 2.0
