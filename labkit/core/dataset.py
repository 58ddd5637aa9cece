"""The on-disk dataset layout (docs/dataset.md): readers, writers and validation.

A dataset is a folder such as ``data/CITY`` holding ``cad/``, ``calib/``, sequence folders
(``00``, ``01``, ...), ``calib.yaml`` and, for simulated data, ``truth/``.  A sequence is
addressed as ``CITY/03`` relative to a data root (``--data-root``, else ``$LABKIT_DATA``,
else ``data``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.errors import LabError
from labkit.core.fileio import atomic_path

FRAMES_COLUMNS = ["frame", "t_rgb", "t_lwir", "rgb_file", "lwir_file"]
POSES_COLUMNS = ["frame", "t", "tx", "ty", "tz", "qw", "qx", "qy", "qz", "valid"]
MODALITIES = ("rgb", "lwir")
UNIT_QUAT_TOL = 1e-3


# ---------------------------------------------------------------------------------------------
# Addressing
# ---------------------------------------------------------------------------------------------
def data_root(arg: str | Path | None = None) -> Path:
    """The data root: the argument, else ``$LABKIT_DATA``, else ``data``."""
    return Path(arg or os.environ.get("LABKIT_DATA") or "data")


def resolve_sequence(spec: str, root: str | Path | None = None) -> tuple[Path, str]:
    """``'CITY/03'`` -> (dataset folder, sequence name).  Raises if either is missing."""
    parts = Path(spec).parts
    if len(parts) < 2:
        raise LabError(f"sequence {spec!r}: expected DATASET/SEQ, e.g. CITY/03")
    dataset = data_root(root).joinpath(*parts[:-1])
    seq = parts[-1]
    if not dataset.is_dir():
        raise LabError(f"{dataset}: no such dataset folder (data root {data_root(root)}; "
                          "set --data-root or LABKIT_DATA)")
    if not (dataset / seq).is_dir():
        have = ", ".join(sequences(dataset)) or "none"
        raise LabError(f"{dataset / seq}: no such sequence (sequences here: {have})")
    return dataset, seq


def sequences(dataset: str | Path) -> list[str]:
    """Sequence folders of a dataset (those holding a frames.csv), sorted."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        return []
    return sorted(p.name for p in dataset.iterdir()
                  if p.is_dir() and p.name != "calib" and (p / "frames.csv").is_file())


# ---------------------------------------------------------------------------------------------
# frames.csv
# ---------------------------------------------------------------------------------------------
def read_table(path: Path, columns: list[str]) -> pd.DataFrame:
    """A CSV with at least ``columns``, or a LabError naming the file and what is missing."""
    if not path.is_file():
        raise LabError(f"{path}: file not found")
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise LabError(f"{path}: not a readable CSV ({e})") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise LabError(f"{path}: missing column(s) {', '.join(missing)}; expected "
                          f"{','.join(columns)}")
    return df


def read_frames(path: str | Path) -> pd.DataFrame:
    """frames.csv -> DataFrame with FRAMES_COLUMNS (times in seconds, camera clock)."""
    path = Path(path)
    df = read_table(path, FRAMES_COLUMNS)
    for col in ("frame", "t_rgb", "t_lwir"):
        vals = pd.to_numeric(df[col], errors="coerce")
        bad = np.flatnonzero(~np.isfinite(vals.to_numpy(np.float64)))
        if bad.size:
            raise LabError(f"{path}: row {bad[0] + 2}: column {col} is not a finite number")
        df[col] = vals
    df["frame"] = df["frame"].astype(np.int64)
    if not df["frame"].is_monotonic_increasing or df["frame"].duplicated().any():
        raise LabError(f"{path}: frame indices must be unique and increasing")
    for col in ("t_rgb", "t_lwir"):
        back = np.flatnonzero(np.diff(df[col].to_numpy(np.float64)) < 0)
        if back.size:
            raise LabError(f"{path}: row {back[0] + 3}: {col} goes back in time "
                           f"({df[col].iloc[back[0]]:.6f} -> {df[col].iloc[back[0] + 1]:.6f} s); "
                           "the frames must be listed in the order they were recorded")
    return df


def thermal_name(name: str) -> str:
    """The file name a derived thermal image (aligned, masked) takes: the frame's name as a
    PNG, the one format here that keeps 16 bits whatever the source's extension (a JPEG
    visible stream's names would otherwise turn it into 8 bits)."""
    return Path(str(name)).with_suffix(".png").name


