"""ChiNet: recurrent-convolutional multimodal (RGB + thermal) spacecraft pose estimation."""


class ChiNetError(Exception):
    """The one exception type of the chinet package: bad configs, data or checkpoints."""


__all__ = ["ChiNetError"]
