"""The ``labkit`` command: a thin layer over the library; each subcommand parses, calls, prints.

Subcommands grow with the toolkit (synth, calibrate, ingest, align, mask, score come with
their issues); ``render`` draws a CAD model at a pose.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from labkit.core.clitools import configure_logging, run_cli
from labkit.core.errors import LabError
from labkit.core.options import CadSpec, RunOptions

if TYPE_CHECKING:
    from labkit.sim.presets import Preset


def _parse_floats(text: str, n: int, what: str) -> np.ndarray:
    try:
        vals = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise LabError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if vals.size != n:
        raise LabError(f"{what}: expected {n} comma-separated numbers, got {vals.size}")
    if not np.isfinite(vals).all():
        raise LabError(f"{what}: values must be finite, got {text!r}")
    return vals


def cmd_render(args: argparse.Namespace) -> int:
    import cv2

    from labkit.core import geometry as geo
    from labkit.core.cad import load_cad
    from labkit.core.camera import Camera
    from labkit.core.dataset import read_calib
    from labkit.core.fileio import write_image
    from labkit.render import Light, Renderer

    model = load_cad(args.cad, units=args.cad_units)
    if args.calib:
        camera = read_calib(args.calib).camera(args.camera)
    else:
        fx = args.fx
        camera = Camera(args.width, args.height,
                        [[fx, 0, (args.width - 1) / 2], [0, fx, (args.height - 1) / 2], [0, 0, 1]])
    if args.pose:
        v = _parse_floats(args.pose, 7, "--pose tx,ty,tz,qw,qx,qy,qz")
        if abs(np.linalg.norm(v[3:]) - 1) > 1e-3:
            raise LabError(f"--pose: quaternion norm {np.linalg.norm(v[3:]):.4f} is not 1")
        T_ct = geo.pose_to_transform(v[:3], v[3:])
    else:
        centre = model.bounds.mean(0)
        az, el = np.radians(args.azimuth), np.radians(args.elevation)
        eye = centre + args.distance * np.array([np.cos(el) * np.sin(az),
                                                 -np.cos(el) * np.cos(az), np.sin(el)])
        T_ct = geo.look_at(eye, centre)
    with Renderer(camera, supersample=2.0) as renderer:
        renderer.add_object("target", model)
        key = geo.make_transform(geo.axis_angle_to_matrix(np.array([-0.5, -0.6, 0.0])),
                                 np.zeros(3))
        renderer.set_lights([Light("directional", key, intensity=4.0)])
        out = renderer.render({"target": T_ct}, colour=True)
    if not out.mask.any():
        raise LabError(f"{model.path}: the model is not in view at this pose "
                          "(check --cad-units and the pose)")
    write_image(args.out, cv2.cvtColor(out.colour, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} ({camera.width}x{camera.height}, "
          f"{100 * out.mask.mean():.1f}% of pixels on the model)")
    return 0


def _range_scale_arg(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise LabError(f"--range-scale {text!r}: give a number (0.1 to 3) or auto") from None


def _run(args: argparse.Namespace) -> RunOptions:
    """The RunOptions of the flags every dataset command shares."""
    seq = getattr(args, "seq", None)
    return RunOptions(seqs=[seq] if seq else None, workers=getattr(args, "workers", None),
                      progress=not args.quiet)


def _cad(args: argparse.Namespace) -> CadSpec:
    return CadSpec(args.cad, args.cad_units)


# labkit synth's options that change its preset: argument, the Preset field it sets, its
# range and what to give.
_SYNTH_PRESET_ARGS = (
    ("calib_seconds", "calib_seconds", 2.0, 600.0, "give 2 to 600 s"),
    ("approach_phases", "approach_phases", 1, 12, "give 1 (City's capture) to 12"),
    ("resolution", "scale", 0.25, 2.0, "give 0.25 to 2 (1: the cameras' full resolution)"),
    ("rate_hz", "rate_hz", 1.0, 30.0, "give 1 to 30 frames a second"),
)


def synth_preset(args: argparse.Namespace) -> Preset:
    """The preset ``labkit synth`` simulates: --preset with what --calib-seconds,
    --approach-phases, --resolution and --rate-hz change."""
    import dataclasses

    from labkit.sim import PRESETS

    preset = PRESETS[args.preset]
    for name, field, low, high, hint in _SYNTH_PRESET_ARGS:
        value = getattr(args, name)
        if value is None:
            continue
        if not low <= value <= high:
            raise LabError(f"--{name.replace('_', '-')} {value:g}: {hint}")
        preset = dataclasses.replace(preset, **{field: value})
    return preset


def cmd_synth(args: argparse.Namespace) -> int:
    from labkit.sim.synth import SynthOptions, synthesize

    preset = synth_preset(args)
    options = SynthOptions(preset=preset, seed=args.seed, name=args.name,
                           supersample=args.supersample,
                           calib_supersample=args.calib_supersample,
                           eclipse_from=args.eclipse_from, clock_drift_ppm=args.clock_drift,
                           board=args.board, lab_realism=args.lab_realism,
                           lwir_agc=args.lwir_agc, overwrite=args.overwrite,
                           cad=args.cad, cad_units=args.cad_units, rig_body=args.rig_body,
                           target_body=args.target_body, board_body=args.board_body,
                           exposure_ms=args.exposure_ms, lwir_tau_ms=args.lwir_tau_ms,
                           range_scale=_range_scale_arg(args.range_scale))
    print(synthesize(args.out, options, run=_run(args)).summary())
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    from labkit.sim.score import score

    result = score(args.data)
    print(result.summary())
    if args.json:
        result.write(args.json)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from calib import pipeline

    options = pipeline.CalibrateOptions(rational=args.rational, stride=args.stride,
                                        max_views=args.max_views)
    if args.data:
        if args.cam0 or args.cam1 or args.target:
            raise LabError("--data (dataset mode) takes no --cam0/--cam1/--target")
        report = pipeline.calibrate_dataset(args.data, options=options, run=_run(args))
        folder = args.data / "reports" / "calib"
    else:
        if not (args.cam0 and args.target and args.out):
            raise LabError("generic mode needs --cam0 GLOB --target SPEC --out FILE "
                           "(or --data DATASET)")
        names = tuple(n.strip() for n in args.names.split(","))
        if len(names) != 2 or not all(names) or names[0] == names[1]:
            raise LabError(f"--names {args.names!r}: two different names, e.g. rgb,lwir")
        if args.export and (not args.cam1 or names != ("rgb", "lwir")):
            raise LabError("--export in generic mode needs a pair (--cam1) named rgb,lwir")
        report = pipeline.calibrate_generic(args.cam0, args.target, args.out, cam1=args.cam1,
                                            thermal=(args.thermal0, args.thermal1),
                                            names=names, options=options, run=_run(args))
        folder = args.out.parent
    print(report.summary())
    if args.export:
        from calib.export import export
        from labkit.core.dataset import read_calib

        paths, notes = export(read_calib(report.out), args.export, folder, args.export_max_px)
        for p in paths:
            print(f"wrote {p}")
        for n in notes:
            print(f"note: {n}")
    return 0


def cmd_ingest(args: argparse.Namespace) -> int:
    from labkit.mocap.ingest import IngestOptions, ingest

    options = IngestOptions(max_gap=args.max_gap, time_offset=args.time_offset,
                            fit_drift=args.fit_drift, export_tum=args.export == "tum",
                            rig_body=args.rig_body, target_body=args.target_body,
                            take_clock=args.take_clock, cad=_cad(args))
    print(ingest(args.data, options=options, run=_run(args)).summary())
    return 0


def register_options(args: argparse.Namespace):
    """labkit register's RegisterOptions from its arguments, refusing contradictory ones."""
    from labkit.imaging.register import RegisterOptions

    for given, option in ((args.fit_parts, "--fit-parts"),
                          (args.reference_part, "--reference-part"),
                          (args.no_rigid_fallback, "--no-rigid-fallback"),
                          (args.no_faint_retry, "--no-faint-retry")):
        if given and args.rigid:
            raise LabError(f"{option} is an option of the part fit, which --rigid turns "
                           "off: drop one of them")
    if args.frames is not None and args.frames < 1:
        raise LabError(f"--frames is the number of frames of each sequence to register "
                       f"from, at least 1; got {args.frames}")
    if args.faint_edge is not None and not 0 <= args.faint_edge < 1:
        raise LabError(f"--faint-edge is a fraction of the visible camera's median step "
                       f"across the outline, from 0 (keep every sample) to below 1; got "
                       f"{args.faint_edge:g}")
    return RegisterOptions(frames=args.frames, fit_scale=not args.no_scale,
                           fit_parts=not args.rigid, reference_part=args.reference_part,
                           rigid_fallback=not args.no_rigid_fallback,
                           faint_edge=args.faint_edge, subpixel_edges=args.subpixel_edges,
                           **({"faint_retry": 0.0} if args.no_faint_retry else {}))


