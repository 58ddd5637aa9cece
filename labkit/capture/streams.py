"""A laboratory's recorded image streams: where their frames are, when each was taken, and
how a thermal frame becomes the layout's 16-bit single-channel image.

A stream is a list of (time s, source) in time order, where the source is an image file,
a bag message (read when it is needed), or a frame of a video file.  Times come from the
file names (the last number in the name, or a ``--time-pattern`` regex with one group) in a
stated unit, or from a timestamps CSV (columns ``file`` and ``t``, seconds; for a video
``frame`` and ``t``, the frame's index in presentation order), or for a video from its
presentation timestamps.
"""

from __future__ import annotations

import logging
import re
import struct
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from labkit.core.dataset import read_table
from labkit.core.errors import LabError
from labkit.core.fileio import read_image
from labkit.core.timing import time_from_name

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm")
VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


@dataclass(frozen=True)
class Frame:
    """One recorded frame: t (s, the camera's clock) and its image file, or for a frame of a
    video or a bag its source (a reader with ``frame(index)``) and index (path then names the
    video's frame, VIDEO/frame_NNNNNN, or the bag, topic and time, for messages)."""

    t: float
    path: Path
    source: VideoReader | object | None = None
    index: int = 0

    def read(self) -> np.ndarray:
        if self.source is not None:
            return self.source.frame(self.index)
        return read_source_image(self.path)


def _av():
    try:
        import av
    except ImportError:
        raise LabError("reading a video needs PyAV: pip install av (or chinet-lab[video])"
                       ) from None
    return av


class VideoReader:
    """Frames of one video file by presentation index, decoded forward once: a request for
    an index already passed is served from a short cache of recent frames, or reopens the
    file.  Thread-safe (one decoder, locked).  A 16-bit grey stream decodes to (H, W)
    uint16, another grey stream to uint8, colour to (H, W, 3) uint8 BGR."""

    CACHE = 32

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._frames = None
        self._next = 0
        self._cache: dict[int, np.ndarray] = {}

    def _open(self):
        av = _av()
        try:
            container = av.open(str(self.path))
            stream = container.streams.video[0]
        except (av.error.FFmpegError, IndexError) as e:
            raise LabError(f"{self.path}: not a readable video ({e})") from None
        pix = stream.codec_context.pix_fmt or ""
        fmt = ("gray16le" if pix.startswith("gray16") else "gray" if pix.startswith("gray")
               else "bgr24")
        self._frames = (f.to_ndarray(format=fmt) for f in container.decode(stream))
        self._next = 0

    def frame(self, index: int) -> np.ndarray:
        with self._lock:
            if index in self._cache:
                return self._cache[index]
            if self._frames is None or index < self._next:
                self._open()
            while self._next <= index:
                try:
                    img = next(self._frames)
                except StopIteration:
                    raise LabError(f"{self.path}: ends before frame {index}") from None
                self._cache[self._next] = img
                self._cache.pop(self._next - self.CACHE, None)
                self._next += 1
            return self._cache[index]


def video_stream(path: str | Path, times_csv: str | Path | None = None) -> list[Frame]:
    """The frames of a video file with their times: its presentation timestamps (seconds
    from the video's start), or ``times_csv`` (columns frame, t: seconds on the capture's
    clock, one row per frame in presentation order).  Only the container is read here."""
    path = Path(path)
    if not path.is_file():
        raise LabError(f"{path}: no such video file")
    av = _av()
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            pts = sorted(p.pts for p in container.demux(stream) if p.pts is not None)
            base = float(stream.time_base)
    except (av.error.FFmpegError, IndexError) as e:
        raise LabError(f"{path}: not a readable video ({e})") from None
    if not pts:
        raise LabError(f"{path}: the video holds no frames")
    t = np.asarray(pts, np.float64) * base
    if times_csv is not None:
        df = read_table(Path(times_csv), ["frame", "t"])
        if len(df) != len(t) or not np.array_equal(df["frame"].to_numpy(), np.arange(len(t))):
            raise LabError(f"{times_csv}: needs one row per frame of {path.name} (frames "
                           f"0-{len(t) - 1} in order), has {len(df)} rows")
        t = pd.to_numeric(df["t"], errors="coerce").to_numpy(np.float64)
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise LabError(f"{times_csv}: row {bad[0] + 2}: t is not a finite number")
    dup = np.flatnonzero(np.diff(t) <= 0)
    if dup.size:
        raise LabError(f"{path}: frames {dup[0]} and {dup[0] + 1} have the same time "
                       f"({t[dup[0]]:.6f} s); give a timestamps CSV (frame, t)")
    reader = VideoReader(path)
    return [Frame(float(ti), path / f"frame_{i:06d}", source=reader, index=i)
            for i, ti in enumerate(t)]


