"""Table 1, the skin: the skin mask (masking row) and the skin definition (skin removal row).

:func:`skin_mask` marks the band near the air where the local standard deviation is
high (the seed's ``stdfilt``, normalised, cut at 0.1, dilated); :func:`define_skin`
splits the classifier's non-adipose voxels into skin (inside that mask) and FGT.
"""

from __future__ import annotations

import math

import numpy as np

from phantomgen.subject.segment.kernels import (
    _depth_3d,
    _disk_any,
    _disk_count,
    _last,
    _plane_axes,
    disk_sum,
)
from phantomgen.subject.segment.params import SEED_SPACING_MM, scale_length


def local_std(
    values: np.ndarray, radius_px: float, *, slice_axis: int = 2, chunk: int = 16
) -> np.ndarray:
    """Standard deviation over the in-plane disk of ``radius_px`` pixels (MATLAB ``stdfilt``).

    The seed's structuring element is a ``strel('ball', 6, 6)``; ``stdfilt`` uses
    its neighbourhood, the disk of radius 6 in the slice.  Edge pixels use
    replicated values.  Population standard deviation (``stdfilt`` uses the
    sample one, a factor sqrt(n / (n - 1)) = 1.004 for n = 113; irrelevant after
    normalisation).  Sums in float64 about the volume's median, ``chunk`` slices at
    a time (bounded memory).

    Returns
    -------
    (n0, n1, n2) float32, CT units.
    """
    v = _last(values, slice_axis)
    c = float(np.median(v[::7, ::7, ::3]))
    out = np.empty(v.shape, dtype=np.float32)
    for s0 in range(0, v.shape[2], chunk):  # bounded-memory slice chunks
        out[:, :, s0 : s0 + chunk] = _local_std_block(v[:, :, s0 : s0 + chunk], radius_px, c)
    return np.moveaxis(out, 2, slice_axis)


def _local_std_block(v: np.ndarray, radius_px: float, c: float) -> np.ndarray:
    """:func:`local_std` of a block of slices (slice axis last) about the level ``c``."""
    x = np.asarray(v, dtype=np.float64) - c
    n = _disk_count(radius_px)
    s1 = disk_sum(x, radius_px, chunk=x.shape[2])
    s2 = disk_sum(x * x, radius_px, chunk=x.shape[2])
    var = np.maximum(s2 / n - (s1 / n) ** 2, 0.0)
    return np.sqrt(var).astype(np.float32)


def skin_mask(
    values: np.ndarray,
    breast: np.ndarray,
    *,
    radius_px: float = 6.0,
    threshold: float = 0.1,
    dilation_px: float = 6.0,
    depth_mm: np.ndarray | None = None,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    chunk: int = 16,
) -> np.ndarray:
    """The skin mask: local std, normalised per slice, thresholded, dilated, kept near the air.

    Seed: ``stdfilt`` with a ball of radius 6, normalised, cut at 0.1, dilated
    with a disk of radius 6.  Normalisation is by each slice's maximum (the
    air/skin edge).  On denoised data the glandular edges inside the breast also
    pass 0.1, so (ours) the mask is limited to breast voxels within
    ``radius + dilation`` seed pixels (3 mm) of the air in 3D (``depth_mm``, the
    chest-wall face not counting), the band the seed's construction covers at the
    surface.

    Parameters
    ----------
    values : (n0, n1, n2) float
    breast : (n0, n1, n2) bool
    radius_px, threshold, dilation_px : float
        Seed pixels (radius and dilation scaled).
    depth_mm : (n0, n1, n2) float, optional
        Distance to the air; default computed from ``breast`` with the chest wall at
        slice 0.
    spacing_mm : (3,) float
    slice_axis : int
    chunk : int
        Slices per block (all steps are per slice; bounded memory).

    Returns
    -------
    (n0, n1, n2) bool
    """
    sp_all = np.asarray(spacing_mm, dtype=np.float64)
    sp = tuple(sp_all[_plane_axes(slice_axis)])
    r = scale_length(radius_px, sp)
    rd = scale_length(dilation_px, sp)
    v = _last(values, slice_axis)
    b = _last(breast, slice_axis)
    band = (radius_px + dilation_px) * math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    if depth_mm is None:
        sp_last = (sp[0], sp[1], float(sp_all[slice_axis]))
        depth = _depth_3d(b, sp_last, max_mm=band)
    else:
        depth = _last(depth_mm, slice_axis)
    c = float(np.median(v[::7, ::7, ::3]))  # local_std's level
    out = np.empty(v.shape, dtype=bool)
    for s0 in range(0, v.shape[2], chunk):  # slice chunks: every step is per slice
        ks = slice(s0, s0 + chunk)
        sd = _local_std_block(v[:, :, ks], r, c)
        mx = sd.max(axis=(0, 1), keepdims=True)
        edge = _disk_any(sd > threshold * np.maximum(mx, 1e-12), rd)
        out[:, :, ks] = edge & b[:, :, ks] & (depth[:, :, ks] <= band)
    return np.moveaxis(out, 2, slice_axis)


def define_skin(
    dense: np.ndarray,
    skin_m: np.ndarray,
    breast: np.ndarray,
    depth_mm: np.ndarray,
    *,
    rim_mm: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Split the classifier's non-adipose voxels into skin and FGT.

    Seed: all non-adipose voxels inside the skin mask are skin; the rest is FGT.
    Ours: breast voxels within ``rim_mm`` of the air are skin too (a voxel on the
    air edge is darker than the skin it contains and falls below the adipose
    threshold).

    Returns
    -------
    skin, fgt : (n0, n1, n2) bool
    """
    skin = (dense & skin_m) | (breast & (depth_mm <= rim_mm))
    fgt = dense & ~skin & ~skin_m
    return skin, fgt