def cmd_register(args: argparse.Namespace) -> int:
    from labkit.imaging.register import register_body_cad

    options = register_options(args)
    print(register_body_cad(args.data, options=options, cad=_cad(args), run=_run(args)).summary())
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from labkit.capture.importer import ImportOptions, import_bag, import_lab_folders
    from labkit.core.dataset import LabConfig

    if args.calib == bool(args.seq):
        raise LabError("give --seq NAME for a sequence, or --calib for the calibration capture")
    lab = LabConfig(args.rig_body, args.target_body, args.board_body, args.thermal_unit,
                    args.thermal_bits, cad_units=args.cad_units)
    options = ImportOptions(max_pair_dt=args.max_pair_dt, lab=lab, target=args.target,
                            board_markers=args.board_markers, cad=args.cad)
    name, run = "calib" if args.calib else args.seq, RunOptions(workers=args.workers,
                                                                progress=False)
    if args.bag:
        if not (args.rgb_topic and args.lwir_topic) or args.rgb or args.lwir:
            raise LabError("--bag takes --rgb-topic and --lwir-topic (not --rgb/--lwir)")
        report = import_bag(args.out, name, args.bag, args.rgb_topic, args.lwir_topic,
                            args.mocap, options=options, run=run)
    else:
        if not (args.rgb and args.lwir):
            raise LabError("give --rgb and --lwir (image folders or video files), or --bag "
                           "with --rgb-topic and --lwir-topic")
        report = import_lab_folders(args.out, name, args.rgb, args.lwir, args.mocap,
                                    time_unit=args.time_unit, time_pattern=args.time_pattern,
                                    rgb_times=args.rgb_times, lwir_times=args.lwir_times,
                                    options=options, run=run)
    print(report.summary())
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from labkit.capture.validate import validate_dataset

    report = validate_dataset(args.data, decode=not args.quick)
    print(report.summary())
    if args.json:
        report.write(args.json)
    if not report.ok:
        raise LabError(f"{args.data}: the dataset has problems (listed above); fix them "
                       "before calibrating")
    return 0


