"""Headless rendering: :class:`Renderer` (pyrender through EGL), :class:`Light`,
:class:`RenderResult` and :func:`area_downsample` (a render at a camera's ``scaled``
resolution integrated over each pixel).  The GL backend is imported only when a Renderer is
asked for, so code that only describes scenes (``labkit.render.scene``) never loads it."""

from labkit.render.scene import Light, RenderResult, area_downsample

__all__ = ["Light", "RenderResult", "Renderer", "area_downsample"]


def __getattr__(name):
    if name == "Renderer":
        from labkit.core.fileio import signals_held

        # The backend (trimesh, pyrender, networkx) loads here, under the Ctrl-C guard that
        # labkit.core.cad explains: every renderer of the steps comes through this import.
        with signals_held():
            from labkit.render.renderer import Renderer

        return Renderer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
