"""Target detection in visible and thermal images.

Thermal images are low contrast, blurry, 14/16-bit and often polarity-inverted (a heated
target's dark paint is the warm part).  :func:`detect` tries a documented chain of
preprocessing paths in order and reports which one found the target:

1. ``raw``      : the image, robustly normalised to 8 bit (1st-99.5th percentile)
2. ``inverted`` : the same, inverted (warm squares/circles appear dark)
3. ``clahe``    : CLAHE on the normalised image (local contrast)
4. ``clahe-inv``: CLAHE, inverted
5. ``up2``, ``up2-inv``: 2x upsampled CLAHE image for small sensors (corners scaled back)

Visible images usually stop at ``raw``.  Chessboard corners come back in a canonical order
(the first inner square is the dark one in the image as recorded, see
:func:`canonical_chessboard_order`), so a thermal target of inverted polarity comes back
half a turn from the visible one; the stereo solver tests and records that.

Chessboards go through two chains.  The fast one finds the board with the classic detector
on a half-size copy (quick to find, and quick to give up on an image without a board), then
refines the corners at full size with ``cornerSubPix``, its window a third of the smallest
square.  It finds most of the frames the exhaustive chain finds, with unbiased corners,
and gives up on an image without a board ten times sooner.  ``findChessboardCornersSB``
in accuracy mode is as close but biased (its corners sit a little too far from the image
centre, which moves the principal point); docs/calibration.md has the figures.  The
exhaustive
chain runs the classic detector at full size, then ``findChessboardCornersSB`` on the
whole image (both refined the same way: SB's own corners sit ~0.1 px off on average), on
every preprocessing path.
:func:`detect` tries the fast chain on every path, then the exhaustive one;
``calib.pipeline.detect_all`` runs the exhaustive chain only when the fast one found too
few views.  Circle grids use ``findCirclesGrid`` with a
blob detector for dark circles (the inverted paths turn warm, bright circles dark); ChArUco
uses OpenCV's aruco module and accepts partial boards.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calib.targets import Target
from labkit.core.image import to_uint8


@dataclass
class Detection:
    """Target points found in one image.  corners: (N, 2) float32 pixels; ids: (N,) indices
    into ``Target.object_points()``; path: the preprocessing path that found them."""

    corners: np.ndarray
    ids: np.ndarray
    path: str


def _paths(gray8: np.ndarray, thermal: bool):
    yield "raw", gray8, 1.0
    if not thermal:
        return
    yield "inverted", 255 - gray8, 1.0
    clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray8)
    yield "clahe", clahe, 1.0
    yield "clahe-inv", 255 - clahe, 1.0
    if max(gray8.shape) < 1000:
        up = cv2.resize(clahe, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
        yield "up2", up, 2.0
        yield "up2-inv", 255 - up, 2.0


def _classic(gray: np.ndarray, target: Target, scale: float) -> np.ndarray | None:
    """The classic detector on a copy resized by ``scale``, corners refined at full size by
    ``cornerSubPix`` with a window a third of the smallest square (it then never reaches
    the next corner)."""
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale,
                                                 interpolation=cv2.INTER_AREA)
    ok, corners = cv2.findChessboardCorners(
        small, target.pattern_size,
        flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    return _refine(gray, (corners + 0.5) / scale - 0.5, target)  # pixel centres


def _refine(gray: np.ndarray, corners: np.ndarray, target: Target) -> np.ndarray | None:
    """Corners (N, 2) pixels refined by ``cornerSubPix`` at full size, with a window a third
    of the smallest square, then repaired (:func:`repair_chessboard_corners`)."""
    grid = corners.reshape(target.rows, target.cols, 2)
    square = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                 np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
    win = int(np.clip(square / 3.0, 2, 12))
    refined = _subpix(gray, corners.reshape(-1, 2), win)
    return repair_chessboard_corners(gray, refined, target, win)


def _subpix(gray: np.ndarray, corners: np.ndarray, win: int) -> np.ndarray:
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
    return cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2), (win, win),
                            (-1, -1), crit).reshape(-1, 2)


def grid_outliers(corners: np.ndarray, target: Target, tol: float = 0.2
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Chessboard corners that disagree with their neighbours.

    corners: (rows x cols, 2) pixels in the detector's row-major order.  Each corner is
    predicted by a homography from the board grid to the corners of its 5 x 5
    neighbourhood, itself left out; lens distortion bends a neighbourhood far less than a
    square.  Least squares first (fast); where that misses by more than half the tolerance
    (a stray corner, or a neighbour of one), least median of squares decides, which a bad
    neighbour does not sway.  Returns the (N,) bool mask of corners more than ``tol`` of the
    local square size from their prediction, and the (N, 2) predictions."""
    grid = np.stack(np.meshgrid(np.arange(target.cols), np.arange(target.rows)), -1)
    grid = grid.reshape(-1, 2).astype(np.float64)
    pts = corners.reshape(-1, 2).astype(np.float64)
    bad = np.zeros(len(pts), bool)
    predicted = pts.copy()
    for k, cr in enumerate(grid):
        near = (np.abs(grid - cr).max(1) <= 2) & (np.arange(len(pts)) != k)
        for method, limit in ((0, 0.5 * tol), (cv2.LMEDS, tol)):
            H, _ = cv2.findHomography(grid[near], pts[near], method)
            if H is None:
                break
            p = H @ [cr[0], cr[1], 1.0]
            predicted[k] = p[:2] / p[2]
            step = np.linalg.norm(H[:2, :2], axis=0).min() / abs(p[2])
            bad[k] = np.linalg.norm(predicted[k] - pts[k]) > limit * step
            if not bad[k]:
                break
    return bad, predicted


