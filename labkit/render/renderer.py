"""Headless rendering of meshes at OpenCV poses into distorted OpenCV cameras (pyrender).

This module owns the OpenCV -> OpenGL camera convention (x right, y down, z forward ->
x right, y up, z backward); every workaround pyrender needs is in :mod:`._pyrender_compat`.

Lens distortion is applied exactly: the scene is rendered by an ideal pinhole camera with
the same focal length over a margin that covers every distorted pixel
(:meth:`Camera.pinhole_cover`), then resampled with ``cv2.remap``, so a rendered point lands
where ``cv2.projectPoints`` puts it.

One :class:`Renderer` owns one GL context; reuse it across frames.
"""

from __future__ import annotations

import cv2
import numpy as np
import trimesh

from labkit.core.cad import CadModel
from labkit.core.camera import Camera
from labkit.core.errors import LabError
from labkit.render import _pyrender_compat
from labkit.render.scene import Light, RenderResult

pyrender = _pyrender_compat.install()

# OpenCV camera frame -> OpenGL camera frame.
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _material(rgb, metallic=0.0, roughness=0.6,
              emissive=(0.0, 0.0, 0.0)) -> pyrender.MetallicRoughnessMaterial:
    return pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[*np.clip(rgb, 0, 1), 1.0], metallicFactor=metallic,
        roughnessFactor=roughness, emissiveFactor=list(emissive), doubleSided=True)


