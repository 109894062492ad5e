"""A family of scanner-like breast CTs with known truth, for testing segmentation.

:mod:`phantomgen.subject.ctsim` makes the CT the segmentation was tuned on: one
artefact model (the seed's cupping polynomial about each slice's breast centroid,
white noise falling towards the nipple), one scale (HU + 10000), one anatomy
generator (:mod:`phantomgen.subject.synth`).  This module varies what dedicated
breast CT scanners vary, so that a segmentation can be scored on CTs it was not
tuned on (tracker issue 17):

* **anatomy** from two independent generators: ``"synth"`` (our synthetic subjects,
  power-law texture, resampled onto the CT grid with ctsim's partial-volume
  :func:`~phantomgen.subject.ctsim.resample_box`) and ``"superquadric"`` (written
  here: a superelliptic cross-section whose semi-axes shrink towards the nipple, a
  drooping centre line (ptosis), lateral and inferior/superior asymmetry, a nipple;
  skin of a set thickness by distance transform; FGT from a thresholded
  band-limited Gaussian random field whose density falls towards the skin);
* **tissue values** from linear attenuation at an effective energy (xraydb, mixture
  rule by weight): ICRU-44 adipose and skin with Hammerstein or ICRU-44 "breast"
  glandular tissue; FGT classes linear in their glandular fraction;
* **cupping** none / polynomial / exponential, radial about each slice's breast
  centroid or about the volume's in-plane centre, of a set strength;
* **noise** uniform, rising towards the chest wall, with streaks, or correlated
  (ramp-like in-plane noise power spectrum);
* **blur**: an anisotropic Gaussian PSF (ctsim's :func:`~phantomgen.subject.ctsim.gaussian_blur`);
* **scale**: HU, HU + 1000, HU + 10000, linear attenuation in cm⁻¹, or stored
  integers of a DICOM-like RescaleSlope / RescaleIntercept;
* **geometry**: voxel size (anisotropic), the breast off the in-plane centre, cut by
  the array edge or by a circular reconstruction field of view padded with a
  constant.

Artefacts are applied to the linear attenuation μ (cm⁻¹), in this order: partial
volume, cupping (additive, weighted by the breast fraction so air stays air), blur,
noise, field-of-view padding; then the affine conversion to the case's scale (and the
rounding to stored integers for ``"dicom"``).  Cupping strength and noise are given
relative to the glandular-adipose contrast ``Δμ = μ_glandular − μ_adipose``, so they mean
the same on every scale and at every energy.

Geometry is ctsim's: phantom frame, array order (z, y, x), slices are planes of constant
x (``metadata["slice_axis"] == 2``), the chest wall at the first slice.  The truth is a
:class:`~phantomgen.core.phantom.LabelVolume` on the CT grid (same shape, spacing and
origin) in the seed's classes (0 air, 1 skin, 2 adipose, 3/4/5 FGT 25/75/100 %).

Every step is a whole-array NumPy/SciPy operation (loops run over z chunks, noise
directions or coarse-grid passes, never voxels).  The same case and seed give identical
bytes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft
from scipy import ndimage

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import GLANDULAR_WEIGHTS, LabelVolume, glandular_fraction
from phantomgen.core.version import __version__
from phantomgen.subject.ctsim import gaussian_blur, resample_box
from phantomgen.subject.ctvolume import CTVolume

__all__ = [
    "ANATOMIES",
    "CTCase",
    "CTFamilyError",
    "CUPPING_CENTRES",
    "CUPPING_MODELS",
    "NOISE_PROFILES",
    "SCALES",
    "TISSUE_SETS",
    "cupping_profile",
    "family",
    "hu_of_mu",
    "make_case",
    "superquadric_labels",
    "tissue_mu",
    "to_scale",
]


class CTFamilyError(PhantomgenError):
    """A CT family case parameter that cannot be used."""


ANATOMIES = ("synth", "superquadric")
SCALES = ("hu", "hu1000", "hu10000", "mu_cm", "dicom")
CUPPING_MODELS = ("none", "poly", "exp")
CUPPING_CENTRES = ("breast", "volume")
NOISE_PROFILES = ("uniform", "chest_wall", "streaks", "correlated")
TISSUE_SETS = ("hammerstein", "icru44")

#: Compositions by weight and densities (g/cm³).  ICRU Report 44 adipose, breast and
#: skin; Hammerstein et al., Radiology 130:485 (1979) glandular (ash as P), as in
#: ``phantomgen/xray/data/materials.toml`` (not imported: subject sits beside xray).
_MATERIALS = {
    "air": (0.00120479, {"C": 0.000124, "N": 0.755268, "O": 0.231781, "Ar": 0.012827}),
    "water": (1.0, {"H": 0.111894, "O": 0.888106}),
    "adipose_icru44": (
        0.95,
        {"H": 0.114, "C": 0.598, "N": 0.007, "O": 0.278, "Na": 0.001, "S": 0.001, "Cl": 0.001},
    ),
    "breast_icru44": (
        1.02,
        {
            "H": 0.106,
            "C": 0.332,
            "N": 0.030,
            "O": 0.527,
            "Na": 0.001,
            "P": 0.001,
            "S": 0.002,
            "Cl": 0.001,
        },
    ),  # fmt: skip
    "skin_icru44": (
        1.09,
        {
            "H": 0.100,
            "C": 0.204,
            "N": 0.042,
            "O": 0.645,
            "Na": 0.002,
            "P": 0.001,
            "S": 0.002,
            "Cl": 0.003,
            "K": 0.001,
        },
    ),  # fmt: skip
    "glandular_hammerstein": (
        1.04,
        {"H": 0.102, "C": 0.184, "N": 0.032, "O": 0.677, "P": 0.005},
    ),
}

#: Tissue set -> (adipose, glandular, skin) material names.
_TISSUE_SETS = {
    "hammerstein": ("adipose_icru44", "glandular_hammerstein", "skin_icru44"),
    "icru44": ("adipose_icru44", "breast_icru44", "skin_icru44"),
}


def _mu_cm(name: str, energy_kev: float) -> float:
    """Linear attenuation (cm⁻¹) of a material of :data:`_MATERIALS` (xraydb, Elam total)."""
    import xraydb

    rho, comp = _MATERIALS[name]
    e = 1000.0 * float(energy_kev)
    return float(
        rho * sum(w * float(xraydb.mu_elam(el, e, kind="total")) for el, w in comp.items())
    )


def tissue_mu(energy_kev: float, tissues: str = "hammerstein") -> dict[str, float]:
    """Linear attenuation in cm⁻¹ at ``energy_kev``: keys air, water, adipose, glandular, skin."""
    if tissues not in _TISSUE_SETS:
        raise CTFamilyError(f"tissues must be one of {TISSUE_SETS}, got {tissues!r}")
    a, g, s = _TISSUE_SETS[tissues]
    return {
        "air": _mu_cm("air", energy_kev),
        "water": _mu_cm("water", energy_kev),
        "adipose": _mu_cm(a, energy_kev),
        "glandular": _mu_cm(g, energy_kev),
        "skin": _mu_cm(s, energy_kev),
    }


def hu_of_mu(mu, mu_water: float, mu_air: float):
    """Hounsfield units ``1000 (μ − μ_water) / (μ_water − μ_air)`` (array or float)."""
    return 1000.0 * (np.asarray(mu, dtype=np.float64) - mu_water) / (mu_water - mu_air)


# --------------------------------------------------------------------------- the case


def _num(name: str, value, lo=None, hi=None, *, lo_open=False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CTFamilyError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise CTFamilyError(f"{name} must be finite, got {value!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise CTFamilyError(f"{name} must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise CTFamilyError(f"{name} must be <= {hi:g}, got {v:g}")
    return v


def _vec(name: str, value, n: int, lo=None, hi=None, *, lo_open=False) -> tuple:
    try:
        items = tuple(value)
    except TypeError:
        raise CTFamilyError(f"{name} must be {n} numbers, got {value!r}") from None
    if len(items) != n:
        raise CTFamilyError(f"{name} must be {n} numbers, got {value!r}")
    return tuple(_num(f"{name}[{i}]", v, lo, hi, lo_open=lo_open) for i, v in enumerate(items))


def _choice(name: str, value, options) -> str:
    if value not in options:
        raise CTFamilyError(f"{name} must be one of {options}, got {value!r}")
    return value


@dataclass(frozen=True)
class CTCase:
    """One scanner-like breast CT of the family (every parameter; mm, keV).

    Parameters
    ----------
    case_id : str
        Name in tables and records.
    anatomy : {"synth", "superquadric"}
        The generator (module docstring).
    volume_ml : float
        Breast volume (skin included), 50-1500 mL.
    glandular_fraction : float
        Requested volumetric glandular fraction (fgt25/75/100 weighted 0.25/0.75/1), 0.01-0.7.
    skin_mm : float
        Skin thickness, 0.3-4 mm.
    spacing_mm : (3,) float
        CT voxel (dz, dy, dx), 0.1-1.5 mm each; slices are planes of constant x.
    label_voxel_mm : float
        ``"synth"`` only: the isotropic voxel synth builds the subject on before the
        partial-volume resampling onto the CT grid.
    energy_kev : float
        Effective energy of the tissue attenuation values, 20-150 keV.
    tissues : {"hammerstein", "icru44"}
        Glandular tissue: Hammerstein 1979 or ICRU-44 "breast"; adipose and skin ICRU-44.
    scale : {"hu", "hu1000", "hu10000", "mu_cm", "dicom"}
        CT-number scale (:func:`to_scale`).
    rescale_slope, rescale_intercept : float
        ``"dicom"``: ``HU = slope · stored + intercept``; the CT holds the stored integers
        (rounded, clipped to 0..65535).  Slope > 0.
    cupping : {"none", "poly", "exp"}
        Cupping model (:func:`cupping_profile`).
    cupping_centre : {"breast", "volume"}
        Radius about each slice's breast centroid, or about the array's in-plane centre.
    cupping_strength : float
        Cupping at the normalised radius 1 (the chest-wall slice's equivalent-circle
        radius), in units of the glandular-adipose contrast Δμ; -5..10.
    cupping_linear : float
        ``"poly"``: ``c(u) = A (u² + k u) / (1 + k)``, ``k > -1`` (seed-like shapes: k < 0).
    cupping_length : float
        ``"exp"``: ``c(u) = A (exp(u / λ) − 1) / (exp(1 / λ) − 1)``, λ > 0.
    noise : {"uniform", "chest_wall", "streaks", "correlated"}
        Noise profile (:func:`_noise`).
    noise_sigma : float
        Noise standard deviation (at the nipple for ``"chest_wall"``), units of Δμ, 0-5.
    noise_chest_wall_ratio : float
        ``"chest_wall"``: σ at the chest wall over σ at the tip (>= 1), linear in depth.
    noise_correlation_mm : float
        ``"correlated"``: length ℓ of the in-plane noise power spectrum
        ``NPS(k) ∝ |k| exp(−(π ℓ k)²)`` (peak at k = 1 / (π ℓ √2)).
    streak_sigma : float
        ``"streaks"``: standard deviation (units of Δμ) of the streak component, added to
        white noise of ``noise_sigma``.
    streak_count : int
        ``"streaks"``: number of streak directions per slice (1-64).
    psf_fwhm_mm : (3,) float
        Gaussian PSF FWHM along (z, y, x) (0: none); in-plane z, y, between slices x.
    offset_mm : (2,) float
        Breast centre minus the array's in-plane centre, (dz, dy) mm.
    fov_cut_mm : float
        The array ends this far inside the breast on its +y (lateral) side (0: whole breast).
    fov_pad_hu : float or None
        A circular reconstruction field of view (the slice's inscribed circle): outside it
        every voxel holds this HU (e.g. -3024, -1024) and the truth is air.  None: no circle.
    margin_mm : float
        Air around the breast's in-plane bounding box and beyond the nipple.
    sq_exponent, sq_profile, sq_projection, sq_aspect, sq_ptosis, sq_bulge, sq_lateral,
    nipple_mm : float
        ``"superquadric"`` shape (:func:`superquadric_labels`).
    fgt_scale_mm, fgt_skin_decay_mm, fat_margin_mm, chest_wall_margin_mm : float
        ``"superquadric"`` gland: the random field's band centre wavelength, the decay
        length of the gland density towards the skin, the subcutaneous and retromammary
        fat kept free of gland.
    fgt_level_fractions : (3,) float
        ``"superquadric"``: fractions of the FGT volume at 25 / 75 / 100 % (sum 1).
    """

    case_id: str = "case"
    anatomy: str = "superquadric"
    volume_ml: float = 300.0
    glandular_fraction: float = 0.2
    skin_mm: float = 1.45
    spacing_mm: tuple[float, float, float] = (0.3, 0.3, 0.5)
    label_voxel_mm: float = 0.5
    energy_kev: float = 50.0
    tissues: str = "hammerstein"
    scale: str = "hu"
    rescale_slope: float = 1.0
    rescale_intercept: float = -1024.0
    cupping: str = "none"
    cupping_centre: str = "breast"
    cupping_strength: float = 0.0
    cupping_linear: float = 0.0
    cupping_length: float = 0.3
    noise: str = "uniform"
    noise_sigma: float = 0.0
    noise_chest_wall_ratio: float = 2.0
    noise_correlation_mm: float = 0.5
    streak_sigma: float = 0.0
    streak_count: int = 8
    psf_fwhm_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_mm: tuple[float, float] = (0.0, 0.0)
    fov_cut_mm: float = 0.0
    fov_pad_hu: float | None = None
    margin_mm: float = 5.0
    sq_exponent: float = 2.0
    sq_profile: float = 2.0
    sq_projection: float = 1.0
    sq_aspect: float = 0.9
    sq_ptosis: float = 0.2
    sq_bulge: float = 0.15
    sq_lateral: float = 0.1
    nipple_mm: float = 4.0
    fgt_scale_mm: float = 8.0
    fgt_skin_decay_mm: float = 8.0
    fat_margin_mm: float = 2.0
    chest_wall_margin_mm: float = 4.0
    fgt_level_fractions: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self):
        s = object.__setattr__
        s(self, "case_id", str(self.case_id))
        _choice("anatomy", self.anatomy, ANATOMIES)
        _choice("tissues", self.tissues, TISSUE_SETS)
        _choice("scale", self.scale, SCALES)
        _choice("cupping", self.cupping, CUPPING_MODELS)
        _choice("cupping_centre", self.cupping_centre, CUPPING_CENTRES)
        _choice("noise", self.noise, NOISE_PROFILES)
        s(self, "volume_ml", _num("volume_ml", self.volume_ml, 50.0, 1500.0))
        s(
            self,
            "glandular_fraction",
            _num("glandular_fraction", self.glandular_fraction, 0.01, 0.7),
        )
        s(self, "skin_mm", _num("skin_mm", self.skin_mm, 0.3, 4.0))
        s(self, "spacing_mm", _vec("spacing_mm", self.spacing_mm, 3, 0.1, 1.5))
        lv = _num("label_voxel_mm", self.label_voxel_mm, 0.1, 1.5)
        if self.anatomy == "synth" and not lv < 2.0 * self.skin_mm:
            raise CTFamilyError(
                f"label_voxel_mm {lv:g} must be below twice skin_mm ({2 * self.skin_mm:g}) "
                "for synth to make any skin"
            )
        s(self, "label_voxel_mm", lv)
        s(self, "energy_kev", _num("energy_kev", self.energy_kev, 20.0, 150.0))
        s(self, "rescale_slope", _num("rescale_slope", self.rescale_slope, 0.0, lo_open=True))
        s(self, "rescale_intercept", _num("rescale_intercept", self.rescale_intercept))
        s(self, "cupping_strength", _num("cupping_strength", self.cupping_strength, -5.0, 10.0))
        s(self, "cupping_linear", _num("cupping_linear", self.cupping_linear, -1.0, lo_open=True))
        s(self, "cupping_length", _num("cupping_length", self.cupping_length, 0.0, lo_open=True))
        s(self, "noise_sigma", _num("noise_sigma", self.noise_sigma, 0.0, 5.0))
        s(
            self,
            "noise_chest_wall_ratio",
            _num("noise_chest_wall_ratio", self.noise_chest_wall_ratio, 1.0, 20.0),
        )
        s(
            self,
            "noise_correlation_mm",
            _num("noise_correlation_mm", self.noise_correlation_mm, 0.0, 10.0, lo_open=True),
        )
        s(self, "streak_sigma", _num("streak_sigma", self.streak_sigma, 0.0, 5.0))
        sc = _num("streak_count", self.streak_count, 1, 64)
        if sc != int(sc):
            raise CTFamilyError(f"streak_count must be an integer, got {self.streak_count!r}")
        s(self, "streak_count", int(sc))
        s(self, "psf_fwhm_mm", _vec("psf_fwhm_mm", self.psf_fwhm_mm, 3, 0.0, 5.0))
        s(self, "offset_mm", _vec("offset_mm", self.offset_mm, 2, -200.0, 200.0))
        s(self, "fov_cut_mm", _num("fov_cut_mm", self.fov_cut_mm, 0.0, 100.0))
        if self.fov_pad_hu is not None:
            s(self, "fov_pad_hu", _num("fov_pad_hu", self.fov_pad_hu, -5000.0, 5000.0))
        s(self, "margin_mm", _num("margin_mm", self.margin_mm, 0.0, 100.0))
        s(self, "sq_exponent", _num("sq_exponent", self.sq_exponent, 1.0, 8.0))
        s(self, "sq_profile", _num("sq_profile", self.sq_profile, 0.5, 8.0))
        s(self, "sq_projection", _num("sq_projection", self.sq_projection, 0.3, 3.0))
        s(self, "sq_aspect", _num("sq_aspect", self.sq_aspect, 0.4, 2.0))
        s(self, "sq_ptosis", _num("sq_ptosis", self.sq_ptosis, 0.0, 1.0))
        s(self, "sq_bulge", _num("sq_bulge", self.sq_bulge, -0.5, 0.5))
        s(self, "sq_lateral", _num("sq_lateral", self.sq_lateral, -0.5, 0.5))
        s(self, "nipple_mm", _num("nipple_mm", self.nipple_mm, 0.0, 15.0))
        s(self, "fgt_scale_mm", _num("fgt_scale_mm", self.fgt_scale_mm, 1.0, 50.0))
        s(
            self,
            "fgt_skin_decay_mm",
            _num("fgt_skin_decay_mm", self.fgt_skin_decay_mm, 0.0, 100.0, lo_open=True),
        )
        s(self, "fat_margin_mm", _num("fat_margin_mm", self.fat_margin_mm, 0.0, 20.0))
        s(
            self,
            "chest_wall_margin_mm",
            _num("chest_wall_margin_mm", self.chest_wall_margin_mm, 0.0, 30.0),
        )
        fr = _vec("fgt_level_fractions", self.fgt_level_fractions, 3, 0.0, 1.0)
        if abs(sum(fr) - 1.0) > 1e-6:
            raise CTFamilyError(f"fgt_level_fractions must sum to 1, got {fr}")
        s(self, "fgt_level_fractions", fr)

    def to_dict(self) -> dict:
        """JSON-ready dict of every field (tuples as lists)."""
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.spacing_mm))


# --------------------------------------------------------------------------- scale


def to_scale(mu_cm, case: CTCase, mu_water: float, mu_air: float) -> np.ndarray:
    """Linear attenuation (cm⁻¹) on the case's scale, float32 (closed form, affine).

    ``"hu"``: ``H = 1000 (μ − μ_w) / (μ_w − μ_air)``; ``"hu1000"``: ``H + 1000``;
    ``"hu10000"``: ``H + 10000``; ``"mu_cm"``: ``μ``; ``"dicom"``:
    ``round((H − intercept) / slope)`` clipped to 0..65535 (stored integers).
    """
    mu = np.asarray(mu_cm, dtype=np.float64)
    if case.scale == "mu_cm":
        return mu.astype(np.float32)
    h = hu_of_mu(mu, mu_water, mu_air)
    if case.scale == "hu":
        return h.astype(np.float32)
    if case.scale == "hu1000":
        return (h + 1000.0).astype(np.float32)
    if case.scale == "hu10000":
        return (h + 10000.0).astype(np.float32)
    stored = np.rint((h - case.rescale_intercept) / case.rescale_slope)
    return np.clip(stored, 0.0, 65535.0).astype(np.float32)


def _mu_of_hu(hu: float, mu_water: float, mu_air: float) -> float:
    return mu_water + hu * (mu_water - mu_air) / 1000.0


# --------------------------------------------------------------------------- artefacts


def cupping_profile(u, model: str, strength: float, linear: float = 0.0, length: float = 0.3):
    """Additive cupping at normalised radius ``u`` (same units as ``strength``), float64.

    ``"poly"``: ``A (u² + k u) / (1 + k)``; ``"exp"``: ``A (exp(u/λ) − 1) / (exp(1/λ) − 1)``;
    ``"none"``: 0.  Both are 0 at ``u = 0`` and ``A`` at ``u = 1``; ``u`` is clipped to 3.
    """
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 3.0)
    if model == "none" or strength == 0:
        return np.zeros_like(u)
    if model == "poly":
        return strength * (u * u + linear * u) / (1.0 + linear)
    if model == "exp":
        return strength * np.expm1(u / length) / math.expm1(1.0 / length)
    raise CTFamilyError(f"cupping must be one of {CUPPING_MODELS}, got {model!r}")


def _slice_centres(frac: np.ndarray, spacing, origin):
    """Per x-slice breast centroid (z, y) mm, equivalent-circle radius mm, has-breast; (nx,)."""
    dz, dy, _ = spacing
    z = origin[0] + dz * np.arange(frac.shape[0])
    y = origin[1] + dy * np.arange(frac.shape[1])
    w = frac.sum(axis=(0, 1), dtype=np.float64)
    has = w > 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        zc = np.einsum("kji,k->i", frac, z, dtype=np.float64) / w
        yc = np.einsum("kji,j->i", frac, y, dtype=np.float64) / w
    return np.where(has, zc, 0.0), np.where(has, yc, 0.0), np.sqrt(w * dz * dy / np.pi), has


def _apply_cupping(mu, frac, case: CTCase, dmu: float, spacing, origin) -> dict:
    """Add the cupping to ``mu`` in place (weighted by the breast fraction); its record."""
    zc, yc, radius, has = _slice_centres(frac, spacing, origin)
    r_norm = float(radius.max()) if has.any() else 1.0
    if case.cupping_centre == "volume":
        zc = np.full_like(zc, origin[0] + 0.5 * spacing[0] * (mu.shape[0] - 1))
        yc = np.full_like(yc, origin[1] + 0.5 * spacing[1] * (mu.shape[1] - 1))
    rec = {
        "normalising_radius_mm": r_norm,
        "centre_zy_mm_chest_wall": [float(zc[0]), float(yc[0])],
        "amplitude_cm": case.cupping_strength * dmu,
    }
    if case.cupping == "none" or case.cupping_strength == 0 or not has.any():
        return rec
    z = origin[0] + spacing[0] * np.arange(mu.shape[0])
    y = origin[1] + spacing[1] * np.arange(mu.shape[1])
    amp = case.cupping_strength * dmu
    for k0 in range(0, mu.shape[0], 32):  # z chunks: bounded memory
        k1 = min(k0 + 32, mu.shape[0])
        dzz = (z[k0:k1, None, None] - zc[None, None, :]) ** 2
        dyy = (y[None, :, None] - yc[None, None, :]) ** 2
        u = np.sqrt(dzz + dyy) / r_norm
        c = cupping_profile(u, case.cupping, amp, case.cupping_linear, case.cupping_length)
        mu[k0:k1] += (frac[k0:k1] * c).astype(np.float32)
    return rec


def _ramp_filter(shape2, spacing2, ell_mm: float) -> tuple[np.ndarray, float]:
    """In-plane amplitude filter sqrt(NPS) on the rfft2 grid and its exact variance gain."""
    kz = np.fft.fftfreq(shape2[0], d=spacing2[0])
    ky_full = np.fft.fftfreq(shape2[1], d=spacing2[1])
    ky = np.fft.rfftfreq(shape2[1], d=spacing2[1])

    def amp(ky_):
        k = np.sqrt(kz[:, None] ** 2 + ky_[None, :] ** 2)
        return np.sqrt(k * np.exp(-((np.pi * ell_mm * k) ** 2)))

    gain = float(np.mean(amp(ky_full) ** 2))  # Parseval, orthonormal transforms
    return amp(ky), gain


def _noise(shape, case: CTCase, spacing, x_mm, length_mm, rng) -> tuple[np.ndarray, dict]:
    """Zero-mean noise in units of Δμ, (nz, ny, nx) float32, and its record.

    * ``uniform``: white, σ = ``noise_sigma``;
    * ``chest_wall``: white, σ(x) = σ (1 + (ρ − 1)(1 − clip(x / L, 0, 1))), ρ the
      chest-wall ratio, L the breast length;
    * ``streaks``: white σ plus, in every slice, ``streak_count`` families of straight
      streaks (a random value per 1-voxel-wide band of ``z cos α + y sin α`` at random
      angles α), std ``streak_sigma`` in total;
    * ``correlated``: in-plane coloured noise, ``NPS(k) ∝ |k| exp(−(π ℓ k)²)``
      (ramp filter with Gaussian apodisation, as filtered back-projection gives),
      independent between slices, normalised to σ exactly in expectation.
    """
    sig = case.noise_sigma
    rec = {"profile": case.noise, "sigma_rel": sig}
    out = np.zeros(shape, dtype=np.float32)
    if case.noise == "correlated":
        if sig > 0:
            w = rng.standard_normal(shape, dtype=np.float32)
            h, gain = _ramp_filter(shape[:2], spacing[:2], case.noise_correlation_mm)
            f = sfft.rfftn(w, axes=(0, 1), norm="ortho", workers=1)
            del w
            f *= (h / math.sqrt(gain)).astype(np.float32)[:, :, None]
            out = sfft.irfftn(f, s=shape[:2], axes=(0, 1), norm="ortho", workers=1)
            out = np.ascontiguousarray(out, dtype=np.float32) * np.float32(sig)
            rec["nps"] = "|k| exp(-(pi l k)^2)"
        return out, rec
    if sig > 0:
        out = rng.standard_normal(shape, dtype=np.float32)
        if case.noise == "chest_wall":
            t = np.clip(np.asarray(x_mm) / max(length_mm, 1e-9), 0.0, 1.0)
            prof = sig * (1.0 + (case.noise_chest_wall_ratio - 1.0) * (1.0 - t))
            out *= prof.astype(np.float32)[None, None, :]
            rec["sigma_rel_chest_wall"] = float(prof[0])
        else:
            out *= np.float32(sig)
    if case.noise == "streaks" and case.streak_sigma > 0:
        nz, ny, nx = shape
        z = spacing[0] * np.arange(nz)
        y = spacing[1] * np.arange(ny)
        h = min(spacing[0], spacing[1])
        m = case.streak_count
        angles = rng.uniform(0.0, np.pi, size=(m,))
        amp = np.float32(case.streak_sigma / math.sqrt(m))
        for a in angles:  # one direction at a time: a gather from a (bands, slices) table
            p = z[:, None] * math.cos(a) + y[None, :] * math.sin(a)
            band = np.floor((p - p.min()) / h).astype(np.int64)
            table = rng.standard_normal((int(band.max()) + 1, nx), dtype=np.float32)
            out += amp * table[band]
        rec["streak_angles_rad"] = [float(a) for a in angles]
        rec["streak_sigma_rel"] = case.streak_sigma
    return out, rec


# --------------------------------------------------------------------------- grids


def _grid_axis(lo: float, hi: float, h: float, anchor: float) -> tuple[float, int]:
    """First voxel centre (on ``anchor + k h``) and count covering [lo, hi]."""
    k0 = math.floor((lo - anchor) / h)
    k1 = math.ceil((hi - anchor) / h)
    return anchor + k0 * h, int(k1 - k0 + 1)


def _ct_grid(case: CTCase, bbox_zy, length_x, anchors):
    """Shape and origin of the case's CT grid (phantom frame) for a breast bounding box.

    ``bbox_zy`` = ((z_lo, z_hi), (y_lo, y_hi)) mm; x runs from 0 (the chest wall face) to
    the nipple plus the margin.  The in-plane window is the box plus the margin, widened to
    put the box centre at ``offset_mm`` from the window centre, then cut on +y.
    """
    m = case.margin_mm
    shape, origin = [], []
    for ax, (lo, hi) in enumerate(bbox_zy):
        c = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo) + m + abs(case.offset_mm[ax])
        centre = c - case.offset_mm[ax]
        lo_w, hi_w = centre - half, centre + half
        if ax == 1 and case.fov_cut_mm > 0:
            hi_w = hi - case.fov_cut_mm
        o, n = _grid_axis(lo_w, hi_w, case.spacing_mm[ax], anchors[ax])
        shape.append(n)
        origin.append(o)
    hx = case.spacing_mm[2]
    nx = int(math.ceil((length_x + m) / hx))
    shape.append(nx)
    origin.append(0.5 * hx)
    return tuple(shape), tuple(origin)


# --------------------------------------------------------------------------- anatomy


def _superquadric_inside(case: CTCase, r0: float, z, y, x) -> np.ndarray:
    """Inside test of the superquadric breast of chest-wall radius ``r0`` (broadcast arrays)."""
    c = case
    length = c.sq_projection * r0
    t = np.clip(x / length, 0.0, 1.0)
    prof = np.sqrt(np.clip(1.0 - t**c.sq_profile, 0.0, None))
    zc = -c.sq_ptosis * r0 * t * t
    dz = z - zc
    dy = y - 0.0 * t
    a = r0 * np.where(dy > 0, 1.0 + c.sq_lateral, 1.0 - c.sq_lateral) * prof
    b = c.sq_aspect * r0 * np.where(dz < 0, 1.0 + c.sq_bulge, 1.0 - c.sq_bulge) * prof
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.abs(dy / a) ** c.sq_exponent + np.abs(dz / b) ** c.sq_exponent
    inside = (x >= 0) & (x <= length) & (f <= 1.0)
    if c.nipple_mm > 0:
        zt = -c.sq_ptosis * r0
        rn = c.nipple_mm
        tip = ((x - length) / rn) ** 2 + ((z - zt) ** 2 + y**2) / rn**2 <= 1.0
        inside = inside | (tip & (x >= 0))
    return inside


def _superquadric_extent(case: CTCase, r0: float):
    """Bounding box ((z_lo, z_hi), (y_lo, y_hi)) mm and length (x of the tip) mm."""
    c = case
    length = c.sq_projection * r0
    z_lo = min(-c.sq_aspect * r0 * (1 + c.sq_bulge), -c.sq_ptosis * r0 - c.nipple_mm)
    z_hi = c.sq_aspect * r0 * (1 - c.sq_bulge)
    y_lo, y_hi = -r0 * (1 - c.sq_lateral), r0 * (1 + c.sq_lateral)
    return ((z_lo, z_hi), (y_lo, y_hi)), length + c.nipple_mm


def _superquadric_radius(case: CTCase) -> float:
    """Chest-wall radius r0 giving ``volume_ml`` (volume measured on a coarse grid, 2 passes)."""
    r0 = 60.0
    for _ in range(3):
        (zb, yb), lx = _superquadric_extent(case, r0)
        h = max(r0 / 60.0, 0.3)
        z = np.arange(zb[0] - h, zb[1] + h, h)[:, None, None]
        y = np.arange(yb[0] - h, yb[1] + h, h)[None, :, None]
        x = (np.arange(0.0, lx + h, h) + 0.5 * h)[None, None, :]
        vol = float(_superquadric_inside(case, r0, z, y, x).sum()) * h**3 / 1e3
        r0 *= (case.volume_ml / max(vol, 1e-9)) ** (1.0 / 3.0)
    return r0


def _band_limited_field(shape, spacing, scale_mm: float, rng) -> np.ndarray:
    """Unit-variance Gaussian random field, power in a band about |k| = 1 / scale_mm, float32.

    White noise on a coarse grid (spacing ~ scale / 6, at most 1 mm), filtered by
    ``exp(−(|k| − k0)² / (2 (0.3 k0)²))``, normalised to std 1, then interpolated onto the
    grid linearly along each axis (separable).
    """
    hc = min(1.0, scale_mm / 6.0)
    ext = [n * h for n, h in zip(shape, spacing, strict=True)]
    nc = [int(math.ceil(e / hc)) + 2 for e in ext]
    w = rng.standard_normal(nc, dtype=np.float32)
    f = sfft.rfftn(w, workers=1)
    k0 = 1.0 / scale_mm
    kk = [np.fft.fftfreq(n, d=hc) for n in nc[:2]] + [np.fft.rfftfreq(nc[2], d=hc)]
    k = np.sqrt(kk[0][:, None, None] ** 2 + kk[1][None, :, None] ** 2 + kk[2][None, None, :] ** 2)
    f *= np.exp(-((k - k0) ** 2) / (2.0 * (0.3 * k0) ** 2)).astype(np.float32)
    g = sfft.irfftn(f, s=nc, workers=1).astype(np.float32)
    g -= g.mean()
    g /= max(float(g.std()), 1e-12)
    for ax in range(3):  # linear interpolation onto the fine grid, one axis at a time
        pos = (np.arange(shape[ax]) + 0.5) * spacing[ax] / hc
        i0 = np.clip(np.floor(pos).astype(np.int64), 0, nc[ax] - 2)
        fr = (pos - i0).astype(np.float32)
        sh = [1, 1, 1]
        sh[ax] = -1
        g = np.take(g, i0, axis=ax) * (1 - fr.reshape(sh)) + np.take(
            g, i0 + 1, axis=ax
        ) * fr.reshape(sh)
    return np.ascontiguousarray(g, dtype=np.float32)


def _depth_mm(mask: np.ndarray, spacing) -> np.ndarray:
    """Depth below the outer surface (mm) of each voxel of ``mask``, not counting the x = 0 face.

    Euclidean distance to the nearest outside voxel centre minus half the mean voxel
    (the surface lies about midway between the last inside and the first outside
    centre); the mask is continued behind the chest wall (first slice repeated), so the
    cut face is no surface.  float32, 0 outside.
    """
    pad = int(math.ceil(6.0 / spacing[2])) + 1
    padded = np.concatenate([np.repeat(mask[:, :, :1], pad, axis=2), mask], axis=2)
    d = ndimage.distance_transform_edt(padded, sampling=spacing)[:, :, pad:]
    h = float(np.prod(spacing)) ** (1.0 / 3.0)
    return np.where(mask, np.maximum(d - 0.5 * h, 0.0), 0.0).astype(np.float32)


def _assign_levels(score, candidate, n_breast, gf, fractions):
    """FGT voxel indices by descending score, counts (n_g, n75+, n100) and the level shift.

    The count ``n_g`` gives the glandular fraction ``gf`` with the level mix
    ``fractions``; when the candidate region is too small for it the mix is shifted
    towards fgt100 (``f' = (1 − s) f + s (0, 0, 1)``, the smallest ``s`` that fits), and a
    request the region cannot hold even at fgt100 is refused.
    """
    f25, f75, f100 = fractions
    idx = np.flatnonzero(candidate.reshape(-1))
    need = gf * n_breast  # glandular weight to place
    wbar = 0.25 * f25 + 0.75 * f75 + 1.0 * f100
    shift = 0.0
    if need > wbar * idx.size:
        if need > idx.size:
            raise CTFamilyError(
                f"glandular_fraction {gf:g} does not fit: the gland region (deeper than skin "
                f"+ fat margin, beyond the chest-wall margin) is {idx.size / n_breast:.3f} of "
                "the breast; lower it or thin the skin / margins"
            )
        shift = (need / idx.size - wbar) / (1.0 - wbar)
        f25, f75, f100 = (1 - shift) * f25, (1 - shift) * f75, (1 - shift) * f100 + shift
        wbar = 0.25 * f25 + 0.75 * f75 + 1.0 * f100
    n_g = min(int(round(need / wbar)), idx.size)
    s = score.reshape(-1)[idx]
    top = np.argpartition(-s, n_g)[:n_g] if n_g < idx.size else np.arange(idx.size)
    top = top[np.argsort(-s[top], kind="stable")]
    n75, n100 = int(round((f75 + f100) * n_g)), int(round(f100 * n_g))
    return idx[top], n_g, n75, n100, shift


def superquadric_labels(case: CTCase, rng: np.random.Generator):
    """The second generator's truth on the case's CT grid: (labels, origin, info).

    Shape (phantom frame, mm): at depth ``t = x / L`` (``L = sq_projection · r0``) the
    cross-section is the superellipse ``|Δy / a|^n + |Δz / b|^n <= 1`` (``n = sq_exponent``)
    about the centre line ``z_c = −sq_ptosis · r0 · t²`` (a drooping, ptotic breast), with
    ``a = r0 (1 ± sq_lateral) P(t)`` (lateral side wider for +), ``b = sq_aspect · r0 (1 ±
    sq_bulge) P(t)`` (the lower pole fuller for +) and ``P(t) = sqrt(1 − t^p)``
    (``p = sq_profile``); a spherical nipple of radius ``nipple_mm`` at the tip.  ``r0`` is
    scaled so the volume is ``volume_ml``.  Skin: breast voxels less than ``skin_mm`` deep
    (:func:`_depth_mm`).  Gland: a unit band-limited Gaussian random field ``G`` (band
    about wavelength ``fgt_scale_mm``) plus ``2 (w − 1)``, ``w = 1 − exp(−(d − d0) /
    fgt_skin_decay_mm)`` (d the depth, d0 = skin + fat margin: the density falls towards
    the skin); the highest-scoring voxels of the candidate region (deeper than d0, beyond
    the chest-wall margin) become FGT, the count set so that the glandular fraction is the
    requested one, the levels nested upper sets in ``fgt_level_fractions`` (shifted towards
    fgt100 when the region is too small for the request: ``info["fgt_level_shift"]``).
    """
    c = case
    r0 = _superquadric_radius(c)
    bbox, lx = _superquadric_extent(c, r0)
    shape, origin = _ct_grid(c, bbox, lx, anchors=(0.0, 0.0))
    sp = c.spacing_mm
    z = (origin[0] + sp[0] * np.arange(shape[0]))[:, None, None]
    y = (origin[1] + sp[1] * np.arange(shape[1]))[None, :, None]
    x = (origin[2] + sp[2] * np.arange(shape[2]))[None, None, :]
    mask = np.empty(shape, dtype=bool)
    for k0 in range(0, shape[0], 32):
        mask[k0 : k0 + 32] = _superquadric_inside(c, r0, z[k0 : k0 + 32], y, x)
    depth = _depth_mm(mask, sp)
    d0 = c.skin_mm + c.fat_margin_mm
    skin = mask & (depth < c.skin_mm)
    candidate = mask & (depth >= d0) & (x >= c.chest_wall_margin_mm)
    score = _band_limited_field(shape, sp, c.fgt_scale_mm, rng)
    score += np.float32(2.0) * (
        -np.exp(-np.maximum(depth - d0, 0.0) / np.float32(c.fgt_skin_decay_mm))
    )
    n_breast = int(mask.sum())
    gidx, n_g, n75, n100, shift = _assign_levels(
        score, candidate, n_breast, c.glandular_fraction, c.fgt_level_fractions
    )
    del score, depth
    labels = np.zeros(shape, dtype=np.uint8)
    labels[mask] = 2
    flat = labels.reshape(-1)
    flat[gidx] = 3
    flat[gidx[:n75]] = 4
    flat[gidx[:n100]] = 5
    labels[skin] = 1
    info = {
        "chest_wall_radius_mm": r0,
        "length_mm": lx,
        "fgt_candidate_voxels": int(candidate.sum()),
        "fgt_voxels": n_g,
        "fgt_level_shift": shift,
    }
    return labels, origin, info


def _synth_case(case: CTCase, mu_lut: np.ndarray, mu_air: float, seed_int: int):
    """μ (partial volume), breast fraction, truth labels and origin on the CT grid (synth)."""
    from phantomgen.subject.synth import SubjectParams, synthesize

    c = case
    sp_in = SubjectParams.draw(
        seed_int, volume_ml=c.volume_ml, glandular_fraction=c.glandular_fraction, skin_mm=c.skin_mm
    )
    lab = synthesize(sp_in, c.label_voxel_mm, seed_int)
    h = c.label_voxel_mm
    labels = np.asarray(lab.labels)
    # the label volume's outer corner, and its breast's bounding box
    corner = [o - 0.5 * h for o in lab.origin_mm]
    nz = np.flatnonzero(labels.any(axis=(1, 2)))
    ny = np.flatnonzero(labels.any(axis=(0, 2)))
    nx = np.flatnonzero(labels.any(axis=(0, 1)))
    bbox = (
        (corner[0] + h * nz[0], corner[0] + h * (nz[-1] + 1)),
        (corner[1] + h * ny[0], corner[1] + h * (ny[-1] + 1)),
    )
    length = corner[2] + h * (nx[-1] + 1)
    sp = c.spacing_mm
    # the resampled grid starts at the label corner: anchor the CT grid on its centres
    anchors = tuple(corner[k] + 0.5 * sp[k] for k in range(2))
    shape, origin = _ct_grid(c, bbox, length, anchors)
    mu0 = resample_box(mu_lut[labels], lab.spacing_mm, sp, background=mu_air)
    fr0 = resample_box((labels > 0).astype(np.float32), lab.spacing_mm, sp, background=0.0)
    o0 = [corner[k] + 0.5 * sp[k] for k in range(3)]
    # place the resampled arrays into the CT grid by integer shifts (same lattice)
    mu = np.full(shape, mu_air, dtype=np.float32)
    frac = np.zeros(shape, dtype=np.float32)
    src, dst = [], []
    for k in range(3):
        off = int(round((origin[k] - o0[k]) / sp[k]))  # CT index 0 is resampled index off
        a0, a1 = max(off, 0), min(off + shape[k], mu0.shape[k])
        src.append(slice(a0, a1))
        dst.append(slice(a0 - off, a1 - off))
    mu[tuple(dst)] = mu0[tuple(src)]
    frac[tuple(dst)] = fr0[tuple(src)]
    from phantomgen.subject.segment.evaluation import truth_on_grid

    truth = truth_on_grid(lab, shape, sp, origin)
    info = {
        "synth_params": sp_in.to_dict(),
        "label_shape": list(labels.shape),
        "glandular_fraction_label_grid": glandular_fraction(labels),
    }
    return mu, frac, truth, origin, info


# --------------------------------------------------------------------------- make_case


def _seed_int(seed) -> int:
    if isinstance(seed, (int, np.integer)):
        return int(seed)
    raise CTFamilyError(f"seed must be an integer, got {seed!r}")


def make_case(case: CTCase, seed: int):
    """Make one CT of the family with its truth.

    Parameters
    ----------
    case : CTCase
    seed : int
        Anatomy and noise seed; the same case and seed give identical bytes.

    Returns
    -------
    ct : CTVolume
        (nz, ny, nx) float32 on the case's scale, phantom frame, identity direction,
        ``metadata``: ``source``, ``case``, ``seed``, ``slice_axis = 2``, ``scale``,
        the tissue values, and for ``"dicom"`` ``RescaleSlope`` / ``RescaleIntercept``.
    truth : LabelVolume
        Seed classes on the CT grid (same shape, spacing, origin).
    record : dict
        The case, tissue μ and values on the scale, the truth's glandular fraction and
        label counts, breast volume, cupping and noise records, generator info.
    """
    c = case
    seed = _seed_int(seed)
    rng_anat, rng_noise = np.random.default_rng(seed).spawn(2)
    mus = tissue_mu(c.energy_kev, c.tissues)
    mu_a, mu_g = mus["adipose"], mus["glandular"]
    dmu = mu_g - mu_a
    lut = np.full(256, mus["air"], dtype=np.float32)
    lut[1] = mus["skin"]
    for k in (2, 3, 4, 5):
        lut[k] = mu_a + GLANDULAR_WEIGHTS[k] * dmu
    sp = c.spacing_mm
    gen_info: dict
    if c.anatomy == "superquadric":
        truth, origin, gen_info = superquadric_labels(c, rng_anat)
        mu = lut[truth]
        frac = (truth > 0).astype(np.float32)
    else:
        mu, frac, truth, origin, gen_info = _synth_case(c, lut, mus["air"], seed)
    x_mm = origin[2] + sp[2] * np.arange(truth.shape[2])
    has = truth.any(axis=(0, 1))
    length = float(x_mm[has].max() + 0.5 * sp[2]) if has.any() else 0.0

    cup = _apply_cupping(mu, frac, c, dmu, sp, origin)
    del frac
    if any(f > 0 for f in c.psf_fwhm_mm):
        mu = gaussian_blur(mu, c.psf_fwhm_mm, sp)
    noise, noise_rec = _noise(mu.shape, c, sp, x_mm, length, rng_noise)
    if noise.any():
        noise *= np.float32(dmu)
        mu += noise
    del noise
    truth = np.array(truth, dtype=np.uint8)
    fov = None
    if c.fov_pad_hu is not None:
        zz = np.arange(mu.shape[0]) - 0.5 * (mu.shape[0] - 1)
        yy = np.arange(mu.shape[1]) - 0.5 * (mu.shape[1] - 1)
        rr = min(mu.shape[0] * sp[0], mu.shape[1] * sp[1]) / 2.0
        out = ((zz[:, None] * sp[0]) ** 2 + (yy[None, :] * sp[1]) ** 2) > rr**2
        mu[out] = _mu_of_hu(c.fov_pad_hu, mus["water"], mus["air"])
        truth[out] = 0
        fov = {"radius_mm": rr, "outside_voxels_per_slice": int(out.sum())}
    values = to_scale(mu, c, mus["water"], mus["air"])
    del mu

    tissue_values = {k: float(to_scale(v, c, mus["water"], mus["air"])) for k, v in mus.items()}
    tissue_hu = {k: float(hu_of_mu(v, mus["water"], mus["air"])) for k, v in mus.items()}
    meta = {
        "source": "phantomgen.subject.ctfamily",
        "software": {"phantomgen": __version__},
        "case": c.to_dict(),
        "seed": seed,
        "slice_axis": 2,
        "frame": "phantom (chest wall x = 0, nipple +x); world = phantom frame",
        "scale": c.scale,
        "tissue_values": tissue_values,
    }
    if c.scale == "dicom":
        meta["RescaleSlope"] = c.rescale_slope
        meta["RescaleIntercept"] = c.rescale_intercept
    ct = CTVolume(values, sp, origin, np.eye(3), meta)
    tv = LabelVolume(truth, sp, origin)
    counts = np.bincount(truth.reshape(-1), minlength=6)
    record = {
        "case": c.to_dict(),
        "seed": seed,
        "shape": list(truth.shape),
        "voxels": int(truth.size),
        "tissue_mu_cm": mus,
        "tissue_hu": tissue_hu,
        "tissue_values": tissue_values,
        "contrast_mu_cm": dmu,
        "truth": {
            "glandular_fraction": glandular_fraction(truth),
            "label_counts": {int(k): int(n) for k, n in enumerate(counts)},
            "breast_ml": float(counts[1:].sum() * c.voxel_volume_mm3 / 1e3),
            "breast_length_mm": length,
        },
        "cupping": cup,
        "noise": noise_rec,
        "fov_circle": fov,
        "generator": gen_info,
    }
    return ct, tv, record


# --------------------------------------------------------------------------- the family


def _fit_volume(volume_ml: float, spacing, max_voxels: float) -> float:
    """``volume_ml`` reduced so that the CT grid stays below about ``max_voxels``.

    The grid is about 2.6 times the breast volume (the bounding box of a half
    ellipsoid is 1.9 times it, plus margins).
    """
    cap = max_voxels * float(np.prod(spacing)) / 2.6 / 1e3
    return float(min(volume_ml, max(cap, 60.0)))


#: Skin thickness in breast CT, mean and standard deviation, mm (Huang et al., Med Phys
#: 35(4):1199, 2008: 1.45 ± 0.30 mm; on another scanner Vedantham et al., Med Phys 2013,
#: doi:10.1118/1.4793257: 1.44 ± 0.25 mm, range 0.87-2.34 mm, 137 breasts); the range.
SKIN_MEAN_SD_MM = (1.45, 0.30)
SKIN_RANGE_MM = (0.8, 2.5)


def _draw_skin(rng: np.random.Generator) -> float:
    """A skin thickness (mm, 0.01 mm steps) from Huang et al.'s distribution, clipped."""
    m, sd = SKIN_MEAN_SD_MM
    return round(float(np.clip(rng.normal(m, sd), *SKIN_RANGE_MM)), 2)


def family(n: int = 24, seed: int = 0, *, max_voxels: float = 20e6) -> list[CTCase]:
    """``n`` (>= 24) varied CT cases; the first 24 are a fixed design, the rest drawn.

    The fixed design crosses each scanner property with the others so that every value
    appears (module docstring): both generators (12 each), every scale, cupping model and
    centre, noise profile, anisotropic blur, off-centre and cut breasts, a padded circular
    field of view, voxels 0.2-0.5 mm (anisotropic), skin 0.8-2.5 mm, glandular fraction
    5-60 %.  The skin of the cases that do not test a thin or thick skin is drawn from
    Huang et al.'s 1.45 ± 0.30 mm (:data:`SKIN_MEAN_SD_MM`), so a rule that assumes
    1.45 mm is not handed the truth.  Shape and texture parameters are drawn from
    ``seed``; volumes are capped so a case is about ``max_voxels`` at most (200-500 mL
    at 0.3-0.5 mm).
    """
    n = int(n)
    if n < 24:
        raise CTFamilyError(f"family needs n >= 24 cases, got {n}")
    rng = np.random.default_rng(seed)
    # skin: the design's thin / thick / seed-like values, else drawn from Huang et al.'s
    # breast-CT measurement (own stream, so the other draws do not move)
    rng_skin = np.random.default_rng([seed, 1])
    # id, anatomy, volume, gf, skin (None: drawn), spacing, scale, cupping, centre, strength,
    # noise, sigma, psf (z, y, x), offset (z, y), cut, pad
    design = [
        ("sq-hu-plain", "superquadric", 300, 0.20, None, (0.4, 0.4, 0.5), "hu", "none", "breast", 0.0, "uniform", 0.15, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sy-hu10000-seedlike", "synth", 300, 0.20, 1.5, (0.3, 0.3, 0.5), "hu10000", "poly", "breast", 1.5, "chest_wall", 0.2, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sy-hu10000-volcentre", "synth", 350, 0.15, None, (0.3, 0.3, 0.5), "hu10000", "poly", "volume", 1.5, "chest_wall", 0.25, (0.6, 0.6, 1.2), (8, -10), 0, None),  # noqa: E501
        ("sq-hu1000-exp", "superquadric", 400, 0.10, 1.2, (0.4, 0.4, 0.4), "hu1000", "exp", "breast", 2.0, "uniform", 0.2, (0.6, 0.6, 0.6), (0, 0), 0, None),  # noqa: E501
        ("sq-mu-cw", "superquadric", 250, 0.30, 2.0, (0.3, 0.3, 0.5), "mu_cm", "poly", "breast", 1.0, "chest_wall", 0.2, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sy-mu-streaks", "synth", 300, 0.25, None, (0.35, 0.35, 0.5), "mu_cm", "none", "breast", 0.0, "streaks", 0.15, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sq-dicom-corr", "superquadric", 350, 0.20, None, (0.4, 0.4, 0.5), "dicom", "poly", "volume", 1.0, "correlated", 0.25, (0.4, 0.4, 0.8), (0, 0), 0, -3024.0),  # noqa: E501
        ("sy-dicom-pad", "synth", 300, 0.20, None, (0.3, 0.3, 0.5), "dicom", "exp", "breast", 1.5, "uniform", 0.2, (0.5, 0.5, 1.0), (0, 0), 0, -1024.0),  # noqa: E501
        ("sq-hu-dense60", "superquadric", 200, 0.60, None, (0.3, 0.3, 0.5), "hu", "poly", "breast", 1.0, "uniform", 0.15, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sy-hu-dense50", "synth", 250, 0.50, None, (0.3, 0.3, 0.5), "hu", "poly", "breast", 1.0, "uniform", 0.15, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sq-hu1000-fatty5", "superquadric", 450, 0.05, None, (0.45, 0.45, 0.5), "hu1000", "none", "breast", 0.0, "uniform", 0.15, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sy-hu1000-fatty6", "synth", 450, 0.06, None, (0.45, 0.45, 0.5), "hu1000", "poly", "breast", 1.0, "chest_wall", 0.15, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sq-hu-thinskin", "superquadric", 200, 0.20, 0.8, (0.25, 0.25, 0.4), "hu", "none", "breast", 0.0, "uniform", 0.15, (0.4, 0.4, 0.8), (0, 0), 0, None),  # noqa: E501
        ("sy-hu10000-thinskin", "synth", 200, 0.20, 0.8, (0.25, 0.25, 0.5), "hu10000", "poly", "breast", 1.0, "uniform", 0.15, (0.4, 0.4, 0.8), (0, 0), 0, None),  # noqa: E501
        ("sq-hu-thickskin", "superquadric", 350, 0.20, 2.5, (0.4, 0.4, 0.5), "hu", "poly", "breast", 1.0, "uniform", 0.2, (0.6, 0.6, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sy-mu-thickskin", "synth", 350, 0.20, 2.5, (0.4, 0.4, 0.5), "mu_cm", "poly", "volume", 1.0, "uniform", 0.2, (0.6, 0.6, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sq-hu1000-offcentre", "superquadric", 300, 0.20, None, (0.4, 0.4, 0.5), "hu1000", "poly", "volume", 2.0, "uniform", 0.2, (0.5, 0.5, 1.0), (15, 20), 0, None),  # noqa: E501
        ("sy-hu-cut", "synth", 300, 0.20, None, (0.4, 0.4, 0.5), "hu", "poly", "breast", 1.0, "uniform", 0.2, (0.5, 0.5, 1.0), (0, 0), 10, None),  # noqa: E501
        ("sq-dicom-cut-pad", "superquadric", 350, 0.15, None, (0.4, 0.4, 0.5), "dicom", "exp", "volume", 1.5, "chest_wall", 0.2, (0.5, 0.5, 1.0), (0, 5), 8, -3024.0),  # noqa: E501
        ("sq-hu-fine02", "superquadric", 200, 0.25, None, (0.2, 0.2, 0.5), "hu", "poly", "breast", 1.0, "uniform", 0.2, (0.4, 0.4, 1.0), (0, 0), 0, None),  # noqa: E501
        ("sy-hu10000-coarse05", "synth", 400, 0.25, None, (0.5, 0.5, 0.5), "hu10000", "poly", "breast", 1.0, "uniform", 0.2, (0.8, 0.8, 0.8), (0, 0), 0, None),  # noqa: E501
        ("sq-mu-slicesblur", "superquadric", 300, 0.20, None, (0.3, 0.3, 0.5), "mu_cm", "none", "breast", 0.0, "uniform", 0.15, (0.3, 0.3, 2.0), (0, 0), 0, None),  # noqa: E501
        ("sy-hu-inplaneblur", "synth", 300, 0.20, None, (0.3, 0.3, 0.5), "hu", "none", "breast", 0.0, "correlated", 0.3, (1.2, 1.2, 0.5), (0, 0), 0, None),  # noqa: E501
        ("sq-hu10000-strong", "superquadric", 300, 0.30, None, (0.35, 0.35, 0.5), "hu10000", "poly", "breast", 3.0, "streaks", 0.2, (0.5, 0.5, 1.0), (0, 0), 0, None),  # noqa: E501
    ]  # fmt: skip
    cases = []
    for i, (
        cid,
        anat,
        vol,
        gf,
        skin,
        sp,
        scale,
        cup,
        centre,
        strength,
        noise,
        sig,
        psf,
        off,
        cut,
        pad,
    ) in enumerate(design):
        if skin is None:
            skin = _draw_skin(rng_skin)
        extra = _draw_shape(rng)
        extra.update(
            energy_kev=float(rng.uniform(40.0, 65.0)),
            tissues="icru44" if i % 3 == 2 else "hammerstein",
            cupping_linear=float(rng.uniform(-0.5, 0.5)),
            cupping_length=float(rng.uniform(0.25, 0.6)),
            noise_chest_wall_ratio=float(rng.uniform(1.5, 2.5)),
            noise_correlation_mm=float(rng.uniform(0.3, 0.8)),
            streak_sigma=0.15 if noise == "streaks" else 0.0,
            streak_count=int(rng.integers(4, 16)),
            rescale_slope=float(rng.choice([0.25, 0.5, 1.0])),
            rescale_intercept=float(rng.choice([-1024.0, -2048.0, -1200.0])),
            label_voxel_mm=0.4 if skin < 1.0 else 0.5,
        )
        if anat == "superquadric" and i % 2 == 0:
            extra["fgt_level_fractions"] = (0.2, 0.3, 0.5)
        cases.append(
            CTCase(
                case_id=f"{i:02d}-{cid}",
                anatomy=anat,
                volume_ml=_fit_volume(vol, sp, max_voxels),
                glandular_fraction=gf,
                skin_mm=skin,
                spacing_mm=sp,
                scale=scale,
                cupping=cup,
                cupping_centre=centre,
                cupping_strength=strength,
                noise=noise,
                noise_sigma=sig,
                psf_fwhm_mm=psf,
                offset_mm=off,
                fov_cut_mm=cut,
                fov_pad_hu=pad,
                **extra,
            )
        )
    for i in range(24, n):  # beyond the design: everything drawn
        sp_in = float(rng.uniform(0.2, 0.5))
        sp = (sp_in, sp_in, float(rng.uniform(max(sp_in, 0.3), 0.6)))
        skin = float(rng.uniform(0.8, 2.5))
        extra = _draw_shape(rng)
        cases.append(
            CTCase(
                case_id=f"{i:02d}-drawn",
                anatomy=str(rng.choice(ANATOMIES)),
                volume_ml=_fit_volume(float(rng.uniform(200, 500)), sp, max_voxels),
                glandular_fraction=float(rng.uniform(0.05, 0.6)),
                skin_mm=skin,
                spacing_mm=sp,
                label_voxel_mm=0.4 if skin < 1.0 else 0.5,
                energy_kev=float(rng.uniform(40.0, 65.0)),
                tissues=str(rng.choice(TISSUE_SETS)),
                scale=str(rng.choice(SCALES)),
                rescale_slope=float(rng.choice([0.25, 0.5, 1.0])),
                cupping=str(rng.choice(CUPPING_MODELS)),
                cupping_centre=str(rng.choice(CUPPING_CENTRES)),
                cupping_strength=float(rng.uniform(0.0, 2.5)),
                cupping_linear=float(rng.uniform(-0.5, 0.5)),
                noise=str(rng.choice(NOISE_PROFILES)),
                noise_sigma=float(rng.uniform(0.1, 0.3)),
                streak_sigma=0.15,
                psf_fwhm_mm=tuple(float(v) for v in rng.uniform(0.3, 1.2, 3)),
                offset_mm=tuple(float(v) for v in rng.uniform(-15, 15, 2)),
                fov_cut_mm=float(rng.choice([0.0, 0.0, 8.0])),
                **extra,
            )
        )
    return cases


def _draw_shape(rng: np.random.Generator) -> dict:
    """Superquadric shape and gland-texture parameters (ignored by synth cases)."""
    return dict(
        sq_exponent=float(rng.uniform(1.7, 3.0)),
        sq_profile=float(rng.uniform(1.3, 3.0)),
        sq_projection=float(rng.uniform(0.8, 1.3)),
        sq_aspect=float(rng.uniform(0.75, 1.05)),
        sq_ptosis=float(rng.uniform(0.05, 0.45)),
        sq_bulge=float(rng.uniform(-0.05, 0.3)),
        sq_lateral=float(rng.uniform(-0.15, 0.15)),
        nipple_mm=float(rng.uniform(3.0, 5.5)),
        fgt_scale_mm=float(rng.uniform(5.0, 12.0)),
        fgt_skin_decay_mm=float(rng.uniform(5.0, 15.0)),
        fat_margin_mm=float(rng.uniform(1.0, 3.0)),
        chest_wall_margin_mm=float(rng.uniform(2.0, 6.0)),
    )
