"""Sizes of a simulated capture: the City sequences and the presets that scale them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

CITY_SEQUENCES = {  # name: (guidance, initial distance m, final distance m, revolutions, s)
    "00": ("fixed", 3.8, 3.8, 2.0, 120.0),
    "01": ("fixed", 1.1, 1.1, 2.0, 120.0),
    "02": ("translation", 3.8, 1.1, 0.5, 30.0),
    "03": ("translation", 3.8, 2.0, 0.5, 30.0),
}
SPIN_RATE = np.radians(6.0)  # rad/s, the City dataset's turntable


@dataclass(frozen=True)
class Preset:
    """Sizes of a simulated capture.  scale: image resolution factor; duration_scale: the
    fraction of each sequence's length that is simulated (1.0 = the paper's), capped at
    max_seconds; supersample: the sequence images' default supersampling factor.
    approach_phases: at how many turntable phases, evenly spaced, the training approach 02
    is flown: 1 is City's capture; n > 1 adds sequences 04, 05, ... that repeat 02's
    approach with the turntable started 360/n deg further round each, so that the training
    set sees every side of the mock-up at every range of an approach (the test approach 03
    starts at its own random phase)."""

    name: str
    scale: float
    rate_hz: float
    duration_scale: float
    calib_seconds: float
    rgb_size: tuple[int, int] = (744, 490)
    lwir_size: tuple[int, int] = (640, 512)
    mocap_hz: float = 120.0
    max_seconds: float = float("inf")
    supersample: int = 1
    approach_phases: int = 1

    @property
    def motion_blur(self) -> bool:
        """Whether the realism level's exposure and bolometer lag apply by default: not
        where duration_scale compresses the approaches in time, which would smear and lag
        them by that factor more than in the lab."""
        return self.duration_scale >= 1.0


PRESETS = {
    "city": Preset("city", 1.0, 10.0, 1.0, 120.0),
    "mini": Preset("mini", 0.5, 10.0, 0.1, 8.0, max_seconds=4.0),
    # make demo: the city sequences at full length, half resolution and 5 Hz, with
    # antialiased sequence images (cheap at this size, and closer to a real sensor), and
    # the training approach at four turntable phases: with 02 alone, the test approach 03
    # flies sides that no training frame shows at its ranges (docs/chinet.md, session 22).
    "demo": Preset("demo", 0.5, 5.0, 1.0, 120.0, supersample=2, approach_phases=4),
}


class SequencePlan(NamedTuple):
    """One sequence under a preset: guidance ('fixed' or 'translation'), initial and final
    distance d0, d1 (m), revolutions of the turntable and duration (s).  phase_of: the
    sequence whose rig motion and turntable start this one repeats, the turntable turned on
    by phase_deg (None: its own random draw)."""

    guidance: str
    d0: float
    d1: float
    revolutions: float
    duration: float
    phase_of: str | None = None
    phase_deg: float = 0.0


PHASED_APPROACH = "02"  # the training approach that approach_phases repeats
TEST_SEQUENCE = "03"  # City's test approach: the paper trains on the others


def sequence_plan(preset: Preset, range_scale: float = 1.0) -> dict[str, SequencePlan]:
    """Per sequence name, its :class:`SequencePlan` under the preset, distances times
    ``range_scale``.  A shortened sequence keeps its distances and spin rate (so its
    revolutions shrink with it)."""
    plan = {}
    for name, (g, d0, d1, rev, length) in CITY_SEQUENCES.items():
        dur = min(length * preset.duration_scale, preset.max_seconds)
        plan[name] = SequencePlan(g, d0 * range_scale, d1 * range_scale, rev * dur / length,
                                  dur)
    base = plan[PHASED_APPROACH]
    for k in range(1, preset.approach_phases):
        plan[f"{len(CITY_SEQUENCES) + k - 1:02d}"] = base._replace(
            phase_of=PHASED_APPROACH, phase_deg=360.0 * k / preset.approach_phases)
    return plan



def training_sequences(preset: Preset) -> list[str]:
    """The sequences a preset's capture trains on: all but :data:`TEST_SEQUENCE`."""
    return [name for name in sequence_plan(preset) if name != TEST_SEQUENCE]
