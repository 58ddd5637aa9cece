"""Headless rendering of meshes at OpenCV poses into distorted OpenCV cameras (pyrender).

This module owns two things no other module may repeat:

* the OpenCV -> OpenGL camera convention (x right, y down, z forward -> x right, y up,
  z backward), and
* the workarounds pyrender 0.1.45 needs: it renders offscreen through EGL (set here as the
  default, so Mesa's llvmpipe works on a machine with no GPU and no display); it still uses
  ``np.infty``, which numpy 2 removed, so we restore that one alias before importing it; and
  closing one renderer calls ``eglTerminate`` on the display that every other renderer of the
  process shares (EGL displays are per device), which breaks them all, so we destroy only the
  closing renderer's own context; and it renders into a 4x multisampled framebuffer whose
  depth it resolves by taking one sample (on Mesa at (-0.125, +0.375) px from the pixel
  centre) and whose colour it averages, which biases depth and masks and blends part ids at
  edges.  We make that framebuffer single-sampled (``samples=0`` is plain storage in GL), so
  every buffer is sampled at pixel centres; ``supersample`` smooths colour edges instead.
  Finally, pyrender keeps mesh and light nodes in sets, so the draw order of parts that share
  a pose (and so which of two coplanar faces wins, and the order in which lights are summed)
  changes from one process to the next; our scenes keep them in insertion order instead, so
  a frame renders to the same bytes in any process.  And its PBR fragment shader loops over
  lights up to a uniform count; Mesa's llvmpipe runs such loops and branches for every
  pixel, which made colour renders 8x slower than flat ones.  We compile it per light count
  instead (loop bounds are constants, absent light types are compiled out): the same
  arithmetic, the same bytes, 3x faster.

Lens distortion is applied exactly: the scene is rendered by an ideal pinhole camera with
the same focal length over a margin that covers every distorted pixel, then resampled with
``cv2.remap`` through maps built from :meth:`Camera.undistort_pixels`, so a rendered point
lands where ``cv2.projectPoints`` puts it.

One :class:`Renderer` owns one GL context; reuse it across frames.
"""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

if not hasattr(np, "infty"):  # pyrender 0.1.45 (mesh.py) uses the alias numpy 2 removed
    np.infty = np.inf

import pyrender  # noqa: E402
import trimesh  # noqa: E402
from pyrender import renderer as _pyrender_renderer  # noqa: E402
from pyrender.platforms import egl as _pyrender_egl  # noqa: E402
from pyrender.shader_program import ShaderProgramCache  # noqa: E402

from labkit.cad import CadModel  # noqa: E402
from labkit.camera import Camera  # noqa: E402
from labkit.errors import LabkitError  # noqa: E402


def _egl_delete_context_keep_display(self) -> None:
    from OpenGL.EGL import eglDestroyContext

    if self._egl_display is not None and self._egl_context is not None:
        eglDestroyContext(self._egl_display, self._egl_context)
    self._egl_context = None
    self._egl_display = None


_pyrender_egl.EGLPlatform.delete_context = _egl_delete_context_keep_display
_gl_storage_multisample = _pyrender_renderer.glRenderbufferStorageMultisample


def _single_sample_storage(target, _samples, internal_format, width, height):
    return _gl_storage_multisample(target, 0, internal_format, width, height)


_pyrender_renderer.glRenderbufferStorageMultisample = _single_sample_storage


_LIGHT_ARRAYS = (("directional_lights", "MAX_DIRECTIONAL_LIGHTS"),
                 ("spot_lights", "MAX_SPOT_LIGHTS"), ("point_lights", "MAX_POINT_LIGHTS"))


def exact_light_count_shader(src: str) -> str:
    """pyrender's mesh.frag with each light loop bounded by its MAX_* define (set to the
    scene's exact count) instead of the uniform count, and compiled out at 0."""
    for array, macro in _LIGHT_ARRAYS:
        decl = next(line for line in src.splitlines() if f" {array}[{macro}];" in line)
        src = src.replace(decl, f"#if {macro} > 0\n{decl}\n#endif", 1)
        head = f"for (int i = 0; i < n_{array}; i++) {{"
        start = src.index(head)
        depth, end = 1, start + len(head)
        while depth:
            depth += {"{": 1, "}": -1}.get(src[end], 0)
            end += 1
        loop = src[start:end].replace(f"i < n_{array}", f"i < {macro}", 1)
        src = f"{src[:start]}\n#if {macro} > 0\n{loop}\n#endif\n{src[end:]}"
    return src


@functools.cache
def _exact_light_shader_dir() -> str | None:
    """A per-process folder of pyrender's shaders with :func:`exact_light_count_shader`
    applied to mesh.frag (None, keeping pyrender's own, if its shader has changed shape)."""
    src_dir = Path(pyrender.__file__).parent / "shaders"
    try:
        frag = exact_light_count_shader((src_dir / "mesh.frag").read_text())
    except (StopIteration, ValueError, IndexError):
        return None
    folder = tempfile.mkdtemp(prefix="labkit-shaders-")
    atexit.register(shutil.rmtree, folder, True)
    for f in src_dir.iterdir():
        shutil.copy(f, folder)
    Path(folder, "mesh.frag").write_text(frag)
    return folder


