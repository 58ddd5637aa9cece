"""``labkit import``: a laboratory's own recording into the dataset layout (docs/real_lab.md).

One call imports one sequence (or the calibration capture, ``calib``): the visible and the
thermal stream are paired by time, every frame is decoded once (so a corrupt file is named
here, not three steps later) and written as the layout's PNG (the thermal always 16-bit
grey), the Motive take is checked for the lab's rigid bodies and copied as ``mocap.csv``,
and ``lab.yaml`` records the lab's names and thermal unit.  The sequence folder is written
under a temporary name and renamed whole.
"""

from __future__ import annotations

import logging
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from labkit.capture.streams import (
    Frame,
    bag_stream,
    check_thermal_source,
    stream_from,
    thermal_to_layout,
)
from labkit.core.cad import copy_cad
from labkit.core.dataset import THERMAL_UNITS, LabConfig, read_lab, write_frames
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_dir, dataset_lock, write_image, write_json, write_text
from labkit.core.options import RunOptions, StepReport
from labkit.core.timing import pair_streams
from labkit.mocap.motive import read_motive_csv

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImportOptions:
    """max_pair_dt (s): the largest visible-thermal time difference of a pair (None: half
    the visible frame period); lab: the lab's rigid-body names and thermal unit (lab.yaml);
    target: the calibration target spec (``chessboard:9x6:0.03``), for the calib capture;
    board_markers: a YAML/JSON file of the board's mocap markers in the board frame
    ({name: [x, y, z]}, metres); cad: the target's OBJ, copied into DATASET/cad/ with its MTL,
    keypoints.json and markers.json and recorded in lab.yaml."""

    max_pair_dt: float | None = None
    lab: LabConfig = LabConfig()
    target: str | None = None
    board_markers: str | Path | None = None
    cad: str | Path | None = None


class ImportReport(StepReport):
    """The sequence imported: frames paired, visible and thermal frames left unpaired (and
    which), the pairing tolerance, the streams' rates."""

    def summary(self) -> str:
        c = self.content
        return (f"{c['sequence']}: {c['pairs']} frame pairs ({c['rgb_rate_hz']:.2f} Hz visible, "
                f"{c['lwir_rate_hz']:.2f} Hz thermal, pairs within {1000 * c['max_pair_dt_s']:.1f}"
                f" ms); unpaired: {len(c['unpaired_rgb'])} visible, "
                f"{len(c['unpaired_lwir'])} thermal -> {self.dataset / c['sequence']}")


def import_sequence(dataset: str | Path, name: str, rgb: list[Frame], lwir: list[Frame],
                    mocap: str | Path, *, options: ImportOptions | None = None,
                    run: RunOptions | None = None) -> ImportReport:
    """Write ``dataset/name`` from two streams and a Motive take (see the module's doc)."""
    options, run = options or ImportOptions(), run or RunOptions()
    dataset = Path(dataset)
    lab = _check_lab(dataset, options.lab, options.cad)
    take = read_motive_csv(mocap)
    needed = [options.lab.rig_body, options.lab.board_body if name == "calib" else
              options.lab.target_body]
    for body in needed:
        take.rigid_body(body)  # refuses, naming the export and its rigid bodies
    t_rgb, t_lwir = np.array([f.t for f in rgb]), np.array([f.t for f in lwir])
    pairing = pair_streams(t_rgb, t_lwir, options.max_pair_dt)
    rows = pairing.paired
    if len(rows) < 2:
        raise LabError(f"{_source(rgb)} and {_source(lwir)}: only {len(rows)} "
                       f"visible frame(s) have a thermal frame within "
                       f"{1000 * pairing.max_dt:.1f} ms: are the streams from the same "
                       "recording, on the same clock? (or raise --max-pair-dt)")
    if lwir[0].source is None:
        check_thermal_source(lwir[0].path, lab.thermal_unit)
    if lab.thermal_unit == "agc8":
        log.warning("%s: 8-bit automatic-gain thermal frames: radiometry is lost (the gain "
                    "changes from frame to frame); stored as 16-bit PNG of their 0-255 values",
                    _source(lwir))
    board = _board_yaml(options) if name == "calib" else None
    dataset.mkdir(parents=True, exist_ok=True)
    with dataset_lock(dataset, "import"), atomic_dir(dataset / name) as tmp:
        for sub in ("rgb", "lwir"):
            (tmp / sub).mkdir()
        jobs = [(k, rgb[i], lwir[pairing.match[i]]) for k, i in enumerate(rows)]
        with ThreadPoolExecutor(run.workers or 2) as pool:
            list(pool.map(lambda job: _write_pair(tmp, *job, options.lab.thermal_unit), jobs))
        frames = pd.DataFrame({"frame": np.arange(len(rows)), "t_rgb": t_rgb[rows],
                               "t_lwir": t_lwir[pairing.match[rows]],
                               "rgb_file": [f"rgb/{k:06d}.png" for k in range(len(rows))],
                               "lwir_file": [f"lwir/{k:06d}.png" for k in range(len(rows))]})
        write_frames(tmp / "frames.csv", frames)
        shutil.copyfile(mocap, tmp / "mocap.csv")
        if board is not None:
            write_text(tmp / "board.yaml", board)
        report = {"sequence": name, "pairs": int(len(rows)),
                  "max_pair_dt_s": pairing.max_dt,
                  "rgb_rate_hz": _rate(t_rgb), "lwir_rate_hz": _rate(t_lwir),
                  "unpaired_rgb": [rgb[i].path.name for i in np.flatnonzero(pairing.match < 0)],
                  "unpaired_lwir": [lwir[k].path.name for k in pairing.unpaired_b],
                  "thermal_unit": options.lab.thermal_unit}
        write_json(tmp / "import_report.json", report)
    if options.cad is not None:
        copy_cad(Path(options.cad), dataset / "cad")
    write_text(dataset / "lab.yaml", lab.to_yaml())
    return ImportReport(report, dataset)


