"""``labkit synth``: write a simulated laboratory capture (raw data + truth/) to disk.

The physics is in :mod:`labkit.sim`; this module plans the captures, renders frames in a
process pool (one pair of renderers per worker) and writes the dataset atomically.
Every random draw comes from the seed: per-frame generators are keyed on (seed, capture,
frame), so the output does not depend on how frames are spread over workers.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from labkit.core import geometry as geo
from labkit.core.cad import CadModel, copy_cad, load_cad, resolve_cad_path, shipped_cad_dir
from labkit.core.dataset import (
    LabConfig,
    PoseTrack,
    RigCalibration,
    write_calib,
    write_frames,
    write_poses,
)
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_dir, read_image, write_image, write_json, write_text
from labkit.core.options import DEFAULT_CAD, RunOptions, StepReport
from labkit.core.parallel import run_frames
from labkit.mocap.motive import RigidBodyTrack, write_motive_csv
from labkit.render.scene import Light, area_downsample
from labkit.sim.appearance import (
    VISIBLE_MATERIALS,
    ThermalSensor,
    agc_8bit,
    lighting_schedule,
    thermal_image,
    thermal_properties,
    visible_image,
)
from labkit.sim.motion import RIG_RISE, T_M_cad, T_M_cam_approach, board_motion, target_aim
from labkit.sim.presets import PRESETS, Preset, SequencePlan, sequence_plan
from labkit.sim.realism import (
    PhysicalLab,
    draw_physical_lab,
    ghost_markers,
    glitch_samples,
    nuc_fpn_gain,
    realism_level,
)
from labkit.sim.rig import (
    Rig,
    body_frame,
    bolometer_samples,
    draw_rig,
    exposure_times,
    shutter_samples,
)
from labkit.sim.room import BoardSpec, room_parts

log = logging.getLogger(__name__)

ROOM_ID_OFFSET = 10
BOARD_ID_OFFSET = 20
DEPTH_UNIT_M = 1e-4  # truth depth PNGs: uint16 in 0.1 mm
# Calibration images are rendered at twice the sensor resolution and integrated over each
# pixel by default: without that, edges snap to the pixel grid and detected target corners
# carry a bias of a fraction of a pixel (in the blurry thermal image).  Sequence images, most
# of a capture, are point-sampled by default (2x costs 4x the pixels; docs/benchmarks.md);
# their truth masks and depth are point-sampled at pixel centres anyway, by a
# sensor-resolution renderer, the renderer `labkit mask` uses.
CALIB_SUPERSAMPLE = 2
# The smallest range scale: City's closest sequence (1.1 m) at 0.11 m, a few times the
# visible-thermal baseline and the renderer's near plane.  The largest: City's farthest
# (3.8 m) at 11.4 m, a 6.5 m mock-up filmed as Jason-1's 2.2 m is; above 1 the room grows
# with the ranges (room_scale).
MIN_RANGE_SCALE, MAX_RANGE_SCALE = 0.1, 3.0


@dataclass
class FrameTask:
    """Everything a worker needs to render one frame pair (poses in the camera frames, at
    the frame's time stamps).  rgb_blur, lwir_blur: for a blurred exposure, (weight, poses)
    of each instant the image integrates (None: the stamp's instant alone)."""

    capture: str
    index: int
    t: float
    sunlight: bool
    T_rgb_room: np.ndarray
    T_lwir_room: np.ndarray
    T_rgb_target: np.ndarray | None
    T_lwir_target: np.ndarray | None
    T_rgb_board: np.ndarray | None
    T_lwir_board: np.ndarray | None
    rgb_blur: list[tuple[float, dict[str, np.ndarray]]] | None = None
    lwir_blur: list[tuple[float, dict[str, np.ndarray]]] | None = None


# ---------------------------------------------------------------------------------------------
# Worker side
# ---------------------------------------------------------------------------------------------
_STATE: dict = {}


def _init_worker(config: dict) -> None:
    from labkit.render import Renderer

    cad = config["mockup"]
    room = CadModel(Path("room"), room_parts(config["room_scale"]))
    board = CadModel(Path("board"), config["board"].mesh_parts())
    renderers = {}
    views = [(("truth", 1), config["rgb"])]
    for ss in sorted(set(config["supersample"].values())):
        views += [(("rgb", ss), config["rgb"].scaled(ss)),
                  (("lwir", ss), config["lwir"].scaled(ss))]
    for key, cam in views:
        r = Renderer(cam, ambient=0.12)
        for name, model, off in (("target", cad, 0), ("room", room, ROOM_ID_OFFSET),
                                 ("board", board, BOARD_ID_OFFSET)):
            r.add_object(name, model, part_id_offset=off, materials=VISIBLE_MATERIALS)
        renderers[key] = r
    props = {}
    for model, off in ((cad, 0), (room, ROOM_ID_OFFSET), (board, BOARD_ID_OFFSET)):
        for p in model.part_names:
            props[model.part_id(p) + off] = thermal_properties(p, model.part_id(p))
    _STATE.update(config=config, renderers=renderers, props=props, n_target=len(cad.parts))


def _close_worker() -> None:
    for r in _STATE.pop("renderers").values():
        r.close()


def _lights(task: FrameTask, T_cam_room: np.ndarray) -> list[Light]:
    """The floodlight: on the target (sunlight) or on a wall (eclipse)."""
    if task.T_rgb_target is not None:
        aim = task.T_rgb_target[:3, 3] + np.array([0.0, -0.3, 0.0])
    else:
        aim = np.array([0.0, 0.0, 1.5])
    if task.sunlight:
        pos = np.array([-0.9, -0.6, -0.3])
        z = aim - pos
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        T = geo.make_transform(np.stack([x, np.cross(z, x), z], 1), pos)
        return [Light("spot", T, intensity=60.0, inner_cone=0.2, outer_cone=0.5)]
    wall = geo.transform_points(T_cam_room, np.array([[-3.6, 1.8, 1.0]]))[0]
    return [Light("point", geo.make_transform(np.eye(3), wall), intensity=25.0,
                  colour=(1.0, 0.95, 0.85))]


def _render_frame(task: FrameTask) -> str:
    cfg = _STATE["config"]
    rng = np.random.default_rng([cfg["seed"], cfg["capture_ids"][task.capture], task.index])
    out = Path(cfg["root"]) / task.capture
    name = f"{task.index:06d}.png"
    ss = cfg["supersample"]["calib" if task.capture == "calib" else "sequences"]
    r_rgb, r_lwir = _STATE["renderers"]["rgb", ss], _STATE["renderers"]["lwir", ss]
    poses = {"room": task.T_rgb_room}
    if task.T_rgb_target is not None:
        poses["target"] = task.T_rgb_target
    if task.T_rgb_board is not None:
        poses["board"] = task.T_rgb_board
    r_rgb.set_lights(_lights(task, task.T_rgb_room))  # lights move < 1 mm in an exposure
    colour = sum(np.float32(w) * area_downsample(r_rgb.render(p, colour=True).colour
                                                 .astype(np.float32), ss)
                 for w, p in task.rgb_blur or [(1.0, poses)])
    rgb = visible_image(colour, task.sunlight, rng)
    write_image(out / "rgb" / name, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), atomic=False)
    poses = {"room": task.T_lwir_room}
    if task.T_lwir_target is not None:
        poses["target"] = task.T_lwir_target
    if task.T_lwir_board is not None:
        poses["board"] = task.T_lwir_board
    samples = task.lwir_blur or [(1.0, poses)]
    parts = np.stack([r_lwir.render(p, parts=True, depth=False).parts for _, p in samples]
                     ).astype(np.int64)
    parts[parts == 0] = ROOM_ID_OFFSET + 2  # beyond the far plane: walls
    weights = np.array([w for w, _ in samples])
    gain = nuc_fpn_gain(task.t, cfg["realism"])
    fpn = cfg["fpn"] if gain == 1.0 else (cfg["fpn"][0] * gain, cfg["fpn"][1] * gain)
    lwir = thermal_image(parts, weights, _STATE["props"], cfg["sensor"], fpn, task.t, rng,
                         ss)
    if cfg["lwir_agc"]:
        lwir = agc_8bit(lwir)
    write_image(out / "lwir" / name, lwir, atomic=False)
    if task.T_rgb_target is not None:
        poses = {"room": task.T_rgb_room, "target": task.T_rgb_target}
        res_t = _STATE["renderers"]["truth", 1].render(poses, parts=True)
        target = (res_t.parts >= 1) & (res_t.parts <= _STATE["n_target"])
        truth = Path(cfg["root"]) / "truth" / task.capture
        write_image(truth / "mask" / name, target.astype(np.uint8) * 255, atomic=False)
        depth = np.where(target, np.round(res_t.depth / DEPTH_UNIT_M), 0)
        write_image(truth / "depth" / name, np.clip(depth, 0, 65535).astype(np.uint16),
                    atomic=False)
    return name


# ---------------------------------------------------------------------------------------------
# Planning
# ---------------------------------------------------------------------------------------------
def _rigid_body_from_markers(name: str, markers_body: np.ndarray, marker_names: list[str],
                             T_M_body: np.ndarray, occluded: np.ndarray,
                             rng: np.random.Generator, jitter_m: float,
                             glitch: np.ndarray | None = None,
                             grng: np.random.Generator | None = None
                             ) -> tuple[RigidBodyTrack, dict]:
    """Noisy markers -> rigid-body pose by a rigid fit, as Motive solves it.  Returns the
    track (NaN while occluded) and the labelled markers (measured, NaN while occluded).
    On ``glitch`` samples (n,) bool one marker is a ghost 10-25 mm from it (drawn from
    ``grng``), in the fit and in its labelled column."""
    n = len(T_M_body)
    true_world = geo.transform_points(T_M_body, np.broadcast_to(markers_body,
                                                                (n, *markers_body.shape)))
    measured = true_world + rng.normal(0, jitter_m, true_world.shape)
    if glitch is not None and glitch.any():
        k = grng.integers(len(markers_body))
        d = grng.normal(size=3)
        measured[glitch, k] += d / np.linalg.norm(d) * grng.uniform(0.010, 0.025)
    pos = np.full((n, 3), np.nan)
    quat = np.full((n, 4), np.nan)
    expected = np.full_like(measured, np.nan)
    seen = ~occluded
    if seen.any():
        T, _ = geo.rigid_fit(markers_body, measured[seen])
        pos[seen], quat[seen] = geo.transform_to_pose(T)
        expected[seen] = geo.transform_points(T, markers_body)
    measured[occluded] = np.nan
    track = RigidBodyTrack(name, pos, quat, {m: expected[:, k] for k, m in
                                             enumerate(marker_names)})
    labelled = {f"{name}:{m}": measured[:, k] for k, m in enumerate(marker_names)}
    return track, labelled


def _occlusions(n: int, rate: float, rng: np.random.Generator, long_gap: bool) -> np.ndarray:
    """(n,) bool: a few short dropouts (2-10 samples) and optionally one long gap (0.5-1 s)."""
    occ = np.zeros(n, bool)
    for _ in range(3):
        s = rng.integers(0, max(n - 12, 1))
        occ[s:s + rng.integers(2, 11)] = True
    if long_gap and n > rate * 3:
        length = int(rng.uniform(0.5, 1.0) * rate)
        s = rng.integers(int(n * 0.3), int(n * 0.7))
        occ[s:s + length] = True
    return occ


@dataclass(frozen=True)
class SynthOptions:
    """A simulated capture.

    preset: 'city' (the paper's sequences at native resolution), 'demo' (the same at half
    resolution and 5 Hz), 'mini' (half resolution, a few seconds per sequence, for tests),
    or a :class:`Preset`.  seed: every random draw follows from it.  name: the dataset
    folder.  supersample, calib_supersample: the sequences' and the calibration capture's
    images are rendered at this factor of the sensor resolution and integrated over each
    pixel (1: point-sampled, pixel-snapped edges; 2 costs 4x the pixels; None: the
    preset's).  eclipse_from: the fraction of each sequence lit by the floodlight on the
    target before it turns to the wall (0.5: first half sunlight; 1: all sunlight; 0: all
    eclipse), written to truth/SS/lighting.csv.  clock_drift_ppm: the mocap clock runs this
    many parts per million fast (t_mocap = (1 + drift) t_cam + offset; crystal clocks drift
    by tens of ppm).  board: 'chessboard' (9x6, 6 cm) or 'acircles' (OpenCV's 4x11
    asymmetric circle grid, 5 cm spacing).  lab_realism: 'ideal', 'typical' or 'poor'
    (:mod:`labkit.sim.realism`: marker coordinates, mock-up against its CAD, Motive
    glitches and ghosts, thermal NUC drift; truth/lab.json has what was drawn).  lwir_agc:
    write the thermal images as 8 bits after a per-frame automatic gain control, as
    cameras without radiometric output do.  overwrite: replace a dataset folder that holds
    more than a previous synth's output (calibrations, poses, masks, a lab's own files).
    cad, cad_units: the mock-up's model, an OBJ with markers.json (and optionally
    keypoints.json) beside it, or None for the shipped Jason-1; it stands on the turntable
    on its lowest point, CAD +z up (:func:`labkit.sim.motion.turntable_base`).  rig_body,
    target_body, board_body: the Motive rigid-body names of the takes.  The model and the
    names are recorded in lab.yaml, as ``labkit import`` does for a lab's own capture.
    exposure_ms: the visible exposure time, over which the image integrates the moving
    scene (0: instantaneous, no motion blur).  lwir_tau_ms: the microbolometer's thermal
    time constant, whose exponential response over the past blurs and delays the thermal
    image (0: none).  None for either: the realism level's (:func:`blur_ms`).  The truth
    poses stay at the time stamps.  range_scale: City's
    sequence ranges (1.1-3.8 m) times this, and the rig aims at the model's middle
    (:func:`labkit.sim.motion.target_aim`); 'auto': the model's size over Jason-1's, for a
    mock-up much smaller than Jason-1's 2 m (:func:`range_scale`).
    """

    preset: str | Preset = "city"
    seed: int = 0
    name: str = "CITY"
    supersample: int | None = None
    calib_supersample: int = CALIB_SUPERSAMPLE
    eclipse_from: float = 0.5
    clock_drift_ppm: float = 0.0
    board: str = "chessboard"
    lab_realism: str = "typical"
    lwir_agc: bool = False
    overwrite: bool = False
    cad: str | Path | None = None
    cad_units: str = "m"
    rig_body: str = "CameraRig"
    target_body: str = "Jason1"
    board_body: str = "CalibBoard"
    exposure_ms: float | None = None
    lwir_tau_ms: float | None = None
    range_scale: float | str = 1.0

    def lab_config(self) -> LabConfig:
        """The lab.yaml the capture is written with."""
        model = resolve_cad_path(self.cad or DEFAULT_CAD)
        return LabConfig(self.rig_body, self.target_body, self.board_body,
                         "agc8" if self.lwir_agc else "counts", 8 if self.lwir_agc else 14,
                         f"cad/{model.name}", self.cad_units)

    def blur_ms(self) -> tuple[float, float]:
        """(visible exposure, thermal time constant) in ms: as given, else the realism
        level's (none for a preset without motion blur, :class:`Preset`)."""
        level = realism_level(self.lab_realism)
        blurred = self.resolved_preset().motion_blur
        exposure, tau = (level.exposure_ms, level.lwir_tau_ms) if blurred else (0.0, 0.0)
        return (exposure if self.exposure_ms is None else self.exposure_ms,
                tau if self.lwir_tau_ms is None else self.lwir_tau_ms)

    def resolved_preset(self) -> Preset:
        if isinstance(self.preset, Preset):
            return self.preset
        if self.preset in PRESETS:
            return PRESETS[self.preset]
        raise LabError(f"--preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")

    def check(self) -> None:
        if abs(self.clock_drift_ppm) > 1000:
            raise LabError(f"--clock-drift is in ppm (parts per million) and at most 1000, "
                           f"got {self.clock_drift_ppm}")
        realism_level(self.lab_realism)
        if not 0.0 <= self.eclipse_from <= 1.0:
            raise LabError(f"--eclipse-from must be between 0 and 1, got {self.eclipse_from}")
        period_ms = 1000.0 / self.resolved_preset().rate_hz
        for flag, ms in zip(("--exposure-ms", "--lwir-tau-ms"), self.blur_ms(), strict=True):
            if not 0.0 <= ms <= period_ms / 2:
                raise LabError(f"{flag} must be 0 to half the frame period ({period_ms / 2:g} "
                               f"ms), got {ms:g}")
        names = [self.rig_body, self.target_body, self.board_body]
        if len(set(names)) < 3 or not all(n.strip() for n in names):
            raise LabError(f"--rig-body, --target-body and --board-body must be three "
                           f"different names, got {', '.join(map(repr, names))}")
        for flag, factor in (("--supersample", self.supersample),
                             ("--calib-supersample", self.calib_supersample)):
            if factor is not None and factor not in (1, 2, 3, 4):
                raise LabError(f"{flag} must be 1 to 4, got {factor}")


@dataclass
class CapturePlan:
    """One capture (``calib`` or a sequence), drawn and not yet written: frames.csv, the
    true poses of the object each camera sees (target or board), the lighting (None for the
    calibration capture), the frames to render, the Motive take and the motion's start
    (turntable angle at t = 0, approach azimuth; rad, the azimuth None for calib)."""

    name: str
    frames: pd.DataFrame
    truth_rgb: PoseTrack
    truth_lwir: PoseTrack
    sunlit: np.ndarray | None
    tasks: list[FrameTask]
    mocap_time: np.ndarray
    bodies: list[RigidBodyTrack]
    labelled: dict[str, np.ndarray]
    start_time: str
    start: tuple[float, float | None]
    T_bb_board: np.ndarray | None = None


@dataclass
class SynthPlan:
    """A whole simulated capture before anything is rendered or written."""

    options: SynthOptions
    preset: Preset
    rig: Rig
    board: BoardSpec
    lab: PhysicalLab
    captures: list[CapturePlan]
    range_scale: float


class SynthReport(StepReport):
    """dataset: the folder written; content: preset, seed, frame pairs per capture."""

    def summary(self) -> str:
        c = self.content
        return (f"wrote {self.dataset} (preset {c['preset']}, seed {c['seed']}, "
                f"{sum(c['frame_pairs'].values())} frame pairs); preview: "
                f"{self.dataset / 'reports' / 'synth_preview.png'}")


def synthesize(out: str | Path, options: SynthOptions | None = None, *,
               run: RunOptions | None = None) -> SynthReport:
    """Write a simulated capture to ``out/options.name``: plan every draw, write the tables
    (frames, truth, Motive takes, board, calibration), render the images.  An existing
    folder is replaced only once the new one is complete."""
    options, run = options or SynthOptions(), run or RunOptions()
    dataset = Path(out) / options.name
    if dataset.exists() and not options.overwrite:
        options.check()
        _refuse_processed(dataset, ["calib", *sequence_plan(options.resolved_preset())])
    plan = plan_synthesis(options)
    with atomic_dir(dataset) as tmp:
        _write_tables(tmp, plan)
        _render(tmp, plan, run)
        _preview(tmp, [c.name for c in plan.captures])
    preset = options.preset if isinstance(options.preset, str) else options.preset.name
    return SynthReport({"preset": preset, "seed": options.seed,
                        "frame_pairs": {c.name: len(c.frames) for c in plan.captures}},
                       dataset)


def _refuse_processed(dataset: Path, capture_names: list[str]) -> None:
    """Refuse to replace a folder holding anything a synth does not write: replacing it
    would delete a calibration, poses, masks or a lab's own data without a word."""
    if not dataset.is_dir():
        raise LabError(f"{dataset}: exists and is not a folder; choose another --out/--name")
    captures = set(capture_names)

    def synth_wrote(rel: Path) -> bool:
        top, parts = rel.parts[0], rel.parts
        if top in ("cad", "truth") or rel in (Path("reports", "synth_preview.png"),
                                               Path("lab.yaml")):
            return True
        if top not in captures or len(parts) < 2:
            return False
        return (parts[1] in ("frames.csv", "mocap.csv") and len(parts) == 2) or \
            (rel == Path("calib", "board.yaml")) or \
            (parts[1] in ("rgb", "lwir") and len(parts) == 3 and rel.suffix == ".png")

    other = sorted(str(p.relative_to(dataset)) for p in dataset.rglob("*")
                   if p.is_file() and not synth_wrote(p.relative_to(dataset)))
    if other:
        raise LabError(f"{dataset}: holds {len(other)} file(s) a synth did not write (first "
                       f"{other[0]}); replacing it would delete them: choose another "
                       "--out/--name, or pass --overwrite")


def plan_synthesis(options: SynthOptions) -> SynthPlan:
    """Draw the rig, the motion of every capture and its motion capture from the seed."""
    options.check()
    P = options.resolved_preset()
    rng = np.random.default_rng(options.seed)
    rig = draw_rig(P, rng)
    rig.time_drift = options.clock_drift_ppm * 1e-6
    board = BoardSpec.default(options.board)
    # The rig during the calibration capture; rigid bodies are created there (axes = world).
    T_M_cam_calib = geo.invert_transform(geo.look_at([0.4, 1.3, 3.2], [0.4, 1.3, 0.0],
                                                     up=(0.0, 1.0, 0.0)))
    rig_markers_M = geo.transform_points(T_M_cam_calib, rig.rig_markers_cam)
    rig.T_rig_cam = geo.invert_transform(body_frame(rig_markers_M)) @ T_M_cam_calib
    cad = _mockup_cad(options)
    lab = draw_physical_lab(realism_level(options.lab_realism), cad, board.markers(),
                            options.seed)
    spin_create = rng.uniform(0, 2 * np.pi)
    T_M_cad_create = T_M_cad(np.array([0.0]), spin_create, lab.cad_base)[0]
    # Motive creates the rigid body from the markers where they really are.
    rig.T_body_cad = geo.invert_transform(body_frame(
        geo.transform_points(T_M_cad_create, lab.cad_markers))) @ T_M_cad_create
    k = range_scale(options.range_scale, cad)
    sequences = sequence_plan(P, k)
    view = (target_aim(cad.bounds), RIG_RISE * k)
    planned: dict[str, CapturePlan] = {}
    for cap_i, cap in enumerate(["calib", *sequences]):
        sequence = sequences.get(cap)
        start = None
        if sequence is not None and sequence.phase_of is not None:
            spin0, azimuth = planned[sequence.phase_of].start
            start = (spin0 + np.radians(sequence.phase_deg), azimuth)
        planned[cap] = _plan_capture(options, P, rig, board, lab, T_M_cam_calib, cap_i, cap,
                                      sequence, view, start)
    return SynthPlan(options, P, rig, board, lab, list(planned.values()), k)


def _mockup_cad(options: SynthOptions) -> CadModel:
    """The nominal model of the mock-up; a lab's own model needs its markers."""
    cad = load_cad(options.cad or DEFAULT_CAD, options.cad_units)
    if len(cad.markers) < 3:
        raise LabError(f"{cad.path.parent / 'markers.json'}: synth needs at least 3 of the "
                       f"mock-up's mocap markers in the CAD frame ({len(cad.markers)} found; "
                       "{'markers': {name: [x, y, z]}} beside the OBJ)")
    return cad


def range_scale(value: float | str, cad: CadModel) -> float:
    """The factor on City's sequence ranges: ``value``, or for 'auto' the model's size
    (bounding-box diagonal) over Jason-1's, so that it fills the images as Jason-1 does,
    held to what the room fits (with a warning)."""
    room = (f"the simulated lab fits range scales {MIN_RANGE_SCALE:g} to "
            f"{MAX_RANGE_SCALE:g} (City's 1.1-3.8 m times the scale; above 1 the room grows "
            "with it)")
    if value == "auto":
        jason = load_cad(DEFAULT_CAD).bounds
        size = float(np.linalg.norm(np.ptp(cad.bounds, 0)) / np.linalg.norm(np.ptp(jason, 0)))
        value = float(np.clip(size, MIN_RANGE_SCALE, MAX_RANGE_SCALE))
        if value != size:
            log.warning("--range-scale auto: the model is %.3g times Jason-1's size, but %s: "
                        "using %g, so it fills the images %s than Jason-1 does", size, room,
                        value, "more" if size > 1 else "less")
        return value
    if not MIN_RANGE_SCALE <= float(value) <= MAX_RANGE_SCALE:
        raise LabError(f"--range-scale {value}: {room}")
    return float(value)


def room_scale(range_scale: float) -> float:
    """How many times City's 8 m room the lab is: 1 up to range scale 1 (the walls stay 4
    m from the turntable, as in City's captures), then the range scale (the walls stay
    1.05 times the farthest sequence's range away, as in City's)."""
    return max(1.0, float(range_scale))


def _capture_motion(cap: str, sequence: SequencePlan | None, crng, rig: Rig,
                    board: BoardSpec, T_M_cam_calib: np.ndarray,
                    view: tuple[np.ndarray, float], azimuth: float | None):
    """(visible camera pose at times t, board pose at times t or None, approach azimuth rad
    or None), the poses (N, 4, 4) in the M frame, of one capture; draws the capture's motion
    parameters from ``crng`` (the azimuth replaced by ``azimuth`` where given).  view: the
    point the rig looks at (M frame, m) and its rise above it (m)."""
    if cap == "calib":
        board_seed = crng.integers(1 << 31)

        def cam_at(t):
            return np.broadcast_to(T_M_cam_calib, (len(t), 4, 4)).copy()

        def board_at(t):
            return board_motion(t, T_M_cam_calib, board, rig.rgb,
                                np.random.default_rng(board_seed))
        return cam_at, board_at, None
    az = crng.uniform(-0.4, 0.4) if azimuth is None else azimuth

    def cam_approach(t):
        return T_M_cam_approach(np.asarray(t) - 1.0, sequence.d0, sequence.d1,
                                sequence.duration, az, *view)
    return cam_approach, None, az


def _plan_capture(options: SynthOptions, P: Preset, rig: Rig, board: BoardSpec,
                  lab: PhysicalLab, T_M_cam_calib: np.ndarray, cap_i: int, cap: str,
                  sequence: SequencePlan | None, view: tuple[np.ndarray, float],
                  start: tuple[float, float] | None = None) -> CapturePlan:
    """One capture's exposures, true poses, frames to render and motion capture.  start:
    (turntable angle at t = 0, approach azimuth), rad, in place of the capture's own draws."""
    crng = np.random.default_rng([options.seed, 1000 + cap_i])
    is_calib = cap == "calib"
    duration = P.calib_seconds if is_calib else sequence.duration
    n = max(int(round(duration * P.rate_hz)), 2)
    t_rgb, t_lwir = exposure_times(n, P.rate_hz, rig, crng, t0=1.0)
    spin0 = crng.uniform(0, 2 * np.pi) if start is None else start[0]
    cam_at, board_at, azimuth = _capture_motion(cap, sequence, crng, rig, board,
                                                T_M_cam_calib, view,
                                                None if start is None else start[1])
    obj = "board" if is_calib else "target"

    def seen_at(t, T_cam_rgb):
        """(T_cam_room, T_cam_object), (N, 4, 4) each, of a camera at times t."""
        T_cam_M = T_cam_rgb @ geo.invert_transform(cam_at(t))
        return T_cam_M, T_cam_M @ (board_at(t) if is_calib else
                                   T_M_cad(t, spin0, lab.cad_base))

    def blur(t, T_cam_rgb, samples):
        """Per frame, (weight, poses) of each instant of the exposure (None: no blur)."""
        offsets, weights = samples
        if not len(offsets):
            return [None] * n
        seen = [seen_at(t + dt, T_cam_rgb) for dt in offsets]
        return [[(float(w), {"room": room[i], obj: o[i]}) for w, (room, o) in
                 zip(weights, seen, strict=True)] for i in range(n)]

    T_rgb_M, obj_rgb = seen_at(t_rgb, np.eye(4))
    T_lwir_M, obj_lwir = seen_at(t_lwir, rig.T_lwir_rgb)
    exposure_ms, lwir_tau_ms = options.blur_ms()
    rgb_blur = blur(t_rgb, np.eye(4), shutter_samples(exposure_ms / 1000))
    lwir_blur = blur(t_lwir, rig.T_lwir_rgb, bolometer_samples(lwir_tau_ms / 1000))
    frames = pd.DataFrame({"frame": np.arange(n), "t_rgb": t_rgb, "t_lwir": t_lwir,
                           "rgb_file": [f"rgb/{i:06d}.png" for i in range(n)],
                           "lwir_file": [f"lwir/{i:06d}.png" for i in range(n)]})
    sunlit = None if is_calib else lighting_schedule(n, options.eclipse_from)
    tasks = [FrameTask(cap, i, float(t_rgb[i]), sunlight=True if is_calib else bool(sunlit[i]),
                       T_rgb_room=T_rgb_M[i], T_lwir_room=T_lwir_M[i],
                       T_rgb_target=None if is_calib else obj_rgb[i],
                       T_lwir_target=None if is_calib else obj_lwir[i],
                       T_rgb_board=obj_rgb[i] if is_calib else None,
                       T_lwir_board=obj_lwir[i] if is_calib else None,
                       rgb_blur=rgb_blur[i], lwir_blur=lwir_blur[i]) for i in range(n)]
    tau, bodies, labelled, T_bb_board = _plan_mocap(options, P, rig, lab, cap_i, cap,
                                                    t_rgb, spin0, cam_at, board_at)
    ones = np.ones(n, bool)
    return CapturePlan(cap, frames, PoseTrack(np.arange(n), t_rgb, obj_rgb, ones),
                       PoseTrack(np.arange(n), t_lwir, obj_lwir, ones), sunlit, tasks, tau,
                       bodies, labelled, f"2026-03-{12 + cap_i:02d} 02.15.40.000 PM",
                       (spin0, azimuth), T_bb_board)


def _plan_mocap(options: SynthOptions, P: Preset, rig: Rig, lab: PhysicalLab, cap_i: int,
                cap: str, t_rgb: np.ndarray, spin0: float, cam_at, board_at):
    """The capture's Motive take on its own clock, tau = (1 + drift) t + offset, covering
    the frames: (tau (M,) s, rigid bodies, labelled markers and ghosts, T_bb_board (4, 4)
    of the calibration board's rigid body or None)."""
    tau = np.arange(0.0, (1 + rig.time_drift) * t_rgb[-1] + rig.time_offset + 1.0,
                    1.0 / P.mocap_hz)
    t_true = (tau - rig.time_offset) / (1 + rig.time_drift)
    mrng = np.random.default_rng([options.seed, 2000 + cap_i])
    # Glitches and ghosts from their own generators: 'ideal' draws nothing from them.
    grng = np.random.default_rng([options.seed, 4100 + cap_i])
    level = lab.level
    n = len(tau)

    def body(name, markers, names, T_M_body, long_gap):
        occluded = _occlusions(n, P.mocap_hz, mrng, long_gap=long_gap)
        glitch = glitch_samples(n, P.mocap_hz, level.glitches_per_min, grng)
        return _rigid_body_from_markers(name, markers, names, T_M_body, occluded, mrng,
                                        level.marker_jitter_m, glitch, grng)

    rig_names = [f"Marker{i + 1}" for i in range(len(rig.rig_markers_cam))]
    rig_track, labelled = body(
        options.rig_body, geo.transform_points(rig.T_rig_cam, rig.rig_markers_cam), rig_names,
        cam_at(t_true) @ geo.invert_transform(rig.T_rig_cam), False)
    T_bb_board = None
    if cap == "calib":
        T_M_board = board_at(t_true)
        T_bb_board = geo.invert_transform(body_frame(
            geo.transform_points(T_M_board[0], lab.board_markers))) @ T_M_board[0]
        track, target = body(
            options.board_body, geo.transform_points(T_bb_board, lab.board_markers),
            [f"Marker{i + 1}" for i in range(4)], T_M_board @ geo.invert_transform(T_bb_board),
            False)
    else:
        T_M_body = T_M_cad(t_true, spin0, lab.cad_base) @ geo.invert_transform(rig.T_body_cad)
        track, target = body(
            options.target_body, geo.transform_points(rig.T_body_cad, lab.cad_markers),
            lab.mockup.marker_names, T_M_body, True)
    real = np.stack([v for v in {**labelled, **target}.values()], axis=1)
    ghosts = ghost_markers(real, P.mocap_hz, level.ghosts_per_min, grng)
    return tau, [rig_track, track], {**labelled, **target, **ghosts}, T_bb_board


def _write_tables(root: Path, plan: SynthPlan) -> None:
    """Everything but the images: cad/, per capture frames.csv, mocap.csv and truth/, the
    calibration board's board.yaml and the true calib.yaml."""
    options = plan.options
    if options.cad is None:
        shutil.copytree(shipped_cad_dir(), root / "cad")
    else:
        copy_cad(resolve_cad_path(options.cad), root / "cad")
    write_text(root / "lab.yaml", options.lab_config().to_yaml())
    for c in plan.captures:
        for mod in ("rgb", "lwir"):
            (root / c.name / mod).mkdir(parents=True)
        truth_dir = root / "truth" / c.name
        truth_dir.mkdir(parents=True)
        write_frames(root / c.name / "frames.csv", c.frames)
        write_poses(truth_dir / "poses.csv", c.truth_rgb)
        write_poses(truth_dir / "poses_lwir.csv", c.truth_lwir)
        if c.sunlit is not None:
            (truth_dir / "mask").mkdir()
            (truth_dir / "depth").mkdir()
            (truth_dir / "lighting.csv").write_text("frame,sunlight\n" + "".join(
                f"{i},{int(v)}\n" for i, v in enumerate(c.sunlit)))
        write_motive_csv(root / c.name / "mocap.csv", c.mocap_time, c.bodies, c.labelled,
                         plan.preset.mocap_hz, take_name=f"Take {plan.options.name} {c.name}",
                         start_time=c.start_time)
    board, rig = plan.board, plan.rig
    from calib.targets import board_yaml

    markers = {f"Marker{i + 1}": [round(float(v), 6) for v in m]
               for i, m in enumerate(board.markers())}
    (root / "calib" / "board.yaml").write_text(board_yaml(board.target(), options.board_body,
                                                          markers))
    T_lwir_rgb = rig.T_lwir_rgb
    calib_plan = next(c for c in plan.captures if c.name == "calib")
    write_json(root / "truth" / "lab.json",
               {**plan.lab.truth(plan.lab.mockup.marker_names),
                "T_bb_board": calib_plan.T_bb_board.tolist(),
                "T_body_cad": rig.T_body_cad.tolist(), "range_scale": plan.range_scale,
                **dict(zip(("exposure_ms", "lwir_tau_ms"), options.blur_ms(), strict=True))})
    write_calib(root / "truth" / "calib.yaml",
                RigCalibration(rig.rgb, rig.lwir, T_lwir_rgb[:3, :3], T_lwir_rgb[:3, 3],
                               time_offset=rig.time_offset, time_drift=rig.time_drift,
                               T_rig_cam=rig.T_rig_cam, T_body_cad=rig.T_body_cad,
                               lwir_lag=rig.lwir_lag))


def _render(root: Path, plan: SynthPlan, run: RunOptions) -> None:
    """Every frame pair (and the truth masks and depth) in a process pool."""
    options, rig = plan.options, plan.rig
    sensor = ThermalSensor()
    frng = np.random.default_rng([options.seed, 3000])
    supersample = plan.preset.supersample if options.supersample is None \
        else options.supersample
    config = {"seed": options.seed, "root": str(root), "rgb": rig.rgb, "lwir": rig.lwir,
              "supersample": {"calib": options.calib_supersample, "sequences": supersample},
              "board": plan.board, "sensor": sensor, "mockup": plan.lab.mockup,
              "room_scale": room_scale(plan.range_scale),
              "realism": plan.lab.level, "lwir_agc": options.lwir_agc,
              "capture_ids": {c.name: i for i, c in enumerate(plan.captures)},
              "fpn": (frng.normal(0, sensor.fpn_col, rig.lwir.width),
                      frng.normal(0, sensor.fpn_row, rig.lwir.height))}
    tasks = [task for c in plan.captures for task in c.tasks]
    run_frames(_init_worker, _render_frame, tasks, config, run.workers, "synth", "pair",
               run.progress, close=_close_worker)


def _preview(root: Path, captures: list[str]) -> None:
    """reports/synth_preview.png: visible and thermal frames of each capture, side by side."""
    tiles = []
    for cap in captures:
        frames = sorted((root / cap / "rgb").glob("*.png"))
        pick = [frames[0], frames[len(frames) * 3 // 4]]
        for f in pick:
            rgb = read_image(f, cv2.IMREAD_COLOR)
            lw = read_image(root / cap / "lwir" / f.name).astype(np.float32)
            lo, hi = np.percentile(lw, [1, 99.5])
            lw8 = np.clip((lw - lo) / max(hi - lo, 1) * 255, 0, 255).astype(np.uint8)
            lw8 = cv2.resize(cv2.applyColorMap(lw8, cv2.COLORMAP_INFERNO),
                             (rgb.shape[1], rgb.shape[0]))
            tile = np.hstack([rgb, lw8])
            cv2.putText(tile, f"{cap}/{f.stem}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                        (0, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
    rows = [np.hstack(tiles[i:i + 2]) for i in range(0, len(tiles), 2)]
    sheet = np.vstack(rows)
    scale = min(1.0, 1600 / sheet.shape[1])
    sheet = cv2.resize(sheet, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    write_image(root / "reports" / "synth_preview.png", sheet)
