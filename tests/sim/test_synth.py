"""The simulated laboratory (mini preset) against its own truth and independent checks."""

import hashlib
import json

import cv2
import numpy as np
import pytest

from labkit.core import geometry as geo
from labkit.core.cad import load_cad
from labkit.core.dataset import read_calib, read_frames, read_poses, sequences, validate_sequence
from labkit.core.errors import LabError
from labkit.core.options import RunOptions
from labkit.mocap.motive import read_motive_csv
from labkit.render import Renderer
from labkit.sim.synth import SynthOptions, synthesize


def _digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_frame_counts(mini):
    assert sequences(mini) == ["00", "01", "02", "03"]
    for cap in ("calib", "00", "01", "02", "03"):
        frames = validate_sequence(mini / cap)
        assert len(frames) >= 20
        assert (frames.t_lwir - frames.t_rgb).abs().max() < 0.05
    calib = read_calib(mini / "truth" / "calib.yaml")
    assert calib.rgb.size == (372, 245) and calib.lwir.size == (320, 256)
    assert 0.04 <= np.linalg.norm(calib.t_lwir_rgb) <= 0.07
    assert np.degrees(geo.rotation_angle(calib.R_lwir_rgb)) < 2.0
    assert 0.01 <= calib.lwir_lag <= 0.03 and 0.02 <= calib.time_offset <= 0.08
    lwir = cv2.imread(str(mini / "00" / "lwir" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert lwir.dtype == np.uint16 and lwir.max() < 2**14
    assert (mini / "reports" / "synth_preview.png").is_file()
    assert (mini / "calib" / "board.yaml").is_file() and (mini / "cad" / "jason1.obj").is_file()


@pytest.mark.integration  # synthesizes two captures
def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    """A short capture (calibration and sequences, as the mini preset's but fewer frames)
    written by one worker and by two: the same bytes."""
    from labkit import sim

    preset = sim.Preset("bytes", 0.5, 10.0, 0.05, 1.0, max_seconds=0.5)
    options = SynthOptions(preset=preset, seed=3)
    one, two = (synthesize(tmp_path / str(w), options,
                           run=RunOptions(workers=w, progress=False)).dataset for w in (1, 2))
    assert _digest(one) == _digest(two)


def _interp(T, t_src, t_query):
    """Pose interpolation (SLERP + linear) of (N, 4, 4) samples at t_query."""
    i = np.clip(np.searchsorted(t_src, t_query) - 1, 0, len(t_src) - 2)
    u = (t_query - t_src[i]) / (t_src[i + 1] - t_src[i])
    p0, q0 = geo.transform_to_pose(T[i])
    p1, q1 = geo.transform_to_pose(T[i + 1])
    return geo.pose_to_transform(p0 + u[:, None] * (p1 - p0), geo.slerp(q0, q1, u))


@pytest.mark.parametrize("seq", ["00", "02"])
def test_motive_export_parses_back_to_the_true_poses(mini, seq):
    truth = read_calib(mini / "truth" / "calib.yaml")
    take = read_motive_csv(mini / seq / "mocap.csv")
    assert set(take.rigid_bodies) == {"Jason1", "CameraRig"}
    assert take.frame_rate == 120.0 and take.header["Length Units"] == "Millimeters"
    body, rig = take.rigid_body("Jason1"), take.rigid_body("CameraRig")
    ok = body.valid & rig.valid
    assert 0 < (~body.valid).sum() < len(body.valid) / 2  # occlusion gaps exist
    T_M_cad = body.T_world_body[ok] @ truth.T_body_cad
    T_M_cam = rig.T_world_body[ok] @ truth.T_rig_cam
    frames = read_frames(mini / seq / "frames.csv")
    t_mocap = frames.t_rgb.to_numpy() + truth.time_offset
    T_ct = geo.invert_transform(_interp(T_M_cam, take.time[ok], t_mocap)) @ \
        _interp(T_M_cad, take.time[ok], t_mocap)
    true = read_poses(mini / "truth" / seq / "poses.csv").T_ct
    dt = np.linalg.norm(T_ct[:, :3, 3] - true[:, :3, 3], axis=1)
    dr = np.degrees(geo.rotation_angle(np.swapaxes(T_ct[:, :3, :3], 1, 2) @ true[:, :3, :3]))
    # Only marker noise (0.2 mm) through the rigid fits remains: its rotation part, times the
    # 1-4 m lever arm to the target, gives millimetres; a wrong convention would give metres.
    assert np.median(dt) < 0.004 and np.median(dr) < 0.15


def test_truth_masks_match_renders_of_truth_poses(mini, jason1):
    """The truth masks are the physical mock-up's (drawn again from the seed: 'typical'
    realism makes it 0.2 % off its CAD's scale, parts a millimetre off)."""
    from labkit.sim.realism import REALISM, draw_physical_lab
    from labkit.sim.room import BoardSpec

    truth = read_calib(mini / "truth" / "calib.yaml")
    poses = read_poses(mini / "truth" / "03" / "poses.csv")
    lab = draw_physical_lab(REALISM["typical"], jason1, BoardSpec.default("chessboard")
                            .markers(), seed=3)
    assert lab.mockup_scale == json.loads((mini / "truth" / "lab.json").read_text())[
        "mockup_scale"]
    with Renderer(truth.rgb) as r:
        r.add_object("target", lab.mockup)
        for i in (0, len(poses) // 2, len(poses) - 1):
            rendered = r.render({"target": poses.T_ct[i]}).mask
            mask = cv2.imread(str(mini / "truth" / "03" / "mask" / f"{i:06d}.png"), 0) > 0
            iou = (rendered & mask).sum() / (rendered | mask).sum()
            assert iou > 0.99  # the stand may hide a few target pixels in the raw scene


def test_keypoints_project_onto_the_truth_silhouette(mini):
    cad = load_cad(mini / "cad" / "jason1.obj")
    truth = read_calib(mini / "truth" / "calib.yaml")
    poses = read_poses(mini / "truth" / "00" / "poses.csv")
    hits = total = 0
    for i in range(0, len(poses), 7):
        mask = cv2.imread(str(mini / "truth" / "00" / "mask" / f"{i:06d}.png"), 0)
        mask = cv2.dilate(mask, np.ones((5, 5), np.uint8)) > 0
        uv = truth.rgb.project(geo.transform_points(poses.T_ct[i], cad.keypoints))
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < mask.shape[1] - 0.5) & (uv[:, 1] >= 0) & \
                 (uv[:, 1] < mask.shape[0] - 0.5)
        for u, v in np.round(uv[inside]).astype(int):
            hits += mask[v, u]
            total += 1
    assert total > 20 and hits / total > 0.95


def test_heated_bus_is_warmer_than_the_room_in_lwir(mini):
    truth = read_calib(mini / "truth" / "calib.yaml")
    poses = read_poses(mini / "truth" / "01" / "poses_lwir.csv")
    img = cv2.imread(str(mini / "01" / "lwir" / "000005.png"), cv2.IMREAD_UNCHANGED)
    u, v = np.round(truth.lwir.project(geo.transform_points(
        poses.T_ct[5], np.array([[0.0, 0.0, 0.15]])))[0]).astype(int)
    bus = float(np.median(img[v - 2:v + 3, u - 2:u + 3]))
    room = float(np.median(img))
    assert bus > room + 300  # ~25 K hotter at ~60 counts/K, less the MLI's emissivity


def test_score_reports_missing_then_exact_and_perturbed_products(mini, tmp_path):
    import shutil

    from labkit.core.dataset import write_calib
    from labkit.sim.score import score

    ds = tmp_path / "CITY"
    shutil.copytree(mini / "truth", ds / "truth")
    res = score(ds)
    assert res["calib"]["rgb"]["focal_err_pct"] is None
    assert res["poses"]["03"]["trans_err_mm_mean"] is None
    calib = read_calib(ds / "truth" / "calib.yaml")
    calib.rgb.K[0, 0] *= 1.002
    calib.rgb.K[1, 1] *= 1.002
    calib.time_offset += 0.0015
    write_calib(ds / "calib.yaml", calib)
    (ds / "03").mkdir()
    shutil.copy(ds / "truth" / "03" / "poses.csv", ds / "03" / "poses.csv")
    shutil.copytree(ds / "truth" / "03" / "mask", ds / "03" / "mask")
    res = score(ds)
    assert res["calib"]["rgb"]["focal_err_pct"] == pytest.approx(0.2, rel=1e-6)
    assert res["calib"]["lwir"]["focal_err_pct"] == pytest.approx(0.0, abs=1e-9)
    assert res["calib"]["stereo"]["rot_err_deg"] == pytest.approx(0.0, abs=1e-6)
    assert res["sync"]["time_offset_err_ms"] == pytest.approx(1.5, rel=1e-6)
    assert res["poses"]["03"]["trans_err_mm_max"] == pytest.approx(0.0, abs=1e-3)
    assert res["masks"]["03"]["iou_min"] == 1.0
    assert res["align"]["03"]["err_px_median"] is None


def test_lighting_schedule_is_in_the_images_and_the_truth(mini):
    """truth/SS/lighting.csv states the schedule; the floodlight on the target makes the
    sunlit target brighter than the eclipsed one in the raw visible images; chinet-eval's
    spans follow the file."""
    import pandas as pd

    from eval.sequences import lighting_spans, spans_from_flags
    from labkit.sim import lighting_schedule

    np.testing.assert_array_equal(lighting_schedule(5, 0.5), [1, 1, 0, 0, 0])
    assert lighting_schedule(4, 1.0).all() and not lighting_schedule(4, 0.0).any()
    frames = read_frames(mini / "03" / "frames.csv")
    sunlit = pd.read_csv(mini / "truth" / "03" / "lighting.csv")["sunlight"].to_numpy()
    np.testing.assert_array_equal(sunlit, lighting_schedule(len(frames.t_rgb), 0.5))
    target = []
    for i in (0, len(sunlit) - 1):
        img = cv2.imread(str(mini / "03" / frames.rgb_file[i]), cv2.IMREAD_GRAYSCALE)
        mask = cv2.imread(str(mini / "truth" / "03" / "mask" / f"{i:06d}.png"), 0) > 0
        target.append(img[mask].mean())
    assert target[0] > 1.2 * target[1]
    t = frames.t_rgb - frames.t_rgb[0]
    spans = lighting_spans(mini, "03", t)
    assert [s[2] for s in spans] == ["sunlight", "eclipse"]
    assert spans[1][0] == pytest.approx(t[int(sunlit.sum())])
    assert spans_from_flags(np.arange(4.0), np.array([0, 0, 1, 1], bool)) == [
        (0.0, 2.0, "eclipse"), (2.0, 3.0, "sunlight")]


@pytest.mark.integration  # synthesizes two captures
def test_exposure_time_blurs_what_moves_and_nothing_else(tmp_path):
    """A 50 ms exposure and a 15 ms bolometer time constant on the spinning mock-up at 1.1 m
    (01: static rig): the room stays exactly as it was; the target is smeared along its
    motion, horizontal in the image (the turntable spins about the vertical), so its
    horizontal gradients drop more than its vertical ones.  At 6 deg/s the smear is small:
    0.3 deg in 50 ms, about 2 px at the solar-array tips and a fraction of one on the bus."""
    from labkit import sim

    preset = sim.Preset("blur", 0.5, 10.0, 0.05, 0.5, max_seconds=0.6)
    run = RunOptions(workers=2, progress=False)
    sharp = synthesize(tmp_path / "a", SynthOptions(preset=preset, seed=2, exposure_ms=0,
                                                     lwir_tau_ms=0), run=run).dataset
    blurred = synthesize(tmp_path / "b", SynthOptions(preset=preset, seed=2, exposure_ms=50,
                                                       lwir_tau_ms=15), run=run).dataset
    digests = [_digest(d / "truth") for d in (sharp, blurred)]
    assert digests[0].pop("lab.json") != digests[1].pop("lab.json")
    assert digests[0] == digests[1]
    labs = [json.loads((d / "truth" / "lab.json").read_text()) for d in (sharp, blurred)]
    assert [(lab.pop("exposure_ms"), lab.pop("lwir_tau_ms")) for lab in labs] == \
        [(0, 0), (50, 15)]
    assert labs[0] == labs[1]
    loss = {1: [], 0: []}  # relative loss of gradient energy near the target, per axis
    for i in range(0, 6, 2):
        name = f"{i:06d}.png"
        a = cv2.imread(str(sharp / "01" / "rgb" / name), 0).astype(np.float32)
        b = cv2.imread(str(blurred / "01" / "rgb" / name), 0).astype(np.float32)
        target = cv2.imread(str(sharp / "truth" / "01" / "mask" / name), 0) > 0
        near = cv2.dilate(target.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        assert (a == b)[~near].all()  # the static room is untouched, noise included
        assert np.percentile(np.abs(a - b)[target], 99) >= 3
        for axis in (1, 0):
            sel = near[:, :-1] if axis == 1 else near[:-1]
            loss[axis].append(1 - np.abs(np.diff(b, axis=axis))[sel].mean()
                              / np.abs(np.diff(a, axis=axis))[sel].mean())
        la, lb = (cv2.imread(str(d / "01" / "lwir" / name), cv2.IMREAD_UNCHANGED).astype(float)
                  for d in (sharp, blurred))
        assert np.median(np.abs(la - lb)) == 0 and np.abs(la - lb).max() > 50
    assert np.mean(loss[1]) > 0.005 and np.mean(loss[1]) > 2 * np.mean(loss[0])


def test_the_realism_level_sets_the_blur_unless_given():
    assert SynthOptions(lab_realism="ideal").blur_ms() == (0.0, 0.0)
    assert SynthOptions().blur_ms() == (10.0, 10.0)
    assert SynthOptions(lab_realism="poor", lwir_tau_ms=0).blur_ms() == (20.0, 0)
    # mini's approaches are ten times faster than the lab's: sharp unless asked.
    assert SynthOptions(preset="mini").blur_ms() == (0.0, 0.0)
    assert SynthOptions(preset="mini", exposure_ms=5).blur_ms() == (5, 0.0)


def test_exposure_longer_than_half_a_frame_is_refused():
    with pytest.raises(LabError, match="--exposure-ms must be 0 to half the frame period"):
        SynthOptions(preset="mini", exposure_ms=80).check()