def write_frames(path: str | Path, frames: pd.DataFrame) -> None:
    """Write frames.csv atomically (FRAMES_COLUMNS, times with microsecond precision)."""
    with atomic_path(path) as tmp:
        frames[FRAMES_COLUMNS].to_csv(tmp, index=False, float_format="%.6f")


def validate_sequence(seq_dir: str | Path, check_images: bool = True) -> pd.DataFrame:
    """Check a sequence folder: frames.csv readable, every listed image present.

    Returns the frames table.  Raises LabError naming the first problem.
    """
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise LabError(f"{seq_dir}: sequence folder not found")
    frames = read_frames(seq_dir / "frames.csv")
    if check_images:
        for mod in MODALITIES:
            folder = seq_dir / mod
            if not folder.is_dir():
                raise LabError(f"{folder}: image folder not found")
            on_disk = {p.name for p in folder.glob("*.png")}
            listed = frames[f"{mod}_file"].map(lambda s: Path(str(s)).name)
            missing = [f for f in listed if f not in on_disk]
            if missing:
                raise LabError(f"{folder}: {len(missing)} image(s) listed in frames.csv are "
                                  f"missing, first {missing[0]} ({len(on_disk)} on disk, "
                                  f"{len(frames)} listed)")
    return frames


# ---------------------------------------------------------------------------------------------
# poses.csv
# ---------------------------------------------------------------------------------------------
@dataclass
class PoseTrack:
    """Per-frame poses of one camera.  frame: (N,) int; t: (N,) s, camera clock;
    T_ct: (N, 4, 4) camera-from-target (m); valid: (N,) bool."""

    frame: np.ndarray
    t: np.ndarray
    T_ct: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)


def read_poses(path: str | Path) -> PoseTrack:
    """poses.csv (POSES_COLUMNS, quaternion w, x, y, z) -> PoseTrack.

    Valid rows must have finite values and unit quaternions; invalid rows may hold NaN.
    """
    path = Path(path)
    df = read_table(path, POSES_COLUMNS)
    try:
        arr = df[POSES_COLUMNS].to_numpy(np.float64)
    except ValueError:
        raise LabError(f"{path}: non-numeric values in pose columns") from None
    bad = np.flatnonzero(~np.isfinite(arr[:, 0]) | (arr[:, 0] != np.round(arr[:, 0])))
    if bad.size:
        raise LabError(f"{path}: row {bad[0] + 2}: frame {arr[bad[0], 0]} is not a whole number")
    valid = arr[:, 9] == 1
    vals = arr[:, 1:9]
    bad = np.flatnonzero(valid & ~np.isfinite(vals).all(1))
    if bad.size:
        raise LabError(f"{path}: row {bad[0] + 2} (frame {int(arr[bad[0], 0])}) is valid "
                          "but has NaN; mark it valid=0 or fix it")
    norms = np.linalg.norm(vals[:, 4:8], axis=1)
    bad = np.flatnonzero(valid & (np.abs(norms - 1) > UNIT_QUAT_TOL))
    if bad.size:
        raise LabError(f"{path}: row {bad[0] + 2} (frame {int(arr[bad[0], 0])}): quaternion "
                          f"norm {norms[bad[0]]:.4f} is not 1")
    T = np.full((len(arr), 4, 4), np.nan)
    ok = np.isfinite(vals).all(1) & (norms > 0)
    T[ok] = geo.pose_to_transform(vals[ok, 1:4], vals[ok, 4:8])
    return PoseTrack(arr[:, 0].astype(np.int64), arr[:, 1], T, valid)


def write_poses(path: str | Path, track: PoseTrack) -> None:
    """Write poses.csv atomically; quaternions with w >= 0, invalid rows keep what they have."""
    finite = np.isfinite(track.T_ct).all((1, 2))
    t = np.full((len(track), 3), np.nan)
    q = np.full((len(track), 4), np.nan)
    t[finite], q[finite] = geo.transform_to_pose(track.T_ct[finite])
    df = pd.DataFrame({"frame": track.frame, "t": track.t, "tx": t[:, 0], "ty": t[:, 1],
                       "tz": t[:, 2], "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
                       "valid": track.valid.astype(int)})
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, float_format="%.9f")


