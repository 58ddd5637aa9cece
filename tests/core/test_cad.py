"""The shipped Jason-1 model and loading of user models."""

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from labkit.core.cad import load_cad, shipped_cad_dir
from labkit.core.errors import LabError


def test_jason1_parts_scale_keypoints_and_markers(jason1):
    assert set(jason1.part_names) == {"mli", "radiator", "solar_cell", "array_frame",
                                      "antenna", "dish"}
    lo, hi = jason1.bounds
    span = hi[0] - lo[0]
    # 1:4 scale of Jason-1: about 2 m wing tip to wing tip, bus 0.24 m wide, < 1 m tall.
    assert 1.6 < span < 2.4
    assert 0.5 < hi[2] - lo[2] < 1.0
    assert 8 <= len(jason1.keypoints) <= 16
    assert len(jason1.markers) == 5
    d = np.linalg.norm(jason1.markers[:, None] - jason1.markers[None], axis=-1)
    pairs = d[np.triu_indices(5, 1)]
    assert np.min(np.diff(np.sort(pairs))) > 0.005  # asymmetric: all distances distinct


def test_keypoints_are_salient_model_points(jason1):
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(jason1.mesh.vertices).query(jason1.keypoints)
    assert dist.max() < 0.01  # each keypoint is (within 1 cm of) a corner of the mesh


def test_cadgen_reproduces_shipped_files(tmp_path):
    from labkit.sim import cadgen

    cadgen.main(["--out", str(tmp_path)])
    for name in ("jason1.obj", "jason1.mtl", "keypoints.json", "markers.json"):
        assert (tmp_path / name).read_text() == (shipped_cad_dir() / name).read_text(), name


def test_units_mm_and_warning(tmp_path, caplog):
    src = shipped_cad_dir()
    obj = tmp_path / "model.obj"
    lines = []
    for ln in (src / "jason1.obj").read_text().splitlines():
        if ln.startswith("v "):
            x, y, z = (float(v) * 1000 for v in ln.split()[1:])
            ln = f"v {x} {y} {z}"
        lines.append(ln)
    obj.write_text("\n".join(lines))
    (tmp_path / "jason1.mtl").write_text((src / "jason1.mtl").read_text())
    m = load_cad(obj, units="mm")
    np.testing.assert_allclose(m.bounds, load_cad("jason1.obj").bounds, atol=1e-6)
    with caplog.at_level(logging.WARNING):
        load_cad(obj, units="m")
    assert "check the units" in caplog.text


@pytest.mark.parametrize("content", ["", "this is not an obj\n", "v 0 0 0\nv 1 0 0\n"])
def test_corrupt_obj_is_a_clear_error(tmp_path, content):
    p = tmp_path / "bad.obj"
    p.write_text(content)
    with pytest.raises(LabError, match="bad.obj"):
        load_cad(p)


def test_missing_cad_and_bad_keypoints(tmp_path):
    with pytest.raises(LabError, match="no such CAD file"):
        load_cad(tmp_path / "nope.obj")
    obj = tmp_path / "m.obj"
    obj.write_text((shipped_cad_dir() / "jason1.obj").read_text())
    (tmp_path / "keypoints.json").write_text(json.dumps({"points": {"a": [0, 0]}}))
    with pytest.raises(LabError, match="keypoints.json"):
        load_cad(obj)


def test_the_dataset_model_comes_from_lab_yaml_with_its_units(tmp_path):
    """A dataset's model is lab.yaml's cad in its cad_units; without a model file the
    shipped Jason-1 stands in, but a model named explicitly is never swapped for it."""
    from labkit.core.dataset import LabConfig
    from labkit.core.options import CadSpec
    from tests.sim.test_own_cad import write_model

    write_model(tmp_path / "cad")
    (tmp_path / "lab.yaml").write_text(LabConfig(cad="cad/sat.obj", cad_units="mm").to_yaml())
    spec = CadSpec().resolve(tmp_path)
    assert (Path(spec.path), spec.units) == (tmp_path / "cad" / "sat.obj", "mm")
    assert spec.load().bounds[1, 0] == pytest.approx(0.6)
    assert CadSpec(None, "cm").resolve(tmp_path).units == "cm"  # a unit given wins
    assert CadSpec(tmp_path / "cad" / "sat.obj").resolve(tmp_path).units == "m"
    assert CadSpec().resolve_or_shipped(tmp_path / "elsewhere").load().path.name == "jason1.obj"
    missing = CadSpec(tmp_path / "nope.obj").resolve_or_shipped(tmp_path)
    with pytest.raises(LabError, match="nope.obj: no such CAD file"):
        missing.load()
    (tmp_path / "lab.yaml").write_text("cad_units: inches\n")
    with pytest.raises(LabError, match="cad_units must be m, cm or mm"):
        CadSpec().resolve(tmp_path)


# A Ctrl-C that lands while networkx is being imported under trimesh (the first import of
# labkit.core.cad), sent by the interpreter to itself at that moment.  Its SIGINT handler
# is Python's own, as in a terminal: a test process may have passed it SIGINT ignored.
_CTRL_C_IN_TRIMESH_IMPORT = """
import importlib.abc, os, signal, sys

signal.signal(signal.SIGINT, signal.default_int_handler)

class CtrlC(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "networkx.algorithms":
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, CtrlC())
try:
    import labkit.core.cad
except KeyboardInterrupt:
    print("interrupted")
import networkx
print(hasattr(networkx, "bidirectional_shortest_path"))
"""


@pytest.mark.integration  # a fresh interpreter
def test_a_ctrl_c_during_trimesh_import_arrives_and_leaves_no_half_imported_module():
    """trimesh's optional imports catch BaseException: a Ctrl-C inside them used to be
    swallowed, leaving networkx half-imported for pyrender to fail on with an AttributeError
    (a traceback from labkit mask).  It now arrives after the import, as the interrupt."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _CTRL_C_IN_TRIMESH_IMPORT], capture_output=True,
                         text=True, timeout=120)
    assert out.stdout.split() == ["interrupted", "True"], out.stdout + out.stderr
