"""Sizes of a simulated capture: the City sequences and the presets that scale them."""

from __future__ import annotations

from dataclasses import dataclass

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
    max_seconds; supersample: the sequence images' default supersampling factor."""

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
    # antialiased sequence images (cheap at this size, and closer to a real sensor).
    "demo": Preset("demo", 0.5, 5.0, 1.0, 120.0, supersample=2),
}


def sequence_plan(preset: Preset, range_scale: float = 1.0
                  ) -> dict[str, tuple[str, float, float, float, float]]:
    """Per sequence (guidance, d0, d1, revolutions, duration) under the preset, its
    distances (m) times ``range_scale``.  A shortened sequence keeps its distances and spin
    rate (so its revolutions shrink with it)."""
    plan = {}
    for name, (g, d0, d1, rev, length) in CITY_SEQUENCES.items():
        dur = min(length * preset.duration_scale, preset.max_seconds)
        plan[name] = (g, d0 * range_scale, d1 * range_scale, rev * dur / length, dur)
    return plan

