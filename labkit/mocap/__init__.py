"""Motion capture: OptiTrack Motive exports (:mod:`.motive`), pose-track math (:mod:`.tracks`:
interpolation, smoothing, time offset, robust averaging) and ``labkit ingest``
(:mod:`.ingest`: time offset, hand-eye and a pose for every frame)."""

from labkit.mocap.ingest import IngestOptions, IngestReport, ingest
from labkit.mocap.motive import MotiveTake, RigidBodyTrack, read_motive_csv, write_motive_csv

__all__ = ["IngestOptions", "IngestReport", "MotiveTake", "RigidBodyTrack", "ingest",
           "read_motive_csv", "write_motive_csv"]
