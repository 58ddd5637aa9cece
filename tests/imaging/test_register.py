"""labkit register: T_body_cad from the images, against the simulator's truth."""

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.dataset import read_calib, read_frames, read_poses, write_calib
from labkit.core.options import CadSpec
from labkit.imaging import register
from labkit.imaging.refine import contour_samples
from labkit.imaging.register import RegisterOptions, silhouette_samples
from labkit.sim.score import body_cad_normalised_errors, score
from tests.conftest import run_cli


def test_register_improves_the_marker_fit_and_states_its_uncertainty(
        mini_truth_ingested, ingested_on_truth, tmp_path):
    ds = str(ingested_on_truth)
    assert "run labkit register" in (mini_truth_ingested.parent / "ingest.txt").read_text()
    markers = score(ingested_on_truth)
    r = run_cli(["labkit.apps.cli", "register", "--data", ds, "--frames", "8", "--rigid",
                 "-q"])
    assert r.returncode == 0, r.stderr
    assert "T_body_cad registered (rigid) from" in r.stdout and "mock-up scale" in r.stdout
    assert "each camera alone, from both: rgb" in r.stdout
    assert "faint" not in r.stdout  # --faint-edge is off by default
    registered = score(ingested_on_truth)
    rep = json.loads((ingested_on_truth / "register_report.json").read_text())
    # Each camera's own solution is a solve of part of the same evidence: near the pooled one.
    for offset in rep["per_camera_offset"].values():
        assert offset["mm"] < 5 * rep["sigma_mm"] and offset["deg"] < 5 * rep["sigma_deg"]
    # Cameras that agree are not flagged.  The thermal camera at half resolution, on 8
    # frames a sequence, leaves its own T_body_cad 0.1-0.2 deg uncertain (its limit is
    # wider than the floors'); the visible camera holds most of the evidence.
    assert rep["camera_note"] is None and "cameras disagree" not in r.stdout
    lwir = rep["per_camera_offset"]["lwir"]
    assert lwir["limit_deg"] > 2 * RegisterOptions(fit_parts=False).camera_bias()[1]
    h0, h1 = markers["handeye"], registered["handeye"]
    # The marker fit is off by tenths of a degree (markers 1.5 mm off on a 30 cm body);
    # the images of both cameras pull it in.
    assert h1["body_cad_rot_err_deg"] < 0.8 * h0["body_cad_rot_err_deg"]
    assert h1["body_cad_trans_err_mm"] < 2.0
    assert h1["body_cad_rot_err_deg"] < 3 * np.sqrt(3) * rep["sigma_deg"]
    # The mock-up is 0.18 % smaller than its CAD ('typical' realism): the fitted scale finds
    # it, within its stated sigma (rendered at the scale of the last round, not at 1).
    lab = json.loads((ingested_on_truth / "truth" / "lab.json").read_text())
    true_scale = lab["mockup_scale"]
    # score whitens T_body_cad's error with the covariance of the step that wrote it.
    T_true = read_calib(ingested_on_truth / "truth" / "calib.yaml").T_body_cad
    ingested = json.loads((ingested_on_truth / "ingest_report.json").read_text())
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
    before = (ingested_on_truth / "calib.yaml").read_bytes()
    box = tmp_path / "box.obj"
    trimesh.creation.box((0.6, 0.6, 0.6)).export(box)
    r = run_cli(["labkit.apps.cli", "register", "--data", ds, "--cad", str(box), "--frames",
                 "4", "-q"])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "wrong model" in r.stderr or "mock-up's model" in r.stderr
    assert (ingested_on_truth / "calib.yaml").read_bytes() == before


def test_register_says_when_the_cameras_disagree(mini_copy, tmp_path):
    """A thermal camera 6 mm off where calib.yaml has it: its outline evidence wants another
    T_body_cad than the visible camera's, further than its own noise allows, and the
    summary says so (pooling alone would only split the difference).  Each camera is
    registered alone, matched again at its own estimate: a solve of the evidence matched
    at the pooled estimate saw only what lay within the last search, 1.3 times the limit
    here.  At half resolution on 8 frames a sequence, 2 mm is flagged too
    (docs/ingest.md).  The CAD here is
    the mock-up's with its materials merged: a CAD of one part is fitted rigidly without
    being told, and the advice is then the rig's, not a rigid fit."""
    ds = str(mini_copy)
    cad = _one_part(mini_copy / "cad" / "jason1.obj", tmp_path / "one_part")
    calib = read_calib(mini_copy / "truth" / "calib.yaml")
    calib.t_lwir_rgb = calib.t_lwir_rgb + np.array([0.006, 0.0, 0.0])
    write_calib(mini_copy / "calib.yaml", calib)
    r = run_cli(["labkit.apps.cli", "ingest", "--data", ds, "-q"])
    assert r.returncode == 0, r.stderr
    r = run_cli(["labkit.apps.cli", "register", "--data", ds, "--frames", "8", "--cad",
                 str(cad), "-q"])
    assert r.returncode == 0, r.stderr
    assert "T_body_cad registered (rigid) from" in r.stdout
    rep = json.loads((mini_copy / "register_report.json").read_text())
    assert rep["fit"] == "rigid" and rep["options"]["fit_parts"] is False
    assert rep["options"]["frames"] == 8
    lwir = rep["per_camera_offset"]["lwir"]
    assert lwir["mm"] > 3 * lwir["limit_mm"], rep["per_camera_offset"]
    assert rep["camera_note"].startswith("the cameras disagree: lwir alone is")
    assert rep["camera_note"] in r.stdout and "T_lwir_rgb" in r.stdout


