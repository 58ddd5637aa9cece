"""The bottom layer: geometry conventions (:mod:`.geometry`), cameras, CAD models, the dataset
layout, file I/O, the frame pool, trajectories, image helpers, the step options every tool
shares and the one exception base.  Nothing here imports from a layer above."""

from labkit.core.cad import CadModel, load_cad
from labkit.core.camera import Camera
from labkit.core.dataset import PoseTrack, RigCalibration, read_calib, read_frames, read_poses
from labkit.core.errors import LabError

__all__ = ["CadModel", "Camera", "LabError", "PoseTrack", "RigCalibration", "load_cad",
           "read_calib", "read_frames", "read_poses"]
