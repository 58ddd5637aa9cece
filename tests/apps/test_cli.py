"""Console commands: help, rendering a picture, and one-line errors without tracebacks."""

import cv2
import numpy as np
import pytest

from tests.conftest import run_cli


@pytest.mark.parametrize("module", ["labkit.apps.cli", "chinet.cli", "eval.cli"])
def test_help(module):
    """The entry points in an interpreter of their own (the other tests fork theirs)."""
    r = run_cli([module, "--help"], fresh=True)
    assert r.returncode == 0 and "usage" in r.stdout


def test_render_writes_a_picture(tmp_path):
    out = tmp_path / "x.png"
    r = run_cli(["labkit.apps.cli", "render", "--cad", "jason1.obj", "--out", str(out)])
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img.shape == (490, 744, 3) and img.max() > 0


@pytest.mark.parametrize("extra, message", [
    (["--cad", "missing.obj"], "no such CAD file"),
    (["--pose", "0,0,nan,1,0,0,0"], "finite"),
    (["--pose", "0,0,2,0.5,0,0,0"], "norm"),
    (["--width", "0"], "positive"),
    (["--cad-units", "mm"], "not in view"),
])
def test_bad_input_is_one_line_no_traceback(tmp_path, extra, message):
    out = tmp_path / "x.png"
    r = run_cli(["labkit.apps.cli", "render", "--out", str(out), *extra])
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert message in r.stderr.strip().splitlines()[-1]
    assert not out.exists()


def test_synth_makes_a_capture_at_the_resolution_and_rate_asked_for():
    """--resolution scales both cameras' images against their sensors (visible 744x490,
    thermal 640x512) and --rate-hz sets the frame rate, over the preset's: the city
    sequences at 0.7 resolution and 5 Hz, as docs/ingest.md (session 44) made them."""
    from labkit.apps.cli import build_parser, synth_preset
    from labkit.sim.synth import SynthOptions, plan_synthesis

    args = build_parser().parse_args(["synth", "--preset", "city", "--resolution", "0.7",
                                      "--rate-hz", "5", "--calib-seconds", "2"])
    plan = plan_synthesis(SynthOptions(preset=synth_preset(args), seed=0))
    assert (plan.rig.rgb.width, plan.rig.rgb.height) == (round(744 * 0.7), round(490 * 0.7))
    assert (plan.rig.lwir.width, plan.rig.lwir.height) == (448, round(512 * 0.7))
    sequences = {c.name: c for c in plan.captures}
    times = sequences["00"].frames["t_rgb"].to_numpy()
    assert np.median(np.diff(times)) == pytest.approx(0.2, abs=0.002)
    assert len(times) == 120 * 5  # City's 00 lasts 120 s
    default = plan_synthesis(SynthOptions(preset=synth_preset(build_parser().parse_args(
        ["synth", "--preset", "mini"])), seed=0))
    assert default.rig.rgb.width == round(744 * 0.5)


def test_register_chooses_subpixel_edges_unless_told():
    """labkit register leaves subpixel edges to the capture's pixel footprint unless
    --subpixel-edges or --no-subpixel-edges says (docs/ingest.md, session 45)."""
    from labkit.apps.cli import build_parser, register_options

    def told(*flags):
        args = build_parser().parse_args(["register", "--data", "D", *flags])
        return register_options(args).subpixel_edges

    assert (told(), told("--subpixel-edges"), told("--no-subpixel-edges")) == \
        (None, True, False)


def test_corrupt_obj(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"\x00\x01garbage")
    r = run_cli(["labkit.apps.cli", "render", "--cad", str(bad), "--out", str(tmp_path / "x.png")])
    assert r.returncode == 2 and "bad.obj" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("flag, value", [("--calib-seconds", "1"),
                                         ("--approach-phases", "0"),
                                         ("--resolution", "0.1"), ("--rate-hz", "100")])
def test_synth_refuses_an_implausible_capture_plan(tmp_path, flag, value):
    r = run_cli(["labkit.apps.cli", "synth", "--out", str(tmp_path), "--preset", "mini",
                 flag, value])
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{flag} {value}" in r.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "CITY").exists()
