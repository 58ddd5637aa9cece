"""Hostile and edge-case input (issue 18): each defect found by trying bad input as a user
would, and fuzzed files of every kind the tools read.  Every case either succeeds or exits 2
with one line naming the file, with no traceback, no temporary file and no input changed.

The commands run in this process (``main(argv)`` returns the exit code), so the suite is
part of the fast tier.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chinet.checkpoint import load_config
from chinet.cli import export_main, train_main
from eval.cli import main as eval_main
from labkit.apps.cli import main as labkit_main
from labkit.core import geometry as geo
from labkit.core.cad import load_cad
from labkit.core.camera import Camera
from labkit.core.dataset import (
    PoseTrack,
    RigCalibration,
    read_calib,
    read_frames,
    read_poses,
    write_calib,
    write_frames,
    write_poses,
)
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_path, dataset_lock, read_thermal, write_json
from labkit.mocap.motive import read_motive_csv
from tests.conftest import TEST_DATA

MOTIVE = TEST_DATA / "motive" / "rofunc_take_2023-03-29_head.csv"
HYPO = settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _one_line_exit_2(rc: int, err: str, *names: str) -> None:
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("WARNING")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in names:
        assert n in lines[0], (n, lines[0])


def _calib() -> RigCalibration:
    rgb = Camera(64, 48, [[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], [-0.1, 0.01, 0, 0, 0])
    lwir = Camera(64, 48, [[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]], np.zeros(5))
    return RigCalibration(rgb, lwir, geo.axis_angle_to_matrix(np.radians([0.5, 0, 0])),
                          np.array([-0.05, 0, 0]),
                          T_rig_cam=geo.make_transform(np.eye(3), [0.1, 0, 0]))


def _tree_digest(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _no_temporary_files(folder: Path) -> None:
    left = [p for p in folder.rglob("*") if ".tmp" in p.name]
    assert not left, left


# --- 1. operating-system errors -----------------------------------------------------------
def test_an_os_error_is_one_line_naming_the_path(tmp_path, capsys):
    """A directory where a file should go (as with `labkit score --json DIR`) or a write
    the system refuses: one line with the path and the reason, exit 2."""
    (tmp_path / "out.json").mkdir()
    with pytest.raises(IsADirectoryError):
        write_json(tmp_path / "out.json", {"a": 1})
    from labkit.core.clitools import run_cli

    def main(_argv):
        write_json(tmp_path / "out.json", {"a": 1})

    rc = run_cli("labkit", main, [])
    _one_line_exit_2(rc, capsys.readouterr().err, "out.json")
    _no_temporary_files(tmp_path)


def test_a_full_disk_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "report.json"
    write_json(path, {"old": True})
    before = path.read_bytes()

    def full(*_a, **_k):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OSError):
        write_json(path, {"new": True})
    assert path.read_bytes() == before
    _no_temporary_files(tmp_path)


# --- 2. chinet-export on a full disk or into a missing folder -----------------------------
def test_export_checks_room_and_folder_first(tmp_path, monkeypatch, capsys):
    import torch

    from chinet.checkpoint import save_checkpoint
    from chinet.model import ChiNet, NetConfig

    cfg = load_config("tiny")
    net = {**cfg["net"], "modality": "rgbt", "arch": "cnn", "n_classes": 2}
    model = ChiNet(NetConfig(**net))
    ckpt = tmp_path / "model.pt"
    save_checkpoint(ckpt, {"model": model.state_dict(), "net": net, "input_size": [64, 48],
                           "modality": "rgbt"})
    rc = export_main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "no" / "m.ts")])
    _one_line_exit_2(rc, capsys.readouterr().err, "no such folder")
    monkeypatch.setattr(shutil, "disk_usage", lambda _p: shutil._ntuple_diskusage(1, 1, 1000))
    rc = export_main(["--checkpoint", str(ckpt)])
    _one_line_exit_2(rc, capsys.readouterr().err, "MB free")
    _no_temporary_files(tmp_path)
    assert torch is not None


# --- 3. thermal frames that are not 16-bit single-channel ---------------------------------
@pytest.mark.parametrize("image", [np.full((8, 8, 3), 25, np.uint8), np.full((8, 8), 25,
                                                                               np.uint8)])
def test_thermal_frames_must_be_16_bit_grey(tmp_path, image):
    cv2.imwrite(str(tmp_path / "t.png"), image)
    with pytest.raises(LabError, match=r"t\.png: the thermal frame is uint8"):
        read_thermal(tmp_path / "t.png")
    cv2.imwrite(str(tmp_path / "ok.png"), np.full((8, 8), 6000, np.uint16))
    assert read_thermal(tmp_path / "ok.png").dtype == np.uint16


# --- 4, 5. calib.yaml: a rotation that is not one, a file cut short -----------------------
@pytest.mark.parametrize("R, message", [(np.diag([1.0, 0.0, 0.0]), "not a rotation"),
                                        (np.diag([1.0, 1.0, -1.0]), "not a rotation"),
                                        (np.eye(3) * 1.001, "not a rotation")])
def test_calib_with_a_bad_stereo_rotation_is_refused(tmp_path, R, message):
    c = _calib()
    c.R_lwir_rgb = R
    write_calib(tmp_path / "calib.yaml", c)
    with pytest.raises(LabError, match=f"calib.yaml: stereo.R_lwir_rgb is {message}"):
        read_calib(tmp_path / "calib.yaml")


def test_calib_with_a_bad_transform_is_refused(tmp_path):
    c = _calib()
    c.T_rig_cam = c.T_rig_cam.copy()
    c.T_rig_cam[3] = [0, 0, 1, 1]
    write_calib(tmp_path / "calib.yaml", c)
    with pytest.raises(LabError, match="mocap.T_rig_cam is not a rigid transform"):
        read_calib(tmp_path / "calib.yaml")


def test_a_truncated_calib_is_one_line_at_every_length(tmp_path):
    write_calib(tmp_path / "full.yaml", _calib())
    text = (tmp_path / "full.yaml").read_bytes()
    for n in range(0, len(text), 37):
        (tmp_path / "calib.yaml").write_bytes(text[:n])
        try:
            read_calib(tmp_path / "calib.yaml")
        except LabError as e:
            assert "calib.yaml" in str(e) and str(e).count(str(tmp_path)) == 1, str(e)


# --- 6. a Motive export with a header and no data -----------------------------------------
def test_header_only_motive_export(tmp_path, capsys):
    path = tmp_path / "take.csv"
    path.write_text("\n".join(MOTIVE.read_text(encoding="utf-8").splitlines()[:7]) + "\n")
    rc = labkit_main(["mocap", "info", str(path)])
    _one_line_exit_2(rc, capsys.readouterr().err, str(path), "no data rows")


# --- 7. OBJ files that are not UTF-8 ------------------------------------------------------
def test_latin1_obj_loads_and_random_bytes_name_the_file(tmp_path):
    obj = tmp_path / "sat.obj"
    obj.write_bytes(b"# caf\xe9 model\nv 0 0 0\nv 0.5 0 0\nv 0 0.5 0\nf 1 2 3\n")
    assert len(load_cad(obj).mesh.faces) == 1
    junk = tmp_path / "junk.obj"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 3000, np.uint8).tobytes())
    with pytest.raises(LabError, match="junk.obj"):
        load_cad(junk)


# --- 9. training config values ------------------------------------------------------------
@pytest.mark.parametrize("override, message", [
    ("stage1.epoch=3", "did you mean stage1.epochs"),
    ("stage1.epochs=abc", "stage1.epochs must be a whole number"),
    ("stage1.epochs=-1", "stage1.epochs must be at least 0"),
    ("net.dropout=1.5", "net.dropout must be between 0 and 1"),
    ("stage2.chunk_lengths=[8, x]", "chunk_lengths must be a list of whole numbers"),
])
def test_config_overrides_are_checked(tmp_path, capsys, override, message):
    rc = train_main(["--data", str(tmp_path), "--config", "tiny", "--out",
                     str(tmp_path / "run"), "--set", override])
    _one_line_exit_2(rc, capsys.readouterr().err, message)
    assert not (tmp_path / "run").exists()


def test_config_files_are_checked(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    cfg = load_config("tiny")
    cfg["stage1"]["batch"] = "sixteen"
    bad.write_text(yaml.safe_dump(cfg))
    rc = train_main(["--data", str(tmp_path), "--config", str(bad), "--out",
                     str(tmp_path / "run")])
    _one_line_exit_2(rc, capsys.readouterr().err, "bad.yaml", "stage1.batch")
    bad.write_text("stage1: {epochs: [1,\n")
    rc = train_main(["--data", str(tmp_path), "--config", str(bad), "--out",
                     str(tmp_path / "run")])
    _one_line_exit_2(rc, capsys.readouterr().err, "bad.yaml", "not valid YAML")
    rc = train_main(["--data", str(tmp_path), "--train", ",", "--out", str(tmp_path / "run")])
    _one_line_exit_2(rc, capsys.readouterr().err, "--train")
    assert not (tmp_path / "run").exists()


# --- 12. synth onto a processed dataset ---------------------------------------------------
def test_synth_refuses_to_replace_a_processed_dataset(tmp_path, capsys):
    ds = tmp_path / "CITY"
    (ds / "00").mkdir(parents=True)
    (ds / "00" / "poses.csv").write_text("frame\n")
    before = _tree_digest(tmp_path)
    rc = labkit_main(["synth", "--out", str(tmp_path), "--preset", "mini", "-q"])
    _one_line_exit_2(rc, capsys.readouterr().err, str(ds), "--overwrite", "00/poses.csv")
    assert _tree_digest(tmp_path) == before


# --- 13. two writers on one dataset -------------------------------------------------------
def test_a_second_writer_is_refused_with_the_first_ones_pid(tmp_path):
    import subprocess
    import sys
    import time

    code = ("import sys, time; from labkit.core.fileio import dataset_lock\n"
            f"with dataset_lock({str(tmp_path)!r}, 'mask'):\n"
            "    print('locked', flush=True); time.sleep(30)\n")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(LabError, match=f"`labkit mask` \\(pid {holder.pid}\\) is writing"):
            with dataset_lock(tmp_path, "align"):
                pass
    finally:
        holder.kill()
        holder.wait()
    t0 = time.time()
    with dataset_lock(tmp_path, "align"):  # the lock went with the process
        assert time.time() - t0 < 5


# --- 14. duplicate prediction timestamps --------------------------------------------------
def test_conflicting_duplicate_predictions_are_refused(tmp_path, capsys):
    ds = tmp_path / "CITY"
    (ds / "03").mkdir(parents=True)
    n = 5
    T = np.tile(geo.make_transform(np.eye(3), [0, 0, 3.0]), (n, 1, 1))
    write_poses(ds / "03" / "poses.csv", PoseTrack(np.arange(n), np.arange(n) * 0.1, T,
                                                   np.ones(n, bool)))
    write_frames(ds / "03" / "frames.csv", _frames(n))
    rows = ["# t tx ty tz qx qy qz qw"] + [f"{0.1 * i:.1f} 0 0 3 0 0 0 1" for i in range(n)]
    rows.insert(3, "0.1 0 0 3.5 0 0 0 1")
    (tmp_path / "est.tum").write_text("\n".join(rows) + "\n")
    rc = eval_main(["--seq", "CITY/03", "--predictions", str(tmp_path / "est.tum"),
                    "--data-root", str(tmp_path), "--out", str(tmp_path / "res")])
    _one_line_exit_2(rc, capsys.readouterr().err, "est.tum", "share the timestamp")


# --- 15. validation gaps ------------------------------------------------------------------
def _frames(n: int):
    import pandas as pd

    return pd.DataFrame({"frame": np.arange(n), "t_rgb": np.arange(n) * 0.1,
                         "t_lwir": np.arange(n) * 0.1 + 0.01,
                         "rgb_file": [f"rgb/{i:06d}.png" for i in range(n)],
                         "lwir_file": [f"lwir/{i:06d}.png" for i in range(n)]})


def test_frames_going_back_in_time_are_refused(tmp_path):
    f = _frames(5)
    f.loc[3, "t_lwir"] = 0.05
    write_frames(tmp_path / "frames.csv", f)
    with pytest.raises(LabError, match="frames.csv: row 5: t_lwir goes back in time"):
        read_frames(tmp_path / "frames.csv")


def test_negative_dilate_is_refused(tmp_path, capsys):
    rc = labkit_main(["mask", "--data", str(tmp_path), "--dilate", "-3"])
    _one_line_exit_2(rc, capsys.readouterr().err, "--dilate -3")


def test_a_renamed_rigid_body_and_a_bad_cell_name_the_file_and_line(tmp_path):
    take = read_motive_csv(MOTIVE)
    with pytest.raises(LabError, match=f"{MOTIVE}: rigid body 'Jason1' is not in the export"):
        take.rigid_body("Jason1")
    lines = MOTIVE.read_text(encoding="utf-8").splitlines()
    cells = lines[8].split(",")
    cells[5] = "abc"
    lines[8] = ",".join(cells)
    bad = tmp_path / "take.csv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(LabError, match=r"take.csv: line 9, column 6: 'abc' is not a number"):
        read_motive_csv(bad)


def test_the_cad_units_warning_is_given_once(tmp_path, caplog):
    obj = tmp_path / "big.obj"
    obj.write_text("v 0 0 0\nv 500 0 0\nv 0 500 0\nf 1 2 3\n")
    for _ in range(3):
        load_cad(obj)
    assert sum("check the units" in r.getMessage() for r in caplog.records) == 1


# --- 16. atomic writes keep the umask's file mode -----------------------------------------
def test_atomic_writes_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "a.txt") as tmp:
            tmp.write_text("x")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
        from labkit.core.fileio import atomic_dir

        with atomic_dir(tmp_path / "d"):
            pass
        assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
    finally:
        os.umask(old)


# --- the fuzz suite -----------------------------------------------------------------------
def _exits_cleanly(fn, path: Path) -> None:
    """fn(path) succeeds, or raises LabError naming the file; the file is unchanged."""
    before = path.read_bytes()
    try:
        fn(path)
    except LabError as e:
        assert path.name in str(e), str(e)
    assert path.read_bytes() == before


def _mutate(text: str, data) -> str:
    lines = text.splitlines()
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(lines) - 1))
        op = data.draw(st.sampled_from(["cell", "drop", "dup", "cut", "swap"]))
        cells = lines[i].split(",")
        if op == "cell":
            cells[data.draw(st.integers(0, len(cells) - 1))] = data.draw(st.sampled_from(
                ["", "nan", "inf", "-1", "1e308", "x", '"', "0", "2.5", "-0"]))
            lines[i] = ",".join(cells)
        elif op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "cut":
            lines[i] = lines[i][:data.draw(st.integers(0, len(lines[i])))]
        else:
            j = data.draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        if not lines:
            lines = [""]
    return "\n".join(lines) + "\n"


@HYPO
@given(data=st.data())
def test_fuzzed_frames_csv(tmp_path, data):
    path = tmp_path / "frames.csv"
    write_frames(path, _frames(6))
    path.write_text(_mutate(path.read_text(), data))
    _exits_cleanly(read_frames, path)


@HYPO
@given(data=st.data())
def test_fuzzed_poses_csv(tmp_path, data):
    path = tmp_path / "poses.csv"
    n = 6
    T = geo.pose_to_transform(np.tile([0.1, 0.0, 3.0], (n, 1)),
                              geo.quat_normalize(np.random.default_rng(0).normal(size=(n, 4))))
    write_poses(path, PoseTrack(np.arange(n), np.arange(n) * 0.1, T, np.ones(n, bool)))
    path.write_text(_mutate(path.read_text(), data))
    _exits_cleanly(read_poses, path)


@HYPO
@given(data=st.data())
def test_fuzzed_calib_yaml(tmp_path, data):
    path = tmp_path / "calib.yaml"
    write_calib(path, _calib())
    lines = path.read_text().splitlines()
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(lines) - 1))
        op = data.draw(st.sampled_from(["digit", "drop", "cut", "nan"]))
        if op == "digit" and any(c.isdigit() for c in lines[i]):
            k = data.draw(st.sampled_from([j for j, c in enumerate(lines[i]) if c.isdigit()]))
            lines[i] = lines[i][:k] + data.draw(st.sampled_from("0159-.")) + lines[i][k + 1:]
        elif op == "drop":
            del lines[i]
        elif op == "cut":
            lines = lines[:i]
        else:
            lines[i] = lines[i].replace("0.", ".nan", 1)
        if not lines:
            lines = [""]
    path.write_text("\n".join(lines) + "\n")
    _exits_cleanly(read_calib, path)


@HYPO
@given(data=st.data())
def test_fuzzed_motive_exports(tmp_path, data):
    path = tmp_path / "take.csv"
    path.write_text(_mutate(MOTIVE.read_text(encoding="utf-8"), data))
    _exits_cleanly(read_motive_csv, path)


@HYPO
@given(data=st.data())
def test_fuzzed_obj_files(tmp_path, data):
    path = tmp_path / "model.obj"
    text = "v 0 0 0\nv 0.5 0 0\nv 0 0.5 0\nv 0 0 0.5\nf 1 2 3\nf 1 3 4\nf 1 2 4\n"
    mutated = _mutate(text.replace(" ", ","), data).replace(",", " ")
    raw = mutated.encode("utf-8") + data.draw(st.binary(max_size=40))
    path.write_bytes(raw)
    _exits_cleanly(load_cad, path)


def test_an_obj_vertex_without_coordinates_is_one_line(tmp_path):
    """Found by test_fuzzed_obj_files: trimesh reads a "v" line of blanks into (N, 0) vertices."""
    path = tmp_path / "model.obj"
    path.write_text("v  \nv 0.5 0 0\nv 0 0.5 0\nv 0 0 0.5\nf 1 2 3\nf 1 3 4\nf 1 2 4\n")
    with pytest.raises(LabError, match="not three finite coordinates"):
        load_cad(path)


@HYPO
@given(data=st.data())
def test_fuzzed_prediction_files(tmp_path, data):
    from labkit.core.trajectory import read_tum

    path = tmp_path / "est.tum"
    rows = [f"{0.1 * i:.1f} 0 0 3 0 0 0 1" for i in range(6)]
    path.write_text(_mutate("\n".join(r.replace(" ", ",") for r in rows), data)
                    .replace(",", " "))
    _exits_cleanly(read_tum, path)