def cmd_mocap_info(args: argparse.Namespace) -> int:
    from labkit.mocap.motive import read_motive_csv

    take = read_motive_csv(args.file)
    h = take.header
    print(f"{args.file}: Motive {h.get('Format Version', '?')}, {len(take.time)} frames at "
          f"{take.frame_rate:g} Hz ({take.time[-1] - take.time[0]:.2f} s), units "
          f"{h.get('Length Units', '?')}, rotations {h.get('Rotation Type', '?')}, "
          f"capture start {h.get('Capture Start Time', '?')!r}")
    for name, b in take.rigid_bodies.items():
        ok = b.valid
        edges = np.flatnonzero(np.diff(np.concatenate([[0], (~ok).astype(int), [0]])))
        gaps = (edges[1::2] - edges[::2]) / take.frame_rate
        print(f"  rigid body {name}: {len(b.markers)} markers, {100 * ok.mean():.1f}% tracked, "
              f"{len(gaps)} gaps" + (f" (longest {gaps.max():.3f} s)" if len(gaps) else ""))
    print(f"  labelled markers: {len(take.markers)}")
    return 0


def cmd_align(args: argparse.Namespace) -> int:
    from labkit.imaging.align import AlignOptions, align_dataset

    options = AlignOptions(mode=args.mode, distance=args.distance, cad=_cad(args))
    print(align_dataset(args.data, options=options, run=_run(args)).summary())
    return 0


def cmd_mask(args: argparse.Namespace) -> int:
    from labkit.imaging.mask import MaskOptions, mask_dataset

    if args.dilate < 0:
        raise LabError(f"--dilate {args.dilate}: give 0 or more pixels")
    cold = None
    if args.cold_level != "auto":
        try:
            cold = int(args.cold_level)
        except ValueError:
            cold = -1
        if not 0 <= cold <= 65535:
            raise LabError(f"--cold-level {args.cold_level}: give auto or a 16-bit value "
                           "(0-65535, the dataset's thermal unit)")
    options = MaskOptions(dilate=args.dilate, refine=args.refine, cad=_cad(args),
                          cold_level=cold)
    print(mask_dataset(args.data, options=options, run=_run(args)).summary())
    return 0


def _splits(specs: list[str] | None) -> dict[str, list[str]] | None:
    """``--split train=00,01,02 --split test=03`` -> {"train": [...], "test": [...]}."""
    if not specs:
        return None
    out: dict[str, list[str]] = {}
    for spec in specs:
        name, eq, seqs = spec.partition("=")
        if not eq or not name:
            raise LabError(f"--split {spec!r}: expected NAME=SEQ[,SEQ...], e.g. train=00,01")
        if name in out:
            raise LabError(f"--split {name} is given twice")
        out[name] = [s for s in seqs.split(",") if s]
    return out


def cmd_export(args: argparse.Namespace) -> int:
    from labkit.export import ExportOptions, export_dataset

    splits = _splits(args.split)
    seqs = [s for s in (args.seq or "").split(",") if s] or (
        [s for v in splits.values() for s in v] if splits else None)
    options = ExportOptions(format=args.format, out=args.out, modality=args.modality,
                            splits=splits, overwrite=args.overwrite, cad=_cad(args))
    run = RunOptions(seqs=seqs, workers=args.workers, progress=not args.quiet)
    print(export_dataset(args.data, options=options, run=run).summary())
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from labkit.export.report import write_report

    print(write_report(args.data, args.out, run=args.run, results=args.results).summary())
    return 0