# ---------------------------------------------------------------------------------------------
# calib.yaml (OpenCV FileStorage YAML)
# ---------------------------------------------------------------------------------------------
@dataclass
class RigCalibration:
    """The visible-thermal rig, as stored in calib.yaml.

    rgb, lwir: the two cameras.  R_lwir_rgb (3, 3), t_lwir_rgb (3,) m: stereo extrinsics,
    p_lwir = R_lwir_rgb @ p_rgb + t_lwir_rgb (OpenCV stereoCalibrate with rgb as camera 1);
    stereo_cov (6, 6) or None: their covariance, of eta with T_lwir_rgb' = Exp(eta)
    T_lwir_rgb (thermal camera frame; rad, m).
    Filled by ``labkit ingest`` (None until then):
    time_offset (s), time_drift (dimensionless): the mocap clock against the camera clock of
    each capture, t_mocap = (1 + time_drift) t_cam + time_offset; T_rig_cam (4, 4): takes
    points from the visible camera's optical frame into the CameraRig rigid-body frame;
    T_body_cad (4, 4): takes points from the CAD frame into the Jason1 rigid-body frame.
    lwir_lag (s): thermal exposure minus visible exposure (truth only; software sync).
    std_intrinsics: camera name ("rgb", "lwir") -> (4 + len(dist),) float64, the standard
    deviations of fx, fy, cx, cy (px) and of each distortion coefficient, in OpenCV's order
    (``stdDeviationsIntrinsics`` of cv2.calibrateCameraExtended); a camera without an
    entry has none stated (an imported calibration).
    """

    rgb: Camera
    lwir: Camera
    R_lwir_rgb: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_lwir_rgb: np.ndarray = field(default_factory=lambda: np.zeros(3))
    time_offset: float | None = None
    time_drift: float | None = None
    T_rig_cam: np.ndarray | None = None
    T_body_cad: np.ndarray | None = None
    lwir_lag: float | None = None
    extras: dict[str, float] = field(default_factory=dict)
    stereo_cov: np.ndarray | None = None
    std_intrinsics: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def T_lwir_rgb(self) -> np.ndarray:
        """(4, 4) transform from the visible camera frame to the thermal camera frame."""
        return geo.make_transform(self.R_lwir_rgb, self.t_lwir_rgb)

    def camera(self, modality: str) -> Camera:
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}")
        return self.rgb if modality == "rgb" else self.lwir


def write_calib(path: str | Path, calib: RigCalibration,
                names: tuple[str, str] = MODALITIES) -> None:
    """Write calib.yaml atomically with cv2.FileStorage (readable by OpenCV and by us).

    ``names`` renames the two camera sections (generic two-camera calibrations write
    cam0/cam1); the dataset layout uses the default rgb/lwir.
    """
    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        for name, modality, cam in zip(names, MODALITIES, (calib.rgb, calib.lwir),
                                       strict=True):
            fs.startWriteStruct(name, cv2.FILE_NODE_MAP)
            fs.write("width", cam.width)
            fs.write("height", cam.height)
            fs.write("K", cam.K)
            fs.write("dist", cam.dist.reshape(1, -1))
            if modality in calib.std_intrinsics:
                fs.write("std_intrinsics",
                         np.asarray(calib.std_intrinsics[modality], np.float64).reshape(1, -1))
            fs.endWriteStruct()
        fs.startWriteStruct("stereo", cv2.FILE_NODE_MAP)
        fs.write(f"R_{names[1]}_{names[0]}", np.asarray(calib.R_lwir_rgb, np.float64))
        fs.write(f"t_{names[1]}_{names[0]}",
                 np.asarray(calib.t_lwir_rgb, np.float64).reshape(3, 1))
        if calib.stereo_cov is not None:
            fs.write(f"cov_{names[1]}_{names[0]}", np.asarray(calib.stereo_cov, np.float64))
        fs.endWriteStruct()
        mocap = {k: getattr(calib, k) for k in ("time_offset", "time_drift", "T_rig_cam",
                                                "T_body_cad", "lwir_lag")}
        if any(v is not None for v in mocap.values()):
            fs.startWriteStruct("mocap", cv2.FILE_NODE_MAP)
            for k, v in mocap.items():
                if v is not None:
                    fs.write(k, np.asarray(v, np.float64) if np.ndim(v) else float(v))
            fs.endWriteStruct()
        if calib.extras:
            fs.startWriteStruct("extras", cv2.FILE_NODE_MAP)
            for k, v in calib.extras.items():
                fs.write(k, float(v))
            fs.endWriteStruct()
        fs.release()


