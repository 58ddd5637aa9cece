"""OptiTrack Motive CSV exports: a writer (the simulator's) and a reader.

Layout of a Format Version 1.2x export (see ../shared/data/motive for a real one):

    line 1   Format Version,1.23,Take Name,...,Rotation Type,Quaternion,Length Units,Millimeters,...
    line 2   (blank)
    line 3   ,Type,Rigid Body,...,Rigid Body Marker,...,Marker,...
    line 4   ,Name,Jason1,...,Jason1:Marker1,...
    line 5   ,ID,...
    line 6   ,,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,...
    line 7   Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,...
    data     frame, time, values; blank cells where a body or marker was occluded

Motive's world is Y-up; positions are in the export's length unit; quaternions are X,Y,Z,W.
The reader returns metres and (w, x, y, z), in Motive's world frame.
"""

from __future__ import annotations

import csv
import io
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labkit import geometry as geo
from labkit.errors import LabkitError
from labkit.fileio import atomic_path

log = logging.getLogger(__name__)

LENGTH_UNITS = {"Meters": 1.0, "Centimeters": 0.01, "Millimeters": 0.001}


@dataclass
class RigidBodyTrack:
    """One rigid body over time, Motive world frame.  position: (N, 3) m; quat: (N, 4)
    (w, x, y, z); NaN rows where Motive lost it.  markers: name -> (N, 3) m expected
    positions of its markers (the "Rigid Body Marker" columns)."""

    name: str
    position: np.ndarray
    quat: np.ndarray
    markers: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.position).all(1) & np.isfinite(self.quat).all(1)

    @property
    def T_world_body(self) -> np.ndarray:
        """(N, 4, 4) world-from-body transforms, NaN where invalid."""
        T = np.full((len(self.position), 4, 4), np.nan)
        ok = self.valid
        T[ok] = geo.pose_to_transform(self.position[ok], self.quat[ok])
        return T


@dataclass
class MotiveTake:
    """A parsed export: frame numbers, times (s, mocap clock), rigid bodies, labelled markers
    (name -> (N, 3) m), and the header's key/value pairs (strings, e.g. Capture Start Time)."""

    frame: np.ndarray
    time: np.ndarray
    rigid_bodies: dict[str, RigidBodyTrack]
    markers: dict[str, np.ndarray]
    header: dict[str, str]

    @property
    def frame_rate(self) -> float:
        return float(self.header.get("Export Frame Rate") or self.header["Capture Frame Rate"])

    def rigid_body(self, name: str) -> RigidBodyTrack:
        if name not in self.rigid_bodies:
            have = ", ".join(self.rigid_bodies) or "none"
            raise LabkitError(f"rigid body {name!r} is not in the export (rigid bodies: {have})")
        return self.rigid_bodies[name]


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------
def _fmt(v: float) -> str:
    return "" if not np.isfinite(v) else f"{v:.6f}"


def write_motive_csv(path: str | Path, time: np.ndarray, bodies: list[RigidBodyTrack],
                     markers: dict[str, np.ndarray], frame_rate: float, take_name: str,
                     start_time: str, unit: str = "Millimeters") -> None:
    """Write a Format Version 1.23 export (quaternion rotations, Global space), atomically.

    time: (N,) s; bodies/markers in metres, Motive world (Y up); NaN -> blank cell.
    """
    scale = 1.0 / LENGTH_UNITS[unit]
    n = len(time)
    head = ["Format Version", "1.23", "Take Name", take_name, "Take Notes", "",
            "Capture Frame Rate", f"{frame_rate:.6f}", "Export Frame Rate", f"{frame_rate:.6f}",
            "Capture Start Time", start_time, "Capture Start Frame", "0",
            "Total Frames in Take", str(n), "Total Exported Frames", str(n),
            "Rotation Type", "Quaternion", "Length Units", unit, "Coordinate Space", "Global"]
    types, names, ids, kinds, axes, cols = [], [], [], [], [], []
    for b_i, b in enumerate(bodies):
        rb_id = f"{0xA000 + b_i:032X}"
        types += ["Rigid Body"] * 7
        names += [b.name] * 7
        ids += [rb_id] * 7
        kinds += ["Rotation"] * 4 + ["Position"] * 3
        axes += ["X", "Y", "Z", "W", "X", "Y", "Z"]
        q = b.quat
        cols += [q[:, 1], q[:, 2], q[:, 3], q[:, 0]] + [b.position[:, k] * scale for k in range(3)]
        for m_name, m in b.markers.items():
            types += ["Rigid Body Marker"] * 3
            names += [f"{b.name}:{m_name}"] * 3
            ids += [rb_id] * 3
            kinds += ["Position"] * 3
            axes += ["X", "Y", "Z"]
            cols += [m[:, k] * scale for k in range(3)]
    for m_i, (m_name, m) in enumerate(markers.items()):
        types += ["Marker"] * 3
        names += [m_name] * 3
        ids += [f"{0xB000 + m_i:032X}"] * 3
        kinds += ["Position"] * 3
        axes += ["X", "Y", "Z"]
        cols += [m[:, k] * scale for k in range(3)]
    data = np.stack(cols, axis=1) if cols else np.zeros((n, 0))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow(head)
    w.writerow([])
    w.writerow(["", "Type", *types])
    w.writerow(["", "Name", *names])
    w.writerow(["", "ID", *ids])
    w.writerow(["", "", *kinds])
    w.writerow(["Frame", "Time (Seconds)", *axes])
    for i in range(n):
        w.writerow([str(i), f"{time[i]:.6f}", *(_fmt(v) for v in data[i])])
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")