def _dataset_args(p: argparse.ArgumentParser, seq: bool = True, cad: bool = False,
                  workers: str = "processes") -> None:
    """The flags the dataset commands share."""
    p.add_argument("--data", type=Path, required=True, help="dataset folder, e.g. data/CITY")
    if seq:
        p.add_argument("--seq", help="only this sequence (e.g. 03)")
    if cad:
        p.add_argument("--cad", help="OBJ or shipped model name (default: the dataset's, "
                       "lab.yaml's cad or cad/jason1.obj)")
        p.add_argument("--cad-units", default=None, choices=["m", "cm", "mm"],
                       help="unit of the OBJ coordinates (default: m; for the dataset's "
                       "model, lab.yaml's cad_units)")
    p.add_argument("--workers", type=int, help=f"{workers} (default: every core it may use)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def _add_render(sub) -> None:
    r = sub.add_parser("render", help="draw a CAD model at a pose into a camera (PNG)",
                       description="Render a CAD model headless. The pose is either explicit "
                       "(--pose, T_ct: target in camera, OpenCV axes) or a viewpoint around "
                       "the model (--distance/--azimuth/--elevation).")
    r.add_argument("--cad", default="jason1.obj",
                   help="OBJ file, or a shipped model name (default: jason1.obj)")
    r.add_argument("--cad-units", default="m", choices=["m", "cm", "mm"],
                   help="unit of the OBJ coordinates (default: m)")
    r.add_argument("--out", type=Path, required=True, help="output PNG")
    r.add_argument("--calib", type=Path, help="calib.yaml to take the camera from")
    r.add_argument("--camera", default="rgb", choices=["rgb", "lwir"],
                   help="camera of --calib (default: rgb)")
    r.add_argument("--width", type=int, default=744)
    r.add_argument("--height", type=int, default=490)
    r.add_argument("--fx", type=float, default=800.0, help="focal length in pixels")
    r.add_argument("--pose", help="tx,ty,tz,qw,qx,qy,qz (m; camera-from-target)")
    r.add_argument("--distance", type=float, default=3.0, help="viewpoint range (m)")
    r.add_argument("--azimuth", type=float, default=30.0, help="viewpoint azimuth (deg)")
    r.add_argument("--elevation", type=float, default=15.0, help="viewpoint elevation (deg)")
    r.set_defaults(func=cmd_render)


def _add_synth(sub) -> None:
    s = sub.add_parser("synth", help="simulate a laboratory capture with exact truth",
                       description="Write a simulated visible-thermal + motion-capture "
                       "laboratory capture (calibration and rendezvous sequences 00-03, "
                       "Motive CSV exports) and its exact answers in truth/.")
    s.add_argument("--out", type=Path, default=Path("data"), help="data root (default data)")
    s.add_argument("--preset", default="city", choices=["city", "demo", "mini"],
                   help="city: the paper's sequences; demo: same at half resolution and 5 Hz; "
                   "mini: small, for tests")
    s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    s.add_argument("--name", default="CITY", help="dataset folder name (default CITY)")
    s.add_argument("--workers", type=int, help="render processes (default: every core it may use)")
    s.add_argument("--supersample", type=int,
                   help="render the sequences' images at this factor and integrate each "
                   "pixel (1: point-sampled; 2 antialiases edges, 2x slower; default 2 for "
                   "demo, 1 otherwise)")
    s.add_argument("--calib-supersample", type=int, default=2,
                   help="the same for the calibration capture (default 2: sub-pixel corners)")
    s.add_argument("--calib-seconds", type=float, metavar="S",
                   help="length of the calibration capture (default: the preset's, 120 s for "
                   "city and demo, 8 s for mini)")
    s.add_argument("--approach-phases", type=int, metavar="N",
                   help="fly the training approach 02 at N turntable phases 360/N deg apart, "
                   "the repeats as sequences 04, 05, ... (default: the preset's, 4 for demo, "
                   "1 = City's capture otherwise)")
    s.add_argument("--resolution", type=float, metavar="F",
                   help="both cameras' image size against their full resolution (visible "
                   "744x490, thermal 640x512; default: the preset's, 1 for city, 0.5 for "
                   "demo and mini): register's error grows with the pixel's footprint on "
                   "the mock-up (docs/ingest.md)")
    s.add_argument("--rate-hz", type=float, metavar="HZ",
                   help="the cameras' frame rate (default: the preset's, 10 Hz, 5 for demo)")
    s.add_argument("--eclipse-from", type=float, default=0.5, metavar="F",
                   help="fraction of each sequence in sunlight before the eclipse (default "
                   "0.5; 1: all sunlight, 0: all eclipse)")
    s.add_argument("--clock-drift", type=float, default=0.0, metavar="PPM",
                   help="mocap clock rate error in parts per million (default 0)")
    s.add_argument("--board", choices=["chessboard", "acircles"], default="chessboard",
                   help="calibration target: 9x6 chessboard (default) or OpenCV's 4x11 "
                   "asymmetric circle grid")
    s.add_argument("--lab-realism", choices=["ideal", "typical", "poor"], default="typical",
                   help="what the lab cannot know exactly (default typical): marker "
                   "coordinates off by 1.5 mm (poor 4 mm), a mock-up 0.2 %% off its CAD's "
                   "scale with parts 1 mm off, Motive glitches and ghost markers, thermal "
                   "NUC drift, motion blur (10 ms exposure, 10 ms bolometer); ideal: the files are "
                   "exact and the images sharp. truth/lab.json has the draws")
    s.add_argument("--lwir-agc", action="store_true",
                   help="8-bit thermal images after a per-frame automatic gain control")
    s.add_argument("--exposure-ms", type=float, metavar="MS",
                   help="visible exposure time: the image integrates the moving scene over "
                   "it (motion blur; default the realism level's: ideal 0, typical 10, "
                   "poor 20; mini preset 0; 0 is instantaneous)")
    s.add_argument("--lwir-tau-ms", type=float, metavar="MS",
                   help="the microbolometer's thermal time constant: its exponential "
                   "response blurs and delays the thermal image (default the realism "
                   "level's: ideal 0, typical 10, poor 12; mini preset 0; uncooled LWIR "
                   "cameras have 8-12)")
    s.add_argument("--cad", help="the mock-up's OBJ, with markers.json (at least 3 mocap "
                   "markers, CAD frame) and optionally keypoints.json beside it; it stands on "
                   "the turntable on its lowest point, +z up (default: the shipped Jason-1)")
    s.add_argument("--cad-units", default="m", choices=["m", "cm", "mm"],
                   help="unit of the OBJ coordinates (default: m)")
    s.add_argument("--range-scale", default="1", metavar="K|auto",
                   help="City's sequence ranges (1.1-3.8 m) times K, 0.1 to 3 (default 1; "
                   "above 1 the room grows with K); auto: the model's size over Jason-1's, "
                   "so a mock-up of any size fills the images as Jason-1 does")
    s.add_argument("--rig-body", default="CameraRig",
                   help="Motive rigid body of the camera rig (default CameraRig)")
    s.add_argument("--target-body", default="Jason1",
                   help="Motive rigid body of the mock-up (default Jason1)")
    s.add_argument("--board-body", default="CalibBoard",
                   help="Motive rigid body of the calibration board (default CalibBoard)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace a dataset folder that holds more than a previous synth's "
                   "output (its calibration, poses, masks are deleted)")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)


