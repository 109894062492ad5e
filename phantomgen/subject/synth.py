"""Synthetic breast subjects with known truth (label volumes in the seed's classes).

A subject is an uncompressed pendant breast as imaged prone in dedicated breast
CT, in the phantom frame (mm): the chest wall is the plane x = 0 (a flat cut
face), the nipple points towards +x, y runs medial -> lateral and z inferior ->
superior.  :func:`synthesize` builds it in five steps, all vectorised:

1. **Outer shape.**  Every cross-section at depth ``t = x / L`` (``L`` the
   chest-wall-to-nipple distance) is a star-shaped curve around a centre line
   that droops (ptosis, -z) and drifts laterally towards the nipple:

   ``rho(phi, t) <= P(t) · (1 + h(phi, t))``,  ``P(t) = (1 - t^p)^(1/2)``

   in coordinates normalised by the chest-wall semi-axes ``(a_y, a_z)``;
   ``p = 2`` is a half ellipsoid, smaller ``p`` is more conical, and ``h`` is a
   sum of low-order harmonics ``cos(k (phi - theta_k))`` whose amplitudes vary
   linearly with ``t``.  A small ellipsoidal nipple is added at the tip, the
   union is filleted (Gaussian blur, threshold 1/2) and the whole is rescaled so
   that the voxel volume matches ``volume_ml``.
2. **Skin.**  The voxels within ``skin_mm`` of the outer surface (Euclidean
   distance transform with the voxel spacing), except on the chest-wall face.
3. **Septa.**  Cooper's-ligament-like sheets: the walls of a Voronoi tessellation
   (cells elongated along x), warped by a smooth random displacement and kept
   only where a second smooth field is high, so the walls are fragmentary.
4. **Fibroglandular score.**  ``S = N + gland_bias · E + gland_wall_affinity · A``
   with ``N`` 3D power-law noise (white noise filtered by ``|k|^(-beta/2)`` in
   the Fourier domain on a padded grid; power spectrum ``~ |k|^-beta``), ``E`` a
   smooth envelope concentrated centrally and behind the nipple (retroareolar)
   and ``A`` the proximity to the walls of a finer tessellation (fat lobules:
   the gland forms a branching, reticular network around them).
5. **Classes.**  Inside the candidate region (``fat_margin_mm`` of subcutaneous
   fat below the skin and ``chest_wall_margin_mm`` of retromammary fat are kept
   free of gland) the voxels with the highest ``S`` become fibroglandular; the
   three levels are nested upper sets of the same score (fgt100 the densest
   cores inside fgt75 inside fgt25) in the proportions ``fgt_level_fractions``.
   Septa outside the gland are fgt25.  The count is chosen exactly so that the
   volumetric glandular fraction (fgt25 counting 0.25, fgt75 0.75, fgt100 1.0,
   over the whole breast including skin) equals ``glandular_fraction``.

Labels: 0 air, 1 skin, 2 adipose, 3 fgt25, 4 fgt75, 5 fgt100
(:data:`phantomgen.core.phantom.SEED_LABELS`).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft
from scipy import ndimage
from scipy.spatial import cKDTree

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import LabelVolume, SurfacePhantom, glandular_fraction
from phantomgen.core.version import __version__


class SynthesisError(PhantomgenError):
    """A synthetic-subject parameter that cannot be used."""


#: Breast volumes synth supports, mL.  Published breast volumes: 150-1490 mL (mastectomy
#: specimens, Kayar et al., Breast Cancer Basic Clin Res 5:43, 2011); the project's
#: populations draw 200-2000 mL (:meth:`SubjectParams.draw`, ``templates.sampling``).  The
#: range keeps a margin on both sides; beyond it the grid (and the run time) grows without a
#: breast to show for it (1e6 mL ran for minutes at 4 GB).
VOLUME_RANGE_ML = (100.0, 3000.0)
#: Volumetric glandular fractions synth supports (Yaffe et al., Med Phys 36:5437, 2009: 95 %
#: of women below 0.45; breast CT rarely above 0.5); the same range as ``templates.morph``.
GLANDULAR_RANGE = (0.0, 0.7)
#: Bytes held per voxel at the peak of :func:`synthesize`, measured (ru_maxrss) on the
#: default 600 mL subject: 60 B at 0.4-0.6 mm voxels, 135 B at 0.75-1 mm (where the septa's
#: coarse ~1 mm grid is the full grid and its k-d tree query holds ~56 B per voxel).
_SYNTH_BYTES_PER_VOXEL = (64.0, 140.0)
#: ... and of :func:`surfaces_from_labels` after it (:func:`synthesize_phantom`): ~143 B per
#: voxel plus ~0.75 GiB for the meshes and their checks (1.0 and 0.6 mm voxels, 600 mL).
_SURFACE_BYTES_PER_VOXEL = 150.0
_SURFACE_FIXED_BYTES = 1.0 * 2**30
#: Fraction of the available memory a synthesis may plan to use.
_MEMORY_FRACTION = 0.8


def _finite(name: str, value, unit: str = "") -> float:
    """``value`` as a float, or SynthesisError for a non-number, NaN or inf."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SynthesisError(f"{name} must be a number{unit}, got {value!r}") from None
    if not np.isfinite(v):
        raise SynthesisError(f"{name} must be a finite number{unit}, got {value!r}")
    return v