def test_a_camera_whose_own_fit_is_only_noisy_is_not_flagged():
    """A camera alone whose T_body_cad differs from the pooled one by noise alone (Gaussian,
    per axis the 1-sigma its frames leave, here a half-resolution camera on few frames) is
    within its limit 99 times in 100, and so is one whose offset is its own bias alone
    (per axis 1-sigma RegisterOptions.camera_bias); an offset beyond the limit names the
    camera."""
    rng = np.random.default_rng(0)
    noise_mm, noise_deg = 0.5, 0.06
    mm = np.linalg.norm(rng.normal(0, noise_mm, (20000, 3)), axis=1)
    deg = np.linalg.norm(rng.normal(0, noise_deg, (20000, 3)), axis=1)
    no_floor = register._camera_limit(RegisterOptions(camera_bias_mm=0.0, camera_bias_deg=0.0),
                                      noise_mm, noise_deg)
    assert 0.008 < np.mean(mm > no_floor["limit_mm"]) < 0.012
    assert 0.008 < np.mean(deg > no_floor["limit_deg"]) < 0.012
    cfg = RegisterOptions()
    limit = register._camera_limit(cfg, noise_mm, noise_deg)
    assert np.mean(mm > limit["limit_mm"]) < 0.01 and np.mean(deg > limit["limit_deg"]) < 0.01
    no_noise = register._camera_limit(cfg, 0.0, 0.0)
    mm = np.linalg.norm(rng.normal(0, cfg.camera_bias()[0], (20000, 3)), axis=1)
    deg = np.linalg.norm(rng.normal(0, cfg.camera_bias()[1], (20000, 3)), axis=1)
    assert 0.008 < np.mean(mm > no_noise["limit_mm"]) < 0.012
    assert 0.008 < np.mean(deg > no_noise["limit_deg"]) < 0.012
    offsets = {"rgb": {"mm": 0.1, "deg": 0.01} | register._camera_limit(cfg, 0.0, 0.0),
               "lwir": {"mm": 1.5, "deg": 0.01} | limit}
    assert register._camera_note(offsets, cfg) is None
    offsets["lwir"]["mm"] = 1.1 * limit["limit_mm"]
    assert register._camera_note(offsets, cfg).startswith("the cameras disagree: lwir alone")


def test_the_floors_grow_with_the_pixels_footprint_on_the_mock_up():
    """Two frames, 2 m and 4 m away, each seen through a 1000 px and a 500 px lens: views of
    2, 4, 4 and 8 mm a pixel (500, 250, 250, 125 px a metre), each weighing as its px/m
    squared in a pooled fit, so a pixel of edge bias moves the pose 1125 / 390625 m =
    2.88 mm.  Each floor grows by the footprint over the reference (the city captures'),
    and not below the floors measured there: the part fit's as its square in position and
    its 1.5th power in attitude, a rigid fit's as the footprint in position (docs/ingest.md,
    session 44)."""
    def frame(z):
        return {"T_cam_cad": (geo.make_transform(np.eye(3), [0.1, 0.0, z]),) * 2}

    cameras = (Camera(100, 100, np.diag([1000.0, 1000.0, 1.0])),
               Camera(100, 100, np.diag([500.0, 500.0, 1.0])))
    assert register.pixel_footprint_mm([frame(2.0), frame(4.0)], cameras) == \
        pytest.approx(2.88)
    for fit_parts, (p_mm, p_deg) in ((True, (2.0, 1.5)), (False, (1.0, 1.5))):
        base = RegisterOptions(fit_parts=fit_parts, subpixel_edges=False)
        coarse = replace(base, footprint_mm=2 * base.reference_footprint_mm)
        assert coarse.floor_mm() == pytest.approx(2 ** p_mm * base.floor_mm())
        assert coarse.floor_deg() == pytest.approx(2 ** p_deg * base.floor_deg())
        fine = replace(base, footprint_mm=0.5 * base.reference_footprint_mm)
        assert (fine.floor_mm(), fine.floor_deg()) == (base.floor_mm(), base.floor_deg())
    told = RegisterOptions(footprint_power=(1.0, 1.0), footprint_mm=4.4, systematic_mm=0.5)
    assert told.floor_mm() == pytest.approx(1.0)