def _add_calibrate(sub) -> None:
    c = sub.add_parser("calibrate", help="calibrate the visible-thermal camera pair",
                       description="Dataset mode (--data): calibrate from DATASET/calib "
                       "(frames.csv, board.yaml, rgb/, lwir/) and write DATASET/calib.yaml, "
                       "calib_report.json and reports/calib/. Generic mode: --cam0 GLOB "
                       "[--cam1 GLOB] --target SPEC --out FILE. Target specs: "
                       "chessboard:COLSxROWS:SQUARE (inner corners), circles:COLSxROWS:SPACING, "
                       "acircles:COLSxROWS:SPACING, charuco:COLSxROWS:SQUARE:MARKER:DICT.")
    c.add_argument("--data", type=Path, help="dataset folder (dataset mode)")
    c.add_argument("--cam0", help="image glob of the first camera (quote it)")
    c.add_argument("--cam1", help="image glob of the second camera (stereo)")
    c.add_argument("--target", help="target spec, e.g. chessboard:9x6:0.025")
    c.add_argument("--out", type=Path, help="output YAML (generic mode)")
    c.add_argument("--thermal0", action="store_true", help="cam0 is thermal (generic mode)")
    c.add_argument("--thermal1", action="store_true", help="cam1 is thermal (generic mode)")
    c.add_argument("--names", default="rgb,lwir",
                   help="section names of the two cameras in the output (generic mode; default "
                   "rgb,lwir, which the dataset tools read)")
    c.add_argument("--rational", action="store_true", help="rational distortion (k1..k6)")
    c.add_argument("--max-views", type=int,
                   help="most views calibrated per camera, the most diverse kept (default: all)")
    c.add_argument("--stride", type=int,
                   help="search every Nth calibration frame (dataset mode; default: about "
                   "1200 frames in all)")
    c.add_argument("--export", choices=["kalibr", "ros"],
                   help="also write a Kalibr camchain or a ROS stereo pair of camera_info YAMLs")
    c.add_argument("--export-max-px", type=float, default=1.0, metavar="PX",
                   help="Kalibr: the largest pixel difference a refitted 4-coefficient lens "
                   "may have from the calibration (default 1.0; beyond it the export is "
                   "refused)")
    c.add_argument("--workers", type=int,
                   help="detection processes (default: every core it may use)")
    c.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    c.set_defaults(func=cmd_calibrate)


