"""What stands in the simulated laboratory: the room, its stand and tripods, and the
calibration board.

Frames: ``M`` the motion-capture world (Motive's, Y up), metres, the turntable spinning
about +Y; ``cad`` the mock-up's CAD frame; ``body`` the Jason1 rigid body; ``rig`` the
CameraRig rigid body; ``cam`` the visible camera (OpenCV); ``lwir`` the thermal camera;
``board`` the calibration target (OpenCV object-point frame: first inner corner at the
origin, x along columns, y along rows, z into the board).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from labkit.core.errors import LabError

ROOM_PARTS = ("floor", "walls", "stand", "tripods", "lights")


def room_parts(scale: float = 1.0) -> dict[str, trimesh.Trimesh]:
    """The laboratory in the M frame: 8 x 3.2 x 8 m room, turntable stand, six mocap tripods
    with cameras, ceiling light panels, a few wall panels for texture.  scale (>= 1): the
    room, its tripods and lights that many times larger about the turntable's foot, for
    ranges beyond City's; the stand keeps its size."""
    floor = trimesh.creation.box((8.0, 0.02, 8.0))
    floor.apply_translation([0, -0.01, 0])
    walls = []
    for c, e in (([0, 1.6, -4], (8, 3.2, 0.05)), ([0, 1.6, 4], (8, 3.2, 0.05)),
                 ([-4, 1.6, 0], (0.05, 3.2, 8)), ([4, 1.6, 0], (0.05, 3.2, 8)),
                 ([0, 3.2, 0], (8, 0.05, 8))):
        b = trimesh.creation.box(e)
        b.apply_translation(c)
        walls.append(b)
    for c, e in (([-1.5, 1.4, -3.95], (1.2, 0.8, 0.02)), ([1.8, 1.0, -3.95], (0.6, 1.4, 0.02)),
                 ([-3.95, 1.2, 1.0], (0.02, 1.0, 1.5))):
        b = trimesh.creation.box(e)
        b.apply_translation(c)
        walls.append(b)
    stand = trimesh.creation.cylinder(radius=0.12, height=0.95, sections=24)
    stand.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    stand.apply_translation([0, 0.475, 0])
    plate = trimesh.creation.cylinder(radius=0.25, height=0.04, sections=32)
    plate.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    plate.apply_translation([0, 0.97, 0])
    tripods = []
    for k in range(6):
        a = k * np.pi / 3 + 0.3
        p = np.array([3.3 * np.cos(a), 0.0, 3.3 * np.sin(a)])
        pole = trimesh.creation.cylinder(radius=0.02, height=2.4, sections=8)
        pole.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        pole.apply_translation(p + [0, 1.2, 0])
        head = trimesh.creation.box((0.12, 0.1, 0.15))
        head.apply_translation(p + [0, 2.45, 0])
        tripods += [pole, head]
    lights = []
    for x in (-2.0, 2.0):
        for z in (-2.0, 2.0):
            b = trimesh.creation.box((1.0, 0.02, 0.5))
            b.apply_translation([x, 3.17, z])
            lights.append(b)
    cat = trimesh.util.concatenate
    parts = {"floor": floor, "walls": cat(walls), "tripods": cat(tripods),
             "lights": cat(lights)}
    if scale != 1.0:
        for mesh in parts.values():
            mesh.apply_scale(scale)
    return {**parts, "stand": cat([stand, plate])}



@dataclass(frozen=True)
class BoardSpec:
    """A calibration target in the object-point frame of :class:`calib.targets.Target`.

    kind 'chessboard': cols x rows inner corners, square (m) the square size.  kind
    'acircles': OpenCV's asymmetric circle grid, cols circles per row x rows, square (m) the
    spacing (rows ``square`` apart, circles of a row ``2 square`` apart, odd rows offset by
    one), dark discs of diameter ``0.7 square``.  margin (m): light border around the
    pattern.
    """

    kind: str = "chessboard"
    cols: int = 9
    rows: int = 6
    square: float = 0.06
    margin: float = 0.04

    @classmethod
    def default(cls, kind: str) -> BoardSpec:
        """The simulator's target of each kind: a 9x6 chessboard of 6 cm squares, or a 4x11
        asymmetric circle grid of 5 cm spacing (both about 0.5 m across)."""
        if kind == "chessboard":
            return cls()
        if kind == "acircles":
            return cls("acircles", 4, 11, 0.05)
        raise LabError(f"--board must be chessboard or acircles, got {kind!r}")

    def target(self):
        from calib.targets import Target

        return Target(self.kind, self.cols, self.rows, self.square)

    def object_points(self) -> np.ndarray:
        """(N, 3) float64 target points in the board frame (m), OpenCV's order."""
        return self.target().object_points().astype(np.float64)

    def pattern_extent(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) m: the printed pattern (outer squares, or circles with a spacing
        of clearance) in the board frame."""
        p, s = self.object_points(), self.square
        return p[:, 0].min() - s, p[:, 1].min() - s, p[:, 0].max() + s, p[:, 1].max() + s

    def markers(self) -> np.ndarray:
        """(4, 3) mocap marker positions on the board's border (board frame, m); one corner
        offset so the rigid body is not symmetric."""
        x0, y0, x1, y1 = self.pattern_extent()
        h = self.margin / 2
        x0, y0, x1, y1 = x0 - h, y0 - h, x1 + h, y1 + h
        return np.array([[x0, y0, -0.01], [x1, y0, -0.01], [x1, y1, -0.01],
                         [x0 + 0.12, y1, -0.01]])

    def mesh_parts(self) -> dict[str, trimesh.Trimesh]:
        """'dark' (squares or discs) and 'light' (squares and border) meshes, board frame,
        pattern surface at z = 0, the board behind it (z > 0)."""
        s, m = self.square, self.margin
        dark, light = [], []
        if self.kind == "chessboard":
            for j in range(-1, self.rows):
                for i in range(-1, self.cols):
                    box = trimesh.creation.box((s, s, 0.004))
                    box.apply_translation([(i + 0.5) * s, (j + 0.5) * s, 0.002])
                    (dark if (i + j) % 2 == 0 else light).append(box)
        else:
            for x, y, _ in self.object_points():
                disc = trimesh.creation.cylinder(radius=0.35 * s, height=0.004, sections=48)
                disc.apply_translation([x, y, 0.002])
                dark.append(disc)
        x0, y0, x1, y1 = self.pattern_extent()
        border = trimesh.creation.box((x1 - x0 + 2 * m, y1 - y0 + 2 * m, 0.004))
        border.apply_translation([(x0 + x1) / 2, (y0 + y1) / 2, 0.0025])
        light.append(border)
        return {"dark": trimesh.util.concatenate(dark), "light": trimesh.util.concatenate(light)}

