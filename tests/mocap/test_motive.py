"""The Motive CSV reader and writer: a real export, fuzzed exports, both parsers, Euler
exports, `labkit mocap info`."""

import datetime
from unittest import mock

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from labkit.core import geometry as geo
from labkit.core.errors import LabError
from labkit.mocap import motive
from labkit.mocap.motive import read_motive_csv
from tests.conftest import TEST_DATA, run_cli

REAL = TEST_DATA / "motive" / "rofunc_take_2023-03-29_head.csv"


def test_real_motive_export_head():
    take = read_motive_csv(REAL)
    assert list(take.rigid_bodies) == ["Left", "Right", "Box"]
    assert len(take.time) == 4 and take.frame_rate == 120.0
    assert take.header["Capture Start Time"].endswith("下午")  # kept as text
    left = take.rigid_body("Left")
    # First data row: X,Y,Z,W = 0.032550, 0.490528, 0.814384, 0.308385; position in mm.
    np.testing.assert_allclose(left.quat[0], [0.308385, 0.032550, 0.490528, 0.814384])
    np.testing.assert_allclose(left.position[0], [-0.07961071, 0.8231225, 0.21248242])
    assert set(left.markers) == {"Marker1", "Marker2", "Marker3", "Marker4"}
    assert len(take.markers) == 12
    with pytest.raises(LabError, match="rigid bodies: Left, Right, Box"):
        take.rigid_body("Jason1")


LINES = REAL.read_text(encoding="utf-8").splitlines()


@given(st.integers(0, len(LINES) - 1), st.integers(0, 200), st.sampled_from(
    ["", "x", "1e309", "nan", "-", '"', ",", "Centimeters", "Meters", "Feet", "Euler", "XYZ",
     "Frame", "Rigid Body", "3.5"]),
    st.sampled_from(["replace", "insert", "delete", "truncate"]), st.booleans())
def test_fuzzed_exports_parse_or_fail_clearly(tmp_path_factory, line, cell, value, op,
                                              use_pyarrow):
    rows = [ln.split(",") for ln in LINES]
    r = rows[line]
    c = min(cell, len(r) - 1)
    if op == "replace":
        r[c] = value
    elif op == "insert":
        r.insert(c, value)
    elif op == "delete":
        del r[c]
    else:
        rows[line] = r[:c]
    path = tmp_path_factory.mktemp("fuzz") / "take.csv"
    path.write_text("\n".join(",".join(x) for x in rows), encoding="utf-8")
    try:
        with _csv_backend(use_pyarrow):
            take = read_motive_csv(path)
    except LabError as e:
        assert str(path) in str(e)
        return
    # A parse that succeeds agrees with the clean parse on every data row the mutation left
    # alone, in the unit the (possibly mutated) header states.
    units = {"Millimeters": 1e-3, "Centimeters": 1e-2, "Meters": 1.0}
    scale = units[take.header["Length Units"]] / 1e-3
    assert np.isfinite(take.time).all()
    data_row = line - 7
    # A data line the mutation left blank (or cut short at the end) is skipped, so the rows
    # after it move up by one.
    dropped = len(take.time) < len(CLEAN.time)
    src = [j + int(dropped and j >= data_row) for j in range(len(take.time))]
    pairs = [(j, i) for j, i in enumerate(src) if i != data_row and i < len(CLEAN.time)]
    got, want = [j for j, _ in pairs], [i for _, i in pairs]
    for name, b in take.rigid_bodies.items():
        if name not in CLEAN.rigid_bodies:
            continue
        ref = CLEAN.rigid_bodies[name]
        np.testing.assert_allclose(b.position[got], ref.position[want] * scale, rtol=1e-9)
        np.testing.assert_allclose(b.quat[got], ref.quat[want], rtol=1e-9)


CLEAN = read_motive_csv(REAL)


def _csv_backend(use_pyarrow: bool):
    """Parse with pyarrow (the `fast` extra, installed with dev) or with pandas alone."""
    import pyarrow.csv

    return mock.patch.object(motive, "_pyarrow_csv",
                             lambda: pyarrow.csv if use_pyarrow else None)


def test_parsers_agree_with_the_written_values(tmp_path):
    # Occlusion gaps, markers, a BOM and CRLF: pyarrow, pandas and the line-by-line path
    # (forced by one quoted cell) must all give back what was written, to its 6 decimals.
    rng = np.random.default_rng(3)
    n = 3000
    q = Rotation.random(n, random_state=4).as_quat(scalar_first=True)
    pos = rng.uniform(-2, 2, (n, 3))
    q[100:140], pos[100:140] = np.nan, np.nan
    markers = {"Marker1": pos + 0.05, "Marker2": pos - 0.05}
    path = tmp_path / "take.csv"
    motive.write_motive_csv(path, np.arange(n) / 120, [motive.RigidBodyTrack(
        "Jason1", pos, q, markers)], {"Free1": pos * 2}, 120.0, "t", "2026-12-12")
    raw = path.read_bytes()
    path.write_bytes(b"\xef\xbb\xbf" + raw)
    quoted = tmp_path / "quoted.csv"
    lines = raw.split(b"\r\n")
    lines[9] = b'"' + lines[9].replace(b",", b'",', 1)
    quoted.write_bytes(b"\r\n".join(lines))
    takes = []
    for use_pyarrow in (True, False):
        with _csv_backend(use_pyarrow):
            takes += [read_motive_csv(path), read_motive_csv(quoted)]
    for take in takes:
        body = take.rigid_body("Jason1")
        np.testing.assert_allclose(body.position, pos, atol=1e-8)  # written in mm, 6 decimals
        sign = np.sign((body.quat * q).sum(1, keepdims=True))
        np.testing.assert_allclose(body.quat * sign, q, atol=5e-7)
        np.testing.assert_allclose(body.markers["Marker2"], pos - 0.05, atol=1e-8)
        np.testing.assert_allclose(take.markers["Free1"], pos * 2, atol=1e-8)
        np.testing.assert_array_equal(take.time, takes[0].time)
        np.testing.assert_array_equal(body.position, takes[0].rigid_body("Jason1").position)


