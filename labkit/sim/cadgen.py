"""Generate the Jason-1 1:4 laboratory mock-up (``jason1.obj`` + ``.mtl``, keypoints, markers).

Run ``python -m labkit.sim.cadgen --out labkit/data/cad`` to regenerate the shipped files; the
output is deterministic, so a diff shows any change.

Real Jason-1 dimensions used (then divided by 4):

* Overall stowed envelope about 3.3 m high, 1.9 m x 1.9 m across (findyourobject /
  GMSpazio object 26997 "Shape Box + 2 Pan, Height 3.3 m, Width 1.9 m, Depth 1.9 m").
* Proteus platform (the bus), a cube of about 1 m (CNES Proteus user's manual: 954 x 954 x
  1000 mm), with the payload module stacked on it (about 1.2 m more), instruments on top.
* Two deployable solar array wings of four panels each, 9.5 m^2 in all (eoPortal, "Jason-1").
* Poseidon-2 altimeter antenna: a 1.2 m diameter dish on the Earth-facing (top) face
  (eoPortal); JMR radiometer: a three-horn radiometer under a 0.75 m reflector; DORIS: a
  small conical antenna; GPS (TRSR) and laser retro-reflector (LRA) on the same face.

CAD frame (the target frame of every T_ct in this project): origin at the centre of the
bus base plate; +z along the bus long axis, towards the instruments (the turntable's spin
axis in the laboratory); +x along the solar array wings; +y = z x x, the radiator side.
Units: metres.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

SCALE = 0.25

# Real dimensions (m) before scaling.
BUS_SIDE = 0.954
BUS_HEIGHT = 2.2          # platform (1.0) + payload module (1.2)
DISH_DIAMETER = 1.2
DISH_DEPTH = 0.18
PANEL_ALONG = 0.80        # along the wing (x)
PANEL_ACROSS = 1.48       # across the wing (z); 8 panels x 0.8 x 1.48 = 9.5 m^2
PANEL_COUNT = 4
YOKE_LENGTH = 0.45
ARRAY_HINGE_Z = 0.80      # wing centre line height above the bus base
PANEL_THICK = 0.03

# Part name -> material name.  The simulator keys visible appearance and thermal emissivity on
# the material; the renderer's part ids follow PART_NAMES order (0 is background).
MATERIALS = {
    "mli": {"Kd": (0.80, 0.62, 0.22), "Ks": (0.9, 0.8, 0.5), "Ns": 60.0},
    "radiator": {"Kd": (0.88, 0.88, 0.86), "Ks": (0.3, 0.3, 0.3), "Ns": 20.0},
    "solar_cell": {"Kd": (0.06, 0.08, 0.22), "Ks": (0.9, 0.9, 1.0), "Ns": 200.0},
    "array_frame": {"Kd": (0.35, 0.35, 0.37), "Ks": (0.2, 0.2, 0.2), "Ns": 10.0},
    "antenna": {"Kd": (0.85, 0.85, 0.85), "Ks": (0.2, 0.2, 0.2), "Ns": 10.0},
    "dish": {"Kd": (0.93, 0.93, 0.90), "Ks": (0.2, 0.2, 0.2), "Ns": 10.0},
}
PART_NAMES = tuple(MATERIALS)


@dataclass
class Part:
    name: str          # OBJ group name
    material: str      # one of MATERIALS
    mesh: trimesh.Trimesh


def _box(extents, centre) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=np.asarray(extents) * SCALE)
    m.apply_translation(np.asarray(centre) * SCALE)
    return m


def _dish() -> trimesh.Trimesh:
    """A shallow paraboloid shell, opening towards +z, rim at the top of the bus."""
    r = DISH_DIAMETER / 2 * SCALE
    depth = DISH_DEPTH * SCALE
    n_r, n_a = 6, 32
    radii = np.linspace(0.0, r, n_r + 1)
    ang = np.linspace(0, 2 * np.pi, n_a, endpoint=False)
    verts = [[0.0, 0.0, 0.0]]
    for rr in radii[1:]:
        for a in ang:
            verts.append([rr * np.cos(a), rr * np.sin(a), depth * (rr / r) ** 2])
    faces = []
    for j in range(n_a):
        faces.append([0, 1 + j, 1 + (j + 1) % n_a])
    for i in range(n_r - 1):
        base0, base1 = 1 + i * n_a, 1 + (i + 1) * n_a
        for j in range(n_a):
            a, b = base0 + j, base0 + (j + 1) % n_a
            c, d = base1 + j, base1 + (j + 1) % n_a
            faces += [[a, c, d], [a, d, b]]
    # Two-sided shell: the back faces let the dish show from below as well.
    faces = np.asarray(faces)
    faces = np.vstack([faces, faces[:, ::-1]])
    mesh = trimesh.Trimesh(np.asarray(verts), faces, process=False)
    mesh.apply_translation([0.12 * SCALE, -0.05 * SCALE, (BUS_HEIGHT + 0.20) * SCALE])
    return mesh


def build_parts() -> list[Part]:
    """The mock-up as named parts in the CAD frame (metres)."""
    h = BUS_HEIGHT
    s = BUS_SIDE
    parts = [
        Part("bus", "mli", _box([s, s, h], [0, 0, h / 2])),
        # Radiator panels on the +y and -y faces of the payload module.
        Part("radiator_py", "radiator", _box([0.8 * s, 0.02, 1.0], [0, s / 2 + 0.01, 1.55])),
        Part("radiator_my", "radiator", _box([0.8 * s, 0.02, 0.7], [0, -s / 2 - 0.01, 0.55])),
        # Instrument deck on top: dish on a short mast, JMR, DORIS, GPS.
        Part("dish_mast", "antenna",
             trimesh.creation.cylinder(radius=0.06 * SCALE, height=0.2 * SCALE,
                                       transform=trimesh.transformations.translation_matrix(
                                           [0.12 * SCALE, -0.05 * SCALE, (h + 0.1) * SCALE]))),
        Part("poseidon_dish", "dish", _dish()),
        Part("jmr", "antenna", _box([0.30, 0.30, 0.35], [-0.30, 0.30, h + 0.175])),
        Part("jmr_reflector", "antenna",
             trimesh.creation.cylinder(radius=0.375 * SCALE, height=0.03 * SCALE, sections=24,
                                       transform=trimesh.transformations.translation_matrix(
                                           [-0.30 * SCALE, 0.30 * SCALE, (h + 0.37) * SCALE]))),
        Part("doris", "antenna",
             trimesh.creation.cone(radius=0.08 * SCALE, height=0.40 * SCALE, sections=16,
                                   transform=trimesh.transformations.translation_matrix(
                                       [0.35 * SCALE, 0.35 * SCALE, h * SCALE]))),
        Part("gps", "antenna", _box([0.15, 0.15, 0.12], [-0.35, -0.35, h + 0.06])),
    ]
    # Solar array wings along +x and -x, hinged at mid-height of the platform.
    z_mid = ARRAY_HINGE_Z
    for side, sign in (("px", 1.0), ("mx", -1.0)):
        yoke_c = sign * (s / 2 + YOKE_LENGTH / 2)
        parts.append(Part(f"yoke_{side}", "array_frame",
                          _box([YOKE_LENGTH, 0.06, 0.06], [yoke_c, 0, z_mid])))
        for k in range(PANEL_COUNT):
            cx = sign * (s / 2 + YOKE_LENGTH + PANEL_ALONG * (k + 0.5))
            parts.append(Part(f"panel_frame_{side}{k}", "array_frame",
                              _box([PANEL_ALONG * 0.98, PANEL_THICK, PANEL_ACROSS],
                                   [cx, 0, z_mid])))
            # The cell side faces -y (towards the camera at zero spin angle), standing proud
            # of the frame so the cells are what a camera sees on that side.
            parts.append(Part(f"cells_{side}{k}", "solar_cell",
                              _box([PANEL_ALONG * 0.92, 0.01, PANEL_ACROSS * 0.94],
                                   [cx, -PANEL_THICK / 2 - 0.005, z_mid])))
    return parts


def keypoints() -> dict[str, list[float]]:
    """8 to 16 salient model points (CAD frame, metres): bus corners, array tips, dish rim."""
    s, h = BUS_SIDE / 2, BUS_HEIGHT
    tip = BUS_SIDE / 2 + YOKE_LENGTH + PANEL_COUNT * PANEL_ALONG
    z_lo, z_hi = ARRAY_HINGE_Z - PANEL_ACROSS / 2, ARRAY_HINGE_Z + PANEL_ACROSS / 2
    dish_r, dish_z = DISH_DIAMETER / 2, h + 0.20 + DISH_DEPTH
    pts = {}
    for i, (x, y, z) in enumerate(
        [(x, y, z) for z in (0.0, h) for y in (-s, s) for x in (-s, s)]
    ):
        pts[f"bus_corner_{i}"] = [x, y, z]
    pts["array_tip_px_low"] = [tip, 0.0, z_lo]
    pts["array_tip_px_high"] = [tip, 0.0, z_hi]
    pts["array_tip_mx_low"] = [-tip, 0.0, z_lo]
    pts["array_tip_mx_high"] = [-tip, 0.0, z_hi]
    pts["dish_rim_px"] = [0.12 + dish_r, -0.05, dish_z]
    pts["dish_rim_mx"] = [0.12 - dish_r, -0.05, dish_z]
    pts["doris_tip"] = [0.35, 0.35, h + 0.40]
    return {k: [round(c * SCALE, 6) for c in v] for k, v in pts.items()}


def markers() -> dict[str, list[float]]:
    """Five mocap markers on the mock-up (CAD frame, metres), asymmetric so the rigid body is
    unambiguous: the pairwise distances differ by at least 19 mm."""
    s, h = BUS_SIDE / 2, BUS_HEIGHT
    raw = {
        "M1": [s, -s, h - 0.1],
        "M2": [-s, -s, 1.5],
        "M3": [-s, s, 0.2],
        "M4": [s, s * 0.4, 0.5],
        "M5": [-0.30, 0.30, h + 0.40],
    }
    return {k: [round(c * SCALE, 6) for c in v] for k, v in raw.items()}


def write_obj(parts: list[Part], obj_path: Path) -> None:
    """Write parts as OBJ groups with ``usemtl`` (one material per part) and the MTL beside."""
    mtl_path = obj_path.with_suffix(".mtl")
    lines = [
        "# Jason-1 1:4 laboratory mock-up, generated by labkit/cadgen.py. Units: metres.",
        "# CAD frame: origin bus base centre, +z bus axis (spin axis), +x solar array wings.",
        f"mtllib {mtl_path.name}",
    ]
    offset = 1
    for p in parts:
        lines.append(f"o {p.name}")
        lines.append(f"g {p.name}")
        lines.append(f"usemtl {p.material}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in p.mesh.vertices]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in p.mesh.faces]
        offset += len(p.mesh.vertices)
    obj_path.write_text("\n".join(lines) + "\n")
    mtl = ["# Materials of the Jason-1 mock-up (labkit/cadgen.py)"]
    for name, m in MATERIALS.items():
        mtl += [
            f"newmtl {name}",
            "Ka 0.000 0.000 0.000",
            "Kd {:.3f} {:.3f} {:.3f}".format(*m["Kd"]),
            "Ks {:.3f} {:.3f} {:.3f}".format(*m["Ks"]),
            f"Ns {m['Ns']:.1f}",
            "d 1.0",
            "illum 2",
            "",
        ]
    mtl_path.write_text("\n".join(mtl))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "data" / "cad")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    write_obj(build_parts(), args.out / "jason1.obj")
    (args.out / "keypoints.json").write_text(json.dumps(
        {"frame": "cad", "units": "m", "points": keypoints()}, indent=2) + "\n")
    (args.out / "markers.json").write_text(json.dumps(
        {"frame": "cad", "units": "m", "rigid_body": "Jason1", "markers": markers()},
        indent=2) + "\n")
    print(f"wrote {args.out / 'jason1.obj'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
