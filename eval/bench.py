"""Benchmarks (not tests): ``python -m eval.bench NAME``; figures go to docs/benchmarks.md.

Each benchmark prints what it measured, the machine, and the date, in one block that can be
pasted into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import tempfile
import time
from collections.abc import Callable
from unittest import mock

import numpy as np


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _rate(fn: Callable[[], object], n: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


def bench_render(n: int = 100) -> dict[str, float]:
    """Frames per second of the renderer for jason1.obj at 744x490 (distorted camera)."""
    from labkit.core.cad import load_cad
    from labkit.core.camera import Camera
    from labkit.core.geometry import look_at
    from labkit.render import Light, Renderer

    cam = Camera(744, 490, [[800, 0, 371.5], [0, 800, 244.5], [0, 0, 1]],
                 [-0.25, 0.1, 0.0005, -0.0003, -0.02])
    model = load_cad("jason1.obj")
    with Renderer(cam) as r:
        r.add_object("target", model)
        r.set_lights([Light("directional", np.eye(4))])
        angles = iter(np.linspace(0, 20 * np.pi, 100 * n))

        def pose():
            a = next(angles)
            return {"target": look_at([2.5 * np.sin(a), -2.5 * np.cos(a), 0.8], [0, 0, 0.3])}

        return {
            "mask_fps": _rate(lambda: r.render(pose()), n),
            "colour_depth_fps": _rate(lambda: r.render(pose(), colour=True), n),
            "colour_depth_parts_fps": _rate(lambda: r.render(pose(), colour=True, parts=True),
                                            n),
        }


def bench_synth(seconds: float = 8.0) -> dict[str, float]:
    """Frame pairs per second of ``labkit synth`` at the city preset's resolution, end to end
    (planning, mocap export, rendering on all cores, PNG writing, pool start-up), on a capture
    shortened to ``seconds`` per sequence with the city preset's mix (a calibration capture a
    tenth as long as the four sequences together), at the defaults (sequences point-sampled,
    calibration capture 2x supersampled) and with the sequences 2x supersampled too."""
    import dataclasses
    import tempfile

    from labkit import sim
    from labkit.core.options import RunOptions
    from labkit.sim.synth import SynthOptions, synthesize

    preset = dataclasses.replace(sim.PRESETS["city"], max_seconds=seconds,
                                 calib_seconds=0.4 * seconds)
    full = 3000 + 300  # city: 3000 sequence pairs + 30 s of calibration at 10 Hz
    out = {}
    for name, ss in (("default", 1), ("supersample2", 2)):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            root = synthesize(tmp, SynthOptions(preset=preset, supersample=ss),
                              run=RunOptions(progress=False)).dataset
            elapsed = time.perf_counter() - t0
            pairs = sum(1 for _ in root.glob("*/rgb/*.png"))
        out[f"{name}_pairs_per_s"] = pairs / elapsed
        out[f"{name}_city_minutes"] = full / (pairs / elapsed) / 60
    return out


def bench_calibrate(data: str = "data/CITY") -> dict[str, float]:
    """Seconds for dataset-mode ``labkit calibrate`` (detection on all cores, calibration,
    report, plots) on an existing capture, by default the city preset's; and for a second
    run whose board detections come from the cache."""
    from pathlib import Path

    from calib.pipeline import calibrate_dataset
    from labkit.core.options import RunOptions

    if not (Path(data) / "calib").is_dir():
        raise SystemExit(f"{data}: no calibration capture; run `labkit synth --out "
                         f"{Path(data).parent}` first (or pass --data)")
    out = {}
    # The detection itself (the cache off), then a second run that takes it from the cache.
    with tempfile.TemporaryDirectory(prefix="labkit-bench-cache-") as cache:
        for name, setting in (("seconds", "off"), ("cached_seconds", cache)):
            with mock.patch.dict(os.environ, LABKIT_CACHE=setting):
                if setting == cache:  # fill it
                    calibrate_dataset(data, run=RunOptions(progress=False))
                t0 = time.perf_counter()
                report = calibrate_dataset(data, run=RunOptions(progress=False))
                out[name] = time.perf_counter() - t0
    return {**out, "rgb_views": len(report["rgb"]["per_view_rms_px"]),
            "lwir_views": len(report["lwir"]["per_view_rms_px"])}


def _mocap_case(rows: int, markers_per_body: int) -> dict[str, float]:
    import csv
    import tempfile
    from pathlib import Path

    from labkit.mocap.motive import RigidBodyTrack, read_motive_csv, write_motive_csv

    rng = np.random.default_rng(0)
    t = np.arange(rows) / 120.0
    bodies = []
    for name in ("Jason1", "CameraRig", "CalibBoard"):
        q = rng.normal(size=(rows, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        pos = rng.uniform(-2, 2, (rows, 3))
        for g in rng.integers(0, rows - 50, 20):  # occlusion gaps: blank cells
            q[g:g + 40], pos[g:g + 40] = np.nan, np.nan
        markers = {f"Marker{k}": pos + rng.normal(0, 0.05, 3)
                   for k in range(1, markers_per_body + 1)}
        bodies.append(RigidBodyTrack(name, pos, q, markers))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "take.csv"
        write_motive_csv(path, t, bodies, {}, 120.0, "bench", "2026-12-12 06.00.00.000 PM")
        size_mb = path.stat().st_size / 1e6
        t0 = time.perf_counter()
        take = read_motive_csv(path)
        ours = time.perf_counter() - t0
        assert len(take.time) == rows and len(take.rigid_bodies) == 3
        t0 = time.perf_counter()
        with path.open(newline="") as f:
            reader = csv.reader(f)
            for _ in range(7):
                next(reader)
            plain = [[float(c) if c else np.nan for c in r] for r in reader]
        plain_s = time.perf_counter() - t0
        assert len(plain) == rows
    return {"columns": 2 + 3 * (7 + 3 * markers_per_body), "file_mb": size_mb,
            "read_motive_csv_s": ours, "plain_csv_module_s": plain_s,
            "speedup": plain_s / ours}


def _motive_parser() -> str:
    import importlib.util

    return "pyarrow" if importlib.util.find_spec("pyarrow") else "pandas"


def bench_mocap(rows: int = 1_000_000) -> dict[str, float]:
    """Seconds to parse a Motive export of ``rows`` frames with 3 rigid bodies (millimetres,
    occlusion gaps) with ``read_motive_csv`` and with a plain csv-module reader (csv.reader
    + float per cell) of the same file: rigid-body poses only, and with 4 rigid-body
    markers per body (what ``labkit ingest`` needs for the board and T_body_cad).  The
    parser is pyarrow's with the `fast` extra installed, else pandas' (``parser``)."""
    out: dict[str, float | str] = {"rows": float(rows), "parser": _motive_parser()}
    for label, markers in (("poses", 0), ("poses_markers", 4)):
        for k, v in _mocap_case(rows, markers).items():
            out[f"{label}_{k}"] = v
    return out


def _sequence_copy(data: str, seq: str, tmp: str):
    """A throwaway dataset with calib.yaml, cad/ and one sequence of ``data``."""
    import shutil
    from pathlib import Path

    src, dst = Path(data), Path(tmp) / Path(data).name
    if not (src / seq / "poses.csv").is_file() or not (src / "calib.yaml").is_file():
        raise SystemExit(f"{src}: needs calib.yaml and {seq}/poses.csv (labkit calibrate and "
                         "labkit ingest; for 744x490 use the city preset: labkit synth "
                         "--preset city)")
    dst.mkdir(parents=True)
    shutil.copy(src / "calib.yaml", dst / "calib.yaml")
    if (src / "cad").is_dir():
        shutil.copytree(src / "cad", dst / "cad")
    shutil.copytree(src / seq, dst / seq, ignore=shutil.ignore_patterns(
        "lwir_aligned", "mask", "masked"))
    return dst


def bench_align_mask(data: str = "data/CITY", seq: str = "03") -> dict[str, float]:
    """Frames per second of ``labkit align`` (depth mode) and ``labkit mask`` on one
    sequence of an ingested dataset, all cores, PNG reading and writing included."""
    import tempfile

    from labkit.core.dataset import read_calib
    from labkit.core.options import RunOptions
    from labkit.imaging.align import align_dataset
    from labkit.imaging.mask import mask_dataset

    with tempfile.TemporaryDirectory() as tmp:
        ds = _sequence_copy(data, seq, tmp)
        n = sum(1 for _ in (ds / seq / "rgb").glob("*.png"))
        cam = read_calib(ds / "calib.yaml").rgb
        t0 = time.perf_counter()
        align_dataset(ds, run=RunOptions(seqs=[seq], progress=False))
        t_align = time.perf_counter() - t0
        t0 = time.perf_counter()
        mask_dataset(ds, run=RunOptions(seqs=[seq], progress=False))
        t_mask = time.perf_counter() - t0
    return {"frames": n, "width": cam.width, "height": cam.height,
            "align_fps": n / t_align, "mask_fps": n / t_mask}


def bench_register(data: str = "data/CITY", seq: str = "01") -> dict[str, float]:
    """Seconds of ``labkit register`` (the default part fit, and ``--rigid``) on a copy of
    an ingested dataset, and frames per second of ``labkit mask --refine`` on one of its
    sequences (every frame refined against both cameras' images; aligned first, untimed),
    all cores."""
    import shutil
    import tempfile
    from pathlib import Path

    from labkit.core.options import RunOptions
    from labkit.imaging.align import align_dataset
    from labkit.imaging.mask import MaskOptions, mask_dataset
    from labkit.imaging.register import RegisterOptions, register_body_cad

    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(shutil.copytree(data, Path(tmp) / Path(data).name))
        n = sum(1 for _ in (ds / seq / "rgb").glob("*.png"))
        align_dataset(ds, run=RunOptions(seqs=[seq], progress=False))
        t0 = time.perf_counter()
        mask_dataset(ds, options=MaskOptions(refine=True),
                     run=RunOptions(seqs=[seq], progress=False))
        t_refine = time.perf_counter() - t0
        seconds = {}
        for name, options in (("register_s", RegisterOptions()),
                              ("register_rigid_s", RegisterOptions(fit_parts=False))):
            t0 = time.perf_counter()
            register_body_cad(ds, options=options, run=RunOptions(progress=False))
            seconds[name] = time.perf_counter() - t0
    return {"refine_frames": n, "refine_fps": n / t_refine, **seconds}


def bench_export(data: str = "data/CITY") -> dict[str, float]:
    """Seconds and frames per second of ``labkit export --format bop --modality rgbt`` of a
    masked dataset (every sequence, all cores, undistortion and PNG writing included), and
    of the TUM trajectories."""
    import tempfile
    from pathlib import Path

    from labkit.core.options import RunOptions
    from labkit.export import ExportOptions, export_dataset

    if not (Path(data) / "mask_report.json").is_file():
        raise SystemExit(f"{data}: needs labkit mask (run make demo, or the demo's steps)")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, modality in (("bop", "rgbt"), ("tum", "rgb")):
            t0 = time.perf_counter()
            rep = export_dataset(data, options=ExportOptions(format=fmt, out=Path(tmp) / fmt,
                                                             modality=modality),
                                 run=RunOptions(progress=False))
            seconds = time.perf_counter() - t0
            n = sum(rep["splits"]["test"].values())
            out.update({f"{fmt}_frames": n, f"{fmt}_seconds": seconds,
                        f"{fmt}_fps": n / seconds})
    return out


def bench_kalibr(repeats: int = 3) -> dict[str, float]:
    """Seconds to refit a 640x512 thermal lens with k3 (-0.35, 0.2, 0.001, -0.0005, -0.08)
    into Kalibr's four coefficients, as ``labkit calibrate --export kalibr`` does (both
    models, the median of ``repeats``), and the largest pixel difference it reports."""
    from calib.export import kalibr_camera
    from labkit.core.camera import Camera

    lens = Camera(640, 512, np.array([[700.0, 0, 322], [0, 701, 254], [0, 0, 1]]),
                  (-0.35, 0.2, 0.001, -0.0005, -0.08))
    seconds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit = kalibr_camera(lens)
        seconds.append(time.perf_counter() - t0)
    return {"refit_s": float(np.median(seconds)), "refit_max_px": fit.max_px}


def bench_accuracy(data: str = "data/CITY", seeds: str = "0,1,2",
                   runs: str = "runs/bench_accuracy") -> dict[str, float]:
    """The demo's training (cpu config, S1-S3, RGBT, DRCNN, on every sequence of ``data``
    but 03) once per seed, and CITY/03's mean dt_r (%) and dq (deg) for each seed and as
    mean +- std over seeds (ddof 1).  Runs are kept in ``runs`` (resumed, not retrained,
    when run again)."""
    import json
    import tempfile
    from pathlib import Path

    from chinet.cli import train_main
    from eval.cli import main as eval_main
    from labkit.core.dataset import sequences
    from labkit.sim.presets import TEST_SEQUENCE

    train = ",".join(s for s in sequences(data) if s != TEST_SEQUENCE)
    rc = train_main(["--data", data, "--train", train, "--config", "cpu", "--stages",
                     "1,2,3", "--modality", "rgbt", "--arch", "drcnn", "--out", runs,
                     "--seeds", seeds, "--resume", "-q"])
    if rc:
        raise SystemExit(rc)
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(data)
        rc = eval_main(["--seq", f"{ds.name}/{TEST_SEQUENCE}", "--run", runs, "--data-root",
                        str(ds.parent), "--out", tmp])
        if rc:
            raise SystemExit(rc)
        m = json.loads((Path(tmp) / "metrics.json").read_text())
    key = f"{ds.name}/{TEST_SEQUENCE}"
    out = {}
    for s in m[key]["seeds"]:
        out[f"seed{s}_dtr_mean_pct"] = 100 * m[f"{key} [seed{s}]"]["dtr_mean"]
        out[f"seed{s}_dq_mean_deg"] = m[f"{key} [seed{s}]"]["dq_mean_deg"]
    out["dtr_mean_pct_mean"] = 100 * m[key]["dtr_mean_mean_over_seeds"]
    out["dtr_mean_pct_std"] = 100 * m[key]["dtr_mean_std_over_seeds"]
    out["dq_mean_deg_mean"] = m[key]["dq_mean_deg_mean_over_seeds"]
    out["dq_mean_deg_std"] = m[key]["dq_mean_deg_std_over_seeds"]
    return out


def bench_import(pairs: int = 300) -> dict[str, float]:
    """Frame pairs per second of ``labkit import`` from two PNG folders (744x490 8-bit
    colour, 640x512 16-bit thermal, times in the file names), decoding every frame, on all
    cores; the same with the thermal as 16-bit TIFF (decoded and re-encoded); and from a
    ROS1 bag of raw Images (bgr8, mono16), reading included."""
    import tempfile
    from pathlib import Path

    import cv2
    import tifffile

    from labkit.capture.importer import import_bag, import_lab_folders
    from labkit.core.dataset import LabConfig
    from labkit.core.options import RunOptions
    from labkit.core.parallel import available_cores

    rng = np.random.default_rng(0)
    motive = Path(__file__).resolve().parents[1] / "tests" / "data" / "motive" / \
        "rofunc_take_2023-03-29_head.csv"
    out: dict[str, float] = {"pairs": float(pairs)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        vis, ir, irt = tmp / "vis", tmp / "ir", tmp / "irt"
        for d in (vis, ir, irt):
            d.mkdir()
        rgb = rng.integers(0, 256, (490, 744, 3), np.uint8)
        lwir = (6000 + rng.normal(0, 30, (512, 640))).astype(np.uint16)
        for i in range(pairs):
            cv2.imwrite(str(vis / f"v_{i * 100000}.png"), np.roll(rgb, i, 1))
            cv2.imwrite(str(ir / f"i_{i * 100000 + 10000}.png"), np.roll(lwir, i, 1))
            tifffile.imwrite(irt / f"i_{i * 100000 + 10000}.tiff", np.roll(lwir, i, 1))
        lab = LabConfig(rig_body="Left", target_body="Box")
        from labkit.capture.importer import ImportOptions

        run = RunOptions(workers=available_cores(), progress=False)
        for label, folder in (("png", ir), ("tiff", irt)):
            t0 = time.perf_counter()
            import_lab_folders(tmp / f"DS_{label}", "00", vis, folder, motive, time_unit="us",
                               options=ImportOptions(lab=lab), run=run)
            out[f"{label}_pairs_per_s"] = pairs / (time.perf_counter() - t0)
        bag = tmp / "run.bag"
        _write_ros1_bag(bag, [(i * 0.1, np.roll(rgb, i, 1), i * 0.1 + 0.01, np.roll(lwir, i, 1))
                              for i in range(pairs)])
        t0 = time.perf_counter()
        import_bag(tmp / "DS_bag", "00", bag, "/vis", "/ir", motive,
                   options=ImportOptions(lab=lab), run=run)
        out["ros1_bag_pairs_per_s"] = pairs / (time.perf_counter() - t0)
    return out


def _write_ros1_bag(path, pairs) -> None:
    """A ROS1 bag of raw Images: /vis (bgr8) and /ir (mono16), header-stamped."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    Image, Header, Time = (ts.types[k] for k in ("sensor_msgs/msg/Image", "std_msgs/msg/Header",
                                                "builtin_interfaces/msg/Time"))
    kind = "sensor_msgs/msg/Image"

    def message(t, img, encoding):
        stamp = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        return Image(header=Header(seq=0, stamp=stamp, frame_id="cam"), height=img.shape[0],
                     width=img.shape[1], encoding=encoding, is_bigendian=0,
                     step=img.shape[1] * img.itemsize * (img.shape[2] if img.ndim == 3 else 1),
                     data=img.reshape(-1).view(np.uint8))

    with Writer(path) as w:
        c_vis = w.add_connection("/vis", kind, typestore=ts)
        c_ir = w.add_connection("/ir", kind, typestore=ts)
        for t_v, vis, t_i, ir in pairs:
            w.write(c_vis, int(t_v * 1e9), ts.serialize_ros1(message(t_v, vis, "bgr8"), kind))
            w.write(c_ir, int(t_i * 1e9), ts.serialize_ros1(message(t_i, ir, "mono16"), kind))


