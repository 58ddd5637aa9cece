"""The frame store: a sequence's masked frames, decoded and resized once, memory-mapped after.

One entry per sequence and input size, in ``STORE/SEQ-WxH-KEY/``:

* ``rgb.npy``  (N, H, W, 3) uint8, RGB order, the visible camera's masked frames;
* ``lwir.npy`` (N, H, W) uint16, the aligned thermal frames, in the dataset's thermal unit;
* ``index.json``: the key, the shape, and CRC-32 checks of a few frames of each array.

KEY hashes what the arrays are made of: frames.csv, each masked image's name, byte size and
modification time, and the input size; rerunning ``labkit mask`` gives a new key, and the
entry it replaces is removed.  Entries are written whole into a temporary folder and renamed
(:func:`labkit.core.fileio.atomic_dir`).  Opened read-only with ``np.load(mmap_mode='r')``,
the arrays live in the OS page cache, shared by every process that maps them (torchrun ranks,
DataLoader workers) and reclaimable: a process's private memory does not grow with the
dataset, only its mapped pages with what it reads.  An entry that fails its checks (a
truncated file, a bad header, a frame whose CRC differs) is rebuilt, with a warning.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from labkit.core.fileio import atomic_dir, read_image, write_json

log = logging.getLogger(__name__)

CHECKED_FRAMES = 8  # frames per array whose CRC-32 is verified on every open
BLOCK = 64  # frames decoded at a time while building (bounds the builder's memory)


def decode_frame(rgb_path: Path, lwir_path: Path, size: tuple[int, int]):
    """(rgb (H, W, 3) uint8 RGB, lwir (H, W) uint16) of one masked pair at size (W, H)."""
    rgb = cv2.cvtColor(read_image(rgb_path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    lwir = read_image(lwir_path, cv2.IMREAD_UNCHANGED)
    return (cv2.resize(rgb, size, interpolation=cv2.INTER_AREA),
            cv2.resize(lwir, size, interpolation=cv2.INTER_AREA))


def entry_key(frames_csv: Path, pairs: list[tuple[Path, Path] | None],
              size: tuple[int, int]) -> str:
    """16 hex digits naming what an entry holds; pairs[i] is frame i's (rgb, lwir) masked
    files, or None where the frame has no masked image."""
    h = hashlib.sha256(repr(tuple(size)).encode())
    h.update(frames_csv.read_bytes())
    for pair in pairs:
        if pair is None:
            h.update(b"-")
            continue
        for p in pair:
            st = p.stat()
            h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _checked(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, max(n - 1, 0), min(CHECKED_FRAMES, n)).round().astype(int))


def _crcs(a: np.ndarray) -> list[int]:
    return [zlib.crc32(np.ascontiguousarray(a[i]).tobytes()) for i in _checked(len(a))]


def _decode_into(rgb: np.ndarray, lwir: np.ndarray, pairs, size, workers: int) -> None:
    """Decode the masked pairs into rgb[i], lwir[i] (arrays or memmaps), BLOCK at a time."""
    have = [i for i, p in enumerate(pairs) if p is not None]
    with ThreadPoolExecutor(max(1, workers)) as pool:
        for a in range(0, len(have), BLOCK):
            block = have[a:a + BLOCK]
            decoded = pool.map(lambda i: decode_frame(*pairs[i], size), block)
            for i, (c, t) in zip(block, decoded, strict=True):
                rgb[i], lwir[i] = c, t


def _build(folder: Path, key: str, pairs, size, workers: int) -> None:
    W, H = size
    n = len(pairs)
    with atomic_dir(folder) as tmp:
        rgb = np.lib.format.open_memmap(tmp / "rgb.npy", "w+", np.uint8, (n, H, W, 3))
        lwir = np.lib.format.open_memmap(tmp / "lwir.npy", "w+", np.uint16, (n, H, W))
        _decode_into(rgb, lwir, pairs, size, workers)
        rgb.flush()
        lwir.flush()
        write_json(tmp / "index.json", {
            "key": key, "frames": n, "size": [W, H],
            "crc32": {"rgb": _crcs(rgb), "lwir": _crcs(lwir)}})
        del rgb, lwir


def _open(folder: Path, key: str, n: int, size: tuple[int, int]):
    """(rgb, lwir) read-only memmaps of a complete entry; raises ValueError naming what is
    wrong with it."""
    index = json.loads((folder / "index.json").read_text())
    W, H = size
    if index.get("key") != key or index.get("frames") != n:
        raise ValueError("its index names other frames")
    rgb = np.load(folder / "rgb.npy", mmap_mode="r")
    lwir = np.load(folder / "lwir.npy", mmap_mode="r")
    if rgb.shape != (n, H, W, 3) or rgb.dtype != np.uint8:
        raise ValueError(f"rgb.npy holds {rgb.shape} {rgb.dtype}")
    if lwir.shape != (n, H, W) or lwir.dtype != np.uint16:
        raise ValueError(f"lwir.npy holds {lwir.shape} {lwir.dtype}")
    for name, a in (("rgb", rgb), ("lwir", lwir)):
        if _crcs(a) != index["crc32"][name]:
            raise ValueError(f"{name}.npy's frames differ from their checksums")
    return rgb, lwir


def stored_frames(store: Path, seq_name: str, frames_csv: Path,
                  pairs: list[tuple[Path, Path] | None], size: tuple[int, int],
                  workers: int = 2, build: bool = True):
    """(rgb (N, H, W, 3) uint8, lwir (N, H, W) uint16) read-only memmaps of a sequence's
    masked frames at size (W, H), from ``store``; built (``workers`` decoding threads) when
    missing, stale or corrupt.  build=False only opens (a process that waits for another to
    build): a missing entry is then an error."""
    key = entry_key(frames_csv, pairs, size)
    tag = f"{seq_name.replace('/', '_')}-{size[0]}x{size[1]}"
    folder = store / f"{tag}-{key}"
    if (folder / "index.json").is_file():
        try:
            return _open(folder, key, len(pairs), size)
        except (OSError, ValueError, KeyError) as e:
            log.warning("frame store %s: %s; rebuilding it", folder, e)
    elif not build:
        raise FileNotFoundError(f"{folder}: no frame store entry")
    _build(folder, key, pairs, size, workers)
    for stale in store.glob(f"{tag}-*"):
        if stale != folder and stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
    return _open(folder, key, len(pairs), size)


def frames_in_memory(pairs: list[tuple[Path, Path] | None], size: tuple[int, int],
                     workers: int = 2):
    """The same arrays as :func:`stored_frames`, decoded into memory (no store)."""
    W, H = size
    rgb = np.zeros((len(pairs), H, W, 3), np.uint8)
    lwir = np.zeros((len(pairs), H, W), np.uint16)
    _decode_into(rgb, lwir, pairs, size, workers)
    return rgb, lwir
