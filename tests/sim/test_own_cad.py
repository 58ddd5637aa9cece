"""A lab's own mock-up in the simulator: another CAD (in millimetres, materials the simulator
does not know, no keypoints.json), other rigid-body names, through ingest, align and mask."""

import json

import cv2
import numpy as np
import pytest
import trimesh
import yaml

from labkit.core import geometry as geo
from labkit.core.cad import load_cad
from labkit.core.dataset import read_calib, read_lab
from labkit.core.errors import LabError
from labkit.core.options import RunOptions
from labkit.mocap.motive import read_motive_csv
from labkit.sim.synth import SynthOptions, synthesize
from tests.conftest import run_cli

# A 3U-like bus with two deployed wings and a boom, in mm, standing on its base (z = 0).
PARTS_MM = {
    "bus_foil": [((300, 300, 400), (0, 0, 200))],
    "wing": [((450, 220, 12), (-375, 0, 260)), ((450, 220, 12), (375, 0, 260))],
    "boom": [((30, 30, 200), (80, -60, 500))],
}
COLOURS = {"bus_foil": (0.8, 0.7, 0.3), "wing": (0.1, 0.1, 0.3), "boom": (0.8, 0.8, 0.8)}
MARKERS_MM = {"A": [150, 80, 350], "B": [-150, -40, 120], "C": [60, 150, 30],
              "D": [-90, -150, 300], "E": [95, -75, 600]}


def write_model(folder, markers=MARKERS_MM, keypoints=None, scale=1.0):
    """sat.obj + sat.mtl (one material group per part), markers.json and, if given,
    keypoints.json, all in mm; the model and its markers ``scale`` times PARTS_MM's."""
    folder.mkdir(parents=True, exist_ok=True)
    lines, offset = ["mtllib sat.mtl"], 1
    for material, boxes in PARTS_MM.items():
        lines.append(f"usemtl {material}")
        for extents, centre in boxes:
            box = trimesh.creation.box(np.multiply(extents, scale),
                                       trimesh.transformations.translation_matrix(
                                           np.multiply(centre, scale)))
            lines += [f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in box.vertices]
            lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in box.faces]
            offset += len(box.vertices)
    (folder / "sat.obj").write_text("\n".join(lines) + "\n")
    (folder / "sat.mtl").write_text("".join(
        f"newmtl {m}\nKd {r} {g} {b}\n\n" for m, (r, g, b) in COLOURS.items()))
    if markers is not None:
        (folder / "markers.json").write_text(json.dumps(
            {"markers": {k: list(np.multiply(p, scale)) for k, p in markers.items()}}))
    if keypoints is not None:
        (folder / "keypoints.json").write_text(json.dumps({"points": keypoints}))
    return folder / "sat.obj"


def image_share(dataset, seq):
    """The mean share of the visible images the target covers (truth masks)."""
    masks = sorted((dataset / "truth" / seq / "mask").glob("*.png"))
    return np.mean([np.mean(cv2.imread(str(p), 0) > 0) for p in masks])


def test_the_model_loads_in_metres_with_bounding_box_landmarks(tmp_path):
    cad = load_cad(write_model(tmp_path / "model"), units="mm")
    assert set(cad.part_names) == set(PARTS_MM)
    np.testing.assert_allclose(cad.bounds, [[-0.6, -0.15, 0.0], [0.6, 0.15, 0.6]], atol=1e-9)
    np.testing.assert_allclose(cad.markers[0], [0.15, 0.08, 0.35])
    # No keypoints.json: the 8 corners of the bounding box stand for the model.
    assert len(cad.keypoints) == 0
    corners = cad.landmarks
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(np.sort(np.unique(corners[:, 0])), [-0.6, 0.6])
    np.testing.assert_allclose(np.sort(np.unique(corners[:, 2])), [0.0, 0.6])
    # With its own keypoints (the wing tips and the boom's end), those stand for it.
    tips = {"wing_l": [-600, 0, 260], "wing_r": [600, 0, 260], "boom": [80, -60, 600]}
    own = load_cad(write_model(tmp_path / "kp", keypoints=tips), units="mm")
    np.testing.assert_allclose(own.landmarks, np.array(list(tips.values())) / 1000)


