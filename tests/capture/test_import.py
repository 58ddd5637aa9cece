"""`labkit import` and `labkit validate` on a lab's own files: the simulator's mini capture
rewritten the way a lab records it (timestamped folders, TIFF or 8-bit thermal, thermal at
another rate, the lab's own rigid-body names), and bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import yaml

from labkit.apps.cli import main as labkit_main
from labkit.capture.streams import folder_stream, thermal_to_layout
from labkit.core.dataset import read_frames, read_lab
from labkit.core.errors import LabError
from labkit.core.timing import pair_streams

NAMES = {"CameraRig": "Rig7", "Jason1": "SatMockup", "CalibBoard": "Board3"}


def _lab_files(native: Path, out: Path, capture: str, thermal: str = "png",
               thermal_every: int = 1, jitter_s: float = 0.0) -> dict:
    """One capture of the native dataset as a lab records it: vis/vis_<us>.png,
    ir/ir_<us>.<ext> (every thermal_every-th frame, times jittered), take.csv with the lab's
    rigid-body names."""
    frames = read_frames(native / capture / "frames.csv")
    vis, ir = out / capture / "vis", out / capture / "ir"
    vis.mkdir(parents=True)
    ir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i, row in frames.iterrows():
        shutil.copy(native / capture / row.rgb_file, vis / f"vis_{round(row.t_rgb * 1e6)}.png")
        if i % thermal_every:
            continue
        t = row.t_lwir + rng.normal(0, jitter_s) if jitter_s else row.t_lwir
        src = native / capture / row.lwir_file
        if thermal == "png":
            shutil.copy(src, ir / f"ir_{round(t * 1e6)}.png")
        elif thermal == "tiff":
            tifffile.imwrite(ir / f"ir_{round(t * 1e6)}.tiff",
                             cv2.imread(str(src), cv2.IMREAD_UNCHANGED))
        else:  # 8-bit automatic gain
            img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED).astype(np.float32)
            agc = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
            cv2.imwrite(str(ir / f"ir_{round(t * 1e6)}.png"), agc)
    text = (native / capture / "mocap.csv").read_text()
    for a, b in NAMES.items():
        text = text.replace(f",{a},", f",{b},").replace(f",{a}:", f",{b}:")
        text = text.replace(f",{a}\r", f",{b}\r")
    (out / capture / "take.csv").write_text(text)
    return {"rgb": vis, "lwir": ir, "mocap": out / capture / "take.csv"}


def _import(ds: Path, capture: str, files: dict, *extra: str) -> int:
    where = ["--calib"] if capture == "calib" else ["--seq", capture]
    return labkit_main(["import", "--out", str(ds), *where, "--rgb", str(files["rgb"]),
                        "--lwir", str(files["lwir"]), "--mocap", str(files["mocap"]),
                        "--time-unit", "us", "--rig-body", "Rig7", "--target-body",
                        "SatMockup", "--board-body", "Board3", *extra])


def _board_markers(native: Path, tmp: Path) -> str:
    doc = yaml.safe_load((native / "calib" / "board.yaml").read_text())
    path = tmp / "board_markers.yaml"
    path.write_text(yaml.safe_dump(doc["markers"]))
    return str(path)


def test_an_imported_capture_calibrates_and_ingests_like_the_native_one(mini_ingested,
                                                                       tmp_path):
    """Same frames, times and images, the lab's own names: calibrate and ingest give the
    native dataset's calib.yaml and poses (``mini_ingested``) to the byte."""
    native = tmp_path / "native"
    shutil.copytree(mini_ingested, native)
    ds = tmp_path / "LAB"
    model = tmp_path / "lab_cad"  # the lab's own file name for its model
    shutil.copytree(native / "cad", model)
    (model / "jason1.obj").rename(model / "mockup.obj")
    target = ["--target", "chessboard:9x6:0.06", "--board-markers",
              _board_markers(native, tmp_path), "--cad", str(model / "mockup.obj")]
    assert _import(ds, "calib", _lab_files(native, tmp_path / "lab", "calib"), *target) == 0
    for s in ("00", "01", "02", "03"):
        assert _import(ds, s, _lab_files(native, tmp_path / "lab", s)) == 0
    lab = read_lab(ds)
    assert (lab.rig_body, lab.cad) == ("Rig7", "cad/mockup.obj")
    assert (ds / "cad" / "markers.json").is_file()
    assert labkit_main(["validate", "--data", str(ds)]) == 0
    assert labkit_main(["calibrate", "--data", str(ds), "-q"]) == 0
    assert labkit_main(["ingest", "--data", str(ds), "-q"]) == 0
    assert (ds / "calib.yaml").read_bytes() == (native / "calib.yaml").read_bytes()
    for s in ("00", "03"):
        assert (ds / s / "poses.csv").read_bytes() == (native / s / "poses.csv").read_bytes()
    assert labkit_main(["validate", "--data", str(ds)]) == 0  # with calib.yaml's checks
    for d in (native, ds):  # the lab's model, found through lab.yaml
        assert labkit_main(["align", "--data", str(d), "--seq", "03", "-q"]) == 0
        assert labkit_main(["mask", "--data", str(d), "--seq", "03", "-q"]) == 0
    masks = [sorted((d / "03" / "mask").glob("*.png")) for d in (native, ds)]
    assert [p.read_bytes() for p in masks[0]] == [p.read_bytes() for p in masks[1]]
    # A tiny training and its evaluation run on the imported dataset (the lab's model
    # gives the keypoints; a smoke run, so it trains on the sequence it is evaluated on).
    from chinet.cli import train_main
    from eval.cli import main as eval_main

    assert train_main(["--data", str(ds), "--train", "03", "--config", "tiny", "--stages",
                       "2,3", "--arch", "cnn", "--out", str(tmp_path / "run"), "-q"]) == 0
    assert eval_main(["--seq", "LAB/03", "--run", str(tmp_path / "run"), "--data-root",
                      str(tmp_path), "--out", str(tmp_path / "res")]) == 0
    assert (tmp_path / "res" / "metrics.json").is_file()


