"""The bag reader holds a few images, not the bag: any request order gets the right image."""

import numpy as np
import pytest

from labkit.capture.bags import BagReader
from labkit.capture.streams import bag_stream
from labkit.core.errors import LabError


def _bag(path, n=40):
    """A ROS1 bag of two mono8 topics; message k of /a is filled with k, of /b with 100 + k;
    /b is logged out of stamp order in pairs (stamps k+1 before k)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types

    def image(k, value):
        return T["sensor_msgs/msg/Image"](
            header=T["std_msgs/msg/Header"](seq=k, stamp=T["builtin_interfaces/msg/Time"](
                sec=10 + k, nanosec=500), frame_id="c"), height=4, width=6, encoding="mono8",
            is_bigendian=0, step=6, data=np.full(24, value, np.uint8))

    with Writer(path) as w:
        ca = w.add_connection("/a", "sensor_msgs/msg/Image", typestore=ts)
        cb = w.add_connection("/b", "sensor_msgs/msg/Image", typestore=ts)
        for k in range(n):
            w.write(ca, (10 + k) * 10**9, ts.serialize_ros1(image(k, k), "sensor_msgs/msg/Image"))
            kb = k + 1 if k % 2 == 0 else k - 1
            if kb < n:
                w.write(cb, (10 + k) * 10**9 + 1,
                        ts.serialize_ros1(image(kb, 100 + kb), "sensor_msgs/msg/Image"))


def test_any_order_of_requests_gets_each_frame_with_a_small_cache(tmp_path, monkeypatch):
    pytest.importorskip("rosbags")
    path = tmp_path / "run.bag"
    _bag(path)
    monkeypatch.setattr(BagReader, "CACHE", 4)
    peak = 0
    reader = BagReader(path, ["/a", "/b"])
    stamps = reader.stamps()
    assert stamps["/a"] == [(10 + k) * 10**9 + 500 for k in range(40)]
    a, b = bag_stream(reader, "/a", stamps["/a"]), bag_stream(reader, "/b", stamps["/b"])
    assert a[3].t == pytest.approx(13.0000005)
    order = np.random.default_rng(0).permutation(40)
    for k in [0, 1, 2, 2, 5, 3, *order]:  # forward, repeats, backwards, random
        assert (a[k].read() == k).all()
        assert (b[k].read() == 100 + k).all()
        peak = max(peak, *(len(c) for c in reader._cache.values()))
    assert peak <= 4
    reader.close()


def test_a_bag_without_the_topic_names_the_topics_it_has(tmp_path):
    pytest.importorskip("rosbags")
    path = tmp_path / "run.bag"
    _bag(path, n=3)
    with pytest.raises(LabError, match=r"no topic /c \(topics: /a \(sensor_msgs/msg/Image\)"):
        BagReader(path, ["/a", "/c"]).stamps()
    with pytest.raises(LabError, match="no such bag"):
        BagReader(tmp_path / "missing.bag", ["/a"]).stamps()
