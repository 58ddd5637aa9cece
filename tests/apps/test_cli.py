"""Console commands: help, rendering a picture, and one-line errors without tracebacks."""

import cv2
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


def test_corrupt_obj(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"\x00\x01garbage")
    r = run_cli(["labkit.apps.cli", "render", "--cad", str(bad), "--out", str(tmp_path / "x.png")])
    assert r.returncode == 2 and "bad.obj" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("flag, value", [("--calib-seconds", "1"),
                                         ("--approach-phases", "0")])
def test_synth_refuses_an_implausible_capture_plan(tmp_path, flag, value):
    r = run_cli(["labkit.apps.cli", "synth", "--out", str(tmp_path), "--preset", "mini",
                 flag, value])
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{flag} {value}" in r.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "CITY").exists()
