"""The export step: options, the output folder's rules, and the trajectory formats (the
image formats are in :mod:`labkit.export.bop` and :mod:`labkit.export.speedplus`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from labkit.core.errors import LabError
from labkit.core.fileio import atomic_dir, write_json
from labkit.core.options import CadSpec, RunOptions, StepReport
from labkit.core.trajectory import write_euroc, write_kitti, write_tum
from labkit.export.sources import gt_poses

FORMATS = ("bop", "speedplus", "tum", "kitti", "euroc")
MODALITIES = ("rgb", "lwir", "rgbt")
SPLITS_SPEEDPLUS = ("train", "validation", "test")
MANIFEST = "export.json"


@dataclass(frozen=True)
class ExportOptions:
    """format: one of FORMATS; out: the export folder (created; it must be new, empty or
    hold an earlier labkit export with ``overwrite``); modality: rgb, lwir or rgbt (BOP
    only: the aligned thermal as ``gray/`` beside ``rgb/``); splits: split name -> its
    sequences (None: every exported sequence in ``test``); cad: the model (BOP)."""

    format: str
    out: Path
    modality: str = "rgb"
    splits: dict[str, list[str]] | None = None
    overwrite: bool = False
    cad: CadSpec = field(default_factory=CadSpec)


class ExportReport(StepReport):
    """format, modality, out, and per split and sequence the frames exported."""

    def summary(self) -> str:
        c = self.content
        lines = [f"{c['format']} ({c['modality']}) -> {c['out']}"]
        for split, seqs in c["splits"].items():
            for s, n in seqs.items():
                lines.append(f"  {split}/{s}: {n} frames")
        lines.extend(f"warning: {w}" for w in c.get("warnings", []))
        return "\n".join(lines)


def _resolve_splits(options: ExportOptions, seqs: list[str]) -> dict[str, list[str]]:
    if options.splits is None:
        return {"test": list(seqs)}
    seen: dict[str, str] = {}
    for split, members in options.splits.items():
        if options.format == "speedplus" and split not in SPLITS_SPEEDPLUS:
            raise LabError(f"--split {split}: SPEED+ splits are {', '.join(SPLITS_SPEEDPLUS)}")
        if not split.replace("_", "").isalnum():
            raise LabError(f"--split {split!r}: a split name is letters, digits and _")
        for s in members:
            if s not in seqs:
                raise LabError(f"--split {split}={s}: no such sequence (sequences: "
                               f"{', '.join(seqs)})")
            if s in seen:
                raise LabError(f"sequence {s} is in both split {seen[s]} and {split}")
            seen[s] = split
    return {k: list(v) for k, v in options.splits.items() if v}


def _check_out(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise LabError(f"{out}: exists and is not a folder; choose another --out")
    if not any(out.iterdir()):
        return
    manifest = out / MANIFEST
    if not manifest.is_file():
        raise LabError(f"{out}: not empty and holds no labkit export ({MANIFEST}); choose a "
                       "new or empty --out")
    if not overwrite:
        try:
            held = json.loads(manifest.read_text()).get("format", "?")
        except ValueError:
            held = "?"
        raise LabError(f"{out}: already holds a labkit {held} export; pass --overwrite to "
                       "replace it, or choose another --out")


def _write_trajectories(fmt: str, dataset: Path, splits: dict[str, list[str]], out: Path,
                        camera: str) -> dict:
    counts: dict[str, dict[str, int]] = {}
    for split, seqs in splits.items():
        base = out if len(splits) == 1 else out / split
        counts[split] = {}
        for s in seqs:
            track = gt_poses(dataset, s, camera)
            if fmt == "tum":
                write_tum(base / f"{s}.tum", track)
            elif fmt == "kitti":
                write_kitti(base / "poses" / f"{s}.txt", base / "sequences" / s / "times.txt",
                            track)
            else:
                write_euroc(base / s / "mav0" / "state_groundtruth_estimate0" / "data.csv",
                            track)
            counts[split][s] = int(track.valid.sum())
    return {"splits": counts}


def export_dataset(dataset: str | Path, *, options: ExportOptions,
                   run: RunOptions | None = None) -> ExportReport:
    """Write ``options.out`` (atomically: a failed export leaves no folder behind) with the
    dataset in ``options.format`` and an export.json manifest; returns the report."""
    run = run or RunOptions()
    dataset = Path(dataset)
    if options.format not in FORMATS:
        raise LabError(f"unknown export format {options.format!r}; one of {', '.join(FORMATS)}")
    if options.modality not in MODALITIES:
        raise LabError(f"unknown modality {options.modality!r}; one of {', '.join(MODALITIES)}")
    if options.modality == "rgbt" and options.format != "bop":
        raise LabError(f"--modality rgbt: a {options.format} export holds one camera; export "
                       "rgb and lwir separately")
    seqs = run.sequences(dataset)
    if not seqs:
        raise LabError(f"{dataset}: no sequences (folders with a frames.csv)")
    for s in seqs:
        if not (dataset / s / "frames.csv").is_file():
            raise LabError(f"{dataset / s}: no such sequence")
    splits = _resolve_splits(options, seqs)
    out = Path(options.out)
    _check_out(out, options.overwrite)
    camera = "lwir" if options.modality == "lwir" else "rgb"
    with atomic_dir(out) as tmp:
        if options.format == "bop":
            from labkit.export.bop import write_bop

            content = write_bop(dataset, splits, tmp, options.modality,
                                options.cad.resolve(dataset), run)
        elif options.format == "speedplus":
            from labkit.export.speedplus import write_speedplus

            content = write_speedplus(dataset, splits, tmp, camera)
        else:
            content = _write_trajectories(options.format, dataset, splits, tmp, camera)
        content = {"format": options.format, "modality": options.modality,
                   "dataset": str(dataset.resolve()), "out": str(out), **content}
        write_json(tmp / MANIFEST, content)
    return ExportReport(content, dataset)
