"""``labkit register``: the mock-up's T_body_cad registered from the images of every sequence.

Motive's rigid body sits wherever its markers put it; the markers were glued on by hand and
measured to a few millimetres, so the marker fit of ``labkit ingest`` leaves T_body_cad off
by about a millimetre and a few tenths of a degree, the largest error of the ground truth.
It is one constant transform for every frame of every sequence, so the images can pin it
down: the CAD is rendered at the ingested pose of many frames in both cameras, its occluding
contours are matched to the image edges (:mod:`labkit.imaging.refine`'s moving-edges
search), and one correction of T_body_cad, shared by all frames, minimises the robust
point-to-edge distances; rounds with shrinking searches re-render at the current estimate.
Each camera has its own edge bias (its edges can sit a fraction of a pixel off the outline),
and the mock-up's scale against its CAD is fitted too and reported (a printed or machined
mock-up is rarely its CAD's size).  Where a pixel sees little enough of the mock-up (about
full resolution; ``subpixel_edges``) the outline the image edges are measured against is the
CAD's coverage of each pixel (:func:`_coverage`), and the edges are found to a fraction of a
pixel.  Unless a rigid fit
is asked for (``fit_parts`` False) or the CAD has one part, where each of its parts sits
against the CAD is fitted as well: a dish or an antenna glued on a millimetre off tilts a
rigid registration (at 0.6 m from the bus base, 1 mm is 0.1 deg).  Each part but a reference
one then gets an offset, held near zero by a prior, and the pose is the reference part's, by
default the CAD's largest by area; the parts share one rotation, so their own outlines fix
it whatever their offsets.  Every fit, the rigid one too, matches only samples whose surface
behind is that part's alone (:func:`silhouette_samples`): a part's offset is fitted to them,
and where two parts' outlines run side by side a mock-up's parts a millimetre off their CAD
places grow the outline, which a rigid fit's scale took up.  The part fit holds the scale of
a rigid fit of the same frames (:func:`_fit`).  On full-resolution captures it gives the
better T_body_cad on four of five, in rotation by a factor of two; on the fifth the
reference part's own edges move it (docs/ingest.md).  When its cameras disagree, the
registration is made again with the visible camera's faint outline left out
(:func:`_retry_faint`), and then the rigid fit is kept if its cameras and its views agree
better (:func:`_fall_back`).  Frames whose edges disagree with the rest (a bad exposure, an
occlusion) are dropped after the first solve.  On request (``faint_edge``) the visible
camera's samples where the mock-up meets the background faintly, as when only ambient light
reaches it, are left out (:func:`_leave_out_faint`).

The correction ``E = (omega, v)`` acts in the CAD frame, T_body_cad' = T_body_cad E, so every
pose of every sequence becomes T_ct E: poses.csv, poses_lwir.csv and their uncertainty
(poses_sigma.csv) are rewritten with it, calib.yaml gets the new T_body_cad.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi

from labkit.core import geometry as geo
from labkit.core.covariance import clustered_covariance, dense_jacobian
from labkit.core.dataset import (
    PoseTrack,
    read_calib,
    read_frames,
    read_poses,
    write_calib,
    write_poses,
)
from labkit.core.errors import LabError
from labkit.core.fileio import dataset_lock, read_image, write_json
from labkit.core.options import CadSpec, RunOptions, StepReport
from labkit.core.parallel import FramePool
from labkit.core.trajectory import write_tum
from labkit.imaging.refine import (
    contour_samples,
    edge_gradients,
    forward_difference_jacobian,
    grey_gradients,
    match_edges,
    normalised_grey,
    soft_l1,
)
from labkit.mocap.uncertainty import budget_lines, rewrite_sigma_body_cad
from labkit.render.scene import area_downsample

# The floors (mm, deg per axis at the reference footprint): the part fit's by whether the
# edges are found to a fraction of a pixel, and a rigid fit's (docs/ingest.md, session 45).
_PART_FLOORS = {False: (0.18, 0.022), True: (0.06, 0.003)}
_RIGID_FLOORS = (0.35, 0.035)


@dataclass(frozen=True)
class RegisterOptions:
    """frames: frames used per sequence (evenly spaced, valid in both cameras); None: 48
    for the part fit, whose offsets more frames pin down, 24 for a rigid fit, whose error
    is systematic (:meth:`frames_per_sequence`).
    search_px: half-length of the edge search of each round (visible pixels; the thermal
    one scales with its focal length); the first is wide enough for the marker fit's
    error (None: 8, 4, 2, 1; with subpixel_edges the last is 1.5, where the tests' mini
    capture's rigid fit comes out closer than at 1).  max_points: outline samples per
    camera and frame.  min_width_px: samples of parts thinner than this behind them are
    left out (:func:`silhouette_samples`).
    edge_px: soft-L1 scale of the edge residuals.  fit_scale: fit the mock-up's scale
    against the CAD.  systematic_mm, systematic_deg, systematic_scale: per-axis 1-sigma of
    what pooling frames, sequences and cameras does not average out: image edges sit off
    the true outline by amounts that follow the model's shading and its parts (and a
    mock-up's parts are not where its CAD has them), the same way in every sequence.  The
    images' estimate has the frames' clustered covariance, the sequences' scatter
    (:func:`_scatter`) and this floor, widened where the cameras' scatter exceeds it
    (:func:`_systematic`).  systematic_mm, systematic_deg None: with the parts fitted
    0.18 mm, 0.022 deg (_PART_FLOORS; 0.06 mm, 0.003 deg with subpixel edges),
    for a rigid fit (whose error includes the parts' offsets) 0.35 mm, 0.035 deg: per
    axis, what makes each one's normalised error RMS 1 on top of the frames', sequences'
    and cameras' part, on the city captures of docs/ingest.md (sessions 44 and 45), whose
    frames see reference_footprint_mm per pixel.  camera_bias_mm, camera_bias_deg: per-axis
    1-sigma of one camera's own bias, in its limit (:func:`_camera_limit`); None: 0.18 mm,
    0.022 deg with the parts fitted, 0.35 mm, 0.035 deg for a rigid fit (the floors that
    held it until session 45, measured when the cameras' unweighted scatter was in them),
    grown as the floors.  An outline's
    bias is a fraction of a pixel, so every floor grows with the pixel's footprint on the
    mock-up: footprint_mm, which register measures on the frames it samples
    (:func:`pixel_footprint_mm`; None: not scaled), over the reference, never below 1 (at
    a finer pixel the mock-up's parts still differ from its CAD) (:meth:`floor_scale`),
    raised to footprint_power (position, attitude; None: 2 and 1.5 with the parts fitted,
    1 and 1.5 for a rigid fit): the part fit's error grows faster than the pixel, and the
    same way on every capture of a model, while a rigid fit's position error is mostly the
    parts' offsets, which do not grow (docs/ingest.md, session 44).  systematic_part_mm
    and systematic_scale grow as the footprint.  max_shift_mm, max_turn_deg: a correction
    larger than this is not a registration but a wrong model (or wrong units)
    and is refused.  max_edge_px:
    after registration the CAD's outline must lie this close to the image edges
    (median).  fit_parts: fit each part's offset against the CAD (module docstring; a CAD
    of one part is fitted rigidly whatever it says), with a prior of part_prior_mm per
    axis; reference_part: the part that has none (the pose is its pose); None takes the
    largest by area; the part fit holds the scale of a rigid fit of the same frames
    (:func:`_fit`).  rigid_fallback: when the part fit's cameras disagree
    (``camera_note``), keep the rigid fit of the same frames if its cameras agree better
    (:func:`_fall_back`).  faint_retry: before that, with faint_edge 0, register again with
    faint_edge = faint_retry, kept if it agrees better (:func:`_retry_faint`; 0: do not).
    Each part's offset has a floor of its own,
    systematic_part_mm per axis: a part whose outline is seen mostly beside another part's,
    such as solar cells in their frame, has edges biased by a pixel or more.
    faint_edge: the visible camera's outline samples whose grey step across the rendered
    outline is below this fraction of that camera's median step (over every frame of the
    round) are left out (:func:`_leave_out_faint`); 0 keeps them all; None: 0.5 with
    subpixel_edges, 0 without (:meth:`faint_fraction`).  It mends a part fit that an
    eclipse's faint outline turns (city seed 3), but at half resolution it takes away
    evidence the fit needs (docs/ingest.md); faint_retry uses it where the cameras
    disagree.  With subpixel_edges the eclipse's turn is there too, but the cameras'
    check does not see it (the thermal camera alone is wider: city seed 3, 1.14 mm from
    both against a limit of 1.66 mm), so the faint samples are left out from the start
    (docs/ingest.md, session 43).
    subpixel_edges: measure the edges to a fraction of a pixel (``--subpixel-edges``): the
    rendered outline the image edges are measured against is the CAD's coverage of each
    pixel, rendered at twice the cameras' resolution (:func:`_coverage`; otherwise the mask
    at pixel centres, which moves in whole pixels), and the edge search samples the
    gradient bicubically (:func:`~labkit.imaging.refine.match_edges`).  None: on where the
    pixel's footprint on the mock-up is at most subpixel_max_footprint times
    reference_footprint_mm (:meth:`subpixel`).  There it finds T_body_cad 2-3 times
    closer in rotation (city captures at full and 0.7 resolution), but at half resolution
    (the tests' mini capture) the thermal camera registered alone is 3-4 mm and 0.3-0.4
    deg from both, and the part fit turns more than the rigid one (docs/ingest.md,
    sessions 42 and 45)."""

    frames: int | None = None
    search_px: tuple[float, ...] | None = None
    max_points: int = 200
    min_width_px: float = 4.0
    edge_px: float = 0.5
    fit_scale: bool = True
    systematic_mm: float | None = None
    systematic_deg: float | None = None
    footprint_power: tuple[float, float] | None = None
    systematic_scale: float = 0.0002
    camera_bias_mm: float | None = None
    camera_bias_deg: float | None = None
    max_shift_mm: float = 25.0
    max_turn_deg: float = 3.0
    max_edge_px: float = 1.5
    fit_parts: bool = True
    rigid_fallback: bool = True
    faint_retry: float = 0.5
    part_prior_mm: float = 2.0
    reference_part: str | None = None
    systematic_part_mm: float = 1.3
    faint_edge: float | None = None
    reference_footprint_mm: float = 2.2
    footprint_mm: float | None = None
    subpixel_edges: bool | None = None
    subpixel_max_footprint: float = 1.5

    def searches(self) -> tuple[float, ...]:
        """The edge search of each round (class docstring)."""
        if self.search_px is not None:
            return self.search_px
        return (8.0, 4.0, 2.0, 1.5 if self.subpixel() else 1.0)

    def faint_fraction(self) -> float:
        """faint_edge, or its default with or without subpixel_edges (class docstring)."""
        if self.faint_edge is not None:
            return self.faint_edge
        return 0.5 if self.subpixel() else 0.0

    def subpixel(self) -> bool:
        """subpixel_edges, or its default at this capture's pixel footprint (class
        docstring); with the footprint not measured, off."""
        if self.subpixel_edges is not None:
            return self.subpixel_edges
        return self.footprint_mm is not None and \
            self.footprint_mm <= self.subpixel_max_footprint * self.reference_footprint_mm

    def floor_scale(self, power: float = 1.0) -> float:
        """How much a floor grows at this capture's pixel footprint (class docstring)."""
        if self.footprint_mm is None:
            return 1.0
        return max(1.0, self.footprint_mm / self.reference_footprint_mm) ** power

    def _told_or_default(self, told, parts, rigid):
        """An option as told, or else its default for the model fitted."""
        if told is not None:
            return told
        return parts if self.fit_parts else rigid

    def floor_powers(self) -> tuple[float, float]:
        """footprint_power, or its default for the model fitted (class docstring)."""
        return self._told_or_default(self.footprint_power, (2.0, 1.5), (1.0, 1.5))

    def _at_footprint(self, told: tuple, subpixel: bool) -> tuple[float, float]:
        """(mm, deg) as told (each None: the floor of the model fitted, with or without
        subpixel edges), grown to this capture's pixel footprint (class docstring)."""
        default = _PART_FLOORS[subpixel] if self.fit_parts else _RIGID_FLOORS
        mm, deg = (d if t is None else t for t, d in zip(told, default, strict=True))
        p_mm, p_deg = self.floor_powers()
        return mm * self.floor_scale(p_mm), deg * self.floor_scale(p_deg)

    def floor_mm(self) -> float:
        """systematic_mm, or its default for the model fitted and the edges, at this
        capture's pixel footprint (class docstring)."""
        return self._at_footprint((self.systematic_mm, None), self.subpixel())[0]

    def floor_deg(self) -> float:
        """systematic_deg, or its default for the model fitted and the edges, at this
        capture's pixel footprint (class docstring)."""
        return self._at_footprint((None, self.systematic_deg), self.subpixel())[1]

    def camera_bias(self) -> tuple[float, float]:
        """(mm, deg) camera_bias_mm and camera_bias_deg, or their defaults (the floors with
        the edges at pixel centres) for the model fitted, at this capture's pixel footprint
        (class docstring)."""
        return self._at_footprint((self.camera_bias_mm, self.camera_bias_deg), False)

    def frames_per_sequence(self) -> int:
        """frames, or its default for the model fitted (class docstring)."""
        return self._told_or_default(self.frames, 48, 24)


class RegisterReport(StepReport):
    """register_report.json: the correction of T_body_cad (mm, deg), its 1-sigma, the
    floors in it (``floor_mm``, ``floor_deg``: per axis, at this capture's pixel footprint,
    :meth:`RegisterOptions.floor_mm`), the mock-up's scale against the CAD
    (``scale_from_rigid_fit``: the part fit held the rigid fit's), the edge distances
    before and after, the frames used
    and dropped, the fraction of the visible camera's outline samples left out as faint
    (:func:`_leave_out_faint`), how far each camera's own solution is from the pooled one
    and the most it may be (a warning, ``camera_note``, beyond that:
    :func:`_camera_limit`), which fit was kept (``fit``; ``faint_retry``: the part fit
    with every sample and with the visible camera's faint ones left out, when the first
    one's cameras disagreed; ``rigid_fallback``: the part and the rigid fit, when they
    still disagreed), and
    each sequence's new ground-truth error budget."""

    def summary(self) -> str:
        r = self.content
        fit = (f"parts fitted against {r['reference_part']!r}" if r["fit"] == "parts" else
               "rigid")
        subpixel = " (to a fraction of a pixel)" if r.get("options", {}).get("subpixel_edges") \
            else ""
        lines = [f"T_body_cad registered ({fit}) from {r['frames_used']} frames of "
                 f"{len(r['sequences'])} sequences ({r['frames_dropped']} dropped): moved "
                 f"{r['shift_mm']:.2f} mm, {r['turn_deg']:.3f} deg from the marker fit; now +- "
                 f"{r['sigma_mm']:.2f} mm, {r['sigma_deg']:.3f} deg (1 sigma)",
                 f"edges{subpixel}: median {r['edge_px_before']:.2f} px -> "
                 f"{r['edge_px_after']:.2f} px"]
        if r.get("floor_scale", 1.0) > 1:
            lines[0] += (f", its floors {r['floor_mm']:.2f} mm, {r['floor_deg']:.3f} deg "
                         f"per axis at {r['options']['footprint_mm']:.1f} mm a pixel on the "
                         f"mock-up ({r['options']['reference_footprint_mm']:.1f} mm at full "
                         "resolution)")
        if r.get("faint_visible_fraction"):
            lines[-1] += (f"; {100 * r['faint_visible_fraction']:.0f} % of the visible "
                          "outline samples left out as faint (--faint-edge)")
        if r.get("options", {}).get("subpixel_edges") and r.get("floor_scale", 1.0) > 1.5:
            lines.append(f"--subpixel-edges at {r['options']['footprint_mm']:.1f} mm a pixel "
                         "on the mock-up: it registers closer than without only on "
                         "full-resolution captures, and worse at half resolution "
                         "(docs/ingest.md)")
        if len(r["per_camera_offset"]) > 1:
            lines.append("each camera alone, from both: " + "; ".join(
                f"{c} {o['mm']:.2f} mm, {o['deg']:.3f} deg (limit {o['limit_mm']:.2f} mm, "
                f"{o['limit_deg']:.3f} deg)" for c, o in
                r["per_camera_offset"].items()))
        if r.get("faint_retry"):
            lines.append(_retry_line(r["faint_retry"]))
        fallback = r.get("rigid_fallback")
        if fallback:
            lines.append(_fallback_line(fallback))
        if r.get("camera_note") and not (fallback and fallback["kept"] == "parts"):
            lines.append(r["camera_note"])
        if r["scale"] is not None:
            lines.append(f"mock-up scale against the CAD: {100 * (r['scale'] - 1):+.3f} % "
                         f"+- {100 * r['scale_std']:.3f} %" +
                         (" (the rigid fit's, held by the part fit)"
                          if r.get("scale_from_rigid_fit") else ""))
        if r.get("scale_note"):
            lines.append(r["scale_note"])
        lines += r.get("part_notes", [])
        for s, budget in r["error_budget"].items():
            if budget:
                lines += [f"{s}:", *budget_lines(budget)]
        return "\n".join(lines)


def _cameras_said(fit: dict) -> str:
    """A fit's worst camera against its limit, and its images' own 1-sigma (a _brief)."""
    name, o = _worst_camera(fit["per_camera_offset"])
    return (f"{name} alone {o['mm']:.2f} mm, {o['deg']:.3f} deg from both (limit "
            f"{o['limit_mm']:.2f} mm, {o['limit_deg']:.3f} deg), images +- "
            f"{fit['images_sigma_mm']:.2f} mm, {fit['images_sigma_deg']:.3f} deg")


def _retry_line(retry: dict) -> str:
    """The summary's line on a part fit whose cameras disagreed, made again with the
    visible camera's faint outline left out."""
    line = (f"part fit: {_cameras_said(retry['every_sample'])}; again with the visible "
            f"camera's faint outline left out (--faint-edge {retry['faint_edge']:g}): "
            f"{_cameras_said(retry['faint_left_out'])}: ")
    if retry["kept"] == "faint_left_out":
        return line + "kept it (it agrees better; --no-faint-retry keeps every sample)"
    return line + "not kept (it does not agree better)"


def _fallback_line(fallback: dict) -> str:
    """The summary's line on a part fit whose cameras disagreed, and the rigid fit tried."""
    parts, rigid = fallback["part_fit"], fallback["rigid_fit"]
    line = f"part fit: {_cameras_said(parts)}; rigid fit: {_cameras_said(rigid)}: "
    if fallback["kept"] == "rigid":
        return line + (f"kept the rigid fit (the part fit's T_body_cad was "
                       f"{parts['shift_mm']:.2f} mm, {parts['turn_deg']:.3f} deg from the "
                       "marker fit; --no-rigid-fallback keeps it)")
    line += "kept the part fit (the rigid fit's images do not agree better)"
    if rigid["camera_note"]:
        line += ("; the cameras disagree with either fit: check calib.yaml's T_lwir_rgb "
                 "(labkit calibrate) and each camera's images")
    return line


# ---------------------------------------------------------------------------------------------
# Workers: render each sampled frame's CAD in both cameras and match its contours to edges
# ---------------------------------------------------------------------------------------------
_W: dict = {}
_OUTLINE_SUPERSAMPLE = 2  # 4 did no better on an ideal capture (docs/ingest.md, session 41)


def _init(cfg: dict) -> None:
    from labkit.render import Renderer

    cad = cfg["cad"].load()
    renderers = [Renderer(cfg["cameras"][0]), Renderer(cfg["cameras"][1])]
    outline = [Renderer(cam.scaled(_OUTLINE_SUPERSAMPLE)) for cam in cfg["cameras"]] \
        if cfg["subpixel_edges"] else []
    # One object per part (part id k + 1), so that each is rendered at its own offset.
    for r in renderers + outline:
        for k, mesh in enumerate(cad.parts.values()):
            r.add_object(f"part{k}", mesh, part_id_offset=k)
    _W.update(cfg=cfg, renderers=renderers, outline=outline, images={})


def _close() -> None:
    for r in _W.pop("renderers") + _W.pop("outline"):
        r.close()


def _coverage(c: int, poses: dict, rendered) -> np.ndarray:
    """(H, W) float32 the fraction of each pixel of camera c that the CAD covers, from a
    render at twice the resolution, with ``subpixel_edges``; otherwise ``rendered``'s mask.
    A mask sampled at pixel centres moves in whole pixels while the image's outline moves
    continuously: measured against it, a fraction of a pixel of misregistration goes
    unseen, and the later rounds' short searches leave the correction where the earlier
    rounds put it (docs/ingest.md, session 41)."""
    if not _W["cfg"]["subpixel_edges"]:
        return rendered.mask.astype(np.float32)
    return area_downsample(_W["outline"][c].render(poses).mask.astype(np.float32),
                           _OUTLINE_SUPERSAMPLE)


def _image(path: str, camera) -> tuple[np.ndarray, np.ndarray]:
    """An image's edge gradients (H, W, 2) and normalised grey levels (H, W), kept for the
    later rounds."""
    images = _W["images"]
    if path not in images:
        flags = cv2.IMREAD_COLOR if camera is _W["cfg"]["cameras"][0] else cv2.IMREAD_UNCHANGED
        img = read_image(path, flags)
        if img.shape[:2] != (camera.height, camera.width):
            raise LabError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, calib.yaml "
                           f"says {camera.width}x{camera.height}")
        grey = normalised_grey(img)
        images[path] = grey_gradients(grey), grey
    return images[path]