@pytest.mark.parametrize("thermal, unit", [("tiff", "counts"), ("agc8", "agc8")])
def test_thermal_at_half_rate_with_jitter_tiff_and_agc(mini, tmp_path, thermal, unit, capsys):
    files = _lab_files(mini, tmp_path / "lab", "02", thermal, thermal_every=2, jitter_s=0.003)
    ds = tmp_path / "LAB"
    assert _import(ds, "02", files, "--thermal-unit", unit) == 0
    frames = read_frames(ds / "02" / "frames.csv")
    native = read_frames(mini / "02" / "frames.csv")
    assert len(frames) == (len(native) + 1) // 2  # every visible frame with its own thermal
    assert np.abs(frames.t_lwir - frames.t_rgb).max() < 0.05  # half the 10 Hz period
    lwir = cv2.imread(str(ds / "02" / frames.lwir_file[0]), cv2.IMREAD_UNCHANGED)
    assert lwir.dtype == np.uint16 and lwir.ndim == 2
    if unit == "agc8":
        assert lwir.max() <= 255 and read_lab(ds).thermal_unit == "agc8"
        assert capsys.readouterr().err.count("radiometry is lost") == 1
    else:
        src = cv2.imread(str(mini / "02" / native.lwir_file[0]), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(lwir, src)


def test_pairing_rules():
    t_rgb = np.arange(10) * 0.1
    t_lwir = np.array([0.01, 0.21, 0.22, 0.48, 0.9, 2.0])
    p = pair_streams(t_rgb, t_lwir)
    assert p.max_dt == pytest.approx(0.05)
    # 0.2 takes 0.21, the nearer of 0.21 and 0.22; 0.48 pairs with 0.5; 2.0 with nothing.
    assert p.match.tolist() == [0, -1, 1, -1, -1, 3, -1, -1, -1, 4]
    assert p.unpaired_b == [2, 5]


def test_bad_input_is_one_line(tmp_path, capsys):
    vis, ir = tmp_path / "vis", tmp_path / "ir"
    vis.mkdir()
    ir.mkdir()
    for i in range(5):
        cv2.imwrite(str(vis / f"v_{i * 100}.png"), np.zeros((8, 8, 3), np.uint8))
        cv2.imwrite(str(ir / f"i_{i * 100 + 5000}.png"), np.zeros((8, 8), np.uint16))
    take = tmp_path / "take.csv"
    shutil.copy(Path(__file__).parents[1] / "data" / "motive" /
                "rofunc_take_2023-03-29_head.csv", take)
    base = ["import", "--out", str(tmp_path / "DS"), "--seq", "00", "--rgb", str(vis),
            "--lwir", str(ir), "--mocap", str(take), "--time-unit", "ms"]
    # The export has rigid bodies Left, Right, Box: the default names are not there.
    assert labkit_main(base) == 2
    assert "rigid body 'CameraRig' is not in the export" in capsys.readouterr().err
    named = base + ["--rig-body", "Left", "--target-body", "Box"]
    assert labkit_main(named) == 2  # thermal 5 s after the visible frames
    assert "only 0 visible frame(s) have a thermal frame" in capsys.readouterr().err
    for i in range(5):  # the thermal frames 5 ms after the visible ones
        (ir / f"i_{i * 100 + 5000}.png").rename(ir / f"i_{i * 100 + 5}.png")
    assert labkit_main(named + ["--thermal-unit", "agc8"]) == 2
    assert "agc8 declared, but the frame is uint16" in capsys.readouterr().err
    assert not (tmp_path / "DS" / "00").exists()
    assert labkit_main(named) == 0  # and as raw counts they import
    cv2.imwrite(str(ir / "dup_5.png"), np.zeros((8, 8), np.uint16))
    with pytest.raises(LabError, match="have the same time"):
        folder_stream(ir, "ms")
    with pytest.raises(LabError, match="holds no time"):
        cv2.imwrite(str(vis / "cover.png"), np.zeros((8, 8, 3), np.uint8))
        folder_stream(vis, "ms")


def test_thermal_units_contradicting_the_data():
    with pytest.raises(LabError, match="8-bit thermal frame cannot be counts"):
        thermal_to_layout(np.zeros((4, 4), np.uint8), Path("t.png"), "counts")
    with pytest.raises(LabError, match="3-channel thermal frame cannot be centikelvin"):
        thermal_to_layout(np.zeros((4, 4, 3), np.uint8), Path("t.png"), "centikelvin")
    out = thermal_to_layout(np.full((2, 2), 21.5, np.float32), Path("t.tiff"), "celsius")
    assert out.dtype == np.uint16 and out[0, 0] == 2150


def _write_bag(path: Path, native: Path, capture: str, ros2: str | None) -> None:
    """The capture's two streams as a bag: ROS1 with raw Images (rgb8, mono16), or ROS2
    (storage ``ros2``: sqlite3 or mcap) with a CompressedImage (png) visible stream and a
    16UC1 thermal one."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]

    def header(t):
        return Header(stamp=Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9))),
                      frame_id="cam") if ros2 else Header(seq=0, stamp=Time(
                          sec=int(t), nanosec=int(round((t - int(t)) * 1e9))), frame_id="cam")

    frames = read_frames(native / capture / "frames.csv")
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if ros2 == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer
        writer, serialize = Writer(path), ts.serialize_ros1
    with writer:
        vis_type = "sensor_msgs/msg/CompressedImage" if ros2 else "sensor_msgs/msg/Image"
        c_vis = writer.add_connection("/vis/image", vis_type, typestore=ts)
        c_ir = writer.add_connection("/ir/image", "sensor_msgs/msg/Image", typestore=ts)
        for _, row in frames.iterrows():
            bgr = cv2.imread(str(native / capture / row.rgb_file))
            ir = cv2.imread(str(native / capture / row.lwir_file), cv2.IMREAD_UNCHANGED)
            if ros2:
                vis = T[vis_type](header=header(row.t_rgb), format="png", data=np.frombuffer(
                    cv2.imencode(".png", bgr)[1].tobytes(), np.uint8))
            else:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                vis = T[vis_type](header=header(row.t_rgb), height=rgb.shape[0],
                                  width=rgb.shape[1], encoding="rgb8", is_bigendian=0,
                                  step=rgb.shape[1] * 3, data=rgb.reshape(-1))
            therm = T["sensor_msgs/msg/Image"](
                header=header(row.t_lwir), height=ir.shape[0], width=ir.shape[1],
                encoding="16UC1" if ros2 else "mono16", is_bigendian=0, step=ir.shape[1] * 2,
                data=ir.reshape(-1).view(np.uint8))
            writer.write(c_vis, int(row.t_rgb * 1e9), serialize(vis, vis_type))
            writer.write(c_ir, int(row.t_lwir * 1e9),
                         serialize(therm, "sensor_msgs/msg/Image"))


@pytest.mark.parametrize("ros2", [None, "sqlite3", "mcap"], ids=["ros1", "ros2-sqlite3",
                                                                 "ros2-mcap"])
def test_bags_import_the_same_frames(mini, tmp_path, ros2, capsys):
    bag = tmp_path / ("run02" if ros2 else "run02.bag")
    _write_bag(bag, mini, "02", ros2)
    take = tmp_path / "take.csv"
    shutil.copy(mini / "02" / "mocap.csv", take)
    ds = tmp_path / "LAB"
    base = ["import", "--out", str(ds), "--seq", "02", "--bag", str(bag), "--mocap", str(take)]
    assert labkit_main([*base, "--rgb-topic", "/vis/image", "--lwir-topic", "/nope"]) == 2
    assert "no topic /nope (topics: /ir/image" in capsys.readouterr().err
    assert labkit_main([*base, "--rgb-topic", "/vis/image", "--lwir-topic", "/ir/image"]) == 0
    got, want = read_frames(ds / "02" / "frames.csv"), read_frames(mini / "02" / "frames.csv")
    np.testing.assert_allclose(got.t_rgb, want.t_rgb, atol=1e-6)
    np.testing.assert_allclose(got.t_lwir, want.t_lwir, atol=1e-6)
    for col, flags in (("rgb_file", cv2.IMREAD_COLOR), ("lwir_file", cv2.IMREAD_UNCHANGED)):
        for a, b in zip(got[col][:5], want[col][:5], strict=True):
            assert np.array_equal(cv2.imread(str(ds / "02" / a), flags),
                                  cv2.imread(str(mini / "02" / b), flags))


def _write_video(path: Path, images: list[np.ndarray], times: list[float], gray16: bool):
    """A lossless FFV1 Matroska video (bgr0 colour, or gray16le) with millisecond pts."""
    import fractions

    import av

    with av.open(str(path), "w") as out:
        stream = out.add_stream("ffv1")
        stream.width, stream.height = images[0].shape[1], images[0].shape[0]
        stream.pix_fmt = "gray16le" if gray16 else "bgr0"
        stream.time_base = stream.codec_context.time_base = fractions.Fraction(1, 1000)
        for img, t in zip(images, times, strict=True):
            frame = av.VideoFrame.from_ndarray(img, format="gray16le" if gray16 else "bgr24")
            frame.pts, frame.time_base = round(t * 1000), stream.time_base
            out.mux(stream.encode(frame))
        out.mux(stream.encode(None))


def test_videos_import_the_same_frames_at_their_timestamps(mini, tmp_path, capsys):
    pytest.importorskip("av")
    frames = read_frames(mini / "02" / "frames.csv")
    vis = [cv2.imread(str(mini / "02" / f)) for f in frames.rgb_file]
    ir = [cv2.imread(str(mini / "02" / f), cv2.IMREAD_UNCHANGED) for f in frames.lwir_file]
    # The videos' own clocks start at 0 (ms pts); the capture clock comes from a CSV for the
    # visible stream, from the thermal video's pts shifted to the same origin.
    _write_video(tmp_path / "vis.mkv", vis, list(frames.t_rgb - frames.t_rgb[0]), False)
    _write_video(tmp_path / "ir.mkv", ir, list(frames.t_lwir), True)
    times = tmp_path / "vis_times.csv"
    times.write_text("frame,t\n" + "".join(f"{i},{t:.6f}\n" for i, t in enumerate(frames.t_rgb)))
    take = tmp_path / "take.csv"
    shutil.copy(mini / "02" / "mocap.csv", take)
    ds = tmp_path / "LAB"
    assert labkit_main(["import", "--out", str(ds), "--seq", "02", "--rgb",
                        str(tmp_path / "vis.mkv"), "--rgb-times", str(times), "--lwir",
                        str(tmp_path / "ir.mkv"), "--mocap", str(take)]) == 0
    got = read_frames(ds / "02" / "frames.csv")
    np.testing.assert_allclose(got.t_rgb, frames.t_rgb, atol=1e-6)
    np.testing.assert_allclose(got.t_lwir, frames.t_lwir, atol=5e-4)  # ms pts
    for k in (0, 7, len(got) - 1):
        assert np.array_equal(cv2.imread(str(ds / "02" / got.rgb_file[k])), vis[k])
        assert np.array_equal(cv2.imread(str(ds / "02" / got.lwir_file[k]),
                                         cv2.IMREAD_UNCHANGED), ir[k])
    bad = tmp_path / "short.csv"
    bad.write_text("frame,t\n0,1.0\n")
    assert labkit_main(["import", "--out", str(tmp_path / "B"), "--seq", "02", "--rgb",
                        str(tmp_path / "vis.mkv"), "--rgb-times", str(bad), "--lwir",
                        str(tmp_path / "ir.mkv"), "--mocap", str(take)]) == 2
    assert "one row per frame of vis.mkv" in capsys.readouterr().err
