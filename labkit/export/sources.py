"""What a sequence contributes to an export: its ground-truth poses."""

from __future__ import annotations

import json
from pathlib import Path

from labkit.core.dataset import PoseTrack, read_poses
from labkit.core.errors import LabError


def gt_poses(dataset: Path, seq: str, camera: str = "rgb") -> PoseTrack:
    """The ground-truth poses of a sequence's ``camera`` (rgb or lwir): the ones the masks
    were cut at (SS/poses_refined*.csv after ``labkit mask --refine``), else ingest's."""
    suffix = "" if camera == "rgb" else "_lwir"
    report = dataset / "mask_report.json"
    refined = False
    if report.is_file():
        try:
            refined = "refine" in json.loads(report.read_text()).get(seq, {})
        except (ValueError, AttributeError):
            raise LabError(f"{report}: not a mask report (rerun `labkit mask`)") from None
    path = dataset / seq / (f"poses_refined{suffix}.csv" if refined else f"poses{suffix}.csv")
    if not path.is_file():
        raise LabError(f"{path}: not found (run `labkit ingest --data {dataset}` first)")
    return read_poses(path)
