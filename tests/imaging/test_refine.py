"""labkit.imaging.refine: the moving-edges search, against edges placed analytically."""

import cv2
import numpy as np

from labkit.imaging.refine import edge_gradients, match_edges


def _straight_edge(position: float, size: int = 64, factor: int = 16) -> np.ndarray:
    """(size, size) float32: 1 left of the vertical line u = position (pixel centres at
    integers), 0 right of it, each pixel the covered fraction of its area (rendered at
    ``factor`` times the resolution and area-averaged), blurred as optics blur it."""
    u_fine = (np.arange(size * factor) + 0.5) / factor - 0.5
    row = (u_fine < position).astype(np.float32)
    fine = np.tile(row, (size * factor, 1))
    img = cv2.resize(fine, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(img, (0, 0), 0.6)


def test_an_edge_between_pixel_centres_is_found_where_it_is():
    """Sampling the gradient bicubically, the search from a pixel centre finds a straight
    edge placed at every tenth of a pixel to within 0.08 px.  Sampled bilinearly, the
    gradient of an edge half-way between two pixel centres is flat between them, and the
    parabola puts it on the search's grid, a quarter of a pixel off."""
    uv = np.array([[30.0, 32.0]])
    normal = np.array([[1.0, 0.0]])
    for position in np.arange(30.0, 31.0, 0.1):
        grad = edge_gradients(_straight_edge(position))
        found, ok = match_edges(grad, uv, normal, 2.0, interpolation=cv2.INTER_CUBIC)
        assert ok[0]
        assert abs(found[0, 0] - position) < 0.08, (position, found[0, 0])
    found, _ = match_edges(edge_gradients(_straight_edge(30.5)), uv, normal, 2.0)
    assert abs(found[0, 0] - 30.5) > 0.2