def _add_ingest(sub) -> None:
    ig = sub.add_parser("ingest", help="mocap -> time offset, hand-eye, per-frame poses",
                        description="Solve the mocap-to-camera time offset and T_rig_cam from "
                        "the calibration capture, T_body_cad from the mock-up's markers, then "
                        "write SS/poses.csv and SS/poses_lwir.csv for every sequence.")
    _dataset_args(ig, workers="detection processes")
    ig.add_argument("--time-offset", type=float,
                    help="known offset t_mocap - t_cam (s), e.g. with hardware sync")
    ig.add_argument("--fit-drift", action="store_true",
                    help="also fit a linear clock drift, t_mocap = (1 + drift) t_cam + offset "
                    "(needs a calibration capture of tens of seconds)")
    ig.add_argument("--max-gap", type=float, default=0.1,
                    help="longest mocap gap interpolated across (s, default 0.1)")
    ig.add_argument("--take-clock", choices=["shared", "start"], default="shared",
                    help="shared (default): every take's times are on one mocap clock; "
                    "start: each take's times start at 0, and its header's Capture Start "
                    "Frame (or Time) places it against the calibration take")
    ig.add_argument("--export", choices=["tum"], help="also write TUM files (for evo)")
    ig.add_argument("--rig-body", help="Motive rigid body of the camera rig (default: lab.yaml's, "
                    "else CameraRig)")
    ig.add_argument("--target-body", help="Motive rigid body of the mock-up (default: "
                    "lab.yaml's, else Jason1)")
    ig.add_argument("--cad", help="the mock-up's OBJ, whose markers.json beside it gives "
                    "T_body_cad (default: lab.yaml's cad, else cad/jason1.obj)")
    ig.add_argument("--cad-units", default=None, choices=["m", "cm", "mm"],
                    help="unit of the OBJ and markers.json coordinates (default: m; for the "
                    "dataset's model, lab.yaml's cad_units)")
    ig.set_defaults(func=cmd_ingest)


def _add_mocap(sub) -> None:
    mo = sub.add_parser("mocap", help="motion-capture file tools")
    mo_sub = mo.add_subparsers(dest="mocap_command", metavar="ACTION", required=True)
    info = mo_sub.add_parser("info", help="rigid bodies, markers, rate, units, gaps")
    info.add_argument("file", type=Path, help="Motive CSV export")
    info.set_defaults(func=cmd_mocap_info)


def _add_import(sub) -> None:
    im = sub.add_parser("import", help="a lab's own recording into the dataset layout",
                        description="Import one sequence (--seq) or the calibration capture "
                        "(--calib) from two image folders whose file names carry the time (the "
                        "last number, in --time-unit, or --time-pattern's group) or from "
                        "timestamps CSVs (columns file, t in s). The streams may run at "
                        "different rates: each visible frame takes the nearest thermal frame "
                        "within --max-pair-dt. Writes DATASET/SS/ (frames.csv, rgb/, lwir/ "
                        "16-bit PNG, mocap.csv) and DATASET/lab.yaml (docs/real_lab.md).")
    im.add_argument("--out", type=Path, required=True, help="dataset folder, e.g. data/LAB")
    im.add_argument("--seq", help="sequence name, e.g. 00")
    im.add_argument("--calib", action="store_true", help="the calibration capture")
    im.add_argument("--rgb", type=Path, help="visible image folder, or a video file (.mp4, "
                    ".mkv, .avi, .mov: frames at its timestamps, or --rgb-times)")
    im.add_argument("--lwir", type=Path, help="thermal image folder, or a video file (16-bit "
                    "grey, e.g. FFV1 gray16le, keeps the counts)")
    im.add_argument("--bag", type=Path, help="a ROS1 .bag or ROS2 bag folder (sqlite3, mcap) "
                    "instead of the folders")
    im.add_argument("--rgb-topic", help="the bag's visible image topic (sensor_msgs/Image or "
                    "CompressedImage)")
    im.add_argument("--lwir-topic", help="the bag's thermal image topic")
    im.add_argument("--mocap", type=Path, required=True, help="the take's Motive CSV export")
    im.add_argument("--rgb-times", help="timestamps CSV of the visible frames (file, t; for "
                    "a video frame, t)")
    im.add_argument("--lwir-times", help="timestamps CSV of the thermal frames (file, t; "
                    "for a video frame, t)")
    im.add_argument("--time-unit", default="s", choices=["s", "ms", "us", "ns"],
                    help="unit of the times in the file names (default s)")
    im.add_argument("--time-pattern", help="regex whose first group is the time in a file "
                    "name (default: the last number)")
    im.add_argument("--max-pair-dt", type=float,
                    help="largest visible-thermal time difference of a pair (s; default half "
                    "the visible frame period)")
    im.add_argument("--thermal-unit", default="counts",
                    choices=["counts", "centikelvin", "celsius", "agc8"],
                    help="what a thermal pixel is (default counts; agc8: 8-bit automatic-gain "
                    "frames, radiometry lost)")
    im.add_argument("--thermal-bits", type=int, default=14,
                    help="significant bits of the thermal values (default 14)")
    im.add_argument("--rig-body", default="CameraRig", help="Motive rigid body of the rig")
    im.add_argument("--target-body", default="Jason1", help="Motive rigid body of the mock-up")
    im.add_argument("--board-body", default="CalibBoard",
                    help="Motive rigid body of the calibration board")
    im.add_argument("--target", help="calibration target spec (with --calib), e.g. "
                    "chessboard:9x6:0.03 (metres)")
    im.add_argument("--board-markers", help="YAML of the board's mocap markers in the board "
                    "frame, {name: [x, y, z]} m (with --calib)")
    im.add_argument("--cad", help="the target's OBJ (with its keypoints.json and markers.json "
                    "beside it), copied into DATASET/cad/ and recorded in lab.yaml")
    im.add_argument("--cad-units", default="m", choices=["m", "cm", "mm"],
                    help="unit of the OBJ coordinates, recorded in lab.yaml (default: m)")
    im.add_argument("--workers", type=int, help="threads (default 2)")
    im.set_defaults(func=cmd_import)


