"""Training data: masked visible + aligned thermal frames of a dataset, resized and cached.

Each sequence is decoded once (threads; OpenCV releases the GIL) at the network's input
size, into the frame store (:mod:`chinet.framestore`, memory-mapped by every later run, rank
and worker) or into memory, so epochs are not bound by PNG decoding.  Normalisation: RGB /
255; thermal (value - offset) / scale with (offset, scale) from the training frames
(:func:`thermal_norm`, stored in the checkpoint): the target's median maps to 0 and the
masked cold-space background (SS/masked/background.json) to -3, whatever the unit (counts,
centikelvin, 8-bit AGC).  Checkpoints from before hold no norm and get LWIR_OFFSET,
LWIR_SCALE, the fixed constants of 14-bit counts.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from chinet import ChiNetError
from chinet.framestore import frames_in_memory, stored_frames
from labkit.core.camera import Camera
from labkit.core.dataset import read_calib, read_frames, read_poses, thermal_name

log = logging.getLogger(__name__)

LWIR_OFFSET = 6000.0
LWIR_SCALE = 2000.0
BACKGROUND_SIGMAS = 3.0  # where the cold-space background lands below the target's median


@dataclass
class Sequence:
    """One sequence at input size.  rgb (N, H, W, 3) uint8 (RGB order); lwir (N, H, W)
    uint16; T_ct (N, 4, 4) visible camera from target; t (N,) s; valid (N,) bool (a valid
    pose and an image); has_image (N,) bool: a masked frame exists (``labkit mask`` skips
    frames whose pose is invalid; their arrays are zeros and must not be fed to the LSTM);
    lwir_background: the masked thermal background's value (SS/masked/background.json; 0
    for masks from before it was recorded)."""

    name: str
    rgb: np.ndarray
    lwir: np.ndarray
    T_ct: np.ndarray
    t: np.ndarray
    valid: np.ndarray
    has_image: np.ndarray
    lwir_background: float = 0.0

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class DataOptions:
    """How the training frames are read (none of it changes what is trained).  workers:
    DataLoader processes that make the augmented batches (0: the training process itself);
    store: the frame-store folder, "auto" (DATASET/.framestore; decoded into memory, with a
    warning, when the dataset cannot be written) or None (decoded into memory)."""

    workers: int = 0
    store: Path | str | None = "auto"

    def __post_init__(self):
        if self.workers < 0:
            raise ChiNetError(f"--workers {self.workers}: give 0 or more processes")
        if self.workers and self.store is None:
            raise ChiNetError("--workers map the frame store: with --frame-store none, use "
                              "--workers 0")

    def store_for(self, dataset: Path) -> Path | None:
        if self.store is None:
            return None
        path = dataset / ".framestore" if self.store == "auto" else Path(self.store)
        try:
            path.mkdir(parents=True, exist_ok=True)
            writable = os.access(path, os.W_OK)
        except OSError:
            writable = False
        if writable:
            return path
        if self.store == "auto":
            log.warning("%s: cannot write a frame store there; decoding the frames into "
                        "memory (give --frame-store DIR on a writable disk)", path)
            return None
        raise ChiNetError(f"{path}: cannot write the frame store there (give --frame-store "
                          "a writable folder, or none)")


ASPECT_TOLERANCE = 0.02


def input_size(cfg: dict, camera: Camera) -> tuple[int, int]:
    """The network's (width, height): the config's width, and its height unless that would
    squash the visible camera's aspect ratio by more than 2 % (``input.keep_aspect``, on by
    default), in which case the height follows the camera (a 640x640 camera with a 186x122
    config is trained at 186x186, not squashed)."""
    w, h = int(cfg["input"]["width"]), int(cfg["input"]["height"])
    if not cfg["input"]["keep_aspect"]:
        return w, h
    h_cam = max(8, round(w * camera.height / camera.width))
    if abs(h_cam - h) > ASPECT_TOLERANCE * h:
        log.warning("input %dx%d would squash the %dx%d camera; training at %dx%d (set "
                    "input.keep_aspect=false to keep the config's size)", w, h, camera.width,
                    camera.height, w, h_cam)
        h = h_cam
    return w, h


def input_camera(camera: Camera, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(K at input size (3, 3), scale (2,)): native pixel u -> (u + 0.5) * s - 0.5."""
    s = np.array([size[0] / camera.width, size[1] / camera.height])
    K = camera.K.copy()
    K[0, 0] *= s[0]
    K[1, 1] *= s[1]
    K[0, 2] = (K[0, 2] + 0.5) * s[0] - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * s[1] - 0.5
    return K, s


