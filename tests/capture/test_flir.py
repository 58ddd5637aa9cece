"""FLIR radiometric JPEGs: written here from the FFF layout that exiftool documents (FLIR
tags: the APP1 "FLIR" segments, the FFF header, the record directory, RawData and
CameraInfo), read through flyr, stored as centikelvin, and checked against the Planck
equation itself."""

import struct

import cv2
import numpy as np
import pytest

from labkit.capture.streams import (
    check_thermal_source,
    is_flir_radiometric,
    read_source_image,
    thermal_to_layout,
)
from labkit.core.errors import LabError

# Planck constants of a FLIR camera (exiftool's PlanckR1, B, F, O, R2 tags).
R1, B, F, O, R2 = 14906.216, 1396.5, 1.0, -7261, 0.012545258


def _raw_counts(kelvin: np.ndarray) -> np.ndarray:
    """The camera's raw counts of an object at ``kelvin`` seen with emissivity 1, no
    atmosphere and no window: raw = R1 / (R2 (exp(B / T) - F)) - O."""
    return np.round(R1 / (R2 * (np.exp(B / kelvin) - F)) - O).astype(np.uint16)


def _planck_kelvin(raw: np.ndarray) -> np.ndarray:
    return B / np.log(R1 / (R2 * (raw.astype(np.float64) + O)) + F)


def _record(kind: int, offset: int, length: int) -> bytes:
    """A 32-byte record directory entry: type, subtype, version, index, offset, length,
    parent, object, checksum (big-endian)."""
    return struct.pack(">HHIIIIIII", kind, 3 if kind == 1 else 1, 100, 1, offset, length,
                       0, 0, 0)


def _camera_info() -> bytes:
    info = bytearray(832)
    for at, value in ((32, 1.0), (36, 0.0), (40, 293.15), (44, 293.15), (48, 293.15),
                      (52, 1.0), (60, 0.0), (88, R1), (92, B), (96, F), (112, 0.006569),
                      (116, 0.01262), (120, -0.002276), (124, -0.00667), (128, 1.9),
                      (780, R2)):
        struct.pack_into("<f", info, at, value)
    struct.pack_into("<i", info, 776, O)
    return bytes(info)


def write_flir_jpeg(path, raw: np.ndarray) -> None:
    """A FLIR radiometric JPEG of ``raw`` (H, W) uint16 counts: a visible JPEG whose APP1
    segments carry an FFF file with a RawData record (a PNG whose 16-bit values are stored
    byte-swapped, as FLIR cameras do) and a CameraInfo record."""
    h, w = raw.shape
    ok, png = cv2.imencode(".png", raw.byteswap())
    raw_record = struct.pack("<HHH", 2, w, h).ljust(32, b"\0") + png.tobytes()
    info = _camera_info()
    # Four directory entries at 0x40, the first two in use: flyr reads entry k at 32 k
    # from the FFF start (not from the directory's offset), so its entries 2 and 3 are
    # these two, where a reader of the layout finds them too.
    start = 0x40 + 4 * 32
    records = _record(1, start, len(raw_record)) + _record(
        32, start + len(raw_record), len(info)) + _record(0, 0, 0) * 2
    header = b"FFF\0" + b"labkit test\0".ljust(16, b"\0") + struct.pack(">III", 100, 0x40, 4)
    fff = header.ljust(0x40, b"\0") + records + raw_record + info
    chunks = [fff[i:i + 65000] for i in range(0, len(fff), 65000)]
    app1 = b"".join(b"\xff\xe1" + struct.pack(">H", len(c) + 10) + b"FLIR\0" +
                    bytes([1, k, len(chunks) - 1]) + c for k, c in enumerate(chunks))
    ok, jpg = cv2.imencode(".jpg", np.full((h, w, 3), 128, np.uint8))
    jpg = jpg.tobytes()
    path.write_bytes(jpg[:2] + app1 + jpg[2:])


def test_a_flir_jpeg_becomes_centikelvin_by_the_planck_equation(tmp_path):
    pytest.importorskip("flyr", reason="flyr reads FLIR JPEGs: pip install flyr "
                                       "(chinet-lab[flir]); not part of the dev set")
    kelvin = np.linspace(280.0, 320.0, 60 * 80).reshape(60, 80)
    raw = _raw_counts(kelvin)
    path = tmp_path / "ir_000123.jpg"
    write_flir_jpeg(path, raw)
    assert is_flir_radiometric(path)
    image = thermal_to_layout(read_source_image(path), path, "centikelvin")
    assert image.dtype == np.uint16 and image.shape == (60, 80)
    np.testing.assert_array_equal(image, np.round(100 * _planck_kelvin(raw)))
    assert abs(image.astype(float) / 100 - kelvin).max() < 0.02  # the counts' quantisation


def test_a_flir_jpeg_needs_the_centikelvin_unit_and_a_plain_jpeg_is_not_one(tmp_path):
    path = tmp_path / "ir.jpg"
    write_flir_jpeg(path, np.full((8, 8), 14000, np.uint16))
    with pytest.raises(LabError, match="--thermal-unit centikelvin"):
        check_thermal_source(path, "counts")
    check_thermal_source(path, "centikelvin")
    plain = tmp_path / "vis.jpg"
    cv2.imwrite(str(plain), np.zeros((8, 8, 3), np.uint8))
    assert not is_flir_radiometric(plain)
    check_thermal_source(plain, "counts")