def outline_steps(grey: np.ndarray, outline: np.ndarray, normals: np.ndarray,
                  reach_px: float) -> np.ndarray:
    """(N,) the grey step across an outline: |grey| ``reach_px`` inside each point of
    ``outline`` (N, 2) px, against ``normals`` (N, 2), less |grey| as far outside, bilinear;
    points whose reach leaves the image get 0."""
    def at(p):
        return cv2.remap(grey, p[None, :, 0].astype(np.float32),
                         p[None, :, 1].astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)[0]
    step = np.abs(at(outline - reach_px * normals) - at(outline + reach_px * normals))
    return np.nan_to_num(step.astype(np.float64), nan=0.0)


def silhouette_samples(depth: np.ndarray, uv: np.ndarray, normals: np.ndarray,
                       width_px: float, jump: float = 0.03,
                       parts: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: contour samples on the outline against the background whose near surface
    reaches at least ``width_px`` behind them (against the normal) at about their depth.
    The edge of a part a few pixels thin (an array seen edge-on, an antenna) is pulled
    inward by the optics' blur, which merges it with its other side, and an edge between
    two parts of the model depends on their shading: either would bias a registration that
    pools thousands of samples.  With ``parts`` (the rendered part ids, (H, W)) the surface
    behind must also be the sample's own part: where a part's outline runs a pixel or two
    beside another's (solar cells inside their frame, a radiator proud of the bus), the
    image edge found is the other part's, and fitting the part's offset to it moves the
    part millimetres off (docs/ingest.md)."""
    d0 = depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    ok = np.ones(len(uv), bool)
    h, w = depth.shape

    def at(image, k):
        q = np.rint(uv + k * normals).astype(int)
        inside = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        d = np.full(len(uv), np.nan)
        d[inside] = image[q[inside, 1], q[inside, 0]]
        return d

    p0 = None if parts is None else parts[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    for k in np.arange(1.0, width_px + 1e-9):
        d = at(depth, -k)
        ok &= (d > 0) & (np.abs(d - d0) <= jump * d0)
        if parts is not None:
            ok &= at(parts, -k) == p0
    for k in (1.0, 2.0, 3.0):
        ok &= at(depth, k) == 0
    return ok


def _match_frame(task: dict) -> list:
    """Per camera (points (N, 3) m nominal CAD frame, normals (N, 2), edges (N, 2) px,
    part index (N,), grey step across the rendered outline (N,), :func:`outline_steps`);
    empty for the cameras whose index is not in task["camera_ids"]."""
    cfg = _W["cfg"]
    out = []
    s, offsets = task["scale"], task["part_offsets"]
    for c, (camera, path) in enumerate(zip(cfg["cameras"], task["images"], strict=True)):
        if c not in task["camera_ids"]:
            out.append((np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)),
                        np.zeros(0, int), np.zeros(0)))
            continue
        # Rendered at the current scale and part offsets too: the later rounds' edge
        # searches are shorter than the outline moves when a mock-up is a percent off its
        # CAD's size.
        T = task["T_cam_cad"][c] @ task["E"]
        poses = {f"part{k}": T @ geo.make_transform(np.eye(3), d) @ np.diag([s, s, s, 1.0])
                 for k, d in enumerate(offsets)}
        # The part map in the rigid fit too: where one part's outline runs beside
        # another's, a mock-up whose parts sit off their CAD places shows an outline grown
        # by the union of the two, and the rigid fit's scale takes it up (docs/ingest.md).
        rendered = _W["renderers"][c].render(poses, parts=True)
        depth = rendered.depth
        pts, uv, n = contour_samples(depth, camera, T, 4 * cfg["max_points"])
        part = rendered.parts[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(int) - 1
        keep = silhouette_samples(depth, uv, n, cfg["min_width_px"], parts=rendered.parts) & \
            (part >= 0)
        pts, uv, n, part = pts[keep], uv[keep], n[keep], part[keep]
        if len(uv) > cfg["max_points"]:
            pick = np.linspace(0, len(uv) - 1, cfg["max_points"]).round().astype(int)
            pts, uv, n, part = pts[pick], uv[pick], n[pick], part[pick]
        pts = (pts - offsets[part]) / s  # nominal CAD frame: the residuals move them again
        scale = camera.K[0, 0] / cfg["cameras"][0].K[0, 0]
        grad, grey = _image(path, camera)
        # The rendered outline goes through the same edge search: the sample sits on a
        # pixel centre inside the outline, the outline between pixels, by an amount that
        # changes with the outline's direction.  Measuring the image edge against the
        # rendered one, not against the sample, leaves no such bias.
        how = cv2.INTER_CUBIC if cfg["subpixel_edges"] else cv2.INTER_LINEAR
        outline, ok_r = match_edges(edge_gradients(_coverage(c, poses, rendered)), uv, n, 2.0,
                                    interpolation=how)
        edges, ok = match_edges(grad, uv, n, task["search"] * scale, interpolation=how)
        edges = edges - (outline - uv)
        ok &= ok_r
        # 2.5 visible pixels: beyond the optics' blur of the edge, within most parts.
        step = outline_steps(grey, outline, n, 2.5 * scale)
        out.append((pts[ok], n[ok], edges[ok], part[ok], step[ok]))
    return out


# ---------------------------------------------------------------------------------------------
# The solve
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Unknowns:
    """Layout of the solve's unknowns x: the correction E (omega (3) rad, v (3) m, CAD
    frame), the mock-up's scale minus one (if fitted), the offset of each part but the
    reference one (3 each, m, CAD frame: a point p of part k is at s p + d_k; if fitted),
    one edge bias per camera (px)."""

    n_parts: int
    reference: int
    fit_scale: bool
    fit_parts: bool
    n_cam: int
    held_scale: float = 1.0

    @property
    def free_parts(self) -> list[int]:
        return [k for k in range(self.n_parts) if k != self.reference] if self.fit_parts \
            else []

    @property
    def _parts_at(self) -> int:
        return 6 + int(self.fit_scale)

    @property
    def size(self) -> int:
        return self._parts_at + 3 * len(self.free_parts) + self.n_cam

    # Each method takes unknowns x (..., size): one solution, or a batch of them.
    def correction(self, x: np.ndarray) -> np.ndarray:
        """(..., 4, 4) E, CAD frame."""
        return geo.make_transform(geo.axis_angle_to_matrix(x[..., :3]), x[..., 3:6])

    def scale(self, x: np.ndarray) -> np.ndarray:
        """(...) the mock-up's scale against its CAD (held_scale when it is not fitted)."""
        if self.fit_scale:
            return 1.0 + x[..., 6]
        return np.full(np.shape(x)[:-1], self.held_scale)

    def part_offsets(self, x: np.ndarray) -> np.ndarray:
        """(..., n_parts, 3) m, CAD frame; the reference part's (and every part's when they
        are not fitted) is zero."""
        d = np.zeros(np.shape(x)[:-1] + (self.n_parts, 3))
        free = self.free_parts
        d[..., free, :] = x[..., self._parts_at:self._parts_at + 3 * len(free)].reshape(
            np.shape(x)[:-1] + (-1, 3))
        return d

    def offset_slice(self) -> slice:
        return slice(self._parts_at, self._parts_at + 3 * len(self.free_parts))

    def bias(self, x: np.ndarray) -> np.ndarray:
        return x[..., self.size - self.n_cam:]


