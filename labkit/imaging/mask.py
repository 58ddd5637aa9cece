"""``labkit mask``: remove the laboratory, keep the spacecraft.

The CAD model is rendered at each frame's ground-truth pose (SS/poses.csv, or with --refine
the poses refined against the images, SS/poses_refined.csv) into the visible camera with its
exact distortion.  The mask is applied to the visible image and to the
aligned thermal image (SS/lwir_aligned/, from ``labkit align``); the background becomes deep
space: black in the visible and, in the thermal, the coldest level the capture's thermal
camera recorded (:func:`cold_space_level`, in the dataset's thermal unit; recorded in
SS/masked/background.json).  These are ChiNet's inputs.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from labkit.core.dataset import (
    PoseTrack,
    read_calib,
    read_frames,
    read_poses,
    sequences,
    thermal_name,
    write_poses,
)
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_dir, dataset_lock, read_image, write_image, write_json
from labkit.core.image import to_uint8
from labkit.core.options import CadSpec, RunOptions, StepReport
from labkit.core.parallel import FramePool

COLD_FRAMES = 8  # aligned thermal frames per sequence that the cold-space level is read from
COLD_PERCENTILE = 0.1  # of a frame's pixels: below it, dead pixels and hot-pixel noise


def cold_space_level(dataset: str | Path) -> int:
    """The masked thermal background: the coldest reading of the capture's thermal camera,
    the lowest over COLD_FRAMES aligned frames of every sequence of the dataset (all of them,
    so masking a subset gives the same level) of each frame's COLD_PERCENTILE percentile of
    non-zero pixels (0 is where the thermal camera does not cover the visible view).  Deep
    space is colder than anything in the lab, and this keeps it in the camera's own range
    and unit instead of at 0 counts (or 0 K in centikelvin).  0 when nothing is aligned."""
    dataset = Path(dataset)
    levels = []
    for s in sequences(dataset):
        files = sorted((dataset / s / "lwir_aligned").glob("*.png"))
        for i in np.linspace(0, len(files) - 1, min(COLD_FRAMES, len(files))).round():
            img = read_image(files[int(i)])
            warm = img[img > 0]
            if warm.size:
                levels.append(np.percentile(warm, COLD_PERCENTILE))
    return int(np.floor(min(levels))) if levels else 0

_W: dict = {}


def _init(cfg: dict) -> None:
    from labkit.render import Renderer

    r = Renderer(cfg["rgb"])
    r.add_object("target", cfg["cad"].load())
    _W.update(cfg=cfg, renderer=r)


def _close() -> None:
    _W.pop("renderer").close()


def _mask_frame(task: dict) -> dict:
    cfg = _W["cfg"]
    rgb = read_image(task["rgb"], cv2.IMREAD_COLOR)
    lwir = read_image(task["lwir"])
    size = (cfg["rgb"].height, cfg["rgb"].width)
    for img, path in ((rgb, task["rgb"]), (lwir, task["lwir"])):
        if img.shape[:2] != size:
            raise LabError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, the visible "
                              f"camera in calib.yaml is {size[1]}x{size[0]}")
    mask = _W["renderer"].render({"target": task["T"]}).mask
    if cfg["dilate"] > 0:
        k = 2 * cfg["dilate"] + 1
        mask = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    out = Path(task["out"])
    write_image(Path(task["mask_out"]) / task["name"], mask.astype(np.uint8) * 255,
                atomic=False)
    write_image(out / "rgb" / task["name"], np.where(mask[..., None], rgb, 0).astype(np.uint8),
                atomic=False)
    write_image(out / "lwir" / thermal_name(task["name"]),
                np.where(mask, lwir, cfg["cold"]).astype(np.uint16), atomic=False)
    return {"frame": task["frame"], "pixels": int(mask.sum()),
            "preview": (rgb, mask, lwir) if task["preview"] else None}


def _csv_text(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def contact_sheet(rgb: np.ndarray, mask: np.ndarray, lwir: np.ndarray) -> np.ndarray:
    """Raw visible | mask overlay | masked visible | masked thermal (the target's pixels
    stretched; the background black), side by side."""
    overlay = rgb.copy()
    overlay[mask] = (0.5 * overlay[mask] + [0, 110, 0]).astype(np.uint8)
    edges = cv2.Canny(mask.astype(np.uint8) * 255, 50, 150) > 0
    overlay[edges] = (0, 255, 0)
    masked = np.where(mask[..., None], rgb, 0).astype(np.uint8)
    th = to_uint8(np.where(mask, lwir, lwir[mask].min() if mask.any() else 0)
                  .astype(np.float32), 1, 99.9)
    th = cv2.applyColorMap(th, cv2.COLORMAP_INFERNO)
    th[~mask] = 0
    return np.hstack([rgb, overlay, masked, th])


@dataclass(frozen=True)
class MaskOptions:
    """dilate: grow the mask by this many pixels; refine: first refine the mocap poses
    against the images (:mod:`labkit.imaging.refine`) and mask with those; refine_config: a
    :class:`labkit.imaging.refine.RefineConfig` (None: its defaults); cad: the model;
    cold_level: the masked thermal background in the dataset's thermal unit (None: from the
    data, :func:`cold_space_level`)."""

    dilate: int = 0
    refine: bool = False
    refine_config: object | None = None
    cad: CadSpec = CadSpec()
    cold_level: int | None = None


class MaskReport(StepReport):
    """Per sequence: masked, skipped (invalid pose), empty_masks, cold_space_level (the
    thermal background), and with refine the refinement summary."""

    def summary(self) -> str:
        lines = []
        for s, r in self.content.items():
            lines.append(f"{s}: {r['masked']} frames masked, {r['skipped']} skipped (invalid "
                         f"pose), thermal background {r['cold_space_level']} -> "
                         f"{self.dataset / s / 'masked'}")
            if "refine" in r:
                f = r["refine"]
                lines.append(
                    f"{s}: refine accepted {f['accepted_frames']}/{f['refined_frames']} sampled "
                    f"frames, changed {f['changed_frames']}/{f['valid_frames']} poses (mean "
                    f"{f['pose_change_mm_mean']:.2f} mm, {f['pose_change_deg_mean']:.3f} deg) "
                    f"-> {self.dataset / s / 'poses_refined.csv'}")
        return "\n".join(lines)


def mask_dataset(dataset: str | Path, *, options: MaskOptions | None = None,
                 run: RunOptions | None = None) -> MaskReport:
    """Write SS/mask/ (with skipped.csv), SS/masked/rgb/, SS/masked/lwir/ and
    reports/mask/SS.png for each sequence, and mask_report.json.

    With ``options.refine`` the mocap poses are first refined against the raw images and
    written to SS/poses_refined.csv and SS/poses_refined_lwir.csv; the masks are cut at
    those, and the report holds each sequence's refinement summary."""
    options, run = options or MaskOptions(), run or RunOptions()
    dataset = Path(dataset)
    with dataset_lock(dataset, "mask"), run.sequence_step(dataset) as each_sequence:
        calib = read_calib(dataset / "calib.yaml")
        cad = options.cad.resolve(dataset)
        cad.load()  # fail here, once, if the model does not load
        cold = cold_space_level(dataset) if options.cold_level is None else options.cold_level
        cfg = {"rgb": calib.rgb, "cad": cad, "dilate": options.dilate, "cold": cold}
        with FramePool(_init, cfg, run.workers, _close) as pool:
            report = each_sequence(
                lambda s: _mask_one(dataset, s, calib, options, cad, run, pool, cold))
        write_json(dataset / "mask_report.json", report)
        return MaskReport(report, dataset)