def read_calib(path: str | Path) -> RigCalibration:
    """Read calib.yaml; raises LabError naming the file and the missing or bad entry.

    The file is OpenCV FileStorage YAML (:func:`write_calib`), read here with a YAML parser
    that knows OpenCV's ``!!opencv-matrix`` tag: OpenCV's own reader aborts the process on
    some malformed files, past any Python handler."""
    path = Path(path)
    if not path.is_file():
        raise LabError(f"{path}: file not found (run `labkit calibrate` to make it)")
    doc = read_opencv_yaml(path)
    calib = RigCalibration(*(_read_camera(path, doc, name) for name in MODALITIES))
    for name, cam in zip(MODALITIES, (calib.rgb, calib.lwir), strict=True):
        std = _read_matrix(path, doc[name], name, "std_intrinsics", (-1,), required=False)
        if std is not None:
            if std.size != 4 + cam.dist.size or (std < 0).any():
                raise LabError(f"{path}: entry {name}.std_intrinsics must be {4 + cam.dist.size} "
                               "standard deviations (fx, fy, cx, cy and each of dist), none "
                               "negative")
            calib.std_intrinsics[name] = std
    stereo = _section(path, doc, "stereo")
    if stereo:
        calib.R_lwir_rgb = _check_rotation(path, "stereo.R_lwir_rgb",
                                           _read_matrix(path, stereo, "stereo", "R_lwir_rgb",
                                                        (3, 3)))
        calib.t_lwir_rgb = _read_matrix(path, stereo, "stereo", "t_lwir_rgb", (3,))
        calib.stereo_cov = _read_matrix(path, stereo, "stereo", "cov_lwir_rgb", (6, 6),
                                        required=False)
    mocap = _section(path, doc, "mocap")
    for key in ("time_offset", "time_drift", "lwir_lag"):
        if key in mocap:
            setattr(calib, key, _read_matrix(path, mocap, "mocap", key, None))
    for key in ("T_rig_cam", "T_body_cad"):
        T = _read_matrix(path, mocap, "mocap", key, (4, 4), required=False)
        setattr(calib, key, None if T is None else _check_transform(path, f"mocap.{key}", T))
    extras = _section(path, doc, "extras")
    calib.extras = {str(k): _read_matrix(path, extras, "extras", k, None) for k in extras}
    return calib


class _OpenCVLoader(yaml.SafeLoader):
    """PyYAML's safe loader plus OpenCV's matrix tag."""


def _opencv_matrix(loader, node):
    m = loader.construct_mapping(node, deep=True)
    try:
        return np.array(m["data"], np.float64).reshape(int(m["rows"]), int(m["cols"]))
    except (KeyError, TypeError, ValueError):
        raise yaml.YAMLError("an !!opencv-matrix needs rows, cols and rows x cols numbers "
                             f"(line {node.start_mark.line + 1})") from None


_OpenCVLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix)