@dataclass(frozen=True)
class SubjectParams:
    """Size, shape and tissue parameters of one synthetic breast.

    All lengths in mm, volumes in mL; "relative" quantities are fractions of the
    chest-wall semi-axes or of the nipple distance.

    Parameters
    ----------
    volume_ml : float
        Enclosed breast volume (skin included), mL.  Drawn 200-2000; accepted
        100-3000 (:data:`VOLUME_RANGE_ML`).
    glandular_fraction : float
        Volumetric glandular fraction of the whole breast, drawn 0.04-0.6, accepted
        0-0.7 (:data:`GLANDULAR_RANGE`; fgt25 counts 0.25, fgt75 0.75, fgt100 1.0).
        Every number must be finite (NaN / inf raise :class:`SynthesisError`).
    aspect_zy : float
        Height / width of the chest-wall cross-section (a_z / a_y), ~0.75-1.05.
    projection : float
        Nipple distance L over the chest-wall radius sqrt(a_y a_z), ~0.75-1.4.
    profile_exponent : float
        ``p`` of the profile ``P(t) = (1 - t^p)^(1/2)``: 2 half ellipsoid,
        ~1.4 conical, ~3 more cylindrical.
    harmonics : tuple of (order, amplitude_at_chest_wall, amplitude_at_nipple, phase_rad)
        Low-order perturbations of the relative cross-section radius.
    ptosis : float
        Droop of the nipple in -z, fraction of a_z (the centre line is
        ``z_c = -ptosis a_z t^2``), 0-0.35.
    lateral_shift : float
        Drift of the nipple in +y (lateral), fraction of a_y, -0.1-0.15.
    nipple_radius_mm, nipple_height_mm : float
        Semi-axes of the ellipsoidal nipple bump at the tip.
    skin_mm : float
        Skin thickness.
    fat_margin_mm : float
        Subcutaneous fat below the skin kept free of fibroglandular tissue.
    chest_wall_margin_mm : float
        Retromammary fat in front of the chest wall kept free of fibroglandular tissue.
    gland_center_t : float
        Depth (fraction of L) where the glandular envelope is fullest; from
        there to the nipple it stays full along the axis (retroareolar).
    gland_axial_width : float
        Decay length of the envelope towards the chest wall, fraction of L.
    gland_radial_width : float
        Gaussian width of the envelope across the cross-section (relative radius).
    gland_offset : (float, float)
        Centre of the envelope in relative (y, z); positive = upper outer quadrant.
    gland_bias : float
        Weight of the envelope in the score (noise has unit standard deviation).
    gland_wall_affinity : float
        Weight of the proximity to the walls of the fat-lobule tessellation in
        the score (gland forms a network around fat lobules).
    lobule_cell_mm : float
        Mean size of the fat lobules (cells of a second, finer tessellation).
    lobule_wall_mm : float
        Width of the affinity ``exp(-(d / lobule_wall_mm)^2)`` around their walls.
    fgt_level_fractions : (float, float, float)
        Fractions of the fibroglandular volume at 25 / 75 / 100 % (sum 1).  For
        very dense requests the mix shifts towards fgt100.
    noise_beta : float
        Power-spectrum exponent of the 3D noise (``P(k) ~ |k|^-beta``), ~3.
    noise_outer_mm, noise_inner_mm : float
        Outer scale (the spectrum flattens below ``1/outer``) and inner scale
        (Gaussian roll-off, standard deviation in mm) of the noise.
    septa_cell_mm : float
        Mean Voronoi cell size (cube root of the cell volume).
    septa_elongation : float
        Stretch of the cells along x (the duct direction).
    septa_thickness_mm : float
        Wall thickness.
    septa_fraction : float
        Volume fraction of the breast occupied by septa (capped so they carry at
        most 30 % of the glandular weight).
    septa_warp_mm : float
        Amplitude of the smooth displacement of the walls.
    """

    volume_ml: float = 600.0
    glandular_fraction: float = 0.20
    aspect_zy: float = 0.9
    projection: float = 1.25
    profile_exponent: float = 1.8
    harmonics: tuple[tuple[float, float, float, float], ...] = (
        (2.0, 0.04, 0.02, 0.3),
        (3.0, 0.02, 0.015, 1.9),
        (4.0, 0.01, 0.01, 4.0),
    )
    ptosis: float = 0.15
    lateral_shift: float = 0.05
    nipple_radius_mm: float = 5.0
    nipple_height_mm: float = 4.0
    skin_mm: float = 1.5
    fat_margin_mm: float = 2.0
    chest_wall_margin_mm: float = 4.0
    gland_center_t: float = 0.45
    gland_axial_width: float = 0.3
    gland_radial_width: float = 0.55
    gland_offset: tuple[float, float] = (0.1, 0.1)
    gland_bias: float = 4.0
    gland_wall_affinity: float = 3.5
    lobule_cell_mm: float = 9.0
    lobule_wall_mm: float = 1.2
    fgt_level_fractions: tuple[float, float, float] = (0.5, 0.25, 0.25)
    noise_beta: float = 3.0
    noise_outer_mm: float = 15.0
    noise_inner_mm: float = 1.0
    septa_cell_mm: float = 18.0
    septa_elongation: float = 1.6
    septa_thickness_mm: float = 1.2
    septa_fraction: float = 0.03
    septa_warp_mm: float = 2.0

    def __post_init__(self):
        cli = {"volume_ml": " (--volume, mL)", "glandular_fraction": " (--glandular)"}
        for f in dataclasses.fields(self):  # NaN / inf in any number: refused by name
            value = getattr(self, f.name)
            name = f.name + cli.get(f.name, "")
            if isinstance(value, tuple):
                for item in np.ravel(np.asarray(value, dtype=object)):
                    _finite(name, item)
            else:
                _finite(name, value)
        lo, hi = VOLUME_RANGE_ML
        if not lo <= self.volume_ml <= hi:
            raise SynthesisError(
                f"volume_ml (--volume) {self.volume_ml:g} mL is outside the {lo:g}-{hi:g} mL "
                "synth supports (published breast volumes: 150-1490 mL, Kayar et al. 2011; "
                "populations here draw 200-2000 mL); give the volume in mL, e.g. 600"
            )
        lo, hi = GLANDULAR_RANGE
        if not lo <= self.glandular_fraction <= hi:
            hint = (
                f" (did you mean {self.glandular_fraction / 100:g}, i.e. "
                f"{self.glandular_fraction:g} %?)"
                if 1.0 < self.glandular_fraction <= 100 * hi
                else ""
            )
            raise SynthesisError(
                f"glandular_fraction (--glandular) {self.glandular_fraction:g} is outside the "
                f"{lo:g}-{hi:g} synth supports (a fraction by volume; 95 % of women are below "
                f"0.45, Yaffe et al. 2009){hint}"
            )
        fr = tuple(float(f) for f in self.fgt_level_fractions)
        if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1.0) > 1e-6:
            raise SynthesisError(
                f"fgt_level_fractions must be 3 non-negative values summing to 1: {fr}"
            )
        for name in (
            "skin_mm",
            "aspect_zy",
            "projection",
            "profile_exponent",
            "septa_cell_mm",
            "septa_elongation",
            "noise_outer_mm",
            "nipple_radius_mm",
            "nipple_height_mm",
            "lobule_cell_mm",
            "lobule_wall_mm",
            "gland_axial_width",
            "gland_radial_width",
        ):
            if not getattr(self, name) > 0:
                raise SynthesisError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("fat_margin_mm", "chest_wall_margin_mm", "septa_fraction", "noise_inner_mm"):
            if not getattr(self, name) >= 0:
                raise SynthesisError(f"{name} must be >= 0, got {getattr(self, name)}")
        # Normalise containers so equal parameters compare (and hash) equal.
        object.__setattr__(self, "fgt_level_fractions", fr)
        object.__setattr__(self, "gland_offset", tuple(float(g) for g in self.gland_offset))
        object.__setattr__(
            self, "harmonics", tuple(tuple(float(c) for c in h) for h in self.harmonics)
        )

    @classmethod
    def draw(cls, seed: int | np.random.Generator | None, **overrides) -> SubjectParams:
        """Draw a subject's size, density and shape.

        Volume is log-normal around 700 mL (clipped to 200-2000 mL); the
        glandular fraction is log-normal around 0.17 (80 % below ~0.27, clipped to
        0.04-0.6) and anti-correlated with volume (rho ~ -0.5: denser breasts
        are smaller).  Shape parameters are uniform in plausible ranges.

        Parameters
        ----------
        seed : int, Generator or None
        **overrides
            Fields to fix instead of drawing (e.g. ``glandular_fraction=0.25``).
        """
        rng = np.random.default_rng(seed)
        z1, z2 = rng.standard_normal(2)
        volume = float(np.clip(700.0 * np.exp(0.55 * z1), 200.0, 2000.0))
        gland = float(np.clip(0.17 * np.exp(0.5 * (-0.5 * z1 + 0.866 * z2)), 0.04, 0.6))
        size = np.log(volume / 700.0)  # bigger breasts project further and droop more
        orders = np.array([2.0, 3.0, 4.0, 5.0])
        amp0 = rng.uniform(0.0, 0.06, 4) / (orders - 1.0)
        amp1 = rng.uniform(0.0, 0.04, 4) / (orders - 1.0)
        phase = rng.uniform(0.0, 2.0 * np.pi, 4)
        harmonics = tuple(
            (float(k), float(a0), float(a1), float(ph))
            for k, a0, a1, ph in zip(orders, amp0, amp1, phase, strict=True)
        )
        fields = dict(
            volume_ml=volume,
            glandular_fraction=gland,
            aspect_zy=float(rng.uniform(0.75, 1.05)),
            projection=float(np.clip(rng.uniform(0.8, 1.2) + 0.2 * size, 0.7, 1.5)),
            profile_exponent=float(rng.uniform(1.5, 2.6)),
            harmonics=harmonics,
            ptosis=float(np.clip(rng.uniform(0.03, 0.25) + 0.08 * size, 0.0, 0.35)),
            lateral_shift=float(rng.uniform(-0.08, 0.15)),
            nipple_radius_mm=float(rng.uniform(4.0, 6.5)),
            nipple_height_mm=float(rng.uniform(3.0, 6.0)),
            skin_mm=1.5,
            fat_margin_mm=float(rng.uniform(2.0, 4.0)),
            chest_wall_margin_mm=float(rng.uniform(3.0, 7.0)),
            gland_center_t=float(rng.uniform(0.35, 0.6)),
            gland_axial_width=float(rng.uniform(0.2, 0.45)),
            gland_radial_width=float(rng.uniform(0.4, 0.7)),
            gland_offset=(float(rng.uniform(-0.05, 0.2)), float(rng.uniform(-0.05, 0.2))),
            gland_bias=float(rng.uniform(3.5, 4.5)),
            gland_wall_affinity=float(rng.uniform(2.5, 4.0)),
            lobule_cell_mm=float(rng.uniform(7.0, 11.0)),
            noise_beta=float(rng.uniform(2.8, 3.2)),
            septa_cell_mm=float(rng.uniform(14.0, 24.0)),
            septa_elongation=float(rng.uniform(1.2, 2.0)),
            septa_fraction=float(rng.uniform(0.015, 0.04)),
        )
        fields.update(overrides)
        return cls(**fields)

    def to_dict(self) -> dict:
        """JSON-serialisable dict of all fields (tuples become lists)."""
        return dataclasses.asdict(self)


