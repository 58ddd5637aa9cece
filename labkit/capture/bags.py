"""Image streams from ROS bags (ROS1 ``.bag``, ROS2 sqlite3 and mcap folders), read with the
``rosbags`` library: ``sensor_msgs/Image`` (mono8, mono16, 16UC1, 8UC1, bgr8, rgb8, bgra8,
rgba8, bayer_*8) and ``sensor_msgs/CompressedImage``, timed by their header stamps.  Frames
are read when they are written, not held: a bag larger than memory imports."""

from __future__ import annotations

import sys
import threading
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from labkit.core.errors import LabError

_BAYER = {"bayer_rggb8": cv2.COLOR_BayerRG2BGR, "bayer_bggr8": cv2.COLOR_BayerBG2BGR,
          "bayer_gbrg8": cv2.COLOR_BayerGB2BGR, "bayer_grbg8": cv2.COLOR_BayerGR2BGR}
_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


class BagReader:
    """The image messages of some topics of one bag, without holding them: :meth:`stamps`
    reads the bag once for the header stamps; :meth:`image` then serves (topic, stamp) by
    reading the bag forward, keeping the last CACHE images of each topic (a frame paired
    twice, or asked for slightly out of order, is served from there).  An image older than
    that makes it read the bag again from its start.  Thread-safe (one reader, locked).
    Images are as OpenCV holds them: BGR for colour, single-channel uint8 or uint16
    otherwise."""

    CACHE = 32

    def __init__(self, bag: str | Path, topics: list[str]):
        self.bag, self.topics = Path(bag), list(topics)
        self._lock = threading.Lock()
        self._reader = self._messages = None
        self._cache: dict[str, OrderedDict[int, np.ndarray]] = {}

    def _open(self):
        """(AnyReader, its connections of our topics), the topics checked."""
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        if not self.bag.exists():
            raise LabError(f"{self.bag}: no such bag (a ROS1 .bag file or a ROS2 bag folder)")
        reader = AnyReader([self.bag], default_typestore=get_typestore(Stores.ROS1_NOETIC))
        reader.open()
        have = {c.topic: c.msgtype for c in reader.connections}
        for t in self.topics:
            if t not in have:
                reader.close()
                listed = ", ".join(f"{k} ({v})" for k, v in sorted(have.items())) or "none"
                raise LabError(f"{self.bag}: no topic {t} (topics: {listed})")
            if have[t] not in _TYPES:
                reader.close()
                raise LabError(f"{self.bag}: topic {t} is {have[t]}, not an image "
                               "(sensor_msgs/Image or CompressedImage)")
        return reader, [c for c in reader.connections if c.topic in self.topics]

    def _guarded(self, fn):
        try:
            return fn()
        except LabError:
            raise
        except Exception as e:  # rosbags raises its own types for unreadable bags
            raise LabError(f"{self.bag}: not a readable ROS bag ({type(e).__name__}: {e})"
                           ) from None

    def stamps(self) -> dict[str, list[int]]:
        """topic -> header stamps (ns) of its messages, sorted."""
        def read():
            reader, conns = self._open()
            out: dict[str, list[int]] = {t: [] for t in self.topics}
            try:
                for conn, _t, raw in reader.messages(connections=conns):
                    out[conn.topic].append(_stamp_ns(reader.deserialize(raw, conn.msgtype)))
            finally:
                reader.close()
            return out

        out = self._guarded(read)
        for t, stamps in out.items():
            if not stamps:
                raise LabError(f"{self.bag}: topic {t} has no messages")
            stamps.sort()
        return out

    def image(self, topic: str, stamp_ns: int) -> np.ndarray:
        with self._lock:
            return self._guarded(lambda: self._find(topic, stamp_ns))

    def _find(self, topic: str, stamp_ns: int) -> np.ndarray:
        for attempt in range(2):
            cached = self._cache.get(topic, {}).get(stamp_ns)
            if cached is not None:
                return cached
            if self._messages is None or attempt == 1:
                self.close()
                self._reader, conns = self._open()
                self._messages = self._reader.messages(connections=conns)
                self._cache = {t: OrderedDict() for t in self.topics}
            for conn, _t, raw in self._messages:
                msg = self._reader.deserialize(raw, conn.msgtype)
                key = _stamp_ns(msg)
                cache = self._cache[conn.topic]
                cache[key] = _to_image(self.bag, conn.topic, msg)
                if len(cache) > self.CACHE:
                    cache.popitem(last=False)
                if conn.topic == topic and key == stamp_ns:
                    return cache[key]
        raise LabError(f"{self.bag}: topic {topic}: no message stamped {stamp_ns * 1e-9:.6f} s")

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
        self._reader = self._messages = None


def _to_image(bag: Path, topic: str, msg) -> np.ndarray:
    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise LabError(f"{bag}: topic {topic}: a compressed image ({msg.format}) that "
                           "does not decode")
        return img
    enc = msg.encoding.lower()
    data = np.asarray(msg.data, np.uint8)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    depth = {"mono8": (np.uint8, 1), "8uc1": (np.uint8, 1), "mono16": (np.uint16, 1),
             "16uc1": (np.uint16, 1), "bgr8": (np.uint8, 3), "rgb8": (np.uint8, 3),
             "bgra8": (np.uint8, 4), "rgba8": (np.uint8, 4), **{k: (np.uint8, 1)
                                                                 for k in _BAYER}}.get(enc)
    if depth is None:
        raise LabError(f"{bag}: topic {topic}: image encoding {msg.encoding!r} is not read "
                       f"(mono8, mono16, 16UC1, 8UC1, bgr8, rgb8, bgra8, rgba8, bayer_*8)")
    dtype, ch = depth
    row = w * ch * np.dtype(dtype).itemsize
    if step < row or data.size < step * h:
        raise LabError(f"{bag}: topic {topic}: an image of {data.size} bytes cannot be "
                       f"{w}x{h} {msg.encoding} (step {step})")
    rows = data[:step * h].reshape(h, step)[:, :row]
    img = rows.copy().view(dtype)
    if dtype == np.uint16 and bool(msg.is_bigendian) == (sys.byteorder == "little"):
        img = img.byteswap()
    img = img.reshape(h, w, ch) if ch > 1 else img.reshape(h, w)
    if enc == "rgb8":
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if enc == "rgba8":
        return cv2.cvtColor(img, cv2.COLOR_RGBA2BGR)
    if enc == "bgra8":
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if enc in _BAYER:
        return cv2.cvtColor(img, _BAYER[enc])
    return img
