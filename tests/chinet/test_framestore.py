"""The frame store: what it maps equals what OpenCV decodes; it is reused, renewed when the
masked images change, and rebuilt (with a warning) when a file of it is damaged."""

import logging
import os

import cv2
import numpy as np
import pytest

from chinet import framestore
from chinet.framestore import frames_in_memory, stored_frames

SIZE = (24, 16)  # (W, H) input size


@pytest.fixture
def masked(tmp_path):
    """A sequence folder with frames.csv and 5 masked pairs (frame 2 has none)."""
    rng = np.random.default_rng(0)
    seq = tmp_path / "00"
    (seq / "masked" / "rgb").mkdir(parents=True)
    (seq / "masked" / "lwir").mkdir(parents=True)
    (seq / "frames.csv").write_text("frame\n" + "".join(f"{i}\n" for i in range(5)))
    pairs = []
    for i in range(5):
        if i == 2:
            pairs.append(None)
            continue
        rgb_p = seq / "masked" / "rgb" / f"{i:06d}.png"
        lwir_p = seq / "masked" / "lwir" / f"{i:06d}.png"
        cv2.imwrite(str(rgb_p), rng.integers(0, 256, (48, 72, 3), dtype=np.uint8))
        cv2.imwrite(str(lwir_p), rng.integers(0, 65536, (40, 60), dtype=np.uint16))
        pairs.append((rgb_p, lwir_p))
    return seq, pairs


def _opencv(pairs):
    """The frames as OpenCV decodes and resizes them, by hand."""
    rgb, lwir = [], []
    for p in pairs:
        if p is None:
            rgb.append(np.zeros((SIZE[1], SIZE[0], 3), np.uint8))
            lwir.append(np.zeros((SIZE[1], SIZE[0]), np.uint16))
            continue
        bgr = cv2.imread(str(p[0]), cv2.IMREAD_COLOR)
        rgb.append(cv2.resize(bgr[..., ::-1], SIZE, interpolation=cv2.INTER_AREA))
        lwir.append(cv2.resize(cv2.imread(str(p[1]), cv2.IMREAD_UNCHANGED), SIZE,
                               interpolation=cv2.INTER_AREA))
    return np.stack(rgb), np.stack(lwir)


def test_the_store_maps_what_opencv_decodes_and_is_reused(masked, tmp_path, monkeypatch):
    seq, pairs = masked
    store = tmp_path / "store"
    rgb, lwir = stored_frames(store, "00", seq / "frames.csv", pairs, SIZE)
    want_rgb, want_lwir = _opencv(pairs)
    assert isinstance(rgb, np.memmap) and not rgb.flags.writeable
    np.testing.assert_array_equal(rgb, want_rgb)
    np.testing.assert_array_equal(lwir, want_lwir)
    mem_rgb, mem_lwir = frames_in_memory(pairs, SIZE)
    np.testing.assert_array_equal(mem_rgb, want_rgb)
    np.testing.assert_array_equal(mem_lwir, want_lwir)

    def no_decoding(*_):
        raise AssertionError("the second open decoded a frame")

    monkeypatch.setattr(framestore, "decode_frame", no_decoding)
    again, _ = stored_frames(store, "00", seq / "frames.csv", pairs, SIZE)
    np.testing.assert_array_equal(again, want_rgb)
    assert len(list(store.iterdir())) == 1


def test_new_masks_give_a_new_entry_and_the_old_one_goes(masked, tmp_path):
    seq, pairs = masked
    store = tmp_path / "store"
    stored_frames(store, "00", seq / "frames.csv", pairs, SIZE)
    (old,) = store.iterdir()
    cv2.imwrite(str(pairs[0][0]), np.full((48, 72, 3), 200, np.uint8))  # `labkit mask` again
    st = pairs[0][0].stat()
    os.utime(pairs[0][0], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    rgb, _ = stored_frames(store, "00", seq / "frames.csv", pairs, SIZE)
    assert (rgb[0] == 200).all()
    (new,) = store.iterdir()
    assert new != old
    stored_frames(store, "00", seq / "frames.csv", pairs, (12, 8))  # another input size
    assert len(list(store.iterdir())) == 2  # kept beside the first size


@pytest.mark.parametrize("damage", ["truncate", "flip", "header"])
def test_a_damaged_store_file_is_rebuilt_with_a_warning(masked, tmp_path, damage, caplog):
    seq, pairs = masked
    store = tmp_path / "store"
    stored_frames(store, "00", seq / "frames.csv", pairs, SIZE)
    (entry,) = store.iterdir()
    f = entry / "rgb.npy"
    data = bytearray(f.read_bytes())
    if damage == "truncate":
        data = data[:len(data) // 2]
    elif damage == "flip":
        data[-1] ^= 0xFF  # a pixel of the last frame, one of the checked ones
    else:
        data[:6] = b"garbag"
    f.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="chinet.framestore"):
        rgb, _ = stored_frames(store, "00", seq / "frames.csv", pairs, SIZE)
    assert "rebuilding" in caplog.text and str(entry) in caplog.text
    np.testing.assert_array_equal(rgb, _opencv(pairs)[0])


def test_a_reader_that_must_not_build_finds_no_entry(masked, tmp_path):
    seq, pairs = masked
    with pytest.raises(FileNotFoundError):
        stored_frames(tmp_path / "store", "00", seq / "frames.csv", pairs, SIZE, build=False)
