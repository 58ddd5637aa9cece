"""labkit synth --lab-realism: what the simulated lab draws against what its files say."""

import numpy as np
import pytest

from labkit.core import geometry as geo
from labkit.core.errors import LabError
from labkit.mocap import tracks as mc
from labkit.sim.realism import REALISM, draw_physical_lab, glitch_samples, realism_level


def test_ideal_is_the_files_and_typical_is_off_by_its_sigmas(jason1):
    board = np.array([[0.0, 0, 0], [0.5, 0, 0], [0.5, 0.3, 0], [0.1, 0.3, 0]])
    ideal = draw_physical_lab(REALISM["ideal"], jason1, board, seed=0)
    assert ideal.mockup_scale == 1.0
    np.testing.assert_array_equal(ideal.cad_markers, jason1.markers)
    np.testing.assert_array_equal(ideal.board_markers, board)
    for name, part in jason1.parts.items():
        np.testing.assert_array_equal(ideal.mockup.parts[name].vertices, part.vertices)
    errors, scales = [], []
    for seed in range(40):
        lab = draw_physical_lab(REALISM["typical"], jason1, board, seed)
        errors.append(lab.cad_markers - lab.mockup_scale * jason1.markers)
        errors.append(lab.board_markers - board)
        scales.append(lab.mockup_scale - 1)
        # Each part is the CAD's, scaled about the origin and shifted by its drawn offset.
        for name, part in jason1.parts.items():
            off = np.array(lab.part_offsets_m[name])
            np.testing.assert_allclose(lab.mockup.parts[name].vertices,
                                       lab.mockup_scale * part.vertices + off, atol=1e-9)
            assert np.linalg.norm(off) == 0 or 0.0004 < np.linalg.norm(off) < 0.0016
    assert np.std(np.concatenate(errors)) == pytest.approx(0.0015, rel=0.1)
    assert np.all((np.abs(scales) > 0.0014) & (np.abs(scales) < 0.0026))
    with pytest.raises(LabError, match="--lab-realism must be one of"):
        realism_level("perfect")


def test_solver_glitches_are_found_from_the_labelled_markers():
    """A rigid body whose solve took a ghost 15 mm off one marker on 6 samples: exactly
    those samples are flagged, jitter is not."""
    rng = np.random.default_rng(0)
    model = np.array([[0.1, 0, 0], [-0.1, 0.05, 0], [0, -0.1, 0.08], [0.03, 0.02, -0.1]])
    n = 600
    T = geo.make_transform(geo.axis_angle_to_matrix(np.outer(np.linspace(0, 3, n), [0, 1, 0])),
                           np.zeros((n, 3)))
    measured = geo.transform_points(T, np.broadcast_to(model, (n, 4, 3)))
    measured = measured + rng.normal(0, 0.0003, measured.shape)
    glitch = np.zeros(n, bool)
    glitch[[50, 51, 52, 300, 301, 302]] = True
    measured[glitch, 2] += [0.015, 0.0, 0.0]
    expected = np.empty_like(measured)
    for i in range(n):  # the solve fits whatever it was given, ghost included
        Ti, _ = geo.rigid_fit(model, measured[i])
        expected[i] = geo.transform_points(Ti, model)
    measured[10, 1] = np.nan  # an unseen marker is not a glitch
    np.testing.assert_array_equal(mc.solver_glitches(expected, measured), glitch)


def test_glitches_come_at_their_rate():
    rng = np.random.default_rng(1)
    starts = [np.flatnonzero(np.diff(np.r_[0, glitch_samples(120 * 600, 120.0, 2.0, rng)
                                           .astype(int)]) == 1).size for _ in range(20)]
    assert np.mean(starts) == pytest.approx(20.0, rel=0.15)  # 2 per minute over 10 min


def test_agc_stretches_each_frame_and_nuc_resets_the_pattern():
    from labkit.sim.appearance import agc_8bit
    from labkit.sim.realism import nuc_fpn_gain

    counts = np.random.default_rng(2).normal(6000, 300, (64, 80)).astype(np.uint16)
    lo, hi = np.percentile(counts, [1, 99])
    out = agc_8bit(counts)
    assert out.dtype == np.uint8 and out.min() == 0 and out.max() == 255
    inside = (counts > lo + 5) & (counts < hi - 5)
    np.testing.assert_allclose(out[inside], (counts[inside] - lo) * 255 / (hi - lo), atol=0.51)
    typical = REALISM["typical"]
    assert nuc_fpn_gain(0.0, typical) == 1.0
    assert nuc_fpn_gain(30.0, typical) == pytest.approx(1.5)
    assert nuc_fpn_gain(61.0, typical) == pytest.approx(1 + 1 / 60)  # reset at the NUC
    assert nuc_fpn_gain(30.0, REALISM["ideal"]) == 1.0