def test_the_cameras_scatter_counts_only_where_it_exceeds_the_floors():
    """The floors and the cameras' scatter measure one error (docs/ingest.md, session 44):
    a scatter within the floors in every direction leaves the floors; one that exceeds
    them along a direction is kept there, so the result bounds the scatter and, over the
    floored unknowns, the floors (in the Loewner order), and is no larger than their sum;
    an unknown without a floor (an edge bias) keeps its scatter; and the answer does not
    depend on the unknowns' units."""
    floors = np.diag([4.0, 1.0, 0.0])
    within = np.outer([1.0, 0.5, 0.3], [1.0, 0.5, 0.3])  # (0.25 + 0.25) of the floors
    out = register._systematic(floors, within)
    assert np.allclose(out[:2, :2], floors[:2, :2]) and out[2, 2] == within[2, 2]
    beyond = np.outer([4.0, 1.0, 2.0], [4.0, 1.0, 2.0])
    out = register._systematic(floors, beyond)
    assert np.linalg.eigvalsh(out - beyond).min() > -1e-9
    assert np.linalg.eigvalsh(out[:2, :2] - floors[:2, :2]).min() > -1e-9
    assert np.linalg.eigvalsh(floors + beyond - out).min() > -1e-9
    # Along the scatter's direction in units of the floors, it is the scatter's.
    along = np.linalg.solve(floors[:2, :2], beyond[:2, 0])
    assert along @ out[:2, :2] @ along == pytest.approx(along @ beyond[:2, :2] @ along)
    units = np.diag([1000.0, 1.0, 1.0])  # the first unknown in other units
    assert np.allclose(register._systematic(units @ floors @ units, units @ beyond @ units),
                       units @ out @ units)


def test_the_subsets_scatter_is_the_cluster_robust_covariance_of_the_pooled_fit():
    """The sequences' and the cameras' scatter is the sandwich covariance with each subset
    a cluster (docs/ingest.md, session 45): on a linear least-squares problem it is
    clustered_covariance's over the pooled residuals, whatever the subsets' information,
    and the squared standard error of the subsets' mean only when their information is
    equal (a sequence at a third of the range has about ten times the others')."""
    from types import SimpleNamespace

    from labkit.core.covariance import clustered_covariance

    rng = np.random.default_rng(3)
    u = register.Unknowns(n_parts=1, reference=0, fit_scale=False, fit_parts=False, n_cam=2)
    A = rng.normal(size=(40, u.size))
    for gain in (1.0, 10.0):
        designs = [A * (gain if i == 1 else 1.0) for i in range(4)]
        targets = [D @ rng.normal(size=u.size) + rng.normal(size=len(D)) for D in designs]
        solutions = {str(i): SimpleNamespace(x=np.linalg.lstsq(D, b, rcond=None)[0], jac=D)
                     for i, (D, b) in enumerate(zip(designs, targets, strict=True))}
        J, b = np.vstack(designs), np.concatenate(targets)
        pooled = np.linalg.lstsq(J, b, rcond=None)[0]
        sandwich = clustered_covariance(J, J @ pooled - b, np.arange(0, 161, 40))
        assert np.allclose(register._scatter(solutions, u, pooled), sandwich)
        X = np.stack([sol.x for sol in solutions.values()])
        assert np.allclose(sandwich, np.cov(X.T, ddof=1) / 4) == (gain == 1.0)


def test_the_part_fit_is_the_default_on_more_frames_than_a_rigid_one():
    """The part fit's offsets need more frames than a rigid fit, whose error is systematic
    (docs/ingest.md): 48 a sequence against 24, unless told."""
    assert RegisterOptions().fit_parts
    assert RegisterOptions().frames_per_sequence() == 48
    assert RegisterOptions(fit_parts=False).frames_per_sequence() == 24
    assert RegisterOptions(fit_parts=False, frames=8).frames_per_sequence() == 8
    assert RegisterOptions().floor_deg() < RegisterOptions(fit_parts=False).floor_deg()


def test_subpixel_edges_by_default_where_a_pixel_sees_little_of_the_mock_up():
    """Subpixel edges register closer at full and 0.7 resolution and worse at half
    (docs/ingest.md, session 45): by default they are on up to 1.5 times the reference
    footprint, off beyond it or with the footprint not measured, and as told otherwise;
    the searches and the faint outline follow."""
    base = RegisterOptions()
    at = {f: replace(base, footprint_mm=f * base.reference_footprint_mm)
          for f in (0.9, 1.4, 1.6, 2.0)}
    assert [cfg.subpixel() for cfg in at.values()] == [True, True, False, False]
    assert not base.subpixel()
    assert not replace(at[0.9], subpixel_edges=False).subpixel()
    assert replace(at[2.0], subpixel_edges=True).subpixel()
    assert at[0.9].searches()[-1] == 1.5 and at[2.0].searches()[-1] == 1.0
    assert (at[0.9].faint_fraction(), at[2.0].faint_fraction()) == (0.5, 0.0)


