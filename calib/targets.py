"""Calibration targets: parsing ``KIND:COLSxROWS:SIZE[...]`` specs and their object points."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from calib import CalibError

KINDS = ("chessboard", "circles", "acircles", "charuco")


@dataclass(frozen=True)
class Target:
    """A planar target.  cols x rows: inner corners (chessboard), circles per row x rows
    (circles, acircles) or squares (charuco).  size: square or circle spacing, in the unit
    of the output translations (metres in dataset mode).  marker, dictionary: ChArUco only."""

    kind: str
    cols: int
    rows: int
    size: float
    marker: float = 0.0
    dictionary: str = ""

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(cols, rows) as OpenCV's detectors take it."""
        return self.cols, self.rows

    def object_points(self) -> np.ndarray:
        """(N, 3) float32 target points (board frame, z = 0) in OpenCV's detection order."""
        if self.kind == "charuco":
            return self.charuco_board().getChessboardCorners().astype(np.float32)
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        i, j = i.ravel().astype(np.float64), j.ravel().astype(np.float64)
        if self.kind == "acircles":
            # OpenCV's asymmetric grid: each row is offset by half a spacing.
            x, y = (2 * i + j % 2) * self.size, j * self.size
        else:
            x, y = i * self.size, j * self.size
        return np.column_stack([x, y, np.zeros_like(x)]).astype(np.float32)

    def charuco_board(self):
        import cv2

        name = self.dictionary.upper()
        if not name.startswith("DICT_"):
            name = "DICT_" + name
        if not hasattr(cv2.aruco, name):
            raise CalibError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.size, self.marker, d)


def parse_target(spec: str) -> Target:
    """``chessboard:9x6:0.025``, ``circles:4x11:0.02``, ``acircles:4x11:0.04`` or
    ``charuco:COLSxROWS:SQUARE:MARKER:DICT`` -> Target."""
    parts = spec.split(":")
    usage = ("expected KIND:COLSxROWS:SIZE (KIND chessboard|circles|acircles) or "
             "charuco:COLSxROWS:SQUARE:MARKER:DICT")
    if len(parts) < 3 or parts[0] not in KINDS:
        raise CalibError(f"target {spec!r}: {usage}")
    kind = parts[0]
    try:
        cols, rows = (int(v) for v in parts[1].lower().split("x"))
        size = float(parts[2])
        marker = float(parts[3]) if kind == "charuco" else 0.0
        dictionary = parts[4] if kind == "charuco" else ""
    except (ValueError, IndexError):
        raise CalibError(f"target {spec!r}: {usage}") from None
    if (kind == "charuco") != (len(parts) == 5) or (kind != "charuco" and len(parts) != 3):
        raise CalibError(f"target {spec!r}: {usage}")
    if cols < 2 or rows < 2 or not size > 0 or (kind == "charuco" and not 0 < marker < size):
        raise CalibError(f"target {spec!r}: sizes must be positive, at least 2x2 (and the "
                         "ChArUco marker smaller than the square)")
    return Target(kind, cols, rows, size, marker, dictionary)


def board_yaml(target: Target, rigid_body: str, markers: dict[str, list[float]] | None
               ) -> str:
    """calib/board.yaml's text, the file :func:`read_board_yaml` reads: the target, its
    rigid body's name and its mocap markers in the board frame (m), if any."""
    doc = {"target": target.kind, "cols": target.cols, "rows": target.rows,
           "square": target.size}
    if target.kind == "charuco":
        doc.update(marker=target.marker, dictionary=target.dictionary)
    doc.update(units="m", rigid_body=rigid_body,
               frame="OpenCV object points: first inner corner at the origin, x along "
                     "columns, y along rows, z into the board")
    if markers:
        doc["markers"] = markers
    return yaml.safe_dump(doc, sort_keys=False)


def read_board_yaml(path: str | Path) -> tuple[Target, dict[str, np.ndarray], str]:
    """calib/board.yaml -> (target, mocap marker positions in the board frame (m), rigid
    body name)."""
    path = Path(path)
    if not path.is_file():
        raise CalibError(f"{path}: file not found (the dataset's calibration target)")
    try:
        doc = yaml.safe_load(path.read_text())
        spec = f"{doc['target']}:{doc['cols']}x{doc['rows']}:{doc['square']}"
        if doc["target"] == "charuco":
            spec += f":{doc['marker']}:{doc['dictionary']}"
        markers = {k: np.asarray(v, np.float64) for k, v in (doc.get("markers") or {}).items()}
    except (yaml.YAMLError, KeyError, TypeError) as e:
        raise CalibError(f"{path}: expected target, cols, rows, square (and markers) ({e})") \
            from None
    return parse_target(spec), markers, str(doc.get("rigid_body", "CalibBoard"))