def stream_from(source: str | Path, time_unit: str = "s", pattern: str | None = None,
                times_csv: str | Path | None = None) -> list[Frame]:
    """A folder of images (:func:`folder_stream`) or a video file (:func:`video_stream`)."""
    source = Path(source)
    if source.suffix.lower() in VIDEO_SUFFIXES and not source.is_dir():
        return video_stream(source, times_csv)
    return folder_stream(source, time_unit, pattern, times_csv)


def bag_stream(reader, topic: str, stamps_ns: list[int]) -> list[Frame]:
    """A bag topic's messages (their sorted header stamps, ns) as a stream read through
    ``reader`` (a :class:`labkit.capture.bags.BagReader`)."""
    dup = np.flatnonzero(np.diff(stamps_ns) <= 0)
    if dup.size:
        raise LabError(f"{reader.bag}: topic {topic}: messages {dup[0] + 1} and {dup[0] + 2} "
                       f"have the same header stamp ({stamps_ns[dup[0]] * 1e-9:.6f} s)")
    source = _BagTopic(reader, topic, stamps_ns)
    return [Frame(s * 1e-9, Path(f"{reader.bag}#{topic}@{s * 1e-9:.6f}"), source=source,
                  index=i) for i, s in enumerate(stamps_ns)]


@dataclass(frozen=True)
class _BagTopic:
    """One topic of a bag as a frame source: frame(index) -> its index-th message's image."""

    reader: object
    topic: str
    stamps_ns: list[int]

    @property
    def origin(self) -> str:
        return f"{self.reader.bag}#{self.topic}"

    def frame(self, index: int) -> np.ndarray:
        return self.reader.image(self.topic, self.stamps_ns[index])


def folder_stream(folder: str | Path, time_unit: str = "s", pattern: str | None = None,
                  times_csv: str | Path | None = None) -> list[Frame]:
    """The image files of ``folder`` with their times, in time order.

    times_csv: a CSV with columns file (a name in the folder) and t (s); otherwise each
    file name's last number (or ``pattern``'s first group) in ``time_unit``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise LabError(f"{folder}: no such image folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise LabError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    if times_csv is not None:
        frames = _times_from_csv(Path(times_csv), folder)
    else:
        frames = _times_from_names(files, time_unit, pattern)
    frames.sort(key=lambda f: f.t)
    times = np.array([f.t for f in frames])
    dup = np.flatnonzero(np.diff(times) <= 0)
    if dup.size:
        a, b = frames[dup[0]], frames[dup[0] + 1]
        raise LabError(f"{folder}: {a.path.name} and {b.path.name} have the same time "
                       f"({a.t:.6f} s); give --time-pattern, or a timestamps CSV")
    return frames


def _times_from_names(files: list[Path], time_unit: str, pattern: str | None) -> list[Frame]:
    if time_unit not in TIME_UNITS:
        raise LabError(f"--time-unit must be one of {', '.join(TIME_UNITS)}, got {time_unit!r}")
    rx = re.compile(pattern) if pattern else None
    if rx is not None and rx.groups < 1:
        raise LabError(f"--time-pattern {pattern!r}: needs one group, e.g. 'img_(\\d+)'")
    out = []
    for f in files:
        value = time_from_name(f.stem, rx)
        if value is None:
            how = f"--time-pattern {pattern!r}" if pattern else "a number"
            raise LabError(f"{f}: the file name holds no time ({how}); name the frames by "
                           "their time or give a timestamps CSV")
        out.append(Frame(value * TIME_UNITS[time_unit], f))
    return out


def _times_from_csv(path: Path, folder: Path) -> list[Frame]:
    df = read_table(path, ["file", "t"])
    t = pd.to_numeric(df["t"], errors="coerce").to_numpy(np.float64)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise LabError(f"{path}: row {bad[0] + 2}: t is not a finite number")
    out = []
    for i, (name, ti) in enumerate(zip(df["file"].astype(str), t, strict=True)):
        f = folder / name
        if not f.is_file():
            raise LabError(f"{path}: row {i + 2}: {f} not found")
        out.append(Frame(float(ti), f))
    return out


# ---------------------------------------------------------------------------------------------
# Thermal frames
# ---------------------------------------------------------------------------------------------
FLIR_APP1 = b"\xff\xe1"  # a FLIR radiometric JPEG keeps its thermal data in APP1 segments
FLIR_MAGIC = b"FLIR\x00"


def is_flir_radiometric(path: Path) -> bool:
    """A JPEG with FLIR's APP1 segments (the FFF records that hold the raw thermal data)."""
    if Path(path).suffix.lower() not in (".jpg", ".jpeg"):
        return False
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    k = head.find(FLIR_APP1)
    while k >= 0:
        if head[k + 4:k + 9] == FLIR_MAGIC:
            return True
        k = head.find(FLIR_APP1, k + 2)
    return False


