"""Kalibr and ROS exports, checked with OpenCV on the exported numbers alone."""

import cv2
import numpy as np
import pytest
import yaml

from calib.export import _project, export
from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.dataset import RigCalibration
from labkit.core.errors import LabError

CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _rig(lwir_dist, rgb_dist=(-0.2, 0.1, 0.0005, -0.0003, 0.0)):
    rgb = Camera(744, 490, np.array([[820.0, 0, 371], [0, 822, 246], [0, 0, 1]]), rgb_dist)
    lwir = Camera(640, 512, np.array([[700.0, 0, 322], [0, 701, 254], [0, 0, 1]]), lwir_dist)
    R = geo.axis_angle_to_matrix(np.array([0.004, -0.01, 0.02]))
    return RigCalibration(rgb, lwir, R, np.array([-0.06, 0.002, 0.001]))


def _kalibr_pixels(entry, rays):
    fx, fy, cx, cy = entry["intrinsics"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    d = np.array(entry["distortion_coeffs"])
    if entry["distortion_model"] == "radtan":
        uv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)
    else:
        uv, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, d)
    return uv.reshape(-1, 2)


def test_kalibr_refit_of_a_k3_lens_is_reported_and_true(tmp_path):
    calib = _rig((-0.35, 0.2, 0.001, -0.0005, -0.08))
    (path,), notes = export(calib, "kalibr", tmp_path)
    chain = yaml.safe_load(path.read_text())
    # cam0 had k3 = 0: exported as it is, nothing refitted.
    assert chain["cam0"]["distortion_coeffs"] == list(calib.rgb.dist[:4])
    assert chain["cam0"]["intrinsics"] == [820.0, 822.0, 371.0, 246.0]
    assert len(notes) == 1 and notes[0].startswith("lwir: refitted")
    reported = float(notes[0].split("largest difference ")[1].split(" px")[0])
    assert reported <= 1.0 and path.read_text().startswith("# lwir: refitted")
    # Independent: every pixel's true ray (OpenCV, full model) through Kalibr's model.
    cam = calib.lwir
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, 57), np.linspace(0, cam.height - 1, 41))
    uv = np.c_[u.ravel(), v.ravel()]
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, criteria=CRIT)
    rays = np.c_[xy.reshape(-1, 2), np.ones(len(uv))]
    err = np.linalg.norm(_kalibr_pixels(chain["cam1"], rays) - uv, axis=1)
    assert err.max() <= reported + 0.02
    np.testing.assert_allclose(chain["cam1"]["T_cn_cnm1"], calib.T_lwir_rgb)


@pytest.mark.parametrize("model", ["radtan", "equi"])
def test_the_refits_jacobian_is_the_derivative_of_its_pixels(model):
    """OpenCV's Jacobian columns, as the refit picks them, against central differences."""
    rng = np.random.default_rng(4)
    rays = np.c_[rng.uniform(-0.5, 0.5, (30, 2)), np.ones(30)]
    params = np.array([700.0, 701.0, 322.0, 254.0, -0.3, 0.1, 0.001, -0.0005])
    _, J = _project(model, params, rays)
    steps = np.maximum(np.abs(params), 1e-3) * 1e-6
    numeric = np.stack([(_project(model, params + h * e, rays)[0]
                         - _project(model, params - h * e, rays)[0]).ravel() / (2 * h)
                        for h, e in zip(steps, np.eye(len(params)), strict=True)], axis=1)
    np.testing.assert_allclose(J, numeric, rtol=1e-5, atol=1e-4)


def test_kalibr_refuses_a_lens_no_four_coefficients_hold(tmp_path):
    calib = _rig((-0.5, 1.5, 0.0, 0.0, -6.0, 0.3, 1.0, -4.0))
    with pytest.raises(LabError, match="Kalibr cannot hold this 640x512 lens"):
        export(calib, "kalibr", tmp_path)
    assert not (tmp_path / "camchain.yaml").exists()


def test_ros_stereo_pair_rectifies_to_equal_rows(tmp_path):
    calib = _rig((-0.3, 0.12, 0.001, -0.0005, -0.02))
    paths, notes = export(calib, "ros", tmp_path)
    info = {p.name.split("_")[0]: yaml.safe_load(p.read_text()) for p in paths}
    assert any("sizes differ" in n for n in notes)
    rng = np.random.default_rng(2)
    p_rgb = np.c_[rng.uniform(-0.4, 0.4, (50, 2)), rng.uniform(2, 5, 50)]
    rect = {}
    for name, cam_T in (("rgb", np.eye(4)), ("lwir", calib.T_lwir_rgb)):
        d = info[name]
        K = np.array(d["camera_matrix"]["data"]).reshape(3, 3)
        D = np.array(d["distortion_coefficients"]["data"])
        R = np.array(d["rectification_matrix"]["data"]).reshape(3, 3)
        P = np.array(d["projection_matrix"]["data"]).reshape(3, 4)
        p = p_rgb @ cam_T[:3, :3].T + cam_T[:3, 3]
        raw, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, D)
        rect[name] = cv2.undistortPoints(raw, K, D, R=R, P=P, criteria=CRIT).reshape(-1, 2)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    P2 = np.array(info["lwir"]["projection_matrix"]["data"]).reshape(3, 4)
    # Rectified rows agree, and the disparity is fx * B / Z (stereo_image_proc's model).
    np.testing.assert_allclose(rect["rgb"][:, 1], rect["lwir"][:, 1], atol=1e-6)
    R1 = np.array(info["rgb"]["rectification_matrix"]["data"]).reshape(3, 3)
    z = (p_rgb @ R1.T)[:, 2]
    np.testing.assert_allclose(rect["rgb"][:, 0] - rect["lwir"][:, 0], -P2[0, 3] / z, atol=1e-6)
    assert info["lwir"]["projection_matrix"]["data"][0] == info["rgb"]["projection_matrix"][
        "data"][0]