def test_subpixel_edges_leave_the_faint_outline_out_unless_told():
    """With subpixel edges an eclipse's faint visible outline turns the fit as it does
    without, but the cameras' check does not see it (city seed 3, docs/ingest.md, session
    43): its faint samples are left out unless --faint-edge says otherwise."""
    assert RegisterOptions().faint_fraction() == 0.0
    assert RegisterOptions(subpixel_edges=True).faint_fraction() == 0.5
    assert RegisterOptions(subpixel_edges=True, faint_edge=0.0).faint_fraction() == 0.0
    assert RegisterOptions(faint_edge=0.3).faint_fraction() == 0.3
    # At half resolution (a footprint twice the reference's) the summary says it is worse.
    cfg = RegisterOptions(subpixel_edges=True)
    rep = _stub_fit(cfg, (0.3, 0.02), (0.2, 0.02))[3]
    rep["options"] = asdict(replace(cfg, footprint_mm=2 * cfg.reference_footprint_mm))
    rep["floor_scale"], rep["faint_visible_fraction"] = 2.0, 0.2
    rep["floor_mm"], rep["floor_deg"] = 0.72, 0.062
    lines = register.RegisterReport(rep).summary().splitlines()
    assert "its floors 0.72 mm, 0.062 deg per axis at 4.4 mm a pixel" in lines[0]
    assert lines[1].startswith("edges (to a fraction of a pixel):")
    assert "20 % of the visible" in lines[1]
    assert "worse at half resolution" in lines[2]
    rep["floor_scale"] = 1.0
    assert "--subpixel-edges at" not in register.RegisterReport(rep).summary()


def _stub_fit(cfg: RegisterOptions, lwir: tuple[float, float], images: tuple[float, float]):
    """A fit as register._Capture.fit returns it, with the thermal camera alone lwir (mm,
    deg) from the pooled answer and the images' own 1-sigma (mm, deg)."""
    u = register.Unknowns(3, 0, False, cfg.fit_parts, 2)
    x = np.zeros(u.size)
    x[3] = 0.001 if cfg.fit_parts else 0.0  # the part fit's T_body_cad 1 mm along x
    # Full resolution, 48 frames a sequence: the thermal camera's own noise is city seed
    # 0's (0.19 mm, 0.011 deg), so its limit is 0.88 mm, 0.083 deg for the part fit
    # (1.34 mm, 0.12 deg for a rigid one); the visible camera's noise is left out.
    offsets = {"rgb": {"mm": 0.1, "deg": 0.005} | register._camera_limit(cfg, 0.0, 0.0),
               "lwir": {"mm": lwir[0], "deg": lwir[1]} |
               register._camera_limit(cfg, 0.19, 0.011)}
    report = {"shift_mm": 1.0, "turn_deg": 0.1, "sigma_mm": 0.5, "sigma_deg": 0.05,
              "images_sigma_mm": images[0], "images_sigma_deg": images[1],
              "per_camera_offset": offsets,
              "camera_note": register._camera_note(offsets, cfg),
              "fit": "parts" if cfg.fit_parts else "rigid", "reference_part": "array_frame",
              "part_offsets_mm": {}, "part_offsets_sigma_mm": {}, "frames_used": 8,
              "frames_dropped": 0, "edge_px_before": 0.5, "edge_px_after": 0.2, "scale": None,
              "sequences": ["00"], "error_budget": {}}
    return x, u, np.eye(u.size), report


def test_a_part_fit_whose_cameras_disagree_falls_back_to_a_rigid_fit_that_agrees():
    """City seed 3's numbers: the part fit's thermal camera alone is 2.03 mm from both
    (session 42), the rigid fit's 0.46 mm (session 27), and the rigid fit's images agree
    with themselves better: its T_body_cad is kept.  The mini capture with a dish 10 mm
    off in the CAD: the rigid fit's cameras agree, but its sequences scatter 0.22 deg
    (each view tilts it its own way) against the part fit's 0.08 deg: the part fit is
    kept."""
    cfg = RegisterOptions(fit_parts=True)
    part_fit = _stub_fit(cfg, (2.03, 0.145), (1.04, 0.067))
    assert part_fit[3]["camera_note"]
    rigid_cfg = RegisterOptions(fit_parts=False)
    x, u, _, rep = register._fall_back(part_fit, _stub_fit(rigid_cfg, (0.46, 0.031),
                                                           (0.27, 0.016)), np.eye(4))
    assert not u.fit_parts and rep["rigid_fallback"]["kept"] == "rigid"
    assert np.allclose(np.array(rep["rigid_fallback"]["part_fit"]["T_body_cad"])[:3, 3],
                       [0.001, 0, 0])
    summary = register.RegisterReport(rep).summary()
    assert "kept the rigid fit" in summary and "--no-rigid-fallback" in summary
    part_limit = part_fit[3]["per_camera_offset"]["lwir"]
    assert (f"part fit: lwir alone 2.03 mm, 0.145 deg from both (limit "
            f"{part_limit['limit_mm']:.2f} mm, {part_limit['limit_deg']:.3f} deg)") in summary
    part_fit = _stub_fit(cfg, (1.18, 0.114), (1.05, 0.080))
    x, u, _, rep = register._fall_back(part_fit, _stub_fit(rigid_cfg, (0.43, 0.050),
                                                           (1.48, 0.223)), np.eye(4))
    assert u.fit_parts and x[3] == 0.001 and rep["rigid_fallback"]["kept"] == "parts"
    assert "kept the part fit" in register.RegisterReport(rep).summary()