class _InsertionOrderedSet(dict):
    """The part of the set interface pyrender's Scene uses, iterating in insertion order."""

    def add(self, item) -> None:
        self[item] = None

    def remove(self, item) -> None:
        del self[item]


def _deterministic_scene(**kwargs) -> pyrender.Scene:
    scene = pyrender.Scene(**kwargs)
    for attr in ("_mesh_nodes", "_point_light_nodes", "_spot_light_nodes",
                 "_directional_light_nodes"):
        setattr(scene, attr, _InsertionOrderedSet.fromkeys(getattr(scene, attr)))
    return scene


# OpenCV camera frame -> OpenGL camera frame.
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class RenderResult:
    """One rendered frame in the distorted camera.

    colour: (H, W, 3) uint8 or None.  depth: (H, W) float32 metres along the optical axis
    (z in the camera frame), 0 where nothing was hit.  mask: (H, W) bool, True on any
    object.  parts: (H, W) uint16 part id (0 background) or None.
    """

    depth: np.ndarray | None
    mask: np.ndarray
    colour: np.ndarray | None = None
    parts: np.ndarray | None = None


@dataclass(frozen=True)
class Light:
    """A light for colour renders.  kind: 'directional' | 'point' | 'spot'.  T_cam_light:
    (4, 4) pose in the OpenCV camera frame; the light shines along its +z axis.  colour: RGB
    in [0, 1]; intensity: pyrender units (W for point/spot, lux for directional)."""

    kind: str
    T_cam_light: np.ndarray
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 3.0
    inner_cone: float = 0.0
    outer_cone: float = np.pi / 4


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
        self._scene = _deterministic_scene(bg_color=[0, 0, 0, 0], ambient_light=[ambient] * 3)
        self._objects: dict[str, list[pyrender.Node]] = {}
        self._part_ids: dict[pyrender.Node, int] = {}
        self._light_nodes: list[pyrender.Node] = []
        self._pinhole, self._map_x, self._map_y = self._undistortion_maps(camera, supersample)
        K = self._pinhole.K
        # pyrender places the principal point in window coordinates whose pixel centres sit
        # at i + 0.5; OpenCV's sit at i.
        gl_cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5,
                                           znear=znear, zfar=zfar)
        self._scene.add(gl_cam, pose=np.eye(4))
        try:
            self._gl = pyrender.OffscreenRenderer(self._pinhole.width, self._pinhole.height)
        except Exception as e:  # no EGL / GL driver
            raise LabkitError(f"could not open an offscreen OpenGL context ({e}); headless "
                              "rendering needs Mesa's EGL (libegl1, libgl1-mesa-dri)") from None
        self._light_counts = [0, 0, 0]  # directional, spot, point: pyrender's order
        shader_dir = _exact_light_shader_dir()
        if shader_dir is not None:
            gl_renderer = self._gl._renderer
            gl_renderer._program_cache = ShaderProgramCache(shader_dir=shader_dir)
            limits = gl_renderer._compute_max_n_lights
            gl_renderer._compute_max_n_lights = lambda flags: [
                min(n, m) for n, m in zip(self._light_counts, limits(flags), strict=True)]

    @staticmethod
    def _undistortion_maps(camera: Camera, supersample: float):
        """Pinhole camera covering every distorted pixel, and cv2.remap maps into it."""
        W, H = camera.size
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        xy = camera.undistort_pixels(np.stack([u.ravel(), v.ravel()], -1))
        if not np.isfinite(xy).all():
            raise LabkitError("the lens distortion cannot be inverted over the image")
        f = camera.K[0, 0] * supersample
        fy = camera.K[1, 1] * supersample
        margin = 2.0
        # The pinhole principal point sits a whole number of pixels from the (scaled) output
        # one, so near the optical axis the maps hit pixel centres and nearest-neighbour
        # sampling of masks and part ids is unbiased.
        cx = camera.K[0, 2] * supersample
        cy = camera.K[1, 2] * supersample
        x0 = -(cx + np.ceil(-xy[:, 0].min() * f + margin - cx))
        y0 = -(cy + np.ceil(-xy[:, 1].min() * fy + margin - cy))
        x1, y1 = xy[:, 0].max() * f + margin, xy[:, 1].max() * fy + margin
        Wr, Hr = int(np.ceil(x1 - x0)) + 1, int(np.ceil(y1 - y0)) + 1
        if Wr * Hr > 64e6:
            raise LabkitError(f"the undistorted view would be {Wr}x{Hr} px: is the distortion "
                              "plausible?")
        K = np.array([[f, 0.0, -x0], [0, fy, -y0], [0, 0, 1.0]])
        pinhole = Camera(Wr, Hr, K, np.zeros(5))
        map_x = (K[0, 0] * xy[:, 0] + K[0, 2]).reshape(H, W)
        map_y = (K[1, 1] * xy[:, 1] + K[1, 2]).reshape(H, W)
        return pinhole, map_x.astype(np.float32), map_y.astype(np.float32)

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
                        raise LabkitError(f"pose of {name!r} must be a finite 4x4 transform")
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


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_cam_world (4, 4) of an OpenCV camera at ``eye`` looking at ``target`` (world, m),
    image 'up' towards world ``up``."""
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], axis=1)
    T = np.eye(4)
    T[:3, :3] = R_world_cam.T
    T[:3, 3] = -R_world_cam.T @ eye
    return T
