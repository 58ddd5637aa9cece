"""Motion capture: the Motive reader (real export, fuzzing), mocap math, and labkit ingest."""

import shutil
from unittest import mock

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from labkit.core import geometry as geo
from labkit.core.dataset import PoseTrack, RigCalibration, read_calib, read_poses, write_calib
from labkit.core.errors import LabError
from labkit.core.options import RunOptions
from labkit.core.trajectory import read_pose_csv, read_tum, write_tum
from labkit.mocap import motive
from labkit.mocap import tracks as mc
from labkit.mocap.motive import read_motive_csv
from labkit.sim.score import score
from tests.conftest import TEST_DATA, run_cli

REAL = TEST_DATA / "motive" / "rofunc_take_2023-03-29_head.csv"


def test_real_motive_export_head():
    take = read_motive_csv(REAL)
    assert list(take.rigid_bodies) == ["Left", "Right", "Box"]
    assert len(take.time) == 4 and take.frame_rate == 120.0
    assert take.header["Capture Start Time"].endswith("下午")  # kept as text
    left = take.rigid_body("Left")
    # First data row: X,Y,Z,W = 0.032550, 0.490528, 0.814384, 0.308385; position in mm.
    np.testing.assert_allclose(left.quat[0], [0.308385, 0.032550, 0.490528, 0.814384])
    np.testing.assert_allclose(left.position[0], [-0.07961071, 0.8231225, 0.21248242])
    assert set(left.markers) == {"Marker1", "Marker2", "Marker3", "Marker4"}
    assert len(take.markers) == 12
    with pytest.raises(LabError, match="rigid bodies: Left, Right, Box"):
        take.rigid_body("Jason1")


LINES = REAL.read_text(encoding="utf-8").splitlines()


@given(st.integers(0, len(LINES) - 1), st.integers(0, 200), st.sampled_from(
    ["", "x", "1e309", "nan", "-", '"', ",", "Centimeters", "Meters", "Feet", "Euler", "XYZ",
     "Frame", "Rigid Body", "3.5"]),
    st.sampled_from(["replace", "insert", "delete", "truncate"]), st.booleans())
def test_fuzzed_exports_parse_or_fail_clearly(tmp_path_factory, line, cell, value, op,
                                              use_pyarrow):
    rows = [ln.split(",") for ln in LINES]
    r = rows[line]
    c = min(cell, len(r) - 1)
    if op == "replace":
        r[c] = value
    elif op == "insert":
        r.insert(c, value)
    elif op == "delete":
        del r[c]
    else:
        rows[line] = r[:c]
    path = tmp_path_factory.mktemp("fuzz") / "take.csv"
    path.write_text("\n".join(",".join(x) for x in rows), encoding="utf-8")
    try:
        with _csv_backend(use_pyarrow):
            take = read_motive_csv(path)
    except LabError as e:
        assert str(path) in str(e)
        return
    # A parse that succeeds agrees with the clean parse on every data row the mutation left
    # alone, in the unit the (possibly mutated) header states.
    units = {"Millimeters": 1e-3, "Centimeters": 1e-2, "Meters": 1.0}
    scale = units[take.header["Length Units"]] / 1e-3
    assert np.isfinite(take.time).all()
    data_row = line - 7
    keep = [i for i in range(len(CLEAN.time)) if i != data_row][:len(take.time)]
    for name, b in take.rigid_bodies.items():
        if name not in CLEAN.rigid_bodies:
            continue
        ref = CLEAN.rigid_bodies[name]
        k = [i for i in keep if i < len(b.position)]
        np.testing.assert_allclose(b.position[k], ref.position[k] * scale, rtol=1e-9)
        np.testing.assert_allclose(b.quat[k], ref.quat[k], rtol=1e-9)


CLEAN = read_motive_csv(REAL)


def _csv_backend(use_pyarrow: bool):
    """Parse with pyarrow (the `fast` extra, installed with dev) or with pandas alone."""
    import pyarrow.csv

    return mock.patch.object(motive, "_pyarrow_csv",
                             lambda: pyarrow.csv if use_pyarrow else None)