def read_flir_centikelvin(path: Path) -> np.ndarray:
    """(H, W) uint16 temperature in centikelvin of a FLIR radiometric JPEG: flyr's
    conversion of the raw counts with the file's own Planck constants, emissivity,
    distance and atmosphere."""
    try:
        import flyr
    except ImportError:
        raise LabError(f"{path}: reading FLIR radiometric JPEGs needs flyr: pip install "
                       "flyr (or chinet-lab[flir])") from None
    try:
        kelvin = np.asarray(flyr.unpack(str(path)).kelvin, np.float64)
    except (ValueError, KeyError, OSError, struct.error) as e:
        raise LabError(f"{path}: not a readable FLIR radiometric JPEG ({e})") from None
    if not np.isfinite(kelvin).all() or kelvin.min() < 0 or kelvin.max() > 655.35:
        raise LabError(f"{path}: its temperatures ({np.nanmin(kelvin):.1f}-"
                       f"{np.nanmax(kelvin):.1f} K) do not fit 16-bit centikelvin")
    return np.round(kelvin * 100.0).astype(np.uint16)


def read_source_image(path: Path) -> np.ndarray:
    """Any image the streams hold; TIFF through tifffile (16-bit and float TIFFs that
    OpenCV reads poorly), FLIR radiometric JPEGs through flyr (as centikelvin), the rest
    through OpenCV."""
    if is_flir_radiometric(path):
        return read_flir_centikelvin(path)
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        try:
            return np.asarray(tifffile.imread(path))
        except (OSError, ValueError, tifffile.TiffFileError) as e:
            raise LabError(f"{path}: not a readable TIFF ({e})") from None
    return read_image(path)


def check_thermal_source(path: Path, unit: str) -> None:
    """Refuse a thermal stream whose files cannot be stored in ``unit``: FLIR radiometric
    JPEGs are imported as centikelvin, so the dataset's unit must say so."""
    if unit != "centikelvin" and is_flir_radiometric(path):
        raise LabError(f"{path}: a FLIR radiometric JPEG is imported as temperature in "
                       "centikelvin (flyr, with the file's own Planck constants): give "
                       "--thermal-unit centikelvin")


def thermal_to_layout(image: np.ndarray, path: Path, unit: str) -> np.ndarray:
    """A source thermal frame as the layout's (H, W) uint16 image, in ``unit``.

    agc8: 8-bit frames (colour ones reduced to grey) stored as their 0-255 values; counts,
    centikelvin, celsius: 16-bit single-channel frames as they are (celsius is stored x100;
    a FLIR radiometric JPEG arrives as centikelvin, :func:`read_source_image`).  A frame
    that contradicts the unit (16-bit values under agc8, 8-bit frames under a radiometric
    unit) is refused."""
    if image.ndim == 3:
        if unit != "agc8":
            raise LabError(f"{path}: a {image.shape[2]}-channel thermal frame cannot be "
                           f"{unit}; an 8-bit colour-mapped stream is --thermal-unit agc8")
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    if unit == "agc8":
        if image.dtype != np.uint8:
            raise LabError(f"{path}: --thermal-unit agc8 declared, but the frame is "
                           f"{image.dtype} (max {int(image.max())}): give its radiometric unit "
                           "(counts, centikelvin, celsius)")
        return image.astype(np.uint16)
    if image.dtype == np.uint8:
        raise LabError(f"{path}: an 8-bit thermal frame cannot be {unit}; 8-bit "
                       "automatic-gain frames are --thermal-unit agc8")
    if unit == "celsius" and image.dtype.kind == "f":
        return np.clip(np.round(image * 100.0), 0, 65535).astype(np.uint16)
    if image.dtype != np.uint16:
        raise LabError(f"{path}: thermal frames must be 16-bit (or float celsius), got "
                       f"{image.dtype}")
    return image