def _source(stream: list[Frame]) -> str:
    """The folder or video, or the bag and topic, a stream comes from."""
    return getattr(stream[0].source, "origin", None) or str(stream[0].path.parent)


def _check_lab(dataset: Path, lab: LabConfig, cad) -> LabConfig:
    """The lab.yaml to write.  A dataset has one: a later import must name the same bodies
    and thermal unit; the model is the one given now, else the one recorded."""
    if lab.thermal_unit not in THERMAL_UNITS:
        raise LabError(f"--thermal-unit must be one of {', '.join(THERMAL_UNITS)}")
    if cad is not None:
        if not Path(cad).is_file():
            raise LabError(f"{cad}: no such CAD file")
        lab = replace(lab, cad=f"cad/{Path(cad).name}")
    if (dataset / "lab.yaml").is_file():
        have = read_lab(dataset)
        if cad is None:
            lab = replace(lab, cad=have.cad, cad_units=have.cad_units)
        if replace(have, cad=lab.cad, cad_units=lab.cad_units) != lab:
            raise LabError(f"{dataset / 'lab.yaml'}: this dataset was imported with {have}; "
                           f"this import says {lab}: a dataset keeps one lab's names and "
                           "thermal unit")
    return lab


def _rate(t: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t))) if len(t) > 1 else float("nan")


def _write_pair(folder: Path, k: int, rgb: Frame, lwir: Frame, unit: str) -> None:
    """Frame k: the visible image as 8-bit PNG, the thermal as 16-bit grey PNG.  A PNG file
    already in the layout's form is copied byte for byte (it was decoded to check it)."""
    image = rgb.read()
    if image.dtype != np.uint8:
        raise LabError(f"{rgb.path}: the visible frame is {image.dtype}; 8-bit images "
                       "expected")
    name = f"{k:06d}.png"
    if rgb.source is None and rgb.path.suffix.lower() == ".png":
        shutil.copyfile(rgb.path, folder / "rgb" / name)
    else:
        write_image(folder / "rgb" / name, image, atomic=False)
    raw = lwir.read()
    thermal = thermal_to_layout(raw, lwir.path, unit)
    if thermal is raw and lwir.source is None and lwir.path.suffix.lower() == ".png":
        shutil.copyfile(lwir.path, folder / "lwir" / name)
    else:
        write_image(folder / "lwir" / name, thermal, atomic=False)


def _board_yaml(options: ImportOptions) -> str:
    """board.yaml of the calibration capture, from --target and --board-markers."""
    from calib.targets import board_yaml, parse_target

    if options.target is None:
        raise LabError("--calib needs --target (e.g. chessboard:9x6:0.03, metres)")
    target = parse_target(options.target)
    markers = None
    if options.board_markers is not None:
        path = Path(options.board_markers)
        try:
            markers = yaml.safe_load(path.read_text())
            markers = {str(k): [float(v) for v in xyz] for k, xyz in markers.items()}
        except (OSError, yaml.YAMLError, AttributeError, TypeError, ValueError) as e:
            raise LabError(f"{path}: expected {{marker name: [x, y, z]}} in metres, board "
                           f"frame ({type(e).__name__})") from None
        if len(markers) < 3 or any(len(v) != 3 for v in markers.values()):
            raise LabError(f"{path}: at least 3 markers of 3 coordinates each are needed")
    else:
        log.warning("no --board-markers: `labkit ingest` needs the board's marker positions "
                    "in calib/board.yaml (markers: {name: [x, y, z]}) to tie it to the mocap")
    return board_yaml(target, options.lab.board_body, markers)


def import_lab_folders(dataset: str | Path, name: str, rgb_dir: str | Path,
                       lwir_dir: str | Path, mocap: str | Path, *, time_unit: str = "s",
                       time_pattern: str | None = None, rgb_times: str | None = None,
                       lwir_times: str | None = None, options: ImportOptions | None = None,
                       run: RunOptions | None = None) -> ImportReport:
    """:func:`import_sequence` from two image folders or video files (times from the file
    names, the videos' timestamps, or a timestamps CSV per stream)."""
    rgb = stream_from(rgb_dir, time_unit, time_pattern, rgb_times)
    lwir = stream_from(lwir_dir, time_unit, time_pattern, lwir_times)
    return import_sequence(dataset, name, rgb, lwir, mocap, options=options, run=run)


def import_bag(dataset: str | Path, name: str, bag: str | Path, rgb_topic: str,
               lwir_topic: str, mocap: str | Path, *, options: ImportOptions | None = None,
               run: RunOptions | None = None) -> ImportReport:
    """:func:`import_sequence` from two image topics of a ROS1 or ROS2 bag (header
    stamps)."""
    from labkit.capture.bags import BagReader

    if rgb_topic == lwir_topic:
        raise LabError(f"--rgb-topic and --lwir-topic are both {rgb_topic}")
    reader = BagReader(bag, [rgb_topic, lwir_topic])
    stamps = reader.stamps()
    try:
        return import_sequence(dataset, name, bag_stream(reader, rgb_topic, stamps[rgb_topic]),
                               bag_stream(reader, lwir_topic, stamps[lwir_topic]), mocap,
                               options=options, run=run)
    finally:
        reader.close()
