"""labkit: turn a visible-thermal motion-capture laboratory capture into a pose dataset."""

from labkit.errors import LabkitError

__all__ = ["LabkitError"]
__version__ = "0.1.0"