def _residuals(x: np.ndarray, frames: list, cameras, u: Unknowns) -> list[np.ndarray]:
    """Per frame, the signed point-to-edge distances (px) under unknowns x (..., size):
    (..., N) each."""
    E, s, D, bias = u.correction(x), u.scale(x), u.part_offsets(x), u.bias(x)
    out = []
    for f in frames:
        r = []
        for c, (pts, n, edges, part) in enumerate(f["evidence"]):
            if not len(pts):
                continue
            T = f["T_cam_cad"][c] @ E
            p = s[..., None, None] * pts + D[..., part, :]
            uv = cameras[c].project(geo.transform_points(T, p))
            r.append(((uv - edges) * n).sum(-1) - bias[..., c, None])
        out.append(np.concatenate(r, axis=-1) if r else np.zeros(np.shape(x)[:-1] + (0,)))
    return out


def _solve(frames: list, cameras, x0: np.ndarray, u: Unknowns, cfg: RegisterOptions):
    """Robust edge distances, and the parts' offsets held near zero by their prior (the
    last 3 x free parts residuals)."""
    prior = cfg.part_prior_mm / 1000

    def fun(x):  # (..., size) -> (..., M)
        edges = soft_l1(np.concatenate(_residuals(x, frames, cameras, u), axis=-1)
                        / cfg.edge_px)
        return np.concatenate([edges, x[..., u.offset_slice()] / prior], axis=-1)

    scale = np.r_[np.full(3, np.radians(0.2)), np.full(3, 0.002),
                  [0.002] if u.fit_scale else [], np.full(3 * len(u.free_parts), 0.001),
                  np.full(u.n_cam, 0.5)]
    return least_squares(fun, x0, jac=lambda x: forward_difference_jacobian(fun, x),
                         x_scale=scale, method="trf")


