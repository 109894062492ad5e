"""Table 1, masking of the breast volume: pre-threshold, Otsu, fill, disk opening.

The skin mask, the other half of the seed's masking row, is in
:mod:`phantomgen.subject.segment.skin`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from phantomgen.subject.segment.kernels import (
    _fill_holes_inplane,
    _inplane_edt,
    _inplane_within,
    _last,
    _plane_axes,
)
from phantomgen.subject.segment.levels import estimate_levels
from phantomgen.subject.segment.params import SEED_SPACING_MM, SegmentationError, scale_length


def breast_mask(
    values: np.ndarray,
    *,
    prethreshold: float | None = None,
    opening_px: float = 20.0,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
) -> tuple[np.ndarray, float]:
    """The breast volume mask: pre-threshold, Otsu, fill, disk opening, largest body.

    Seed: values below 8000 are set to zero, the rest opened with a disk of
    radius 20 and thresholded with ``graythresh`` (Otsu).  Our order: values
    below ``prethreshold`` are background; Otsu's threshold of the remaining
    values separates air from tissue; the binary mask is filled per slice, opened
    per slice with the disk (radius ``opening_px`` seed pixels, scaled), reduced to
    its largest 3D connected component and filled again.  The opening removes
    slices thinner than the disk (the nipple tip) and anything thin outside the
    breast.  The seed's 8000 lies below the air of its scale and removes only
    values below air (a reconstruction's zero-filled corners); by default (None)
    the pre-threshold does the same on the CT's own scale,
    ``air − 0.5 (adipose − air)`` from :func:`~phantomgen.subject.segment.levels.estimate_levels`.

    Parameters
    ----------
    values : (n0, n1, n2) float
    prethreshold : float, optional
        An absolute CT number on the CT's scale; None: from the histogram's levels.
    opening_px : float
        Seed pixels; 0 skips the opening.
    spacing_mm : (3,) float
    slice_axis : int

    Returns
    -------
    mask : (n0, n1, n2) bool
    otsu_threshold : float

    Raises
    ------
    SegmentationError
        No value at or above ``prethreshold``, a constant volume, or no breast left.
    """
    v = np.asarray(values)
    if prethreshold is None:
        prethreshold = estimate_levels(v).prethreshold
    cand = v >= prethreshold
    n_c = int(cand.sum())
    if n_c == 0:
        lo, hi = float(v.min()), float(v.max())
        raise SegmentationError(
            f"no voxel is at or above the breast pre-threshold {prethreshold:g} (the CT's "
            f"values span {lo:g}..{hi:g}): the pre-threshold is a CT number on the CT's own "
            "scale; leave it unset to take it from the histogram (air − 0.5 (adipose − air)) "
            "or pass one between the CT's padding and its air "
            "(SegmentParams.breast_prethreshold in the Python API)"
        )
    sample = v[cand]
    sample = sample[:: max(1, sample.size // 4_000_000)]
    if float(sample.max()) - float(sample.min()) <= 0:
        raise SegmentationError(
            f"the CT volume is constant above the pre-threshold (all {float(sample[0]):g}); "
            "there is no air/tissue contrast to find a breast in: check that the file is a "
            "breast CT and the pre-threshold lies below its air "
            "(SegmentParams.breast_prethreshold in the Python API)"
        )
    t = otsu_threshold(sample)
    sp = tuple(float(s) for s in np.asarray(spacing_mm)[_plane_axes(slice_axis)])
    m = _fill_holes_inplane(_last(cand & (v > t), slice_axis))
    if opening_px > 0:
        r_mm = scale_length(opening_px, sp) * math.sqrt(sp[0] * sp[1])
        eroded = _inplane_edt(m, sp) > r_mm
        m &= _inplane_within(eroded, r_mm, sp)
        del eroded
    lab, n = ndimage.label(m)
    if n == 0:
        raise SegmentationError(
            f"no breast left after thresholding at {t:g} and opening with a disk of "
            f"{opening_px:g} seed pixels: the CT holds no breast, or one smaller than the disk "
            "(check the file and its voxel spacing, which scales the disk; the disk is "
            "SegmentParams.breast_opening_px in the Python API)"
        )
    if n > 1:
        sizes = np.bincount(lab.reshape(-1))
        sizes[0] = 0
        m = lab == int(np.argmax(sizes))
    m = _fill_holes_inplane(m)
    return np.moveaxis(m, 2, slice_axis), t


def otsu_threshold(x: np.ndarray, nbins: int = 1024) -> float:
    """Otsu's threshold (MATLAB ``graythresh``) at the centre of the maximising plateau.

    With two well separated peaks every threshold in the empty gap between them
    maximises the between-class variance; ``skimage.filters.threshold_otsu``
    returns the first (just above the lower peak), we return the middle of the
    maximising range.
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    hist, edges = np.histogram(x, bins=nbins)
    w = hist.astype(np.float64)
    c = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(w)[:-1]
    w1 = w.sum() - w0
    m0 = np.cumsum(w * c)[:-1] / np.maximum(w0, 1)
    m1 = ((w * c).sum() - np.cumsum(w * c)[:-1]) / np.maximum(w1, 1)
    between = w0 * w1 * (m0 - m1) ** 2
    best = np.flatnonzero(between >= between.max() * (1 - 1e-9))
    return float(0.5 * (edges[best[0] + 1] + edges[best[-1] + 1]))
