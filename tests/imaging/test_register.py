"""labkit register: T_body_cad from the images, against the simulator's truth."""

import json
import shutil

import numpy as np
import trimesh

from labkit.core.dataset import read_calib, write_calib
from labkit.sim.score import score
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
    registered = score(mini_copy)
    rep = json.loads((mini_copy / "register_report.json").read_text())
    h0, h1 = markers["handeye"], registered["handeye"]
    # The marker fit is off by tenths of a degree (markers 1.5 mm off on a 30 cm body);
    # the images of both cameras pull it in.
    assert h1["body_cad_rot_err_deg"] < 0.8 * h0["body_cad_rot_err_deg"]
    assert h1["body_cad_trans_err_mm"] < 2.0
    assert h1["body_cad_rot_err_deg"] < 3 * np.sqrt(3) * rep["sigma_deg"]
    # The mock-up is 0.18 % smaller than its CAD ('typical' realism): the fitted scale finds
    # it, within its stated sigma (rendered at the scale of the last round, not at 1).
    true_scale = json.loads((mini_copy / "truth" / "lab.json").read_text())["mockup_scale"]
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


def test_register_needs_ingest_first(mini_copy):
    calib = read_calib(mini_copy / "truth" / "calib.yaml")
    calib.T_body_cad = None
    write_calib(mini_copy / "calib.yaml", calib)
    r = run_cli(["labkit.apps.cli", "register", "--data", str(mini_copy), "-q"])
    assert r.returncode == 2 and "run labkit ingest first" in r.stderr, r.stderr