class _StubCapture:
    """register._Capture's fit, answering with stub fits: the part fit's thermal camera
    alone lwir_parts (mm, deg) from both with every sample (its images +- 1.04 mm,
    0.067 deg), lwir_faint with the visible camera's faint samples left out (its images
    faint_images); the rigid fit's 0.46 mm, 0.031 deg (0.27 mm, 0.027 deg).  calls: each
    fit's (fit_parts, faint_edge, whether a scale was held)."""

    def __init__(self, lwir_parts, lwir_faint, faint_images=(0.41, 0.022)):
        self.lwir = {(True, False): lwir_parts, (True, True): lwir_faint,
                     (False, False): (0.46, 0.031), (False, True): (0.46, 0.031)}
        self.images = {(True, False): (1.04, 0.067), (True, True): faint_images,
                       (False, False): (0.27, 0.027), (False, True): (0.27, 0.027)}
        self.calls = []

    def fit(self, cfg, scale_from=None):
        self.calls.append((cfg.fit_parts, cfg.faint_fraction(), scale_from is not None))
        key = (cfg.fit_parts, cfg.faint_fraction() > 0)
        fit = _stub_fit(cfg, self.lwir[key], self.images[key])
        if cfg.faint_fraction():
            fit[0][3] = 0.0005  # the retry's T_body_cad 0.5 mm along x
        return fit


def test_a_part_fit_whose_cameras_disagree_is_made_again_without_the_faint_outline():
    """City seed 3 (session 42): the part fit's thermal camera alone is 2.03 mm, 0.145 deg
    from both, over its limit (the visible camera's eclipsed frames turn it); registered
    again with the visible camera's faint samples left out, its cameras agree (0.63 mm,
    0.032 deg) and its images too (+- 0.41 mm, 0.022 deg against 1.04 mm, 0.067 deg), and
    that registration is kept, its scale from a rigid fit of its own.  Where they disagree
    again, or the images agree less (the tests' mini capture at 8 frames a sequence:
    1.47 mm against 0.70 mm), the rigid fallback decides between the first part fit and
    the rigid fit, as before."""
    capture = _StubCapture((2.03, 0.145), (0.63, 0.032))
    x, u, _, rep = register._fit(capture, RegisterOptions(), np.eye(4))
    assert capture.calls == [(False, 0.0, False), (True, 0.0, True),
                             (False, 0.5, False), (True, 0.5, True)]
    assert u.fit_parts and x[3] == 0.0005 and not rep["camera_note"]
    retry = rep["faint_retry"]
    assert retry["kept"] == "faint_left_out" and retry["faint_edge"] == 0.5
    assert np.allclose(np.array(retry["every_sample"]["T_body_cad"])[:3, 3], [0.001, 0, 0])
    assert "rigid_fallback" not in rep
    assert "--faint-edge 0.5" in register._retry_line(retry)
    assert "kept it" in register._retry_line(retry)

    capture = _StubCapture((2.03, 0.145), (2.10, 0.150))
    x, u, _, rep = register._fit(capture, RegisterOptions(), np.eye(4))
    assert not u.fit_parts and rep["rigid_fallback"]["kept"] == "rigid"
    assert rep["faint_retry"]["kept"] == "every_sample"
    assert np.allclose(np.array(rep["rigid_fallback"]["part_fit"]["T_body_cad"])[:3, 3],
                       [0.001, 0, 0])  # the fallback weighs the first part fit
    summary = register.RegisterReport(rep).summary()
    assert "not kept" in summary and "kept the rigid fit" in summary
    capture = _StubCapture((2.03, 0.145), (0.63, 0.032), faint_images=(1.47, 0.146))
    x, u, _, rep = register._fit(capture, RegisterOptions(), np.eye(4))
    assert rep["faint_retry"]["kept"] == "every_sample" and x[3] in (0.0, 0.001)

    capture = _StubCapture((2.03, 0.145), (0.30, 0.020))
    register._fit(capture, RegisterOptions(faint_retry=0.0), np.eye(4))
    assert all(faint == 0.0 for _, faint, _ in capture.calls)
    capture = _StubCapture((0.30, 0.020), (0.30, 0.020))  # the cameras agree: one fit each
    x, u, _, rep = register._fit(capture, RegisterOptions(), np.eye(4))
    assert len(capture.calls) == 2 and "faint_retry" not in rep


def _copy_obj(obj: Path, out: Path, edit) -> Path:
    """Copy an OBJ (with its MTL and json files), each line through edit(line, material
    of the faces it is among)."""
    out.mkdir()
    for f in obj.parent.iterdir():
        shutil.copy(f, out / f.name)
    lines, current = [], None
    for line in obj.read_text().splitlines():
        if line.startswith("usemtl"):
            current = line.split()[1]
        lines.append(edit(line, current))
    (out / obj.name).write_text("\n".join(lines) + "\n")
    return out / obj.name


