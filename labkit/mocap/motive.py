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
import datetime
import io
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labkit.core import geometry as geo
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_path

log = logging.getLogger(__name__)

LENGTH_UNITS = {"Meters": 1.0, "Centimeters": 0.01, "Millimeters": 0.001}
EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def euler_to_quat(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(N, 3) Motive Euler columns (rotation about X, Y, Z in that column order, degrees;
    intrinsic, applied in ``order``) -> (N, 4) (w, x, y, z); NaN rows stay NaN."""
    from scipy.spatial.transform import Rotation

    out = np.full((len(angles_deg), 4), np.nan)
    ok = np.isfinite(angles_deg).all(1)
    if ok.any():
        idx = ["XYZ".index(a) for a in order]
        out[ok] = geo.matrix_to_quat(
            Rotation.from_euler(order, angles_deg[ok][:, idx], degrees=True).as_matrix())
    return out


def quat_to_euler(quat: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`euler_to_quat`: (N, 4) (w, x, y, z) -> (N, 3) degrees in X, Y, Z
    column order."""
    from scipy.spatial.transform import Rotation

    out = np.full((len(quat), 3), np.nan)
    ok = np.isfinite(quat).all(1)
    if ok.any():
        ang = Rotation.from_matrix(geo.quat_to_matrix(quat[ok])).as_euler(order, degrees=True)
        cols = np.empty_like(ang)
        cols[:, ["XYZ".index(a) for a in order]] = ang
        out[ok] = cols
    return out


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
    (name -> (N, 3) m), the header's key/value pairs (strings, e.g. Capture Start Time) and
    the file it came from (for messages)."""

    frame: np.ndarray
    time: np.ndarray
    rigid_bodies: dict[str, RigidBodyTrack]
    markers: dict[str, np.ndarray]
    header: dict[str, str]
    path: Path | None = None

    @property
    def frame_rate(self) -> float:
        return float(self.header.get("Export Frame Rate") or self.header["Capture Frame Rate"])

    def rigid_body(self, name: str) -> RigidBodyTrack:
        if name not in self.rigid_bodies:
            have = ", ".join(self.rigid_bodies) or "none"
            where = f"{self.path}: " if self.path else ""
            raise LabError(f"{where}rigid body {name!r} is not in the export (rigid bodies: "
                           f"{have}); name the lab's rigid body, or export it from Motive")
        return self.rigid_bodies[name]


# Motive writes Capture Start Time as a local 12-hour wall clock with milliseconds, and the
# AM/PM marker in the operating system's language ("PM", "下午", ...).
_START_TIME = re.compile(r"(\d{4})-(\d{2})-(\d{2})\s+(\d{1,2})\.(\d{2})\.(\d{2})"
                         r"(?:\.(\d{1,6}))?\s*(\S*)")
_PM = {"pm", "p.m.", "下午", "午後", "오후", "nachm.", "ip."}
_AM = {"am", "a.m.", "上午", "午前", "오전", "vorm.", "ap.", ""}


def read_motive_header(path: str | Path) -> dict[str, str]:
    """The first line's key/value pairs of a Motive CSV export (Take Name, Capture Start
    Time, ...), without reading its data."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(1 << 20)  # the header rows, however many markers
    except OSError as e:
        raise LabError(f"{path}: cannot read ({e})") from None
    return _read_header(path, data).fields


