"""Breast CT segmentation after the seed (Li, Segars et al., Med Phys 36(7) 2009, Table 1).

A CT volume of CT numbers becomes the seed's six classes (0 air, 1 skin,
2 adipose, 3 fgt25, 4 fgt75, 5 fgt100) in a fixed sequence of small pure steps,
each a function on arrays with the seed's parameter as its default:

======================  ===================================  ===============================
step                    function                             seed parameter
======================  ===================================  ===============================
noise reduction         :func:`denoise_pde`                  0 / 10 / 40 iterations
breast mask             :func:`breast_mask`                  threshold 8000, opening disk 20,
                                                             Otsu
scatter correction      :func:`adipose_cupping_fit`          radial minimum, 2nd-degree fit
                        (ours, default),                     per slice, averaged, subtracted
                        :func:`scatter_correction` (seed)
skin mask               :func:`skin_mask`                    local std, ball 6, normalised,
                                                             0.1, dilation disk 6
histogram classifier    :func:`threshold_signal`,            centre iteration, 7-point moving
                        :func:`classify_slices`              average, 2nd-degree fit, first 60
                                                             (ours, default: adipose level
                                                             plus noise / glandular margin)
skin definition         :func:`define_skin`                  non-adipose inside the skin mask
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

:func:`segment_volume` runs them in order; :func:`segment_file` reads a CT file
and writes a phantom folder plus ``segmentation.json`` (for ``phantomgen
segment CT --out SUBJECT [--truth LABELS]``).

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

Every step's choices where the seed is ambiguous, and where we depart from it,
are stated in its docstring and collected in ``docs/segmentation.md``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import LabelVolume, SurfacePhantom
from phantomgen.core.version import __version__


class SegmentationError(PhantomgenError):
    """A segmentation input or parameter that cannot be used."""

__all__ = [
    "LADDER_ANGLES_DEG",
    "SEED_SPACING_MM",
    "SegmentParams",
    "SegmentResult",
    "adipose_cupping_fit",
    "breast_mask",
    "bridge",
    "classify_slices",
    "define_skin",
    "dice",
    "ellipsoidal_connection",
    "denoise_pde",
    "estimate_noise_sigma",
    "evaluate",
    "fgt_levels",
    "fill_isolated",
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
    "skin_mask",
    "threshold_signal",
    "truth_on_grid",
    "volumetric_pass",
]

#: The seed's voxel size (mm) in our slice-last order: 250 µm in plane, 500 µm slices.
SEED_SPACING_MM: tuple[float, float, float] = (0.25, 0.25, 0.5)

#: The seed's ladder directions: 10° steps from -85° to 85°.
LADDER_ANGLES_DEG: tuple[float, ...] = tuple(float(a) for a in range(-85, 86, 10))

Progress = Callable[[str, int, int], None]

#: Threshold rules of :func:`threshold_signal`.
_RULES = ("isodata", "adipose_mode", "adipose_fit")


# --------------------------------------------------------------------------- helpers


def _last(a: np.ndarray, slice_axis: int) -> np.ndarray:
    """View of ``a`` with the slice axis moved last."""
    return np.moveaxis(a, slice_axis, 2)


def _inplane_structure(connectivity: int = 2) -> np.ndarray:
    """(3, 3, 3) structure connecting only within a slice (slice axis last)."""
    s = np.zeros((3, 3, 3), dtype=bool)
    s[:, :, 1] = ndimage.generate_binary_structure(2, connectivity)
    return s


def _plane_factor(spacing_plane, seed_plane) -> float:
    """Mean ratio of our in-plane pixel to the seed's (the scale rule's ``f``)."""
    return math.sqrt((spacing_plane[0] / seed_plane[0]) * (spacing_plane[1] / seed_plane[1]))


def scale_length(n_px: float, spacing_plane, seed_plane=SEED_SPACING_MM[:2]) -> float:
    """A length of ``n_px`` seed pixels in a plane, in pixels of ``spacing_plane`` (mm)."""
    return float(n_px) / _plane_factor(spacing_plane, seed_plane)


def scale_area(n_px: float, spacing_plane, seed_plane=SEED_SPACING_MM[:2]) -> float:
    """An area of ``n_px`` seed pixels, in pixels of ``spacing_plane``."""
    return float(n_px) / _plane_factor(spacing_plane, seed_plane) ** 2


def _odd(n: float) -> int:
    k = max(1, int(round(n)))
    return k if k % 2 else k + 1


def _disk_rows(radius_px: float) -> list[tuple[int, int]]:
    """(row offset, half width) of the digital disk ``du² + dv² <= r²``."""
    r = float(radius_px)
    m = int(math.floor(r))
    return [(du, int(math.floor(math.sqrt(max(r * r - du * du, 0.0))))) for du in range(-m, m + 1)]


def disk_sum(a: np.ndarray, radius_px: float, chunk: int = 16) -> np.ndarray:
    """Sum of ``a`` over the in-plane disk of ``radius_px`` around each pixel (float64).

    ``a`` is (n0, n1, n_slices) with the slice axis last; outside the image counts
    as the nearest edge value (``np.pad`` mode ``edge``).  The disk is decomposed
    into its rows: a cumulative sum along axis 1 gives each row's run sum in two
    look-ups, and the rows are added at their offsets along axis 0, so the cost
    is ``2 (2r + 1)`` array operations instead of ``π r²``.  Processed ``chunk``
    slices at a time to bound memory.
    """
    rows = _disk_rows(radius_px)
    m = max(abs(du) for du, _ in rows)
    n0, n1, ns = a.shape
    out = np.empty((n0, n1, ns), dtype=np.float64)
    for s0 in range(0, ns, chunk):  # bounded-memory chunks; each is one vectorised pass
        blk = np.asarray(a[:, :, s0 : s0 + chunk], dtype=np.float64)
        p = np.pad(blk, ((m, m), (m + 1, m), (0, 0)), mode="edge")
        p[:, 0, :] = 0.0  # the leading zero of the cumulative sum
        c = np.cumsum(p, axis=1)
        acc = np.zeros(blk.shape, dtype=np.float64)
        for du, w in rows:  # the disk's rows
            rs = slice(m + du, m + du + n0)
            acc += c[rs, m + 1 + w : m + 1 + w + n1, :]
            acc -= c[rs, m - w : m - w + n1, :]
        out[:, :, s0 : s0 + chunk] = acc
    return out


def _disk_sum_reference(a: np.ndarray, radius_px: float) -> np.ndarray:
    """Slow reference for :func:`disk_sum`: an explicit loop over pixels (tests only)."""
    rows = _disk_rows(radius_px)
    n0, n1, ns = a.shape
    out = np.zeros(a.shape)
    for i in range(n0):
        for j in range(n1):
            for du, w in rows:
                for dv in range(-w, w + 1):
                    ii = min(max(i + du, 0), n0 - 1)
                    jj = min(max(j + dv, 0), n1 - 1)
                    out[i, j, :] += a[ii, jj, :]
    return out


def _disk_count(radius_px: float) -> int:
    return sum(2 * w + 1 for _, w in _disk_rows(radius_px))


def _slice_boxes(mask: np.ndarray, margin: int = 0):
    """Per slice with any True pixel: ``(k, i0, i1, j0, j1)``, its in-plane bounding box
    grown by ``margin`` pixels and clipped to the image (``mask`` slice axis last)."""
    n0, n1, _ = mask.shape
    rows = mask.any(axis=1)  # (n0, ns)
    cols = mask.any(axis=0)  # (n1, ns)
    out = []
    for k in np.flatnonzero(rows.any(axis=0)):  # the slices holding True pixels
        ri = np.flatnonzero(rows[:, k])
        cj = np.flatnonzero(cols[:, k])
        out.append(
            (
                int(k),
                max(int(ri[0]) - margin, 0),
                min(int(ri[-1]) + 1 + margin, n0),
                max(int(cj[0]) - margin, 0),
                min(int(cj[-1]) + 1 + margin, n1),
            )
        )
    return out


def _inplane_edt(mask: np.ndarray, spacing_plane) -> np.ndarray:
    """In-plane Euclidean distance (mm, float32) of each True pixel to the nearest False one.

    ``mask`` is (n0, n1, n_slices); outside the image counts as False.  Computed
    slice by slice (2D ``distance_transform_edt``) on each slice's bounding box of
    True pixels padded by one False pixel: a False pixel outside the box is never
    nearer than the box's padding (clamp it onto the padding ring), so the result
    equals the 2D transform of the whole padded slice.  False pixels get 0.
    """
    out = np.zeros(mask.shape, dtype=np.float32)
    sp = (float(spacing_plane[0]), float(spacing_plane[1]))
    for k, i0, i1, j0, j1 in _slice_boxes(mask):  # slices: bounded memory
        sub = np.pad(mask[i0:i1, j0:j1, k], 1)
        d = ndimage.distance_transform_edt(sub, sampling=sp)
        out[i0:i1, j0:j1, k] = d[1:-1, 1:-1]
    return out


def _inplane_within(feature: np.ndarray, r_mm: float, spacing_plane) -> np.ndarray:
    """``_inplane_edt(~feature) <= r_mm``: pixels within ``r_mm`` (in plane) of a True pixel
    of ``feature`` or of the outside of the image (bool, slice axis last).

    The distance is the minimum over the True pixels and the image border, so the test
    splits into a fixed border band (one 2D transform of an empty slice) and, per
    slice, a transform of the True pixels' bounding box grown by more than ``r_mm``
    (a pixel outside it is farther than ``r_mm`` from every True pixel).  Each
    distance is rounded to float32 before the comparison, as ``_inplane_edt`` does.
    """
    n0, n1, ns = feature.shape
    sp = (float(spacing_plane[0]), float(spacing_plane[1]))
    ring = ndimage.distance_transform_edt(np.pad(np.ones((n0, n1), bool), 1), sampling=sp)
    band = ring[1:-1, 1:-1].astype(np.float32) <= r_mm
    out = np.repeat(band[:, :, None], ns, axis=2)
    margin = int(math.floor(r_mm / min(sp))) + 2
    for k, i0, i1, j0, j1 in _slice_boxes(feature, margin):
        sub = ~feature[i0:i1, j0:j1, k]
        d = ndimage.distance_transform_edt(sub, sampling=sp).astype(np.float32)
        out[i0:i1, j0:j1, k] |= d <= r_mm
    return out


def _fill_holes_inplane(mask: np.ndarray) -> np.ndarray:
    """``binary_fill_holes`` per slice (4-connected background, slice axis last).

    A background pixel stays background when its 4-connected background component
    of the slice reaches the image border; the rest (holes) are filled.  One
    ``label`` of the background instead of the iterated dilation.
    """
    lab, n = ndimage.label(~mask, structure=_inplane_structure(1))
    if n == 0:
        return np.array(mask, dtype=bool, copy=True)
    outer = np.zeros(n + 1, dtype=bool)
    for face in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        outer[face] = True
    outer[0] = False
    return ~outer[lab]


def _slice_index(shape) -> np.ndarray:
    return np.broadcast_to(np.arange(shape[2], dtype=np.int64)[None, None, :], shape)


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class SegmentParams:
    """Parameters of :func:`segment_volume`; pixel counts at the seed's spacing.

    Lengths and areas are in pixels of :data:`SEED_SPACING_MM` and scaled to the data
    (module docstring, "Scale rule").  Defaults are the seed's values except where
    marked (ours).

    Parameters
    ----------
    denoise_iterations : int
        Partial-diffusion iterations on the volume.  Seed: 40 on the projections
        (10 recommended by Xia et al.); ours: 10, because on the volume the 3D
        diffusion is stronger per iteration and 40 blurs away thin gland
        (measured, ``docs/segmentation.md``).
    denoise_kappa : float
        Edge threshold of the conductance in units of the local noise sigma (ours).
    breast_prethreshold : float
        Values below it are background before Otsu (seed: 8000).
    breast_opening_px : float
        Radius of the disk opening the breast mask (seed: 20).
    scatter : bool
        Apply a scatter (cupping) correction.
    scatter_method : {"adipose_fit", "seed"}
        ``"adipose_fit"`` (ours, default): :func:`adipose_cupping_fit`, the radial
        profile fitted to the voxels classified adipose in ``scatter_rounds`` rounds;
        ``"seed"``: :func:`scatter_correction`, the seed's ring statistic per slice.
    scatter_rounds : int
        Classify / refit rounds of :func:`adipose_cupping_fit` (ours: 3).
    scatter_margin_px : float
        Ring samples closer than this to the air are skipped (ours: 8, the skin and
        its blur).
    scatter_quantile : float
        Ring statistic; 0 is the seed's minimum, ours 0.02 (see
        :func:`scatter_correction`).
    skin_std_radius_px, skin_std_threshold, skin_dilation_px : float
        Local-std disk radius, normalised cut-off and dilation disk (seed: 6, 0.1, 6).
    skin_rim_px : float
        Breast-mask pixels within this distance of the air that the classifier
        calls adipose are skin (ours: 2; the partial-volume rim).
    threshold_rule : {"adipose_fit", "isodata", "adipose_mode"}
        Per-slice threshold: ``"adipose_fit"`` (ours, default) the adipose level
        ``A`` of :func:`adipose_cupping_fit` plus the larger of ``threshold_k``
        residual noise sigmas of the slice and ``threshold_fraction`` of the
        glandular contrast ``G − A``; ``"isodata"`` the seed's centre iteration;
        ``"adipose_mode"`` (ours, earlier) each slice's adipose peak plus
        ``threshold_k`` sigmas.
    threshold_k : float
        Noise sigmas above the adipose level (3; 4 for ``"adipose_mode"`` was the
        earlier default).
    threshold_fraction : float
        Glandular fraction at which a voxel becomes FGT: 0.125, halfway between
        adipose and the seed's lowest FGT class (25 %).
    glandular_quantile : float
        ``G`` is this quantile of the corrected breast (less skin mask) values:
        the brightest voxels are fully glandular (0.995).
    moving_average, keep_first : int
        Slices (at the seed's 500 µm): 7-point moving average; the first 60
        slices from the chest wall take the moving average, the rest the fit.
    poly_degree : int
        Degree of the fit to the threshold signal (seed: 2).
    island_min_px : float
        ``bwareaopen`` size (seed: 5).
    bridge : bool
        Apply ``bwmorph`` bridge after the island removal.
    ellipse_eccentricity, ellipse_max_area_px, ellipse_line_px : float
        Ellipsoidal connection (seed: 0.85, 50, 20).
    ladder_max_px : float
        Targeted region growing, longest ladder (seed: 5).
    volumetric : bool
        Repeat islands / bridge, ellipsoidal connection and region growing on the
        two other planes.
    volumetric_max_area_px, volumetric_eccentricity, volumetric_ladder_px : float
        Seed: 30, 0.85, 3.
    volumetric_islands : bool
        Remove islands under ``island_min_px`` in the other planes too (ours:
        False; measured to cost FGT Dice, see docs).
    fgt_split : {"level", "quantile", "value"}
        FGT classes from each voxel's glandular fraction between the adipose and
        glandular levels (``"level"``, default: the class mix follows the data), or
        the seed's four histogram segments by equal counts / equal value widths
        (see :func:`fgt_levels`).
    fgt_segment_levels : (4,) int
        Label of each segment (seed: 25, 25, 75, 100 % -> 3, 3, 4, 5).
    surfaces : bool
        Build the five nested surfaces.
    surface_voxel_mm : float
        Labels are resampled (nearest) to about this isotropic voxel for meshing.
    subdivision_iterations : int
        Loop subdivision of each surface after meshing (kept only where the
        surfaces stay valid and nested); 0 by default.
    """

    denoise_iterations: int = 10
    denoise_kappa: float = 2.0
    breast_prethreshold: float = 8000.0
    breast_opening_px: float = 20.0
    scatter: bool = True
    scatter_method: str = "adipose_fit"
    scatter_rounds: int = 3
    scatter_margin_px: float = 8.0
    scatter_quantile: float = 0.02
    skin_std_radius_px: float = 6.0
    skin_std_threshold: float = 0.1
    skin_dilation_px: float = 6.0
    skin_rim_px: float = 2.0
    threshold_rule: str = "adipose_fit"
    threshold_k: float = 3.0
    threshold_fraction: float = 0.125
    glandular_quantile: float = 0.995
    moving_average: int = 7
    keep_first: int = 60
    poly_degree: int = 2
    island_min_px: float = 5.0
    bridge: bool = True
    ellipse_eccentricity: float = 0.85
    ellipse_max_area_px: float = 50.0
    ellipse_line_px: float = 20.0
    ellipse_connection: bool = True
    ladder_max_px: float = 5.0
    region_growing: bool = True
    volumetric: bool = True
    volumetric_max_area_px: float = 30.0
    volumetric_eccentricity: float = 0.85
    volumetric_ladder_px: float = 3.0
    volumetric_islands: bool = False
    fgt_split: str = "level"
    fgt_segment_levels: tuple[int, int, int, int] = (3, 3, 4, 5)
    surfaces: bool = True
    surface_voxel_mm: float = 0.5
    subdivision_iterations: int = 0

    def __post_init__(self):
        if self.threshold_rule not in _RULES:
            raise SegmentationError(
                f"threshold_rule must be one of {_RULES}, got {self.threshold_rule!r}"
            )
        if self.scatter_method not in ("adipose_fit", "seed"):
            raise SegmentationError(
                f"scatter_method must be 'adipose_fit' or 'seed', got {self.scatter_method!r}"
            )
        if self.fgt_split not in ("quantile", "value", "level"):
            raise SegmentationError(
                f"fgt_split must be 'quantile', 'value' or 'level', got {self.fgt_split!r}"
            )
        if int(self.denoise_iterations) < 0:
            raise SegmentationError(
                f"denoise_iterations must be >= 0, got {self.denoise_iterations}"
            )
        lv = tuple(int(v) for v in self.fgt_segment_levels)
        if len(lv) != 4 or not all(3 <= v <= 5 for v in lv):
            raise SegmentationError(f"fgt_segment_levels must be 4 labels in 3..5, got {lv}")
        object.__setattr__(self, "fgt_segment_levels", lv)
        for name in ("breast_opening_px", "skin_std_radius_px", "ladder_max_px"):
            if not getattr(self, name) >= 0:
                raise SegmentationError(f"{name} must be >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- 1. noise


def estimate_noise_sigma(values: np.ndarray, mask: np.ndarray, *, slice_axis: int = 2):
    """Noise standard deviation per slice from in-plane neighbour differences.

    ``σ_s = 1.4826 · median(|v[i+1, j] − v[i, j]|) / √2`` over pairs inside ``mask``
    in slice ``s`` (the median absolute difference, robust to tissue edges).
    Slices with under 100 pairs take the nearest valid slice's value.

    Parameters
    ----------
    values : (n0, n1, n2) float
    mask : (n0, n1, n2) bool
    slice_axis : int

    Returns
    -------
    (n_slices,) float64, CT units.
    """
    v = _last(values, slice_axis)
    m = _last(mask, slice_axis)
    d = np.abs(np.diff(v[:, ::2, :], axis=0)).astype(np.float32)
    ok = m[1:, ::2, :] & m[:-1, ::2, :]
    d[~ok] = np.nan
    n = ok.sum(axis=(0, 1))
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(d.reshape(-1, d.shape[2]), axis=0)
    sigma = 1.4826 * med / math.sqrt(2.0)
    good = (n >= 100) & np.isfinite(sigma)
    if not good.any():
        return np.full(v.shape[2], float(np.std(v)), dtype=np.float64)
    idx = np.arange(v.shape[2])
    return np.interp(idx, idx[good], sigma[good]).astype(np.float64)


def denoise_pde(
    values: np.ndarray,
    *,
    iterations: int = 10,
    kappa: float = 2.0,
    noise_sigma=None,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    chunk: int = 16,
) -> np.ndarray:
    """Spatially adaptive partial-diffusion (Perona–Malik) denoising of a volume.

    The seed (after Xia et al.) denoised the *projections* with a spatially
    adaptive partial-diffusion equation, 40 iterations (10 recommended); we have
    no projections and apply the same kind of equation to the *volume*, in 3D:

    ``u ← u + Δt Σ_axes w_a [c(∇⁺u) ∇⁺u − c(∇⁻u) ∇⁻u]``,
    ``c(g) = exp(−(g / K)²)``, ``K = kappa · σ(slice)``,

    with ``w_a = (h_min / h_a)²`` for the voxel spacing and ``Δt = 1 / (2 Σ w_a + 1)``
    (1/7 for cubic voxels; stable).  "Spatially adaptive": ``K`` follows the
    noise level of each slice (the noise grows towards the chest wall),
    ``noise_sigma`` or :func:`estimate_noise_sigma`.  Differences across the
    slice axis use the ``K`` of the lower slice.  Insulated boundaries (no flux
    out of the volume).

    Each time step is computed in chunks of ``chunk`` planes along an axis other
    than the slice axis, updated in place behind the chunk (the last plane of the
    previous chunk is kept from before its update): memory is the volume plus
    chunk-sized temporaries, and every voxel's terms are added in the same order as
    a whole-volume update, so the result is the same to the bit.

    Parameters
    ----------
    values : (n0, n1, n2) float32 or float64
        Not modified.
    iterations : int
        0 returns a copy.
    kappa : float
        Edge threshold in noise sigmas.
    noise_sigma : float or (n_slices,) array, optional
        Noise sigma per slice; default estimated over the whole volume.
    spacing_mm : (3,) float
        Voxel size in array order.
    slice_axis : int
    chunk : int
        Planes per chunk.

    Returns
    -------
    (n0, n1, n2) array of the input's float dtype (float32 for other dtypes).
    """
    dtype = values.dtype if values.dtype in (np.float32, np.float64) else np.float32
    u = np.array(values, dtype=dtype, copy=True)
    if iterations <= 0:
        return u
    ns = u.shape[slice_axis]
    if noise_sigma is None:
        noise_sigma = estimate_noise_sigma(u, np.ones(u.shape, bool), slice_axis=slice_axis)
    sig = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), (ns,))
    kk = np.maximum(kappa * sig, 1e-6)
    shape = [1, 1, 1]
    shape[slice_axis] = ns
    inv_k2 = (1.0 / kk**2).astype(dtype).reshape(shape)
    ik_slice = np.take(inv_k2, np.arange(ns - 1), axis=slice_axis)  # the lower slice's K
    h = np.asarray(spacing_mm, dtype=np.float64)
    w = (h.min() / h) ** 2
    dt = 1.0 / (2.0 * w.sum() + 1.0)
    coef = [dtype.type(dt * wa) for wa in w]
    ca = 0 if slice_axis != 0 else 1  # the chunked axis (never the slice axis)
    n = u.shape[ca]
    step = max(1, int(chunk))

    def sl(ax, a, b):
        t = [slice(None)] * 3
        t[ax] = slice(a, b)
        return tuple(t)

    def flux(g, ik, c):
        """``c · g · exp(−g² / K²)``, in place of ``g``'s temporaries."""
        t = np.multiply(g, g)
        np.negative(t, out=t)
        t *= ik
        np.exp(t, out=t)
        t *= g
        t *= c
        return t

    for _ in range(int(iterations)):  # the time steps of the PDE
        prev = None  # the previous chunk's last row, before its update
        for a in range(0, n, step):  # chunks of axis ``ca``: bounded temporaries
            b = min(a + step, n)
            blk = u[sl(ca, a, b)]
            acc = np.zeros(blk.shape, dtype=dtype)
            # per voxel the terms are added in the order of the whole-volume update:
            # axis 0 forward, axis 0 backward, axis 1 forward, ...
            for ax in range(3):
                if ax == ca:
                    parts = [prev] if prev is not None else []
                    parts.append(blk)
                    if b < n:
                        parts.append(u[sl(ca, b, b + 1)])
                    ext = np.concatenate(parts, axis=ca) if len(parts) > 1 else blk
                    off = 1 if prev is not None else 0  # row ``a`` in ``ext``
                    fx = flux(np.diff(ext, axis=ca), inv_k2, coef[ax])
                    # fx[p] is the flux between global rows a - off + p and a - off + p + 1
                    top = min(b, n - 1) - a  # rows a..a+top-1 have a forward pair
                    if top > 0:
                        acc[sl(ca, 0, top)] += fx[sl(ca, off, off + top)]
                    first = 1 if a == 0 else 0  # rows with a backward pair
                    if b - a - first > 0:
                        p0 = off - 1 + first
                        acc[sl(ca, first, b - a)] -= fx[sl(ca, p0, p0 + b - a - first)]
                    del ext, fx
                else:
                    if blk.shape[ax] < 2:
                        continue
                    ik = ik_slice if ax == slice_axis else inv_k2
                    fx = flux(np.diff(blk, axis=ax), ik, coef[ax])
                    acc[sl(ax, 0, -1)] += fx
                    acc[sl(ax, 1, None)] -= fx
                    del fx
            prev = u[sl(ca, b - 1, b)].copy()
            blk += acc
    return u


def _denoise_reference(values, *, iterations, kappa, noise_sigma, spacing_mm, slice_axis=2):
    """Slow reference for :func:`denoise_pde`: explicit loops over voxels (tests only)."""
    u = np.array(values, dtype=np.float64)
    ns = u.shape[slice_axis]
    sig = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), (ns,))
    h = np.asarray(spacing_mm, dtype=np.float64)
    w = (h.min() / h) ** 2
    dt = 1.0 / (2.0 * w.sum() + 1.0)
    n = u.shape
    for _ in range(iterations):
        new = u.copy()
        for i in range(n[0]):
            for j in range(n[1]):
                for k in range(n[2]):
                    p = (i, j, k)
                    total = 0.0
                    for ax in range(3):
                        for step in (-1, 1):
                            q = list(p)
                            q[ax] += step
                            if not 0 <= q[ax] < n[ax]:
                                continue
                            q = tuple(q)
                            g = u[q] - u[p]
                            s_lo = min(p[slice_axis], q[slice_axis])
                            kk = kappa * sig[s_lo if ax == slice_axis else p[slice_axis]]
                            total += w[ax] * g * math.exp(-((g / kk) ** 2))
                    new[p] = u[p] + dt * total
        u = new
    return u


