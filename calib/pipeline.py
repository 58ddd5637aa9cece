"""``labkit calibrate``: read images, detect, calibrate, write calib.yaml and the report.

Dataset mode reads a dataset's calib/ capture (frames.csv, board.yaml, rgb/, lwir/);
generic mode takes image globs and a target spec.  The math is in :mod:`calib.core`.
"""

from __future__ import annotations

import glob
import logging
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from calib import CalibError, core, detection_cache
from calib.detect import Detection, detect
from calib.targets import Target, parse_target, read_board_yaml
from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.dataset import RigCalibration, read_frames, write_calib
from labkit.core.errors import LabError
from labkit.core.fileio import (
    atomic_path,
    dataset_lock,
    decode_image,
    read_image,
    read_image_bytes,
    write_json,
)
from labkit.core.options import RunOptions, StepReport
from labkit.core.parallel import available_cores
from labkit.core.timing import pair_streams, time_from_name

log = logging.getLogger(__name__)

# Views calibrated per camera: all of them.  Each view's corner noise is independent, so
# every view narrows the principal point and with it the pose error, which grows with
# range; ``core.refine_intrinsics`` costs little per view (its cost is linear in views).
MAX_VIEWS = 2000
GENERIC_MAX_VIEWS = 1000
# Frames searched for the target in a calibration capture: every frame of 120 s at 10 Hz.
SEARCHED_FRAMES = 1200
# Stereo views for the polarity test and the uncompensated first solution (cv2's solve is
# cubic in the view count); the motion-compensated solve then uses every shared view.
POLARITY_VIEWS = 40
# Views the fast detection chain must find for the exhaustive chain to be skipped on the
# frames it missed (the exhaustive chain is ten to a hundred times slower on a frame
# without a board; docs/benchmarks.md).
ENOUGH_VIEWS = 100
# Thermal frames searched first, to predict which of the others show the whole pattern,
# and the views among them needed for the prediction (a rough camera and stereo pair).
PROBE_VIEWS = 120
PROBE_MIN_VIEWS = 10
# Views for the rough stereo pair (cv2's solve grows fast with views); its worst
# prediction error over the probe is measured, not assumed.
PROBE_STEREO_VIEWS = 15


# ---------------------------------------------------------------------------------------------
# Detection over many images
# ---------------------------------------------------------------------------------------------
def _detect_one(args) -> tuple[str, Detection | None, str | None, tuple[int, int] | None]:
    path, target, thermal, chain, cache = args
    try:
        data = read_image_bytes(path)
        key = None if cache is None else detection_cache.detection_key(data, target, thermal,
                                                                        chain)
        kept = None if key is None else detection_cache.load(cache, key)
        if kept is not None:
            return path, kept[0], None, kept[1]
        img = decode_image(data, path)
    except LabError as e:
        return path, None, str(e), None
    found, size = detect(img, target, thermal, chain), (img.shape[1], img.shape[0])
    if key is not None:
        detection_cache.store(cache, key, found, size)
    return path, found, None, size


def detect_all(paths: list[str], target: Target, thermal: bool, workers: int | None = None,
               desc: str = "detect", progress: bool = True,
               enough: int | None = None) -> dict:
    """Detect the target in every image, in parallel.  Returns path -> dict(detection,
    error, size); unreadable images get an error instead of stopping the run.

    Chessboards: the fast chain runs on every image, then the exhaustive chain on the images
    it missed, unless the fast chain already found ``enough`` (None: always run it): on an
    image without a board the exhaustive chain is far slower to give up."""
    out = _detect_pass(paths, target, thermal, workers, desc, progress, "fast")
    _exhaustive_on_misses(out, target, thermal, workers, desc, progress, enough)
    return {str(p): out[str(p)] for p in paths}


