"""labkit register: T_body_cad from the images, against the simulator's truth."""

import json
import shutil
from pathlib import Path

import numpy as np
import trimesh

from labkit.core.dataset import read_calib, write_calib
from labkit.imaging.register import silhouette_samples
from labkit.sim.score import body_cad_normalised_errors, score
from tests.conftest import run_cli


def test_register_improves_the_marker_fit_and_states_its_uncertainty(mini_copy, tmp_path):
    ds = str(mini_copy)
    shutil.copy(mini_copy / "truth" / "calib.yaml", mini_copy / "calib.yaml")
    r = run_cli(["labkit.apps.cli", "ingest", "--data", ds, "-q"])
    assert r.returncode == 0, r.stderr
    assert "run labkit register" in r.stdout
    markers = score(mini_copy)
    r = run_cli(["labkit.apps.cli", "register", "--data", ds, "--frames", "8", "-q"])
    assert r.returncode == 0, r.stderr
    assert "T_body_cad registered from" in r.stdout and "mock-up scale" in r.stdout
    assert "each camera alone, from both: rgb" in r.stdout
    registered = score(mini_copy)
    rep = json.loads((mini_copy / "register_report.json").read_text())
    # Each camera's own solution is a solve of part of the same evidence: near the pooled one.
    for offset in rep["per_camera_offset"].values():
        assert offset["mm"] < 5 * rep["sigma_mm"] and offset["deg"] < 5 * rep["sigma_deg"]
    assert rep["camera_note"] is None and "cameras disagree" not in r.stdout
    h0, h1 = markers["handeye"], registered["handeye"]
    # The marker fit is off by tenths of a degree (markers 1.5 mm off on a 30 cm body);
    # the images of both cameras pull it in.
    assert h1["body_cad_rot_err_deg"] < 0.8 * h0["body_cad_rot_err_deg"]
    assert h1["body_cad_trans_err_mm"] < 2.0
    assert h1["body_cad_rot_err_deg"] < 3 * np.sqrt(3) * rep["sigma_deg"]
    # The mock-up is 0.18 % smaller than its CAD ('typical' realism): the fitted scale finds
    # it, within its stated sigma (rendered at the scale of the last round, not at 1).
    true_scale = json.loads((mini_copy / "truth" / "lab.json").read_text())["mockup_scale"]
    # score whitens T_body_cad's error with the covariance of the step that wrote it.
    T_true = read_calib(mini_copy / "truth" / "calib.yaml").T_body_cad
    ingested = json.loads((mini_copy / "ingest_report.json").read_text())
    for h, T, cov in ((h0, ingested["T_body_cad"], ingested["T_body_cad_covariance"]),
                      (h1, rep["T_body_cad"], rep["covariance_T_body_cad"])):
        expected = body_cad_normalised_errors(np.array(T), T_true, np.array(cov))
        assert np.allclose((h["body_cad_normalised_error_pos"],
                            h["body_cad_normalised_error_att"]), expected, rtol=1e-9)
    assert abs(true_scale - 1) > 0.001
    assert abs(rep["scale"] - true_scale) < min(0.001, 2 * rep["scale_std"])
    for seq in ("00", "03"):
        assert registered["poses"][seq]["rot_err_deg_median"] < \
            markers["poses"][seq]["rot_err_deg_median"]
        # Honest or pessimistic: on 8 frames a sequence the sequences' scatter is wide.
        for poses in ("poses", "poses_lwir"):  # the thermal camera's sigma is rewritten too
            assert 0.3 < registered[poses][seq]["normalised_error_spread_att"] < 2.0
    # A model that is not the mock-up's is refused in one line, and nothing is rewritten.
    before = (mini_copy / "calib.yaml").read_bytes()
    box = tmp_path / "box.obj"
    trimesh.creation.box((0.6, 0.6, 0.6)).export(box)
    r = run_cli(["labkit.apps.cli", "register", "--data", ds, "--cad", str(box), "--frames",
                 "4", "-q"])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "wrong model" in r.stderr or "mock-up's model" in r.stderr
    assert (mini_copy / "calib.yaml").read_bytes() == before


def test_register_says_when_the_cameras_disagree(mini_copy):
    """A thermal camera 4 mm off where calib.yaml has it: its outline evidence wants another
    T_body_cad than the visible camera's, and the summary says so (pooling alone would only
    split the difference)."""
    ds = str(mini_copy)
    calib = read_calib(mini_copy / "truth" / "calib.yaml")
    calib.t_lwir_rgb = calib.t_lwir_rgb + np.array([0.004, 0.0, 0.0])
    write_calib(mini_copy / "calib.yaml", calib)
    r = run_cli(["labkit.apps.cli", "ingest", "--data", ds, "-q"])
    assert r.returncode == 0, r.stderr
    r = run_cli(["labkit.apps.cli", "register", "--data", ds, "--frames", "8", "-q"])
    assert r.returncode == 0, r.stderr
    rep = json.loads((mini_copy / "register_report.json").read_text())
    assert rep["per_camera_offset"]["lwir"]["mm"] > 1.0, rep["per_camera_offset"]
    assert rep["camera_note"].startswith("the cameras disagree: lwir alone is")
    assert rep["camera_note"] in r.stdout and "T_lwir_rgb" in r.stdout


