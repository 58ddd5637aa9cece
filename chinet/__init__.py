"""ChiNet: recurrent-convolutional multimodal (RGB + thermal) spacecraft pose estimation."""


from labkit.core.errors import LabError


class ChiNetError(LabError):
    """The one exception type of the chinet package: bad configs, data or checkpoints."""


__all__ = ["ChiNetError"]