def _exhaustive_on_misses(out: dict, target: Target, thermal: bool, workers: int | None,
                          desc: str, progress: bool, enough: int | None) -> None:
    """Chessboards: the exhaustive chain on the images of ``out`` (path -> dict, updated in
    place) that the fast chain missed, unless ``enough`` were found (None: always).  Images
    that could not be read, or were not searched (a "skipped" entry), are left as they are."""
    found = sum(r["detection"] is not None for r in out.values())
    if target.kind == "chessboard" and (enough is None or found < enough):
        missed = [p for p, r in out.items()
                  if r["detection"] is None and r["error"] is None and "skipped" not in r]
        out.update(_detect_pass(missed, target, thermal, workers, f"{desc} (exhaustive)",
                                progress, "exhaustive"))


def _detect_pass(paths: list[str], target: Target, thermal: bool, workers: int | None,
                 desc: str, progress: bool, chain: str) -> dict:
    cache = detection_cache.cache_root()
    jobs = [(str(p), target, thermal, chain, cache) for p in paths]
    if not jobs:
        return {}
    workers = max(1, min(workers or available_cores(), len(jobs)))
    out = {}
    bar = tqdm(total=len(jobs), desc=desc, unit="img", disable=not progress)
    if workers == 1:
        results = map(_detect_one, jobs)
    else:
        pool = ProcessPoolExecutor(workers)
        results = pool.map(_detect_one, jobs, chunksize=2)
    try:
        for path, det, err, size in results:
            out[path] = {"detection": det, "error": err, "size": size}
            bar.update()
    finally:
        bar.close()
        if workers > 1:
            pool.shutdown()
    return out


def _grow_detections(detections: dict, paths: list[str], target: Target,
                     workers: int | None, progress: bool) -> None:
    """Run the exhaustive chain on the frames next to found ones, again and again until
    no more are found (in place).  A hand-held board enters and leaves the view smoothly,
    so a frame beside a found one holds the board near an image border, where the fast
    chain's half-size detector fails: on the simulated city capture it missed about 50 of
    the 300 frames that show the whole board, the views that reach the borders."""
    tried: set[str] = set()
    while True:
        found = [i for i, p in enumerate(paths) if detections[p]["detection"] is not None]
        near = {paths[j] for i in found for j in (i - 1, i + 1) if 0 <= j < len(paths)}
        todo = [p for p in sorted(near - tried) if detections[p]["detection"] is None
                and detections[p]["error"] is None]
        if not todo:
            return
        tried.update(todo)
        detections.update(_detect_pass(todo, target, False, workers, "detect rgb (edges)",
                                       progress, "exhaustive"))


def _detect_thermal(lwir_paths: dict, target: Target, cam_rgb, views_rgb: dict,
                    workers: int | None, progress: bool, probe_views: int = PROBE_VIEWS
                    ) -> dict:
    """Thermal detections (path -> dict, as :func:`detect_all`) on the frames where the
    visible camera found the target.

    A thermal image whose pattern runs off the image costs the chain six preprocessing
    paths to give up on and cannot be found.  So a probe of ``probe_views`` evenly spaced
    frames is searched first; from it a rough thermal camera and stereo pair predict where
    the other visible views' patterns fall in the thermal image
    (:func:`core.predict_in_other_camera`).  A frame is not searched (its entry says so)
    when its pattern is predicted off the image by more than the prediction's worst error
    on the probe (the board moves between the two exposures), plus a pixel; a corner that
    close to the border is rarely found anyway.  The exhaustive chain then runs on the
    other misses when fewer than ENOUGH_VIEWS were found, as in :func:`detect_all`."""
    frame_paths = {f: p for p, f in lwir_paths.items()}
    probe = set(core.evenly_spaced(sorted(frame_paths), probe_views))
    out = _detect_pass([frame_paths[f] for f in sorted(probe)], target, True, workers,
                       "detect lwir (probe)", progress, "fast")
    rest = [f for f in sorted(frame_paths) if f not in probe]
    views = views_from_detections(target, out, lwir_paths)
    skipped = []
    if target.kind == "chessboard" and rest and len(views) >= PROBE_MIN_VIEWS:
        skipped = _off_thermal_image(rest, views, views_rgb, cam_rgb, target,
                                     _image_size(out, "thermal probe"))
        rest = sorted(set(rest) - set(skipped))
    out.update(_detect_pass([frame_paths[f] for f in rest], target, True, workers,
                            "detect lwir", progress, "fast"))
    out.update({frame_paths[f]: {"detection": None, "error": None, "size": None,
                                 "skipped": "the pattern runs off the thermal image"}
                for f in skipped})
    _exhaustive_on_misses(out, target, True, workers, "detect lwir", progress, ENOUGH_VIEWS)
    return {p: out[p] for p in lwir_paths}


