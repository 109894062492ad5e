"""Breast CT segmentation after the seed (Li, Segars et al., Med Phys 36(7) 2009, Table 1).

A CT volume of CT numbers becomes the seed's six classes (0 air, 1 skin,
2 adipose, 3 fgt25, 4 fgt75, 5 fgt100) in a fixed sequence of small pure steps,
each a function on arrays with the seed's parameter as its default:

======================  ===================================  ===============================
step                    function                             seed parameter
======================  ===================================  ===============================
levels (ours)           :func:`estimate_levels`              (none: the seed's scale is fixed)
noise reduction         :func:`denoise_pde`                  0 / 10 / 40 iterations
breast mask             :func:`breast_mask`                  threshold 8000, opening disk 20,
                                                             Otsu (ours: pre-threshold from
                                                             the levels)
scatter correction      :func:`adipose_field_fit`            radial minimum, 2nd-degree fit
                        (ours, default),                     per slice, averaged, subtracted
                        :func:`adipose_cupping_fit`
                        (ours, radial),
                        :func:`scatter_correction` (seed)
skin mask               :func:`skin_mask`                    local std, ball 6, normalised,
                                                             0.1, dilation disk 6
histogram classifier    :func:`threshold_signal`,            centre iteration, 7-point moving
                        :func:`classify_slices`              average, 2nd-degree fit, first 60
                                                             (ours, default: adipose level
                                                             plus noise / glandular margin,
                                                             :func:`glandular_level`)
skin definition         :func:`skin_from_profile`            non-adipose inside the skin mask
                        (ours, default), :func:`define_skin`
islands and bridging    :func:`remove_small_islands`,        5 pixels; ``bwmorph`` bridge
                        :func:`bridge`
ellipsoidal connection  :func:`ellipsoidal_connection`       eccentricity 0.85, area 50,
                                                             line 20
targeted region growth  :func:`ladder_fill`                  -85..85 deg by 10, ladder 5
volumetric processing   :func:`volumetric_pass`              30 / 0.85 / 3 on the two other
                                                             planes
adipose, FGT levels     :func:`fgt_levels`                   four histogram segments
                                                             -> 25, 25, 75, 100 %
surface generation      :func:`phantomgen.subject.surfaces.surfaces_from_labels`
======================  ===================================  ===============================

:func:`segment_volume` runs them in order, as the table of steps
:data:`~phantomgen.subject.segment.steps.STEPS` executed by one loop
(:func:`~phantomgen.subject.segment.pipeline.run_steps`); :func:`segment_file` reads a CT
file and writes a phantom folder plus ``segmentation.json`` (for ``phantomgen segment CT
--out SUBJECT [--truth LABELS]``).

Modules, one per step of the seed (this package re-exports their public names):

=============  ===========================================================================
module         contents
=============  ===========================================================================
params         :class:`SegmentParams`, :data:`SEED_SPACING_MM`, the scale rule,
               :class:`SegmentationError`
kernels        in-plane disks, distances and hole filling; the depth below the air
levels         the CT's air, adipose, glandular and skin levels and noise from its histogram
               (:func:`estimate_levels`, :class:`TissueLevels`), any affine intensity scale
denoise        noise reduction (:func:`denoise_pde`, :func:`estimate_noise_sigma`)
table2         the seed's Table 2, ROI noise against iterations (:func:`roi_noise_table`)
masks          the breast mask (:func:`breast_mask`, :func:`otsu_threshold`)
scatter        scatter correction (:func:`adipose_cupping_fit`, :func:`scatter_correction`)
skin           the skin mask and the skin definition (:func:`skin_mask`, :func:`define_skin`)
classify       the histogram classifier (:func:`threshold_signal`, :func:`classify_slices`)
morphology     islands and bridging (:func:`remove_small_islands`, :func:`bridge`)
regions        ellipsoidal connection, region growing, volumetric processing
fgt            FGT levels (:func:`fgt_levels`)
mesh           the surfaces of the labels
evaluation     Dice and glandular fractions against known labels (:func:`evaluate`)
steps          the step records and :data:`~phantomgen.subject.segment.steps.STEPS`
pipeline       the loop (:func:`~phantomgen.subject.segment.pipeline.run_steps`),
               :func:`segment_volume`, :func:`segment_file`
=============  ===========================================================================

Slices.  The seed's "axial" slices are the scanner's reconstructed slices, at
right angles to the chest-wall-to-nipple axis.  ``slice_axis`` names that array
axis (``CTVolume.metadata["slice_axis"]``: 2 for :mod:`phantomgen.subject.ctsim`
volumes, whose slices are the phantom frame's planes of constant x).
:func:`segment_volume` moves the slice axis last and puts the chest wall
(the slice with the largest breast area) first; every slice-wise step then
works on ``(n0, n1, n_slices)`` arrays in one vectorised call, with in-plane
footprints of shape ``(k, k, 1)``.  The step functions accept ``slice_axis``
themselves.

Scale rule.  Seed parameters are pixel counts at the seed's spacing,
:data:`SEED_SPACING_MM` (250 µm in plane, 500 µm slices).  On other data a
length of ``n`` seed pixels in a plane becomes ``n / f`` pixels, an area
``n / f²``, with ``f = sqrt((h_u / s_u)(h_v / s_v))`` the plane's mean ratio of
our pixel to the seed's; a count of slices (moving-average window, "first 60")
scales by the slice spacing ratio; the number of diffusion iterations by
``1 / f²`` (the same diffusion length in mm).  At the seed's spacing (the
:mod:`phantomgen.subject.ctsim` default) nothing changes.

Intensity scale.  No step assumes one: the levels of the CT's histogram give the breast
pre-threshold and the unit (one HU-equivalent) in which the steps' histogram bins and
noise floors are counted, so HU, HU + 1000, HU + 10000, cm⁻¹ or a DICOM file's stored
values segment alike.  A step whose fit fails falls back to a simpler rule and records it
in ``segmentation.json`` (``fallbacks``); invalid CTs (constant, non-finite, not 3-D, no
breast in air) stop with a :class:`SegmentationError`.

Every step's choices where the seed is ambiguous, and where we depart from it,
are stated in its docstring and collected in ``docs/segmentation.md``.

"""