def _move_part(obj: Path, out: Path, material: str, shift: np.ndarray) -> Path:
    """A copy of an OBJ with one material's vertices shifted."""
    def edit(line, current):
        if line.startswith("v ") and current == material:
            v = np.array(line.split()[1:4], float) + shift
            return "v " + " ".join(f"{c:.9f}" for c in v)
        return line
    return _copy_obj(obj, out, edit)


def _one_part(obj: Path, out: Path) -> Path:
    """A copy of an OBJ whose faces all have its first material: one part."""
    first = next(line for line in obj.read_text().splitlines() if line.startswith("usemtl"))
    return _copy_obj(obj, out, lambda line, _: first if line.startswith("usemtl") else line)


def test_register_finds_a_part_the_cad_has_elsewhere(ingested_on_truth, tmp_path):
    """The CAD's dish 10 mm off the mock-up's, sideways at the bus top (0.6 m from its
    base): the default part fit finds which way it sits and keeps T_body_cad, which a
    rigid fit (--rigid) tilts."""
    ds = str(ingested_on_truth)
    shift = np.array([0.0, 0.010, 0.0])
    cad = _move_part(ingested_on_truth / "cad" / "jason1.obj", tmp_path / "moved", "dish", shift)
    truth = json.loads((ingested_on_truth / "truth" / "lab.json").read_text())
    args = ["labkit.apps.cli", "register", "--data", ds, "--frames", "8", "-q", "--cad",
            str(cad)]
    r = run_cli(args)
    assert r.returncode == 0, r.stderr
    assert "T_body_cad registered (parts fitted against 'array_frame') from" in r.stdout
    rep = json.loads((ingested_on_truth / "register_report.json").read_text())
    parts = score(ingested_on_truth)["handeye"]
    # The mock-up's dish is truth's offset from its array frame (the simulator's reference,
    # the largest part); the CAD's is 10 mm beside it.  At half resolution a pixel of edge
    # bias is 2.5 mm at 1.15 m, and few of the dish's outline samples have its own surface
    # behind them for 4 px, so the offsets' prior (2 mm) keeps about half of the 10 mm: the
    # moved axis comes out a third of the shift or more, the others not significant, and
    # the stated sigma (its floor at this footprint) covers the error on every axis
    # (docs/ingest.md).
    # The thermal camera alone is near its limit here (a part 10 mm off at half
    # resolution); where it is flagged, a rigid fit's views disagree more (each tilts it
    # its own way): the part fit stays.
    fallback = rep["rigid_fallback"]
    assert rep["fit"] == "parts" and (fallback is None or fallback["kept"] == "parts"), fallback
    assert rep["reference_part"] == "array_frame"
    expected = 1000 * (np.array(truth["mockup_part_offsets_m"]["dish"]) - shift)
    found = np.array(rep["part_offsets_mm"]["dish"])
    sigma = np.array(rep["part_offsets_sigma_mm"]["dish"])
    assert found[1] < -3.0 and expected[1] < -9, (found, sigma, expected)
    assert np.all(np.abs(found[[0, 2]]) < 3 * sigma[[0, 2]]), (found, sigma)
    assert np.all(np.abs(found - expected) < 3 * sigma), (found, sigma, expected)
    r = run_cli([*args, "--rigid"])
    assert r.returncode == 0, r.stderr
    rigid = score(ingested_on_truth)["handeye"]
    # The part fit finds about half the dish's offset, so the rest still tilts it: on two
    # makings of this capture, whose ingests differ in the ninth digit, it was 0.036 and
    # 0.121 deg off against the rigid fit's 0.166 and 0.130-0.177 deg (docs/ingest.md).
    assert parts["body_cad_rot_err_deg"] < rigid["body_cad_rot_err_deg"], (parts, rigid)
    r = run_cli([*args, "--reference-part", "hull"])
    assert r.returncode == 2 and "no part 'hull'" in r.stderr and "array_frame" in r.stderr
    for option in (["--reference-part", "dish"], ["--no-rigid-fallback"], ["--no-faint-retry"],
                   ["--fit-parts"]):
        r = run_cli([*args, "--rigid", *option])
        assert r.returncode == 2 and "drop one of them" in r.stderr, r.stderr
    for option, value in (("--faint-edge", "1.5"), ("--frames", "0")):
        r = run_cli([*args, option, value])
        assert r.returncode == 2 and option in r.stderr and f"got {value}" in r.stderr, r.stderr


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


def test_outline_steps_are_the_grey_step_across_the_outline():
    """A disc of grey 0.8 on 0.2, faint (0.25) over its left half: the step across its
    outline is 0.6 on the right and 0.05 on the left, and 0 where the reach leaves the
    image."""
    h = w = 101
    v, u = np.mgrid[0:h, 0:w]
    r = np.hypot(u - 50, v - 50)
    grey = np.where(r < 30, np.where(u < 50, 0.25, 0.8), 0.2).astype(np.float32)
    angles = np.radians([0.0, 30.0, -30.0, 150.0, 180.0, 210.0])
    normals = np.c_[np.cos(angles), np.sin(angles)]
    outline = 50 + 30 * normals
    steps = register.outline_steps(grey, outline, normals, 2.5)
    np.testing.assert_allclose(steps, [0.6] * 3 + [0.05] * 3, atol=1e-6)
    assert register.outline_steps(grey, np.array([[1.0, 50.0]]), np.array([[-1.0, 0.0]]),
                                  2.5).tolist() == [0.0]