# ---------------------------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------------------------
def _find_row(rows: list[list[str]], label: str, col: int) -> int:
    for i, r in enumerate(rows):
        if len(r) > col and r[col].strip() == label:
            return i
    return -1


def read_motive_csv(path: str | Path) -> MotiveTake:
    """Parse a Motive CSV export (quaternion rotations) into metres and (w, x, y, z).

    Header rows are found by their content (Type / Name / ID / Frame rows), not by position.
    Blank cells become NaN; a truncated last line is dropped with a warning.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise LabkitError(f"{path}: cannot read ({e})") from None
    lines = text.splitlines()
    head_rows = list(csv.reader(lines[:12]))
    if not head_rows or not head_rows[0] or head_rows[0][0].strip() != "Format Version":
        raise LabkitError(f"{path}: not a Motive CSV export (first cell is not "
                          "'Format Version')")
    first = head_rows[0]
    header = {first[i].strip(): first[i + 1].strip() for i in range(0, len(first) - 1, 2)}
    r_type = _find_row(head_rows, "Type", 1)
    r_name = _find_row(head_rows, "Name", 1)
    r_frame = _find_row(head_rows, "Frame", 0)
    if min(r_type, r_name, r_frame) < 0:
        raise LabkitError(f"{path}: header rows Type / Name / Frame not found")
    unit = header.get("Length Units")
    if unit is None:
        raise LabkitError(f"{path}: the first line states no 'Length Units' (Meters, "
                          "Centimeters or Millimeters); without it positions are ambiguous")
    if unit not in LENGTH_UNITS:
        raise LabkitError(f"{path}: Length Units {unit!r} not one of {', '.join(LENGTH_UNITS)}")
    if header.get("Rotation Type", "Quaternion") != "Quaternion":
        raise LabkitError(f"{path}: Rotation Type {header['Rotation Type']!r}: only quaternion "
                          "exports are read in this version")
    scale = LENGTH_UNITS[unit]
    types, names = head_rows[r_type], head_rows[r_name]
    axes = head_rows[r_frame]
    ncol = len(axes)
    for r in range(r_type, r_frame):
        if len(head_rows[r]) != ncol:
            raise LabkitError(f"{path}: header line {r + 1} has {len(head_rows[r])} cells, the "
                              f"Frame line has {ncol}: the columns cannot be assigned")
    body = [ln for ln in lines[r_frame + 1:] if ln.strip()]
    rows = list(csv.reader(body))
    if rows and len(rows[-1]) < ncol:
        log.warning("%s: last line is truncated (%d of %d cells); dropped", path,
                    len(rows[-1]), ncol)
        rows = rows[:-1]
    bad = [i for i, r in enumerate(rows) if len(r) != ncol]
    if bad:
        raise LabkitError(f"{path}: line {r_frame + 2 + bad[0]} has {len(rows[bad[0]])} cells, "
                          f"the header has {ncol}")
    try:
        arr = np.array([[float(c) if c.strip() else np.nan for c in r] for r in rows],
                       dtype=np.float64).reshape(len(rows), ncol)
    except ValueError as e:
        raise LabkitError(f"{path}: non-numeric cell in the data ({e})") from None
    if np.isinf(arr).any():
        i = int(np.argwhere(np.isinf(arr))[0, 0])
        raise LabkitError(f"{path}: line {r_frame + 2 + i} has an infinite value")
    bad = np.flatnonzero(~np.isfinite(arr[:, :2]).all(1))
    if bad.size:
        raise LabkitError(f"{path}: line {r_frame + 2 + bad[0]} has no frame number or time")
    bodies: dict[str, RigidBodyTrack] = {}
    markers: dict[str, np.ndarray] = {}
    c = 2
    while c < ncol:
        kind = types[c].strip() if c < len(types) else ""
        name = names[c].strip() if c < len(names) else ""
        if kind == "Rigid Body" and axes[c:c + 7] == ["X", "Y", "Z", "W", "X", "Y", "Z"]:
            q = arr[:, c:c + 4][:, [3, 0, 1, 2]]
            norm = np.linalg.norm(q, axis=1)
            bad = np.flatnonzero(np.isfinite(norm) & (np.abs(norm - 1) > 1e-3))
            if bad.size:
                raise LabkitError(f"{path}: line {r_frame + 2 + bad[0]}: rigid body {name!r} "
                                  f"has a quaternion of norm {norm[bad[0]]:.4f}, not 1")
            pos = arr[:, c + 4:c + 7] * scale
            lost = ~(np.isfinite(q).all(1) & np.isfinite(pos).all(1))
            q[lost], pos[lost] = np.nan, np.nan  # a partly blank row is an occlusion
            bodies[name] = RigidBodyTrack(name, pos, q)
            c += 7
        elif kind in ("Rigid Body Marker", "Marker") and axes[c:c + 3] == ["X", "Y", "Z"]:
            pos = arr[:, c:c + 3] * scale
            if kind == "Marker":
                markers[name] = pos
            else:
                owner, _, m_name = name.partition(":")
                if owner in bodies:
                    bodies[owner].markers[m_name or name] = pos
            c += 3
        else:
            c += 1  # columns we do not use (e.g. Mean Marker Error)
    return MotiveTake(arr[:, 0].astype(np.int64), arr[:, 1], bodies, markers, header)