def read_opencv_yaml(path: str | Path) -> dict:
    """An OpenCV FileStorage YAML file as a dict (matrices as float64 arrays)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise LabError(f"{path}: not a text file (expected OpenCV YAML)") from None
    # OpenCV's version line ("%YAML:1.0", "%YAML 1.2") is not one PyYAML takes.
    lines = [ln for ln in text.splitlines() if not ln.startswith("%YAML")]
    try:
        doc = yaml.load("\n".join(lines), Loader=_OpenCVLoader)  # a safe loader
    except yaml.YAMLError as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise LabError(f"{path}: truncated or malformed calib.yaml ({first}); rerun `labkit "
                       "calibrate`, or restore the file") from None
    if not isinstance(doc, dict):
        raise LabError(f"{path}: not an OpenCV YAML file (expected sections rgb, lwir, ...)")
    return doc


def _section(path: Path, doc: dict, name: str) -> dict:
    node = doc.get(name)
    if node is None:
        return {}
    if not isinstance(node, dict):
        raise LabError(f"{path}: section {name} must be a map of entries")
    return node


ROTATION_TOL = 1e-6


def _check_rotation(path: Path, key: str, R: np.ndarray) -> np.ndarray:
    """R itself when it is a rotation (orthonormal, det +1, to ROTATION_TOL)."""
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL or np.linalg.det(R) < 0:
        raise LabError(f"{path}: {key} is not a rotation (|R^T R - I| = {err:.2g}, det "
                       f"{np.linalg.det(R):.3g}); recalibrate, or restore the file")
    return R


def _check_transform(path: Path, key: str, T: np.ndarray) -> np.ndarray:
    if not np.allclose(T[3], [0, 0, 0, 1], atol=ROTATION_TOL, rtol=0):
        raise LabError(f"{path}: {key} is not a rigid transform (last row "
                       f"{T[3].tolist()}, not 0 0 0 1); rerun `labkit ingest`")
    _check_rotation(path, key, T[:3, :3])
    return T


def _read_matrix(path: Path, node: dict, section: str, key: str, shape,
                 required: bool = True):
    """Entry ``key`` of a section as a finite float64 array of ``shape``, or a float when
    ``shape`` is None (None if absent and not required)."""
    if key not in node:
        if required:
            raise LabError(f"{path}: missing entry {section}.{key}")
        return None
    try:
        m = np.asarray(node[key], np.float64)
    except (TypeError, ValueError):
        raise LabError(f"{path}: entry {section}.{key} is not numeric") from None
    if shape is None:
        if m.size != 1:
            raise LabError(f"{path}: entry {section}.{key} must be one number")
        m = float(m.ravel()[0])
    elif m.size == 0 or (-1 not in shape and m.size != int(np.prod(shape))):
        raise LabError(f"{path}: entry {section}.{key} must have shape {shape}")
    else:
        m = m.reshape(shape)
    if not np.isfinite(m).all():
        raise LabError(f"{path}: entry {section}.{key} has NaN or infinity")
    return m


def _read_camera(path: Path, doc: dict, name: str) -> Camera:
    node = doc.get(name)
    if not node:
        raise LabError(f"{path}: missing camera section '{name}'")
    if not isinstance(node, dict):
        raise LabError(f"{path}: camera section '{name}' must be a map of entries")
    K = _read_matrix(path, node, name, "K", (3, 3))
    dist = _read_matrix(path, node, name, "dist", (-1,))
    size = [_read_matrix(path, node, name, k, None) for k in ("width", "height")]
    if any(v != int(v) for v in size):
        raise LabError(f"{path}: camera '{name}': width and height must be whole pixels")
    try:
        return Camera(int(size[0]), int(size[1]), K, dist)
    except LabError as e:
        raise LabError(f"{path}: camera '{name}': {e}") from None


# ---------------------------------------------------------------------------------------------
# lab.yaml: what a laboratory names and measures its own way
# ---------------------------------------------------------------------------------------------
THERMAL_UNITS = ("counts", "centikelvin", "celsius", "agc8")


@dataclass(frozen=True)
class LabConfig:
    """A dataset's ``lab.yaml`` (written by ``labkit import``, read by every tool; the
    simulator's defaults when it is absent).  rig_body, target_body, board_body: the Motive
    rigid-body names of the camera rig, the mock-up and the calibration board.
    thermal_unit: what a thermal pixel value is ('counts' raw sensor counts, 'centikelvin',
    'celsius' (x100, 16-bit), 'agc8' 8-bit automatic-gain frames with no radiometry);
    thermal_bits: the significant bits of the stored 16-bit values.  cad: the target's
    model, relative to the dataset (keypoints.json and markers.json beside it); cad_units:
    the unit of its OBJ coordinates (m, cm or mm)."""

    rig_body: str = "CameraRig"
    target_body: str = "Jason1"
    board_body: str = "CalibBoard"
    thermal_unit: str = "counts"
    thermal_bits: int = 14
    cad: str = "cad/jason1.obj"
    cad_units: str = "m"

    def to_yaml(self) -> str:
        return yaml.safe_dump({"rig_body": self.rig_body, "target_body": self.target_body,
                               "board_body": self.board_body,
                               "thermal": {"unit": self.thermal_unit,
                                           "bits": self.thermal_bits},
                               "cad": self.cad, "cad_units": self.cad_units},
                              sort_keys=False)


def read_lab(dataset: str | Path) -> LabConfig:
    """The dataset's lab.yaml, or the defaults when there is none."""
    path = Path(dataset) / "lab.yaml"
    if not path.is_file():
        return LabConfig()
    try:
        doc = yaml.safe_load(path.read_text()) or {}
        thermal = doc.get("thermal") or {}
        lab = LabConfig(str(doc.get("rig_body", "CameraRig")),
                        str(doc.get("target_body", "Jason1")),
                        str(doc.get("board_body", "CalibBoard")),
                        str(thermal.get("unit", "counts")), int(thermal.get("bits", 14)),
                        str(doc.get("cad", "cad/jason1.obj")),
                        str(doc.get("cad_units", "m")))
    except (yaml.YAMLError, AttributeError, TypeError, ValueError) as e:
        raise LabError(f"{path}: expected rig_body, target_body, board_body and thermal: "
                       f"{{unit, bits}} ({type(e).__name__})") from None
    if lab.thermal_unit not in THERMAL_UNITS:
        raise LabError(f"{path}: thermal unit {lab.thermal_unit!r} is not one of "
                       f"{', '.join(THERMAL_UNITS)}")
    if lab.cad_units not in ("m", "cm", "mm"):
        raise LabError(f"{path}: cad_units must be m, cm or mm, got {lab.cad_units!r}")
    if not 8 <= lab.thermal_bits <= 16:
        raise LabError(f"{path}: thermal bits must be 8 to 16, got {lab.thermal_bits}")
    return lab