def _smooth_grid(corners: np.ndarray, target: Target, tol: float) -> bool:
    """True when every second difference along the rows and columns of the corner grid is
    under ``tol`` of the local square: no corner can be a stray (a corner d off its place
    makes one of them at least d), so the homography check is skipped.
    Perspective and distortion bend a grid's second differences far less."""
    grid = corners.reshape(target.rows, target.cols, 2).astype(np.float64)
    for g in (grid, grid.transpose(1, 0, 2)):  # along columns, then along rows
        step = np.linalg.norm(np.diff(g, axis=0), axis=2)
        d2 = np.linalg.norm(np.diff(g, n=2, axis=0), axis=2)
        if (d2 > tol * np.minimum(step[:-1], step[1:])).any():
            return False
    return True


def repair_chessboard_corners(gray: np.ndarray, corners: np.ndarray, target: Target,
                              win: int) -> np.ndarray | None:
    """Refined chessboard corners with the classic detector's occasional strays fixed.

    On a board that fills the image, ``findChessboardCorners`` sometimes places a corner
    inside a square, where ``cornerSubPix`` has no gradient to move it by (the simulator's
    thermal views at 0.7 m: up to 4 of 54 corners, 25 px off).  Strays
    (:func:`grid_outliers`) are refined again from their neighbours' prediction; None if
    any still disagrees (the caller tries its next path)."""
    if _smooth_grid(corners, target, 0.1):
        return corners
    bad, predicted = grid_outliers(corners, target)
    if not bad.any():
        return corners
    h, w = gray.shape[:2]
    p = predicted[bad]
    if ((p < win) | (p > [w - 1 - win, h - 1 - win])).any():
        return None  # the corner's neighbours place it off the image: no window to refine in
    out = corners.copy()
    out[bad] = _subpix(gray, predicted[bad], win)
    return None if grid_outliers(out, target)[0].any() else out


def _chessboard_fast(gray: np.ndarray, target: Target) -> np.ndarray | None:
    return _classic(gray, target, 0.5 if min(gray.shape) >= 400 else 1.0)


def _chessboard(gray: np.ndarray, target: Target) -> np.ndarray | None:
    corners = _classic(gray, target, 1.0)
    if corners is not None:
        return corners
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
    ok, corners = cv2.findChessboardCornersSB(gray, target.pattern_size, flags=flags)
    return _refine(gray, corners.reshape(-1, 2), target) if ok else None


