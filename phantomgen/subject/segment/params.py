"""The seed's parameters, the scale rule that carries them to other voxel sizes, and the error.

Seed parameters are pixel counts at the seed's spacing, :data:`SEED_SPACING_MM` (250 µm in
plane, 500 µm slices).  On other data a length of ``n`` seed pixels in a plane becomes
``n / f`` pixels, an area ``n / f²``, with ``f = sqrt((h_u / s_u)(h_v / s_v))`` the plane's
mean ratio of our pixel to the seed's (:func:`scale_length`, :func:`scale_area`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from phantomgen.core.errors import PhantomgenError


class SegmentationError(PhantomgenError):
    """A segmentation input or parameter that cannot be used."""


#: The seed's voxel size (mm) in our slice-last order: 250 µm in plane, 500 µm slices.
SEED_SPACING_MM: tuple[float, float, float] = (0.25, 0.25, 0.5)


#: The seed's ladder directions: 10° steps from -85° to 85°.
LADDER_ANGLES_DEG: tuple[float, ...] = tuple(float(a) for a in range(-85, 86, 10))


#: Threshold rules of :func:`threshold_signal`.
_RULES = ("isodata", "adipose_mode", "adipose_fit")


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
    """``n`` rounded to an odd count >= 1 (a centred moving-average window)."""
    k = max(1, int(round(n)))
    return k if k % 2 else k + 1


@dataclass(frozen=True)
class SegmentParams:
    """Parameters of :func:`segment_volume`; pixel counts at the seed's spacing.

    Lengths and areas are in pixels of :data:`SEED_SPACING_MM` and scaled to the data
    (:mod:`phantomgen.subject.segment`, "Scale rule").  Defaults are the seed's values
    except where marked (ours).

    Parameters
    ----------
    denoise_iterations : int
        Partial-diffusion iterations on the volume.  Seed: 40 on the projections
        (10 recommended by Xia et al.); ours: 10, because on the volume the 3D
        diffusion is stronger per iteration and 40 blurs away thin gland
        (measured, ``docs/segmentation.md``).
    denoise_kappa : float
        Edge threshold of the conductance in units of the local noise sigma (ours).
    breast_prethreshold : float or None
        Values below it are background before Otsu (seed: 8000, below the air of its
        scale).  None (ours, default): ``air − 0.5 (adipose − air)`` from the CT's
        histogram (:func:`~phantomgen.subject.segment.levels.estimate_levels`), the
        same role on any intensity scale; a number is a CT number on the CT's scale.
    breast_opening_px : float
        Radius of the disk opening the breast mask (seed: 20).
    scatter : bool
        Apply a scatter (cupping) correction.
    scatter_method : {"adipose_field", "adipose_fit", "seed"}
        ``"adipose_field"`` (ours, default): :func:`adipose_field_fit`, a smooth
        additive field (a polynomial in the in-plane coordinates varying slowly along
        the slices) fitted robustly to the voxels classified adipose -- any radial
        centre (the scanner's axis or the breast's), any smooth profile;
        ``"adipose_fit"`` (ours, the earlier default): :func:`adipose_cupping_fit`, one
        radial profile about each slice's breast centroid fitted to the voxels
        classified adipose in ``scatter_rounds`` rounds; ``"seed"``:
        :func:`scatter_correction`, the seed's ring statistic per slice.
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
    scatter_plane_degree, scatter_slice_degree : int
        ``scatter_method="adipose_field"``: total degree of the field's polynomial in
        the two in-plane coordinates (4) and degree of its variation along the slices
        (1: the cupping changes slowly from the chest wall to the nipple; 2 lets the
        field swing inside a dense gland where no adipose constrains it, measured) (see
        :func:`adipose_field_fit`).
    scatter_field_rounds : int
        Classify / refit rounds of :func:`adipose_field_fit` (4).
    glandular_method : {"mode", "quantile"}
        How ``G`` is found: ``"mode"`` (ours, default) the glandular mode of the
        corrected interior histogram (:func:`glandular_level`; out of the skin mask
        and deeper than its band), the ``glandular_quantile`` quantile when there is
        none (recorded under ``fallbacks``); ``"quantile"``: that quantile of the
        breast less the skin mask (the earlier rule).
    skin_method : {"profile", "texture"}
        How the skin is labelled (ours: ``"profile"``, default): the breast voxels
        shallower than the skin/tissue boundary of the CT's own depth profile (the
        median value against the depth below the air, fitted with a blurred
        air/skin/tissue slab, :func:`~phantomgen.subject.segment.skin.skin_from_profile`);
        when that fit fails it falls back to ``"texture"`` (recorded), the seed's rule:
        the classifier's non-adipose voxels inside the local-std skin mask, plus the
        ``skin_rim_px`` rim.
    skin_profile_bin_mm : float
        Depth bins of the profile (0.1 mm).
    skin_profile_max_mm : float
        Deepest voxels read for the profile (5 mm: a skin of up to about 3.5 mm and the
        tissue below it); the depth map is exact down to it.
    skin_profile_min_contrast : float
        Skin-over-tissue contrast the profile must show, in units of the CT's
        air-to-adipose difference (0.03, about 25 HU; skin is 100-200 HU above
        adipose).
    """

    denoise_iterations: int = 10
    denoise_kappa: float = 2.0
    breast_prethreshold: float | None = None
    breast_opening_px: float = 20.0
    scatter: bool = True
    scatter_method: str = "adipose_field"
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
    scatter_plane_degree: int = 4
    scatter_slice_degree: int = 1
    scatter_field_rounds: int = 4
    glandular_method: str = "mode"
    skin_method: str = "profile"
    skin_profile_bin_mm: float = 0.1
    skin_profile_max_mm: float = 5.0
    skin_profile_min_contrast: float = 0.03

    def __post_init__(self):
        if self.threshold_rule not in _RULES:
            raise SegmentationError(
                f"SegmentParams.threshold_rule must be one of {_RULES}, got {self.threshold_rule!r}"
            )
        if self.scatter_method not in ("adipose_field", "adipose_fit", "seed"):
            raise SegmentationError(
                "SegmentParams.scatter_method must be 'adipose_field', 'adipose_fit' or "
                "'seed', got "
                f"{self.scatter_method!r}"
            )
        if self.skin_method not in ("profile", "texture"):
            raise SegmentationError(
                "SegmentParams.skin_method must be 'profile' or 'texture', got "
                f"{self.skin_method!r}"
            )
        if not (self.skin_profile_bin_mm > 0 and self.skin_profile_max_mm > 1.0):
            raise SegmentationError(
                "SegmentParams.skin_profile_bin_mm must be > 0 and skin_profile_max_mm > 1 mm, "
                f"got {self.skin_profile_bin_mm}, {self.skin_profile_max_mm}"
            )
        if self.fgt_split not in ("quantile", "value", "level"):
            raise SegmentationError(
                "SegmentParams.fgt_split must be 'quantile', 'value' or 'level', got "
                f"{self.fgt_split!r}"
            )
        if int(self.denoise_iterations) < 0:
            raise SegmentationError(
                f"SegmentParams.denoise_iterations must be >= 0, got {self.denoise_iterations}"
            )
        lv = tuple(int(v) for v in self.fgt_segment_levels)
        if len(lv) != 4 or not all(3 <= v <= 5 for v in lv):
            raise SegmentationError(
                f"SegmentParams.fgt_segment_levels must be 4 labels in 3..5, got {lv}"
            )
        object.__setattr__(self, "fgt_segment_levels", lv)
        if self.breast_prethreshold is not None:
            if not math.isfinite(float(self.breast_prethreshold)):
                raise SegmentationError(
                    "SegmentParams.breast_prethreshold must be a finite CT number or None "
                    f"(from the histogram), got {self.breast_prethreshold}"
                )
            object.__setattr__(self, "breast_prethreshold", float(self.breast_prethreshold))
        for name in ("breast_opening_px", "skin_std_radius_px", "ladder_max_px"):
            if not getattr(self, name) >= 0:
                raise SegmentationError(
                    f"SegmentParams.{name} must be >= 0, got {getattr(self, name)}"
                )

    def to_dict(self) -> dict:
        """The fields by name (the ``params`` of ``segmentation.json``)."""
        return dataclasses.asdict(self)