def take_start_s(header: dict[str, str], where: str | Path) -> tuple[float, str]:
    """(When a take started, s; how it is known) from its header: ``Capture Start Frame``
    / ``Capture Frame Rate`` (Motive's own frame clock: exact between takes of one Motive
    session) when the frame is given and not 0, else ``Capture Start Time`` (the PC's wall
    clock to 1 ms, as seconds since 2000-01-01).  Only differences between takes mean
    anything.  where: the file, for messages."""
    h = header
    frame, rate = h.get("Capture Start Frame", ""), h.get("Capture Frame Rate", "")
    try:
        if float(frame) > 0 and float(rate) > 0:
            return float(frame) / float(rate), "Capture Start Frame"
    except ValueError:
        pass
    m = _START_TIME.fullmatch(h.get("Capture Start Time", "").strip())
    if m is None or m.group(8).lower() not in _PM | _AM:
        raise LabError(f"{where}: no Capture Start Frame, and Capture Start Time "
                       f"{h.get('Capture Start Time', '')!r} is not Motive's 'YYYY-MM-DD "
                       "hh.mm.ss.fff AM/PM': the take's start is not known (give "
                       "--time-offset, or export the take with its header)")
    y, mo, d, hh, mi, ss = (int(m.group(k)) for k in range(1, 7))
    if m.group(8):  # a 12-hour clock
        hh = hh % 12 + (12 if m.group(8).lower() in _PM else 0)
    day = (datetime.date(y, mo, d) - datetime.date(2000, 1, 1)).days * 86400.0
    return day + hh * 3600 + mi * 60 + ss + float(f"0.{m.group(7) or 0}"), "Capture Start Time"


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------
def write_motive_csv(path: str | Path, time: np.ndarray, bodies: list[RigidBodyTrack],
                     markers: dict[str, np.ndarray], frame_rate: float, take_name: str,
                     start_time: str, unit: str = "Millimeters",
                     rotation: str = "Quaternion") -> None:
    """Write a Format Version 1.23 export (Global space), atomically.

    time: (N,) s; bodies/markers in metres, Motive world (Y up); NaN -> blank cell.
    rotation: 'Quaternion' (X, Y, Z, W columns) or an Euler order (three angle columns).
    """
    scale = 1.0 / LENGTH_UNITS[unit]
    n = len(time)
    head = ["Format Version", "1.23", "Take Name", take_name, "Take Notes", "",
            "Capture Frame Rate", f"{frame_rate:.6f}", "Export Frame Rate", f"{frame_rate:.6f}",
            "Capture Start Time", start_time, "Capture Start Frame", "0",
            "Total Frames in Take", str(n), "Total Exported Frames", str(n),
            "Rotation Type", rotation, "Length Units", unit, "Coordinate Space", "Global"]
    n_rot = 4 if rotation == "Quaternion" else 3
    types, names, ids, kinds, axes, cols = [], [], [], [], [], []
    for b_i, b in enumerate(bodies):
        rb_id = f"{0xA000 + b_i:032X}"
        types += ["Rigid Body"] * (n_rot + 3)
        names += [b.name] * (n_rot + 3)
        ids += [rb_id] * (n_rot + 3)
        kinds += ["Rotation"] * n_rot + ["Position"] * 3
        axes += ["X", "Y", "Z", "W"][:n_rot] + ["X", "Y", "Z"]
        q = b.quat
        rot = [q[:, 1], q[:, 2], q[:, 3], q[:, 0]] if n_rot == 4 else list(
            quat_to_euler(q, rotation).T)
        cols += rot + [b.position[:, k] * scale for k in range(3)]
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
    import pandas as pd

    data = pd.DataFrame({"frame": np.arange(n), "time": np.asarray(time, np.float64)})
    data = pd.concat([data, pd.DataFrame(np.stack(cols, axis=1) if cols else
                                         np.zeros((n, 0)))], axis=1)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow(head)
    w.writerow([])
    w.writerow(["", "Type", *types])
    w.writerow(["", "Name", *names])
    w.writerow(["", "ID", *ids])
    w.writerow(["", "", *kinds])
    w.writerow(["Frame", "Time (Seconds)", *axes])
    data.to_csv(buf, header=False, index=False, float_format="%.6f", na_rep="",
                lineterminator="\r\n")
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


def _pyarrow_csv():
    """pyarrow's CSV reader when the optional `fast` extra is installed, else None."""
    try:
        import pyarrow.csv
    except ImportError:
        return None
    return pyarrow.csv