def _off_thermal_image(frames: list, views_lwir: dict, views_rgb: dict, cam_rgb,
                       target: Target, size: tuple[int, int]) -> list:
    """The ``frames`` whose visible view puts the board off the thermal image, by more than
    the worst prediction error over ``views_lwir`` plus a pixel.  Rough thermal camera and
    stereo pair from ``views_lwir``; none if they cannot be solved."""
    rough = {f: views_lwir[f] for f in core.evenly_spaced(sorted(views_lwir), POLARITY_VIEWS)}
    few = {f: views_lwir[f] for f in core.evenly_spaced(sorted(views_lwir), PROBE_STEREO_VIEWS)}
    try:
        cam_lwir = core.calibrate_mono(rough, size).camera
        stereo, _ = _stereo_with_polarity(cam_rgb, cam_lwir, views_rgb, few, target)
    except CalibError as e:
        log.debug("thermal probe: no rough calibration (%s); every frame is searched", e)
        return []
    T_lwir_rgb = geo.make_transform(stereo.R, stereo.t)

    def predict(f):
        return core.predict_in_other_camera(cam_rgb, cam_lwir, T_lwir_rgb, views_rgb[f])

    # Nearest predicted corner: the thermal corners may be numbered from the other end.
    error = np.max([np.linalg.norm(predict(f)[:, None] - views_lwir[f][1][None], axis=2)
                    .min(0).max() for f in views_lwir])  # NaN (never skip) if any is
    off = [f for f in frames if core.image_margin(predict(f), cam_lwir) < -(error + 1)]
    log.debug("thermal probe: %d views, prediction error <= %.1f px; %d of %d other frames "
              "predicted off the image", len(views_lwir), error, len(off), len(frames))
    return off


def views_from_detections(target: Target, detections: dict, keys: dict) -> dict:
    """key -> (object points, image points) for every image where the target was found."""
    obj_all = target.object_points()
    views = {}
    for path, key in keys.items():
        det = detections.get(path, {}).get("detection")
        if det is not None:
            views[key] = (obj_all[det.ids], det.corners)
    return views


def _image_size(detections: dict, what: str) -> tuple[int, int]:
    sizes = {d["size"] for d in detections.values() if d["size"] is not None}
    if not sizes:
        raise CalibError(f"{what}: no readable images")
    if len(sizes) > 1:
        raise CalibError(f"{what}: images of different sizes {sorted(sizes)}")
    return sizes.pop()


def _warn_coverage(name: str, cov: dict, size: tuple[int, int]) -> list[str]:
    warnings = []
    m = cov["border_margin_px"]
    far = [side for side, v in m.items() if v > 0.1 * min(size)]
    if far:
        warnings.append(f"{name}: corners never come within 10% of the {', '.join(far)} "
                        "border(s); distortion there is extrapolated: add views near the edges")
    if cov["cells_fraction"] < 0.6:
        warnings.append(f"{name}: corners reach only {100 * cov['cells_fraction']:.0f}% of "
                        "the image (8x6 grid)")
    for w in warnings:
        log.warning(w)
    return warnings


def _mono(name: str, views: dict, size, rational: bool, max_views: int) -> tuple:
    mono, chosen = core.calibrate_mono_selected(views, size, rational, max_views)
    if len(views) < 15:
        log.warning("%s: only %d usable views; 15 or more give stable intrinsics", name,
                    len(views))
    return mono, chosen