def default_subject_params() -> SubjectParams:
    """The fixed default subject used by ``phantomgen run`` (600 mL, 20 % glandular).

    Use with :data:`DEFAULT_SEED` as the texture seed.
    """
    return SubjectParams()


#: Texture seed of the default subject.
DEFAULT_SEED = 20090701


# --------------------------------------------------------------------------- shape


@dataclass(frozen=True)
class _Shape:
    """Physical dimensions (mm) of the outer shape for one scale."""

    a_y: float
    a_z: float
    length: float  # chest wall -> tip of the body (nipple base), mm
    params: SubjectParams

    @property
    def tip(self) -> tuple[float, float]:
        """(y, z) of the centre line at the tip."""
        p = self.params
        return p.lateral_shift * self.a_y, -p.ptosis * self.a_z


def _profile(t: np.ndarray, p: float) -> np.ndarray:
    """Relative cross-section radius ``(1 - t^p)^(1/2)``: 1 for t <= 0, 0 for t >= 1."""
    tc = np.clip(t, 0.0, 1.0)
    return np.sqrt(np.maximum(1.0 - tc**p, 0.0)).astype(np.float32)


def _harmonic_factor(phi: np.ndarray, t: np.ndarray, harmonics) -> np.ndarray:
    """``1 + sum_k (A_k + (B_k - A_k) t) cos(k (phi - theta_k))``, float32, same shape as phi."""
    out = np.ones(np.broadcast_shapes(phi.shape, t.shape), dtype=np.float32)
    tc = np.clip(t, 0.0, 1.0)
    for k, a0, a1, ph in harmonics:  # a handful of orders
        out += (a0 + (a1 - a0) * tc) * np.cos(k * (phi - ph))
    return out


def _shape_integral(params: SubjectParams, n_t: int = 801, n_phi: int = 720) -> float:
    """Normalised body volume ``int_0^1 1/2 int R(phi, t)^2 dphi dt`` (nipple excluded)."""
    t = np.linspace(0.0, 1.0, n_t)[:, None]
    phi = np.linspace(0.0, 2.0 * np.pi, n_phi, endpoint=False)[None, :]
    r = _profile(t, params.profile_exponent).astype(np.float64) * _harmonic_factor(
        phi, t, params.harmonics
    )
    area = 0.5 * np.mean(r**2, axis=1) * 2.0 * np.pi
    return float(np.trapezoid(area, t[:, 0]))