def _square_mean(gray: np.ndarray, quad: np.ndarray) -> float:
    """Mean intensity inside the quadrilateral of 4 corner pixels (shrunk towards its centre
    so the blurred edges do not count)."""
    c = quad.mean(0)
    poly = np.round(c + 0.5 * (quad - c)).astype(np.int32)
    mask = np.zeros(gray.shape, np.uint8)
    cv2.fillConvexPoly(mask, poly, 1)
    return float(gray[mask > 0].mean()) if mask.any() else 0.0


def canonical_chessboard_order(gray: np.ndarray, corners: np.ndarray, target: Target
                               ) -> np.ndarray:
    """Order chessboard corners so the first inner square (corners 0, 1, cols, cols+1) is
    the darker of it and the last one: detectors may start from either end of the board,
    and a polarity-inverted (thermal) image starts them from the other.  A board whose
    pattern is symmetric under a half turn (both square counts odd) keeps its order."""
    c, n = target.cols, len(corners)
    if (c + 1) % 2 == 1 and (target.rows + 1) % 2 == 1:
        return corners
    first = _square_mean(gray, corners[[0, 1, c + 1, c]])
    last = _square_mean(gray, corners[[n - 1, n - 2, n - 2 - c, n - 1 - c]])
    return corners[::-1].copy() if first > last else corners


def _circles(gray: np.ndarray, target: Target) -> np.ndarray | None:
    params = cv2.SimpleBlobDetector_Params()
    params.filterByColor = True
    params.blobColor = 0  # dark circles; the inverted paths cover warm (bright) ones
    params.minArea = 8
    params.maxArea = gray.shape[0] * gray.shape[1] / 20
    params.filterByCircularity = True
    params.minCircularity = 0.6
    params.filterByConvexity = False
    params.filterByInertia = True
    params.minInertiaRatio = 0.2
    detector = cv2.SimpleBlobDetector_create(params)
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if target.kind == "acircles" else \
        cv2.CALIB_CB_SYMMETRIC_GRID
    ok, centres = cv2.findCirclesGrid(gray, target.pattern_size,
                                      flags=flags | cv2.CALIB_CB_CLUSTERING,
                                      blobDetector=detector)
    if not ok:
        ok, centres = cv2.findCirclesGrid(gray, target.pattern_size, flags=flags,
                                          blobDetector=detector)
    return centres.reshape(-1, 2) if ok else None


def _charuco(gray: np.ndarray, target: Target) -> tuple[np.ndarray, np.ndarray] | None:
    detector = cv2.aruco.CharucoDetector(target.charuco_board())
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    return corners.reshape(-1, 2), ids.ravel()


def detect(image: np.ndarray, target: Target, thermal: bool = False, chain: str = "all"
           ) -> Detection | None:
    """Find the target in one image (any bit depth, colour or mono); None if not found.

    chain: "all" (the fast chessboard chain on every path, then the exhaustive one), "fast"
    or "exhaustive" (one of them).  Circle grids and ChArUco have one chain, run for any."""
    gray8 = to_uint8(image)
    if target.kind == "chessboard" and chain == "all":
        return _detect(gray8, target, thermal, "fast") or \
            _detect(gray8, target, thermal, "exhaustive")
    return _detect(gray8, target, thermal, chain)


def _detect(gray8: np.ndarray, target: Target, thermal: bool, chain: str
            ) -> Detection | None:
    n_all = len(target.object_points())
    for name, img, scale in _paths(gray8, thermal):
        if target.kind == "charuco":
            found = _charuco(img, target)
            if found is None:
                continue
            corners, ids = found
        else:
            if target.kind == "chessboard":
                corners = (_chessboard_fast if chain == "fast" else _chessboard)(img, target)
            else:
                corners = _circles(img, target)
            if corners is None:
                continue
            ids = np.arange(n_all)
        if scale != 1.0:
            # Pixel centres: u = (u_up + 0.5) / s - 0.5.
            corners = (corners + 0.5) / scale - 0.5
        if target.kind == "chessboard":
            corners = canonical_chessboard_order(gray8, corners, target)
        return Detection(corners.astype(np.float32), ids.astype(np.int32), name)
    return None