def _mono_report(mono: core.MonoCalibration, chosen: list, detections: dict, names: dict,
                 size) -> dict:
    cam = mono.camera
    labels = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"]
    cov = core.coverage([detections[p]["detection"].corners for p, k in names.items()
                         if k in mono.per_view_rms], size)
    return {
        "image_size": list(size), "K": cam.K.tolist(), "dist": cam.dist.tolist(),
        "rms_px": mono.rms, "std": dict(zip(labels, mono.std.tolist(), strict=False)),
        "lateral_std_mm_per_m": (1000 * core.lateral_std_per_metre(mono)).tolist(),
        "per_view_rms_px": {str(k): v for k, v in mono.per_view_rms.items()},
        "selected_views": [str(k) for k in chosen],
        "rejected_views": {str(k): v for k, v in mono.rejected.items()},
        "coverage": cov,
        "detection": {Path(p).name: (d["detection"].path if d["detection"] else
                                     ("unreadable: " + d["error"] if d["error"] else
                                      d.get("skipped", "not found")))
                      for p, d in detections.items()},
    }


def _half_turn(view):
    """The same detection with the board numbered from its other end."""
    obj, img = view
    return obj, img[::-1].copy()


def _stereo_with_polarity(cam0, cam1, views0, views1, target: Target):
    """Stereo with intrinsics fixed, trying camera 1's corners as detected and half a turn
    round (a polarity-inverted thermal chessboard is numbered from the other end), on at
    most POLARITY_VIEWS evenly spaced shared views.  Returns the better solution and whether
    camera 1 was turned."""
    shared = [k for k in views0 if k in views1]
    views1 = {k: views1[k] for k in core.evenly_spaced(shared, POLARITY_VIEWS)}
    as_is = core.stereo_fixed_intrinsics(cam0, cam1, views0, views1)
    if target.kind != "chessboard":
        return as_is, False
    turned = core.stereo_fixed_intrinsics(cam0, cam1, views0,
                                          {k: _half_turn(v) for k, v in views1.items()})
    return (turned, True) if turned.rms < as_is.rms else (as_is, False)


# ---------------------------------------------------------------------------------------------
# Options and report
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrateOptions:
    """rational: the rational distortion model (k1..k6); stride: search every Nth frame of
    the calibration capture (None: about SEARCHED_FRAMES in all); max_views: the most
    diverse views calibrated per camera (None: every view in dataset mode, 1000 in generic
    mode); joint: refine the thermal intrinsics in the stereo solve; plots: write
    reports/calib/*.png."""

    rational: bool = False
    stride: int | None = None
    max_views: int | None = None
    joint: bool = True
    plots: bool = True


class CalibrationReport(StepReport):
    """calib_report.json: per camera (rgb/lwir, or cam0/cam1 in generic mode) intrinsics,
    standard deviations, per-view RMS, coverage and detections; the stereo solve; warnings.
    ``out``: the calibration file written."""

    def __init__(self, content: dict, out: Path):
        super().__init__(content, out.parent)
        self.out = out

    def summary(self) -> str:
        r, lines = self.content, []
        for name, c in r.items():
            if isinstance(c, dict) and "per_view_rms_px" in c and name != "stereo":
                lines.append(f"{name}: RMS {c['rms_px']:.3f} px over "
                             f"{len(c['per_view_rms_px'])} views ({len(c['rejected_views'])} "
                             f"rejected), fx {c['K'][0][0]:.2f} +- {c['std']['fx']:.2f}")
        if "rgb" in r:
            sx, sy = r["rgb"]["lateral_std_mm_per_m"]
            lines.append(f"rgb: principal point +- {r['rgb']['std']['cx']:.2f}, "
                         f"{r['rgb']['std']['cy']:.2f} px, so poses 4 m away are uncertain by "
                         f"+- {4 * sx:.2f}, {4 * sy:.2f} mm sideways (more close, tilted views "
                         "narrow it)")
        if "stereo" in r:
            st = r["stereo"]
            if "baseline_m" in st:
                rejected = len(st.get("rejected_views", {}))
                lines.append(f"stereo: baseline {1000 * st['baseline_m']:.2f} mm, RMS "
                             f"{st['rms_px']:.3f} px over {len(st['views'])} views "
                             f"({rejected} rejected; {st['method']})")
                if "std_rot_deg" in st:
                    lines.append("stereo: +- " + ", ".join(f"{v:.4f}" for v in
                                                           st["std_rot_deg"]) + " deg, +- "
                                 + ", ".join(f"{v:.3f}" for v in st["std_trans_mm"])
                                 + " mm (1 sigma, thermal camera axes)")
                if st.get("lwir_time_offset_ms") is not None:
                    std = st["lwir_time_offset_std_ms"]
                    lines.append(f"stereo: the thermal image is exposed "
                                 f"{st['lwir_time_offset_ms']:+.2f} ms from its time stamp "
                                 f"(+- {'?' if std is None else f'{std:.2f}'}; "
                                 "negative: it shows the past, as a bolometer does)")
            else:  # generic mode: in the target's units
                lines.append(f"stereo: |T| {st['baseline']:.4f}, RMS {st['rms_px']:.3f} px")
        lines.append(f"wrote {self.out}")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Dataset mode: plan (what to search), detect and solve, write