def roi_positions(
    breast: np.ndarray,
    *,
    n_rois: int = 10,
    roi_px: int = 100,
    margin_mm: float = 3.0,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    seed: int | np.random.Generator | None = 0,
) -> list[dict]:
    """Square in-plane ROIs for the seed's Table 2: one per slice, ``n_rois`` slices.

    A slice qualifies when a ``roi_px`` x ``roi_px`` window lies wholly inside the
    breast mask shrunk by ``margin_mm`` in plane (away from the skin and its blur;
    3 mm = the skin band of :func:`skin_mask`).  The slices are spread evenly through
    the qualifying ones (``linspace`` over their list, both ends included) and in each
    the window's corner is drawn uniformly from the positions that fit (``seed``), so
    the same mask and seed give the same ROIs.

    Returns
    -------
    list of dict
        ``slice``, ``i0``, ``j0`` (corner; rows ``i0 : i0 + roi_px`` of array axis 0 and
        columns ``j0 : j0 + roi_px`` of axis 1 with the slice axis last).

    Raises
    ------
    ValueError
        Fewer than ``n_rois`` slices hold such a window.
    """
    b = _last(np.asarray(breast, dtype=bool), slice_axis)
    sp_all = np.asarray(spacing_mm, dtype=np.float64)
    sp = tuple(sp_all[_plane_axes(slice_axis)])
    r = int(roi_px)
    n0, n1, ns = b.shape
    if r < 1 or r > min(n0, n1):
        raise SegmentationError(f"roi_px must be 1..{min(n0, n1)}, got {roi_px}")
    inner = _inplane_edt(b, sp) > margin_mm
    c = np.zeros((n0 + 1, n1 + 1, ns), dtype=np.int32)  # summed-area table per slice
    np.cumsum(inner, axis=0, dtype=np.int32, out=c[1:, 1:])
    np.cumsum(c[1:, 1:], axis=1, out=c[1:, 1:])
    win = c[r:, r:] - c[:-r, r:] - c[r:, :-r] + c[:-r, :-r]
    fits = win == r * r
    good = np.flatnonzero(fits.any(axis=(0, 1)))
    if good.size < n_rois:
        raise SegmentationError(
            f"only {good.size} slice(s) hold a {r} x {r} ROI {margin_mm:g} mm inside the "
            f"breast mask; need {n_rois}: pass a smaller roi_px, margin_mm or n_rois"
        )
    pick = good[np.round(np.linspace(0, good.size - 1, int(n_rois))).astype(np.int64)]
    rng = np.random.default_rng(seed)
    out = []
    for k in pick:  # one ROI per chosen slice
        cand = np.flatnonzero(fits[:, :, k])
        i0, j0 = np.unravel_index(cand[int(rng.integers(cand.size))], fits.shape[:2])
        out.append({"slice": int(k), "i0": int(i0), "j0": int(j0)})
    return out