def _move_part(obj: Path, out: Path, material: str, shift: np.ndarray) -> Path:
    """Copy an OBJ (with its MTL and json files) with one material's vertices shifted."""
    out.mkdir()
    for f in obj.parent.iterdir():
        shutil.copy(f, out / f.name)
    lines, current = [], None
    for line in obj.read_text().splitlines():
        if line.startswith("usemtl"):
            current = line.split()[1]
        if line.startswith("v ") and current == material:
            v = np.array(line.split()[1:4], float) + shift
            line = "v " + " ".join(f"{c:.9f}" for c in v)
        lines.append(line)
    (out / obj.name).write_text("\n".join(lines) + "\n")
    return out / obj.name


def test_register_finds_a_part_the_cad_has_elsewhere(mini_copy, tmp_path):
    """The CAD's dish 10 mm off the mock-up's, sideways at the bus top (0.6 m from its
    base): --fit-parts finds which way it sits and keeps T_body_cad, which a rigid fit
    tilts."""
    ds = str(mini_copy)
    shutil.copy(mini_copy / "truth" / "calib.yaml", mini_copy / "calib.yaml")
    r = run_cli(["labkit.apps.cli", "ingest", "--data", ds, "-q"])
    assert r.returncode == 0, r.stderr
    shift = np.array([0.0, 0.010, 0.0])
    cad = _move_part(mini_copy / "cad" / "jason1.obj", tmp_path / "moved", "dish", shift)
    truth = json.loads((mini_copy / "truth" / "lab.json").read_text())
    args = ["labkit.apps.cli", "register", "--data", ds, "--frames", "8", "-q", "--cad",
            str(cad)]
    r = run_cli([*args, "--fit-parts"])
    assert r.returncode == 0, r.stderr
    rep = json.loads((mini_copy / "register_report.json").read_text())
    parts = score(mini_copy)["handeye"]
    # The mock-up's dish is truth's offset from its array frame (the simulator's reference,
    # the largest part); the CAD's is 10 mm beside it.  At half resolution a pixel of edge
    # bias is 2.5 mm at 1.15 m, and few of the dish's outline samples have its own surface
    # behind them for 4 px, so the offsets' prior (2 mm) keeps about half of the 10 mm: the
    # moved axis comes out significant, the others not (docs/ingest.md).
    assert rep["reference_part"] == "array_frame"
    expected = 1000 * (np.array(truth["mockup_part_offsets_m"]["dish"]) - shift)
    found = np.array(rep["part_offsets_mm"]["dish"])
    sigma = np.array(rep["part_offsets_sigma_mm"]["dish"])
    assert found[1] < -2 * sigma[1] and expected[1] < -9, (found, sigma, expected)
    assert np.all(np.abs(found[[0, 2]]) < 3 * sigma[[0, 2]]), (found, sigma)
    r = run_cli(args)
    assert r.returncode == 0, r.stderr
    rigid = score(mini_copy)["handeye"]
    assert parts["body_cad_rot_err_deg"] < 0.7 * rigid["body_cad_rot_err_deg"], (parts, rigid)
    r = run_cli([*args, "--fit-parts", "--reference-part", "hull"])
    assert r.returncode == 2 and "no part 'hull'" in r.stderr and "array_frame" in r.stderr
    r = run_cli([*args, "--reference-part", "dish"])
    assert r.returncode == 2 and "add --fit-parts" in r.stderr


def test_silhouette_samples_keep_a_part_only_where_its_own_surface_is_behind():
    """Solar cells 2 px inside their frame's left edge: without part ids the sample on that
    edge counts; with them it goes (another part's surface is within the width behind it),
    and a sample on the top edge, where the frame reaches 10 px in, stays."""
    depth = np.zeros((40, 40))
    depth[10:30, 10:30] = 2.0  # the panel, at 2 m
    parts = np.ones((40, 40), np.uint8)  # frame
    parts[20:28, 12:28] = 2  # cells
    uv = np.array([[10.0, 24.0], [20.0, 10.0]])  # (x, y): on the left edge, on the top edge
    normals = np.array([[-1.0, 0.0], [0.0, -1.0]])  # outward
    assert silhouette_samples(depth, uv, normals, 4.0).tolist() == [True, True]
    assert silhouette_samples(depth, uv, normals, 4.0, parts=parts).tolist() == [False, True]


def test_register_needs_ingest_first(mini_copy):
    calib = read_calib(mini_copy / "truth" / "calib.yaml")
    calib.T_body_cad = None
    write_calib(mini_copy / "calib.yaml", calib)
    r = run_cli(["labkit.apps.cli", "register", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "run labkit ingest first" in r.stderr, r.stderr