from phantomgen.subject.segment.classify import classify_slices, glandular_level, threshold_signal
from phantomgen.subject.segment.denoise import denoise_pde, estimate_noise_sigma
from phantomgen.subject.segment.evaluation import dice, evaluate, truth_on_grid
from phantomgen.subject.segment.fgt import fgt_levels
from phantomgen.subject.segment.levels import TissueLevels, estimate_levels
from phantomgen.subject.segment.masks import breast_mask, otsu_threshold
from phantomgen.subject.segment.morphology import bridge, fill_isolated, remove_small_islands
from phantomgen.subject.segment.params import LADDER_ANGLES_DEG, SEED_SPACING_MM, SegmentParams
from phantomgen.subject.segment.pipeline import SegmentResult, segment_file, segment_volume
from phantomgen.subject.segment.regions import ellipsoidal_connection, ladder_fill, volumetric_pass
from phantomgen.subject.segment.scatter import (
    adipose_cupping_fit,
    adipose_field_fit,
    scatter_correction,
)
from phantomgen.subject.segment.skin import define_skin, local_std, skin_from_profile, skin_mask
from phantomgen.subject.segment.table2 import roi_noise_table, roi_positions, roi_std

# isort: split
# Public too, though not in ``__all__`` (as before the split into modules).
from phantomgen.subject.segment.kernels import disk_sum as disk_sum
from phantomgen.subject.segment.params import SegmentationError as SegmentationError
from phantomgen.subject.segment.params import scale_area as scale_area
from phantomgen.subject.segment.params import scale_length as scale_length
from phantomgen.subject.segment.pipeline import Progress as Progress
from phantomgen.subject.segment.regions import island_shapes as island_shapes
from phantomgen.subject.segment.scatter import group_quantile as group_quantile

# isort: split
# The kernels' slow references and fast parts that the tests compare through this package
# (``from phantomgen.subject import segment as sg``).
from phantomgen.subject.segment.denoise import _denoise_reference as _denoise_reference
from phantomgen.subject.segment.kernels import _depth_3d as _depth_3d
from phantomgen.subject.segment.kernels import _disk_any as _disk_any
from phantomgen.subject.segment.kernels import _disk_count as _disk_count
from phantomgen.subject.segment.kernels import _disk_sum_reference as _disk_sum_reference
from phantomgen.subject.segment.kernels import _fill_holes_inplane as _fill_holes_inplane
from phantomgen.subject.segment.kernels import _inplane_edt as _inplane_edt
from phantomgen.subject.segment.kernels import _inplane_structure as _inplane_structure
from phantomgen.subject.segment.kernels import _inplane_within as _inplane_within
from phantomgen.subject.segment.morphology import _bridge_reference as _bridge_reference
from phantomgen.subject.segment.regions import _ladder_reference as _ladder_reference
from phantomgen.subject.segment.regions import _plane_pass as _plane_pass
from phantomgen.subject.segment.scatter import _radius_map as _radius_map
from phantomgen.subject.segment.scatter import _subtract_profile as _subtract_profile
from phantomgen.subject.segment.skin import _local_std_block as _local_std_block

__all__ = [
    "LADDER_ANGLES_DEG",
    "SEED_SPACING_MM",
    "SegmentParams",
    "SegmentResult",
    "TissueLevels",
    "adipose_cupping_fit",
    "adipose_field_fit",
    "breast_mask",
    "bridge",
    "classify_slices",
    "define_skin",
    "dice",
    "ellipsoidal_connection",
    "denoise_pde",
    "estimate_levels",
    "estimate_noise_sigma",
    "evaluate",
    "fgt_levels",
    "fill_isolated",
    "glandular_level",
    "ladder_fill",
    "local_std",
    "otsu_threshold",
    "remove_small_islands",
    "roi_noise_table",
    "roi_positions",
    "roi_std",
    "scatter_correction",
    "segment_file",
    "segment_volume",
    "skin_from_profile",
    "skin_mask",
    "threshold_signal",
    "truth_on_grid",
    "volumetric_pass",
]
