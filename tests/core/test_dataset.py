"""Dataset layout: calib.yaml, poses.csv, frames.csv readers/writers and validation."""

import cv2
import numpy as np
import pandas as pd
import pytest

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.dataset import (
    PoseTrack,
    RigCalibration,
    read_calib,
    read_frames,
    read_poses,
    resolve_sequence,
    validate_sequence,
    write_calib,
    write_frames,
    write_poses,
)
from labkit.core.errors import LabError


def _calib():
    rgb = Camera(744, 490, [[801.5, 0, 370.2], [0, 802.0, 246.1], [0, 0, 1]],
                 [-0.2, 0.1, 0.001, -0.001, -0.03])
    lwir = Camera(640, 512, [[700.0, 0, 321], [0, 701, 255], [0, 0, 1]],
                  [-0.3, 0.15, 0, 0, 0])
    R = geo.axis_angle_to_matrix(np.radians([0.5, -1.0, 0.3]))
    return RigCalibration(rgb, lwir, R, np.array([-0.06, 0.002, 0.001]), time_offset=0.0371,
                          T_rig_cam=geo.make_transform(R, [0.1, 0.2, 0.3]))


def test_calib_yaml_round_trip_and_opencv_readable(tmp_path):
    c = _calib()
    path = tmp_path / "calib.yaml"
    write_calib(path, c)
    back = read_calib(path)
    np.testing.assert_allclose(back.rgb.K, c.rgb.K)
    np.testing.assert_allclose(back.lwir.dist, c.lwir.dist)
    np.testing.assert_allclose(back.R_lwir_rgb, c.R_lwir_rgb)
    np.testing.assert_allclose(back.t_lwir_rgb, c.t_lwir_rgb)
    assert back.time_offset == pytest.approx(0.0371)
    np.testing.assert_allclose(back.T_rig_cam, c.T_rig_cam)
    assert back.T_body_cad is None
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # plain OpenCV reads it too
    np.testing.assert_allclose(fs.getNode("rgb").getNode("K").mat(), c.rgb.K)
    assert int(fs.getNode("lwir").getNode("width").real()) == 640
    # Our reader (PyYAML with OpenCV's matrix tag) gives OpenCV's numbers to the bit.
    for cam in ("rgb", "lwir"):
        node = fs.getNode(cam)
        assert np.array_equal(back.camera(cam).K, node.getNode("K").mat())
        assert np.array_equal(back.camera(cam).dist, node.getNode("dist").mat().ravel())
    assert np.array_equal(back.R_lwir_rgb, fs.getNode("stereo").getNode("R_lwir_rgb").mat())
    assert np.array_equal(back.T_rig_cam, fs.getNode("mocap").getNode("T_rig_cam").mat())
    assert back.time_offset == fs.getNode("mocap").getNode("time_offset").real()
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary left behind


def test_intrinsics_std_round_trip_only_where_stated(tmp_path):
    """std_intrinsics (fx, fy, cx, cy, then dist's order) is written in each camera section
    that has one and read back to the bit; a camera without it reads without it; one of the
    wrong length, or negative, is refused naming the file and the entry."""
    c = _calib()
    c.std_intrinsics = {"rgb": np.array([0.09, 0.08, 0.12, 0.09, 2e-3, 1e-2, 4e-5, 5e-5, 5e-2])}
    path = tmp_path / "calib.yaml"
    write_calib(path, c)
    back = read_calib(path)
    assert list(back.std_intrinsics) == ["rgb"]
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert np.array_equal(back.std_intrinsics["rgb"],
                          fs.getNode("rgb").getNode("std_intrinsics").mat().ravel())
    np.testing.assert_allclose(back.std_intrinsics["rgb"], c.std_intrinsics["rgb"])
    for bad in (np.full(8, 0.1), np.r_[-0.1, np.full(8, 0.1)]):
        c.std_intrinsics = {"lwir": bad}
        write_calib(path, c)
        with pytest.raises(LabError, match="calib.yaml: entry lwir.std_intrinsics must be 9"):
            read_calib(path)


