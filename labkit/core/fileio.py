"""File I/O at the edges: atomic writes and image reading that fail with a clear message."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from labkit.core.errors import LabError


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that pick a format by
    extension still work); on success it is renamed over ``path``, on error removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                               dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    # mkstemp makes the file 0600; a lab's shared dataset needs the mode the umask gives.
    os.chmod(tmp, 0o666 & ~_umask())
    try:
        with _naming(tmp, path):
            yield tmp
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; on success it replaces ``path``
    (an older ``path`` is removed only then), on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700
    try:
        with _naming(tmp, path):
            yield tmp
            if path.exists():
                old = path.with_name(f".{path.name}.old")
                shutil.rmtree(old, ignore_errors=True)
                with signals_held():  # a Ctrl-C between the two renames would lose both
                    os.replace(path, old)
                    try:
                        os.replace(tmp, path)
                    except OSError:
                        os.replace(old, path)  # the old folder stays where it was
                        raise
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block is done, then arrive as they would have (a
    no-op outside the main thread, where Python cannot set handlers).  The signals are
    recorded by Python handlers, not blocked: a blocked signal goes to another thread of
    the process (numpy's, OpenCV's), whose C handler has the main thread raise it at once."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived: list[int] = []
    before = {s: signal.signal(s, lambda signum, _frame: arrived.append(signum))
              for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        for s in dict.fromkeys(arrived):
            signal.raise_signal(s)


@contextlib.contextmanager
def _naming(tmp: Path, path: Path) -> Iterator[None]:
    """An OS error on the temporary name (a full disk, a read-only folder) is reported on
    the name the user asked for: the temporary file is an implementation detail."""
    try:
        yield
    except OSError as e:
        names = [str(n) for n in (e.filename, getattr(e, "filename2", None)) if n]
        if e.errno and any(n.startswith(str(tmp)) for n in names):
            raise OSError(e.errno, e.strerror or os.strerror(e.errno), str(path)) from None
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def dataset_lock(dataset: str | Path, step: str) -> Iterator[None]:
    """An advisory lock on a dataset for a step that writes into it (``dataset/.labkit.lock``,
    ``fcntl.flock``): a second writer refuses at once with the first one's pid and step,
    instead of both leaving a mix of their outputs.  The lock goes with the process, so a
    killed run leaves none behind."""
    import fcntl

    dataset = Path(dataset)
    if not dataset.is_dir():
        yield
        return
    path = dataset / ".labkit.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            raise LabError(f"{dataset}: {holder} is writing this dataset; wait for it to "
                           "finish (or stop it) and run again") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"`labkit {step}` (pid {os.getpid()})".encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)


def write_text(path: str | Path, text: str) -> None:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _strict_json(obj):
    """obj with every NaN or infinity made None: strict JSON has no such numbers (jq,
    JavaScript and most JSON libraries refuse Python's ``NaN``), and an unknown is null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict_json(v) for v in obj]
    return obj


def write_json(path: str | Path, obj) -> None:
    """Write ``obj`` as indented, strict JSON (non-finite numbers as null), atomically."""
    write_text(path, json.dumps(_strict_json(obj), indent=2, allow_nan=False) + "\n")


def write_image(path: str | Path, image: np.ndarray, atomic: bool = True) -> None:
    """Write an image (PNG keeps uint16).  Files inside a folder that is itself written with
    :func:`atomic_dir` can pass ``atomic=False``."""
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise LabError(f"{path}: could not encode a {image.dtype} {image.shape} image")
    if atomic:
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.tobytes())
    else:
        path.write_bytes(buf.tobytes())


def read_image(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Read an image or raise LabError naming the file (missing, unreadable, corrupt)."""
    return decode_image(read_image_bytes(path), path, flags)


def read_image_bytes(path: str | Path) -> np.ndarray:
    """An image file's bytes, (n,) uint8, or LabError naming the file."""
    try:
        return np.fromfile(Path(path), dtype=np.uint8)
    except OSError as e:
        raise LabError(f"{path}: cannot read image ({e.strerror})") from None


def decode_image(data: np.ndarray, path: str | Path,
                 flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """The image in an image file's bytes (``read_image_bytes``), or LabError naming
    ``path`` (empty or corrupt)."""
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise LabError(f"{path}: not a readable image (empty or corrupt file)")
    return image


def read_thermal(path: str | Path) -> np.ndarray:
    """A thermal frame of the dataset layout: (H, W) uint16 (counts, or the unit lab.yaml
    states).  Anything else (8-bit, colour) is refused: a dataset never mixes bit depths."""
    image = read_image(path)
    if image.ndim != 2 or image.dtype != np.uint16:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise LabError(f"{path}: the thermal frame is {image.dtype} with {channels} "
                       "channel(s); the layout's thermal frames are 16-bit single-channel PNG "
                       "(convert the capture's thermal stream to 16-bit grey first)")
    return image