def test_arrow_parses_its_own_memory_not_pythons(tmp_path):
    # Arrow's CSV reader drops its input on a worker thread, sometimes after read_csv has
    # returned; when that input wraps Python memory the release needs the GIL, and during
    # interpreter exit the process aborts ('terminate called without an active exception',
    # exit -6; seen in CI after `labkit ingest` refused an export).
    import pyarrow

    data = b"frame,time\n" + b"".join(b"%d,%g\n" % (i, i / 120) for i in range(2000))
    path = tmp_path / "block.csv"
    path.write_bytes(data)
    real_reader, blocks = pyarrow.BufferReader, []

    def reader(buf):
        blocks.append(buf)
        return real_reader(buf)

    with mock.patch.object(pyarrow, "BufferReader", reader), _csv_backend(True):
        arr = motive._numeric_fast(path, data, 11, len(data), 2)
    np.testing.assert_allclose(arr[:, 1], np.arange(2000) / 120, rtol=1e-5)
    python_memory = np.frombuffer(data, np.uint8).ctypes.data
    (block,) = blocks
    assert block.to_pybytes() == data[11:]
    assert not python_memory <= block.address < python_memory + len(data)


def test_mocap_info_cli():
    r = run_cli(["labkit.apps.cli", "mocap", "info", str(REAL)])
    assert r.returncode == 0
    assert "rigid body Left: 4 markers" in r.stdout and "120 Hz" in r.stdout


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_exports_read_as_intrinsic_rotations(tmp_path, order):
    """Euler columns hold the angles about X, Y, Z (degrees); the rotation applies them
    intrinsically in the stated order: R = R_a1(t1) R_a2(t2) R_a3(t3), built here by hand."""
    from labkit.mocap.motive import RigidBodyTrack, write_motive_csv

    def axis_rot(axis, deg):
        v = np.zeros(3)
        v["XYZ".index(axis)] = np.radians(deg)
        return geo.axis_angle_to_matrix(v)

    angles = np.array([[10.0, -35.0, 60.0], [-120.0, 20.0, 5.0], [0.0, 0.0, 0.0]])
    R = np.stack([axis_rot(order[0], a["XYZ".index(order[0])]) @
                  axis_rot(order[1], a["XYZ".index(order[1])]) @
                  axis_rot(order[2], a["XYZ".index(order[2])]) for a in angles])
    q = geo.matrix_to_quat(R)
    pos = np.array([[0.1, 0.2, 0.3], [np.nan] * 3, [1.0, -2.0, 0.5]])
    q[1] = np.nan
    path = tmp_path / "euler.csv"
    write_motive_csv(path, np.arange(3) / 120, [RigidBodyTrack("Jason1", pos, q)], {}, 120.0,
                     "t", "2026-12-12 06.00.00.000 PM", unit="Centimeters", rotation=order)
    assert f"Rotation Type,{order}" in path.read_text()
    b = read_motive_csv(path).rigid_body("Jason1")
    ok = [0, 2]
    np.testing.assert_allclose(geo.quat_to_matrix(b.quat[ok]), R[ok], atol=1e-6)
    np.testing.assert_allclose(b.position[ok], pos[ok], atol=1e-8)
    assert not b.valid[1]
    # Euler columns under a quaternion header are refused, naming the rigid body.
    text = path.read_text().replace(f"Rotation Type,{order}", "Rotation Type,Quaternion")
    path.write_text(text)
    with pytest.raises(LabError, match="Jason1"):
        read_motive_csv(path)


def test_a_local_export_is_refused_and_an_unknown_version_warns(tmp_path, caplog):
    lines = REAL.read_text(encoding="utf-8").splitlines()
    local = tmp_path / "local.csv"
    local.write_text("\n".join([lines[0].replace("Global", "Local"), *lines[1:]]) + "\n")
    with pytest.raises(LabError, match="local.csv: Coordinate Space 'Local'"):
        read_motive_csv(local)
    future = tmp_path / "future.csv"
    future.write_text("\n".join([lines[0].replace(",1.23,", ",9.1,"), *lines[1:]]) + "\n")
    assert len(read_motive_csv(future).time) == 4
    assert any("Format Version 9.1" in r.getMessage() for r in caplog.records)


def test_a_takes_start_from_its_frame_counter_or_its_wall_clock():
    """The real export's header: Capture Start Frame 87471 at 120 Hz, and its wall clock
    '2023-03-29 06.23.40.520 下午' (PM in Chinese) read as 18:23:40.520."""
    path = REAL
    header = motive.read_motive_header(path)
    assert motive.take_start_s(header, path) == (87471 / 120, "Capture Start Frame")
    wall, how = motive.take_start_s({**header, "Capture Start Frame": "0"}, path)
    day = (datetime.date(2023, 3, 29) - datetime.date(2000, 1, 1)).days * 86400.0
    assert how == "Capture Start Time" and wall - day == pytest.approx(18 * 3600 + 23 * 60
                                                                        + 40.52, abs=1e-6)
    am, _ = motive.take_start_s({"Capture Start Time": "2023-03-29 12.00.00.000 AM"}, path)
    assert am == day
    with pytest.raises(LabError, match="start is not known"):
        motive.take_start_s({"Capture Start Time": "yesterday"}, path)