def _mask_one(dataset: Path, s: str, calib, options: MaskOptions, cad: CadSpec,
              run: RunOptions, pool: FramePool, cold: int) -> dict:
    """One sequence: refine (on request), mask, write; returns its report."""
    seq = dataset / s
    frames, poses, poses_lwir = _read_sequence(seq)
    refined = None
    if options.refine:
        from labkit.imaging.refine import refine_track

        if poses_lwir is None:
            raise LabError(f"{seq / 'poses_lwir.csv'}: not found (run `labkit ingest`)")
        refined = refine_track(seq, frames, poses, poses_lwir, calib, cad=cad,
                               config=options.refine_config, run=run)
        poses = PoseTrack(poses.frame, poses.t, refined.T_rgb, poses.valid)
    results = _mask_sequence(seq, frames, poses, refined, pool, run, cold)
    rep = _write_sequence(dataset, s, poses, poses_lwir, refined, results)
    return {**rep, "cold_space_level": cold}


def _read_sequence(seq: Path):
    """(frames, visible poses, thermal poses) of a sequence that ingest and align have
    processed."""
    if not (seq / "poses.csv").is_file():
        raise LabError(f"{seq / 'poses.csv'}: not found (run `labkit ingest`)")
    if not (seq / "lwir_aligned").is_dir():
        raise LabError(f"{seq / 'lwir_aligned'}: not found (run `labkit align`)")
    frames = read_frames(seq / "frames.csv")
    poses = read_poses(seq / "poses.csv")
    if len(poses) != len(frames):
        raise LabError(f"{seq / 'poses.csv'}: {len(poses)} rows for {len(frames)} frames")
    lwir = seq / "poses_lwir.csv"
    return frames, poses, read_poses(lwir) if lwir.is_file() else None


