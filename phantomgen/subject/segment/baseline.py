"""The plain baseline a segmentation must beat (tracker issue 17): ten lines, no tuning.

1. **Breast**: Otsu's threshold between air and tissue over the whole volume (when every
   voxel outside the slices' inscribed circle holds one value -- a scanner's padding
   outside its circular reconstruction field of view -- those are left out of the
   histogram), the holes of every slice filled, the largest 3D component kept.
2. **Skin**: the breast voxels less than ``skin_mm`` (1.45 mm, Huang et al. 2008's mean
   breast-CT skin) from the outside, by a Euclidean distance transform with the voxel
   spacing, measured from the surface half a voxel outside the outermost voxel centres
   (the array border does not count as outside: a chest-wall face or a breast
   cut by the field of view is no skin).
3. **FGT**: Otsu's threshold over the rest of the breast; above it is FGT (label 5,
   fgt100: one glandular level), below adipose (2).

Labels are the seed's (0 air, 1 skin, 2 adipose, 5 fgt100), so
:func:`phantomgen.subject.segment.evaluation.evaluate` scores it like the pipeline.  Every
step is invariant under an increasing affine change of the CT numbers (Otsu is, the rest
reads no intensity), so it works unchanged on HU, HU + 1000, HU + 10000, μ in cm⁻¹ or
stored DICOM integers.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["BASELINE_SKIN_MM", "baseline_segment", "otsu"]

#: Huang et al. (2008): breast-CT skin 1.45 ± 0.30 mm.
BASELINE_SKIN_MM = 1.45


def otsu(values: np.ndarray, bins: int = 1024) -> float:
    """Otsu's threshold of a 1-D sample (histogram of ``bins`` between min and max).

    Returns the upper edge of the bin that maximises the between-class variance; a
    constant sample returns its value.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if not hi > lo:
        return lo
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    p = hist.astype(np.float64)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * centres)
    w1 = w0[-1] - w0
    with np.errstate(invalid="ignore", divide="ignore"):
        between = w0 * w1 * (m0 / w0 - (m0[-1] - m0) / w1) ** 2
    between[~np.isfinite(between)] = -1.0
    return float(edges[int(np.argmax(between)) + 1])


def _inscribed_circle(shape, spacing_mm, slice_axis: int) -> np.ndarray:
    """Boolean array broadcastable to ``shape``: inside each slice's inscribed circle (mm)."""
    axes = [a for a in range(3) if a != slice_axis]
    c = [spacing_mm[a] * (np.arange(shape[a]) - 0.5 * (shape[a] - 1)) for a in axes]
    r = 0.5 * min(shape[a] * spacing_mm[a] for a in axes)
    disk = c[0][:, None] ** 2 + c[1][None, :] ** 2 <= r * r
    return np.broadcast_to(np.expand_dims(disk, slice_axis), shape)


def baseline_segment(
    values: np.ndarray,
    spacing_mm,
    *,
    slice_axis: int = 2,
    skin_mm: float = BASELINE_SKIN_MM,
) -> np.ndarray:
    """Segment a breast CT with the plain baseline (module docstring).

    Parameters
    ----------
    values : (n0, n1, n2) float ndarray
        CT numbers on any increasing scale.  Not modified.
    spacing_mm : (3,) float
        Voxel size per array axis, mm.
    slice_axis : int
        Array axis along which the scanner's slices are stacked (holes are filled in
        the planes perpendicular to it).
    skin_mm : float
        Fixed skin thickness, mm.

    Returns
    -------
    (n0, n1, n2) uint8
        0 air, 1 skin, 2 adipose, 5 FGT.
    """
    v = np.asarray(values)
    circle = _inscribed_circle(v.shape, spacing_mm, slice_axis)
    outside = v[~circle]
    constant_pad = outside.size > 0 and outside.min() == outside.max()
    breast = v > otsu(v[circle] if constant_pad else v)
    plane = np.zeros((3, 3, 3), dtype=bool)  # in-plane 8-connectivity: holes per slice
    plane[(slice(None),) * slice_axis + (1,)] = True
    breast = ndimage.binary_fill_holes(breast, structure=plane)
    lab, n = ndimage.label(breast)
    if n > 1:
        breast = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
    del lab
    depth = ndimage.distance_transform_edt(np.pad(breast, 1, mode="edge"), sampling=spacing_mm)
    half = 0.5 * float(np.prod(spacing_mm)) ** (1.0 / 3.0)  # the surface: half a voxel out
    skin = breast & (depth[1:-1, 1:-1, 1:-1] - half < skin_mm)
    del depth
    inner = breast & ~skin
    out = np.zeros(v.shape, dtype=np.uint8)
    out[breast] = 1
    if inner.any():
        t = otsu(v[inner])
        out[inner] = 2
        out[inner & (v > t)] = 5
    return out
