"""Capture plans: the training approach repeated at other turntable phases."""

import dataclasses

import numpy as np
import pytest

from labkit.core import geometry as geo
from labkit.sim import PRESETS, SPIN_RATE
from labkit.sim.presets import sequence_plan, training_sequences
from labkit.sim.synth import SynthOptions, plan_synthesis

SHORT = dataclasses.replace(PRESETS["mini"], name="short", calib_seconds=2.0, max_seconds=1.0)


def test_repeats_of_the_training_approach_are_numbered_after_city_and_evenly_phased():
    plan = sequence_plan(dataclasses.replace(SHORT, approach_phases=4))
    assert list(plan) == ["00", "01", "02", "03", "04", "05", "06"]
    for name, phase in zip(("04", "05", "06"), (90.0, 180.0, 270.0), strict=True):
        assert plan[name].phase_of == "02" and plan[name].phase_deg == phase
        assert plan[name][:5] == plan["02"][:5]
    assert training_sequences(dataclasses.replace(SHORT, approach_phases=4)) == \
        ["00", "01", "02", "04", "05", "06"]
    assert list(sequence_plan(PRESETS["city"])) == ["00", "01", "02", "03"]


@pytest.fixture(scope="module")
def plans():
    """Truth of City's sequences planned alone and with the approach at three phases."""
    def planned(phases):
        plan = plan_synthesis(SynthOptions(preset=dataclasses.replace(
            SHORT, approach_phases=phases), seed=5, lab_realism="ideal"))
        return {c.name: c for c in plan.captures}
    return planned(1), planned(3)


def test_repeats_leave_the_city_sequences_as_they_were(plans):
    alone, phased = plans
    assert set(phased) - set(alone) == {"04", "05"}
    for name in alone:
        np.testing.assert_array_equal(alone[name].truth_rgb.T_ct, phased[name].truth_rgb.T_ct)
        assert alone[name].frames.equals(phased[name].frames)


@pytest.mark.parametrize("name, phase_deg", [("04", 120.0), ("05", 240.0)])
def test_a_repeat_flies_the_same_line_at_the_mock_up_turned_by_its_phase(plans, name,
                                                                          phase_deg):
    _, phased = plans
    base, repeat = phased["02"], phased[name]

    def in_mocap_world(plan):
        """(T_M_cam, T_M_cad), (N, 4, 4) each, from the frames' truth."""
        T_cam_M = np.stack([task.T_rgb_room for task in plan.tasks])
        T_M_cam = geo.invert_transform(T_cam_M)
        return T_M_cam, T_M_cam @ plan.truth_rgb.T_ct
    cam_base, cad_base = in_mocap_world(base)
    cam_repeat, cad_repeat = in_mocap_world(repeat)
    # The same approach line (the same azimuth about the turntable's axis, M's +y) ...
    def azimuth(T_M_cam):
        return np.arctan2(T_M_cam[:, 0, 3], T_M_cam[:, 2, 3])
    np.testing.assert_allclose(azimuth(cam_repeat), azimuth(cam_base), atol=1e-9)
    # ... and the mock-up on the turntable turned about +y by the phase, plus its spin over
    # the difference in exposure times (each capture draws its own jitter).
    dt = repeat.frames.t_rgb.to_numpy() - base.frames.t_rgb.to_numpy()
    angle = np.radians(phase_deg) + SPIN_RATE * dt
    turn = geo.axis_angle_to_matrix(np.stack([0 * angle, angle, 0 * angle], -1))
    np.testing.assert_allclose(cad_repeat[:, :3, :3], turn @ cad_base[:, :3, :3], atol=1e-9)
    np.testing.assert_allclose(cad_repeat[:, :3, 3], cad_base[:, :3, 3], atol=1e-9)