def test_faint_visible_samples_are_left_out_and_thermal_ones_kept():
    def evidence(steps):
        n = len(steps)
        return (np.zeros((n, 3)), np.ones((n, 2)), np.arange(2 * n, dtype=float).reshape(n, 2),
                np.zeros(n, int), np.asarray(steps, float))
    # The visible steps' median over both frames is 0.4: below 0.2 goes.
    frames = [{"evidence": [evidence([0.1, 0.4, 0.5]), evidence([0.01, 0.02])]},
              {"evidence": [evidence([0.19, 0.45, 0.6, 0.3]), evidence([0.0])]}]
    register._leave_out_faint(frames, 0.5)
    assert [f["faint"] for f in frames] == [(1, 3), (1, 4)]
    assert all(len(ev) == 4 for f in frames for ev in f["evidence"])
    np.testing.assert_array_equal(frames[0]["evidence"][0][2], [[2.0, 3.0], [4.0, 5.0]])
    assert len(frames[1]["evidence"][0][0]) == 3
    assert [len(f["evidence"][1][0]) for f in frames] == [2, 1]  # thermal: all kept
    frames = [{"evidence": [evidence([0.1, 0.4]), evidence([])]}]
    register._leave_out_faint(frames, 0.0)
    assert frames[0]["faint"] == (0, 2)


def _true_pose_tasks(mini: Path, seq: str, n_frames: int, max_points: int,
                     subpixel_edges: bool = False):
    """Register's workers started in this process on the mini capture's truth calibration,
    and matching tasks (row, task) at the true poses of ``n_frames`` frames of ``seq``
    spread over it, the parts at their CAD places; returns (cameras, n_parts, tasks).  The
    caller closes the workers (``register._close``)."""
    calib = read_calib(mini / "truth" / "calib.yaml")
    truth = [read_poses(mini / "truth" / seq / f) for f in ("poses.csv", "poses_lwir.csv")]
    frames = read_frames(mini / seq / "frames.csv")
    cad = CadSpec().resolve(mini)
    cameras = (calib.rgb, calib.lwir)
    register._init({"cad": cad, "cameras": cameras, "max_points": max_points,
                    "min_width_px": 4.0, "subpixel_edges": subpixel_edges})
    n_parts = len(cad.load().parts)
    tasks = [(r, {"images": tuple(str(mini / seq / f) for f in (frames.rgb_file[r],
                                                               frames.lwir_file[r])),
                  "T_cam_cad": (truth[0].T_ct[r], truth[1].T_ct[r]), "E": np.eye(4),
                  "scale": 1.0, "part_offsets": np.zeros((n_parts, 3)), "search": 2.0,
                  "camera_ids": (0, 1)})
             for r in np.linspace(2, len(frames.frame) - 3, n_frames).round().astype(int)]
    return cameras, n_parts, tasks


def test_the_visible_outline_is_faint_in_eclipse_and_the_thermal_one_is_not(mini):
    """At the true poses of sequence 01 (1.1 m, lit for its first half: truth's
    lighting.csv), the visible camera's step across the CAD's outline falls in the
    eclipsed frames and far more of its samples are faint; the thermal camera's step on
    each part does not change with the lighting.  Per part: the parts differ in
    temperature, the views of the two halves show them in other proportions, and the
    median of all thermal samples jumps between the bus's step and the arrays'."""
    sunlit = np.loadtxt(mini / "truth" / "01" / "lighting.csv", delimiter=",",
                        skiprows=1)[:, 1].astype(bool)
    _, _, tasks = _true_pose_tasks(mini, "01", 12, 200)
    steps = {True: [[], []], False: [[], []]}
    parts = {True: [], False: []}
    try:
        for r, task in tasks:
            evidence = register._match_frame(task)
            for c, ev in enumerate(evidence):
                steps[bool(sunlit[r])][c].append(ev[4])
            parts[bool(sunlit[r])].append(evidence[1][3])
    finally:
        register._close()
    lit, dark = ([np.concatenate(s) for s in steps[k]] for k in (True, False))
    cut = 0.5 * np.median(np.r_[lit[0], dark[0]])
    assert np.median(dark[0]) < 0.6 * np.median(lit[0])
    assert np.mean(dark[0] < cut) > 2 * np.mean(lit[0] < cut)
    lit_part, dark_part = (np.concatenate(parts[k]) for k in (True, False))
    compared = 0
    for p in np.unique(lit_part):
        on_lit, on_dark = lit[1][lit_part == p], dark[1][dark_part == p]
        if min(len(on_lit), len(on_dark)) >= 30:
            assert 0.8 < np.median(on_dark) / np.median(on_lit) < 1.25, p
            compared += 1
    assert compared >= 2