def test_synth_refuses_a_model_without_markers(tmp_path):
    obj = write_model(tmp_path / "model", markers=None)
    r = run_cli(["labkit", "synth", "--out", str(tmp_path / "data"), "--preset", "mini",
                 "--cad", str(obj), "--cad-units", "mm", "-q"])
    assert r.returncode == 2
    assert "markers.json" in r.stderr and "at least 3" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "data").exists()
    with pytest.raises(LabError, match="three different names"):
        SynthOptions(rig_body="Rig", target_body="Rig").check()


@pytest.mark.integration  # synthesizes its own capture
def test_own_cad_and_names_from_synth_to_masks(tmp_path):
    from labkit import sim
    from labkit.imaging.align import align_dataset
    from labkit.imaging.mask import mask_dataset
    from labkit.mocap.ingest import IngestOptions, ingest
    from labkit.sim.score import score
    from tests.mocap.test_ingest import _truth_intrinsics

    obj = write_model(tmp_path / "model")
    preset = sim.Preset("own-cad", 0.5, 10.0, 0.05, 8.0, max_seconds=1.2)
    ds = synthesize(tmp_path / "data", SynthOptions(
        preset=preset, seed=11, cad=obj, cad_units="mm", rig_body="VisIrRig",
        target_body="CubeSat", board_body="Wand"), run=RunOptions(workers=2,
                                                                 progress=False)).dataset
    lab = read_lab(ds)
    assert (lab.rig_body, lab.target_body, lab.board_body) == ("VisIrRig", "CubeSat", "Wand")
    assert (lab.cad, lab.cad_units) == ("cad/sat.obj", "mm")
    assert {p.name for p in (ds / "cad").iterdir()} == {"sat.obj", "sat.mtl", "markers.json"}
    assert set(read_motive_csv(ds / "00" / "mocap.csv").rigid_bodies) == {"VisIrRig",
                                                                         "CubeSat"}
    assert yaml.safe_load((ds / "calib" / "board.yaml").read_text())["rigid_body"] == "Wand"
    # The model stands on the turntable on its base: its z = 0 face is at the turntable's
    # top, 1.0 m up Motive's Y axis, while the wings spin about the vertical.
    truth = read_calib(ds / "truth" / "calib.yaml")
    body = read_motive_csv(ds / "00" / "mocap.csv").rigid_body("CubeSat")
    T_M_cad = body.T_world_body[body.valid] @ truth.T_body_cad
    base = geo.transform_points(T_M_cad[0], np.array([[x, y, 0.0] for x in (-0.15, 0.15)
                                                      for y in (-0.15, 0.15)]))
    np.testing.assert_allclose(base[:, 1], 1.0, atol=0.003)
    wing_tip = geo.transform_points(T_M_cad, np.array([[0.6, 0.0, 0.26]]))[:, 0]
    assert np.ptp(wing_tip[:, 1]) < 0.003 and np.ptp(wing_tip[:, 0]) > 0.05

    _truth_intrinsics(ds)  # the calibration does not see the target: its own tests cover it
    ingest(ds, options=IngestOptions(), run=RunOptions(progress=False))
    s = score(ds)
    # Same bounds as the Jason-1 mini capture's take-clock test: the markers of this model
    # are measured to 1.5 mm ('typical' realism) like Jason-1's.
    for seq in ("00", "01", "02", "03"):
        assert s["poses"][seq]["trans_err_mm_median"] < 5.0, seq
        assert s["poses"][seq]["rot_err_deg_median"] < 0.6, seq
    assert s["handeye"]["body_cad_trans_err_mm"] < 5.0
    assert s["handeye"]["body_cad_rot_err_deg"] < 0.5

    run = RunOptions(seqs=["01"], workers=1, progress=False)
    align_dataset(ds, run=run)
    mask_dataset(ds, run=run)
    masks = score(ds)["masks"]["01"]
    # Rendered from the nominal mm model at the ingested poses, against the physical
    # mock-up's truth masks (0.2 % scale, parts 1 mm off).
    assert masks["iou_mean"] > 0.95