def matmul_peak_gflops(n: int = 1024, repeats: int = 20) -> float:
    """This CPU's float32 matrix-multiply rate through torch (the practical peak)."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n ** 3 * repeats / (time.perf_counter() - t0) / 1e9


def _saved_activation_bytes(model, xb) -> int:
    """Bytes of the tensors autograd keeps for the backward pass of one training forward
    (float32, each storage counted once): what a batch costs in memory besides weights."""
    import torch

    seen: dict[int, int] = {}

    def pack(t):
        if isinstance(t, torch.Tensor) and t.device.type == "cpu":
            st = t.untyped_storage()
            seen[st.data_ptr()] = st.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        o = model(xb, head="cnn")
        (o["t"].square().mean() + o["r6"].square().mean()).backward()
    model.zero_grad(set_to_none=True)
    return sum(seen.values())


def bench_chinet(configs: tuple[str, ...] = ("cpu", "paper")) -> dict[str, float]:
    """Per config: stateful batch-1 inference ms/frame, training frames/s (Stage 2 CNN step:
    forward, backward, Adam, batch 8), FLOPs per frame (torch's FLOP counter, forward), and
    the GFLOP/s both achieve against the matrix-multiply peak measured in the same run."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from chinet.checkpoint import load_config
    from chinet.model import ChiNet, NetConfig

    out = {"matmul_peak_gflops": matmul_peak_gflops()}
    for name in configs:
        cfg = load_config(name)
        W, H = cfg["input"]["width"], cfg["input"]["height"]
        model = ChiNet(NetConfig(**cfg["net"], n_classes=50))
        x = torch.randn(1, 1, 4, H, W)
        model.eval()
        with torch.no_grad(), FlopCounterMode(display=False) as fc:
            model(x)
        flops = fc.get_total_flops()
        state = None
        n_inf = 30 if name == "cpu" else 5
        with torch.no_grad():
            for _ in range(3):
                state = model(x, state=state)["state"]
            t0 = time.perf_counter()
            for _ in range(n_inf):
                state = model(x, state=state)["state"]
            ms = (time.perf_counter() - t0) / n_inf * 1e3
        model.train()
        opt = torch.optim.Adam(model.parameters(), 1e-4)
        xb = torch.randn(8, 1, 4, H, W)
        n_tr = 10 if name == "cpu" else 2

        def step(model=model, opt=opt, xb=xb):
            o = model(xb, head="cnn")
            loss = o["t"].square().mean() + o["r6"].square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()
        t0 = time.perf_counter()
        for _ in range(n_tr):
            step()
        fps = 8 * n_tr / (time.perf_counter() - t0)
        out[f"{name}_train_activation_mb_per_frame"] = _saved_activation_bytes(
            model, torch.randn(2, 1, 4, H, W)) / 2 / 2**20
        out[f"{name}_parameters_m"] = sum(p.numel() for p in model.parameters()) / 1e6
        out[f"{name}_input"] = float(W)
        out[f"{name}_gflop_per_frame"] = flops / 1e9
        out[f"{name}_inference_ms_per_frame"] = ms
        out[f"{name}_inference_gflops"] = flops / 1e9 / (ms / 1e3)
        out[f"{name}_train_frames_per_s"] = fps
        # Training costs about 3x the forward pass (forward, two backward products).
        out[f"{name}_train_gflops"] = 3 * flops / 1e9 * fps
    return out


# Run by each torchrun rank of the frame-store measurements, then reports its memory.
# "train": a short Stage 2 run of the cpu config; "read": the paper config's data path only
# (744x490 input: the Trainer's set-up, then one pass over the rank's own training frames).
_RANK_DRIVER = """
import json, os, sys
from pathlib import Path
out, mode, data, store = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
if mode == "train":
    from chinet.cli import train_main
    train_main(["--data", data, "--train", "00,01,02", "--config", "cpu", "--stages", "2",
                "--set", "stage2.epochs_cnn=1", "--set", "stage2.epochs_rnn=1", "--set",
                "stage2.feature_copies=1", "--device", "cpu", "--frame-store", store,
                "--out", str(out / "run"), "-q"])
else:
    import torch.distributed as dist
    from chinet.checkpoint import load_config
    from chinet.data import DataOptions
    from chinet.loader import plan
    from chinet.train import Trainer
    dist.init_process_group("gloo")
    t = Trainer(Path(data), ["00", "01", "02"], load_config("paper", {"device": "cpu"}),
                out / "run", progress=False,
                data=DataOptions(0, None if store == "none" else store))
    f = t.my_frames
    batches = [plan(f[k:k + 32], None, False, seeds=[(0,)] * len(f[k:k + 32]))
               for k in range(0, len(f), 32)]
    for _ in t.make_batches(batches):
        pass
    dist.barrier()
status = dict(line.split(":", 1) for line in open("/proc/self/status") if ":" in line)
kb = {k: int(status[k].split()[0]) for k in ("VmHWM", "RssAnon", "RssFile")}
(out / ("rank%s.json" % os.environ["RANK"])).write_text(json.dumps(kb))
"""


def _ddp_memory(data: str, mode: str, store: str, tmp: str) -> dict[str, float]:
    """Peak RSS, and resident anonymous and file-backed memory at the end (MB, the larger of
    the 2 gloo ranks) of a ``_RANK_DRIVER`` run on 00-02."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    driver = Path(tmp) / "rank_driver.py"
    driver.write_text(_RANK_DRIVER)
    out = Path(tmp) / f"ddp_{mode}_{store}"
    out.mkdir()
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                    "--nproc_per_node", "2", str(driver), str(out), mode, data, store],
                   check=True, capture_output=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    return {f"{k}_mb": max(r[k] for r in ranks) / 1024 for k in ("VmHWM", "RssAnon", "RssFile")}


def _stage2_cnn_rate(data: str, workers: int, tmp: str) -> float:
    """Frames per second of one Stage 2 CNN epoch (cpu config, RGBT) on sequence 00."""
    from pathlib import Path

    from chinet.checkpoint import load_config
    from chinet.data import DataOptions
    from chinet.train import Trainer

    cfg = load_config("cpu", {"device": "cpu"})
    t = Trainer(Path(data), ["00"], cfg, Path(tmp) / f"rate{workers}", progress=False,
                data=DataOptions(workers))
    try:
        opt, sched = t._optimiser("s2_cnn", 1)
        t._epoch("s2_cnn", 0, opt, sched)  # warm-up: the workers start, pages are mapped
        t0 = time.perf_counter()
        t._epoch("s2_cnn", 1, opt, sched)
        seconds = time.perf_counter() - t0
    finally:
        t.make_batches.close()
    return t._steps_per_epoch("s2_cnn") * cfg["stage2"]["batch"] / seconds


def bench_frame_store(data: str) -> dict[str, float]:
    """The frame store on an ingested, masked dataset: memory per rank of 2 gloo ranks on
    00-02 with the frames decoded into memory (as before the store) and mapped from the
    store, training (cpu config) and reading (paper input size); Stage 2 CNN frames/s with
    0 and 2 DataLoader workers."""
    import tempfile
    from pathlib import Path

    from chinet.checkpoint import load_config
    from chinet.data import DataOptions, calibration, input_size, load_sequence

    ds = Path(data)
    out: dict[str, float] = {}
    for config in ("cpu", "paper"):  # built (or checked) before, so no rank builds it
        size = input_size(load_config(config), calibration(ds).rgb)
        t0 = time.perf_counter()
        for seq in ("00", "01", "02"):
            load_sequence(ds, seq, size, store=DataOptions().store_for(ds))
        out[f"store_{config}_input_open_or_build_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("train", "read"):
            for store in ("none", "auto"):
                for k, v in _ddp_memory(data, mode, store, tmp).items():
                    out[f"ddp2_{mode}_{'memory' if store == 'none' else 'store'}_{k}"] = v
        for workers in (0, 2):
            out[f"s2_cnn_frames_per_s_workers{workers}"] = _stage2_cnn_rate(data, workers, tmp)
    return out


def bench_startup(repeats: int = 5) -> dict[str, float]:
    """Seconds until each command of pyproject.toml's entry points has answered ``--help``, in
    a fresh interpreter (the median of ``repeats``): wall clock, and the CPU time of the
    process (what a busy machine pays)."""
    import resource
    import subprocess
    import sys
    from importlib.metadata import distribution

    out: dict[str, float] = {}
    for entry in distribution("chinet-lab").entry_points.select(group="console_scripts"):
        name, module, function = entry.name.replace("-", "_"), entry.module, entry.attr
        code = f"import sys; from {module} import {function}; sys.exit({function}(['--help']))"
        wall, cpu = [], []
        for _ in range(repeats):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
            wall.append(time.perf_counter() - t0)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
        out[f"{name}_help_wall_s"] = float(np.median(wall))
        out[f"{name}_help_cpu_s"] = float(np.median(cpu))
    return out


BENCHMARKS: dict[str, Callable[..., dict[str, float | str]]] = {
    "render": bench_render, "synth": bench_synth, "calibrate": bench_calibrate,
    "mocap": bench_mocap, "chinet": bench_chinet, "align_mask": bench_align_mask,
    "register": bench_register,
    "import": bench_import, "export": bench_export, "kalibr": bench_kalibr,
    "accuracy": bench_accuracy,
    "framestore": bench_frame_store, "startup": bench_startup}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.bench", description=__doc__)
    ap.add_argument("name", choices=[*BENCHMARKS, "all"])
    ap.add_argument("--data", default="data/CITY", help="dataset for calibrate (and later)")
    args = ap.parse_args(argv)
    # accuracy trains three full runs (tens of minutes): asked for by name only.
    names = [n for n in BENCHMARKS if n != "accuracy"] if args.name == "all" else [args.name]
    print(f"date: {datetime.date.today().isoformat()}\nmachine: {machine()}")
    for name in names:
        kwargs = {"data": args.data} if name in ("calibrate", "align_mask", "register",
                                                 "export", "accuracy", "framestore") else {}
        for key, value in BENCHMARKS[name](**kwargs).items():
            print(f"{name}.{key}: {value if isinstance(value, str) else f'{value:.2f}'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