def roi_std(values: np.ndarray, rois, roi_px: int, *, slice_axis: int = 2) -> np.ndarray:
    """Population standard deviation (float64) of ``values`` in each ROI (:func:`roi_positions`)."""
    v = _last(values, slice_axis)
    r = int(roi_px)
    return np.array(
        [
            float(
                np.std(
                    np.asarray(
                        v[q["i0"] : q["i0"] + r, q["j0"] : q["j0"] + r, q["slice"]],
                        dtype=np.float64,
                    )
                )
            )
            for q in rois
        ]
    )


def roi_noise_table(
    values: np.ndarray,
    breast: np.ndarray,
    *,
    iterations=(0, 10, 40),
    n_rois: int = 10,
    roi_px: int = 100,
    margin_mm: float = 3.0,
    seed: int | np.random.Generator | None = 0,
    kappa: float = 2.0,
    noise_sigma=None,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    reference: np.ndarray | None = None,
) -> dict:
    """The seed's Table 2 on a volume: mean ± sd of ROI standard deviations per denoising.

    Seed: the projections were denoised with 0, 10 and 40 iterations before
    reconstruction; ten 100 x 100 ROIs across ten slices of the reconstructed volume,
    the mean of their standard deviations reported (0.119 ± 0.013, 0.07 ± 0.011,
    0.057 ± 0.011).  Here the *volume* is denoised with :func:`denoise_pde` (as
    :func:`segment_volume` does; iterations not rescaled), the ROIs placed once by
    :func:`roi_positions` (inside ``breast`` and ``margin_mm`` from its edge) and the
    same ROIs measured at every iteration count.  The standard deviation of an ROI
    includes the anatomy inside it (adipose / gland texture), as in the seed; with
    ``reference`` (e.g. the noise-free simulation) that texture alone is reported too.

    The iteration counts are run incrementally (0 → 10 → 40 is 10 then 30 more
    iterations with the same per-slice noise sigma, identical to running each count
    from the start).

    Parameters
    ----------
    values : (n0, n1, n2) float
        CT numbers, not modified.
    breast : (n0, n1, n2) bool
    iterations : sequence of int
        Ascending or not; reported in the given order.
    n_rois, roi_px, margin_mm, seed
        See :func:`roi_positions` (``roi_px`` in pixels of the data).
    kappa, noise_sigma
        For :func:`denoise_pde`; ``noise_sigma`` default :func:`estimate_noise_sigma`
        over ``breast``.
    spacing_mm : (3,) float
    slice_axis : int
    reference : (n0, n1, n2) float, optional

    Returns
    -------
    dict
        ``iterations``, ``roi_std`` (per count: ``n_rois`` values), ``mean``, ``sd``
        (sample sd over the ROIs, ddof 1, as a "±"), ``relative`` (``mean`` over the
        mean at the first count, 0 by default), ``rois``, ``roi_px``, ``margin_mm``,
        ``seed``, ``noise_sigma_first_last``, and with ``reference``
        ``reference_roi_std`` / ``reference_mean`` / ``reference_sd`` (the reference's
        own ROI std: the texture alone) and ``residual_roi_std`` / ``residual_mean`` /
        ``residual_sd`` per count (std of the denoised minus the reference: the noise
        left plus what the diffusion took from the texture).
    """
    its = [int(n) for n in iterations]
    if not its or min(its) < 0:
        raise SegmentationError(f"iterations must be counts >= 0, got {iterations}")
    rois = roi_positions(
        breast,
        n_rois=n_rois,
        roi_px=roi_px,
        margin_mm=margin_mm,
        spacing_mm=spacing_mm,
        slice_axis=slice_axis,
        seed=seed,
    )
    if noise_sigma is None:
        noise_sigma = estimate_noise_sigma(values, breast, slice_axis=slice_axis)
    sig = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), (values.shape[slice_axis],))
    kw = dict(kappa=kappa, noise_sigma=sig, spacing_mm=spacing_mm, slice_axis=slice_axis)
    stds: dict[int, np.ndarray] = {}
    resid: dict[int, np.ndarray] = {}
    u = np.asarray(values)
    done = 0
    for n in sorted(set(its)):  # incremental: each count continues from the previous
        if n > done:
            u = denoise_pde(u, iterations=n - done, **kw)
            done = n
        stds[n] = roi_std(u, rois, roi_px, slice_axis=slice_axis)
        if reference is not None:
            resid[n] = _roi_residual_std(u, reference, rois, roi_px, slice_axis)
    del u
    mean = [float(stds[n].mean()) for n in its]
    out = {
        "iterations": its,
        "roi_std": [[float(a) for a in stds[n]] for n in its],
        "mean": mean,
        "sd": [float(np.std(stds[n], ddof=1)) if len(rois) > 1 else 0.0 for n in its],
        "relative": [m / mean[0] if mean[0] > 0 else float("nan") for m in mean],
        "rois": rois,
        "roi_px": int(roi_px),
        "margin_mm": float(margin_mm),
        "seed": seed if isinstance(seed, (int, np.integer)) or seed is None else repr(seed),
        "noise_sigma_first_last": [float(sig[0]), float(sig[-1])],
    }
    if reference is not None:
        ref = roi_std(reference, rois, roi_px, slice_axis=slice_axis)
        out["reference_roi_std"] = [float(a) for a in ref]
        out["reference_mean"] = float(ref.mean())
        out["reference_sd"] = float(np.std(ref, ddof=1)) if len(rois) > 1 else 0.0
        out["residual_roi_std"] = [[float(a) for a in resid[n]] for n in its]
        out["residual_mean"] = [float(resid[n].mean()) for n in its]
        out["residual_sd"] = [
            float(np.std(resid[n], ddof=1)) if len(rois) > 1 else 0.0 for n in its
        ]
    return out


def _roi_residual_std(u, reference, rois, roi_px, slice_axis) -> np.ndarray:
    """Standard deviation of ``u − reference`` in each ROI (the noise left, anatomy removed)."""
    a = _last(u, slice_axis)
    b = _last(reference, slice_axis)
    r = int(roi_px)
    out = []
    for q in rois:
        win = (slice(q["i0"], q["i0"] + r), slice(q["j0"], q["j0"] + r), q["slice"])
        out.append(float(np.std(np.asarray(a[win], np.float64) - np.asarray(b[win], np.float64))))
    return np.array(out)


# --------------------------------------------------------------------------- 2. masks


