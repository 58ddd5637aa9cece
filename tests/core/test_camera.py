"""Camera: pixel rays and the pinhole cover the renderer resamples from, without any GL."""

import cv2
import numpy as np

from labkit.core.camera import Camera

CAM = Camera(160, 120, [[150.0, 0, 81.3], [0, 151.0, 58.9], [0, 0, 1]],
             [-0.3, 0.12, 1e-3, -8e-4, -0.02])


def test_pixel_rays_project_back_onto_their_pixels():
    rays = CAM.pixel_rays()
    uv, _ = cv2.projectPoints(rays.reshape(-1, 3), np.zeros(3), np.zeros(3), CAM.K, CAM.dist)
    u, v = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    np.testing.assert_allclose(uv.reshape(CAM.height, CAM.width, 2),
                               np.stack([u, v], -1), atol=1e-6)


def test_pinhole_cover_maps_match_projectPoints():
    """Every distorted pixel samples the ideal pinhole image where the same ray lands: the
    pinhole position the maps give, back-projected and put through cv2.projectPoints with
    the real distortion, is the pixel itself.  The cover holds every pixel."""
    pinhole, map_x, map_y = CAM.pinhole_cover(supersample=2.0)
    assert np.all((map_x >= 0) & (map_x <= pinhole.width - 1))
    assert np.all((map_y >= 0) & (map_y <= pinhole.height - 1))
    K = pinhole.K
    rays = np.stack([(map_x - K[0, 2]) / K[0, 0], (map_y - K[1, 2]) / K[1, 1],
                     np.ones_like(map_x)], -1).astype(np.float64)
    uv, _ = cv2.projectPoints(rays.reshape(-1, 3), np.zeros(3), np.zeros(3), CAM.K, CAM.dist)
    u, v = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    # float32 maps: a few thousandths of a pixel.
    np.testing.assert_allclose(uv.reshape(CAM.height, CAM.width, 2), np.stack([u, v], -1),
                               atol=5e-3)
    assert np.allclose(np.diag(K)[:2], 2.0 * np.diag(CAM.K)[:2])