def _numeric_fast(path: Path, data: bytes, start: int, stop: int,
                  ncol: int) -> np.ndarray | None:
    """The data block ``data[start:stop]`` of the export ``path`` (whose bytes are ``data``)
    as an (N, ncol) float64 array, through pyarrow's multithreaded reader (the `fast`
    extra) or else pandas' C parser; None when a row needs the careful path (quotes, a
    wrong cell count, a non-numeric cell), which finds and names the line.  The block is
    never copied: a 1e6-row export is 0.7 GB."""
    if data.find(b'"', start, stop) >= 0:
        return None
    pacsv = _pyarrow_csv()
    if pacsv is not None:
        import pyarrow as pa

        # Arrow parses its own memory map of the file, never Python memory: its reader drops
        # its input on a worker thread, sometimes after read_csv has returned, and releasing
        # a buffer that wraps a Python object (py_buffer, foreign_buffer) takes the GIL,
        # which during interpreter exit aborts the process ('terminate called without an
        # active exception').
        try:
            source = pa.memory_map(str(path))
            source.seek(start)
            block = source.read_buffer(stop - start)
        except OSError as e:
            raise LabError(f"{path}: cannot read ({e})") from None
        names = [str(i) for i in range(ncol)]
        try:
            table = pacsv.read_csv(
                pa.BufferReader(block),
                read_options=pacsv.ReadOptions(column_names=names),
                convert_options=pacsv.ConvertOptions(
                    column_types=dict.fromkeys(names, pa.float64()), null_values=[""],
                    strings_can_be_null=False))
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            return None  # a row of the wrong length or a non-numeric cell
        # Column-major, as the caller slices it by column.
        out = np.empty((ncol, table.num_rows), np.float64).T
        for i, col in enumerate(table.columns):
            out[:, i] = col.to_numpy(zero_copy_only=False)
        return out
    import pandas as pd

    try:
        df = pd.read_csv(io.BytesIO(memoryview(data)[start:stop]), header=None,
                         names=range(ncol), dtype=np.float64, engine="c",
                         skip_blank_lines=True, na_values=[""],
                         keep_default_na=False)
    except (ValueError, pd.errors.ParserError):
        return None  # a non-numeric cell, or a row with too many cells
    # pandas pads short rows with NaN; no row is longer (it would have raised), so the
    # comma total shows whether any is shorter.
    if data.count(b",", start, stop) != len(df) * (ncol - 1):
        return None
    return df.to_numpy(dtype=np.float64)


