"""Every workaround pyrender 0.1.45 needs, in one place, applied by an explicit :func:`install`.

* It renders offscreen through EGL, set here as the default platform before pyrender or
  PyOpenGL is imported, so Mesa's llvmpipe works on a machine with no GPU and no display.
* It still uses ``np.infty``, which numpy 2 removed; the one alias is restored.
* Closing one renderer calls ``eglTerminate`` on the display that every other renderer of
  the process shares (EGL displays are per device), which breaks them all; only the closing
  renderer's own context is destroyed instead.
* It renders into a 4x multisampled framebuffer whose depth it resolves by taking one sample
  (on Mesa at (-0.125, +0.375) px from the pixel centre) and whose colour it averages, which
  biases depth and masks and blends part ids at edges.  The framebuffer is made
  single-sampled (``samples=0`` is plain storage in GL), so every buffer is sampled at pixel
  centres; the renderer's ``supersample`` smooths colour edges instead.
* It keeps mesh and light nodes in sets, so the draw order of parts that share a pose (which
  of two coplanar faces wins, the order in which lights are summed) changes from one process
  to the next; :func:`deterministic_scene` keeps them in insertion order, so a frame renders
  to the same bytes in any process.
* Its PBR fragment shader loops over lights up to a uniform count, and Mesa's llvmpipe runs
  such loops and branches for every pixel.  :func:`use_exact_light_shader` compiles it per
  light count instead (loop bounds are constants, absent light types compiled out): the same
  arithmetic and the same bytes, several times faster (docs/benchmarks.md).

* Its renderers' ``__del__`` finalisers call ``delete()`` again from the garbage collector.
  A Ctrl-C that arrives while one runs is printed as "Exception ignored in ... __del__ ...
  KeyboardInterrupt" with a traceback, and is lost. :class:`labkit.render.Renderer`
  deletes its renderer explicitly in ``close()``, so the finalisers are removed.

* A Ctrl-C that lands while PyOpenGL converts a call's arguments comes out of ctypes as
  ``ctypes.ArgumentError("argument 2: KeyboardInterrupt: ")``, not as the interrupt, so
  the steps' Ctrl-C handling missed it and printed a traceback.
  :func:`interrupt_passes_through` makes a render raise it as the ``KeyboardInterrupt``
  it is.

The patches were written against pyrender 0.1.45; :func:`install` warns once on another
version, and a patch whose target has changed shape is skipped rather than forced.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import shutil
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

TESTED_VERSION = "0.1.45"


@functools.cache
def install():
    """Apply the workarounds (once per process) and return the pyrender module."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import numpy as np

    if not hasattr(np, "infty"):  # pyrender 0.1.45 (mesh.py) uses the alias numpy 2 removed
        np.infty = np.inf
    import pyrender
    from pyrender import renderer as gl_renderer
    from pyrender.platforms import egl

    version = getattr(pyrender, "__version__", "unknown")
    if version != TESTED_VERSION:
        log.warning("pyrender %s: labkit's rendering workarounds were written for %s; renders "
                    "may differ", version, TESTED_VERSION)
    if hasattr(egl.EGLPlatform, "delete_context"):
        egl.EGLPlatform.delete_context = _egl_delete_context_keep_display
    for cls in (gl_renderer.Renderer, pyrender.OffscreenRenderer):
        if "__del__" in vars(cls):
            del cls.__del__
    pyrender.OffscreenRenderer.render = interrupt_passes_through(pyrender.OffscreenRenderer.render)
    storage = getattr(gl_renderer, "glRenderbufferStorageMultisample", None)
    if storage is not None:
        gl_renderer.glRenderbufferStorageMultisample = functools.partial(_single_sample_storage,
                                                                         storage)
    return pyrender


def interrupt_passes_through(call):
    """``call``, with a KeyboardInterrupt that ctypes wrapped in an ArgumentError raised as
    itself."""
    @functools.wraps(call)
    def wrapped(*args, **kwargs):
        try:
            return call(*args, **kwargs)
        except ctypes.ArgumentError as e:
            if isinstance(e.__context__, KeyboardInterrupt) or "KeyboardInterrupt" in str(e):
                raise KeyboardInterrupt from e
            raise
    return wrapped


def _egl_delete_context_keep_display(self) -> None:
    from OpenGL.EGL import eglDestroyContext

    if self._egl_display is not None and self._egl_context is not None:
        eglDestroyContext(self._egl_display, self._egl_context)
    self._egl_context = None
    self._egl_display = None


def _single_sample_storage(multisample_storage, target, _samples, internal_format, width,
                           height):
    return multisample_storage(target, 0, internal_format, width, height)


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
    """A folder of pyrender's shaders with :func:`exact_light_count_shader` applied to
    mesh.frag (None, keeping pyrender's own, if its shader has changed shape).

    The folder is named by the hash of its contents and shared by every process: frame
    workers leave through ``os._exit``, which skips atexit, so a per-process folder would be
    left behind by each of them."""
    src_dir = Path(install().__file__).parent / "shaders"
    try:
        frag = exact_light_count_shader((src_dir / "mesh.frag").read_text())
    except (StopIteration, ValueError, IndexError):
        return None
    files = {f.name: f.read_bytes() for f in sorted(src_dir.iterdir()) if f.is_file()}
    files["mesh.frag"] = frag.encode()
    digest = hashlib.sha256(b"".join(n.encode() + b"\0" + b + b"\0"
                                     for n, b in sorted(files.items()))).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / f"labkit-shaders-{digest}-{os.getuid()}"
    if not folder.is_dir():
        staging = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
        for name, data in files.items():
            (staging / name).write_bytes(data)
        try:
            staging.rename(folder)
        except OSError:  # another process got there first, with the same contents
            shutil.rmtree(staging, ignore_errors=True)
    return str(folder)


class _InsertionOrderedSet(dict):
    """The part of the set interface pyrender's Scene uses, iterating in insertion order."""

    def add(self, item) -> None:
        self[item] = None

    def remove(self, item) -> None:
        del self[item]


def deterministic_scene(**kwargs):
    """A pyrender Scene whose mesh and light nodes iterate in insertion order."""
    scene = install().Scene(**kwargs)
    for attr in ("_mesh_nodes", "_point_light_nodes", "_spot_light_nodes",
                 "_directional_light_nodes"):
        setattr(scene, attr, _InsertionOrderedSet.fromkeys(getattr(scene, attr)))
    return scene




def use_exact_light_shader(offscreen, light_counts) -> None:
    """Make an OffscreenRenderer compile mesh.frag for the scene's exact light counts;
    ``light_counts()`` gives [directional, spot, point] (pyrender's order).  Does nothing
    if pyrender's shader has changed shape."""
    from pyrender.shader_program import ShaderProgramCache

    shader_dir = _exact_light_shader_dir()
    if shader_dir is None:
        return
    gl_renderer = offscreen._renderer
    gl_renderer._program_cache = ShaderProgramCache(shader_dir=shader_dir)
    limits = gl_renderer._compute_max_n_lights
    gl_renderer._compute_max_n_lights = lambda flags: [
        min(n, m) for n, m in zip(light_counts(), limits(flags), strict=True)]