# ---------------------------------------------------------------------------------------------
@dataclass
class _Capture:
    """A dataset's calibration capture: its folder, target, frames.csv table, the row of each
    frame and the visible images to search (path -> frame)."""

    folder: Path
    target: Target
    frames: object
    row_of: dict
    rgb_paths: dict


@dataclass
class _Solution:
    """Everything the dataset-mode solve found, before anything is written."""

    calib: RigCalibration
    report: dict
    mono: dict
    first_stereo_view: int


def calibrate_dataset(dataset: str | Path, *, options: CalibrateOptions | None = None,
                      run: RunOptions | None = None) -> CalibrationReport:
    """Calibrate the rig from ``dataset/calib`` and write ``dataset/calib.yaml``,
    ``dataset/calib_report.json`` and ``dataset/reports/calib/*.png``.

    Every ``stride``-th frame is searched for the target, and the frames beside found ones
    again with the exhaustive chain (``_grow_detections``); up to ``max_views`` diverse
    views per camera are calibrated (``core.calibrate_mono_selected``).  Stereo pairs are
    frames of the same frames.csv row; the thermal exposure is later than the visible one
    (software sync), so the visible board pose is interpolated to the thermal exposure
    time before the stereo solve, in which (with ``joint``) the thermal intrinsics are
    refined too.
    """
    options, run = options or CalibrateOptions(), run or RunOptions()
    dataset = Path(dataset)
    with dataset_lock(dataset, "calibrate"):
        capture = _plan_capture(dataset, options)
        solution = _solve_capture(capture, options, run)
        write_calib(dataset / "calib.yaml", solution.calib)
        write_json(dataset / "calib_report.json", solution.report)
        if options.plots:
            from calib import report as plots_mod

            row = capture.row_of[solution.first_stereo_view]
            plots_mod.write_plots(dataset / "reports" / "calib", solution.calib, solution.report,
                                  mono=solution.mono,
                                  pair=(read_image(capture.folder / capture.frames.rgb_file[row]),
                                        read_image(capture.folder / capture.frames.lwir_file[row])))
        return CalibrationReport(solution.report, dataset / "calib.yaml")


