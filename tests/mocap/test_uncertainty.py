"""Ground-truth uncertainty: the first-order propagation against Monte Carlo with exact
matrix exponentials (scipy), and the robot-world solve's refusals."""

import numpy as np
import pandas as pd
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from labkit.core import covariance
from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.errors import LabError
from labkit.mocap import uncertainty as unc


def _exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponentials of (..., 6) twists (omega, v) from their 4x4 generators, by
    scipy's expm: (..., 4, 4)."""
    G = np.zeros(xi.shape[:-1] + (4, 4))
    G[..., :3, :3] = geo.skew(xi[..., :3])
    G[..., :3, 3] = xi[..., 3:]
    return expm(G)


def _pose(rng, dist=3.0):
    R = Rotation.random(random_state=rng).as_matrix()
    return geo.make_transform(R, rng.normal(0, 0.3, 3) + [0, 0, dist])


def test_adjoint_moves_a_twist_across_a_transform():
    rng = np.random.default_rng(0)
    A, xi = _pose(rng), rng.normal(0, 0.05, 6)
    np.testing.assert_allclose(A @ _exp(xi) @ geo.invert_transform(A),
                               _exp(geo.adjoint(A) @ xi), atol=1e-12)


@pytest.mark.integration
def test_body_cad_and_hand_eye_sigma_match_monte_carlo():
    """T_ct Y^-1 (Y Exp(xi)) and inv(X Exp(xi)) ...: the predicted per-axis position and
    attitude sigma against the scatter of 20000 exactly perturbed poses."""
    rng = np.random.default_rng(1)
    T_ct = _pose(rng)[None]
    L = rng.normal(size=(6, 6)) * np.r_[[np.radians(0.2)] * 3, [0.001] * 3][:, None]
    cov = L @ L.T / 6
    xi = rng.multivariate_normal(np.zeros(6), cov, 20000)
    for eta, P in ((unc.body_cad_eta(T_ct, cov), T_ct[0] @ _exp(xi)),
                   (unc.handeye_eta(T_ct, cov), _exp(-xi) @ T_ct[0])):
        pos_var, att_var = unc.camera_errors(T_ct, eta)
        np.testing.assert_allclose(np.std(P[:, :3, 3] - T_ct[0, :3, 3], axis=0),
                                   np.sqrt(pos_var[0]), rtol=0.03)
        rot = geo.matrix_to_axis_angle(P[:, :3, :3] @ T_ct[0, :3, :3].T)
        assert np.sqrt(np.mean(rot**2)) == pytest.approx(np.sqrt(att_var[0]), rel=0.03)


@pytest.mark.integration
def test_a_cameras_sigma_moves_to_the_other_camera_like_monte_carlo():
    """Poses perturbed in the visible camera's frame and moved to the thermal camera
    (T_lwir_rgb Exp(eta) T_ct): their scatter there is what the moved covariance says."""
    rng = np.random.default_rng(3)
    T_ct, L_ext = _pose(rng)[None], geo.make_transform(
        Rotation.from_euler("xyz", [1.0, -2.0, 0.5], degrees=True).as_matrix(),
        [-0.05, 0.002, 0.001])
    L = rng.normal(size=(6, 6)) * np.r_[[np.radians(0.2)] * 3, [0.001] * 3][:, None]
    cov = L @ L.T / 6
    eta = rng.multivariate_normal(np.zeros(6), cov, 20000)
    P = L_ext @ _exp(eta) @ T_ct[0]
    T_lwir = L_ext @ T_ct[0]
    pos_var, att_var = unc.camera_errors(T_lwir[None], covariance.moved(cov[None], L_ext))
    np.testing.assert_allclose(np.std(P[:, :3, 3] - T_lwir[:3, 3], axis=0),
                               np.sqrt(pos_var[0]), rtol=0.03)
    rot = geo.matrix_to_axis_angle(P[:, :3, :3] @ T_lwir[:3, :3].T)
    assert np.sqrt(np.mean(rot**2)) == pytest.approx(np.sqrt(att_var[0]), rel=0.03)