def test_range_scale_outside_the_room_is_refused(tmp_path, jason1, caplog):
    from labkit.sim.synth import range_scale

    assert range_scale(1.0, jason1) == 1.0 and range_scale("auto", jason1) == 1.0
    for bad in (3.5, 0.05):
        with pytest.raises(LabError, match="range scales 0.1 to 3"):
            range_scale(bad, jason1)
    # auto: a model larger than Jason-1 (4.1 m diagonal: 1.89 times) is filmed from
    # farther; one 3 times larger still (5.66) is held to the largest scale, with a warning.
    big = load_cad(write_model(tmp_path / "big", scale=3.0), units="mm")
    jason_diag = np.linalg.norm(np.ptp(jason1.bounds, 0))
    assert range_scale("auto", big) == pytest.approx(
        np.linalg.norm(np.ptp(big.bounds, 0)) / jason_diag)
    assert not caplog.text
    huge = load_cad(write_model(tmp_path / "huge", scale=9.0), units="mm")
    assert range_scale("auto", huge) == 3.0
    assert "5.66 times Jason-1's size" in caplog.text and "fills the images more" in caplog.text
    r = run_cli(["labkit", "synth", "--out", str(tmp_path / "d"), "--range-scale", "x", "-q"])
    assert r.returncode == 2 and "--range-scale 'x'" in r.stderr and "Traceback" not in r.stderr


def test_the_room_grows_with_range_scales_above_one():
    from labkit.sim.room import room_parts
    from labkit.sim.synth import room_scale

    city, big = room_parts(), room_parts(room_scale(2.5))
    assert room_scale(0.3) == 1.0
    np.testing.assert_allclose(city["walls"].bounds, [[-4.025, 0, -4.025], [4.025, 3.225,
                                                                             4.025]])
    np.testing.assert_allclose(big["walls"].bounds, 2.5 * city["walls"].bounds)
    np.testing.assert_allclose(big["stand"].bounds, city["stand"].bounds)


@pytest.mark.integration  # synthesizes its own capture
def test_a_large_mock_up_is_filmed_from_farther_in_a_larger_room(mini, tmp_path):
    """A 4.1 m model with --range-scale auto (1.89): City's 3.8 m sequence at 7.2 m, inside
    a room grown to match; the model fills the images as Jason-1 does, and ingest, align
    and mask work at 7.2 m."""
    from labkit import sim
    from labkit.core.dataset import read_poses
    from labkit.imaging.align import align_dataset
    from labkit.imaging.mask import mask_dataset
    from labkit.mocap.ingest import ingest
    from labkit.sim.score import score
    from tests.mocap.test_ingest import _truth_intrinsics

    obj = write_model(tmp_path / "model", scale=3.0)
    k = 3.0 * np.linalg.norm([1.2, 0.3, 0.6]) / np.linalg.norm(np.ptp(load_cad(
        "jason1.obj").bounds, 0))
    preset = sim.Preset("large", 0.5, 10.0, 0.05, 8.0, max_seconds=1.2)
    ds = synthesize(tmp_path / "data", SynthOptions(
        preset=preset, seed=12, cad=obj, cad_units="mm", range_scale="auto"),
        run=RunOptions(workers=2, progress=False)).dataset
    T = read_poses(ds / "truth" / "00" / "poses.csv").T_ct
    middle = np.array([0.0, 0.0, 0.3 * 3.0])
    assert np.median(np.linalg.norm(geo.transform_points(T, middle[None])[:, 0], axis=1)) \
        == pytest.approx(3.8 * k, rel=0.03)
    for seq in ("00", "03"):
        assert 0.5 < image_share(ds, seq) / image_share(mini, seq) < 2.0, seq
    _truth_intrinsics(ds)
    ingest(ds, run=RunOptions(progress=False))
    run = RunOptions(seqs=["00"], workers=1, progress=False)
    align_dataset(ds, run=run)
    mask_dataset(ds, run=run)
    s = score(ds)
    # The own-model test's bounds at City's ranges, the position's scaled by k: an angular
    # error of the calibration or the hand-eye moves the target k times farther at k times
    # the range.  The stated sigma must scale with it (a sigma left at City's scale would
    # put the spread near 1.5 k).
    assert s["poses"]["00"]["trans_err_mm_median"] < 5.0 * k
    assert s["poses"]["00"]["rot_err_deg_median"] < 0.6
    assert s["poses"]["00"]["normalised_error_spread_pos"] < 2.2
    assert s["masks"]["00"]["iou_mean"] > 0.95
    assert s["align"]["00"]["err_px_median"] < 1.0