def test_parsers_agree_with_the_written_values(tmp_path):
    # Occlusion gaps, markers, a BOM and CRLF: pyarrow, pandas and the line-by-line path
    # (forced by one quoted cell) must all give back what was written, to its 6 decimals.
    rng = np.random.default_rng(3)
    n = 3000
    q = Rotation.random(n, random_state=4).as_quat(scalar_first=True)
    pos = rng.uniform(-2, 2, (n, 3))
    q[100:140], pos[100:140] = np.nan, np.nan
    markers = {"Marker1": pos + 0.05, "Marker2": pos - 0.05}
    path = tmp_path / "take.csv"
    motive.write_motive_csv(path, np.arange(n) / 120, [motive.RigidBodyTrack(
        "Jason1", pos, q, markers)], {"Free1": pos * 2}, 120.0, "t", "2026-12-12")
    raw = path.read_bytes()
    path.write_bytes(b"\xef\xbb\xbf" + raw)
    quoted = tmp_path / "quoted.csv"
    lines = raw.split(b"\r\n")
    lines[9] = b'"' + lines[9].replace(b",", b'",', 1)
    quoted.write_bytes(b"\r\n".join(lines))
    takes = []
    for use_pyarrow in (True, False):
        with _csv_backend(use_pyarrow):
            takes += [read_motive_csv(path), read_motive_csv(quoted)]
    for take in takes:
        body = take.rigid_body("Jason1")
        np.testing.assert_allclose(body.position, pos, atol=1e-8)  # written in mm, 6 decimals
        sign = np.sign((body.quat * q).sum(1, keepdims=True))
        np.testing.assert_allclose(body.quat * sign, q, atol=5e-7)
        np.testing.assert_allclose(body.markers["Marker2"], pos - 0.05, atol=1e-8)
        np.testing.assert_allclose(take.markers["Free1"], pos * 2, atol=1e-8)
        np.testing.assert_array_equal(take.time, takes[0].time)
        np.testing.assert_array_equal(body.position, takes[0].rigid_body("Jason1").position)


def test_arrow_parses_its_own_memory_not_pythons(tmp_path):
    # Arrow's CSV reader drops its input on a worker thread, sometimes after read_csv has
    # returned; when that input wraps Python memory the release needs the GIL, and during
    # interpreter exit the process aborts ('terminate called without an active exception',
    # exit -6; seen in CI after `labkit ingest` refused an export).
    import pyarrow

    data = b"frame,time\n" + b"".join(b"%d,%g\n" % (i, i / 120) for i in range(2000))
    path = tmp_path / "block.csv"
    path.write_bytes(data)
    real_reader, blocks = pyarrow.BufferReader, []

    def reader(buf):
        blocks.append(buf)
        return real_reader(buf)

    with mock.patch.object(pyarrow, "BufferReader", reader), _csv_backend(True):
        arr = motive._numeric_fast(path, data, 11, len(data), 2)
    np.testing.assert_allclose(arr[:, 1], np.arange(2000) / 120, rtol=1e-5)
    python_memory = np.frombuffer(data, np.uint8).ctypes.data
    (block,) = blocks
    assert block.to_pybytes() == data[11:]
    assert not python_memory <= block.address < python_memory + len(data)


def test_interpolation_never_crosses_gaps_and_matches_scipy():
    t = np.arange(0, 2, 1 / 120)
    rv = np.stack([np.zeros_like(t), 0.5 * t, 0.1 * t], 1)
    T = geo.make_transform(geo.axis_angle_to_matrix(rv), np.stack([t, -t, 2 * t], 1))
    T[50:100] = np.nan  # a 0.42 s gap
    T[150:152] = np.nan  # a short dropout
    q = np.linspace(0, 1.9, 300)
    Tq, ok = mc.interpolate_poses(t, T, q, max_gap=0.1)
    in_gap = (q > t[49]) & (q < t[100])
    assert not ok[in_gap].any()
    assert ok[(q > t[152]) & (q < 1.9)].all() and ok[q < t[49]].all()
    good = np.isfinite(T).all((1, 2))
    ref = Slerp(t[good], Rotation.from_matrix(T[good, :3, :3]))(q[ok]).as_matrix()
    np.testing.assert_allclose(Tq[ok, :3, :3], ref, atol=1e-9)
    np.testing.assert_allclose(Tq[ok, :3, 3], np.stack([q[ok], -q[ok], 2 * q[ok]], 1),
                               atol=1e-9)