def _shape_for_radius(params: SubjectParams, radius_mm: float) -> _Shape:
    s = np.sqrt(params.aspect_zy)
    return _Shape(radius_mm / s, radius_mm * s, params.projection * radius_mm, params)


def _initial_radius(params: SubjectParams) -> float:
    """Chest-wall radius sqrt(a_y a_z) whose body (without nipple) has volume_ml."""
    return float(
        (params.volume_ml * 1e3 / (params.projection * _shape_integral(params))) ** (1 / 3)
    )


@dataclass(frozen=True)
class _Grid:
    """Voxel-centre coordinates (mm) of the output grid, array order (z, y, x)."""

    z: np.ndarray
    y: np.ndarray
    x: np.ndarray
    voxel_mm: float

    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self.z), len(self.y), len(self.x))

    @property
    def origin(self) -> tuple[float, float, float]:
        return (float(self.z[0]), float(self.y[0]), float(self.x[0]))


def _grid_for(shape: _Shape, voxel_mm: float, margin_vox: int = 3) -> _Grid:
    """Grid covering the breast: x from the chest wall (first centre at voxel/2)."""
    p = shape.params
    rmax = 1.0 + sum(max(abs(a0), abs(a1)) for _, a0, a1, _ in p.harmonics)
    ty, tz = shape.tip
    ylo = min(0.0, ty) - shape.a_y * rmax - p.nipple_radius_mm
    yhi = max(0.0, ty) + shape.a_y * rmax + p.nipple_radius_mm
    zlo = min(0.0, tz) - shape.a_z * rmax - p.nipple_radius_mm
    zhi = max(0.0, tz) + shape.a_z * rmax + p.nipple_radius_mm
    xhi = shape.length + p.nipple_height_mm
    h = voxel_mm

    def axis(lo, hi):
        i0 = int(np.floor(lo / h)) - margin_vox
        i1 = int(np.ceil(hi / h)) + margin_vox
        return np.arange(i0, i1 + 1, dtype=np.float64) * h

    x = (np.arange(int(np.ceil(xhi / h)) + margin_vox + 1, dtype=np.float64) + 0.5) * h
    return _Grid(axis(zlo, zhi), axis(ylo, yhi), x, h)


def _body_fields(shape: _Shape, z: np.ndarray, y: np.ndarray, x: np.ndarray):
    """Raw (unfilleted) breast indicator and the relative coordinates inside.

    Parameters
    ----------
    shape : _Shape
    z, y, x : 1-D float arrays
        Voxel-centre coordinates, mm (x may extend behind the chest wall).

    Returns
    -------
    inside : (nz, ny, nx) bool
        Body (profile extended as a cylinder for x < 0) or nipple.
    rho_rel : (nz, ny, nx) float32
        Radial position relative to the local cross-section (0 on the centre
        line, 1 at the surface).
    u, w : (nz, ny, nx) float32
        Normalised lateral / superior offsets from the centre line.
    """
    p = shape.params
    t = (x / shape.length).astype(np.float32)[None, None, :]
    t2 = np.clip(t, 0.0, 1.0) ** 2
    yc = np.float32(p.lateral_shift * shape.a_y) * t2
    zc = np.float32(-p.ptosis * shape.a_z) * t2
    u = (y.astype(np.float32)[None, :, None] - yc) / np.float32(shape.a_y)
    w = (z.astype(np.float32)[:, None, None] - zc) / np.float32(shape.a_z)
    rho = np.hypot(u, w)
    phi = np.arctan2(w, u)
    radius = _profile(t, p.profile_exponent) * _harmonic_factor(phi, t, p.harmonics)
    del phi
    inside = (rho < radius) & (t < 1.0)
    rho_rel = rho / np.maximum(radius, np.float32(1e-3))
    del rho, radius
    # Nipple: ellipsoid centred on the tip of the centre line.
    ty, tz = shape.tip
    qx = ((x - shape.length) / p.nipple_height_mm).astype(np.float32)[None, None, :]
    qy = ((y - ty) / p.nipple_radius_mm).astype(np.float32)[None, :, None]
    qz = ((z - tz) / p.nipple_radius_mm).astype(np.float32)[:, None, None]
    inside |= qx**2 + qy**2 + qz**2 < 1.0
    return inside, rho_rel, u, w


def _breast_mask(shape: _Shape, grid: _Grid, fillet_mm: float = 1.0, want_fields: bool = False):
    """Filleted breast mask on ``grid`` with a flat cut at x = 0.

    The body is evaluated a few voxels behind the chest wall (continued as a
    cylinder), blurred with a Gaussian of ``fillet_mm`` and thresholded at 1/2,
    then cut at x = 0, so the chest-wall face stays flat with a sharp rim.
    """
    h = grid.voxel_mm
    sig = fillet_mm / h
    nb = int(np.ceil(3.0 * sig)) + 1
    x_ext = np.concatenate([grid.x[0] - h * np.arange(nb, 0, -1), grid.x])
    inside, rho_rel, u, w = _body_fields(shape, grid.z, grid.y, x_ext)
    field = ndimage.gaussian_filter(inside.astype(np.float32), sig, mode="constant")
    mask = field[:, :, nb:] >= 0.5
    if not want_fields:
        return mask
    return mask, rho_rel[:, :, nb:], u[:, :, nb:], w[:, :, nb:]


#: The voxel volume of the fitted shape matches ``volume_ml`` to this (relative) ...
VOLUME_FIT_TOLERANCE = 0.005
#: ... and a fit that ends farther off than this is refused (within it, it is recorded).
VOLUME_FIT_LIMIT = 0.02


