"""``labkit export``: a processed dataset in the formats the field's other tools read.

BOP (pose-estimation benchmark scenes), SPEED+ (the ESA/Stanford spacecraft pose challenge),
and TUM, KITTI and EuRoC trajectories.  Every frame and unit conversion is in
docs/export.md; :mod:`labkit.export.formats` reads each format back (``chinet-eval
--predictions`` uses it).
"""

from labkit.export.run import FORMATS, MODALITIES, ExportOptions, ExportReport, export_dataset

__all__ = ["FORMATS", "MODALITIES", "ExportOptions", "ExportReport", "export_dataset"]