def _solve_each(groups: dict[str, list], cameras, x: np.ndarray, u: Unknowns,
                cfg: RegisterOptions) -> dict:
    """Each subset of the evidence solved alone, from x.  groups: name -> frames."""
    return {g: _solve(f, cameras, x, u, cfg) for g, f in groups.items()}


def _scatter(solutions: dict, u: Unknowns, x: np.ndarray) -> np.ndarray:
    """Covariance of the pooled estimate ``x`` from how the estimates of independent subsets
    of the evidence scatter.  What the edges get wrong changes with the view (range, the
    side the target shows, the lighting) and with the camera (the thermal and visible edges
    of one outline follow different contrasts), so the spread of the sequences' and of the
    cameras' own estimates measures what the frames' residuals alone do not.

    It is the cluster-robust (sandwich) covariance with each subset a cluster: subset i
    pulls the pooled estimate by H^-1 H_i (x_i - x) (H_i = J_i^T J_i of its own solve, the
    parts' prior left out; H their sum plus the prior; exact for a linear problem), and the
    covariance is n / (n - 1) times the sum of those pulls' outer products.  Each subset
    counts by its share of the information: a sequence at three times the range, whose
    edges scatter most, moves the pooled estimate least, and the thermal camera, which
    sees the mock-up in fewer pixels, less than the visible one (docs/ingest.md, session
    45).  Equal information gives the squared standard error of the subsets' mean."""
    if len(solutions) < 2:
        return np.zeros((len(x), len(x)))
    prior_rows = 3 * len(u.free_parts)
    pulls, information = [], []
    for sol in solutions.values():
        J = dense_jacobian(sol.jac)
        data, prior = J[:len(J) - prior_rows], J[len(J) - prior_rows:]
        information.append(data.T @ data)
        pulls.append(information[-1] @ (sol.x - x))
    H_inv = np.linalg.pinv(sum(information) + prior.T @ prior)  # the prior is in each
    D = np.stack(pulls) @ H_inv.T
    return D.T @ D * len(D) / (len(D) - 1)