@pytest.mark.integration  # synthesizes its own capture
def test_a_small_mock_up_is_filmed_at_ranges_scaled_to_its_size(mini, tmp_path):
    """A 24 cm model with --range-scale auto: the rig films it from City's ranges times its
    size over Jason-1's, so it fills the images as Jason-1 does, and ingest, align and mask
    work at 14 cm."""
    from labkit import sim
    from labkit.core.dataset import read_poses
    from labkit.imaging.align import align_dataset
    from labkit.imaging.mask import mask_dataset
    from labkit.mocap.ingest import ingest
    from labkit.sim.score import score
    from tests.mocap.test_ingest import _truth_intrinsics

    obj = write_model(tmp_path / "model", scale=0.2)
    jason = load_cad("jason1.obj").bounds
    k = np.linalg.norm([0.24, 0.06, 0.12]) / np.linalg.norm(jason[1] - jason[0])
    preset = sim.Preset("small", 0.5, 10.0, 0.05, 8.0, max_seconds=2.0)
    ds = synthesize(tmp_path / "data", SynthOptions(
        preset=preset, seed=11, cad=obj, cad_units="mm", range_scale="auto"),
        run=RunOptions(workers=2, progress=False)).dataset
    assert json.loads((ds / "truth" / "lab.json").read_text())["range_scale"] == \
        pytest.approx(k)
    # Sequence 00 is City's 3.8 m: the camera is 3.8 k from the model's middle.
    T = read_poses(ds / "truth" / "00" / "poses.csv").T_ct
    middle = np.array([0.0, 0.0, 0.06])
    assert np.median(np.linalg.norm(geo.transform_points(T, middle[None])[:, 0], axis=1)) \
        == pytest.approx(3.8 * k, rel=0.03)

    for seq in ("00", "03"):
        assert 0.5 < image_share(ds, seq) / image_share(mini, seq) < 2.0, seq
    _truth_intrinsics(ds)
    ingest(ds, run=RunOptions(progress=False))
    run = RunOptions(seqs=["01"], workers=1, progress=False)  # City's 1.1 m: 14 cm here
    align_dataset(ds, run=run)
    mask_dataset(ds, run=run)
    s = score(ds)
    assert s["poses"]["01"]["trans_err_mm_median"] < 3.0
    assert s["masks"]["01"]["iou_mean"] > 0.9
    assert s["align"]["01"]["err_px_median"] < 1.0
    # Close up the visible camera sees parts of the target the thermal one does not (half
    # of it here): those pixels have no thermal correspondence, and the score leaves them
    # out, whatever align put there.
    path = ds / "01" / "lwir_aligned" / "samples.npy"
    samples = np.load(path)
    lwir = read_calib(ds / "calib.yaml").lwir
    off = ((samples[:, 3:5] < 0) | (samples[:, 3:5] >= [lwir.width, lwir.height])).any(1)
    assert off.mean() > 0.3
    samples[off, 3:5] = 1e4
    np.save(path, samples)
    assert score(ds)["align"]["01"]["err_px_median"] < 1.0