def _numeric_careful(path: Path, lines: list[str], ncol: int, first_line: int) -> np.ndarray:
    rows = list(csv.reader(lines))
    bad = [i for i, r in enumerate(rows) if len(r) != ncol]
    if bad:
        raise LabError(f"{path}: line {first_line + bad[0]} has {len(rows[bad[0]])} cells, "
                          f"the header has {ncol}")
    out = np.empty((len(rows), ncol))
    for i, r in enumerate(rows):
        try:
            out[i] = [float(c) if c.strip() else np.nan for c in r]
        except ValueError:
            bad = next(k for k, c in enumerate(r) if c.strip() and not _is_number(c))
            raise LabError(f"{path}: line {first_line + i}, column {bad + 1}: {r[bad]!r} is "
                           "not a number") from None
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_motive_csv(path: str | Path) -> MotiveTake:
    """Parse a Motive CSV export into metres and (w, x, y, z) quaternions.

    Header rows are found by their content (Type / Name / ID / Frame rows), not by position.
    Rotation Type Quaternion (X, Y, Z, W columns) or Euler (XYZ, XZY, YXZ, YZX, ZXY, ZYX:
    three angles in degrees, read as intrinsic rotations in that order, as OptiTrack's NatNet
    samples compute them).  Length Units Meters / Centimeters / Millimeters.  Blank cells
    become NaN; a truncated last line is dropped with a warning.  Large exports go through
    pyarrow's multithreaded CSV reader (the `fast` extra) or pandas' C parser; a file they
    cannot vouch for is re-read line by line so the error names the line.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise LabError(f"{path}: cannot read ({e})") from None
    head = _read_header(path, data)
    arr = _read_data(path, data, head)
    bodies, markers = _assign_columns(path, arr, head)
    return MotiveTake(arr[:, 0].astype(np.int64), arr[:, 1], bodies, markers, head.fields,
                      path)


@dataclass
class _Header:
    """What the header rows say: the first line's key/value pairs, the Type / Name / axis
    rows (one cell per column), the length scale (m per unit), the rotation type, the byte
    offset of the first data line and its line number (1-based)."""

    fields: dict[str, str]
    types: list[str]
    names: list[str]
    axes: list[str]
    scale: float
    rotation: str
    start: int
    first_line: int

    @property
    def ncol(self) -> int:
        return len(self.axes)


def _read_header(path: Path, data: bytes) -> _Header:
    # Offsets into the file's bytes rather than slices: the data block is never copied.
    begin = 3 if data.startswith(b"\xef\xbb\xbf") else 0
    head_end = begin
    for _ in range(12):
        nxt = data.find(b"\n", head_end)
        if nxt < 0:
            head_end = len(data)
            break
        head_end = nxt + 1
    try:
        head_lines = data[begin:head_end].decode("utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise LabError(f"{path}: cannot read the header as UTF-8 ({e})") from None
    head_rows = list(csv.reader(head_lines))
    if not head_rows or not head_rows[0] or head_rows[0][0].strip() != "Format Version":
        raise LabError(f"{path}: not a Motive CSV export (first cell is not "
                       "'Format Version')")
    first = head_rows[0]
    fields = {first[i].strip(): first[i + 1].strip() for i in range(0, len(first) - 1, 2)}
    r_type = _find_row(head_rows, "Type", 1)
    r_name = _find_row(head_rows, "Name", 1)
    r_frame = _find_row(head_rows, "Frame", 0)
    if min(r_type, r_name, r_frame) < 0:
        raise LabError(f"{path}: header rows Type / Name / Frame not found")
    scale, rotation = _units(path, fields)
    _check_space_and_version(path, fields)
    axes = head_rows[r_frame]
    for r in range(r_type, r_frame):
        if len(head_rows[r]) != len(axes):
            raise LabError(f"{path}: header line {r + 1} has {len(head_rows[r])} cells, the "
                           f"Frame line has {len(axes)}: the columns cannot be assigned")
    start = begin
    for _ in range(r_frame + 1):
        nl = data.find(b"\n", start)
        start = len(data) if nl < 0 else nl + 1
    return _Header(fields, head_rows[r_type], head_rows[r_name], axes, scale, rotation, start,
                   r_frame + 2)


KNOWN_FORMAT_VERSIONS = ("1.2", "1.21", "1.22", "1.23", "1.24", "1.25")


def _check_space_and_version(path: Path, fields: dict[str, str]) -> None:
    """Poses in a Local coordinate space are relative to each body's parent, not the mocap
    world the tools assume: refused.  A format version this reader was not written for is
    read, with one warning."""
    space = fields.get("Coordinate Space", "Global")
    if space != "Global":
        raise LabError(f"{path}: Coordinate Space {space!r}: export the take from Motive with "
                       "Coordinate Space Global (the poses must be in the mocap world)")
    version = fields.get("Format Version", "")
    if version not in KNOWN_FORMAT_VERSIONS:
        log.warning("%s: Format Version %s: this reader knows %s; check the result (labkit "
                    "mocap info)", path, version or "(none)", ", ".join(KNOWN_FORMAT_VERSIONS))


def _units(path: Path, fields: dict[str, str]) -> tuple[float, str]:
    """(metres per length unit, rotation type) from the header's first line."""
    unit = fields.get("Length Units")
    if unit is None:
        raise LabError(f"{path}: the first line states no 'Length Units' (Meters, "
                       "Centimeters or Millimeters); without it positions are ambiguous")
    if unit not in LENGTH_UNITS:
        raise LabError(f"{path}: Length Units {unit!r} not one of {', '.join(LENGTH_UNITS)}")
    rotation = fields.get("Rotation Type", "Quaternion")
    if rotation != "Quaternion" and rotation not in EULER_ORDERS:
        raise LabError(f"{path}: Rotation Type {rotation!r} is neither Quaternion nor an "
                       f"Euler order ({', '.join(EULER_ORDERS)})")
    return LENGTH_UNITS[unit], rotation