def _floors(cfg: RegisterOptions, u: Unknowns, n: int) -> np.ndarray:
    """(n, n) the floors' covariance of the unknowns (the pose's, each part offset's and the
    scale's; RegisterOptions), diagonal; the cameras' edge biases have none."""
    floor = np.zeros(n)
    floor[:6] = np.r_[np.full(3, np.radians(cfg.floor_deg()) ** 2),
                      np.full(3, (cfg.floor_mm() / 1000) ** 2)]
    floor[u.offset_slice()] = (cfg.systematic_part_mm * cfg.floor_scale() / 1000) ** 2
    if u.fit_scale:
        floor[6] = (cfg.systematic_scale * cfg.floor_scale()) ** 2
    return np.diag(floor)


def _systematic(floors: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """What pooling does not average out, from the floors (diagonal) and the cameras'
    scatter (each (n, n)): where the floors are 0 (the edge biases), the scatter; where they
    are not, the larger of the two in every direction, measured in units of the floors (so
    whatever the unknowns' units).  Both measure the same error: the floors were measured
    on registrations whose cameras' edges were biased each its own way, so adding the
    scatter counted it twice where it is as large as the floors (docs/ingest.md, session
    44), while a capture whose cameras disagree by more than the floors allow still gets
    the wider sigma."""
    out = cameras.copy()
    floored = np.flatnonzero(np.diag(floors) > 0)
    root = np.sqrt(np.diag(floors)[floored])
    w, V = np.linalg.eigh(cameras[np.ix_(floored, floored)] / np.outer(root, root))
    out[np.ix_(floored, floored)] = np.outer(root, root) * ((V * np.maximum(w, 1.0)) @ V.T)
    return out


def _inverse_information(sol) -> np.ndarray:
    """(J^T J)^-1 of a solve: what its evidence leaves undetermined, per unit residual.
    Unknowns its evidence does not touch (one camera's own solve leaves the other's edge
    bias where it was) get infinite variance, and do not make the rest so."""
    J = dense_jacobian(sol.jac)
    live = np.flatnonzero(np.abs(J).sum(axis=0) > 0)
    out = np.diag(np.full(J.shape[1], np.inf))
    out[np.ix_(live, live)] = np.linalg.pinv(J[:, live].T @ J[:, live])
    return out


def _by_sequence(frames: list) -> dict[str, list]:
    return {s: [f for f in frames if f["seq"] == s] for s in sorted({f["seq"] for f in frames})}


def _offset_from(x: np.ndarray, x_other: np.ndarray, u: Unknowns) -> dict[str, float]:
    """How far another solution's T_body_cad is from x's (mm, deg)."""
    D = geo.invert_transform(u.correction(x)) @ u.correction(x_other)
    return {"mm": float(1000 * np.linalg.norm(D[:3, 3])),
            "deg": float(np.degrees(geo.rotation_angle(D[:3, :3])))}


# A camera's offset from both is a 3-vector of rotation and one of translation: with unit
# noise per axis its length stays below this 99 times in 100 (chi, 3 degrees of freedom).
_NOISE_99 = float(chi(3).ppf(0.99))


def _camera_limit(cfg: RegisterOptions, noise_mm: float, noise_deg: float) -> dict:
    """The most one camera's own T_body_cad may be from the pooled one (limit_mm,
    limit_deg), 99 times in 100 where the cameras agree: per axis, the difference has
    that camera's own bias (RegisterOptions.camera_bias: each camera's edges are biased
    their own way, and the pooled estimate splits the two) and what that camera's frames
    leave undetermined (1-sigma noise_mm, noise_deg), added in quadrature.  A
    low-resolution camera, or few frames, has wide noise (the tests' half-resolution
    capture: 0.1-0.2 deg on 8 frames a sequence)."""
    bias_mm, bias_deg = cfg.camera_bias()
    return {"limit_mm": float(_NOISE_99 * np.hypot(bias_mm, noise_mm)),
            "limit_deg": float(_NOISE_99 * np.hypot(bias_deg, noise_deg))}


def _camera_offset(x: np.ndarray, cov: np.ndarray, info_inv: np.ndarray,
                   x_camera: np.ndarray, info_inv_camera: np.ndarray, u: Unknowns,
                   cfg: RegisterOptions) -> dict:
    """How far one camera's own solution x_camera is from the pooled x (mm, deg), and its
    limit (:func:`_camera_limit`).  The noise of the camera's own solution is the pooled
    one's (cov, the frames' clustered covariance) scaled by how much less its evidence
    determines each unknown (the ratio of the diagonals of (J^T J)^-1, info_inv_camera
    over info_inv): its geometry, not its residuals, which an error of that camera's
    extrinsics would inflate.  The pooled solution contains the camera's, so the variance
    of their difference is the camera's less the pooled."""
    ratio = np.diag(info_inv_camera)[:6] / np.diag(info_inv)[:6]
    var = np.diag(cov)[:6] * np.clip(ratio - 1, 0, None)
    noise_deg = float(np.degrees(np.sqrt(var[:3].max())))
    noise_mm = float(1000 * np.sqrt(var[3:].max()))
    return _offset_from(x, x_camera, u) | _camera_limit(cfg, noise_mm, noise_deg)


def _beyond_limit(offset: dict) -> float:
    """One camera's offset from the pooled solution in units of its limit (above 1: it
    disagrees)."""
    return max(offset["mm"] / offset["limit_mm"], offset["deg"] / offset["limit_deg"])


def _worst_camera(per_camera_offset: dict[str, dict]) -> tuple[str, dict]:
    """The camera furthest beyond its limit, and its offset."""
    return max(per_camera_offset.items(), key=lambda kv: _beyond_limit(kv[1]))


def _disagreement(per_camera_offset: dict[str, dict]) -> float:
    """How far the camera furthest from the pooled solution is, in units of its limit
    (above 1: the cameras disagree)."""
    return _beyond_limit(_worst_camera(per_camera_offset)[1])


def _camera_note(per_camera_offset: dict[str, dict], cfg: RegisterOptions) -> str | None:
    """A warning when one camera's own solution is further from the pooled one than its
    limit (:func:`_camera_limit`): then that camera's edges are biased, or the rig's
    extrinsics are off, and pooling only splits the difference (docs/ingest.md).  None
    when the cameras agree."""
    if _disagreement(per_camera_offset) <= 1:
        return None
    name, worst = _worst_camera(per_camera_offset)
    advice = ("a rigid fit (--rigid) is the safer choice" if cfg.fit_parts else
              "check calib.yaml's T_lwir_rgb (labkit calibrate) and that camera's images")
    return (f"the cameras disagree: {name} alone is {worst['mm']:.2f} mm, {worst['deg']:.3f} "
            f"deg from both (more than {worst['limit_mm']:.2f} mm or "
            f"{worst['limit_deg']:.3f} deg): one camera's edges are biased or the rig's "
            f"extrinsics are off; {advice}")


def _median_distance(res: list[np.ndarray]) -> float:
    r = np.concatenate(res) if res else np.zeros(0)
    return float(np.median(np.abs(r))) if r.size else float("inf")


def register_body_cad(dataset: str | Path, *, options: RegisterOptions | None = None,
                      cad: CadSpec | None = None, run: RunOptions | None = None
                      ) -> RegisterReport:
    """Register T_body_cad from the images (module docstring) and rewrite calib.yaml, every
    sequence's poses.csv, poses_lwir.csv and poses_sigma.csv, and register_report.json."""
    cfg, run = options or RegisterOptions(), run or RunOptions()
    dataset = Path(dataset)
    cad = (cad or CadSpec()).resolve(dataset)
    with dataset_lock(dataset, "register"):
        calib = read_calib(dataset / "calib.yaml")
        ingest_path = dataset / "ingest_report.json"
        if calib.T_body_cad is None or not ingest_path.is_file():
            raise LabError(f"{dataset}: no T_body_cad from the markers (calib.yaml, "
                           "ingest_report.json): run labkit ingest first")
        ingested = json.loads(ingest_path.read_text())
        Y_markers = np.array(ingested["T_body_cad"])
        # Always from the marker fit: running register again gives the same answer.
        to_markers = geo.invert_transform(calib.T_body_cad) @ Y_markers
        seqs = run.sequences(dataset)
        tracks = {s: _read_tracks(dataset, s, to_markers) for s in seqs}
        parts = cad.load().parts
        if len(parts) < 2:  # nothing to fit against the reference part
            cfg = replace(cfg, fit_parts=False)
        cfg = replace(cfg, frames=cfg.frames_per_sequence())
        frames = _sample_frames(dataset, tracks, cfg.frames)
        if len(frames) < 6:
            raise LabError(f"{dataset}: only {len(frames)} frames with poses in both cameras "
                           "(6 needed to register T_body_cad)")
        cameras = (calib.rgb, calib.lwir)
        cfg = replace(cfg, footprint_mm=pixel_footprint_mm(frames, cameras))
        # The report says which.
        cfg = replace(cfg, subpixel_edges=cfg.subpixel(), search_px=cfg.searches(),
                      faint_edge=cfg.faint_fraction())
        work = {"cad": cad, "cameras": cameras, "max_points": cfg.max_points,
                "min_width_px": cfg.min_width_px,
                "subpixel_edges": cfg.subpixel_edges}
        # One pool for every round of every fit: its workers keep their renderers and the
        # images' gradients.
        with FramePool(_init, work, run.workers, _close, len(frames)) as pool:
            capture = _Capture(frames, cameras, cad, parts, run, dataset, pool)
            x, u, cov, report = _fit(capture, cfg, Y_markers)
        report.setdefault("rigid_fallback", None)
        report.setdefault("faint_retry", None)
        report["sequences"] = list(seqs)
        report["options"] = asdict(cfg)
        report["floor_scale"] = cfg.floor_scale()
        E = u.correction(x)
        T_body_cad = Y_markers @ E
        report["T_body_cad"] = T_body_cad.tolist()
        # Everything is solved: write.
        calib.T_body_cad = T_body_cad
        write_calib(dataset / "calib.yaml", calib)
        for s, (rgb, lwir) in tracks.items():
            for track, name in ((rgb, "poses"), (lwir, "poses_lwir")):
                T = track.T_ct.copy()
                T[track.valid] = T[track.valid] @ E
                moved = PoseTrack(track.frame, track.t, T, track.valid)
                write_poses(dataset / s / f"{name}.csv", moved)
                if (dataset / s / f"{name}.tum").is_file():  # ingest --export tum
                    write_tum(dataset / s / f"{name}.tum", moved)
            report["error_budget"][s] = rewrite_sigma_body_cad(dataset / s, cov[:6, :6])
            rewrite_sigma_body_cad(dataset / s, cov[:6, :6], "poses_lwir")
        write_json(dataset / "register_report.json", report)
        return RegisterReport(report, dataset)


@dataclass(frozen=True)
class _Capture:
    """What every fit of one registration shares: the sampled frames (dicts of
    :func:`_sample_frames`), the cameras, the CAD and its parts, the run options, the
    dataset and the workers that match the frames."""

    frames: list
    cameras: tuple
    cad: CadSpec
    parts: dict
    run: RunOptions
    dataset: Path
    pool: FramePool

    def fit(self, cfg: RegisterOptions, scale_from: tuple | None = None
            ) -> tuple[np.ndarray, Unknowns, np.ndarray, dict]:
        """One registration, rigid or with the parts' offsets as cfg says: its unknowns x,
        their layout, their covariance (the frames', the sequences' and the cameras'
        scatter, the floors) and its report.  scale_from: a fit (as this returns it) whose
        scale is held instead of fitted; the report then gives that fit's scale and sigma,
        and the covariance is conditional on it."""
        held = 1.0 if scale_from is None else scale_from[3]["scale"]
        u = Unknowns(len(self.parts), _reference_part(self.parts, cfg.reference_part,
                                                      self.cad),
                     cfg.fit_scale and scale_from is None, cfg.fit_parts, len(self.cameras),
                     held)
        frames = [dict(f) for f in self.frames]  # each fit matches its own evidence
        sol, frames, dropped, before, after, res = _register(
            frames, self.cameras, self.cad, u, cfg, self.pool, self.run.progress, self.dataset)
        x = sol.x
        cov_frames = clustered_covariance(sol.jac, sol.fun, np.cumsum([0, *map(len, res)]),
                                          prior_rows=3 * len(u.free_parts))
        per_sequence = _solve_each(_by_sequence(frames), self.cameras, x, u, cfg)
        per_camera = self.each_camera(frames, x, u, cfg)
        cov = cov_frames + _scatter(per_sequence, u, x)
        cameras = _scatter(per_camera, u, x)
        images_sd = np.sqrt(np.clip((np.diag(cov) + np.diag(cameras))[:6], 0, None))
        cov += _systematic(_floors(cfg, u, len(x)), cameras)
        report = _report(x, cov, u, list(self.parts), before, after, frames, dropped)
        report["fit"] = "parts" if cfg.fit_parts else "rigid"
        report["floor_mm"], report["floor_deg"] = cfg.floor_mm(), cfg.floor_deg()
        report["scale_from_rigid_fit"] = scale_from is not None
        if scale_from is not None:
            report |= {k: scale_from[3][k] for k in ("scale", "scale_std", "scale_note")}
        report["images_sigma_mm"] = float(1000 * images_sd[3:].max())
        report["images_sigma_deg"] = float(np.degrees(images_sd[:3].max()))
        report["per_sequence_correction"] = {g: s.x.tolist() for g, s in per_sequence.items()}
        report["per_camera_correction"] = {g: s.x.tolist() for g, s in per_camera.items()}
        info_inv = _inverse_information(sol)
        report["per_camera_offset"] = {
            c: _camera_offset(x, cov_frames, info_inv, s.x, _inverse_information(s), u, cfg)
            for c, s in per_camera.items()}
        report["camera_note"] = _camera_note(report["per_camera_offset"], cfg)
        return x, u, cov, report

    def each_camera(self, frames: list, x: np.ndarray, u: Unknowns, cfg: RegisterOptions
                    ) -> dict:
        """Each camera registered alone (name -> its last solve), from the pooled x, on the
        pooled fit's frames: matched again at its own estimate in each round but the first.
        A camera whose extrinsics are off, or whose edges are biased, wants a T_body_cad
        further from the pooled one than the last round's search reaches, and a solve of the
        evidence matched at the pooled estimate sees only what lies within it
        (docs/ingest.md, session 42)."""
        out = {}
        for c, name in enumerate(("rgb", "lwir")):
            own, x_own = [dict(f) for f in frames], x
            for search in cfg.searches()[1:] or cfg.searches():
                _match(own, x_own, search, self.pool, f"register ({name} alone)", u,
                       self.run.progress, cfg.faint_fraction(), camera_ids=(c,))
                sol = _solve(own, self.cameras, x_own, u, cfg)
                x_own = sol.x
            out[name] = sol
        return out


def _fit(capture: _Capture, cfg: RegisterOptions, Y_markers: np.ndarray
         ) -> tuple[np.ndarray, Unknowns, np.ndarray, dict]:
    """The registration cfg asks for.  A part fit holds the scale of a rigid fit of the same
    frames: with the parts free, each part's own size is all that tells the mock-up's scale
    from the cameras' edge bias, and at half resolution a part is a few pixels across
    (docs/ingest.md, "Which fit").  When its cameras disagree, the registration is made
    again with the visible camera's faint outline left out (:func:`_retry_faint`), and if
    the kept part fit's still disagree the rigid fit may be kept instead
    (:func:`_fall_back`)."""
    if not cfg.fit_parts:
        return capture.fit(cfg)
    rigid, fit = _part_fit(capture, cfg)
    if fit[3]["camera_note"] and cfg.faint_retry and not cfg.faint_fraction():
        fit = _retry_faint(capture, cfg, fit, Y_markers)
    if cfg.rigid_fallback and fit[3]["camera_note"]:
        fit = _fall_back(fit, rigid or capture.fit(replace(cfg, fit_parts=False)), Y_markers)
    return fit


def _part_fit(capture: _Capture, cfg: RegisterOptions) -> tuple[tuple | None, tuple]:
    """A rigid fit of cfg's frames for the scale (None with the scale not fitted), and the
    part fit that holds it."""
    rigid = capture.fit(replace(cfg, fit_parts=False)) if cfg.fit_scale else None
    return rigid, capture.fit(cfg, scale_from=rigid)


def _retry_faint(capture: _Capture, cfg: RegisterOptions, first: tuple,
                 Y_markers: np.ndarray) -> tuple[np.ndarray, Unknowns, np.ndarray, dict]:
    """The part fit's cameras disagree: register again, the rigid fit for the scale and
    the part fit, with the visible camera's faint outline samples left out (faint_edge =
    cfg.faint_retry), and keep that registration if it agrees better
    (:func:`_agrees_better`).  Where only ambient light reaches the mock-up (an eclipse)
    the visible camera finds the shading inside its outline, and the part fit turns about
    the turntable axis while the thermal camera does not (city seed 3, docs/ingest.md).
    Leaving those samples out of every capture costs a half-resolution one the evidence it
    needs, so it is done only when the cameras say so, and even then a half-resolution fit
    without them can rest on too little (the tests' mini capture: its images agree less).
    Both registrations are in the report (``faint_retry``)."""
    _, retry = _part_fit(capture, replace(cfg, faint_edge=cfg.faint_retry))
    kept = retry if _agrees_better(retry[3], first[3]) else first
    kept[3]["faint_retry"] = {"faint_edge": cfg.faint_retry,
                              "kept": "faint_left_out" if kept is retry else "every_sample",
                              "every_sample": _brief(first, Y_markers),
                              "faint_left_out": _brief(retry, Y_markers)}
    return kept


def _agrees_better(candidate: dict, incumbent: dict) -> bool:
    """Whether a fit's report says its cameras agree better than the incumbent's (each
    against its own limit, :func:`_disagreement`) and its images agree with themselves at
    least as well, in position and in attitude (the 1-sigma of the frames and of the
    sequences' and cameras' scatter, without the floors).  Both: a fit that rests on less
    evidence has wider limits, and its cameras can agree within them."""
    return (_disagreement(candidate["per_camera_offset"]) <
            _disagreement(incumbent["per_camera_offset"]) and
            candidate["images_sigma_mm"] <= incumbent["images_sigma_mm"] and
            candidate["images_sigma_deg"] <= incumbent["images_sigma_deg"])


def _brief(fit: tuple, Y_markers: np.ndarray, *extra: str) -> dict:
    """What a report keeps of a fit it did not keep: its correction, sigma, cameras and
    T_body_cad."""
    x, u, _, r = fit
    return {k: r[k] for k in ("shift_mm", "turn_deg", "sigma_mm", "sigma_deg",
                              "images_sigma_mm", "images_sigma_deg", "per_camera_offset",
                              "camera_note", *extra)} | \
        {"T_body_cad": (Y_markers @ u.correction(x)).tolist()}


def _fall_back(part_fit: tuple, rigid: tuple, Y_markers: np.ndarray
               ) -> tuple[np.ndarray, Unknowns, np.ndarray, dict]:
    """The part fit's cameras disagree: keep the rigid fit of the same frames when it
    agrees better (:func:`_agrees_better`).  A part fit whose cameras disagree has let
    one camera's edge bias move the reference part (docs/ingest.md, city seed 3); a rigid
    fit is held by every part at once.  But when a part really sits elsewhere, the rigid
    fit's views disagree (each tilts it its own way), and the part fit is kept.  The report
    keeps both (``rigid_fallback``)."""
    report = part_fit[3]
    keep_rigid = _agrees_better(rigid[3], report)
    fallback = {"kept": "rigid" if keep_rigid else "parts",
                "part_fit": _brief(part_fit, Y_markers, "reference_part", "part_offsets_mm",
                                   "part_offsets_sigma_mm"),
                "rigid_fit": _brief(rigid, Y_markers)}
    kept = rigid if keep_rigid else part_fit
    if keep_rigid and "faint_retry" in report:
        kept[3]["faint_retry"] = report["faint_retry"]
    kept[3]["rigid_fallback"] = fallback
    return kept


def _reference_part(parts: dict, name: str | None, cad) -> int:
    """Index of the part whose pose the registration gives: ``name``, or the largest."""
    names = list(parts)
    if name is None:
        return int(np.argmax([m.area for m in parts.values()]))
    if name not in names:
        raise LabError(f"{cad.path}: no part {name!r} for --reference-part (its parts, one "
                       f"per material: {', '.join(names)})")
    return names.index(name)


def _register(frames: list, cameras, cad, u: Unknowns, cfg: RegisterOptions,
              pool: FramePool, progress: bool, dataset: Path):
    """The rounds of matching (on ``pool``) and solving; returns (solution, frames kept,
    frames dropped, median edge distance px before and after, the kept frames'
    residuals)."""
    x = np.zeros(u.size)
    before, dropped = None, 0
    for k, search in enumerate(cfg.searches()):
        _match(frames, x, search, pool, f"register (round {k + 1})", u, progress,
               cfg.faint_fraction())
        if before is None:
            before = _median_distance(_residuals(x, frames, cameras, u))
        sol = _solve(frames, cameras, x, u, cfg)
        if k == 0:
            frames, dropped = _drop_outliers(frames, sol.x, cameras, u)
            sol = _solve(frames, cameras, sol.x, u, cfg)
        x = sol.x
        _check_converging(x, dataset, cad, cfg)
    res = _residuals(x, frames, cameras, u)
    after = _median_distance(res)
    if not after <= cfg.max_edge_px:
        raise LabError(f"{cad.path}: after registration the CAD's outline is still "
                       f"{after:.1f} px from the image edges (median; at most "
                       f"{cfg.max_edge_px:g}): is it the mock-up's model, in the right "
                       "units (--cad-units)?")
    return sol, frames, dropped, before, after, res


def _read_tracks(dataset: Path, s: str, to_markers: np.ndarray) -> tuple[PoseTrack, PoseTrack]:
    """A sequence's visible and thermal poses as the marker fit of T_body_cad gave them
    (T_ct to_markers)."""
    out = []
    for name in ("poses.csv", "poses_lwir.csv"):
        path = dataset / s / name
        if not path.is_file():
            raise LabError(f"{path}: missing: run labkit ingest first")
        track = read_poses(path)
        T = track.T_ct.copy()
        T[track.valid] = T[track.valid] @ to_markers
        out.append(PoseTrack(track.frame, track.t, T, track.valid))
    return out[0], out[1]


def pixel_footprint_mm(frames: list, cameras: tuple) -> float:
    """The millimetres one pixel spans on the mock-up, over the sampled frames (dicts of
    :func:`_sample_frames`) and both cameras, each view weighted as a pooled estimate
    weights it: a view at range Z (m) through focal length f (px) sees Z / f per pixel and
    pins the pose down with weight (f / Z)^2, so the pooled edges' bias is sum(f / Z) /
    sum((f / Z)^2) per pixel of bias."""
    px_per_m = np.array([cam.K[0, 0] / f["T_cam_cad"][k][2, 3]
                         for f in frames for k, cam in enumerate(cameras)])
    return float(1000 * px_per_m.sum() / (px_per_m ** 2).sum())


def _sample_frames(dataset: Path, tracks: dict, per_sequence: int) -> list[dict]:
    out = []
    for s, (rgb, lwir) in tracks.items():
        fr = read_frames(dataset / s / "frames.csv")
        ok = np.flatnonzero(rgb.valid & lwir.valid)
        pick = ok[np.unique(np.linspace(0, len(ok) - 1, min(per_sequence, len(ok)))
                            .round().astype(int))] if len(ok) else ok
        for r in pick:
            out.append({"seq": s, "frame": int(fr.frame[r]),
                        "images": (str(dataset / s / fr.rgb_file[r]),
                                   str(dataset / s / fr.lwir_file[r])),
                        "T_cam_cad": (rgb.T_ct[r], lwir.T_ct[r])})
    return out


def _match(frames: list, x: np.ndarray, search: float, pool: FramePool, desc: str,
           u: Unknowns, progress: bool, faint_edge: float,
           camera_ids: tuple[int, ...] = (0, 1)) -> None:
    """Each frame's evidence, matched at x in the cameras of ``camera_ids`` (the others'
    empty), the faint visible samples left out (:func:`_leave_out_faint`)."""
    E, scale, offsets = u.correction(x), u.scale(x), u.part_offsets(x)
    tasks = [{"images": f["images"], "T_cam_cad": f["T_cam_cad"], "E": E, "scale": scale,
              "part_offsets": offsets, "search": search, "camera_ids": camera_ids}
             for f in frames]
    for f, ev in zip(frames, pool.map(_match_frame, tasks, desc, progress=progress),
                     strict=True):
        f["evidence"] = ev
    _leave_out_faint(frames, faint_edge)


def _leave_out_faint(frames: list, fraction: float) -> None:
    """Leave the visible camera's outline samples whose grey step across the outline is
    below ``fraction`` of that camera's median step (over all ``frames``) out of each
    frame's evidence, and the steps with them; each frame's ``faint`` counts them.  Lit by
    ambient light only (the floodlight on a wall, an eclipse), the mock-up meets the
    background with little contrast, and the strongest edge near its outline is the
    shading inside: matched there, a part fit turns about the turntable axis (city seed
    3, docs/ingest.md).  The thermal camera keeps every sample: its
    contrast is the parts' emission, which the lighting does not change, and leaving its
    faint samples out as well made that fit worse.  ``fraction`` 0 leaves none out."""
    visible = [f["evidence"][0][4] for f in frames]
    steps = np.concatenate(visible) if visible else np.zeros(0)
    cut = fraction * float(np.median(steps)) if steps.size else 0.0
    for f, step in zip(frames, visible, strict=True):
        keep = step >= cut
        f["evidence"] = [tuple(a[keep] for a in f["evidence"][0][:4]),
                         *(ev[:4] for ev in f["evidence"][1:])]
        f["faint"] = (int((~keep).sum()), len(keep))


def _drop_outliers(frames: list, x: np.ndarray, cameras, u: Unknowns) -> tuple[list, int]:
    """Frames whose median edge distance is far above the others' (a bad exposure, an
    occlusion, a frame the mocap got wrong) stay out of the solve."""
    res = _residuals(x, frames, cameras, u)
    med = np.array([np.median(np.abs(r)) if len(r) >= 12 else np.inf for r in res])
    finite = med[np.isfinite(med)]
    if not finite.size:
        return frames, 0
    centre = np.median(finite)
    mad = 1.4826 * np.median(np.abs(finite - centre))
    keep = med <= centre + 4 * max(mad, 0.05)
    return [f for f, k in zip(frames, keep, strict=True) if k], int((~keep).sum())


def _check_converging(x: np.ndarray, dataset: Path, cad, cfg: RegisterOptions) -> None:
    shift, turn = 1000 * np.linalg.norm(x[3:6]), np.degrees(np.linalg.norm(x[:3]))
    if shift > cfg.max_shift_mm or turn > cfg.max_turn_deg:
        raise LabError(f"{cad.path}: registering it to the images of {dataset} does not "
                       f"converge (it would move the model {shift:.0f} mm, {turn:.1f} deg "
                       f"from the marker fit; at most {cfg.max_shift_mm:g} mm, "
                       f"{cfg.max_turn_deg:g} deg): wrong model, wrong units (--cad-units), "
                       "or markers.json in another frame than the CAD")


def _part_report(x, sd, u: Unknowns, names: list[str]) -> tuple[dict, list[str]]:
    """The parts' fitted offsets and 1-sigma (mm, CAD frame), and a note for each one that
    sits off its CAD position by more than its uncertainty explains (3 dof, 99 %); nothing
    when the parts are not fitted."""
    if not u.free_parts:
        return {}, []
    d = 1000 * u.part_offsets(x)
    sigma = np.zeros_like(d)
    sigma[u.free_parts] = 1000 * sd[u.offset_slice()].reshape(-1, 3)
    notes = []
    for k in u.free_parts:
        if np.sum((d[k] / sigma[k]) ** 2) > 11.34:
            notes.append(f"part {names[k]!r} sits {np.linalg.norm(d[k]):.2f} mm off its CAD "
                         f"position ({', '.join(f'{v:+.2f}' for v in d[k])} mm +- "
                         f"{sigma[k].max():.2f}, CAD axes) against "
                         f"{names[u.reference]!r}, whose pose the registration gives")
    offsets = {"reference_part": names[u.reference],
               "part_offsets_mm": {n: d[k].tolist() for k, n in enumerate(names)},
               "part_offsets_sigma_mm": {n: sigma[k].tolist() for k, n in enumerate(names)}}
    return offsets, notes


def _report(x, cov, u: Unknowns, names: list[str], before, after, frames, dropped) -> dict:
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    scale = u.scale(x) if u.fit_scale else None
    scale_std = float(sd[6]) if u.fit_scale else None
    note = None
    if u.fit_scale and abs(x[6]) > 3 * scale_std:
        note = (f"the mock-up and its CAD disagree in scale by {100 * x[6]:+.3f} % (more "
                f"than 3 sigma, {100 * scale_std:.3f} %): check the CAD's units or the "
                "mock-up's build scale")
    offsets, part_notes = _part_report(x, sd, u, names)
    faint, samples = np.sum([f["faint"] for f in frames], axis=0)
    return {"shift_mm": float(1000 * np.linalg.norm(x[3:6])),
            "turn_deg": float(np.degrees(np.linalg.norm(x[:3]))),
            "correction": {"omega_rad": x[:3].tolist(), "v_m": x[3:6].tolist()},
            "sigma_mm": float(1000 * sd[3:6].max()),
            "sigma_deg": float(np.degrees(sd[:3].max())),
            "covariance_T_body_cad": cov[:6, :6].tolist(),
            "scale": None if scale is None else float(scale), "scale_std": scale_std,
            "scale_note": note, **offsets, "part_notes": part_notes,
            "edge_bias_px": u.bias(x).tolist(),
            "edge_px_before": before, "edge_px_after": after,
            "frames_used": len(frames), "frames_dropped": dropped,
            "faint_visible_fraction": float(faint / max(samples, 1)), "error_budget": {}}