def _add_validate(sub) -> None:
    va = sub.add_parser("validate", help="check a dataset's files, sizes, times and mocap",
                        description="Check the calibration capture and every sequence: each "
                        "listed image exists and decodes, sizes agree with calib.yaml, thermal "
                        "frames are 16-bit grey, times increase, rates and pairing gaps, the "
                        "Motive take has the lab's rigid bodies and spans the frames. Prints "
                        "a table; exits 2 when anything is wrong.")
    va.add_argument("--data", type=Path, required=True, help="dataset folder")
    va.add_argument("--quick", action="store_true", help="check that images exist, not that "
                    "they decode")
    va.add_argument("--json", type=Path, help="also write the report as JSON")
    va.set_defaults(func=cmd_validate)


def _add_align(sub) -> None:
    al = sub.add_parser("align", help="resample thermal images onto the visible pixel grid",
                        description="Write SS/lwir_aligned/ (16-bit), SS/align_report.json and "
                        "reports/align/SS.png. depth: per-pixel with the CAD at the ground-truth "
                        "poses (thermal exposure time included); plane: a plane at --distance; "
                        "infinity: rotation only.")
    _dataset_args(al, cad=True)
    al.add_argument("--mode", choices=["depth", "plane", "infinity"],
                    help="default: depth where poses exist, else plane")
    al.add_argument("--distance", type=float, default=2.0, help="plane distance (m)")
    al.set_defaults(func=cmd_align)


def _add_register(sub) -> None:
    rg = sub.add_parser("register", help="register the mock-up's T_body_cad from the images",
                        description="After labkit ingest: render the CAD at the ingested poses "
                        "of frames of every sequence in both cameras, match its outline to the "
                        "image edges, and solve the one T_body_cad (and the mock-up's scale "
                        "against the CAD, and where each of its parts sits against the "
                        "largest) that fits them all; rewrites calib.yaml, SS/poses.csv, "
                        "SS/poses_lwir.csv and SS/poses_sigma.csv, writes register_report.json.")
    _dataset_args(rg, seq=False, cad=True)
    rg.add_argument("--frames", type=int,
                    help="frames per sequence (evenly spaced; default 48, 24 with --rigid)")
    rg.add_argument("--no-scale", action="store_true",
                    help="do not fit the mock-up's scale against the CAD")
    rg.add_argument("--rigid", action="store_true",
                    help="one rigid T_body_cad for the whole CAD, without the parts' offsets: "
                    "one fit of 24 frames a sequence instead of a rigid and a part fit of 48 "
                    "(a CAD of one part is always fitted so; docs/ingest.md)")
    rg.add_argument("--fit-parts", action="store_true",
                    help="the part fit, the default since 2026-12-24 (accepted for the "
                    "commands written before)")
    rg.add_argument("--no-rigid-fallback", action="store_true",
                    help="keep the part fit even when its cameras disagree (by default the "
                    "rigid fit is tried then, and kept if its cameras agree better)")
    rg.add_argument("--no-faint-retry", action="store_true",
                    help="keep the visible camera's faint outline samples even when the part "
                    "fit's cameras disagree (by default the registration is made again "
                    "without them then, as with --faint-edge 0.5, and kept if it agrees "
                    "better: its cameras and its images)")
    rg.add_argument("--subpixel-edges", action=argparse.BooleanOptionalAction, default=None,
                    help="measure the edges to a fraction of a pixel: the CAD's outline as "
                    "each pixel's coverage (rendered at twice the resolution), the gradient "
                    "sampled bicubically, the last search 1.5 px, the faint outline left "
                    "out (--faint-edge 0.5). By default on where a pixel sees at most 1.5 "
                    "times what it sees at full resolution on the mock-up (about 3.3 mm), "
                    "where it registers T_body_cad closer; off on coarser captures, where "
                    "it registers worse (docs/ingest.md)")
    rg.add_argument("--faint-edge", type=float, default=None, metavar="F",
                    help="leave out the visible camera's outline samples whose grey step "
                    "across the outline is below F times its median: a target lit by "
                    "ambient light only meets the background faintly (default 0, keep "
                    "them all; 0.5 with subpixel edges; docs/ingest.md)")
    rg.add_argument("--reference-part", metavar="NAME",
                    help="the CAD part (material) whose pose T_body_cad "
                    "gives (default: the largest by area)")
    rg.set_defaults(func=cmd_register)