def test_calib_errors_name_the_file(tmp_path):
    with pytest.raises(LabError, match="labkit calibrate"):
        read_calib(tmp_path / "calib.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\nrgb:\n  width: 10\n")
    with pytest.raises(LabError, match="bad.yaml"):
        read_calib(bad)


def test_poses_round_trip_with_invalid_rows(tmp_path):
    rng = np.random.default_rng(0)
    q = geo.quat_normalize(rng.normal(size=(5, 4)))
    T = geo.pose_to_transform(rng.normal(size=(5, 3)), q)
    T[3] = np.nan
    track = PoseTrack(np.arange(5), np.arange(5) * 0.1, T, np.array([1, 1, 1, 0, 1], bool))
    write_poses(tmp_path / "poses.csv", track)
    df = pd.read_csv(tmp_path / "poses.csv")
    assert list(df.columns) == ["frame", "t", "tx", "ty", "tz", "qw", "qx", "qy", "qz", "valid"]
    assert (df.qw.dropna() >= 0).all()
    back = read_poses(tmp_path / "poses.csv")
    np.testing.assert_allclose(back.T_ct[track.valid], T[track.valid], atol=1e-8)
    np.testing.assert_array_equal(back.valid, track.valid)


def test_poses_reject_nan_and_non_unit_quaternions(tmp_path):
    p = tmp_path / "poses.csv"
    p.write_text("frame,t,tx,ty,tz,qw,qx,qy,qz,valid\n0,0,1,2,3,1,0,0,0,1\n1,0.1,1,2,,1,0,0,0,1\n")
    with pytest.raises(LabError, match="row 3"):
        read_poses(p)
    p.write_text("frame,t,tx,ty,tz,qw,qx,qy,qz,valid\n0,0,1,2,3,0.9,0,0,0,1\n")
    with pytest.raises(LabError, match="norm"):
        read_poses(p)


def test_sequence_validation(tmp_path):
    seq = tmp_path / "CITY" / "03"
    for mod in ("rgb", "lwir"):
        (seq / mod).mkdir(parents=True)
    frames = pd.DataFrame({"frame": [0, 1], "t_rgb": [0.0, 0.1], "t_lwir": [0.01, 0.11],
                           "rgb_file": ["rgb/000000.png", "rgb/000001.png"],
                           "lwir_file": ["lwir/000000.png", "lwir/000001.png"]})
    write_frames(seq / "frames.csv", frames)
    assert len(read_frames(seq / "frames.csv")) == 2
    for i in range(2):
        cv2.imwrite(str(seq / "rgb" / f"{i:06d}.png"), np.zeros((4, 4), np.uint8))
    cv2.imwrite(str(seq / "lwir" / "000000.png"), np.zeros((4, 4), np.uint16))
    with pytest.raises(LabError, match="000001.png"):
        validate_sequence(seq)
    cv2.imwrite(str(seq / "lwir" / "000001.png"), np.zeros((4, 4), np.uint16))
    validate_sequence(seq)
    assert resolve_sequence("CITY/03", tmp_path) == (tmp_path / "CITY", "03")
    with pytest.raises(LabError, match="sequences here: 03"):
        resolve_sequence("CITY/07", tmp_path)
    with pytest.raises(LabError, match="DATASET/SEQ"):
        resolve_sequence("CITY", tmp_path)


def test_reports_are_strict_json(tmp_path):
    """NaN and infinities (an unknown drift std, an empty sequence's mean) are written as null:
    strict parsers (jq, JavaScript) refuse Python's NaN."""
    import json

    from labkit.core.fileio import write_json

    def refuse(name):
        raise ValueError(name)

    path = tmp_path / "r.json"
    write_json(path, {"a": float("nan"), "b": [1.5, np.float64(np.inf)], "c": (np.nan, "x"),
                      "d": {"e": -np.inf, "f": 2}})
    doc = json.loads(path.read_text(), parse_constant=refuse)
    assert doc == {"a": None, "b": [1.5, None], "c": [None, "x"], "d": {"e": None, "f": 2}}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary left behind
