"""``labkit validate``: check a whole dataset before spending hours on it.

For the calibration capture and every sequence: frames.csv reads, every listed image exists
and decodes, image sizes agree with each other and with calib.yaml (when there is one), the
thermal frames are 16-bit grey, times increase, the streams' rates and the visible-thermal
gaps, and the Motive take holds the rigid bodies the tools need and spans the frames (on
calib.yaml's time offset when ingest has found it).  Problems are collected, not stopped
at: the report lists every one, naming the file and what to do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labkit.core.dataset import read_calib, read_frames, read_lab, sequences
from labkit.core.errors import LabError
from labkit.core.fileio import read_image
from labkit.core.options import StepReport
from labkit.mocap.motive import read_motive_csv


class ValidationReport(StepReport):
    """Per capture: frames, rates, pairing gaps, mocap span, problems; ``ok`` when none."""

    @property
    def ok(self) -> bool:
        return not any(r["problems"] for r in self.content.values())

    def summary(self) -> str:
        lines = ["| capture | frames | visible Hz | thermal Hz | pair gap max (ms) | mocap "
                 "covers | problems |", "|---|---|---|---|---|---|---|"]
        for name, r in self.content.items():
            lines.append(f"| {name} | {r['frames']} | {_fmt(r['rgb_rate_hz'])} | "
                         f"{_fmt(r['lwir_rate_hz'])} | {_fmt(r['pair_gap_ms_max'])} | "
                         f"{r['mocap_covers']} | {len(r['problems'])} |")
        for name, r in self.content.items():
            lines += [f"{name}: {p}" for p in r["problems"]]
        return "\n".join(lines)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def validate_dataset(dataset: str | Path, *, decode: bool = True) -> ValidationReport:
    """Check every capture of ``dataset`` (see the module's doc); decode: open every image
    (False: only check that the files exist)."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise LabError(f"{dataset}: no such dataset folder")
    lab = read_lab(dataset)
    calib = None
    if (dataset / "calib.yaml").is_file():
        calib = read_calib(dataset / "calib.yaml")
    names = (["calib"] if (dataset / "calib" / "frames.csv").is_file() else []) + \
        sequences(dataset)
    if not names:
        raise LabError(f"{dataset}: no calibration capture or sequence (folders with a "
                       "frames.csv); run `labkit import`")
    bodies = {"calib": [lab.rig_body, lab.board_body]}
    report = {}
    for name in names:
        needed = bodies.get(name, [lab.rig_body, lab.target_body])
        report[name] = _check_capture(dataset / name, calib, needed, decode)
    return ValidationReport(report, dataset)


def _check_capture(folder: Path, calib, bodies: list[str], decode: bool) -> dict:
    problems: list[str] = []
    row = {"frames": 0, "rgb_rate_hz": None, "lwir_rate_hz": None, "pair_gap_ms_max": None,
           "mocap_covers": "n/a", "problems": problems}
    try:
        frames = read_frames(folder / "frames.csv")
    except LabError as e:
        problems.append(str(e))
        return row
    row["frames"] = len(frames)
    t_rgb, t_lwir = frames.t_rgb.to_numpy(), frames.t_lwir.to_numpy()
    if len(frames) > 1:
        row["rgb_rate_hz"] = float(1 / np.median(np.diff(t_rgb)))
        row["lwir_rate_hz"] = float(1 / np.median(np.diff(t_lwir)))
        row["pair_gap_ms_max"] = float(1000 * np.abs(t_lwir - t_rgb).max())
    problems += _check_images(folder, frames, calib, decode)
    problems += _check_mocap(folder, t_rgb, calib, bodies, row)
    return row


def _check_images(folder: Path, frames, calib, decode: bool) -> list[str]:
    problems = []
    for mod in ("rgb", "lwir"):
        sizes = {}
        for rel in frames[f"{mod}_file"]:
            path = folder / str(rel)
            if not path.is_file():
                problems.append(f"{path}: listed in frames.csv but missing")
                continue
            if not decode:
                continue
            try:
                img = read_image(path)
            except LabError as e:
                problems.append(str(e))
                continue
            if mod == "lwir" and (img.ndim != 2 or img.dtype != np.uint16):
                problems.append(f"{path}: thermal frame is {img.dtype} with "
                                f"{1 if img.ndim == 2 else img.shape[2]} channel(s); the layout "
                                "needs 16-bit grey (re-run `labkit import`)")
            sizes.setdefault((img.shape[1], img.shape[0]), path)
        if len(sizes) > 1:
            (a, pa), (b, pb) = list(sizes.items())[:2]
            problems.append(f"{folder / mod}: frames of different sizes ({pa.name} is "
                            f"{a[0]}x{a[1]}, {pb.name} {b[0]}x{b[1]})")
        if calib is not None and sizes:
            cam = calib.camera(mod)
            size = next(iter(sizes))
            if size != cam.size:
                problems.append(f"{folder / mod}: frames are {size[0]}x{size[1]}, calib.yaml's "
                                f"{mod} camera is {cam.width}x{cam.height} (recalibrate, or "
                                "check the streams)")
    return problems


def _check_mocap(folder: Path, t_rgb: np.ndarray, calib, bodies: list[str], row: dict
                 ) -> list[str]:
    path = folder / "mocap.csv"
    if not path.is_file():
        return [f"{path}: missing (the Motive export of this capture)"]
    try:
        take = read_motive_csv(path)
    except LabError as e:
        return [str(e)]
    problems = []
    for body in bodies:
        if body not in take.rigid_bodies:
            have = ", ".join(take.rigid_bodies) or "none"
            problems.append(f"{path}: no rigid body {body!r} (it has {have}); set the lab's "
                            "names in lab.yaml or with `labkit import --rig-body/--target-body`")
    if calib is not None and calib.time_offset is not None and len(t_rgb):
        tq = (1 + (calib.time_drift or 0.0)) * t_rgb + calib.time_offset
        inside = (tq >= take.time.min()) & (tq <= take.time.max())
        row["mocap_covers"] = f"{100 * inside.mean():.0f}%"
        if not inside.all():
            problems.append(f"{path}: covers {take.time.min():.2f}-{take.time.max():.2f} s, the "
                            f"frames need {tq.min():.2f}-{tq.max():.2f} s (mocap clock): "
                            f"{(~inside).sum()} frames are outside")
    return problems