def _mask_sequence(seq: Path, frames, poses, refined, pool: FramePool, run: RunOptions,
                   cold: int) -> list[dict]:
    """Every valid frame masked into fresh SS/masked/ and SS/mask/ folders."""
    valid = np.flatnonzero(poses.valid)
    with atomic_dir(seq / "masked") as masked, atomic_dir(seq / "mask") as mask_dir:
        for d in ("rgb", "lwir"):
            (masked / d).mkdir()
        tasks = [{"frame": int(frames.frame[i]), "name": Path(frames.rgb_file[i]).name,
                  "rgb": str(seq / frames.rgb_file[i]),
                  "lwir": str(seq / "lwir_aligned" / thermal_name(frames.lwir_file[i])),
                  "T": poses.T_ct[i], "out": str(masked), "mask_out": str(mask_dir),
                  "preview": k == len(valid) // 2}
                 for k, i in enumerate(valid)]
        write_json(masked / "background.json", {"rgb": 0, "lwir": cold})
        results = pool.map(_mask_frame, tasks, f"mask {seq.name}", progress=run.progress)
        if tasks and not any(r["pixels"] for r in results):
            raise LabError(f"{seq}: the CAD's silhouette never overlaps the image: wrong "
                           "--cad-units, or a wrong T_body_cad in calib.yaml?")
        (mask_dir / "skipped.csv").write_text(_csv_text(
            ["frame", "reason"], [[int(frames.frame[i]), "pose valid=0 (mocap gap)"]
                                  for i in np.flatnonzero(~poses.valid)]))
        if refined is not None:
            from labkit.imaging.refine import SAMPLE_COLUMNS

            (mask_dir / "refine.csv").write_text(_csv_text(SAMPLE_COLUMNS, refined.samples))
    return results


def _write_sequence(dataset: Path, name: str, poses, poses_lwir, refined,
                    results: list[dict]) -> dict:
    """The refined poses (if any) and the contact sheet; returns the sequence's report."""
    seq = dataset / name
    if refined is not None:
        write_poses(seq / "poses_refined.csv", poses)
        write_poses(seq / "poses_refined_lwir.csv",
                    PoseTrack(poses_lwir.frame, poses_lwir.t, refined.T_lwir, poses_lwir.valid))
    prev = next((r["preview"] for r in results if r["preview"] is not None), None)
    if prev is not None:
        write_image(dataset / "reports" / "mask" / f"{name}.png", contact_sheet(*prev))
    rep = {"masked": len(results), "skipped": int((~poses.valid).sum()),
           "empty_masks": int(sum(r["pixels"] == 0 for r in results))}
    if refined is not None:
        rep["refine"] = refined.report
    return rep