def test_sync_sigma_is_the_motion_during_the_offset_error():
    """A target turning at 6 deg/s about the camera's y axis 3 m away, a 2 ms offset sigma:
    the position sigma along x is speed x sigma."""
    t = np.arange(0, 5, 0.1)
    R = geo.axis_angle_to_matrix(np.outer(np.radians(6.0) * t, [0, 1, 0]))
    T = geo.make_transform(R, np.tile([0, 0, 3.0], (len(t), 1)))
    pos_var, _ = unc.camera_errors(T, unc.sync_eta(t, T, np.ones(len(t), bool), 0.002))
    # The origin sits on the rotation axis: it does not move, the attitude does.
    assert np.sqrt(pos_var[5:-5]).max() < 1e-9
    T[:, :3, 3] += np.c_[np.zeros(len(t)), np.zeros(len(t)), 0.05 * t]  # 5 cm/s approach
    pos_var, att_var = unc.camera_errors(T, unc.sync_eta(t, T, np.ones(len(t), bool), 0.002))
    np.testing.assert_allclose(np.sqrt(pos_var[5:-5, 2]), 0.05 * 0.002, rtol=1e-3)
    np.testing.assert_allclose(np.sqrt(3 * att_var[5:-5]), np.radians(6.0) * 0.002, rtol=1e-3)


@pytest.mark.integration
def test_marker_fit_covariance_matches_repeated_fits():
    """The covariance of T_body_model from K noisy markers against the scatter of rigid
    fits (Kabsch, scipy's align_vectors) of many noisy copies."""
    rng = np.random.default_rng(2)
    model = np.array([[0.12, -0.12, 0.52], [-0.12, -0.12, 0.37], [-0.12, 0.12, 0.05],
                      [0.12, 0.05, 0.12], [-0.07, 0.07, 0.65]])
    sigma = 0.0015
    meas = model + rng.normal(0, sigma, (4000,) + model.shape)
    c_m, c_d = model.mean(0), meas.mean(1)
    R = np.stack([Rotation.align_vectors(m - c, model - c_m)[0].as_matrix()
                  for m, c in zip(meas, c_d, strict=True)])
    t = c_d - R @ c_m  # meas = T model
    xis = np.c_[geo.matrix_to_axis_angle(R), t]
    rms = np.sqrt(np.mean(np.sum((model + rng.normal(0, sigma, (200000, 5, 3))
                                  - model) ** 2, -1)) * (3 * 5 - 6) / (3 * 5))
    cov = unc.marker_fit_covariance(model, rms)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), xis.std(0), rtol=0.08)


def _board_views(axes_deg, rng):
    """Synthetic calibration capture: a static camera (at the mocap origin) sees a 9x6
    board turning about the given axes; returns solve_sync's inputs and the true
    T_bb_board."""
    cam = Camera(744, 490, np.array([[820.0, 0, 371.5], [0, 821, 244.5], [0, 0, 1]]))
    grid = np.stack(np.meshgrid(np.arange(9), np.arange(6)), -1).reshape(-1, 2) * 0.06
    obj = np.c_[grid - grid.mean(0), np.zeros(len(grid))].astype(np.float32)
    t_m = np.arange(0.0, 12.0, 1 / 120)
    phase = 2 * np.pi * t_m / 6.0
    rotvec = np.zeros((len(t_m), 3))
    for k, amp in enumerate(axes_deg):
        rotvec[:, k] = np.radians(amp) * np.sin(phase * (k + 1) + k)
    T_M_board = geo.make_transform(geo.axis_angle_to_matrix(rotvec),
                                   np.c_[0.1 * np.sin(phase), 0.05 * np.cos(phase),
                                         np.full(len(t_m), 1.6)])
    Y = geo.make_transform(geo.axis_angle_to_matrix([0.02, -0.01, 0.03]), [0.01, 0.2, -0.01])
    T_M_bb = T_M_board @ geo.invert_transform(Y)
    t_cam = np.arange(1.0, 11.0, 0.2)
    idx = np.searchsorted(t_m, t_cam)
    T_cam_board = T_M_board[idx]  # the camera is the mocap frame (and the rig)
    views = [(obj, cam.project(geo.transform_points(T, obj.astype(np.float64)))
              .astype(np.float32)) for T in T_cam_board]
    T_M_rig = np.broadcast_to(np.eye(4), (len(t_m), 4, 4)).copy()
    Y0 = Y @ geo.make_transform(geo.axis_angle_to_matrix([0.003, 0.0, -0.002]),
                                [0.002, -0.001, 0.0015])
    return (t_m[idx], views, T_cam_board, cam, t_m, T_M_rig, T_M_bb, Y0), Y