def _fit_shape(params: SubjectParams, voxel_mm: float):
    """Scale the shape so that the voxel volume matches ``volume_ml``.

    A coarse pass (>= 1 mm voxels) corrects the quadrature estimate for the
    nipple and the fillet; the final-resolution pass is repeated (at most three
    passes) while off by more than :data:`VOLUME_FIT_TOLERANCE`.  A fit that ends
    within :data:`VOLUME_FIT_LIMIT` is kept and reported as unconverged in ``fit``;
    farther off it raises :class:`SynthesisError`.

    Returns
    -------
    shape, grid, mask, rho_rel, u, w, fit
        ``fit``: passes, the relative volume error reached, the tolerance, converged.
    """
    target = params.volume_ml * 1e3
    radius = _initial_radius(params)
    coarse = max(voxel_mm, 1.0)
    if coarse > voxel_mm:
        shape = _shape_for_radius(params, radius)
        mask = _breast_mask(shape, _grid_for(shape, coarse))
        radius *= (target / max(mask.sum() * coarse**3, 1e-30)) ** (1 / 3)
    err = float("inf")
    passes = 0
    while passes < 3:
        passes += 1
        shape = _shape_for_radius(params, radius)
        grid = _grid_for(shape, voxel_mm)
        mask, rho_rel, u, w = _breast_mask(shape, grid, want_fields=True)
        vol = float(mask.sum()) * voxel_mm**3
        err = vol / target - 1.0
        if abs(err) <= VOLUME_FIT_TOLERANCE or vol == 0.0:
            break
        radius *= (target / vol) ** (1 / 3)
    fit = {
        "passes": passes,
        "relative_volume_error": float(err),
        "tolerance": VOLUME_FIT_TOLERANCE,
        "converged": bool(abs(err) <= VOLUME_FIT_TOLERANCE),
    }
    if not abs(err) <= VOLUME_FIT_LIMIT:
        raise SynthesisError(
            f"the breast shape could not be scaled to volume_ml {params.volume_ml:g} mL at "
            f"voxel_mm {voxel_mm:g} mm: after {passes} passes its voxel volume is off by "
            f"{err:+.1%} (tolerance {VOLUME_FIT_TOLERANCE:.1%}, limit {VOLUME_FIT_LIMIT:.0%}); "
            "use a finer --voxel or a larger --volume"
        )
    return shape, grid, mask, rho_rel, u, w, fit


def _available_memory_bytes() -> float:
    """Memory this process may plan to use: MemAvailable (Linux), else the physical memory."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return float("inf")


def _max_voxel_mm(params: SubjectParams) -> float:
    """Coarsest voxel that still resolves the skin: a voxel centre within ``skin_mm``.

    The skin is the voxels whose centre lies less than ``skin_mm`` below the outer
    surface; the outermost voxel centres lie half a voxel below it, so at
    ``voxel_mm >= 2 skin_mm`` no voxel is skin (measured: 0 skin voxels at 3 mm for the
    1.5 mm skin, one layer at 1.5-2.9 mm).
    """
    return 2.0 * params.skin_mm


def check_voxel(params: SubjectParams, voxel_mm: float, *, surfaces: bool = False) -> dict:
    """Refuse a voxel size the generator cannot use, before anything is allocated.

    The coarse end is the skin (:func:`_max_voxel_mm`); the fine end is memory: the grid
    size from the shape's first estimate (about 10 % added for the fit) times the bytes
    held per voxel at the peak (:data:`_SYNTH_BYTES_PER_VOXEL`, and with ``surfaces``
    :data:`_SURFACE_BYTES_PER_VOXEL` plus the meshes), against
    :data:`_MEMORY_FRACTION` of the available memory.

    Returns
    -------
    dict
        ``grid_voxels`` (estimate), ``estimated_peak_gib``, ``memory_limit_gib``.
    """
    h = _finite("voxel_mm (--voxel)", voxel_mm, " of mm")
    if not h > 0:
        raise SynthesisError(f"voxel_mm (--voxel) must be positive, got {voxel_mm!r} mm")
    hi = _max_voxel_mm(params)
    if not h < hi:
        raise SynthesisError(
            f"voxel_mm (--voxel) {h:g} mm is too coarse: the skin is {params.skin_mm:g} mm "
            f"thick and voxels of {hi:g} mm or more have no centre inside it (no skin, and "
            f"the gland falls apart); use a voxel below {hi:g} mm (0.5 default, 1-2 for "
            "quick tests)"
        )
    shape = _shape_for_radius(params, _initial_radius(params))
    g = _grid_for(shape, h)
    n = 1.1 * float(np.prod([float(k) for k in g.shape]))
    per_voxel = _SYNTH_BYTES_PER_VOXEL[0 if round(1.0 / h) >= 2 else 1]
    need = n * per_voxel
    if surfaces:
        need = max(need, n * _SURFACE_BYTES_PER_VOXEL + _SURFACE_FIXED_BYTES)
    limit = _MEMORY_FRACTION * _available_memory_bytes()
    gib = 2.0**30
    if need > limit:
        # the count scales as h^-3 (the fixed part aside): the finest voxel that fits
        finest = h * (need / limit) ** (1.0 / 3.0)
        raise SynthesisError(
            f"voxel_mm (--voxel) {h:g} mm needs about {need / gib:.3g} GiB for a "
            f"{params.volume_ml:.0f} mL breast ({n:.3g} voxels x ~{need / n:.0f} bytes held per "
            f"voxel); the limit is {limit / gib:.3g} GiB ({_MEMORY_FRACTION:.0%} of the "
            f"available memory): use voxel_mm of at least {finest:.2g} mm"
        )
    return {
        "grid_voxels": int(n),
        "estimated_peak_gib": need / gib,
        "memory_limit_gib": limit / gib,
    }


# --------------------------------------------------------------------------- fields


def _depth_below_surface(mask: np.ndarray, voxel_mm: float, max_mm: float) -> np.ndarray:
    """Distance (mm) of each breast voxel centre from the outer surface, not the chest wall.

    The mask is continued behind the chest wall (its x = 0 slice repeated), so
    the cut face does not count as surface.  Distances are computed from the
    nearest air voxel centre minus half a voxel and capped at ``max_mm``.

    Returns
    -------
    (nz, ny, nx) float32, 0 outside the breast.
    """
    nb = int(np.ceil(max_mm / voxel_mm)) + 2
    ext = np.concatenate([np.repeat(mask[:, :, :1], nb, axis=2), mask], axis=2)
    ext = np.pad(ext, 1)  # guarantee air around
    d = ndimage.distance_transform_edt(ext, sampling=voxel_mm)[1:-1, 1:-1, nb + 1 : -1]
    d = np.minimum(d - 0.5 * voxel_mm, max_mm).astype(np.float32)
    d[~mask] = 0.0
    return d


def power_law_noise(
    shape: tuple[int, int, int],
    voxel_mm: float,
    beta: float,
    rng: np.random.Generator,
    outer_mm: float = 30.0,
    inner_mm: float = 0.5,
    pad_vox: int | None = None,
) -> np.ndarray:
    """Gaussian random field with power spectrum ``~ (|k|^2 + k0^2)^(-beta/2)``.

    White noise is generated on a padded grid, filtered in the Fourier domain by
    the amplitude ``(|k|^2 + k0^2)^(-beta/4) exp(-2 pi^2 inner^2 |k|^2)``
    (``k`` in cycles/mm, ``k0 = 1 / outer_mm``), transformed back and cropped,
    so opposite faces of the output are not correlated by the FFT's wrap-around.

    Parameters
    ----------
    shape : (3,) int
        Output shape (nz, ny, nx).
    voxel_mm : float
        Isotropic voxel size, mm.
    beta : float
        Spectral exponent (3 gives mammogram-like projections).
    rng : numpy.random.Generator
    outer_mm, inner_mm : float
        Outer scale (spectrum flat below ``1/outer``) and Gaussian inner scale (mm).
    pad_vox : int, optional
        Padding per side; default half the outer scale, at most 32 voxels.

    Returns
    -------
    (nz, ny, nx) float32
        Zero mean, unit standard deviation (over the output).
    """
    if pad_vox is None:
        pad_vox = int(min(32, np.ceil(0.5 * outer_mm / voxel_mm)))
    full = tuple(sfft.next_fast_len(int(n) + 2 * pad_vox, real=True) for n in shape)
    white = rng.standard_normal(full, dtype=np.float32)
    spec = sfft.rfftn(white, overwrite_x=True)
    del white
    k2 = np.zeros(spec.shape, dtype=np.float32)
    for axis, n in enumerate(full):
        f = sfft.rfftfreq(n, voxel_mm) if axis == 2 else sfft.fftfreq(n, voxel_mm)
        sh = [1, 1, 1]
        sh[axis] = -1
        k2 += (f.astype(np.float32) ** 2).reshape(sh)
    amp = (k2 + np.float32(1.0 / outer_mm**2)) ** np.float32(-beta / 4.0)
    amp *= np.exp(np.float32(-2.0 * np.pi**2 * inner_mm**2) * k2)
    del k2
    amp[0, 0, 0] = 0.0
    spec *= amp
    del amp
    field = sfft.irfftn(spec, s=full, overwrite_x=True).astype(np.float32, copy=False)
    del spec
    out = np.ascontiguousarray(
        field[
            pad_vox : pad_vox + shape[0], pad_vox : pad_vox + shape[1], pad_vox : pad_vox + shape[2]
        ]
    )
    out -= out.mean(dtype=np.float64)
    out /= np.float32(out.std(dtype=np.float64) + 1e-30)
    return out


def _upsample_linear(a: np.ndarray, factor: int, shape: tuple[int, int, int]) -> np.ndarray:
    """Separable linear interpolation of a coarse grid (sample i at fine index i * factor)."""
    out = a.astype(np.float32)
    for axis, n in enumerate(shape):
        if factor == 1:
            break
        pos = np.arange(n, dtype=np.float64) / factor
        i0 = np.minimum(np.floor(pos).astype(np.intp), out.shape[axis] - 2)
        wt = (pos - i0).astype(np.float32)
        sh = [1, 1, 1]
        sh[axis] = -1
        wt = wt.reshape(sh)
        out = np.take(out, i0, axis=axis) * (1 - wt) + np.take(out, i0 + 1, axis=axis) * wt
    return out[: shape[0], : shape[1], : shape[2]]


def _coarse_axes(grid: _Grid):
    """Every ``factor``-th voxel centre (about 1 mm spacing), one extra at each end."""
    factor = max(1, int(round(1.0 / grid.voxel_mm)))
    hc = grid.voxel_mm * factor
    axes = tuple(np.append(a[::factor], a[::factor][-1] + hc) for a in (grid.z, grid.y, grid.x))
    return axes, factor, hc


def _smooth_noise(grid: _Grid, sigma_mm: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth standard-normal field (white noise blurred by ``sigma_mm``), float32 on ``grid``."""
    (cz, cy, cx), factor, hc = _coarse_axes(grid)
    a = ndimage.gaussian_filter(
        rng.standard_normal((len(cz), len(cy), len(cx))), sigma_mm / hc, mode="reflect"
    )
    a /= a.std() + 1e-30
    return _upsample_linear(a, factor, grid.shape)


