"""The board detections' cache, on OpenCV's own sample images: a second run (or a run on a
copy) takes them from the cache, identical to a fresh detection; a changed image, a
damaged entry or another search is detected again; LABKIT_CACHE=off keeps nothing, and a
cache folder that cannot be written changes nothing but the time."""

import shutil

import cv2
import numpy as np
import pytest

import calib.pipeline as pipeline
from calib import detection_cache
from calib.detect import detect
from calib.targets import parse_target
from tests.conftest import TEST_DATA, run_cli

STEREO = TEST_DATA / "opencv_stereo"
BOARD = parse_target("chessboard:9x6:1.0")
NAMES = ("left01.jpg", "left02.jpg", "left03.jpg")


def _copies(folder):
    folder.mkdir()
    return [str(shutil.copy(STEREO / n, folder / n)) for n in NAMES]


@pytest.fixture
def detections(monkeypatch):
    """detect_all on one core, counting the images the detector itself searched."""
    searched = []
    real = pipeline.detect
    monkeypatch.setattr(pipeline, "detect", lambda image, *a: searched.append(1) or
                        real(image, *a))

    def run(paths, target=BOARD):
        found = pipeline.detect_all(paths, target, False, workers=1, progress=False)
        return [found[p] for p in paths]

    run.searched = searched
    return run


def _same(a, b):
    assert a["size"] == b["size"] and a["error"] == b["error"]
    if a["detection"] is None or b["detection"] is None:
        assert a["detection"] is b["detection"] is None
        return
    for field in ("corners", "ids"):
        x, y = getattr(a["detection"], field), getattr(b["detection"], field)
        assert x.dtype == y.dtype and np.array_equal(x, y)
    assert a["detection"].path == b["detection"].path


def test_a_second_run_and_a_copy_take_the_detections_from_the_cache(detections, tmp_path,
                                                                     monkeypatch):
    monkeypatch.setenv("LABKIT_CACHE", str(tmp_path / "cache"))
    first = detections(_copies(tmp_path / "a"))
    searches = len(detections.searched)  # one search per image and chain
    assert searches >= 3 and all(r["detection"] is not None for r in first)
    for again in (detections(_copies(tmp_path / "b")), detections(_copies(tmp_path / "c"))):
        assert len(detections.searched) == searches
        for a, b in zip(first, again, strict=True):
            _same(a, b)
    # Another target is another search, and so is another version of the detector.
    detections(_copies(tmp_path / "d"), parse_target("chessboard:9x6:0.025"))
    assert len(detections.searched) == 2 * searches
    monkeypatch.setattr(detection_cache, "_detector_digest", lambda: b"another detector")
    detections(_copies(tmp_path / "e"))
    assert len(detections.searched) == 3 * searches


def test_a_changed_image_or_a_damaged_entry_is_detected_again(detections, tmp_path,
                                                              monkeypatch):
    monkeypatch.setenv("LABKIT_CACHE", str(tmp_path / "cache"))
    paths = _copies(tmp_path / "a")
    detections(paths)
    searches = len(detections.searched)
    flipped = cv2.flip(cv2.imread(paths[1]), 1)
    cv2.imwrite(paths[1], flipped)
    again = detections(paths)
    assert len(detections.searched) > searches
    fresh = detect(cv2.imread(paths[1], cv2.IMREAD_UNCHANGED), BOARD, False, "all")
    np.testing.assert_array_equal(again[1]["detection"].corners, fresh.corners)
    entries = sorted((tmp_path / "cache").rglob("*.npz"))
    searches = len(detections.searched)
    assert len(entries) == searches
    for entry in entries:
        entry.write_bytes(entry.read_bytes()[:40])
    repaired = detections(paths)
    assert len(detections.searched) > searches
    for a, b in zip(again, repaired, strict=True):
        _same(a, b)
    searches = len(detections.searched)
    detections(paths)  # the damaged entries were written again
    assert len(detections.searched) == searches


@pytest.mark.parametrize("setting", ["off", "a file"])
def test_no_cache_when_turned_off_or_unwritable(detections, tmp_path, monkeypatch, setting):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    monkeypatch.setenv("LABKIT_CACHE", "off" if setting == "off" else str(blocker))
    paths = _copies(tmp_path / "a")
    first = detections(paths)
    searches = len(detections.searched)
    again = detections(paths)
    assert len(detections.searched) == 2 * searches
    for a, b in zip(first, again, strict=True):
        _same(a, b)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "not-a-folder"]


def test_calibrating_again_writes_the_same_calibration(tmp_path):
    """The command end to end: the second run's detections come from the cache, and its
    calib.yaml is the first's, byte for byte."""
    env = {"LABKIT_CACHE": str(tmp_path / "cache")}
    outs = []
    for run in ("first", "second"):
        out = tmp_path / f"{run}.yaml"
        r = run_cli(["labkit.apps.cli", "calibrate", "--cam0", str(STEREO / "left*.jpg"),
                     "--cam1", str(STEREO / "right*.jpg"), "--target", "chessboard:9x6:1.0",
                     "--out", str(out), "-q"], env=env)
        assert r.returncode == 0, r.stderr
        outs.append(out.read_bytes())
        if run == "first":
            entries = len(list((tmp_path / "cache").rglob("*.npz")))
            assert entries >= 26  # every left and right image
    assert outs[0] == outs[1]
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == entries
