"""A real laboratory's capture into the layout: ``labkit import`` (image folders with their
times, pairing of the two streams, thermal units, the lab's names) and ``labkit validate``
(the whole dataset checked before anything runs on it)."""

from labkit.capture.importer import ImportOptions, ImportReport, import_lab_folders
from labkit.capture.validate import ValidationReport, validate_dataset

__all__ = ["ImportOptions", "ImportReport", "ValidationReport", "import_lab_folders",
           "validate_dataset"]