def _plan_capture(dataset: Path, options: CalibrateOptions) -> _Capture:
    cap = dataset / "calib"
    if not cap.is_dir():
        raise CalibError(f"{cap}: no calibration capture folder (expected calib/ with rgb/, "
                         "lwir/, frames.csv, board.yaml)")
    target, _, _ = read_board_yaml(cap / "board.yaml")
    frames = read_frames(cap / "frames.csv")
    stride = options.stride or max(1, len(frames) // SEARCHED_FRAMES)
    idx = np.arange(0, len(frames), max(stride, 1))
    return _Capture(cap, target, frames, {int(f): i for i, f in enumerate(frames.frame)},
                    {str(cap / frames.rgb_file[i]): int(frames.frame[i]) for i in idx})


def _solve_capture(capture: _Capture, options: CalibrateOptions, run: RunOptions
                   ) -> _Solution:
    """Detect in both cameras, calibrate each, then the stereo pair."""
    cap, target, frames, row_of = capture.folder, capture.target, capture.frames, capture.row_of
    max_views = options.max_views or MAX_VIEWS
    rgb_paths = capture.rgb_paths
    det_rgb = detect_all(list(rgb_paths), target, False, run.workers, "detect rgb",
                         run.progress, ENOUGH_VIEWS)
    _grow_detections(det_rgb, list(rgb_paths), target, run.workers, run.progress)
    size_rgb = _image_size(det_rgb, f"{cap / 'rgb'}")
    views_rgb = views_from_detections(target, det_rgb, rgb_paths)
    mono_rgb, chosen_rgb = _mono("rgb", views_rgb, size_rgb, options.rational, max_views)
    lwir_paths = {str(cap / frames.lwir_file[row_of[f]]): f for f in sorted(views_rgb)}
    det_lwir = _detect_thermal(lwir_paths, target, mono_rgb.camera, views_rgb, run.workers,
                               run.progress)
    size_lwir = _image_size(det_lwir, f"{cap / 'lwir'}") if det_lwir else None
    views_lwir = views_from_detections(target, det_lwir, lwir_paths)
    if size_lwir is None or not views_lwir:
        raise CalibError(f"{cap / 'lwir'}: the target was not found in any thermal image "
                         "where the visible camera saw it")
    mono_lwir, chosen_lwir = _mono("lwir", views_lwir, size_lwir, options.rational, max_views)
    init, lwir_inverted = _stereo_with_polarity(mono_rgb.camera, mono_lwir.camera, views_rgb,
                                                views_lwir, target)
    if lwir_inverted:
        views_lwir = {k: _half_turn(v) for k, v in views_lwir.items()}
    board_at_lwir = _board_at_thermal_exposures(capture, mono_rgb.camera, views_rgb,
                                                views_lwir, run)
    stereo, lwir_cam = init, mono_lwir.camera
    if len(board_at_lwir) >= 3:
        stereo, lwir_cam = core.stereo_motion_compensated(mono_lwir.camera, board_at_lwir,
                                                          views_lwir, init,
                                                          refine_intrinsics=options.joint)
    else:
        log.warning("too few consecutive visible detections to compensate the board motion "
                    "between the two exposures; using the uncompensated stereo solution")
    stereo_cov = stereo.cov
    calib = RigCalibration(mono_rgb.camera, lwir_cam, stereo.R, stereo.t,
                           extras={"rgb_rms_px": mono_rgb.rms, "lwir_rms_px": mono_lwir.rms,
                                   "stereo_rms_px": stereo.rms}, stereo_cov=stereo_cov,
                           std_intrinsics={"rgb": mono_rgb.std, "lwir": mono_lwir.std})
    sigma = {} if stereo_cov is None else {
        "std_rot_deg": np.degrees(np.sqrt(np.diag(stereo_cov)[:3])).tolist(),
        "std_trans_mm": (1000 * np.sqrt(np.diag(stereo_cov)[3:])).tolist()}
    report = {
        "target": vars(target),
        "rgb": _mono_report(mono_rgb, chosen_rgb, det_rgb, rgb_paths, size_rgb),
        "lwir": _mono_report(mono_lwir, chosen_lwir, det_lwir, lwir_paths, size_lwir),
        "stereo": {"R_lwir_rgb": stereo.R.tolist(), "t_lwir_rgb": stereo.t.tolist(),
                   "baseline_m": float(np.linalg.norm(stereo.t)), "rms_px": stereo.rms,
                   "method": stereo.method, "views": [str(v) for v in stereo.views],
                   **sigma,
                   "lwir_time_offset_ms": None if stereo.time_offset_s is None
                   else 1000 * stereo.time_offset_s,
                   "lwir_time_offset_std_ms": None if stereo.time_offset_std_s is None
                   else 1000 * stereo.time_offset_std_s,
                   "lwir_target_polarity": "inverted" if lwir_inverted else "same",
                   "lwir_K_mono": mono_lwir.camera.K.tolist(),
                   "lwir_dist_mono": mono_lwir.camera.dist.tolist(),
                   "uncompensated": {"R_lwir_rgb": init.R.tolist(),
                                     "t_lwir_rgb": init.t.tolist(), "rms_px": init.rms},
                   "per_view_rms_px": {str(k): v for k, v in stereo.per_view_rms.items()},
                   "rejected_views": {str(k): v for k, v in stereo.rejected.items()}},
    }
    report["warnings"] = (_warn_coverage("rgb", report["rgb"]["coverage"], size_rgb) +
                          _warn_coverage("lwir", report["lwir"]["coverage"], size_lwir))
    return _Solution(calib, report, {"rgb": (mono_rgb, views_rgb),
                                     "lwir": (mono_lwir, views_lwir)}, init.views[0])


def _board_at_thermal_exposures(capture: _Capture, cam_rgb: Camera, views_rgb: dict,
                                views_lwir: dict, run: RunOptions) -> dict:
    """frame -> (3, 4, 4) T_cam_board about the thermal time stamp (``core.LAG_STEP_S``
    before, at, after), interpolated from the visible board poses of the frame and its
    neighbours (searched here when they were not before), for every stereo frame with a
    neighbour."""
    cap, frames, row_of, target = capture.folder, capture.frames, capture.row_of, capture.target
    t_rgb = frames.t_rgb.to_numpy()
    t_lwir = frames.t_lwir.to_numpy()
    stereo_frames = [f for f in views_rgb if f in views_lwir]
    searched = set(capture.rgb_paths.values())
    neighbours = sorted({f + d for f in stereo_frames for d in (-1, 1)
                         if 0 <= row_of.get(f, -10) + d < len(frames)} - searched)
    extra_paths = {str(cap / frames.rgb_file[row_of[f]]): f for f in neighbours
                   if f in row_of}
    det_extra = detect_all(list(extra_paths), target, False, run.workers,
                           "detect rgb (stereo)", run.progress)
    all_rgb = {**views_rgb, **views_from_detections(target, det_extra, extra_paths)}
    board_at_lwir = {}
    for f in stereo_frames:
        near = [f2 for f2 in (f - 1, f, f + 1) if f2 in all_rgb and f2 in row_of]
        if len(near) < 2 or f not in near:
            continue
        T = np.stack([core.board_pose(cam_rgb, all_rgb[f2])[0] for f2 in near])
        times = t_rgb[[row_of[f2] for f2 in near]]
        board_at_lwir[f] = np.stack([core.interpolate_pose(times, T, t_lwir[row_of[f]] + d)
                                     for d in (-core.LAG_STEP_S, 0.0, core.LAG_STEP_S)])
    return board_at_lwir


# ---------------------------------------------------------------------------------------------
# Generic mode
# ---------------------------------------------------------------------------------------------
def _expand(pattern: str) -> list[str]:
    paths = sorted(glob.glob(pattern))
    if not paths:
        raise CalibError(f"{pattern}: no files match")
    return paths


def _pair_keys(paths0: list[str], paths1: list[str]) -> tuple[dict, dict]:
    """Stereo pairing: identical file stems if both sides share them; else by the time each
    file name carries (its last number), each camera-0 image with the nearest camera-1 image
    within half camera 0's frame period, as ``labkit import`` pairs streams; else sorted
    order for equally many files.  Unpaired images get keys of their own (used for their
    camera's intrinsics only)."""
    stems0 = {Path(p).stem: p for p in paths0}
    stems1 = {Path(p).stem: p for p in paths1}
    if set(stems0) == set(stems1):
        return {p: s for s, p in stems0.items()}, {p: s for s, p in stems1.items()}
    t0 = [time_from_name(Path(p).stem) for p in paths0]
    t1 = [time_from_name(Path(p).stem) for p in paths1]
    if None not in t0 and None not in t1 and len(set(t0)) == len(t0) and \
            len(set(t1)) == len(t1):
        o0, o1 = np.argsort(t0), np.argsort(t1)
        pairing = pair_streams(np.array(t0)[o0], np.array(t1)[o1])
        keys0 = {paths0[i]: f"pair{k}" for k, i in enumerate(o0)}
        keys1 = {paths1[i]: f"{Path(paths1[i]).stem}" for i in o1}
        for k in pairing.paired:
            keys1[paths1[o1[pairing.match[k]]]] = f"pair{k}"
        return keys0, keys1
    if len(paths0) != len(paths1):
        raise CalibError(f"cannot pair the cameras' images: {len(paths0)} vs {len(paths1)} "
                         "files, different file names and no time in them")
    return {p: i for i, p in enumerate(paths0)}, {p: i for i, p in enumerate(paths1)}


def write_camera_yaml(path: Path, cam: Camera, rms: float) -> None:
    """One camera in the layout of OpenCV's calibration sample (FileStorage YAML)."""
    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", cam.width)
        fs.write("image_height", cam.height)
        fs.write("camera_matrix", cam.K)
        fs.write("distortion_coefficients", cam.dist.reshape(1, -1))
        fs.write("avg_reprojection_error", rms)
        fs.release()


def calibrate_generic(cam0: str, target_spec: str, out: str | Path, *, cam1: str | None = None,
                      thermal: tuple[bool, bool] = (False, False),
                      names: tuple[str, str] = ("rgb", "lwir"),
                      options: CalibrateOptions | None = None,
                      run: RunOptions | None = None) -> CalibrationReport:
    """Calibrate one camera (``cam0``) or a pair (``cam0``, ``cam1``) from image globs.

    One camera: ``out`` gets image_width/height, camera_matrix, distortion_coefficients.
    Two: the calib.yaml schema with sections ``names`` (default rgb/lwir, what the dataset
    tools read) and the stereo R, t (p1 = R p0 + t).  A report JSON is written beside
    ``out``, its sections named as the cameras.
    """
    options, run = options or CalibrateOptions(), run or RunOptions()
    rational, max_views = options.rational, options.max_views or GENERIC_MAX_VIEWS
    workers, progress = run.workers, run.progress
    target = parse_target(target_spec)
    out = Path(out)
    n0, n1 = names if cam1 else ("cam0", None)
    paths0 = _expand(cam0)
    paths1 = _expand(cam1) if cam1 else []
    keys0, keys1 = _pair_keys(paths0, paths1) if cam1 else ({p: Path(p).stem for p in paths0},
                                                           {})
    det0 = detect_all(paths0, target, thermal[0], workers, f"detect {n0}", progress)
    size0 = _image_size(det0, cam0)
    views0 = views_from_detections(target, det0, keys0)
    mono0, chosen0 = _mono(n0, views0, size0, rational, max_views)
    report = {"target": vars(target), n0: _mono_report(mono0, chosen0, det0, keys0, size0)}
    report["warnings"] = _warn_coverage(n0, report[n0]["coverage"], size0)
    if not cam1:
        write_camera_yaml(out, mono0.camera, mono0.rms)
    else:
        det1 = detect_all(paths1, target, thermal[1], workers, f"detect {n1}", progress)
        size1 = _image_size(det1, cam1)
        views1 = views_from_detections(target, det1, keys1)
        mono1, chosen1 = _mono(n1, views1, size1, rational, max_views)
        stereo, _ = _stereo_with_polarity(mono0.camera, mono1.camera, views0, views1, target)
        report[n1] = _mono_report(mono1, chosen1, det1, keys1, size1)
        report["warnings"] += _warn_coverage(n1, report[n1]["coverage"], size1)
        report["stereo"] = {"R": stereo.R.tolist(), "t": stereo.t.tolist(),
                            "baseline": float(np.linalg.norm(stereo.t)), "rms_px": stereo.rms,
                            "views": [str(v) for v in stereo.views], "method": stereo.method}
        write_calib(out, RigCalibration(mono0.camera, mono1.camera, stereo.R, stereo.t,
                                        extras={f"{n0}_rms_px": mono0.rms,
                                                f"{n1}_rms_px": mono1.rms,
                                                "stereo_rms_px": stereo.rms},
                                        std_intrinsics={"rgb": mono0.std, "lwir": mono1.std}),
                    names=(n0, n1))
    write_json(out.with_name(out.stem + "_report.json"), report)
    return CalibrationReport(report, out)