def test_smoothing_keeps_steady_motion_and_gaps():
    rng = np.random.default_rng(0)
    t = np.arange(0, 3, 1 / 120)
    ang = 0.1 * t
    T_true = geo.make_transform(geo.axis_angle_to_matrix(np.stack([0 * t, ang, 0 * t], 1)),
                                np.stack([0.05 * t, 0 * t, 1 + 0 * t], 1))
    T = T_true.copy()
    T[:, :3, 3] += rng.normal(0, 0.001, (len(t), 3))
    T[100:130] = np.nan
    S = mc.smooth_poses(t, T, 0.25)
    assert np.isnan(S[100:130]).all()
    ok = np.isfinite(S).all((1, 2))
    err_raw = np.linalg.norm(T[ok, :3, 3] - T_true[ok, :3, 3], axis=1).mean()
    err = np.linalg.norm(S[ok, :3, 3] - T_true[ok, :3, 3], axis=1).mean()
    assert err < err_raw / 3
    np.testing.assert_allclose(S[ok, :3, :3], T_true[ok, :3, :3], atol=1e-6)


def test_coarse_offset_and_robust_mean_and_marker_matching():
    t = np.arange(0, 20, 0.05)
    sig = np.sin(0.7 * t) + 0.5 * np.sin(2.3 * t + 1)
    d, _, _ = mc.coarse_time_offset(t, sig, t + 0.137, sig, max_offset=1.0, step=0.001)
    assert d == pytest.approx(0.137, abs=0.002)
    rng = np.random.default_rng(1)
    T0 = geo.make_transform(geo.axis_angle_to_matrix(np.array([0.1, 0.2, 0.3])), [1, 2, 3])
    noisy = np.stack([geo.make_transform(geo.axis_angle_to_matrix(rng.normal(0, 1e-3, 3)),
                                         rng.normal(0, 1e-3, 3)) @ T0 for _ in range(30)])
    noisy[:4, :3, 3] += 0.5  # outliers
    T, keep = mc.mean_transform(noisy)
    assert not keep[:4].any() and np.linalg.norm(T[:3, 3] - T0[:3, 3]) < 1e-3
    model = rng.normal(size=(5, 3))
    perm = np.array([3, 0, 4, 1, 2])
    measured = np.empty_like(model)
    measured[perm] = model @ geo.axis_angle_to_matrix(np.array([0.3, 0, 1])).T + 2
    np.testing.assert_array_equal(mc.match_markers(model, measured), perm)


def test_tum_and_pose_csv(tmp_path):
    rng = np.random.default_rng(2)
    T = geo.pose_to_transform(rng.normal(size=(4, 3)), geo.quat_normalize(rng.normal(size=(4, 4))))
    write_tum(tmp_path / "a.tum", PoseTrack(np.arange(4), np.arange(4) * 0.1, T,
                                            np.array([1, 1, 0, 1], bool)))
    t, T2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(t, [0.0, 0.1, 0.3])
    np.testing.assert_allclose(T2, T[[0, 1, 3]], atol=1e-8)
    (tmp_path / "p.csv").write_text("t,x,y,z,qx,qy,qz,qw\n0,1000,0,0,0,0,0,1\n")
    _, T3 = read_pose_csv(tmp_path / "p.csv", units="mm")
    np.testing.assert_allclose(T3[0, :3, 3], [1, 0, 0])
    (tmp_path / "b.csv").write_text("t,x,y,z,qx,qy,qz,qw\n0,1,0,0,0,0,0,2\n")
    with pytest.raises(LabError, match="norm"):
        read_pose_csv(tmp_path / "b.csv")


def _truth_intrinsics(dataset):
    """calib.yaml with the true cameras and stereo but no mocap results, so ingest is scored
    on its own (calibration has its own tests)."""
    t = read_calib(dataset / "truth" / "calib.yaml")
    write_calib(dataset / "calib.yaml", RigCalibration(t.rgb, t.lwir, t.R_lwir_rgb,
                                                       t.t_lwir_rgb))