def _read_data(path: Path, data: bytes, head: _Header) -> np.ndarray:
    """The data block as an (N, ncol) float64 array (blank cells NaN), every row with a
    frame number and a time."""
    start, ncol = head.start, head.ncol
    stop = len(data)
    while stop > start and data[stop - 1] in b"\r\n":
        stop -= 1
    # A truncated last line (an export cut short) is dropped.
    last_nl = data.rfind(b"\n", start, stop)
    last_start = start if last_nl < 0 else last_nl + 1
    last = data[last_start:stop].decode("utf-8", "replace")
    if last.strip() and len(next(csv.reader([last]))) < ncol:
        log.warning("%s: last line is truncated (%d of %d cells); dropped", path,
                    len(next(csv.reader([last]))), ncol)
        stop = last_start
    arr = _numeric_fast(path, data, start, stop, ncol)
    if arr is None:
        try:
            lines = [ln for ln in data[start:stop].decode("utf-8").splitlines() if ln.strip()]
        except UnicodeDecodeError as e:
            raise LabError(f"{path}: the data is not UTF-8 text ({e})") from None
        arr = _numeric_careful(path, lines, ncol, head.first_line)
    if np.isinf(arr).any():
        i = int(np.argwhere(np.isinf(arr))[0, 0])
        raise LabError(f"{path}: line {head.first_line + i} has an infinite value")
    if len(arr) == 0:
        raise LabError(f"{path}: the export holds a header but no data rows (export the take "
                       "again from Motive)")
    bad = np.flatnonzero(~np.isfinite(arr[:, :2]).all(1))
    if bad.size:
        raise LabError(f"{path}: line {head.first_line + bad[0]} has no frame number or time")
    return arr


def _assign_columns(path: Path, arr: np.ndarray, head: _Header
                    ) -> tuple[dict[str, RigidBodyTrack], dict[str, np.ndarray]]:
    """Rigid bodies (with their "Rigid Body Marker" columns) and labelled markers."""
    types, names, axes = head.types, head.names, head.axes
    bodies: dict[str, RigidBodyTrack] = {}
    markers: dict[str, np.ndarray] = {}
    c = 2
    while c < head.ncol:
        kind = types[c].strip() if c < len(types) else ""
        name = names[c].strip() if c < len(names) else ""
        if kind == "Rigid Body" and name not in bodies:
            bodies[name], width = _rigid_body(path, arr, head, c, name)
            c += width
        elif kind in ("Rigid Body Marker", "Marker") and axes[c:c + 3] == ["X", "Y", "Z"]:
            pos = arr[:, c:c + 3] * head.scale
            if kind == "Marker":
                markers[name] = pos
            else:
                owner, _, m_name = name.partition(":")
                if owner in bodies:
                    bodies[owner].markers[m_name or name] = pos
            c += 3
        else:
            c += 1  # columns we do not use (e.g. Mean Marker Error)
    return bodies, markers


def _rigid_body(path: Path, arr: np.ndarray, head: _Header, c: int, name: str
                ) -> tuple[RigidBodyTrack, int]:
    """The rigid body whose columns start at ``c``, and how many columns it takes."""
    rotation = head.rotation
    n_rot = 4 if rotation == "Quaternion" else 3
    if head.axes[c:c + n_rot + 3] != (["X", "Y", "Z", "W"] if n_rot == 4 else
                                      ["X", "Y", "Z"]) + ["X", "Y", "Z"]:
        raise LabError(f"{path}: the columns of rigid body {name!r} do not match "
                       f"Rotation Type {rotation} (axes "
                       f"{','.join(head.axes[c:c + n_rot + 3])})")
    if n_rot == 4:
        q = arr[:, c:c + 4][:, [3, 0, 1, 2]]
        norm = np.linalg.norm(q, axis=1)
        bad = np.flatnonzero(np.isfinite(norm) & (np.abs(norm - 1) > 1e-3))
        if bad.size:
            raise LabError(f"{path}: line {head.first_line + bad[0]}: rigid body {name!r} "
                           f"has a quaternion of norm {norm[bad[0]]:.4f}, not 1")
    else:
        q = euler_to_quat(arr[:, c:c + 3], rotation)
    pos = arr[:, c + n_rot:c + n_rot + 3] * head.scale
    lost = ~(np.isfinite(q).all(1) & np.isfinite(pos).all(1))
    q[lost], pos[lost] = np.nan, np.nan  # a partly blank row is an occlusion
    return RigidBodyTrack(name, pos, q), n_rot + 3
