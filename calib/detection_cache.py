"""Board detections kept from one run for the next, so that ``labkit calibrate`` and
``labkit ingest`` run again on the same calibration images (after another option, on a copy
of the capture, or ingest after calibrate) skip the detection, most of their time.

An entry is found by the image file's bytes, the target, the thermal flag, the detector
chain, and the detector's own code (its source files and the OpenCV and numpy versions):
an image that changes, or a detector that changes, is detected again.  Entries are small
files under ``$LABKIT_CACHE/detections`` (default ``$XDG_CACHE_HOME/labkit``, else
``~/.cache/labkit``), each written atomically, so runs side by side can share the folder;
``LABKIT_CACHE=off`` turns the cache off.  A folder that cannot be written, or an entry
that cannot be read, only means the image is detected again."""

from __future__ import annotations

import functools
import hashlib
import os
import zipfile
from pathlib import Path

import cv2
import numpy as np

from calib.detect import Detection
from calib.targets import Target
from labkit.core.fileio import atomic_path

ENV = "LABKIT_CACHE"
_OFF = {"", "0", "off", "none", "no"}


def cache_root() -> Path | None:
    """The cache folder, or None when ``LABKIT_CACHE`` turns it off (or there is no home
    folder to keep it in)."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value)
    try:
        return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "labkit"
    except RuntimeError:  # no home folder to keep it in
        return None


@functools.cache
def _detector_digest() -> bytes:
    """What decides a detection besides the image: the code that reads, converts and
    searches it, and the libraries it calls."""
    from calib import detect, targets
    from labkit.core import fileio, image

    h = hashlib.blake2b(digest_size=16)
    for module in (detect, targets, image, fileio):
        h.update(Path(module.__file__).read_bytes())
    h.update(f"opencv {cv2.__version__} numpy {np.__version__}".encode())
    return h.digest()


def detection_key(data: np.ndarray, target: Target, thermal: bool, chain: str) -> str:
    """The entry's name for the image file's bytes ``data`` (``read_image_bytes``) and this
    search."""
    h = hashlib.blake2b(data, digest_size=20)
    h.update(f"{target!r} thermal={thermal} chain={chain}".encode())
    h.update(_detector_digest())
    return h.hexdigest()


def _entry(root: Path, key: str) -> Path:
    return root / "detections" / key[:2] / f"{key}.npz"


def load(root: Path, key: str) -> tuple[Detection | None, tuple[int, int]] | None:
    """(detection or None if the board was not found, (width, height)) as stored, or None
    when there is no readable entry."""
    try:
        with np.load(_entry(root, key), allow_pickle=False) as z:
            size = (int(z["size"][0]), int(z["size"][1]))
            if not bool(z["found"]):
                return None, size
            return Detection(z["corners"], z["ids"], str(z["path"])), size
    except (OSError, ValueError, KeyError, IndexError, EOFError, zipfile.BadZipFile):
        return None


def store(root: Path, key: str, detection: Detection | None, size: tuple[int, int]) -> None:
    """Keep one image's result; a folder that cannot be written keeps nothing."""
    arrays = {"found": np.array(detection is not None), "size": np.array(size)}
    if detection is not None:
        arrays.update(corners=detection.corners, ids=detection.ids,
                      path=np.array(detection.path))
    try:
        with atomic_path(_entry(root, key)) as tmp, tmp.open("wb") as f:
            np.savez(f, **arrays)
    except OSError:
        pass
