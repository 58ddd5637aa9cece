"""CAD models of the target: loading OBJ files (shipped or the user's), units, keypoints, markers.

A model is a set of parts, one per material group of the OBJ.  Part ids (1, 2, ...) follow the
order of ``CadModel.part_names``; id 0 is background in every rendered part map.
"""

from __future__ import annotations

import io
import json
import logging
import shutil
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from labkit.core.errors import LabError
from labkit.core.fileio import signals_held

# trimesh's optional imports (networkx, scipy's) catch BaseException: a Ctrl-C that lands in
# one is swallowed and leaves that module half-imported, to fail later as an AttributeError.
# Held, it arrives after the import, as the KeyboardInterrupt the steps handle.
with signals_held():
    import trimesh

log = logging.getLogger(__name__)

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
SHIPPED = ("jason1.obj",)
# A laboratory target between 5 cm and 20 m across; outside that the unit is probably wrong.
PLAUSIBLE_EXTENT_M = (0.05, 20.0)
_WARNED_EXTENT: set[tuple[str, str]] = set()


@dataclass
class CadModel:
    """A target model in the CAD (target) frame, metres.

    parts: material name -> trimesh.Trimesh.  colours: material name -> (3,) diffuse RGB in
    [0, 1].  keypoints: (K, 3) float64 model points (CAD frame, m) with their names; markers
    likewise (mocap markers glued on the model).  Either may be empty for a user's model.
    """

    path: Path
    parts: dict[str, trimesh.Trimesh]
    colours: dict[str, np.ndarray] = field(default_factory=dict)
    keypoint_names: list[str] = field(default_factory=list)
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    marker_names: list[str] = field(default_factory=list)
    markers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def part_names(self) -> list[str]:
        return list(self.parts)

    def part_id(self, name: str) -> int:
        """Id of a part in rendered part maps (1-based; 0 is background)."""
        return self.part_names.index(name) + 1

    @property
    def mesh(self) -> trimesh.Trimesh:
        """All parts as one mesh (CAD frame, m)."""
        return trimesh.util.concatenate(list(self.parts.values()))

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds, CAD frame, metres."""
        b = np.array([m.bounds for m in self.parts.values()])
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])

    @property
    def landmarks(self) -> np.ndarray:
        """(K, 3) float64 points that stand for the model in reprojection losses and
        overlays, CAD frame, m: its keypoints, or for a model without keypoints.json the 8
        corners of its bounding box (the BOP toolkit's choice for such models)."""
        if len(self.keypoints):
            return self.keypoints
        lo, hi = self.bounds
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                         for z in (lo[2], hi[2])])


def shipped_cad_dir() -> Path:
    """Folder of the models that ship with labkit (jason1.obj and its json files)."""
    return Path(str(resources.files("labkit") / "data" / "cad"))


def resolve_cad_path(spec: str | Path) -> Path:
    """A path to an existing file, or the name of a shipped model (``jason1.obj``)."""
    p = Path(spec)
    if p.is_file():
        return p
    if p.name in SHIPPED and not p.parent.parts:
        return shipped_cad_dir() / p.name
    if p.exists():
        raise LabError(f"{p}: is not a file; --cad takes an OBJ file or one of {SHIPPED}")
    raise LabError(f"{p}: no such CAD file (shipped models: {', '.join(SHIPPED)})")


