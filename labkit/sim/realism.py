"""What a real laboratory cannot know exactly, drawn per dataset (``labkit synth --lab-realism``).

A lab writes the markers' coordinates it measured (``cad/markers.json``, ``calib/board.yaml``)
but the markers are glued on by hand; the mock-up is not its CAD (a scale error from
printing or machining, appendages a millimetre off); Motive's solve jitters and, now and
then, takes a ghost reflection for a marker.  The simulator draws the physical lab from the
preset's nominal one here; the tools only ever see the nominal files, ``truth/lab.json``
keeps what was drawn.

Every draw comes from generators keyed on (seed, 4000 + k), so ``ideal`` (no error drawn)
leaves every other draw, and so every byte of a capture, as it was before this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from labkit.core.cad import CadModel
from labkit.sim.motion import turntable_base


@dataclass(frozen=True)
class LabRealism:
    """One level of laboratory realism.

    marker_sigma_m: per-axis error of a marker's position against the coordinates the lab
    wrote down (mock-up and board).  mockup_scale_error: |scale - 1| of the mock-up against
    its CAD (about it; the sign is drawn).  part_offset_m: each part but the largest is
    displaced by about this.  marker_jitter_m: per-sample noise of Motive's marker
    positions.  glitches_per_min: solver glitches per minute of a take, a ghost taken for
    a marker for 2-6 samples (the rigid body's pose jumps by millimetres).
    ghosts_per_min: unlabelled ghost markers appearing per minute.  fpn_growth: the
    thermal fixed-pattern noise grows by this fraction of itself between two
    non-uniformity corrections (NUC), every nuc_period_s, then resets.
    exposure_ms: the visible camera's exposure time (motion blur; 0: instantaneous).
    lwir_tau_ms: the microbolometer's thermal time constant (its image is blurred and lags
    its stamp by about 0.8 tau; 0: none).
    """

    name: str
    marker_sigma_m: float
    mockup_scale_error: float
    part_offset_m: float
    marker_jitter_m: float
    glitches_per_min: float
    ghosts_per_min: float
    fpn_growth: float
    nuc_period_s: float
    exposure_ms: float
    lwir_tau_ms: float


REALISM = {
    "ideal": LabRealism("ideal", 0.0, 0.0, 0.0, 0.0002, 0.0, 0.0, 0.0, 60.0, 0.0, 0.0),
    "typical": LabRealism("typical", 0.0015, 0.002, 0.001, 0.0003, 2.0, 6.0, 1.0, 60.0,
                          10.0, 10.0),
    "poor": LabRealism("poor", 0.004, 0.005, 0.003, 0.0006, 10.0, 30.0, 3.0, 45.0,
                       20.0, 12.0),
}


def realism_level(name: str) -> LabRealism:
    from labkit.core.errors import LabError

    if name not in REALISM:
        raise LabError(f"--lab-realism must be one of {', '.join(REALISM)}, got {name!r}")
    return REALISM[name]


@dataclass
class PhysicalLab:
    """The lab as it is, against what its files say.

    mockup: the physical mock-up (CadModel, CAD frame, m): the CAD scaled by
    ``mockup_scale`` about its origin, parts displaced by ``part_offsets_m``.
    cad_markers: (K, 3) m, CAD frame: where the mock-up's markers really are.
    board_markers: (4, 3) m, board frame: where the board's markers really are.
    cad_base: (3,) m, M frame: where the CAD origin sits on the turntable axis.
    """

    level: LabRealism
    mockup: CadModel
    mockup_scale: float
    part_offsets_m: dict[str, list[float]]
    cad_markers: np.ndarray
    board_markers: np.ndarray
    cad_base: np.ndarray

    def truth(self, marker_names: list[str]) -> dict:
        """The truth/lab.json content (the T_* transforms are added by the writer)."""
        return {"lab_realism": self.level.name, "mockup_scale": self.mockup_scale,
                "mockup_part_offsets_m": self.part_offsets_m,
                "cad_markers_m": {n: p.tolist() for n, p in
                                  zip(marker_names, self.cad_markers, strict=True)},
                "board_markers_m": {f"Marker{i + 1}": p.tolist()
                                    for i, p in enumerate(self.board_markers)}}


def draw_physical_lab(level: LabRealism, cad: CadModel, board_markers: np.ndarray,
                      seed: int) -> PhysicalLab:
    """The physical mock-up and marker positions for the nominal ``cad`` and board markers
    (4, 3) m, board frame."""
    rng = np.random.default_rng([seed, 4000])
    scale = 1.0
    if level.mockup_scale_error:
        scale += rng.choice([-1.0, 1.0]) * level.mockup_scale_error * rng.uniform(0.75, 1.25)
    areas = {p: m.area for p, m in cad.parts.items()}
    reference = max(areas, key=areas.get)
    offsets, parts = {}, {}
    for name, mesh in cad.parts.items():
        m = mesh.copy()
        m.apply_scale(scale)
        off = np.zeros(3)
        if level.part_offset_m and name != reference:
            d = rng.normal(size=3)
            off = d / np.linalg.norm(d) * level.part_offset_m * rng.uniform(0.5, 1.5)
        m.apply_transform(trimesh.transformations.translation_matrix(off))
        parts[name], offsets[name] = m, off.round(9).tolist()
    cad_markers = scale * cad.markers + rng.normal(0, level.marker_sigma_m, cad.markers.shape)
    board = board_markers + rng.normal(0, level.marker_sigma_m, board_markers.shape)
    mockup = CadModel(cad.path, parts, dict(cad.colours), list(cad.keypoint_names),
                      cad.keypoints * scale, list(cad.marker_names), cad_markers)
    return PhysicalLab(level, mockup, float(scale), offsets, cad_markers, board,
                       turntable_base(cad.bounds))


def glitch_samples(n: int, rate_hz: float, per_min: float, rng: np.random.Generator
                   ) -> np.ndarray:
    """(n,) bool: samples of a take where the solve took a ghost for a marker (runs of 2-6
    samples, ``per_min`` runs per minute on average)."""
    out = np.zeros(n, bool)
    for _ in range(rng.poisson(per_min * n / rate_hz / 60.0)):
        s = rng.integers(0, max(n - 6, 1))
        out[s:s + rng.integers(2, 7)] = True
    return out


def ghost_markers(world_points: np.ndarray, rate_hz: float, per_min: float,
                  rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Unlabelled ghost markers (reflections) near the real ones: name -> (n, 3) m, NaN
    where the ghost is not seen.  world_points: (n, K, 3) real markers, mocap world."""
    n = len(world_points)
    ghosts = {}
    for g in range(rng.poisson(per_min * n / rate_hz / 60.0)):
        s = int(rng.integers(0, max(n - 2, 1)))
        length = int(rng.integers(2, max(3, int(0.5 * rate_hz))))
        track = np.full((n, 3), np.nan)
        k = int(rng.integers(world_points.shape[1]))
        near = world_points[s:s + length, k] + rng.normal(0, 0.03, 3)
        track[s:s + length] = near
        ghosts[f"Unlabeled {1001 + g}"] = track
    return ghosts


def nuc_fpn_gain(t: float, level: LabRealism) -> float:
    """Factor on the thermal fixed-pattern noise at time t (s): 1 just after a NUC, growing
    linearly by ``fpn_growth`` until the next one."""
    if not level.fpn_growth:
        return 1.0
    return 1.0 + level.fpn_growth * (t % level.nuc_period_s) / level.nuc_period_s
