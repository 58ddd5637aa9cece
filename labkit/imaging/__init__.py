"""Image products at the ground-truth poses: ``labkit align`` (thermal onto the visible grid),
``labkit mask`` (the CAD's silhouette) and the refinement of mocap poses against image
edges (:mod:`.refine`, ``labkit mask --refine``)."""

from labkit.imaging.align import AlignOptions, AlignReport, align_dataset
from labkit.imaging.mask import MaskOptions, MaskReport, mask_dataset

__all__ = ["AlignOptions", "AlignReport", "MaskOptions", "MaskReport", "align_dataset",
           "mask_dataset"]