def copy_cad(obj: Path, folder: Path) -> Path:
    """Copy a model into a dataset's ``folder``: the OBJ, the MTL files it names and its
    keypoints.json / markers.json; returns the copied OBJ."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(obj, folder / obj.name)
    for line in obj.read_bytes().decode("latin-1").splitlines():
        if line.startswith("mtllib"):
            mtl = obj.parent / line.split(None, 1)[1].strip()
            if mtl.is_file():
                shutil.copyfile(mtl, folder / mtl.name)
    for extra in ("keypoints.json", "markers.json"):
        if (obj.parent / extra).is_file():
            shutil.copyfile(obj.parent / extra, folder / extra)
    return folder / obj.name


def _read_points(path: Path, key: str, scale: float) -> tuple[list[str], np.ndarray]:
    try:
        doc = json.loads(path.read_text())
        table = doc[key]
        names = list(table)
        pts = np.array([table[n] for n in names], np.float64).reshape(-1, 3)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise LabError(f"{path}: expected {{'{key}': {{name: [x, y, z]}}}} ({e})") from None
    if not np.isfinite(pts).all():
        raise LabError(f"{path}: '{key}' has non-finite coordinates")
    unit_scale = UNITS.get(doc.get("units", "m"))
    if unit_scale is None:
        raise LabError(f"{path}: units must be one of {list(UNITS)}")
    return names, pts * unit_scale if "units" in doc else pts * scale


def _load_scene(path: Path) -> trimesh.Scene:
    """The file as a trimesh Scene.  An OBJ is read as bytes and decoded here (UTF-8, else
    Latin-1, which any byte decodes as), so a stray byte in a comment does not send trimesh
    to a character-set detector that may not be installed; its MTL is found beside it."""
    if path.suffix.lower() != ".obj":
        return trimesh.load(path, force="scene", group_material=True, process=False)
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    return trimesh.load(io.StringIO(text), file_type="obj", force="scene", group_material=True,
                        process=False, resolver=trimesh.resolvers.FilePathResolver(path.parent))


def load_cad(spec: str | Path, units: str = "m") -> CadModel:
    """Load an OBJ (path or shipped name) as a :class:`CadModel` in metres.

    ``units`` is the unit of the OBJ's coordinates (m, cm or mm).  keypoints.json and
    markers.json beside the OBJ are read if present (their own ``units`` key wins).
    Raises LabError for a missing, unreadable or empty file; warns when the model's
    extent suggests the wrong unit.
    """
    if units not in UNITS:
        raise LabError(f"--cad-units must be one of {', '.join(UNITS)}, got {units!r}")
    path = resolve_cad_path(spec)
    scale = UNITS[units]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = _load_scene(path)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise LabError(f"{path}: could not read the CAD model "
                          f"({type(e).__name__}: {e})") from None
    parts: dict[str, trimesh.Trimesh] = {}
    colours: dict[str, np.ndarray] = {}
    for name, geom in scene.geometry.items():
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        v = np.asarray(geom.vertices)
        if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all() or \
                np.asarray(geom.faces).max() >= len(v):
            raise LabError(f"{path}: part {name!r} has vertices that are not three finite "
                           "coordinates each, or faces naming vertices it does not have: "
                           "export the model again")
        mesh = geom.copy()
        mesh.apply_scale(scale)
        material = getattr(geom.visual, "material", None)
        key = getattr(material, "name", None) or name
        parts[str(key)] = mesh
        diffuse = getattr(material, "diffuse", None)
        colours[str(key)] = (np.asarray(diffuse[:3], np.float64) / 255.0
                             if diffuse is not None else np.full(3, 0.7))
    if not parts:
        raise LabError(f"{path}: the file holds no triangles; is it an OBJ mesh?")
    model = CadModel(path=path, parts=parts, colours=colours)
    extent = float(np.max(model.bounds[1] - model.bounds[0]))
    lo, hi = PLAUSIBLE_EXTENT_M
    if not lo <= extent <= hi and (str(path), units) not in _WARNED_EXTENT:
        _WARNED_EXTENT.add((str(path), units))  # once per process, however often it loads
        log.warning("%s: the model is %.3g m across with --cad-units %s; a laboratory target is "
                    "%g-%g m: check the units", path, extent, units, lo, hi)
    kp = path.parent / "keypoints.json"
    if kp.is_file():
        model.keypoint_names, model.keypoints = _read_points(kp, "points", scale)
    mk = path.parent / "markers.json"
    if mk.is_file():
        model.marker_names, model.markers = _read_points(mk, "markers", scale)
    return model