def test_board_pattern_is_solved_against_its_rigid_body():
    from labkit.mocap.ingest import IngestOptions, solve_sync

    args, Y = _board_views((25, 20, 15), np.random.default_rng(3))
    sync = solve_sync(*args, IngestOptions(time_offset=0.0, smooth_s=0.0))
    dt = 1000 * np.linalg.norm(sync.T_bb_board[:3, 3] - Y[:3, 3])
    dr = np.degrees(geo.rotation_angle(sync.T_bb_board[:3, :3].T @ Y[:3, :3]))
    assert dt < 0.05 and dr < 0.005  # noise-free views: the truth, not the 2 mm start
    np.testing.assert_allclose(sync.T_rig_cam, np.eye(4), atol=1e-5)


def test_a_board_turned_about_one_axis_is_refused_with_how_to_capture_it():
    from labkit.mocap.ingest import IngestOptions, solve_sync

    args, _ = _board_views((25, 0, 0), np.random.default_rng(4))
    with pytest.raises(LabError, match="turning the board about at least two different axes"):
        solve_sync(*args, IngestOptions(time_offset=0.0, smooth_s=0.0))


def test_a_sigma_table_from_before_the_stereo_source_still_reads(tmp_path):
    """poses_sigma.csv as ingest wrote it before the stereo and intrinsics sources: those
    read as 0; a table missing any other column is refused, naming the file and the
    column."""
    cols = [c for c in unc.SIGMA_COLUMNS if not c.startswith(("stereo_", "intrinsics_"))]
    (tmp_path / "old.csv").write_text(",".join(cols) + "\n" + ",".join(["1"] * len(cols)) + "\n")
    table = unc.read_sigma(tmp_path / "old.csv")
    assert table.stereo_att_deg.tolist() == [0.0] and table.sigma_x_mm.tolist() == [1.0]
    assert table.intrinsics_x_mm.tolist() == [0.0]
    (tmp_path / "bad.csv").write_text(",".join(cols[:-1]) + "\n" + ",".join(["1"] *
                                                                            (len(cols) - 1)))
    with pytest.raises(LabError, match=f"bad.csv: missing column.*{cols[-1]}"):
        unc.read_sigma(tmp_path / "bad.csv")


def test_the_advice_for_t_body_cad_follows_where_it_came_from():
    """A ground truth that T_body_cad keeps above the goals: after ingest (the marker fit)
    the advice is to register it; after labkit register the budget says it is registered
    already, and the advice is the images' (a poor-realism capture's summary told the user
    to run register again after register)."""
    source_mm = {"handeye": 0.5, "body_cad": 2.7, "sync": 0.0, "mocap": 0.4, "stereo": 0.0,
                 "intrinsics": 0.3}
    row = {"frame": 0, "sigma_att_deg": 0.2}
    for s, mm in source_mm.items():
        row |= {f"{s}_{a}_mm": mm for a in unc.AXES} | {f"{s}_att_deg": 0.2 * (s == "body_cad")}
    total = np.sqrt(sum(mm ** 2 for mm in source_mm.values()))
    row |= {f"sigma_{a}_mm": total for a in unc.AXES}
    sigma = pd.DataFrame([row])[unc.SIGMA_COLUMNS]
    T = geo.make_transform(np.eye(3), [0.0, 0.0, 3.8])[None]
    valid = np.ones(1, bool)
    ingested = unc.budget_lines(unc.error_budget(sigma, T, valid))
    registered = unc.budget_lines(unc.error_budget(sigma, T, valid, body_cad_from="images"))
    assert "body_cad dominates" in ingested[0] and "run labkit register" in ingested[1]
    assert "run labkit register" not in registered[1]
    assert "registered from the images already" in registered[1]