def load_sequence(dataset: Path, name: str, size: tuple[int, int], workers: int = 2,
                  poses: str = "auto", store: Path | None = None,
                  build: bool = True) -> Sequence:
    """Masked frames and poses of dataset/name.  store: a frame-store folder
    (:mod:`chinet.framestore`; the images are then read-only memmaps, built there unless
    build=False), or None to decode them into memory.  poses: 'refined' (SS/poses_refined.csv,
    from ``labkit mask --refine``), 'ingest' (SS/poses.csv), 'truth' (truth/SS/poses.csv)
    or 'auto': refined if present (the masks were cut at those poses, so the labels match
    the images), else ingest, else truth with a warning."""
    seq = dataset / name
    frames = read_frames(seq / "frames.csv")
    if len(frames) == 0:
        raise ChiNetError(f"{seq / 'frames.csv'}: the sequence has no frames")
    p_refined, p_ingest = seq / "poses_refined.csv", seq / "poses.csv"
    p_truth = dataset / "truth" / name / "poses.csv"
    if poses == "refined" or (poses == "auto" and p_refined.is_file()):
        if not p_refined.is_file():
            raise ChiNetError(f"{p_refined}: no refined poses (run `labkit mask --refine`)")
        track = read_poses(p_refined)
    elif poses == "ingest" or (poses == "auto" and p_ingest.is_file()):
        track = read_poses(p_ingest)
    elif p_truth.is_file():
        if poses == "auto":
            log.warning("%s: no poses.csv (labkit ingest); training on truth/ poses", seq)
        track = read_poses(p_truth)
    else:
        raise ChiNetError(f"{seq}: no poses.csv (run `labkit ingest`)")
    masked = seq / "masked"
    if not (masked / "rgb").is_dir() or not (masked / "lwir").is_dir():
        raise ChiNetError(f"{masked}: no masked frames (run `labkit align` and `labkit mask`)")
    if len(track) != len(frames):
        raise ChiNetError(f"{seq}: the poses have {len(track)} rows for {len(frames)} frames "
                          "(rerun `labkit ingest`)")
    names = [Path(f).name for f in frames.rgb_file]
    valid = track.valid.copy()
    have = np.array([(masked / "rgb" / n).is_file() for n in names])
    valid &= have
    pairs = [(masked / "rgb" / n, masked / "lwir" / thermal_name(n)) if h else None
             for n, h in zip(names, have, strict=True)]
    if store is None:
        rgb, lwir = frames_in_memory(pairs, size, workers)
    else:
        rgb, lwir = stored_frames(store, name, seq / "frames.csv", pairs, size, workers, build)
    background = masked / "background.json"
    cold = float(json.loads(background.read_text())["lwir"]) if background.is_file() else 0.0
    return Sequence(name, rgb, lwir, track.T_ct, track.t, valid, have, cold)


def fingerprint(dataset: Path, names: list[str], size: tuple[int, int]) -> str:
    """Hash of what the network trains on: frames.csv and poses of each sequence, the size."""
    h = hashlib.sha256(repr((sorted(names), size)).encode())
    for n in sorted(names):
        for f in (dataset / n / "frames.csv", dataset / n / "poses.csv",
                  dataset / n / "poses_refined.csv", dataset / "truth" / n / "poses.csv"):
            if f.is_file():
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def thermal_norm(seqs: list[Sequence], max_frames: int = 200) -> tuple[float, float]:
    """(offset, scale) of the thermal input from training sequences: offset the median of
    the target's pixels (those above the masked background), scale such that the background
    lands BACKGROUND_SIGMAS below it.  At most ``max_frames`` frames, evenly spread, are
    read."""
    frames = [(s.lwir[i], s.lwir_background) for s in seqs for i in np.flatnonzero(s.has_image)]
    if not frames:
        return LWIR_OFFSET, LWIR_SCALE
    pick = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)
    values = np.concatenate([frames[i][0][frames[i][0] > frames[i][1]] for i in pick])
    if values.size == 0:
        return LWIR_OFFSET, LWIR_SCALE
    offset = float(np.median(values))
    background = min(s.lwir_background for s in seqs)
    return offset, max(offset - background, 1.0) / BACKGROUND_SIGMAS


def to_tensor(rgb: np.ndarray, lwir: np.ndarray, modality: str,
              lwir_norm: tuple[float, float] = (LWIR_OFFSET, LWIR_SCALE)) -> torch.Tensor:
    """(..., H, W, 3) uint8 and (..., H, W) uint16 -> (..., C, H, W) float32 network input;
    lwir_norm: the thermal (offset, scale)."""
    parts = []
    if modality in ("rgbt", "rgb"):
        parts.append(torch.from_numpy(np.ascontiguousarray(rgb)).float().div(255.0)
                     .movedim(-1, -3))
    if modality in ("rgbt", "lwir"):
        offset, scale = lwir_norm
        parts.append(((torch.from_numpy(lwir.astype(np.float32)) - offset) / scale)
                     .unsqueeze(-3))
    return torch.cat(parts, dim=-3)


def calibration(dataset: Path):
    return read_calib(dataset / "calib.yaml") if (dataset / "calib.yaml").is_file() \
        else read_calib(dataset / "truth" / "calib.yaml")
