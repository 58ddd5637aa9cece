"""The simulated laboratory: its physics (presets, rig, motion, room, appearance), the capture
writer (``synthesize``), the shipped mock-up's generator (``cadgen``) and ``score``, which
compares a dataset's products with the simulator's exact truth.

The physics modules are plain numpy; the writer and the scorer are imported on first use,
so ``import labkit.sim`` loads no renderer.
"""

from labkit.sim.appearance import (
    ROOM_K,
    THERMAL,
    VISIBLE_MATERIALS,
    ThermalSensor,
    lighting_schedule,
    planck_band_radiance,
    thermal_image,
    visible_image,
)
from labkit.sim.motion import T_M_cad, T_M_cam_approach, board_motion
from labkit.sim.presets import CITY_SEQUENCES, PRESETS, SPIN_RATE, Preset, sequence_plan
from labkit.sim.rig import Rig, body_frame, draw_rig, exposure_times
from labkit.sim.room import ROOM_PARTS, BoardSpec, room_parts

_LAZY = {"synthesize": "labkit.sim.synth", "SynthOptions": "labkit.sim.synth",
         "SynthReport": "labkit.sim.synth", "score": "labkit.sim.score",
         "ScoreReport": "labkit.sim.score"}

__all__ = ["CITY_SEQUENCES", "PRESETS", "ROOM_K", "ROOM_PARTS", "SPIN_RATE", "THERMAL",
           "VISIBLE_MATERIALS", "BoardSpec", "Preset", "Rig", "T_M_cad", "T_M_cam_approach",
           "ThermalSensor", "board_motion", "body_frame", "draw_rig",
           "exposure_times", "lighting_schedule", "planck_band_radiance", "room_parts",
           "sequence_plan", "thermal_image", "visible_image", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