def test_ingest_against_truth(mini_copy):
    from labkit.mocap.ingest import IngestOptions, ingest

    _truth_intrinsics(mini_copy)
    report = ingest(mini_copy, options=IngestOptions(export_tum=True),
                    run=RunOptions(progress=False))
    s = score(mini_copy)
    assert s["sync"]["time_offset_err_ms"] < 1.0
    assert report["time_offset_std_s"] < 0.001
    assert s["handeye"]["rig_cam_trans_err_mm"] < 2.0
    assert s["handeye"]["rig_cam_rot_err_deg"] < 0.1
    assert s["handeye"]["body_cad_trans_err_mm"] < 1.0
    assert s["handeye"]["body_cad_rot_err_deg"] < 0.05
    for seq in ("00", "01", "02", "03"):
        assert s["poses"][seq]["trans_err_mm_median"] < 5.0
        assert s["poses"][seq]["rot_err_deg_median"] < 0.1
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
    blank = np.zeros_like(cv2.imread(str(next((mini_copy / "calib" / "rgb").glob("*.png")))))
    for f in (mini_copy / "calib" / "rgb").glob("*.png"):
        cv2.imwrite(str(f), blank)
    r = run_cli(["labkit.apps.cli", "ingest", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "the board was found in only 0 visible frames" in r.stderr
    assert not list(mini_copy.glob("*/poses.csv"))


def test_mocap_info_cli():
    r = run_cli(["labkit.apps.cli", "mocap", "info", str(REAL)])
    assert r.returncode == 0
    assert "rigid body Left: 4 markers" in r.stdout and "120 Hz" in r.stdout


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_exports_read_as_intrinsic_rotations(tmp_path, order):
    """Euler columns hold the angles about X, Y, Z (degrees); the rotation applies them
    intrinsically in the stated order: R = R_a1(t1) R_a2(t2) R_a3(t3), built here by hand."""
    from labkit.mocap.motive import RigidBodyTrack, write_motive_csv

    def axis_rot(axis, deg):
        v = np.zeros(3)
        v["XYZ".index(axis)] = np.radians(deg)
        return geo.axis_angle_to_matrix(v)

    angles = np.array([[10.0, -35.0, 60.0], [-120.0, 20.0, 5.0], [0.0, 0.0, 0.0]])
    R = np.stack([axis_rot(order[0], a["XYZ".index(order[0])]) @
                  axis_rot(order[1], a["XYZ".index(order[1])]) @
                  axis_rot(order[2], a["XYZ".index(order[2])]) for a in angles])
    q = geo.matrix_to_quat(R)
    pos = np.array([[0.1, 0.2, 0.3], [np.nan] * 3, [1.0, -2.0, 0.5]])
    q[1] = np.nan
    path = tmp_path / "euler.csv"
    write_motive_csv(path, np.arange(3) / 120, [RigidBodyTrack("Jason1", pos, q)], {}, 120.0,
                     "t", "2026-12-12 06.00.00.000 PM", unit="Centimeters", rotation=order)
    assert f"Rotation Type,{order}" in path.read_text()
    b = read_motive_csv(path).rigid_body("Jason1")
    ok = [0, 2]
    np.testing.assert_allclose(geo.quat_to_matrix(b.quat[ok]), R[ok], atol=1e-6)
    np.testing.assert_allclose(b.position[ok], pos[ok], atol=1e-8)
    assert not b.valid[1]
    # Euler columns under a quaternion header are refused, naming the rigid body.
    text = path.read_text().replace(f"Rotation Type,{order}", "Rotation Type,Quaternion")
    path.write_text(text)
    with pytest.raises(LabError, match="Jason1"):
        read_motive_csv(path)


def test_clock_drift_is_simulated_and_fitted(tmp_path):
    """A mocap clock 400 ppm fast (t_mocap = (1 + k) t_cam + offset) over a 12 s calibration
    capture: ingest without --fit-drift is off by milliseconds; with it, the drift and the
    offset come back and the sequences' poses get better."""
    from labkit import sim
    from labkit.core.options import RunOptions
    from labkit.mocap.ingest import IngestOptions, ingest
    from labkit.sim.synth import SynthOptions, synthesize

    preset = sim.Preset("drift", 0.5, 10.0, 0.05, 12.0, max_seconds=2.0)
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
    assert report["time_drift_std_ppm"] < 50
    assert read_calib(ds / "calib.yaml").time_drift == pytest.approx(
        report["time_drift_ppm"] * 1e-6)
    for seq in ("02", "03"):  # the moving rig: a clock error is a pose error
        assert (scores[True]["poses"][seq]["trans_err_mm_median"]
                < scores[False]["poses"][seq]["trans_err_mm_median"])