def breast_mask(
    values: np.ndarray,
    *,
    prethreshold: float = 8000.0,
    opening_px: float = 20.0,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
) -> tuple[np.ndarray, float]:
    """The breast volume mask: pre-threshold, Otsu, fill, disk opening, largest body.

    Seed: values below 8000 are set to zero, the rest opened with a disk of
    radius 20 and thresholded with ``graythresh`` (Otsu).  Our order: values
    below ``prethreshold`` are background; Otsu's threshold of the remaining
    values separates air from tissue (on the HU + 10000 scale of
    :mod:`phantomgen.subject.ctsim` air is at 9000, so the pre-threshold removes only
    values below air, e.g. a reconstruction's zero-filled corners); the binary
    mask is filled per slice, opened per slice with the disk (radius
    ``opening_px`` seed pixels, scaled), reduced to its largest 3D connected
    component and filled again.  The opening removes slices thinner than the
    disk (the nipple tip) and anything thin outside the breast.

    Parameters
    ----------
    values : (n0, n1, n2) float
    prethreshold : float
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
    ValueError
        No value at or above ``prethreshold``, a constant volume, or no breast left.
    """
    v = np.asarray(values)
    cand = v >= prethreshold
    n_c = int(cand.sum())
    if n_c == 0:
        raise SegmentationError(
            f"no voxel is at or above the breast pre-threshold {prethreshold:g} "
            f"(values span {float(v.min()):g}..{float(v.max()):g}); pass a lower "
            f"breast_prethreshold, or check the CT number scale (phantomgen expects HU + 10000)"
        )
    sample = v[cand]
    sample = sample[:: max(1, sample.size // 4_000_000)]
    if float(sample.max()) - float(sample.min()) <= 0:
        raise SegmentationError(
            f"the CT volume is constant above the pre-threshold (all {float(sample[0]):g}); "
            f"there is no air/tissue contrast to find a breast in"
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
            f"{opening_px:g} seed pixels; the breast is smaller than the opening disk, "
            f"or the volume holds no breast: pass a smaller breast_opening_px"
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


def _plane_axes(slice_axis: int) -> list[int]:
    return [a for a in range(3) if a != slice_axis]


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


def _disk_any(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """``disk_sum(mask, radius_px) > 0.5`` (the dilation by the in-plane disk) by
    integer cumulative sums; ``mask`` (n0, n1, k) bool, slice axis last."""
    rows = _disk_rows(radius_px)
    m = max(abs(du) for du, _ in rows)
    n0, n1, _ = mask.shape
    p = np.pad(np.asarray(mask, dtype=bool), ((m, m), (m + 1, m), (0, 0)), mode="edge")
    p[:, 0, :] = False  # the leading zero of the cumulative sum
    c = np.cumsum(p, axis=1, dtype=np.int32)
    acc = np.zeros(mask.shape, dtype=np.int32)
    for du, w in rows:  # the disk's rows
        rs = slice(m + du, m + du + n0)
        acc += c[rs, m + 1 + w : m + 1 + w + n1, :]
        acc -= c[rs, m - w : m - w + n1, :]
    return acc > 0


def _depth_3d(
    mask_last: np.ndarray,
    spacing_last,
    chest_wall_first: bool = True,
    max_mm: float | None = None,
    chunk: int = 48,
) -> np.ndarray:
    """3D distance (mm, float32) of each mask voxel to the air, the chest-wall face not counting.

    ``mask_last`` has the slice axis last with the chest wall at index 0; the
    mask is continued behind it (its first slice repeated) as :mod:`phantomgen.subject.synth`
    does for the truth's skin.

    ``max_mm`` None: the exact transform (``distance_transform_edt`` of the whole
    volume; memory about 60 bytes per voxel).  With ``max_mm``: distances up to
    ``max_mm`` exactly; a deeper voxel gets a value above ``max_mm`` (the distance to
    the nearest air voxel inside its window box) or ``+inf`` (every use compares the
    depth with a few mm, so nothing changes):
    the separable squared distance with windows of ``max_mm`` -- along the slice
    axis the nearest air slice, then along axis 1 and axis 0 the minimum of
    ``g + (Δ h)²`` over the window -- computed in float32 inside the mask's bounding
    box (plus one air voxel), in chunks of ``chunk`` rows of axis 0 with a halo of the
    axis-0 window.  A voxel whose nearest air voxel
    is within ``max_mm`` has it inside all three windows, so its minimum is the
    exact squared distance; at spacings that are binary fractions (0.25, 0.5 mm)
    every term and sum is exact, and the float32 square root equals the rounded
    float64 one, so the values equal the full transform's.
    """
    nb = 8
    ext = np.concatenate([np.repeat(mask_last[:, :, :1], nb, axis=2), mask_last], axis=2)
    ext = np.pad(ext, ((1, 1), (1, 1), (0, 1)))
    if max_mm is None:
        d = ndimage.distance_transform_edt(ext, sampling=spacing_last)
        return d[1:-1, 1:-1, nb:-1].astype(np.float32)
    h = [float(x) for x in spacing_last]
    kw = [int(math.floor(float(max_mm) / x + 1e-9)) for x in h]
    c2 = [[np.float32((d * x) ** 2) for d in range(k + 1)] for k, x in zip(kw, h, strict=True)]
    out = np.zeros(mask_last.shape, dtype=np.float32)
    if not mask_last.any():
        return out
    # the mask's bounding box plus one air voxel each side (a farther air voxel is never
    # nearer than the box's air face): voxels outside it are air, depth 0
    box = []
    for ax in range(3):
        hit = np.flatnonzero(ext.any(axis=tuple(a for a in range(3) if a != ax)))
        box.append((max(int(hit[0]) - 1, 0), min(int(hit[-1]) + 2, ext.shape[ax])))
    ext = ext[box[0][0] : box[0][1], box[1][0] : box[1][1], box[2][0] : box[2][1]]
    # the box in output coordinates (ext is out shifted by 1, 1, nb)
    ob = [(box[0][0] - 1, box[0][1] - 1), (box[1][0] - 1, box[1][1] - 1)]
    ob.append((box[2][0] - nb, box[2][1] - nb))
    n0 = ext.shape[0]
    inf = np.float32(np.inf)
    for a in range(0, n0, chunk):  # output rows a..b-1 of the box, in bounded chunks
        b = min(a + chunk, n0)
        lo, hi = max(a - kw[0], 0), min(b + kw[0], n0)
        e = ext[lo:hi]
        # along the slice axis: squared distance to the nearest air voxel in the window
        g = np.where(e, inf, np.float32(0))
        air = ~e
        for d in range(1, kw[2] + 1):
            c = c2[2][d]
            gv = g[:, :, :-d]
            np.copyto(gv, c, where=air[:, :, d:] & (gv > c))
            gv = g[:, :, d:]
            np.copyto(gv, c, where=air[:, :, :-d] & (gv > c))
        del air
        # along axis 1
        f = g.copy()
        tmp = np.empty_like(g)
        for d in range(1, kw[1] + 1):
            c = c2[1][d]
            np.add(g[:, d:], c, out=tmp[:, :-d])
            np.minimum(f[:, :-d], tmp[:, :-d], out=f[:, :-d])
            np.add(g[:, :-d], c, out=tmp[:, d:])
            np.minimum(f[:, d:], tmp[:, d:], out=f[:, d:])
        del g, tmp
        # along axis 0, for the output rows only
        o = a - lo
        q = f[o : o + (b - a)].copy()
        for d in range(1, kw[0] + 1):
            c = c2[0][d]
            t1 = min(b - a, hi - lo - o - d)  # rows with a neighbour d below
            if t1 > 0:
                np.minimum(q[:t1], f[o + d : o + d + t1] + c, out=q[:t1])
            t0 = max(0, d - o)  # rows with a neighbour d above
            if t0 < b - a:
                np.minimum(q[t0:], f[o - d + t0 : o - d + (b - a)] + c, out=q[t0:])
        del f
        np.sqrt(q, out=q)
        # the box rows / columns / slices that are voxels of the output
        r0, r1 = max(ob[0][0] + a, 0), min(ob[0][0] + b, out.shape[0])
        c0, c1 = max(ob[1][0], 0), min(ob[1][1], out.shape[1])
        k0, k1 = max(ob[2][0], 0), min(ob[2][1], out.shape[2])
        if r1 > r0 and c1 > c0 and k1 > k0:
            out[r0:r1, c0:c1, k0:k1] = q[
                r0 - ob[0][0] - a : r1 - ob[0][0] - a,
                c0 - ob[1][0] : c1 - ob[1][0],
                k0 - ob[2][0] : k1 - ob[2][0],
            ]
    return out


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


# --------------------------------------------------------------------------- 3. scatter


def scatter_correction(
    values: np.ndarray,
    breast: np.ndarray,
    *,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    bin_px: float = 1.0,
    margin_px: float = 8.0,
    degree: int = 2,
    quantile: float = 0.0,
    robust_iterations: int = 3,
    depth_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Post-reconstruction scatter (cupping) correction.

    Seed: the centre of each slice is defined, the minimum value at each radius is
    an estimate of the adipose signal, a second-degree polynomial is fitted per
    slice, the polynomial values are averaged over all slices and the resulting
    circularly symmetric profile is subtracted from every slice.  Our choices:
    the centre is the slice's breast-mask centroid; radii are in mm, binned by
    ``bin_px`` seed pixels; samples within ``margin_px`` seed pixels of the breast
    edge (skin, blur) are skipped; the per-slice fits are least squares weighted
    by the ring's pixel count; each slice's fit is evaluated up to its own
    largest sampled radius, the values are averaged over the slices that reach
    each radius and a final polynomial is fitted to that average (so it also
    covers the edge); we subtract ``p(r) − p(0)`` (the seed's constant term is
    the adipose level it keeps), on breast voxels only.

    Parameters
    ----------
    values : (n0, n1, n2) float
    breast : (n0, n1, n2) bool
    spacing_mm : (3,) float
    slice_axis : int
    bin_px, margin_px : float
        Seed pixels.
    degree : int
    quantile : float
        Ring statistic: 0 is the seed's minimum; ``q > 0`` the ``q`` quantile
        (ours: the minimum of a ring drops with the ring's pixel count, about
        ``σ sqrt(2 ln n)``, which tilts the fit; a low quantile does not).
    robust_iterations : int
        Ours: the per-slice fits are refitted this many times without the rings
        more than 2 MADs above the fit (rings of a dense centre hold no adipose,
        their statistic is FGT; the fit follows the lower envelope).  0: plain
        least squares.
    depth_mm : (n0, n1, n2) float, optional
        Distance of each breast voxel to the air (for the margin); default the
        in-plane distance to the mask edge.

    Returns
    -------
    corrected : (n0, n1, n2) float32
    info : dict
        ``coeffs_mm`` (highest power first, r in mm) of the subtracted profile
        (constant included), ``slice_coeffs`` per slice (None where unfitted),
        ``radius_mm`` / ``profile`` of the averaged signal.
    """
    sp_all = np.asarray(spacing_mm, dtype=np.float64)
    sp = tuple(sp_all[_plane_axes(slice_axis)])
    v = _last(values, slice_axis)
    b = _last(breast, slice_axis)
    n0, n1, ns = v.shape
    r, cu, cv = _radius_map(b, sp)
    seed_pix = math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    bin_mm = bin_px * seed_pix
    edge_d = _inplane_edt(b, sp) if depth_mm is None else _last(depth_mm, slice_axis)
    ok = b & (edge_d > margin_px * seed_pix)
    nb = int(np.ceil(float(r[ok].max()) / bin_mm)) + 1 if ok.any() else 1
    keys = (_slice_index(v.shape)[ok] * nb + (r[ok] / bin_mm).astype(np.int64)).astype(np.int64)
    uniq, mins, counts = group_quantile(keys, v[ok], quantile)
    s_of = uniq // nb
    r_of = (uniq % nb + 0.5) * bin_mm
    # per-slice weighted least squares, all slices at once (normal equations)
    pw = np.arange(degree + 1)
    a = r_of[:, None] ** pw[None, :]
    nbins = np.bincount(s_of, minlength=ns)
    fitted = nbins > degree + 2
    coef = np.full((ns, degree + 1), np.nan)
    wts = counts.astype(np.float64)
    for _ in range(robust_iterations + 1):  # lower-envelope reweighting
        ata = np.zeros((ns, degree + 1, degree + 1))
        aty = np.zeros((ns, degree + 1))
        np.add.at(ata, s_of, wts[:, None, None] * a[:, :, None] * a[:, None, :])
        np.add.at(aty, s_of, wts[:, None] * a * mins[:, None])
        ok_s = fitted & (np.linalg.det(ata) > 0)
        if not ok_s.any():
            break
        coef[ok_s] = np.linalg.solve(ata[ok_s], aty[ok_s][:, :, None])[:, :, 0]
        res = mins - np.einsum("ij,ij->i", a, np.nan_to_num(coef[s_of]))
        _, mad, _ = group_quantile(s_of, np.abs(res), 0.5)
        scale = np.zeros(ns)
        scale[np.unique(s_of)] = 1.4826 * mad
        wts = counts * (res <= 2.0 * scale[s_of] + 1e-9)
    fitted &= np.isfinite(coef).all(axis=1)
    rmax = np.zeros(ns)
    np.maximum.at(rmax, s_of, r_of)
    info = {"centre_mm": [[float(a_), float(b_)] for a_, b_ in zip(cu, cv, strict=True)]}
    if not fitted.any():
        info.update(coeffs_mm=None, slice_coeffs=[None] * ns, radius_mm=[], profile=[])
        return np.moveaxis(v.astype(np.float32), 2, slice_axis).copy(), info
    rg = (np.arange(nb) + 0.5) * bin_mm
    cover = fitted[:, None] & (rg[None, :] <= rmax[:, None])
    vals = np.where(cover, np.nan_to_num(coef) @ (rg[None, :] ** pw[:, None]), 0.0)
    n_cover = cover.sum(axis=0)
    keep = n_cover > 0
    prof = vals[:, keep].sum(axis=0) / n_cover[keep]
    final = np.polyfit(rg[keep], prof, degree, w=np.sqrt(n_cover[keep]))
    out = _subtract_profile(v, b, r, final)
    info.update(
        coeffs_mm=[float(c) for c in final],
        slice_coeffs=[
            [float(c) for c in row[::-1]] if f else None
            for row, f in zip(coef, fitted, strict=True)
        ],
        radius_mm=[float(x) for x in rg[keep]],
        profile=[float(x) for x in prof],
    )
    return np.moveaxis(out, 2, slice_axis), info


def group_quantile(keys: np.ndarray, x: np.ndarray, q: float):
    """The ``q`` quantile of ``x`` in each group of equal ``keys`` (lower order statistic).

    ``q = 0`` is the minimum.  One stable sort by (key, value).

    Returns
    -------
    uniq : (g,) int64 group keys, ascending
    value : (g,) float64
    count : (g,) int64
    """
    keys = np.asarray(keys, dtype=np.int64)
    x = np.asarray(x, dtype=np.float64)
    if q <= 0:
        uniq, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
        mins = np.full(uniq.size, np.inf)
        np.minimum.at(mins, inv, x) if x.size < 200_000 else None
        if x.size >= 200_000:
            mins = np.asarray(
                ndimage.minimum(x, labels=inv + 1, index=np.arange(1, uniq.size + 1)),
                dtype=np.float64,
            )
        return uniq, mins, counts
    order = np.lexsort((x, keys))
    ks = keys[order]
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[start, ks.size])
    pick = start + np.floor(q * (counts - 1)).astype(np.int64)
    return ks[start], x[order[pick]], counts


def _radius_map(
    breast_last: np.ndarray, spacing_plane
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-plane distance (mm, float32) of every pixel to its slice's breast-mask centroid.

    ``breast_last`` is (n0, n1, n_slices).  Returns ``r, cu, cv`` (centroids in mm
    along axes 0 and 1; 0 for a slice without breast).
    """
    n0, n1, _ = breast_last.shape
    cnt = breast_last.sum(axis=(0, 1)).astype(np.float64)
    u = spacing_plane[0] * np.arange(n0, dtype=np.float64)
    w_ = spacing_plane[1] * np.arange(n1, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        cu = np.einsum("ijk,i->k", breast_last, u, dtype=np.float64) / cnt
        cv = np.einsum("ijk,j->k", breast_last, w_, dtype=np.float64) / cnt
    cu = np.nan_to_num(cu)
    cv = np.nan_to_num(cv)
    du2 = (u[:, None, None] - cu[None, None, :]) ** 2
    dv2 = (w_[None, :, None] - cv[None, None, :]) ** 2
    r = np.empty(breast_last.shape, dtype=np.float32)
    for a in range(0, n0, 32):  # rows in chunks: no full-volume float64 temporary
        r[a : a + 32] = np.sqrt(du2[a : a + 32] + dv2).astype(np.float32)
    return r, cu, cv


def _subtract_profile(v: np.ndarray, b: np.ndarray, r: np.ndarray, coef) -> np.ndarray:
    """``where(b, v − (P(r) − P(0)), v)`` as float32, ``P`` the polynomial ``coef``
    (highest power first); in chunks of rows, the same operations per voxel."""
    out = np.empty(v.shape, dtype=np.float32)
    for a in range(0, v.shape[0], 32):  # rows in chunks: bounded float64 temporaries
        rows = slice(a, a + 32)
        corr = (np.polyval(coef, r[rows]) - coef[-1]).astype(np.float32)
        out[rows] = np.where(b[rows], v[rows] - corr, v[rows]).astype(np.float32)
    return out


def _lowest_peak(x: np.ndarray, smooth: float = 3.0, frac: float = 0.1) -> float:
    """The lowest local maximum of the 1-unit histogram of ``x`` (smoothed by a Gaussian of
    ``smooth`` units) that holds at least ``frac`` of the highest; the adipose peak."""
    x = np.asarray(x, dtype=np.float64)
    lo, hi = np.percentile(x, [0.05, 99.95])
    nb = int(np.ceil(hi - lo)) + 1
    h = np.bincount(np.clip(np.floor(x - lo).astype(np.int64), 0, nb - 1), minlength=nb)
    h = ndimage.gaussian_filter1d(h.astype(np.float64), smooth, mode="constant")
    pk = (h >= np.roll(h, 1)) & (h > np.roll(h, -1)) & (h >= frac * h.max())
    return float(lo + (int(np.argmax(pk)) if pk.any() else int(np.argmax(h))) + 0.5)


def _lower_sigma(dev: np.ndarray, s: np.ndarray, ns: int, floor: float = 1.0) -> np.ndarray:
    """Per-slice spread below the adipose level, ``sqrt(mean(dev² | dev < 0))`` (slice ``s``).

    Slices without such voxels take the nearest slice's value; at least ``floor``.
    """
    left = dev < 0
    nl = np.bincount(s[left], minlength=ns)
    ss = np.bincount(s[left], weights=dev[left] ** 2, minlength=ns)
    good = nl >= 20
    if not good.any():
        return np.full(ns, max(float(np.sqrt(np.mean(dev**2))) if dev.size else floor, floor))
    sig = np.sqrt(ss / np.maximum(nl, 1))
    idx = np.arange(ns)
    return np.maximum(np.interp(idx, idx[good], sig[good]), floor)


def adipose_cupping_fit(
    values: np.ndarray,
    breast: np.ndarray,
    *,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    exclude: np.ndarray | None = None,
    depth_mm: np.ndarray | None = None,
    margin_px: float = 8.0,
    degree: int = 2,
    rounds: int = 3,
    k_select: float = 2.0,
    bin_px: float = 4.0,
    init_quantile: float = 0.02,
    stride: int = 2,
    min_ring: int = 100,
) -> tuple[np.ndarray, dict]:
    """Cupping profile and adipose level fitted to the voxels classified adipose (ours).

    The seed's correction (:func:`scatter_correction`) fits the radial profile to the
    minimum of every ring; in a dense breast the central rings hold little adipose and
    their low statistic is gland, so the profile is wrong where it matters.  Here the
    profile is fitted, in rounds, only to voxels currently classified adipose, which
    exist in every ring once the slices are pooled (subcutaneous fat of the anterior,
    small slices lies at small radii; retromammary and subcutaneous fat at large ones):

    0. start: the ``init_quantile`` quantile of each ring of ``bin_px`` seed pixels,
       all slices pooled (the profile is common to all slices, as in the seed, which
       applies one averaged polynomial to every slice), a ``degree`` polynomial
       ``P(r)`` fitted weighted by ring counts with three lower-envelope reweightings
       (rings more than 2 MADs above the fit dropped);
    1. residuals ``e = v − P(r)``; their adipose mode ``m`` is the lowest peak of the
       pooled histogram (1-unit bins smoothed over 3 units, >= 10 % of the highest);
       the adipose noise of slice ``s`` is the spread below it,
       ``σ_s = sqrt(mean((e − m)² | e < m))``;
    2. adipose-classified: ``−4 σ_s < e − m < k_select σ_s`` (``k_select`` = 2: a
       strict cut, FGT stays out; the median of a normal cut at +2σ is off by 0.03σ);
    3. refit ``P`` to the median of the adipose-classified voxels of each pooled
       ring, weighted by their count (rings under ``min_ring`` voxels dropped);
       repeat 1–3 ``rounds`` times.

    The adipose level is the mode of the corrected adipose-classified voxels and
    ``σ_s`` (recomputed about it on the corrected volume) is the residual noise after
    denoising, from which :func:`threshold_signal` (``rule="adipose_fit"``) sets the
    threshold.  Only voxels of ``breast`` deeper than ``margin_px`` seed pixels
    (``depth_mm``) and not in ``exclude`` (the skin mask) are used, every
    ``stride``-th in each in-plane axis (the denoised noise is correlated anyway).
    We subtract ``P(r) − P(0)`` on breast voxels, as :func:`scatter_correction`.

    Returns
    -------
    corrected : (n0, n1, n2) float32
    info : dict
        ``coeffs_mm`` (highest power first, constant included), ``adipose_level``,
        ``adipose_sigma`` (per slice), ``rounds`` (per round: coefficients, mode,
        adipose voxel count), ``radius_mm`` / ``profile`` (ring medians of the last
        round), ``centre_mm``.
    """
    sp_all = np.asarray(spacing_mm, dtype=np.float64)
    sp = tuple(sp_all[_plane_axes(slice_axis)])
    v = _last(values, slice_axis)
    b = _last(breast, slice_axis)
    ns = v.shape[2]
    r, cu, cv = _radius_map(b, sp)
    seed_pix = math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    bin_mm = bin_px * seed_pix
    edge_d = _inplane_edt(b, sp) if depth_mm is None else _last(depth_mm, slice_axis)
    ok = b & (edge_d > margin_px * seed_pix)
    if exclude is not None:
        ok &= ~_last(exclude, slice_axis)
    st = max(1, int(stride))
    ok_s = ok[::st, ::st, :]
    x = v[::st, ::st, :][ok_s].astype(np.float64)
    rr = r[::st, ::st, :][ok_s].astype(np.float64)
    s = _slice_index(ok_s.shape)[ok_s]
    info: dict = {"centre_mm": [[float(a), float(c)] for a, c in zip(cu, cv, strict=True)]}
    if x.size < 10 * (degree + 1):
        info.update(coeffs_mm=None, adipose_level=None, adipose_sigma=None, rounds=[])
        return np.moveaxis(v.astype(np.float32), 2, slice_axis).copy(), info
    key = (rr / bin_mm).astype(np.int64)

    def fit(keys_, stat_, cnt_, robust):
        rc = (keys_ + 0.5) * bin_mm
        w = cnt_.astype(np.float64)
        c = np.polyfit(rc, stat_, degree, w=np.sqrt(w))
        for _ in range(3 if robust else 0):  # lower envelope: drop rings far above the fit
            res = stat_ - np.polyval(c, rc)
            mad = 1.4826 * np.median(np.abs(res)) + 1e-9
            keep = res <= 2.0 * mad
            if keep.sum() <= degree + 1:
                break
            c = np.polyfit(rc[keep], stat_[keep], degree, w=np.sqrt(w[keep]))
        return c

    uq, q0, n_q = group_quantile(key, x, init_quantile)
    coef = fit(uq, q0, n_q, robust=True)
    hist = [{"coeffs_mm": [float(c) for c in coef], "mode": None, "adipose_voxels": None}]
    med = uq_m = None
    for _ in range(int(rounds)):  # classify adipose, refit the profile to it
        e = x - np.polyval(coef, rr)
        m = _lowest_peak(e)
        sig = _lower_sigma(e - m, s, ns)
        sel = (e - m < k_select * sig[s]) & (e - m > -4.0 * sig[s])
        uq_m, med, n_m = group_quantile(key[sel], x[sel], 0.5)
        good = n_m >= min_ring
        if good.sum() <= degree + 1:
            break
        coef = fit(uq_m[good], med[good], n_m[good], robust=False)
        uq_m, med = uq_m[good], med[good]
        hist.append(
            {"coeffs_mm": [float(c) for c in coef], "mode": m, "adipose_voxels": int(sel.sum())}
        )
    # the adipose level and noise on the corrected values
    xc = x - (np.polyval(coef, rr) - coef[-1])
    e = xc - coef[-1]
    m = _lowest_peak(e)
    sig = _lower_sigma(e - m, s, ns)
    sel = (e - m < k_select * sig[s]) & (e - m > -4.0 * sig[s])
    level = coef[-1] + _lowest_peak(e[sel]) if sel.sum() > 100 else coef[-1] + m
    sig = _lower_sigma(xc - level, s, ns)
    out = _subtract_profile(v, b, r, coef)
    info.update(
        coeffs_mm=[float(c) for c in coef],
        adipose_level=float(level),
        adipose_sigma=[float(a) for a in sig],
        rounds=hist,
        radius_mm=[] if uq_m is None else [float((k + 0.5) * bin_mm) for k in uq_m],
        profile=[] if med is None else [float(a) for a in med],
    )
    return np.moveaxis(out, 2, slice_axis), info


# --------------------------------------------------------------------------- 4. histogram


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    return ndimage.uniform_filter1d(np.asarray(x, dtype=np.float64), size=max(1, n), mode="nearest")


def threshold_signal(
    values: np.ndarray,
    region: np.ndarray,
    *,
    slice_axis: int = 2,
    rule: str = "isodata",
    k_sigma: float = 2.0,
    moving_average: int = 7,
    degree: int = 2,
    keep_first: int = 60,
    min_voxels: int = 50,
    tol: float = 0.01,
    max_iter: int = 200,
    adipose_level: float | None = None,
    adipose_sigma=None,
    fraction: float = 0.125,
    glandular_quantile: float = 0.995,
) -> dict:
    """Per-slice threshold of the iterative histogram classifier (the seed's Figure 6).

    Seed (after Packard and Boone): per slice, the centre of the histogram is set
    between its left and right edges, the means of the values left and right of
    the centre become the new bounds, and the centre is recomputed until it no
    longer changes -- the intermeans (isodata) iteration, ``rule="isodata"``,
    computed for all slices at once.  ``rule="adipose_mode"`` (ours): the adipose
    peak of the slice's histogram (the lowest local maximum, of at least 10 % of
    the highest, of a 1-unit histogram smoothed over 3 units; capped at the
    breast-wide adipose peak plus one sigma, because in dense slices adipose
    forms no peak of its own) plus ``k_sigma`` times the spread of the values below it (the residual
    noise), a threshold tied to the adipose level rather than to the balance of
    tissue.  ``rule="adipose_fit"`` (ours, default of :class:`SegmentParams`): the
    adipose level ``A`` found by :func:`adipose_cupping_fit` plus the larger of
    ``k_sigma σ_s`` (``adipose_sigma``, the slice's residual noise below ``A``) and
    ``fraction (G − A)``, with the glandular level ``G`` the ``glandular_quantile``
    quantile of the region's values: a voxel is FGT when it is at least
    ``fraction`` glandular (0.125: halfway to the seed's lowest class, FGT25) and
    clear of the noise.  Any raw signal is then smoothed as the seed does: a
    ``moving_average``-point moving average, a ``degree`` polynomial fitted to it,
    and the first ``keep_first`` slices from the chest wall (index 0) keep the
    moving average, the rest take the fit.

    Parameters
    ----------
    values : (n0, n1, n2) float
    region : (n0, n1, n2) bool
        Voxels whose histogram is used (the breast mask less the skin mask).
    slice_axis : int
    rule : {"isodata", "adipose_mode", "adipose_fit"}
    k_sigma : float
    adipose_level : float
        Required for ``"adipose_fit"``.
    adipose_sigma : float or (n_slices,) array, optional
        For ``"adipose_fit"``; default the spread of the values below
        ``adipose_level`` in each slice.
    fraction, glandular_quantile : float
        For ``"adipose_fit"``.
    moving_average, degree, keep_first : int
        Slice counts already scaled to the data.
    min_voxels : int
        Slices with fewer region voxels, or under 2 % of the largest slice's, have no
        raw value (interpolated from their neighbours, left out of the fit).

    Returns
    -------
    dict
        ``raw``, ``smoothed`` (moving average), ``fit``, ``applied``: (n_slices,)
        float lists (NaN-free), ``valid``: (n_slices,) bool list, ``rule``.
    """
    v = _last(values, slice_axis)
    m = _last(region, slice_axis)
    ns = v.shape[2]
    s = np.broadcast_to(np.arange(ns)[None, None, :], v.shape)[m]
    x = v[m].astype(np.float64)
    n = np.bincount(s, minlength=ns).astype(np.float64)
    valid = n >= max(min_voxels, 0.02 * n.max())
    if not valid.any():
        raise SegmentationError(
            "no slice has enough breast voxels for the histogram classifier "
            f"(need {min_voxels}); the breast mask is empty or tiny"
        )
    if rule == "isodata":
        lo, hi = _group_extremes(s, x, ns)
        c = np.where(valid, 0.5 * (lo + hi), 0.0)
        for _ in range(max_iter):  # the seed's iteration, all slices at once
            below = x <= c[s]
            nl = np.bincount(s[below], minlength=ns)
            sl = np.bincount(s[below], weights=x[below], minlength=ns)
            sr = np.bincount(s, weights=x, minlength=ns) - sl
            nr = n - nl
            with np.errstate(invalid="ignore", divide="ignore"):
                ml = np.where(nl > 0, sl / np.maximum(nl, 1), c)
                mr = np.where(nr > 0, sr / np.maximum(nr, 1), c)
            c_new = np.where(valid, 0.5 * (ml + mr), 0.0)
            done = np.max(np.abs(c_new - c)) < tol
            c = c_new
            if done:
                break
        raw = c
    elif rule == "adipose_mode":
        lo, hi = np.percentile(x[:: max(1, x.size // 2_000_000)], [0.05, 99.95])
        nbin = int(np.ceil(hi - lo)) + 1
        bi = np.clip(np.floor(x - lo).astype(np.int64), 0, nbin - 1)
        hist = np.bincount(s * nbin + bi, minlength=ns * nbin).reshape(ns, nbin).astype(float)
        hist = ndimage.gaussian_filter1d(hist, 3.0, axis=1, mode="constant")
        # the lowest local maximum holding >= 10 % of the slice's highest: the adipose
        # peak, also where FGT outnumbers adipose (dense breasts)
        peak = (hist >= np.roll(hist, 1, axis=1)) & (hist > np.roll(hist, -1, axis=1))
        peak &= hist >= 0.1 * hist.max(axis=1, keepdims=True)
        peak[:, 0] = peak[:, 0] | ~peak.any(axis=1)
        mode = lo + np.argmax(peak, axis=1) + 0.5
        # the breast-wide adipose peak caps each slice's: in a dense slice the adipose
        # voxels form no peak of their own (they sit on the FGT's lower flank)
        hg = ndimage.gaussian_filter1d(hist.sum(axis=0), 3.0, mode="constant")
        pg = (hg >= np.roll(hg, 1)) & (hg > np.roll(hg, -1)) & (hg >= 0.1 * hg.max())
        mode_g = lo + (int(np.argmax(pg)) if pg.any() else int(np.argmax(hg))) + 0.5
        below = x < mode_g
        sig_g = math.sqrt(float(np.mean((x[below] - mode_g) ** 2))) if below.any() else 0.0
        mode = np.minimum(mode, mode_g + sig_g)
        dev = x - mode[s]
        left = dev < 0
        nl = np.bincount(s[left], minlength=ns)
        ss = np.bincount(s[left], weights=dev[left] ** 2, minlength=ns)
        sig = np.sqrt(ss / np.maximum(nl, 1))
        raw = mode + k_sigma * sig
    elif rule == "adipose_fit":
        if adipose_level is None:
            raise SegmentationError(
                "rule 'adipose_fit' needs adipose_level (see adipose_cupping_fit)"
            )
        a_lev = float(adipose_level)
        if adipose_sigma is None:
            sig = _lower_sigma(x - a_lev, s, ns)
        else:
            sig = np.broadcast_to(np.asarray(adipose_sigma, dtype=np.float64), (ns,))
        g_lev = float(np.quantile(x[:: max(1, x.size // 4_000_000)], glandular_quantile))
        raw = a_lev + np.maximum(k_sigma * sig, fraction * max(g_lev - a_lev, 0.0))
    else:
        raise SegmentationError(f"rule must be one of {_RULES}, got {rule!r}")
    idx = np.arange(ns)
    raw_f = np.interp(idx, idx[valid], raw[valid])
    ma = _moving_average(raw_f, moving_average)
    nv = int(valid.sum())
    deg = min(degree, max(nv - 1, 0))
    fit = np.polyval(np.polyfit(idx[valid], ma[valid], deg), idx)
    applied = fit.copy()
    k = min(int(keep_first), ns)
    applied[:k] = ma[:k]
    out = {
        "rule": rule,
        "raw": [float(a) for a in raw_f],
        "smoothed": [float(a) for a in ma],
        "fit": [float(a) for a in fit],
        "applied": [float(a) for a in applied],
        "valid": [bool(a) for a in valid],
    }
    if rule == "adipose_fit":
        out.update(adipose_level=a_lev, glandular_level=g_lev, sigma=[float(a) for a in sig])
    return out


def _group_extremes(s, x, ns):
    """Per-slice minimum and maximum of ``x`` grouped by slice index ``s``; (ns,) each."""
    lo = np.zeros(ns)
    hi = np.zeros(ns)
    present = np.unique(s)
    lo[present] = ndimage.minimum(x, labels=s + 1, index=present + 1)
    hi[present] = ndimage.maximum(x, labels=s + 1, index=present + 1)
    return lo, hi


def classify_slices(values, region, threshold, *, slice_axis: int = 2) -> np.ndarray:
    """``region & (values > threshold[slice])``: the non-adipose voxels (FGT and skin), bool."""
    v = _last(values, slice_axis)
    m = _last(region, slice_axis)
    t = np.asarray(threshold, dtype=np.float32)[None, None, :]
    return np.moveaxis(m & (v > t), 2, slice_axis)


# --------------------------------------------------------------------------- 5. skin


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


# --------------------------------------------------------------------------- 6. morphology


def remove_small_islands(mask: np.ndarray, min_px: float = 5.0, *, slice_axis: int = 2):
    """Drop 8-connected groups of fewer than ``min_px`` pixels in each slice (``bwareaopen``)."""
    m = _last(mask, slice_axis)
    lab, n = ndimage.label(m, structure=_inplane_structure(2))
    if n == 0:
        return np.array(mask, dtype=bool, copy=True)
    size = np.bincount(lab[lab > 0], minlength=n + 1)  # island pixels only: fast
    keep = size >= min_px
    keep[0] = False
    return np.moveaxis(keep[lab], 2, slice_axis)


# neighbour order around a pixel, clockwise from the top-left
_RING = [(-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1)]


def _bridge_lut() -> np.ndarray:
    """(256,) bool: does a pixel with this 8-neighbour pattern join >= 2 separate groups?

    Bit ``k`` of the index is ``_RING[k]``.  Two set neighbours are in one group if
    they are 8-adjacent to each other (without the centre).
    """
    lut = np.zeros(256, dtype=bool)
    adj = [[max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1 for b in _RING] for a in _RING]
    for code in range(256):
        on = [k for k in range(8) if code >> k & 1]
        seen, groups = set(), 0
        for k in on:
            if k in seen:
                continue
            groups += 1
            stack = [k]
            while stack:
                a = stack.pop()
                if a in seen:
                    continue
                seen.add(a)
                stack.extend(b for b in on if adj[a][b] and b not in seen)
        lut[code] = groups >= 2
    return lut


_BRIDGE = _bridge_lut()


def _ring_code(m: np.ndarray) -> np.ndarray:
    """(n0, n1, n2) uint8 code of the 8 in-plane neighbours (slice axis last, zero outside)."""
    p = np.pad(np.asarray(m, dtype=bool), ((1, 1), (1, 1), (0, 0))).view(np.uint8)
    n0, n1 = m.shape[:2]
    code = np.zeros(m.shape, dtype=np.uint8)
    tmp = np.empty(m.shape, dtype=np.uint8)
    for k, (di, dj) in enumerate(_RING):  # the 8 neighbours, one bit each
        np.left_shift(p[1 + di : 1 + di + n0, 1 + dj : 1 + dj + n1, :], k, out=tmp)
        code |= tmp
    return code


def bridge(mask: np.ndarray, *, slice_axis: int = 2) -> np.ndarray:
    """MATLAB ``bwmorph(bw, 'bridge')`` per slice: set 0 pixels whose set neighbours form
    two or more groups not connected to each other (a one-pixel gap between islands)."""
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    out = m | _BRIDGE[_ring_code(m)]
    return np.moveaxis(out, 2, slice_axis)


def fill_isolated(mask: np.ndarray, *, slice_axis: int = 2) -> np.ndarray:
    """MATLAB ``bwmorph(bw, 'fill')`` per slice: set 0 pixels whose 4 neighbours are all 1."""
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    p = np.pad(m, ((1, 1), (1, 1), (0, 0)))
    four = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return np.moveaxis(m | four, 2, slice_axis)


def _bridge_reference(m2d: np.ndarray) -> np.ndarray:
    """Slow reference for :func:`bridge` on one 2D slice (tests only)."""
    n0, n1 = m2d.shape
    out = m2d.copy()
    for i in range(n0):
        for j in range(n1):
            if m2d[i, j]:
                continue
            on = []
            for di, dj in _RING:
                ii, jj = i + di, j + dj
                if 0 <= ii < n0 and 0 <= jj < n1 and m2d[ii, jj]:
                    on.append((di, dj))
            # groups among the set neighbours, 8-adjacency without the centre
            groups, seen = 0, set()
            for a in on:
                if a in seen:
                    continue
                groups += 1
                stack = [a]
                while stack:
                    c = stack.pop()
                    if c in seen:
                        continue
                    seen.add(c)
                    stack += [
                        b
                        for b in on
                        if b not in seen and max(abs(b[0] - c[0]), abs(b[1] - c[1])) == 1
                    ]
            out[i, j] = groups >= 2
    return out


# --------------------------------------------------------------------------- 7. connection


def island_shapes(
    labels_last: np.ndarray, n: int, spacing_plane=(1.0, 1.0), *, only: np.ndarray | None = None
) -> dict:
    """Area, centroid, eccentricity and orientation of in-plane islands (``regionprops``).

    Second moments per label by ``bincount`` (pixel units, MATLAB's ``+ 1/12`` per
    axis for the pixel's own extent).  ``eccentricity = sqrt(1 − λ₂/λ₁)``,
    ``major = 4 sqrt(λ₁)``, ``direction`` the unit major axis in (axis 0, axis 1)
    pixel coordinates.  Arrays of length ``n + 1`` (index 0 is the background).
    ``only`` ((n + 1,) bool): measure these labels only (the same sums, in the same
    order, as for all); the others' entries are those of an empty label.
    """
    if only is None:
        idx = np.flatnonzero(labels_last)
    else:
        keep = np.asarray(only, dtype=bool).copy()
        keep[0] = False
        idx = np.flatnonzero(keep[labels_last])
    lab = labels_last.reshape(-1)[idx]
    i, j, k = np.unravel_index(idx, labels_last.shape)
    cnt = np.bincount(lab, minlength=n + 1).astype(np.float64)
    c = np.maximum(cnt, 1)
    mi = np.bincount(lab, i, n + 1) / c
    mj = np.bincount(lab, j, n + 1) / c
    di = i - mi[lab]
    dj = j - mj[lab]
    cii = np.bincount(lab, di * di, n + 1) / c + 1 / 12
    cjj = np.bincount(lab, dj * dj, n + 1) / c + 1 / 12
    cij = np.bincount(lab, di * dj, n + 1) / c
    slc = np.zeros(n + 1, dtype=np.int64)
    slc[lab] = k
    tr = cii + cjj
    disc = np.sqrt((cii - cjj) ** 2 + 4 * cij**2)
    l1 = 0.5 * (tr + disc)
    l2 = 0.5 * (tr - disc)
    ecc = np.sqrt(np.clip(1 - l2 / np.maximum(l1, 1e-12), 0, 1))
    ang = 0.5 * np.arctan2(2 * cij, cii - cjj)
    return {
        "area": cnt,
        "centroid": np.stack([mi, mj], axis=1),
        "slice": slc,
        "eccentricity": ecc,
        "major": 4 * np.sqrt(l1),
        "direction": np.stack([np.cos(ang), np.sin(ang)], axis=1),
    }


def ellipsoidal_connection(
    mask: np.ndarray,
    *,
    eccentricity: float = 0.85,
    max_area_px: float = 50.0,
    line_px: float = 20.0,
    slice_axis: int = 2,
    return_info: bool = False,
):
    """Join small elongated islands to the next island along their orientation.

    Seed: an island with eccentricity above 0.85 and area under 50 pixels is a
    candidate; if another group of pixels lies within 20 pixels along its
    orientation the line between them becomes FGT (``imclose`` with a line of 20
    at that angle).  Ours, vectorised over all candidates of all slices: from each
    end of the candidate's major axis a ray of ``line_px`` pixels is cast outward
    along the major axis (sampled every half pixel from one pixel inside the end
    of the equivalent ellipse, ``major / 2`` from the centroid); if it meets a
    pixel of another island, the ray's pixels up to it are set.  Parameters in pixels of
    the data (already scaled).

    Returns
    -------
    (n0, n1, n2) bool, and with ``return_info`` a dict (candidates, joined).
    """
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    lab, n = ndimage.label(m, structure=_inplane_structure(2))
    out = m.copy()
    info = {"candidates": 0, "joined": 0}
    if n == 0:
        res = np.moveaxis(out, 2, slice_axis)
        return (res, info) if return_info else res
    area = np.bincount(lab[lab > 0], minlength=n + 1)  # island pixels only: fast
    small = (area < max_area_px) & (area > 0)
    small[0] = False
    sh = island_shapes(lab, n, only=small)  # moments of the small islands only
    cand = np.flatnonzero(small & (sh["eccentricity"] > eccentricity))
    info["candidates"] = int(cand.size)
    if cand.size:
        d = sh["direction"][cand]  # (c, 2)
        half = 0.5 * sh["major"][cand]
        t = np.arange(-2, int(2 * line_px) + 1) * 0.5  # (t,) from 1 px inside the end, pixels
        joined = 0
        for sign in (1.0, -1.0):  # the two ends of each candidate
            dd = sign * d
            dist = half[:, None] + t[None, :]
            pi = sh["centroid"][cand, 0][:, None] + dd[:, 0:1] * dist
            pj = sh["centroid"][cand, 1][:, None] + dd[:, 1:2] * dist
            ii = np.rint(pi).astype(np.int64)
            jj = np.rint(pj).astype(np.int64)
            inside = (ii >= 0) & (ii < m.shape[0]) & (jj >= 0) & (jj < m.shape[1])
            kk = np.broadcast_to(sh["slice"][cand][:, None], ii.shape)
            hit_lab = np.where(
                inside, lab[np.clip(ii, 0, m.shape[0] - 1), np.clip(jj, 0, m.shape[1] - 1), kk], 0
            )
            other = (hit_lab > 0) & (hit_lab != cand[:, None])
            has = other.any(axis=1)
            first = np.argmax(other, axis=1)
            sel = has[:, None] & (np.arange(t.size)[None, :] < first[:, None]) & inside
            out[ii[sel], jj[sel], kk[sel]] = True
            joined += int(has.sum())
        info["joined"] = joined
    res = np.moveaxis(out, 2, slice_axis)
    return (res, info) if return_info else res


def _line_offsets(angle_deg: float, max_steps: int) -> np.ndarray:
    """(max_steps, 2) integer in-plane offsets of a digital line, one pixel per step
    along its dominant axis (angle from axis 1 towards axis 0)."""
    a = math.radians(angle_deg)
    d = np.array([math.sin(a), math.cos(a)])
    d = d / np.abs(d).max()
    s = np.arange(1, max_steps + 1)[:, None]
    return np.rint(s * d[None, :]).astype(np.int64)


def _shifted(a: np.ndarray, di: int, dj: int, fill=0) -> np.ndarray:
    """``out[i, j] = a[i + di, j + dj]`` (slice axis last), ``fill`` outside."""
    out = np.full_like(a, fill)
    n0, n1 = a.shape[:2]
    si = slice(max(0, -di), min(n0, n0 - di))
    sj = slice(max(0, -dj), min(n1, n1 - dj))
    ti = slice(max(0, di), min(n0, n0 + di))
    tj = slice(max(0, dj), min(n1, n1 + dj))
    out[si, sj] = a[ti, tj]
    return out


def ladder_fill(
    mask: np.ndarray,
    *,
    max_ladder_px: int = 5,
    angles_deg=LADDER_ANGLES_DEG,
    distinct: bool = True,
    slice_axis: int = 2,
    return_info: bool = False,
    chunk: int = 16,
):
    """Targeted region growing: fill short "ladders" between islands.

    Seed: the distance map (``bwdist``) of each slice is searched at 10° steps from
    −85° to 85° for ladder patterns such as ``[1 2 3 2 1]``, a run of background
    pixels whose distance to the tissue rises and falls again -- a short gap with
    tissue at both ends -- up to 5 pixels long; the run becomes FGT.  Ours finds
    the same runs directly: for each direction the first tissue pixel forward and
    backward within ``max_ladder_px`` steps (shifted label images, one pass per
    step), and a background pixel is filled when both exist, the gap
    ``steps_forward + steps_backward − 1`` is at most ``max_ladder_px`` and, with
    ``distinct`` (the seed's "joined together separated islands"), the two ends
    belong to different islands of the slice.

    Computed ``chunk`` slices at a time, only for the background pixels with tissue
    in the ``(2M + 1)²`` box around them (the others cannot be reached): the label
    image is padded by ``M`` zeros and each step's label gathered at the candidates'
    flat indices plus the step's offset.

    Returns
    -------
    (n0, n1, n2) bool, and with ``return_info`` ``{"filled": count}``.
    """
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    out = m.copy()
    M = int(max_ladder_px)
    if M < 1 or not m.any():
        res = np.moveaxis(out, 2, slice_axis)
        return (res, {"filled": 0}) if return_info else res
    # work inside the bounding box of the tissue (plus the ladder reach)
    nz = np.nonzero(m.any(axis=2))
    i0, i1 = max(nz[0].min() - M, 0), min(nz[0].max() + M + 1, m.shape[0])
    j0, j1 = max(nz[1].min() - M, 0), min(nz[1].max() + M + 1, m.shape[1])
    ks = np.flatnonzero(m.any(axis=(0, 1)))
    offs = [_line_offsets(ang, M) for ang in angles_deg]
    filled = 0
    for c0 in range(int(ks.min()), int(ks.max()) + 1, max(1, int(chunk))):  # slice chunks
        c1 = min(c0 + int(chunk), int(ks.max()) + 1)
        sub = np.ascontiguousarray(m[i0:i1, j0:j1, c0:c1])
        if not sub.any():
            continue
        lab, _ = ndimage.label(sub, structure=_inplane_structure(2))
        ci, cj, ck = np.nonzero(_ladder_candidates(sub, M))
        if ci.size == 0:
            continue
        lp = np.pad(lab, ((M, M), (M, M), (0, 0)))  # 0 outside: no tissue there
        del lab
        flat = lp.reshape(-1)
        st0, st1 = lp.shape[1] * lp.shape[2], lp.shape[2]
        base = ((ci + M) * lp.shape[1] + (cj + M)) * lp.shape[2] + ck
        fill = np.zeros(base.size, dtype=bool)
        for off in offs:  # 18 directions
            step_off = [int(off[s, 0]) * st0 + int(off[s, 1]) * st1 for s in range(M)]
            # forward: the first island pixel within M steps (the still searching shrink)
            f1 = np.zeros(base.size, dtype=lp.dtype)
            s1 = np.zeros(base.size, dtype=np.int16)
            ids = np.arange(base.size)
            pos = base
            for s in range(M):  # steps along the ladder
                got = flat[pos + step_off[s]]
                hit = got > 0
                f1[ids[hit]] = got[hit]
                s1[ids[hit]] = s + 1
                miss = ~hit
                ids, pos = ids[miss], pos[miss]
            # backward, only from a forward hit and within the remaining length
            ids = np.flatnonzero(s1)
            pos = base[ids]
            left = (M + 1 - s1[ids]).astype(np.int16)  # backward steps allowed
            for s in range(M):
                got = flat[pos - step_off[s]]
                hit = got > 0
                if distinct:
                    ok = hit & (got != f1[ids])
                else:
                    ok = hit
                fill[ids[ok]] = True
                go = ~hit & (left > s + 1)
                ids, pos, left = ids[go], pos[go], left[go]
        del lp, flat
        out[i0 + ci[fill], j0 + cj[fill], c0 + ck[fill]] = True
        filled += int(fill.sum())
    res = np.moveaxis(out, 2, slice_axis)
    return (res, {"filled": filled}) if return_info else res


def _ladder_candidates(sub: np.ndarray, M: int) -> np.ndarray:
    """Background pixels that a ladder of at most ``M`` steps can reach (a superset).

    Every direction of :data:`LADDER_ANGLES_DEG` steps at most ``M`` pixels along
    each axis and its two ends lie on opposite sides of the pixel: for |angle| <= 45°
    one end in columns ``j+1..j+M`` and the other in ``j−M..j−1`` (rows within
    ``M``), for |angle| >= 45° likewise in rows.  So a fillable pixel has tissue in
    both the left and right boxes or in both the upper and lower ones.
    """
    t = sub.view(np.uint8)
    out = np.zeros(sub.shape, dtype=bool)
    for ax in (0, 1):  # the side boxes along axis 1 (rows within M), then along axis 0
        band = ndimage.maximum_filter1d(t, 2 * M + 1, axis=ax, mode="constant")
        side = 1 - ax  # the axis along which the two boxes lie
        pad = [(0, 0)] * 3
        pad[side] = (M + 1, M)
        c = np.cumsum(np.pad(band, pad), axis=side, dtype=np.int32)
        n = sub.shape[side]

        def seg(a, b, side=side, c=c, n=n):  # sum over positions j + a .. j + b - 1
            idx = [slice(None)] * 3
            idx[side] = slice(M + 1 + b - 1, M + 1 + b - 1 + n)
            hi = c[tuple(idx)]
            idx[side] = slice(M + a, M + a + n)
            return hi - c[tuple(idx)]

        out |= (seg(1, M + 1) > 0) & (seg(-M, 0) > 0)
        del band, c
    return out & ~sub


def _ladder_reference(m2d: np.ndarray, max_ladder_px: int, angles_deg, distinct=True):
    """Slow reference for :func:`ladder_fill` on one 2D slice (tests only)."""
    lab, _ = ndimage.label(m2d, structure=np.ones((3, 3)))
    n0, n1 = m2d.shape
    out = m2d.copy()
    for i in range(n0):
        for j in range(n1):
            if m2d[i, j]:
                continue
            for ang in angles_deg:
                off = _line_offsets(ang, max_ladder_px)
                ends = []
                for sign in (1, -1):
                    hit = None
                    for s in range(max_ladder_px):
                        ii, jj = i + sign * off[s, 0], j + sign * off[s, 1]
                        if 0 <= ii < n0 and 0 <= jj < n1 and lab[ii, jj] > 0:
                            hit = (lab[ii, jj], s + 1)
                            break
                    ends.append(hit)
                if ends[0] and ends[1] and ends[0][1] + ends[1][1] - 1 <= max_ladder_px:
                    if not distinct or ends[0][0] != ends[1][0]:
                        out[i, j] = True
                        break
    return out


# --------------------------------------------------------------------------- 8. volumetric


def _plane_pass(m, *, island_px, do_bridge, ecc, area, line, ladder, slice_axis, info, tag):
    if island_px:
        m = remove_small_islands(m, island_px, slice_axis=slice_axis)
    if do_bridge:
        m = bridge(m, slice_axis=slice_axis)
    if area and line:
        m, inf = ellipsoidal_connection(
            m,
            eccentricity=ecc,
            max_area_px=area,
            line_px=line,
            slice_axis=slice_axis,
            return_info=True,
        )
        info[f"{tag}_ellipse"] = inf
    if ladder:
        m, inf = ladder_fill(m, max_ladder_px=ladder, slice_axis=slice_axis, return_info=True)
        info[f"{tag}_ladder"] = inf
    return m


def volumetric_pass(
    fgt: np.ndarray,
    *,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    max_area_px: float = 30.0,
    eccentricity: float = 0.85,
    line_px: float = 20.0,
    ladder_px: float = 3.0,
    island_px: float = 0.0,
    do_bridge: bool = True,
    return_info: bool = False,
):
    """The seed's volumetric processing: the 2D steps on the two other planes.

    Small holes of the axial (slice) planes are filled first (``bwmorph`` fill);
    then on the planes of constant ``a`` for each of the two other array axes
    ``a``: island removal (``island_px``, 0 skips it; ours: off by default),
    bridging, ellipsoidal connection (area 30, eccentricity 0.85, line 20) and
    targeted region growing (ladder 3).  Parameters in seed pixels, scaled by each
    plane's spacing; the seed's pixels in those planes are 0.25 x 0.5 mm.
    """
    sp = np.asarray(spacing_mm, dtype=np.float64)
    seed_sp = np.empty(3)
    seed_sp[slice_axis] = SEED_SPACING_MM[2]
    seed_sp[_plane_axes(slice_axis)] = SEED_SPACING_MM[:2]
    m = fill_isolated(fgt, slice_axis=slice_axis)
    info: dict = {}
    for ax in _plane_axes(slice_axis):  # the two other planes
        pl = _plane_axes(ax)
        spp, ssp = sp[pl], seed_sp[pl]
        # the planes' normal last, in a contiguous copy (a layout change only: every
        # step works on the plane's pixels in the same logical order)
        mt = np.ascontiguousarray(np.moveaxis(m, ax, 2))
        mt = _plane_pass(
            mt,
            island_px=scale_area(island_px, spp, ssp) if island_px else 0,
            do_bridge=do_bridge,
            ecc=eccentricity,
            area=scale_area(max_area_px, spp, ssp),
            line=scale_length(line_px, spp, ssp),
            ladder=int(round(scale_length(ladder_px, spp, ssp))),
            slice_axis=2,
            info=info,
            tag=f"axis{ax}",
        )
        m = np.ascontiguousarray(np.moveaxis(mt, 2, ax))
        del mt
    return (m, info) if return_info else m


# --------------------------------------------------------------------------- 9. FGT levels


def fgt_levels(
    values: np.ndarray,
    *,
    method: str = "quantile",
    segment_levels=(3, 3, 4, 5),
    adipose_level: float | None = None,
    glandular_level: float | None = None,
) -> tuple[np.ndarray, list[float]]:
    """Density differentiation: four segments of the FGT histogram -> labels.

    Seed: the histogram of the FGT pixels is divided into four segments; the
    first two are 25 % glandular, the third 75 %, the fourth 100 %.  The seed does
    not say how it divides; ``"quantile"`` (default) uses equal counts (quartile
    edges), ``"value"`` equal widths between the 0.5 and 99.5 percentiles, and
    ``"level"`` reads each voxel's glandular fraction ``g = (v − A) / (G − A)`` from the
    adipose and glandular levels ``A``, ``G`` (:func:`adipose_cupping_fit`,
    :func:`threshold_signal`) and takes the nearest class, edges at ``g = 0.5`` (25 | 75 %)
    and ``g = 0.875`` (75 | 100 %), so the class mix follows the data instead of a fixed
    50/25/25 % split.

    Parameters
    ----------
    values : (n,) float
        CT numbers of the FGT voxels.
    method : {"quantile", "value", "level"}
    segment_levels : (4,) int
    adipose_level, glandular_level : float, optional
        ``A`` and ``G``; required by ``"level"``.

    Returns
    -------
    labels : (n,) uint8
    edges : list of 3 floats (the inner segment edges)
    """
    x = np.asarray(values, dtype=np.float64)
    lv = np.asarray(segment_levels, dtype=np.uint8)
    if x.size == 0:
        return np.zeros(0, np.uint8), [float("nan")] * 3
    if method == "quantile":
        edges = np.quantile(x, [0.25, 0.5, 0.75])
    elif method == "value":
        lo, hi = np.percentile(x, [0.5, 99.5])
        edges = lo + (hi - lo) * np.array([0.25, 0.5, 0.75])
    elif method == "level":
        if adipose_level is None or glandular_level is None or not glandular_level > adipose_level:
            raise SegmentationError(
                "fgt_split 'level' needs adipose and glandular levels with G > A "
                f"(got A={adipose_level}, G={glandular_level}); use threshold_rule "
                "'adipose_fit' or fgt_split 'quantile'"
            )
        a, g = float(adipose_level), float(glandular_level)
        edges = a + (g - a) * np.array([0.5, 0.5, 0.875])
    else:
        raise SegmentationError(f"method must be 'quantile', 'value' or 'level', got {method!r}")
    seg = np.searchsorted(edges, x, side="right")
    return lv[seg], [float(e) for e in edges]


# --------------------------------------------------------------------------- evaluation


def truth_on_grid(truth: LabelVolume, shape, spacing_mm, origin_mm) -> np.ndarray:
    """Truth labels at the centres of another grid's voxels (nearest neighbour), uint8.

    A voxel centre outside the truth volume is air (0).
    """
    lab = np.asarray(truth.labels)
    idx = []
    inside = []
    for k in range(3):
        c = origin_mm[k] + spacing_mm[k] * np.arange(shape[k])
        i = np.floor((c - (truth.origin_mm[k] - 0.5 * truth.spacing_mm[k])) / truth.spacing_mm[k])
        i = i.astype(np.int64)
        inside.append((i >= 0) & (i < lab.shape[k]))
        idx.append(np.clip(i, 0, lab.shape[k] - 1))
    out = lab[np.ix_(*idx)].copy()
    out[~(inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :])] = 0
    return out


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice coefficient ``2|A∩B| / (|A| + |B|)`` of two boolean arrays (1 if both empty)."""
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    s = int(a.sum()) + int(b.sum())
    return 1.0 if s == 0 else 2.0 * int(np.count_nonzero(a & b)) / s


def evaluate(found: np.ndarray, truth: np.ndarray) -> dict:
    """Dice per class, for the breast and for FGT overall, and glandular fractions.

    Both (n0, n1, n2) uint8 on the same grid.  Glandular fraction as
    :func:`phantomgen.subject.synth.glandular_fraction` (weights 0.25 / 0.75 / 1 over the
    breast voxels).
    """
    from phantomgen.core.phantom import glandular_fraction

    f = np.asarray(found)
    t = np.asarray(truth)
    names = {1: "skin", 2: "adipose", 3: "fgt25", 4: "fgt75", 5: "fgt100"}
    out = {
        "dice": {
            "breast": dice(f >= 1, t >= 1),
            **{nm: dice(f == k, t == k) for k, nm in names.items()},
            "fgt": dice(f >= 3, t >= 3),
        },
        "glandular_fraction": {
            "true": glandular_fraction(t),
            "found": glandular_fraction(f),
        },
        "volume_fraction": {
            "fgt_true": float(np.count_nonzero(t >= 3) / max(np.count_nonzero(t >= 1), 1)),
            "fgt_found": float(np.count_nonzero(f >= 3) / max(np.count_nonzero(f >= 1), 1)),
            "breast_found_over_true": float(
                np.count_nonzero(f >= 1) / max(np.count_nonzero(t >= 1), 1)
            ),
        },
    }
    gf = out["glandular_fraction"]
    gf["difference_pp"] = 100.0 * (gf["found"] - gf["true"])
    return out


# --------------------------------------------------------------------------- pipeline


@dataclass(frozen=True)
class SegmentResult:
    """Output of :func:`segment_volume`.

    labels : LabelVolume
        The seed classes on the CT grid (slice axis last, chest wall first).
    phantom : SurfacePhantom or None
        Surfaces + labels + provenance (None when ``params.surfaces`` is False).
    record : dict
        The ``segmentation.json`` content.
    steps : dict or None
        With ``keep_steps``: intermediate volumes by step name.
    """

    labels: LabelVolume
    phantom: SurfacePhantom | None
    record: dict
    steps: dict | None = None


def _orient(ct, slice_axis: int):
    """Move the slice axis last: (values view, spacing, origin) in that order."""
    v = np.moveaxis(np.asarray(ct.values), slice_axis, 2)
    sp = list(np.asarray(ct.spacing_mm)[[a for a in range(3) if a != slice_axis] + [slice_axis]])
    org = list(np.asarray(ct.origin_mm)[[a for a in range(3) if a != slice_axis] + [slice_axis]])
    return v, tuple(float(s) for s in sp), tuple(float(o) for o in org)


def segment_volume(
    ct,
    params: SegmentParams | None = None,
    *,
    truth: LabelVolume | None = None,
    progress: Progress | None = None,
    slice_axis: int | None = None,
    keep_steps: bool = False,
    source: str | None = None,
) -> SegmentResult:
    """Segment a breast CT volume into the seed's classes (Table 1, in order).

    Parameters
    ----------
    ct : CTVolume
        CT numbers (HU + 10000 scale expected for the default thresholds).
        Not modified.
    params : SegmentParams, optional
    truth : LabelVolume, optional
        Known labels (a synthetic subject); resampled to the CT grid by nearest
        neighbour and compared (:func:`evaluate`).
    progress : callable(step_name, done, total), optional
        Called before each step (``done`` steps finished of ``total``) and once at
        the end.
    slice_axis : int, optional
        Overrides ``ct.metadata["slice_axis"]``.
    keep_steps : bool
        Keep intermediate volumes in ``SegmentResult.steps`` (memory: several
        copies of the volume).
    source : str, optional
        Recorded in the provenance (the CT file).

    Returns
    -------
    SegmentResult

    Raises
    ------
    ValueError
        No slice axis, no breast above the pre-threshold, a constant volume, no
        breast voxel left.
    """
    p = SegmentParams() if params is None else params
    if slice_axis is None:
        slice_axis = ct.metadata.get("slice_axis") if isinstance(ct.metadata, dict) else None
    if slice_axis is None or int(slice_axis) not in (0, 1, 2):
        raise SegmentationError(
            f"the CT volume names no slice axis (metadata['slice_axis'] = {slice_axis!r}); "
            f"pass slice_axis=0, 1 or 2: the array axis along which the scanner's slices "
            f"are stacked (0 for DICOM / ITK files, 2 for phantomgen.subject.ctsim volumes)"
        )
    slice_axis = int(slice_axis)
    v0, sp, org = _orient(ct, slice_axis)
    names = [
        "denoise",
        "breast_mask",
        "scatter_correction",
        "skin_mask",
        "histogram_classification",
        "skin_definition",
        "islands_bridge",
        "ellipsoidal_connection",
        "region_growing",
        "volumetric",
        "adipose_fgt_levels",
        "surfaces",
        "evaluation",
    ]
    total = len(names)
    timing: dict[str, float] = {}
    steps: dict = {} if keep_steps else None
    state = {"k": 0, "t": time.perf_counter()}

    def step(name):
        now = time.perf_counter()
        if state["k"] > 0:
            timing[names[state["k"] - 1]] = now - state["t"]
        state["t"] = now
        if progress is not None:
            progress(name, state["k"], total)
        state["k"] += 1

    f_plane = _plane_factor(sp[:2], SEED_SPACING_MM[:2])
    slice_ratio = SEED_SPACING_MM[2] / sp[2]
    seed_pix = math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    rec: dict = {
        "source": source,
        "software": {"phantomgen": __version__},
        "params": p.to_dict(),
        "input": {
            "shape": list(ct.shape),
            "spacing_mm": list(ct.spacing_mm),
            "origin_mm": list(ct.origin_mm),
            "slice_axis": slice_axis,
        },
        "scale": {"plane_factor": f_plane, "slice_ratio": slice_ratio},
    }

    # 1. noise reduction
    step("denoise")
    n_iter = int(round(p.denoise_iterations / f_plane**2))
    if p.denoise_iterations > 0 and n_iter == 0:
        n_iter = 1
    if float(np.ptp(v0)) == 0:
        raise SegmentationError(
            f"the CT volume is constant (all {float(v0.flat[0]):g}); nothing to segment"
        )
    rough, _ = breast_mask(
        v0, prethreshold=p.breast_prethreshold, opening_px=0, spacing_mm=sp, slice_axis=2
    )
    sigma = estimate_noise_sigma(v0, rough, slice_axis=2)
    v = denoise_pde(v0, iterations=n_iter, kappa=p.denoise_kappa, noise_sigma=sigma, spacing_mm=sp)
    rec["denoise"] = {
        "iterations": n_iter,
        "noise_sigma_first_last": [float(sigma[0]), float(sigma[-1])],
    }
    if keep_steps:
        steps["ct"] = v0
        steps["denoised"] = v

    # 2. breast mask (needed by the scatter correction's centres)
    step("breast_mask")
    breast, otsu = breast_mask(
        v,
        prethreshold=p.breast_prethreshold,
        opening_px=p.breast_opening_px,  # seed pixels, scaled inside
        spacing_mm=sp,
        slice_axis=2,
    )
    area = breast.sum(axis=(0, 1))
    flip = bool(area[-1] > area[0])
    if flip:  # chest wall first
        v0 = v0[:, :, ::-1]
        v = v[:, :, ::-1]
        breast = breast[:, :, ::-1]
        area = area[::-1]
    rec["orientation"] = {
        "slice_axis_moved_last": slice_axis != 2,
        "flipped_chest_wall_first": flip,
    }
    rec["breast_mask"] = {"otsu_threshold": otsu, "voxels": int(breast.sum())}
    depth = _depth_3d(breast, sp, max_mm=_depth_limit_mm(p))
    if keep_steps:
        steps["breast"] = breast

    # 3. scatter correction
    step("scatter_correction")
    if p.scatter and p.scatter_method == "adipose_fit":
        vc, sc_info = adipose_cupping_fit(
            v,
            breast,
            spacing_mm=sp,
            slice_axis=2,
            depth_mm=depth,
            margin_px=p.scatter_margin_px,
            rounds=p.scatter_rounds,
        )
    elif p.scatter:
        vc, sc_info = scatter_correction(
            v,
            breast,
            spacing_mm=sp,
            slice_axis=2,
            margin_px=p.scatter_margin_px,
            quantile=p.scatter_quantile,
            depth_mm=depth,
        )
    else:
        vc, sc_info = v, {"coeffs_mm": None}
    if p.threshold_rule == "adipose_fit" and sc_info.get("adipose_level") is None:
        # no fitted profile: the adipose level and noise of the values as they are
        _, lv_info = adipose_cupping_fit(
            vc,
            breast,
            spacing_mm=sp,
            slice_axis=2,
            depth_mm=depth,
            margin_px=p.scatter_margin_px,
            degree=0,
            rounds=p.scatter_rounds,
        )
        sc_info = {**sc_info, **{k: lv_info[k] for k in ("adipose_level", "adipose_sigma")}}
    rec["scatter_correction"] = {
        "method": p.scatter_method if p.scatter else None,
        "coeffs_mm": sc_info.get("coeffs_mm"),
        "radius_mm": sc_info.get("radius_mm"),
        "profile": sc_info.get("profile"),
        "adipose_level": sc_info.get("adipose_level"),
        "rounds": sc_info.get("rounds"),
    }
    if keep_steps:
        steps["corrected"] = vc
        steps["scatter_info"] = sc_info
    del v  # the denoised volume is not needed after the correction (vc may be it)

    # 4. skin mask
    step("skin_mask")
    skin_m = skin_mask(
        vc,
        breast,
        radius_px=p.skin_std_radius_px,
        threshold=p.skin_std_threshold,
        dilation_px=p.skin_dilation_px,
        depth_mm=depth,
        spacing_mm=sp,
        slice_axis=2,
    )
    if keep_steps:
        steps["skin_mask"] = skin_m

    # 5. histogram classification
    step("histogram_classification")
    sig = threshold_signal(
        vc,
        breast & ~skin_m,
        slice_axis=2,
        rule=p.threshold_rule,
        k_sigma=p.threshold_k,
        moving_average=_odd(p.moving_average * slice_ratio),
        degree=p.poly_degree,
        keep_first=int(round(p.keep_first * slice_ratio)),
        adipose_level=sc_info.get("adipose_level"),
        adipose_sigma=sc_info.get("adipose_sigma"),
        fraction=p.threshold_fraction,
        glandular_quantile=p.glandular_quantile,
    )
    x_mm = org[2] + sp[2] * np.arange(vc.shape[2])
    sig["slice_position_mm"] = [float(a) for a in (x_mm[::-1] if flip else x_mm)]
    rec["threshold_signal"] = sig
    dense = classify_slices(vc, breast, np.asarray(sig["applied"]), slice_axis=2)
    if keep_steps:
        steps["dense"] = dense

    # 6. skin definition and removal
    step("skin_definition")
    skin, fgt = define_skin(dense, skin_m, breast, depth, rim_mm=p.skin_rim_px * seed_pix)
    del dense
    if keep_steps:
        steps["fgt_initial"] = fgt

    # 7. islands and bridging
    step("islands_bridge")
    changes: dict = {"initial": int(np.count_nonzero(fgt))}
    before = fgt
    fgt = remove_small_islands(fgt, scale_area(p.island_min_px, sp[:2]), slice_axis=2)
    changes["islands"] = _changed(before, fgt)
    if keep_steps:
        steps["fgt_no_islands"] = fgt
    if p.bridge:
        before = fgt
        fgt = bridge(fgt, slice_axis=2)
        changes["bridge"] = _changed(before, fgt)
    if keep_steps:
        steps["fgt_islands"] = fgt

    inside = breast & ~skin  # FGT stays in the breast, out of the skin
    # 8. ellipsoidal connection
    step("ellipsoidal_connection")
    info_ec = {"candidates": 0, "joined": 0}
    before = fgt
    if p.ellipse_connection:
        fgt, info_ec = ellipsoidal_connection(
            fgt,
            eccentricity=p.ellipse_eccentricity,
            max_area_px=scale_area(p.ellipse_max_area_px, sp[:2]),
            line_px=scale_length(p.ellipse_line_px, sp[:2]),
            slice_axis=2,
            return_info=True,
        )
    fgt = fgt & inside  # a new array: `before` and the kept steps stay as they were
    changes["ellipsoidal_connection"] = _changed(before, fgt)
    rec["ellipsoidal_connection"] = info_ec
    if keep_steps:
        steps["fgt_ellipse"] = fgt

    # 9. targeted region growing
    step("region_growing")
    info_rg = {"filled": 0}
    before = fgt
    if p.region_growing:
        fgt, info_rg = ladder_fill(
            fgt,
            max_ladder_px=int(round(scale_length(p.ladder_max_px, sp[:2]))),
            slice_axis=2,
            return_info=True,
        )
    fgt = fgt & inside  # a new array: `before` and the kept steps stay as they were
    changes["region_growing"] = _changed(before, fgt)
    rec["region_growing"] = info_rg
    if keep_steps:
        steps["fgt_ladder"] = fgt

    # 10. volumetric processing
    step("volumetric")
    info_vol: dict = {}
    before = fgt
    if p.volumetric:
        fgt, info_vol = volumetric_pass(
            fgt,
            spacing_mm=sp,
            slice_axis=2,
            max_area_px=p.volumetric_max_area_px,
            eccentricity=p.volumetric_eccentricity,
            line_px=p.ellipse_line_px,
            ladder_px=p.volumetric_ladder_px,
            island_px=p.island_min_px if p.volumetric_islands else 0.0,
            do_bridge=p.bridge,
            return_info=True,
        )
    fgt = fgt & inside  # a new array: `before` and the kept steps stay as they were
    changes["volumetric"] = _changed(before, fgt)
    changes["final"] = int(np.count_nonzero(fgt))
    del before, inside
    rec["volumetric"] = info_vol
    rec["fgt_changes"] = changes
    if keep_steps:
        steps["fgt_volumetric"] = fgt

    # 11. adipose and FGT levels
    step("adipose_fgt_levels")
    labels = np.zeros(vc.shape, dtype=np.uint8)
    labels[breast] = 2
    labels[skin] = 1
    lv, edges = fgt_levels(
        vc[fgt],
        method=p.fgt_split,
        segment_levels=p.fgt_segment_levels,
        adipose_level=sig.get("adipose_level"),
        glandular_level=sig.get("glandular_level"),
    )
    labels[fgt] = lv
    rec["fgt_levels"] = {"method": p.fgt_split, "edges": edges}
    counts = np.bincount(labels.reshape(-1), minlength=6)
    vox = float(np.prod(sp))
    from phantomgen.core.phantom import glandular_fraction

    rec["result"] = {
        "label_counts": {str(k): int(c) for k, c in enumerate(counts)},
        "breast_volume_ml": float(counts[1:].sum() * vox / 1e3),
        "glandular_fraction": glandular_fraction(labels),
    }
    origin_out = (org[0], org[1], org[2])
    label_vol = LabelVolume(labels, sp, origin_out)
    del vc

    # 12. surfaces
    step("surfaces")
    phantom = None
    surf_info = None
    if p.surfaces:
        phantom, surf_info = _surfaces(label_vol, p, rec)
    rec["surfaces"] = surf_info

    # 13. evaluation against truth
    step("evaluation")
    if truth is not None:
        if slice_axis != 2 or flip:
            raise SegmentationError(
                "truth comparison needs a CT in the phantom frame (slice axis 2, chest wall "
                "at the first slice), as phantomgen.subject.ctsim writes it"
            )
        t_grid = truth_on_grid(truth, labels.shape, sp, origin_out)
        ev = evaluate(labels, t_grid)
        from phantomgen.core.phantom import glandular_fraction as _gf

        ev["glandular_fraction"]["true_on_truth_grid"] = _gf(truth.labels)
        ev["truth_resampling"] = "nearest neighbour onto the CT grid"
        rec["evaluation"] = ev
    else:
        rec["evaluation"] = None
    step("done")
    rec["timing_s"] = timing
    rec["timing_s"]["total"] = float(sum(timing.values()))
    if phantom is not None:
        phantom = SurfacePhantom(phantom.surfaces, label_vol, _provenance(rec))
    return SegmentResult(label_vol, phantom, rec, steps)


def _depth_limit_mm(p: SegmentParams) -> float:
    """The largest depth below the surface that any step compares with (mm): the skin
    band of :func:`skin_mask`, the scatter fits' margin, the partial-volume rim."""
    seed_pix = math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    px = max(p.skin_std_radius_px + p.skin_dilation_px, p.scatter_margin_px, p.skin_rim_px)
    return float(px * seed_pix)


def _changed(before: np.ndarray, after: np.ndarray) -> dict:
    """Voxels a step set (``added``) and cleared (``removed``) in a boolean mask."""
    return {
        "added": int(np.count_nonzero(after & ~before)),
        "removed": int(np.count_nonzero(before & ~after)),
    }


def _provenance(rec: dict) -> dict:
    keep = ("source", "software", "params", "input", "scale", "result")
    return {"source_kind": "phantomgen.subject.segment", **{k: rec.get(k) for k in keep}}


def _surfaces(label_vol: LabelVolume, p: SegmentParams, rec: dict):
    """Nested surfaces of the segmented labels (resampled for meshing) -> phantom, info."""
    from phantomgen.subject.surfaces import surfaces_from_labels

    sp = np.asarray(label_vol.spacing_mm)
    stride = [max(1, int(round(p.surface_voxel_mm / h))) for h in sp]
    lab = label_vol.labels[:: stride[0], :: stride[1], :: stride[2]]
    sp2 = tuple(float(h * s) for h, s in zip(sp, stride, strict=True))
    org2 = tuple(
        float(o + 0.5 * (s - 1) * h)
        for o, h, s in zip(label_vol.origin_mm, sp, stride, strict=True)
    )
    mesh_vol = LabelVolume(np.ascontiguousarray(lab), sp2, org2)
    surfaces, info = surfaces_from_labels(mesh_vol, return_info=True)
    info = {"mesh_grid_spacing_mm": list(sp2), "stride": stride, **info}
    if p.subdivision_iterations > 0:
        surfaces, sub_ok = _loop_subdivide(surfaces, p.subdivision_iterations)
        info["subdivided"] = sub_ok
    return SurfacePhantom(tuple(surfaces), label_vol, {}), info


def _loop_subdivide(surfaces, iterations: int):
    """Loop subdivision of every surface; kept only if all stay valid and nested."""
    import trimesh

    from phantomgen.core.phantom import Surface
    from phantomgen.subject.surfaces import _check_all

    new = []
    for s in surfaces:
        v, f = np.asarray(s.vertices), np.asarray(s.faces)
        for _ in range(iterations):
            v, f = trimesh.remesh.subdivide_loop(v, f)
        new.append(Surface(s.name, v, f, s.material, s.parent))
    if _check_all(new):
        return list(surfaces), False
    return new, True


def _read_truth(truth) -> LabelVolume | None:
    if truth is None or isinstance(truth, LabelVolume):
        return truth
    from phantomgen.core.folder import read_phantom
    from phantomgen.core.phantom import PhantomFormatError

    ph = read_phantom(truth, validate=False)
    if ph.label_volume is None:
        raise PhantomFormatError(f"{truth}: the truth phantom has no label volume")
    return ph.label_volume


def segment_file(
    ct_path,
    out_folder,
    *,
    truth=None,
    progress: Progress | None = None,
    **params,
) -> dict:
    """Segment a CT file and write the subject folder (for ``phantomgen segment``).

    Parameters
    ----------
    ct_path : str or Path
        Anything :func:`phantomgen.subject.ctvolume.read_ct` reads.
    out_folder : str or Path
        Written with :func:`phantomgen.core.folder.write_phantom` (labels, surfaces,
        provenance) plus ``segmentation.json`` (atomic).
    truth : str, Path or LabelVolume, optional
        A phantom folder with a label volume (e.g. the ``phantomgen synth`` subject
        the CT was simulated from), for Dice and glandular fractions.
    progress : callable(step_name, done, total), optional
    **params
        :class:`SegmentParams` fields, plus ``slice_axis``.

    Returns
    -------
    dict
        The ``segmentation.json`` record.
    """
    from phantomgen.core.atomic import atomic_write_json
    from phantomgen.core.folder import write_phantom
    from phantomgen.subject.ctvolume import read_ct

    slice_axis = params.pop("slice_axis", None)
    unknown = set(params) - {f.name for f in dataclasses.fields(SegmentParams)}
    if unknown:
        raise SegmentationError(
            f"unknown segmentation parameter(s) {sorted(unknown)}; known: "
            f"{[f.name for f in dataclasses.fields(SegmentParams)]}"
        )
    p = SegmentParams(**params)
    ct = read_ct(ct_path)
    res = segment_volume(
        ct,
        p,
        truth=_read_truth(truth),
        progress=progress,
        slice_axis=slice_axis,
        source=str(ct_path),
    )
    out = Path(out_folder)
    rec = dict(res.record)
    rec["ct_metadata"] = {k: ct.metadata[k] for k in ("source", "seed") if k in ct.metadata}
    if truth is not None and not isinstance(truth, LabelVolume):
        rec["truth"] = str(truth)
    if res.phantom is not None:
        write_phantom(res.phantom, out)
    else:
        write_phantom(SurfacePhantom((), res.labels, _provenance(rec)), out)
    atomic_write_json(out / "segmentation.json", rec)
    return rec