def test_the_rigid_fit_matches_only_outline_samples_with_their_own_part_behind(mini):
    """Where one part's outline runs beside another's, a mock-up whose parts sit off their
    CAD places shows the union of the two, grown outward, and a rigid fit's scale took it up
    (+0.15 % on the demo captures, docs/ingest.md).  At the true poses of sequence 02, with
    the parts at their CAD places (as the rigid fit renders them), every sample matched has
    its own part's surface for min_width_px behind it on the part map rendered again, and
    the frames have outline samples beside other parts that are left out."""
    cameras, n_parts, tasks = _true_pose_tasks(mini, "02", 4, 400)
    beside = kept = 0
    try:
        for _, task in tasks:
            for c, (pts, normals, _, part, _) in enumerate(register._match_frame(task)):
                T = task["T_cam_cad"][c]
                rendered = register._W["renderers"][c].render(
                    {f"part{k}": T for k in range(n_parts)}, parts=True)
                uv = np.rint(cameras[c].project(geo.transform_points(T, pts)))
                for k in range(1, 5):
                    q = np.rint(uv - k * normals).astype(int)
                    assert np.all(rendered.parts[q[:, 1], q[:, 0]] == part + 1)
                kept += len(pts)
                # Samples that only the part map leaves out: outlines beside another part.
                _, uv_all, n_all = contour_samples(rendered.depth, cameras[c], T, 1600)
                beside += int((silhouette_samples(rendered.depth, uv_all, n_all, 4.0) &
                               ~silhouette_samples(rendered.depth, uv_all, n_all, 4.0,
                                                   parts=rendered.parts)).sum())
    finally:
        register._close()
    assert kept > 200 and beside > 20, (kept, beside)


def _image_shift_px(cameras, task, evidence) -> np.ndarray:
    """Per camera, the shift along the image's u axis (px) that the edge evidence of one
    frame asks of the CAD's outline: least squares of the signed point-to-edge distances."""
    out = []
    for c, (pts, normals, edges, _, _) in enumerate(evidence):
        uv = cameras[c].project(geo.transform_points(task["T_cam_cad"][c], pts))
        r = ((uv - edges) * normals).sum(-1)
        out.append(-(normals[:, 0] @ r) / (normals[:, 0] @ normals[:, 0]))
    return np.array(out)


def test_the_edges_see_a_fraction_of_a_pixel_of_misregistration(mini, monkeypatch):
    """Against images that integrate the light over each pixel, as a sensor does (here the
    CAD at its true pose, rendered at 4 times the resolution, area-averaged and blurred),
    the CAD rendered a quarter of a pixel beside its true place (along u, in each camera)
    makes a 1 px edge search with ``subpixel_edges`` ask for that shift back.  Without
    (a mask sampled at pixel centres, which moves in whole pixels, and the gradient sampled
    bilinearly) the thermal camera asks for 0.58 of it, and the rounds of short searches
    leave T_body_cad where the wide ones put it (1.4 mm, 0.12 deg off on an ideal capture,
    docs/ingest.md)."""
    import cv2

    from labkit.imaging.refine import grey_gradients
    from labkit.render import Renderer

    cameras, n_parts, tasks = _true_pose_tasks(mini, "02", 6, 200, subpixel_edges=True)
    parts = CadSpec().resolve(mini).load().parts
    sensors = [Renderer(cam.scaled(4)) for cam in cameras]
    for r in sensors:
        for k, mesh in enumerate(parts.values()):
            r.add_object(f"part{k}", mesh)
    at = {path: (c, T) for _, task in tasks
          for c, (path, T) in enumerate(zip(task["images"], task["T_cam_cad"], strict=True))}

    def sensor_image(path, camera):
        c, T = at[path]
        cover = sensors[c].render({f"part{k}": T for k in range(n_parts)}).mask
        small = cv2.resize(cover.astype(np.float32), (camera.width, camera.height),
                           interpolation=cv2.INTER_AREA)
        grey = cv2.GaussianBlur(small, (0, 0), 0.6)
        return grey_gradients(grey), grey

    monkeypatch.setattr(register, "_image", sensor_image)
    shift = 0.25
    asked = []
    try:
        for _, task in tasks:
            moved = []
            for c, T in enumerate(task["T_cam_cad"]):
                S = np.eye(4)
                S[0, 3] = shift * T[2, 3] / cameras[c].K[0, 0]
                moved.append(S @ T)
            task = {**task, "search": 1.0}
            away = {**task, "T_cam_cad": tuple(moved)}
            asked.append(_image_shift_px(cameras, away, register._match_frame(away)) -
                         _image_shift_px(cameras, task, register._match_frame(task)))
    finally:
        register._close()
        for r in sensors:
            r.close()
    back = -np.mean(asked, axis=0)
    assert np.all(back > 0.7 * shift) and np.all(back < 1.3 * shift), back


def test_register_needs_ingest_first(mini_copy):
    calib = read_calib(mini_copy / "truth" / "calib.yaml")
    calib.T_body_cad = None
    write_calib(mini_copy / "calib.yaml", calib)
    r = run_cli(["labkit.apps.cli", "register", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "run labkit ingest first" in r.stderr, r.stderr