def _add_mask(sub) -> None:
    mk = sub.add_parser("mask", help="mask the laboratory background (render the CAD)",
                        description="Render the CAD at SS/poses.csv into the visible camera: "
                        "SS/mask/ (binary PNG), SS/masked/rgb/ and SS/masked/lwir/ (background "
                        "set to deep space), SS/mask/skipped.csv, reports/mask/SS.png.")
    _dataset_args(mk, cad=True)
    mk.add_argument("--dilate", type=int, default=0, help="grow the mask by N pixels")
    mk.add_argument("--cold-level", default="auto", metavar="auto|N",
                    help="the thermal background's value (default auto: the coldest the "
                    "capture's thermal camera recorded; SS/masked/background.json says which)")
    mk.add_argument("--refine", action="store_true",
                    help="first refine the mocap poses against the images of both cameras "
                    "(SS/poses_refined.csv, SS/poses_refined_lwir.csv) and mask with them")
    mk.set_defaults(func=cmd_mask)


def _add_export(sub) -> None:
    ex = sub.add_parser("export", help="write the dataset as BOP, SPEED+, TUM, KITTI or EuRoC",
                        description="Write the dataset in a format other tools read "
                        "(docs/export.md): bop (scenes with undistorted images, masks, "
                        "scene_gt/scene_camera/scene_gt_info.json and the model in mm), "
                        "speedplus (camera.json, images/, split label JSON), or the tum, kitti "
                        "and euroc trajectories of the ground truth (camera clock).")
    _dataset_args(ex, seq=False, cad=True)
    ex.add_argument("--format", required=True, choices=["bop", "speedplus", "tum", "kitti",
                                                         "euroc"])
    ex.add_argument("--out", type=Path, required=True,
                    help="export folder (new or empty, or an earlier export with --overwrite)")
    ex.add_argument("--seq", help="only these sequences (e.g. 03 or 00,01)")
    ex.add_argument("--modality", default="rgb", choices=["rgb", "lwir", "rgbt"],
                    help="rgb: visible camera; lwir: thermal (BOP: the aligned thermal as "
                    "gray/; else the thermal camera itself); rgbt: BOP with both (default rgb)")
    ex.add_argument("--split", action="append", metavar="NAME=SEQ[,SEQ]",
                    help="put sequences into a split, e.g. --split train=00,01,02 --split "
                    "test=03 (default: every exported sequence in test)")
    ex.add_argument("--overwrite", action="store_true",
                    help="replace an earlier labkit export in --out")
    ex.set_defaults(func=cmd_export)


def _add_report(sub) -> None:
    rp = sub.add_parser("report", help="one self-contained HTML page of a capture (and a run)",
                        description="Gather what the steps wrote (calibration residuals, "
                        "coverage and epipolar preview, sync and hand-eye, each sequence's "
                        "pose track, gaps, alignment and masks, the score against truth/ when "
                        "simulated, and with --run ChiNet's tables and plots) into one HTML "
                        "page with the images embedded.")
    rp.add_argument("--data", type=Path, required=True, help="dataset folder, e.g. data/CITY")
    rp.add_argument("--out", type=Path, required=True, help="the page, e.g. report.html")
    rp.add_argument("--run", type=Path, help="a chinet-train run folder (runs/NAME)")
    rp.add_argument("--results", type=Path,
                    help="its chinet-eval output folder (default results/NAME)")
    rp.set_defaults(func=cmd_report)


def _add_score(sub) -> None:
    sc = sub.add_parser("score", help="measure the tools' products against a simulated truth",
                        description="Compare calib.yaml, poses, masks and alignment of a "
                        "simulated dataset with its truth/ (missing products are reported as "
                        "missing).")
    sc.add_argument("--data", type=Path, required=True, help="dataset folder, e.g. data/CITY")
    sc.add_argument("--json", type=Path, help="also write the scores as JSON")
    sc.set_defaults(func=cmd_score)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="labkit",
        description="Turn a visible-thermal motion-capture laboratory capture into a "
                    "training-ready spacecraft pose dataset.")
    ap.add_argument("-v", "--verbose", action="store_true", help="print progress details")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_render(sub)
    _add_synth(sub)
    _add_calibrate(sub)
    _add_ingest(sub)
    _add_mocap(sub)
    _add_import(sub)
    _add_validate(sub)
    _add_register(sub)
    _add_align(sub)
    _add_mask(sub)
    _add_export(sub)
    _add_report(sub)
    _add_score(sub)
    return ap


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.verbose)
    return args.func(args)


def main(argv: Sequence[str] | None = None) -> int:

    return run_cli("labkit", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