def voronoi_wall_distance(
    grid: _Grid,
    cell_mm: float,
    elongation: float,
    warp_mm: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Distance (mm) to the nearest wall of a warped random Voronoi tessellation.

    Seeds are uniform in the grid's box (grown by one cell) with one seed per
    ``cell_mm^3 * elongation``; distances are taken with x divided by
    ``elongation`` (cells stretched along x, the duct direction).  The wall
    distance is the exact distance to the bisector plane of the two nearest
    seeds, ``(d2^2 - d1^2) / (2 |s2 - s1|)``, which is linear between pair
    changes; it is computed on a coarse grid (about 1 mm), displaced by a smooth
    random field of standard deviation ``warp_mm`` and linearly upsampled.

    Returns
    -------
    (nz, ny, nx) float32, mm, >= 0.
    """
    (cz, cy, cx), factor, hc = _coarse_axes(grid)
    lo = np.array([cz[0], cy[0], cx[0] / elongation]) - cell_mm
    hi = np.array([cz[-1], cy[-1], cx[-1] / elongation]) + cell_mm
    n_seeds = max(8, int(round(np.prod(hi - lo) / (cell_mm**3 / elongation))))
    seeds = lo + (hi - lo) * rng.random((n_seeds, 3))
    pts = np.stack(np.meshgrid(cz, cy, cx / elongation, indexing="ij"), axis=-1).reshape(-1, 3)
    dist, idx = cKDTree(seeds).query(pts, k=2)
    sep = np.linalg.norm(seeds[idx[:, 1]] - seeds[idx[:, 0]], axis=1)
    wall = ((dist[:, 1] ** 2 - dist[:, 0] ** 2) / (2.0 * sep)).reshape(len(cz), len(cy), len(cx))
    del pts, dist, idx
    warp = ndimage.gaussian_filter(
        rng.standard_normal(wall.shape), 0.35 * cell_mm / hc, mode="reflect"
    )
    wall += warp * (warp_mm / (warp.std() + 1e-30))
    return _upsample_linear(np.abs(wall), factor, grid.shape)


def _envelope(rho_rel, u, w, x, params: SubjectParams, length: float) -> np.ndarray:
    """Glandular envelope in [0, 1]: central across the section, full from
    ``gland_center_t`` to the nipple, decaying towards the chest wall."""
    t = (x / length).astype(np.float32)[None, None, :]
    inv_radius = rho_rel / np.maximum(np.hypot(u, w), np.float32(1e-6))  # 1 / local radius
    du = u * inv_radius - np.float32(params.gland_offset[0])
    dw = w * inv_radius - np.float32(params.gland_offset[1])
    del inv_radius
    r_env = np.hypot(du, dw)
    axial = np.exp(
        -0.5 * (np.maximum(params.gland_center_t - t, 0.0) / params.gland_axial_width) ** 2
    )
    return (np.exp(-0.5 * (r_env / params.gland_radial_width) ** 2) * axial).astype(np.float32)


# --------------------------------------------------------------------------- classes


def _assign_fgt(
    score: np.ndarray,
    candidate: np.ndarray,
    septa: np.ndarray,
    n_breast: int,
    params: SubjectParams,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Choose the fibroglandular voxels and levels that reach the glandular fraction.

    The top-``n_g`` candidate voxels by score are gland; of them the top
    ``f100 n_g`` are fgt100 and the top ``(f75 + f100) n_g`` at least fgt75.
    Septa outside the gland count as fgt25.  ``n_g`` is the smallest count whose
    total glandular weight reaches ``glandular_fraction * n_breast``; if that
    needs more than 97 % of the candidate region, the level mix shifts towards
    fgt100 instead.

    Returns
    -------
    flat_index : (n_g,) intp
        Flat indices of the gland voxels, densest first.
    level_counts : (3,) int
        Number of voxels with label >= 3, >= 4, == 5 among them.
    info : dict
    """
    cand_idx = np.flatnonzero(candidate)
    s = score.reshape(-1)[cand_idx]
    order = np.argsort(-s, kind="stable")
    sep_sorted = septa.reshape(-1)[cand_idx][order]
    n_sep = int(sep_sorted.sum())
    sep_in_top = np.concatenate([[0], np.cumsum(sep_sorted, dtype=np.int64)])
    f25, f75, f100 = params.fgt_level_fractions
    wbar = 0.25 * f25 + 0.75 * f75 + 1.0 * f100
    target = params.glandular_fraction * n_breast
    n = np.arange(len(s) + 1, dtype=np.float64)
    weight = n * wbar + 0.25 * (n_sep - sep_in_top)
    n_g = int(np.searchsorted(weight, target, side="left"))
    n_max = int(0.97 * len(s))
    shift = 0.0
    if n_g > n_max:
        n_g = n_max
        need = (target - 0.25 * (n_sep - sep_in_top[n_g])) / max(n_g, 1)
        if need > 1.0 + 1e-9:  # even all-fgt100 falls short: the fraction cannot be reached
            most = (n_g + 0.25 * (n_sep - sep_in_top[n_g])) / max(n_breast, 1)
            raise SynthesisError(
                f"glandular_fraction (--glandular) {params.glandular_fraction:g} cannot be "
                f"reached in this {n_breast}-voxel breast: the region allowed to hold gland "
                f"(inside the {params.skin_mm:g} mm skin, {params.fat_margin_mm:g} mm fat "
                f"margin and {params.chest_wall_margin_mm:g} mm retromammary fat) holds at "
                f"most {most:.3f}; ask for less, or a larger --volume or a finer --voxel"
            )
        shift = float(np.clip((need - wbar) / (1.0 - wbar), 0.0, 1.0))
        f25, f75, f100 = ((1 - shift) * f25, (1 - shift) * f75, (1 - shift) * f100 + shift)
    n_g = min(n_g, len(s))
    n75 = int(round((f75 + f100) * n_g))
    n100 = int(round(f100 * n_g))
    info = {"fgt_level_shift": shift, "n_candidate": int(len(s)), "n_septa_candidate": n_sep}
    return cand_idx[order[:n_g]], np.array([n_g, n75, n100]), info


def synthesize(
    params: SubjectParams,
    voxel_mm: float = 0.5,
    seed: int | np.random.Generator | None = DEFAULT_SEED,
    *,
    return_info: bool = False,
):
    """Synthesize one subject's label volume.

    Parameters
    ----------
    params : SubjectParams
    voxel_mm : float
        Isotropic voxel size, mm (0.5 default; 1-1.5 for quick tests).
    seed : int, Generator or None
        Texture seed (noise, septa).  The same ``(params, voxel_mm, seed)``
        gives identical arrays.
    return_info : bool
        Also return a dict of measured figures (volume, glandular fraction,
        voxel count per label, septa voxels, chest-wall semi-axes, nipple
        distance, grid shape).

    Returns
    -------
    LabelVolume
        ``labels`` (nz, ny, nx) uint8 in the seed classes, isotropic
        ``spacing_mm``, ``origin_mm`` so that the chest wall is the plane x = 0
        (first voxel centre at x = voxel/2).
    info : dict, only with ``return_info``
        ... including ``volume_fit`` (passes, relative volume error, tolerance,
        converged) of the shape scaling.

    Raises
    ------
    SynthesisError
        A voxel the generator cannot use (:func:`check_voxel`: at least twice the skin,
        or a grid that does not fit in memory), a shape whose volume fit ends more
        than 2 % off, a glandular fraction the gland region cannot hold.
    """
    check_voxel(params, voxel_mm)
    voxel_mm = float(voxel_mm)
    rng = np.random.default_rng(seed)
    rng_noise, rng_septa, rng_lobule = rng.spawn(3)
    shape, grid, mask, rho_rel, u, w, fit = _fit_shape(params, voxel_mm)
    h = voxel_mm
    p = params

    # Skin and the candidate region for gland.
    depth = _depth_below_surface(mask, h, max_mm=p.skin_mm + p.fat_margin_mm + 2 * h)
    skin = mask & (depth < p.skin_mm)
    candidate = mask & (depth >= p.skin_mm + p.fat_margin_mm)
    candidate &= (grid.x >= p.chest_wall_margin_mm)[None, None, :]
    n_breast = int(mask.sum())
    del depth

    # Septa: fragments of the walls of a coarse tessellation.
    wall_mm = voronoi_wall_distance(
        grid, p.septa_cell_mm, p.septa_elongation, p.septa_warp_mm, rng_septa
    )
    walls = candidate & (wall_mm < 0.5 * p.septa_thickness_mm)
    del wall_mm
    keep = _smooth_noise(grid, 0.35 * p.septa_cell_mm, rng_septa)[walls]
    n_sep_target = int(min(p.septa_fraction, 1.2 * p.glandular_fraction) * n_breast)
    septa = walls.copy()
    if len(keep) > n_sep_target:
        septa[walls] = (
            keep >= np.partition(keep, len(keep) - n_sep_target)[len(keep) - n_sep_target]
            if n_sep_target > 0
            else False
        )
    del keep, walls

    # Gland score: power-law noise + envelope + affinity to the walls of fat lobules.
    env = _envelope(rho_rel, u, w, grid.x, p, shape.length)
    del rho_rel, u, w
    score = power_law_noise(
        grid.shape, h, p.noise_beta, rng_noise, p.noise_outer_mm, p.noise_inner_mm
    )
    score += np.float32(p.gland_bias) * env
    del env
    lobule = voronoi_wall_distance(
        grid, p.lobule_cell_mm, p.septa_elongation, 0.15 * p.lobule_cell_mm, rng_lobule
    )
    lobule *= np.float32(1.0 / p.lobule_wall_mm)
    score += np.float32(p.gland_wall_affinity) * np.exp(-(lobule**2))
    del lobule

    gland_idx, (n_g, n75, n100), info = _assign_fgt(score, candidate, septa, n_breast, p)
    del score

    labels = np.zeros(grid.shape, dtype=np.uint8)
    labels[mask] = 2
    labels[septa] = 3
    flat = labels.reshape(-1)
    flat[gland_idx] = 3
    flat[gland_idx[:n75]] = 4
    flat[gland_idx[:n100]] = 5
    labels[skin] = 1
    vol = LabelVolume(labels, (h, h, h), grid.origin)
    if not return_info:
        return vol
    counts = np.bincount(labels.reshape(-1), minlength=6)
    info.update(
        volume_ml=float(n_breast * h**3 / 1e3),
        glandular_fraction=glandular_fraction(labels),
        label_counts={int(k): int(c) for k, c in enumerate(counts)},
        septa_voxels=int(septa.sum()),
        chest_wall_radius_mm=(float(shape.a_y), float(shape.a_z)),
        nipple_distance_mm=float(shape.length + p.nipple_height_mm),
        shape_zyx=list(grid.shape),
        volume_fit=fit,
    )
    return vol, info


def synthesize_phantom(
    params: SubjectParams,
    voxel_mm: float = 0.5,
    seed: int | np.random.Generator | None = DEFAULT_SEED,
    **surface_options,
) -> SurfacePhantom:
    """Synthesize a subject and mesh it: label volume + five nested surfaces + provenance.

    Parameters
    ----------
    params : SubjectParams
    voxel_mm : float
        Voxel size of the label volume, mm.
    seed : int or None
        Texture seed (a Generator is accepted but cannot be recorded; pass an
        int for reproducible provenance).
    **surface_options
        Passed to :func:`phantomgen.subject.surfaces.surfaces_from_labels`.

    Returns
    -------
    SurfacePhantom
        Provenance records ``params``, ``seed``, ``voxel_mm``, the software
        version, the surface options and measured figures (``surfaces_missing``:
        levels with labels but no surface, ``volume_fit``).

    Raises
    ------
    SynthesisError
        As :func:`synthesize` (the memory check includes the surfaces), and when the
        "breast", "interior" or (for a glandular fraction above 0) "fgt25" surface
        comes out empty.
    """
    from phantomgen.subject.surfaces import SEED_LEVELS, surfaces_from_labels

    check_voxel(params, voxel_mm, surfaces=True)
    vol, info = synthesize(params, voxel_mm, seed, return_info=True)
    options = {k: v for k, v in surface_options.items() if k != "return_info"}
    surfaces, surface_info = surfaces_from_labels(vol, **options, return_info=True)
    missing = _missing_surfaces(vol, surfaces, surface_options.get("levels", SEED_LEVELS))
    # skin and fat always, the gland when asked for: without them the phantom is not the
    # subject that was requested (fgt75 / fgt100 may be fragments; they are recorded)
    required = {"breast", "interior"} | ({"fgt25"} if params.glandular_fraction > 0 else set())
    lost = [name for name in missing if name in required]
    if lost:
        what = ", ".join(f"{name!r} ({missing[name]} voxels)" for name in lost)
        raise SynthesisError(
            f"the synthesized breast got no surface for {what}: at voxel_mm (--voxel) "
            f"{voxel_mm:g} mm those labels are fragments smaller than the surfaces keep; use "
            "a finer --voxel (0.5 default) or a larger --volume"
        )
    provenance = {
        "source": "phantomgen.subject.synth",
        "software": {"phantomgen": __version__},
        "params": params.to_dict(),
        "seed": seed if isinstance(seed, (int, np.integer)) or seed is None else repr(seed),
        "voxel_mm": float(voxel_mm),
        "surface_options": dict(surface_options),
        "measured": {
            "volume_ml": info["volume_ml"],
            "glandular_fraction": info["glandular_fraction"],
            "label_counts": {str(k): v for k, v in info["label_counts"].items()},
            "faces": {s.name: int(len(s.faces)) for s in surfaces},
            # levels whose labels hold voxels but whose fragments made no surface
            "surfaces_missing": sorted(missing),
            # child components push_inside could not clear in its rounds (dropped), mm³
            "dropped_component_volume_mm3": surface_info["dropped_component_volume_mm3"],
            "volume_fit": info["volume_fit"],
        },
    }
    return SurfacePhantom(surfaces, vol, provenance)


def _missing_surfaces(vol: LabelVolume, surfaces, levels) -> dict:
    """{level name: voxels} of the levels with voxels in the labels but no surface."""
    made = {s.name for s in surfaces}
    labels = np.asarray(vol.labels)
    counts = np.bincount(labels.reshape(-1), minlength=256)
    out = {}
    for lev in levels:  # a handful of tissue levels
        n = int(counts[lev.lo : lev.hi + 1].sum())
        if n and lev.name not in made:
            out[lev.name] = n
    return out
