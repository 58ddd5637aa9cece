"""The bottom layer: geometry conventions (:mod:`.geometry`), cameras, CAD models, the dataset
layout, file I/O, the frame pool, trajectories, image helpers, the step options every tool
shares and the one exception base.  Nothing here imports from a layer above.

The names below are imported on first use: a module that needs only the exception base
(every package's own error type, every command's ``--help``) does not load trimesh, scipy
and pandas with them."""

import importlib

from labkit.core.errors import LabError

# name -> the module of labkit.core that defines it
_LAZY = {"CadModel": "cad", "load_cad": "cad", "Camera": "camera", "PoseTrack": "dataset",
         "RigCalibration": "dataset", "read_calib": "dataset", "read_frames": "dataset",
         "read_poses": "dataset"}

__all__ = ["LabError", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"labkit.core.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