class Renderer:
    """Renders registered objects at OpenCV poses into one distorted camera.

    camera: the output camera (image size, K, distortion).  supersample: resolution factor
    of the internal pinhole render (1 is exact in geometry; >1 smooths edges).
    """

    def __init__(self, camera: Camera, supersample: float = 1.0, znear: float = 0.02,
                 zfar: float = 100.0, ambient: float = 0.15):
        self.camera = camera
        self._scene = _pyrender_compat.deterministic_scene(bg_color=[0, 0, 0, 0],
                                                          ambient_light=[ambient] * 3)
        self._objects: dict[str, list[pyrender.Node]] = {}
        self._part_ids: dict[pyrender.Node, int] = {}
        self._light_nodes: list[pyrender.Node] = []
        self._pinhole, self._map_x, self._map_y = camera.pinhole_cover(supersample)
        K = self._pinhole.K
        # pyrender places the principal point in window coordinates whose pixel centres sit
        # at i + 0.5; OpenCV's sit at i.
        gl_cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5,
                                           znear=znear, zfar=zfar)
        self._scene.add(gl_cam, pose=np.eye(4))
        try:
            self._gl = pyrender.OffscreenRenderer(self._pinhole.width, self._pinhole.height)
        except Exception as e:  # no EGL / GL driver
            raise LabError(f"could not open an offscreen OpenGL context ({e}); headless "
                              "rendering needs Mesa's EGL (libegl1, libgl1-mesa-dri)") from None
        self._light_counts = [0, 0, 0]  # directional, spot, point: pyrender's order
        _pyrender_compat.use_exact_light_shader(self._gl, lambda: self._light_counts)

    # -- scene -------------------------------------------------------------------------------
    def add_object(self, name: str, model: CadModel | trimesh.Trimesh,
                   part_id_offset: int = 0, smooth: bool = False,
                   materials: dict[str, tuple] | None = None) -> None:
        """Register an object: a CadModel (one node per part, part ids 1.. + offset) or a
        plain mesh (one node, id 1 + offset).  Its pose is given per render call.

        materials: optional part name -> (rgb, metallic, roughness[, emissive rgb]) for
        colour renders; parts not named keep the model's diffuse colour.
        """
        if name in self._objects:
            raise ValueError(f"object {name!r} already added")
        if isinstance(model, trimesh.Trimesh):
            items = [("mesh", 1, model, np.full(3, 0.7))]
        else:
            items = [(p, model.part_id(p), m, model.colours.get(p, np.full(3, 0.7)))
                     for p, m in model.parts.items()]
        nodes = []
        for part, pid, mesh, rgb in items:
            spec = (materials or {}).get(part, (rgb,))
            pm = pyrender.Mesh.from_trimesh(mesh, material=_material(*spec), smooth=smooth)
            node = pyrender.Node(mesh=pm, matrix=np.eye(4))
            self._scene.add_node(node)
            self._part_ids[node] = pid + part_id_offset
            nodes.append(node)
        self._objects[name] = nodes

    def set_lights(self, lights: list[Light]) -> None:
        """Replace the scene's lights (poses in the OpenCV camera frame)."""
        for node in self._light_nodes:
            self._scene.remove_node(node)
        self._light_nodes = []
        for L in lights:
            if L.kind == "directional":
                gl = pyrender.DirectionalLight(color=L.colour, intensity=L.intensity)
            elif L.kind == "point":
                gl = pyrender.PointLight(color=L.colour, intensity=L.intensity)
            elif L.kind == "spot":
                gl = pyrender.SpotLight(color=L.colour, intensity=L.intensity,
                                        innerConeAngle=L.inner_cone,
                                        outerConeAngle=L.outer_cone)
            else:
                raise ValueError(f"unknown light kind {L.kind!r}")
            # pyrender lights shine along their local -z; ours along +z (OpenCV style).
            pose = GL_FROM_CV @ np.asarray(L.T_cam_light, np.float64) @ np.diag([1, 1, -1, 1])
            pose[:3, 0] = np.cross(pose[:3, 1], pose[:3, 2])
            self._light_nodes.append(self._scene.add(gl, pose=pose))
        self._light_counts = [sum(L.kind == k for L in lights)
                              for k in ("directional", "spot", "point")]

    # -- rendering ---------------------------------------------------------------------------
    def _set_poses(self, poses: dict[str, np.ndarray]) -> None:
        for name, nodes in self._objects.items():
            T = poses.get(name)
            visible = T is not None
            for node in nodes:
                node.mesh.is_visible = visible
                if visible:
                    T = np.asarray(T, np.float64)
                    if T.shape != (4, 4) or not np.isfinite(T).all():
                        raise LabError(f"pose of {name!r} must be a finite 4x4 transform")
                    self._scene.set_pose(node, GL_FROM_CV @ T)

    def _remap(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(img, self._map_x, self._map_y, interp, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    def _remap_depth(self, depth: np.ndarray) -> np.ndarray:
        """Bilinear inside surfaces; nearest where the 2x2 footprint touches background, so
        edges never blend a surface with the empty background."""
        hit = (depth > 0).astype(np.float32)
        lin = self._remap(depth, nearest=False)
        cover = self._remap(hit, nearest=False)
        near = self._remap(depth, nearest=True)
        return np.where(cover > 0.999, lin, near).astype(np.float32)

    def render(self, poses: dict[str, np.ndarray], colour: bool = False,
               parts: bool = False, depth: bool = True) -> RenderResult:
        """Render the objects named in ``poses`` (T_cam_obj, (4, 4), m); others are hidden.

        Depth and mask by default; colour and the part map on request.  Each is one GL pass
        that brings depth along, so depth with colour or parts costs nothing more;
        ``depth=False`` with ``parts=True`` leaves depth None (the mask then comes from the
        part map).
        """
        if not (depth or parts or colour):
            raise ValueError("render nothing? ask for depth, colour or parts")
        self._set_poses(poses)
        col = raw_depth = part_map = None
        if colour:
            rgb, raw_depth = self._gl.render(self._scene)
            col = self._remap(rgb, nearest=False)
        if parts:
            seg_map = {n: self._seg_colour(i) for n, i in self._part_ids.items()
                       if n.mesh.is_visible}
            seg, seg_depth = self._gl.render(self._scene, flags=pyrender.RenderFlags.SEG,
                                             seg_node_map=seg_map)
            seg = self._remap(np.ascontiguousarray(seg), nearest=True).astype(np.uint16)
            part_map = seg[..., 0] | (seg[..., 1] << 8)
            if raw_depth is None:
                raw_depth = seg_depth
        elif depth and raw_depth is None:
            raw_depth = self._gl.render(self._scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
        depth_map = None
        if colour or depth:
            depth_map = self._remap_depth(np.asarray(raw_depth, np.float32))
        mask = depth_map > 0 if depth_map is not None else part_map > 0
        return RenderResult(depth=depth_map, mask=mask, colour=col, parts=part_map)

    @staticmethod
    def _seg_colour(pid: int) -> tuple[int, int, int]:
        return (pid & 0xFF, (pid >> 8) & 0xFF, 0)

    def close(self) -> None:
        if self._gl is not None:
            self._gl.delete()
            self._gl = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
