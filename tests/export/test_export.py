"""labkit export, checked by readers written here from each format's specification (not
from our writers), by evo's own readers and APE, and by rendering the model into the BOP
camera."""

import json
import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.distance import pdist

from labkit.core import geometry as geo
from labkit.core.cad import load_cad
from labkit.core.camera import Camera
from labkit.core.dataset import PoseTrack, read_calib, read_frames, read_poses, write_poses
from labkit.core.errors import LabError
from labkit.export import ExportOptions, export_dataset
from tests.conftest import run_cli
from tests.export.conftest import QUIET

TOL_M, TOL_RAD = 1e-9, 1e-7


def _assert_same_poses(T_got: np.ndarray, T_want: np.ndarray) -> None:
    assert T_got.shape == T_want.shape
    assert np.abs(T_got[:, :3, 3] - T_want[:, :3, 3]).max() <= TOL_M
    R_rel = T_got[:, :3, :3].transpose(0, 2, 1) @ T_want[:, :3, :3]
    angle = np.arccos(np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angle.max() <= TOL_RAD


def _truth(ds, seq="03", camera=""):
    tr = read_poses(ds / seq / f"poses{camera}.csv")
    return tr, tr.T_ct[tr.valid]


def _export(ds, fmt, out, **kw):
    return export_dataset(ds, options=ExportOptions(format=fmt, out=out, **kw), run=QUIET)


# ----------------------------------------------------------------------------------- BOP
def test_bop_scene_reads_back_to_our_poses_and_matches_a_pinhole_render(masked, tmp_path):
    rep = _export(masked, "bop", tmp_path / "bop", modality="rgbt")
    # The generated Jason-1 has open parts: warned, the diameter still from its vertices.
    assert any("not watertight" in w for w in rep["warnings"])
    tr, T_want = _truth(masked)
    scene = tmp_path / "bop" / "test" / "000003"
    gt = json.loads((scene / "scene_gt.json").read_text())
    cams = json.loads((scene / "scene_camera.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    assert list(gt) == [str(f) for f in tr.frame[tr.valid]] == list(cams) == list(info)
    assert rep["splits"]["test"]["03"] == len(gt)
    # The spec: cam_R_m2c row-major, cam_t_m2c in mm, P_m2i = K [R | t].
    T_got = np.stack([np.block([[np.array(v[0]["cam_R_m2c"]).reshape(3, 3),
                                 np.array(v[0]["cam_t_m2c"]).reshape(3, 1) / 1000.0],
                                [np.zeros((1, 3)), np.ones((1, 1))]]) for v in gt.values()])
    assert {v[0]["obj_id"] for v in gt.values()} == {1}
    _assert_same_poses(T_got, T_want)

    K = np.array(next(iter(cams.values()))["cam_K"]).reshape(3, 3)
    root_cam = json.loads((tmp_path / "bop" / "camera.json").read_text())
    assert (root_cam["fx"], root_cam["cy"]) == (K[0, 0], K[1, 2])
    calib = read_calib(masked / "calib.yaml")
    pinhole = Camera(calib.rgb.width, calib.rgb.height, K, np.zeros(5))
    from labkit.render import Renderer

    with Renderer(pinhole) as r:
        r.add_object("target", load_cad(masked / "cad" / "jason1.obj"))
        for k, im_id in enumerate(gt):
            mask = cv2.imread(str(scene / "mask" / f"{int(im_id):06d}_000000.png"), 0) > 0
            visib = cv2.imread(str(scene / "mask_visib" / f"{int(im_id):06d}_000000.png"), 0)
            assert (visib > 0).sum() == mask.sum()
            want = r.render({"target": T_got[k]}).mask
            iou = (mask & want).sum() / (mask | want).sum()
            assert iou >= 0.95, (im_id, iou)
            ys, xs = np.nonzero(mask)
            e = info[im_id][0]
            assert e["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(),
                                       ys.max() - ys.min()]
            assert e["px_count_visib"] == mask.sum() and e["visib_fract"] == 1.0
            rgb = cv2.imread(str(scene / "rgb" / f"{int(im_id):06d}.png"), cv2.IMREAD_UNCHANGED)
            gray = cv2.imread(str(scene / "gray" / f"{int(im_id):06d}.png"),
                              cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (*mask.shape, 3) and gray.dtype == np.uint16


def test_bop_model_is_in_mm_with_the_spec_diameter(masked, tmp_path, jason1):
    import trimesh

    _export(masked, "bop", tmp_path / "bop")
    ply = trimesh.load(tmp_path / "bop" / "models" / "obj_000001.ply", process=False)
    info = json.loads((tmp_path / "bop" / "models" / "models_info.json").read_text())["1"]
    np.testing.assert_allclose(ply.bounds, jason1.bounds * 1000, atol=1e-3)
    v = np.asarray(ply.vertices, np.float64)
    assert info["diameter"] == pytest.approx(pdist(v).max(), abs=1e-3)
    assert info["size_x"] == pytest.approx(np.ptp(v[:, 0]), abs=1e-3)
    assert info["symmetries_discrete"] == [] == info["symmetries_continuous"]
    head = (tmp_path / "bop" / "models" / "obj_000001.ply").read_text().split("end_header")[0]
    assert "format ascii" in head and "property float nx" in head


def test_pinhole_view_sees_only_image_pixels_and_is_a_true_undistortion():
    cam = Camera(640, 480, np.array([[500.0, 0, 330], [0, 505, 235], [0, 0, 1]]),
                 np.array([-0.4, 0.25, 0.001, -0.002, -0.1]))
    pin, mx, my = cam.pinhole_inside()
    assert mx.min() >= 0 and my.min() >= 0 and mx.max() <= 639 and my.max() <= 479
    # Independent: a pinhole pixel's ray, projected by OpenCV through the lens, lands on
    # the map's sample.
    uv = np.array([[0, 0], [639, 0], [0, 479], [639, 479], [320, 240], [17, 300]], np.float64)
    rays = np.c_[(uv - pin.K[:2, 2]) / pin.K[[0, 1], [0, 1]], np.ones(len(uv))]
    got, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    iu, iv = uv[:, 0].astype(int), uv[:, 1].astype(int)
    np.testing.assert_allclose(got.reshape(-1, 2), np.c_[mx[iv, iu], my[iv, iu]], atol=1e-2)


# -------------------------------------------------------------------------------- SPEED+
def _quat2dcm(q):
    """SPEED+ utilities' quat2dcm (scalar first, passive), written from its definition."""
    q0, q1, q2, q3 = q / np.linalg.norm(q)
    return np.array([
        [2 * q0**2 - 1 + 2 * q1**2, 2 * q1 * q2 + 2 * q0 * q3, 2 * q1 * q3 - 2 * q0 * q2],
        [2 * q1 * q2 - 2 * q0 * q3, 2 * q0**2 - 1 + 2 * q2**2, 2 * q2 * q3 + 2 * q0 * q1],
        [2 * q1 * q3 + 2 * q0 * q2, 2 * q2 * q3 - 2 * q0 * q1, 2 * q0**2 - 1 + 2 * q3**2]])


@pytest.mark.parametrize("modality", ["rgb", "lwir"])
def test_speedplus_labels_project_like_the_challenge_utilities(masked, tmp_path, modality,
                                                               jason1):
    out = tmp_path / "sp"
    _export(masked, "speedplus", out, modality=modality, splits={"train": ["03"]})
    suffix = "" if modality == "rgb" else "_lwir"
    tr, T_want = _truth(masked, camera=suffix)
    labels = json.loads((out / "train.json").read_text())
    cam = json.loads((out / "camera.json").read_text())
    assert not (out / "test.json").exists() and len(labels) == len(T_want)
    # SPEED+'s projection: p_cam = dcm(q)^T p + r, then the camera matrix (and distortion).
    T_got = np.stack([np.block([[_quat2dcm(np.array(lab["q_vbs2tango_true"])).T,
                                 np.array(lab["r_Vo2To_vbs_true"]).reshape(3, 1)],
                                [np.zeros((1, 3)), np.ones((1, 1))]]) for lab in labels])
    _assert_same_poses(T_got, T_want)
    calib = read_calib(masked / "calib.yaml").camera(modality)
    np.testing.assert_array_equal(np.array(cam["cameraMatrix"]), calib.K)
    assert (cam["Nu"], cam["Nv"]) == calib.size and cam["fx"] / cam["ppx"] == calib.K[0, 0]
    frames = read_frames(masked / "03" / "frames.csv")
    first = frames.index[frames.frame == int(labels[0]["filename"][3:9])][0]
    src = masked / "03" / frames[f"{modality}_file"][first]
    assert (out / "images" / labels[0]["filename"]).read_bytes() == src.read_bytes()


# ---------------------------------------------------------------------- TUM, KITTI, EuRoC
def test_trajectories_read_back_by_spec_readers_and_by_evo(masked, tmp_path):
    from evo.tools import file_interface as fi

    tr, T_want = _truth(masked)
    t_want = tr.t[tr.valid]
    for fmt in ("tum", "kitti", "euroc"):
        _export(masked, fmt, tmp_path / fmt)
    tum = np.loadtxt(tmp_path / "tum" / "03.tum")  # t tx ty tz qx qy qz qw
    kitti = np.loadtxt(tmp_path / "kitti" / "poses" / "03.txt").reshape(-1, 3, 4)
    times = np.loadtxt(tmp_path / "kitti" / "sequences" / "03" / "times.txt")
    euroc_path = tmp_path / "euroc" / "03" / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    euroc = np.loadtxt(euroc_path, delimiter=",", comments="#")  # ns, p, q w x y z
    np.testing.assert_allclose(tum[:, 0], t_want, atol=1e-9)
    np.testing.assert_allclose(times, t_want, atol=1e-9)
    np.testing.assert_allclose(euroc[:, 0] * 1e-9, t_want, atol=1e-9)
    _assert_same_poses(geo.pose_to_transform(tum[:, 1:4], tum[:, [7, 4, 5, 6]]), T_want)
    _assert_same_poses(np.concatenate([kitti, np.tile([[[0, 0, 0, 1.0]]], (len(kitti), 1, 1))],
                                      1), T_want)
    _assert_same_poses(geo.pose_to_transform(euroc[:, 1:4], euroc[:, 4:8]), T_want)
    # evo's readers: the same poses.
    for traj in (fi.read_tum_trajectory_file(str(tmp_path / "tum" / "03.tum")),
                 fi.read_euroc_csv_trajectory(str(euroc_path)),
                 fi.read_kitti_poses_file(str(tmp_path / "kitti" / "poses" / "03.txt"))):
        _assert_same_poses(np.stack(traj.poses_se3), T_want)


# ----------------------------------------------------------------- chinet-eval and evo APE
def _perturbed(ds, tmp_path):
    """A copy of the dataset whose 03/poses.csv is a noisy estimate of the truth: exported,
    it stands for an estimator's predictions in each format."""
    est = tmp_path / "EST"
    shutil.copytree(ds, est, ignore=shutil.ignore_patterns("masked", "lwir_aligned", "truth",
                                                           "0[0-2]"))
    tr = read_poses(ds / "03" / "poses.csv")
    rng = np.random.default_rng(11)
    dT = geo.make_transform(geo.axis_angle_to_matrix(rng.normal(0, 0.02, (len(tr), 3))),
                            rng.normal(0, 0.05, (len(tr), 3)))
    write_poses(est / "03" / "poses.csv", PoseTrack(tr.frame, tr.t, dT @ tr.T_ct, tr.valid))
    return est


def _eval(masked, pred, out):
    r = run_cli(["eval.cli", "--seq", "CITY/03", "--predictions", str(pred), "--data-root",
                 str(masked.parent), "--out", str(out)])
    assert r.returncode == 0, r.stderr
    return json.loads((out / "metrics.json").read_text())["CITY/03"]


def test_chinet_eval_reads_every_export_format_and_agrees_with_evo(masked, tmp_path):
    from evo.core import metrics, sync
    from evo.tools import file_interface as fi

    est = _perturbed(masked, tmp_path)
    files = {}
    for fmt, rel in (("tum", "03.tum"), ("kitti", "poses/03.txt"),
                     ("euroc", "03/mav0/state_groundtruth_estimate0/data.csv"),
                     ("bop", "test/000003/scene_gt.json"), ("speedplus", "test.json")):
        _export(est, fmt, tmp_path / fmt)
        files[fmt] = tmp_path / fmt / rel
    files["poses.csv"] = est / "03" / "poses.csv"
    got = {fmt: _eval(masked, path, tmp_path / f"res_{fmt}") for fmt, path in files.items()}
    for fmt, m in got.items():
        assert m["frames"] == got["poses.csv"]["frames"] > 0, fmt
        assert m["dt_mean_m"] == pytest.approx(got["poses.csv"]["dt_mean_m"], abs=1e-9), fmt
        assert m["dq_mean_deg"] == pytest.approx(got["poses.csv"]["dq_mean_deg"], abs=1e-6)

    _export(masked, "tum", tmp_path / "gt_tum")
    ref = fi.read_tum_trajectory_file(str(tmp_path / "gt_tum" / "03.tum"))
    est_traj = fi.read_tum_trajectory_file(str(files["tum"]))
    ref, est_traj = sync.associate_trajectories(ref, est_traj, max_diff=0.02)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est_traj))
    stats = ape.get_all_statistics()
    assert stats["mean"] == pytest.approx(got["tum"]["dt_mean_m"], abs=1e-6)
    assert stats["median"] == pytest.approx(got["tum"]["dt_median_m"], abs=1e-6)


def test_a_file_of_no_known_format_exits_2(masked, tmp_path):
    bad = tmp_path / "preds.json"
    bad.write_text(json.dumps({"poses": [1, 2, 3]}))
    r = run_cli(["eval.cli", "--seq", "CITY/03", "--predictions", str(bad), "--data-root",
                 str(masked.parent), "--out", str(tmp_path / "res")])
    assert r.returncode == 2 and "cannot tell its pose format" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- bad input
def test_bop_without_masks_names_labkit_mask(masked, tmp_path):
    ds = tmp_path / "CITY"
    shutil.copytree(masked, ds, ignore=shutil.ignore_patterns("mask", "masked"))
    r = run_cli(["labkit", "export", "--data", str(ds), "--format", "bop", "--out",
                 str(tmp_path / "bop"), "--seq", "03", "-q"])
    assert r.returncode == 2 and "labkit mask" in r.stderr
    assert not (tmp_path / "bop").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".bop")]


def test_an_output_folder_with_another_export_or_other_files_is_refused(masked, tmp_path):
    out = tmp_path / "out"
    _export(masked, "tum", out)
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(LabError, match="already holds a labkit tum export"):
        _export(masked, "kitti", out)
    assert sorted(p.name for p in out.iterdir()) == before
    _export(masked, "kitti", out, overwrite=True)
    assert (out / "poses" / "03.txt").is_file() and not (out / "03.tum").exists()
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    with pytest.raises(LabError, match="holds no labkit export"):
        _export(masked, "tum", other, overwrite=True)


def test_rgbt_outside_bop_and_unknown_split_are_refused(masked, tmp_path):
    with pytest.raises(LabError, match="holds one camera"):
        _export(masked, "speedplus", tmp_path / "a", modality="rgbt")
    with pytest.raises(LabError, match="SPEED\\+ splits are"):
        _export(masked, "speedplus", tmp_path / "b", splits={"training": ["03"]})
