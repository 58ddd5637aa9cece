"""Sequences under evaluation: their ground truth, a checkpoint's predictions, the lighting
schedule.  Shared by ``chinet-eval`` and ``chinet-ablate``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import EvalError
from labkit.core.dataset import PoseTrack, read_poses


def ground_truth(dataset: Path, seq: str, which: str) -> PoseTrack:
    """Poses of dataset/seq: 'ingest' (SS/poses.csv), 'refined' (SS/poses_refined.csv, from
    ``labkit mask --refine``), 'truth' (truth/SS/poses.csv, the simulator's) or 'auto'
    (ingest if present)."""
    ingest, truth = dataset / seq / "poses.csv", dataset / "truth" / seq / "poses.csv"
    if which == "refined":
        refined = dataset / seq / "poses_refined.csv"
        if not refined.is_file():
            raise EvalError(f"{refined}: no refined poses (run `labkit mask --refine`)")
        return read_poses(refined)
    if which == "ingest" or (which == "auto" and ingest.is_file()):
        if not ingest.is_file():
            raise EvalError(f"{ingest}: no ground truth (run `labkit ingest`)")
        return read_poses(ingest)
    if not truth.is_file():
        raise EvalError(f"{dataset / seq}: no ground truth (neither poses.csv nor truth/)")
    return read_poses(truth)


BLANKABLE = ("rgb", "lwir")


def trained_on(checkpoint: Path, dataset: Path) -> list[str] | None:
    """The sequences ``checkpoint`` was trained on, where they are ``dataset``'s as they were
    then (the run's data fingerprint matches); None for a run on other data, or from before
    runs recorded their sequences."""
    from chinet.checkpoint import load_checkpoint
    from chinet.data import fingerprint

    ckpt = load_checkpoint(checkpoint)
    seqs = ckpt.get("train")
    if not seqs or not all((dataset / s / "frames.csv").is_file() for s in seqs):
        return None
    same = fingerprint(dataset, list(seqs), tuple(ckpt["input_size"])) == ckpt["fingerprint"]
    return list(seqs) if same else None


def training_poses(dataset: Path, seqs: list[str], which: str) -> np.ndarray:
    """(M, 4, 4) T_ct, the ground truth (``which``, as :func:`ground_truth`) of every valid
    frame of the training sequences ``seqs``."""
    tracks = [ground_truth(dataset, s, which) for s in seqs]
    return np.concatenate([t.T_ct[t.valid] for t in tracks]) if tracks else np.zeros((0, 4, 4))


def predict_checkpoint(checkpoint: Path, dataset: Path, seq: str, gt: PoseTrack,
                       head: str | None = None, blank: str | None = None) -> np.ndarray:
    """(N, 4, 4) T_ct predicted statefully over the sequence's masked frames, from reset.
    Frames without a masked image (skipped by ``labkit mask``: invalid pose) are not fed to
    the network, as a filter skips a dropped frame, and get NaN.  head: the pose heads to
    read (:class:`chinet.predict.Predictor`).  blank: 'rgb' or 'lwir', that input replaced
    by its masked background (the visible image black, the thermal at the sequence's cold
    background level) on every frame: what the model reads from the other one alone."""
    from chinet.data import load_sequence
    from chinet.predict import Predictor

    p = Predictor(checkpoint, head)
    if blank is not None and blank not in BLANKABLE:
        raise EvalError(f"--blank {blank}: use one of {', '.join(BLANKABLE)}")
    if blank is not None and p.modality != "rgbt":
        raise EvalError(f"--blank {blank}: {checkpoint} takes {p.modality} only; blanking "
                        "needs an RGBT model")
    s = load_sequence(dataset, seq, tuple(p.size))
    if len(s) != len(gt):
        raise EvalError(f"{dataset / seq}: {len(s)} frames but the ground truth has {len(gt)}")
    est = np.full((len(s), 4, 4), np.nan)
    if s.has_image.any():
        rgb, lwir = s.rgb[s.has_image], s.lwir[s.has_image]
        if blank == "rgb":
            rgb = np.zeros_like(rgb)
        elif blank == "lwir":
            lwir = np.full_like(lwir, round(s.lwir_background))
        est[s.has_image] = p.predict_sequence(rgb, lwir)
    return est


def lighting_spans(dataset: Path, seq: str, t: np.ndarray) -> list:
    """[(start s, end s, 'sunlight' | 'eclipse')] for frame times t (s from the sequence
    start), from the simulator's truth/SS/lighting.csv (a dataset written before that file
    existed: first half sunlight, then eclipse); [] for data without truth/."""
    if not (dataset / "truth").is_dir() or len(t) == 0:
        return []
    path = dataset / "truth" / seq / "lighting.csv"
    if path.is_file():
        import pandas as pd

        sunlit = pd.read_csv(path)["sunlight"].to_numpy().astype(bool)
        if len(sunlit) == len(t):
            return spans_from_flags(t, sunlit)
    from labkit.sim import lighting_schedule

    return spans_from_flags(t, lighting_schedule(len(t), 0.5))


def spans_from_flags(t: np.ndarray, sunlit: np.ndarray) -> list:
    """Runs of equal (N,) flags at (N,) times -> [(start, end, label)]; a run ends where the
    next begins, so the shading has no holes."""
    edges = np.flatnonzero(np.diff(sunlit.astype(int))) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [len(t) - 1]])
    return [(float(t[a]), float(t[b]), "sunlight" if sunlit[a] else "eclipse")
            for a, b in zip(starts, ends, strict=True)]
