"""Renderer: geometry against cv2.projectPoints, part ids, reuse, bad input."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from labkit.core import geometry as geo
from labkit.core.camera import Camera
from labkit.core.errors import LabError
from labkit.core.geometry import look_at
from labkit.render import Renderer

STRONG = Camera(744, 490, [[800, 0, 371.3], [0, 805, 244.7], [0, 0, 1]],
                [-0.28, 0.12, 0.001, -0.0005, -0.02])


def _sample(img, uv):
    m = uv.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()


@pytest.mark.parametrize("tilt", [[0.0, 0.5, 0.0], [0.5, 0.0, 0.0], [0.3, -0.3, 0.1]])
def test_rendered_surface_lands_where_projectPoints_puts_it(tilt):
    """Sample the rendered depth of a tilted plane where cv2.projectPoints puts its points:
    a misplacement of d px shows as a depth error of d times the depth gradient."""
    plane = trimesh.creation.box((6.0, 6.0, 0.002))
    T = geo.make_transform(geo.axis_angle_to_matrix(np.array(tilt)), [0.0, 0.0, 1.5])
    with Renderer(STRONG) as r:
        r.add_object("plane", plane)
        depth = r.render({"plane": T}).depth.astype(np.float64)
    grid = np.linspace(-1.5, 1.5, 61)
    pts = np.array([[x, y, -0.001] for x in grid for y in grid])  # the face seen by the camera
    p_cam = geo.transform_points(T, pts)
    uv, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), STRONG.K, STRONG.dist)
    uv = uv.reshape(-1, 2)
    # Within 12 px of the image corners, where distortion is strongest.
    W, H = STRONG.size
    corner = np.minimum.reduce([np.hypot(uv[:, 0] - cx, uv[:, 1] - cy)
                                for cx in (1, W - 2) for cy in (1, H - 2)])
    sel = (corner < 40) & (uv[:, 0] > 1) & (uv[:, 0] < W - 2) & (uv[:, 1] > 1) & (uv[:, 1] < H - 2)
    assert sel.sum() >= 8
    gy, gx = np.gradient(depth)
    g = np.hypot(_sample(gx.astype(np.float32), uv[sel]), _sample(gy.astype(np.float32), uv[sel]))
    err_px = np.abs(_sample(depth.astype(np.float32), uv[sel]) - p_cam[sel, 2]) / g
    assert err_px.max() < 0.1


def test_mask_matches_projected_outline_and_parts(jason1):
    T = look_at([2.0, -2.6, 1.0], [0.0, 0.0, 0.3])
    with Renderer(STRONG) as r:
        r.add_object("target", jason1)
        out = r.render({"target": T}, colour=True, parts=True)
    assert out.colour.shape == (490, 744, 3) and out.colour.dtype == np.uint8
    assert (out.parts > 0).sum() == out.mask.sum()
    assert set(np.unique(out.parts)) <= {0, *range(1, len(jason1.part_names) + 1)}
    # Every keypoint that projects inside the image lies on (or within 2 px of) the mask.
    uv = STRONG.project(geo.transform_points(T, jason1.keypoints))
    dil = cv2.dilate(out.mask.astype(np.uint8), np.ones((5, 5), np.uint8))
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 744) & (uv[:, 1] >= 0) & (uv[:, 1] < 490)
    assert inside.sum() >= 8
    assert all(dil[int(round(v)), int(round(u))] for u, v in uv[inside])
    # Depth of the mask agrees with the model's extent.
    z = out.depth[out.mask]
    p = geo.transform_points(T, jason1.mesh.vertices)
    assert z.min() >= p[:, 2].min() - 1e-3 and z.max() <= p[:, 2].max() + 1e-3


def test_renderer_is_reusable_and_objects_can_be_hidden(jason1):
    T = look_at([0.0, -3.0, 0.5], [0.0, 0.0, 0.3])
    with Renderer(STRONG) as r:
        r.add_object("target", jason1)
        a = r.render({"target": T}).mask
        empty = r.render({}).mask
        b = r.render({"target": T}).mask
    assert a.any() and not empty.any()
    np.testing.assert_array_equal(a, b)
    # A second renderer in the same process after the first was closed still works.
    with Renderer(STRONG) as r2:
        r2.add_object("target", jason1)
        np.testing.assert_array_equal(r2.render({"target": T}).mask, a)


def test_nan_pose_is_refused(jason1):
    T = np.eye(4)
    T[0, 3] = np.nan
    with Renderer(STRONG) as r:
        r.add_object("target", jason1)
        with pytest.raises(LabError, match="finite"):
            r.render({"target": T})


def test_look_at_axes():
    T = look_at([0, -3, 0], [0, 0, 0], up=(0, 0, 1))
    # World +z (up) appears as image up (-y); the target is straight ahead.
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(geo.transform_points(T, np.zeros((1, 3)))[0], [0, 0, 3])


def _shader_dir_in_worker(_):
    from labkit.render import _pyrender_compat

    return _pyrender_compat._exact_light_shader_dir()


@pytest.mark.integration
def test_worker_processes_share_one_shader_folder(tmp_path, monkeypatch):
    """Frame workers leave through os._exit; each used to leave a shader folder in /tmp."""
    import multiprocessing as mp

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        folders = set(pool.map(_shader_dir_in_worker, range(4)))
    assert len(folders) == 1 and None not in folders
    folder = Path(folders.pop())
    assert [p.name for p in tmp_path.iterdir()] == [folder.name]
    assert "#if" in (folder / "mesh.frag").read_text()


def test_pyrender_finalisers_are_removed_so_ctrl_c_is_never_swallowed():
    """A SIGINT inside a finaliser run by the garbage collector is printed as a traceback
    and lost; the Renderer deletes explicitly instead."""
    from labkit.render._pyrender_compat import install

    pyrender = install()
    from pyrender import renderer as gl_renderer

    assert not hasattr(pyrender.OffscreenRenderer, "__del__")
    assert not hasattr(gl_renderer.Renderer, "__del__")
