"""Image streams from ROS bags (ROS1 ``.bag``, ROS2 sqlite3 and mcap folders), read with the
``rosbags`` library: ``sensor_msgs/Image`` (mono8, mono16, 16UC1, 8UC1, bgr8, rgb8, bgra8,
rgba8, bayer_*8) and ``sensor_msgs/CompressedImage``, timed by their header stamps."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from labkit.core.errors import LabError

_BAYER = {"bayer_rggb8": cv2.COLOR_BayerRG2BGR, "bayer_bggr8": cv2.COLOR_BayerBG2BGR,
          "bayer_gbrg8": cv2.COLOR_BayerGB2BGR, "bayer_grbg8": cv2.COLOR_BayerGR2BGR}
_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


def read_bag_topics(bag: str | Path, topics: list[str]
                    ) -> dict[str, list[tuple[float, np.ndarray]]]:
    """topic -> [(header stamp s, image)] in time order, for each of ``topics``.  Images are
    as OpenCV holds them: BGR for colour, single-channel uint8 or uint16 otherwise."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise LabError(f"{bag}: no such bag (a ROS1 .bag file or a ROS2 bag folder)")
    out: dict[str, list] = {t: [] for t in topics}
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
            have = {c.topic: c.msgtype for c in reader.connections}
            for t in topics:
                if t not in have:
                    listed = ", ".join(f"{k} ({v})" for k, v in sorted(have.items())) or "none"
                    raise LabError(f"{bag}: no topic {t} (topics: {listed})")
                if have[t] not in _TYPES:
                    raise LabError(f"{bag}: topic {t} is {have[t]}, not an image "
                                   "(sensor_msgs/Image or CompressedImage)")
            conns = [c for c in reader.connections if c.topic in out]
            for conn, _stamp, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                out[conn.topic].append((t, _to_image(bag, conn.topic, msg)))
    except LabError:
        raise
    except Exception as e:  # rosbags raises its own types for unreadable bags
        raise LabError(f"{bag}: not a readable ROS bag ({type(e).__name__}: {e})") from None
    for t, frames in out.items():
        frames.sort(key=lambda f: f[0])
        if not frames:
            raise LabError(f"{bag}: topic {t} has no messages")
    return out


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
