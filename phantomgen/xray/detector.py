"""Energy-integrating a-Se flat-panel detector: signal, quantum and electronic noise, blur,
heel effect, scatter and the anti-scatter grid.

The default :class:`DetectorModel` is the VICTRE detector (Badano et al., JAMA Netw Open
1:e185474, 2018; the MC-GPU detector model): 200 µm amorphous selenium, direct conversion with
W = 50 eV per electron–hole pair, Swank factor 0.99, 5200 e⁻ rms electronic noise, 85 µm pixels.

Signal chain (one view; everything is a plain function on arrays)
-----------------------------------------------------------------
For energy bins E_i with fluence Φ_i [photons/mm²] at the detector (for an exposure, i.e.
``Spectrum.at_distance(SID).fluence * mAs``), line integrals L_i(r, c) (attenuation relative to
air, :func:`phantomgen.xray.materials.line_integrals`), transmission T_i = exp(−L_i), pixel area
A = pixel² · fill factor, and an optional per-pixel fluence multiplier s(r, c) (inverse square,
obliquity, heel effect):

    N_inc(r, c) = s Σ_i Φ_i A T_i                      incident photons
    N_abs(r, c) = s Σ_i Φ_i A T_i η_i                  interacting (absorbed) photons
    M(r, c)     = s Σ_i Φ_i A T_i η_i ḡ_i              mean signal [e⁻],  ḡ_i = E_dep,i / W
    V(r, c)     = s Σ_i Φ_i A T_i η_i ⟨g²⟩_i / I       quantum variance [e⁻²]

η_i = 1 − exp(−μ_Se(E_i) t) (:func:`absorption_efficiency`), I the Swank factor. Without the
K-escape correction E_dep = E and ⟨g²⟩ = ḡ²; with it (:func:`k_escape`) a photon deposits E or
E − E_K, and ḡ, ⟨g²⟩ are the mean and second moment of that two-valued gain.

The variance is that of a compound Poisson sum: the number of interacting photons in each bin is
Poisson, each converts into a random number of charges of mean ḡ_i. The Swank factor
I = M₁²/(M₀M₂) of the pulse-height distribution inflates the variance by 1/I.

Noise (:func:`add_noise`): per pixel, the quantum term is drawn as g_eff · Poisson(λ) with
λ = M²/V and g_eff = V/M, which has exactly mean M and variance V (a scaled Poisson matched to
the first two moments of the compound sum); where λ > ``poisson_threshold`` (default 100) a
Gaussian N(M, V) is drawn instead (the two agree to O(λ^-1/2) in skewness). Electronic noise is
Gaussian with σ = ``electronic_noise_e``. Draws come from a caller-supplied
``numpy.random.Generator``, so a seed fixes the image.

Blur (:func:`blur_signal`) is applied to M and V *before* the noise draw: a Gaussian charge
spread (``charge_spread_um``) and the focal-spot penumbra are physical blurs of where photons
and charges land, so the counts stay Poisson about the blurred mean and the quantum noise stays
white — true for direct conversion a-Se, whose charge spread (a few µm) is far below the pixel
pitch. The pixel aperture (sinc) is implicit when the projector integrates over pixels; a
projector that samples pixel centres can ask for it with ``aperture=True``.

All arrays are float64 unless stated; inputs are never modified.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from phantomgen.core.errors import PhantomgenError


class DetectorError(PhantomgenError):
    """A detector setting or input image that cannot be used."""


__all__ = [
    "FOCAL_SPOT_MM",
    "SE_DENSITY_G_CM3",
    "SE_K_EDGE_KEV",
    "VICTRE_GRID",
    "DetectorModel",
    "DetectorOutput",
    "Grid",
    "SignalMoments",
    "absorption_efficiency",
    "add_noise",
    "aperture_mtf",
    "apply_grid",
    "blur_signal",
    "breast_diameter_from_area",
    "charge_spread_mtf",
    "detect",
    "detector_mtf",
    "expected_photons",
    "fluence_scale_for_view",
    "focal_spot_sigma_mm",
    "gaussian_blur",
    "gaussian_noise_variance_factor",
    "heel_factor",
    "k_escape",
    "mean_signal_e",
    "mu_selenium_per_mm",
    "scatter_signal",
    "signal_moments",
    "spr_boone2000",
    "to_adu",
]

#: Density of amorphous selenium [g/cm³] (a-Se is ~10 % less dense than trigonal Se, 4.81).
SE_DENSITY_G_CM3 = 4.28

#: Se K absorption edge [keV] (xraydb: 12.658 keV).
SE_K_EDGE_KEV = 12.658

#: Nominal large focal spot of mammography tubes [mm] (VICTRE).
FOCAL_SPOT_MM = 0.3

#: FWHM → σ of a Gaussian.
_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))


def _float(value) -> float:
    """``float(value)`` for a number (also a 0-d array); NaN for a string, bool or non-number,
    so that the range checks below reject it with their message."""
    if isinstance(value, (str, bytes, bool)):
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _positive(name, value):
    v = _float(value)
    if not (math.isfinite(v) and v > 0):
        raise DetectorError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _nonneg(name, value):
    v = _float(value)
    if not (math.isfinite(v) and v >= 0):
        raise DetectorError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class DetectorModel:
    """A direct-conversion a-Se flat panel (defaults: the VICTRE detector).

    Parameters
    ----------
    se_thickness_um : float
        a-Se layer thickness [µm] (> 0). VICTRE: 200.
    ehp_energy_ev : float
        W, mean energy per electron–hole pair [eV] (> 0). VICTRE: 50.
    swank : float
        Swank factor I in (0, 1]. VICTRE: 0.99.
    electronic_noise_e : float
        rms additive electronic noise per pixel [e⁻] (>= 0). VICTRE: 5200.
    pixel_mm : float
        Pixel pitch [mm] (square pixels). VICTRE / Siemens: 0.085.
    fill_factor : float
        Sensitive fraction of the pixel area in (0, 1]. 1 for a-Se (the field collects charge
        from the whole pixel).
    charge_spread_um : float
        σ of the Gaussian lateral charge spread in the a-Se [µm] (>= 0). Small for direct
        conversion; 5 µm is an assumed value, not a measurement.
    density_g_cm3 : float
        a-Se density [g/cm³], :data:`SE_DENSITY_G_CM3`.
    escape : bool
        Apply the K-fluorescence escape correction (:func:`k_escape`) to the energy deposited.
        Off by default (VICTRE deposits the whole energy of an interacting photon; the Swank
        factor stands for the remaining gain fluctuations).
    gain_adu_per_e : float
        Readout gain for :func:`to_adu` [ADU per e⁻] (> 0). The default is not a device
        calibration: it maps the ~6e7 e⁻ of 100 mAs unattenuated (W/Rh 28 kV, 650 mm) to ~15000.
    offset_adu : float
        Readout offset added before quantisation [ADU].
    bits : int
        ADC depth (8–32); output is clipped to [0, 2**bits − 1]. Default 14.
    """

    se_thickness_um: float = 200.0
    ehp_energy_ev: float = 50.0
    swank: float = 0.99
    electronic_noise_e: float = 5200.0
    pixel_mm: float = 0.085
    fill_factor: float = 1.0
    charge_spread_um: float = 5.0
    density_g_cm3: float = SE_DENSITY_G_CM3
    escape: bool = False
    gain_adu_per_e: float = 2.5e-4
    offset_adu: float = 0.0
    bits: int = 14

    def __post_init__(self):
        t = _float(self.se_thickness_um)
        if not (math.isfinite(t) and t > 0):
            raise DetectorError(
                "DetectorModel: se_thickness_um (a-Se thickness) must be > 0 µm, "
                f"got {self.se_thickness_um!r}"
            )
        _positive("DetectorModel: ehp_energy_ev (W)", self.ehp_energy_ev)
        s = _float(self.swank)
        if not (math.isfinite(s) and 0.0 < s <= 1.0):
            raise DetectorError(
                f"DetectorModel: swank factor must lie in (0, 1], got {self.swank!r}"
            )
        _nonneg("DetectorModel: electronic_noise_e", self.electronic_noise_e)
        _positive("DetectorModel: pixel_mm", self.pixel_mm)
        f = _float(self.fill_factor)
        if not (math.isfinite(f) and 0.0 < f <= 1.0):
            raise DetectorError(
                f"DetectorModel: fill_factor must lie in (0, 1], got {self.fill_factor!r}"
            )
        _nonneg("DetectorModel: charge_spread_um", self.charge_spread_um)
        _positive("DetectorModel: density_g_cm3", self.density_g_cm3)
        _positive("DetectorModel: gain_adu_per_e", self.gain_adu_per_e)
        if not math.isfinite(_float(self.offset_adu)):
            raise DetectorError(
                f"DetectorModel: offset_adu must be finite, got {self.offset_adu!r}"
            )
        b = self.bits
        whole = isinstance(b, numbers.Integral) or (isinstance(b, float) and b.is_integer())
        if isinstance(b, bool) or not whole or not 8 <= int(b) <= 32:
            raise DetectorError(f"DetectorModel: bits must be an integer in 8..32, got {b!r}")

    @property
    def pixel_area_mm2(self) -> float:
        """Sensitive pixel area A = pixel² · fill factor [mm²]."""
        return float(self.pixel_mm) ** 2 * float(self.fill_factor)


# --------------------------------------------------------------------------- absorption


def _energies(energies_kev) -> np.ndarray:
    e = np.asarray(energies_kev, dtype=np.float64)
    if e.ndim != 1 or e.size == 0:
        raise DetectorError(f"energies_kev must be a non-empty (k,) array, got shape {e.shape}")
    if not np.all(np.isfinite(e)) or e.min() < 1.0 or e.max() > 800.0:
        raise DetectorError("energies_kev must be finite and within 1–800 keV (Elam tables)")
    return e


def mu_selenium_per_mm(energies_kev, *, density_g_cm3=SE_DENSITY_G_CM3, kind="total"):
    """Linear attenuation coefficient of Se [1/mm] at ``energies_kev`` ((k,) keV).

    ``kind``: ``"total"`` (photoelectric + Compton + Rayleigh, the interaction probability used
    for η) or ``"photo"``; from ``xraydb.mu_elam`` (Elam, Ravel & Sieber 2002) × density.
    """
    import xraydb

    e = _energies(energies_kev)
    rho = _positive("density_g_cm3", density_g_cm3)
    mu = np.asarray(xraydb.mu_elam("Se", e * 1e3, kind=kind), dtype=np.float64).reshape(e.shape)
    return mu * rho / 10.0


def absorption_efficiency(model: DetectorModel, energies_kev) -> np.ndarray:
    """Quantum (interaction) efficiency η(E) = 1 − exp(−μ_Se(E) t) of the a-Se layer, (k,).

    μ_Se is the total attenuation (:func:`mu_selenium_per_mm`), t = ``se_thickness_um``, normal
    incidence. It counts photons that *interact*; the energy they leave is :func:`k_escape`'s.
    """
    mu = mu_selenium_per_mm(energies_kev, density_g_cm3=model.density_g_cm3)
    return -np.expm1(-mu * model.se_thickness_um * 1e-3)


def _k_lines():
    import xraydb

    edge = xraydb.xray_edge("Se", "K")
    lines = xraydb.xray_lines("Se", "K")
    w = np.array([ln.intensity for ln in lines.values()])
    ek = np.array([ln.energy for ln in lines.values()]) / 1e3
    return edge.energy / 1e3, edge.fyield, edge.jump_ratio, float(w @ ek / w.sum())


def k_escape(model: DetectorModel, energies_kev, *, nodes=64):
    """K-fluorescence escape from the a-Se layer: (q, e_k_kev).

    Returns
    -------
    q : (k,) float
        Probability that an *interacting* photon of energy E loses a K fluorescence photon
        out of the layer (0 below the K edge, 12.66 keV).
    e_k_kev : float
        Intensity-weighted mean Se K line energy (≈ 11.4 keV), the energy then lost.

    Model: q = (τ/μ)(1 − 1/J) ω_K ⟨P_esc⟩, τ the photoelectric and μ the total attenuation,
    J the K jump ratio, ω_K the K fluorescence yield (xraydb: J = 7.2, ω_K = 0.57). Isotropic
    emission at depth z escapes through the entrance face with ½E₂(μ_K z) and through the exit
    face with ½E₂(μ_K (t − z)) (E₂ the exponential integral, μ_K the Se attenuation at the K
    line energy); ⟨P_esc⟩ averages this over the interaction depth density μe^{−μz} on [0, t]
    (Gauss–Legendre with ``nodes`` points). Fluorescence re-absorbed elsewhere in the layer is
    counted in the same pixel, and Compton/Rayleigh escape is ignored (< 2 % of μ in Se here).
    """
    from scipy.special import expn

    e = _energies(energies_kev)
    e_edge, omega, jump, e_k = _k_lines()
    mu = mu_selenium_per_mm(e, density_g_cm3=model.density_g_cm3)
    tau = mu_selenium_per_mm(e, density_g_cm3=model.density_g_cm3, kind="photo")
    mu_k = float(mu_selenium_per_mm([e_k], density_g_cm3=model.density_g_cm3)[0])
    t = model.se_thickness_um * 1e-3
    x, w = np.polynomial.legendre.leggauss(int(nodes))
    z = 0.5 * t * (x + 1.0)  # (n,)
    wz = 0.5 * t * w
    p_esc = 0.5 * (expn(2, mu_k * z) + expn(2, mu_k * (t - z)))  # (n,)
    dens = mu[:, None] * np.exp(-mu[:, None] * z[None, :])  # (k, n)
    mean_esc = (dens * (wz * p_esc)[None, :]).sum(1) / -np.expm1(-mu * t)
    q = np.where(e > e_edge, (tau / mu) * (1.0 - 1.0 / jump) * omega * mean_esc, 0.0)
    return q, e_k


def _gain_moments(model: DetectorModel, e: np.ndarray):
    """(ḡ, ⟨g²⟩) per interacting photon [e⁻, e⁻²], (k,) each."""
    w_kev = model.ehp_energy_ev * 1e-3
    if not model.escape:
        g = e / w_kev
        return g, g * g
    q, e_k = k_escape(model, e)
    g_full, g_esc = e / w_kev, (e - e_k) / w_kev
    return (1 - q) * g_full + q * g_esc, (1 - q) * g_full**2 + q * g_esc**2


# --------------------------------------------------------------------------- expected signal


@dataclass(frozen=True)
class SignalMoments:
    """Per-pixel expectations of one exposure; each (r, c) float64.

    incident_photons: N_inc; absorbed_photons: N_abs (interacting in the a-Se);
    mean_e: M, mean signal [e⁻]; var_e: V, quantum variance [e⁻²] (Swank included, electronic
    noise not).
    """

    incident_photons: np.ndarray
    absorbed_photons: np.ndarray
    mean_e: np.ndarray
    var_e: np.ndarray


def signal_moments(
    model: DetectorModel,
    energies_kev,
    fluence_per_mm2,
    line_integrals,
    *,
    fluence_scale=None,
    transmission=False,
    chunk_energies=8,
) -> SignalMoments:
    """Expected photon counts, mean signal and quantum variance per pixel.

    Parameters
    ----------
    model : DetectorModel
    energies_kev : (k,) float
        Bin centres [keV].
    fluence_per_mm2 : (k,) float
        Photons per mm² in each bin *at the detector* for the whole exposure
        (e.g. ``spectrum.at_distance(sid).fluence * mas``), >= 0.
    line_integrals : (k, r, c) float
        Attenuation relative to air (dimensionless; float32 is fine), or transmissions
        T = exp(−L) in [0, ∞) when ``transmission=True``. Must be finite.
    fluence_scale : (r, c) float, optional
        Per-pixel multiplier of the fluence (:func:`fluence_scale_for_view`, :func:`heel_factor`),
        >= 0. Spectral shape is assumed the same in every pixel.
    chunk_energies : int
        Energies per matrix product (bounds the float64 temporaries to chunk × r × c).

    Returns
    -------
    SignalMoments (see the module docstring for the formulas).
    """
    e = _energies(energies_kev)
    phi = np.asarray(fluence_per_mm2, dtype=np.float64)
    if phi.shape != e.shape:
        raise DetectorError(f"fluence_per_mm2 must have shape {e.shape}, got {phi.shape}")
    if not np.all(np.isfinite(phi)) or np.any(phi < 0):
        raise DetectorError("fluence_per_mm2 must be finite and >= 0")
    L = np.asarray(line_integrals)
    if L.ndim != 3 or L.shape[0] != e.size:
        raise DetectorError(
            f"line_integrals must be (k, r, c) with k = {e.size} energies, got shape {L.shape}"
        )
    k, r, c = L.shape
    eta = absorption_efficiency(model, e)
    g1, g2 = _gain_moments(model, e)
    n_inc = phi * model.pixel_area_mm2
    weights = np.stack([n_inc, n_inc * eta, n_inc * eta * g1, n_inc * eta * g2 / model.swank])
    acc = np.zeros((4, r * c), dtype=np.float64)
    step = max(1, int(chunk_energies))
    for k0 in range(0, k, step):
        k1 = min(k, k0 + step)
        chunk = np.asarray(L[k0:k1], dtype=np.float64).reshape(k1 - k0, r * c)
        if not np.all(np.isfinite(chunk)):
            bad = int(np.flatnonzero(~np.isfinite(chunk).all(axis=1))[0]) + k0
            what = "transmission" if transmission else "line_integrals"
            raise DetectorError(
                f"{what} contains NaN or inf (first at energy index {bad}, {e[bad]:g} keV)"
            )
        if transmission:
            if np.any(chunk < 0):
                raise DetectorError("transmission must be >= 0")
            t = chunk
        else:
            t = np.exp(-chunk)
        acc += weights[:, k0:k1] @ t
    out = acc.reshape(4, r, c)
    if fluence_scale is not None:
        s = np.asarray(fluence_scale, dtype=np.float64)
        if s.shape != (r, c):
            raise DetectorError(f"fluence_scale must have shape {(r, c)}, got {s.shape}")
        if not np.all(np.isfinite(s)) or np.any(s < 0):
            raise DetectorError("fluence_scale must be finite and >= 0")
        out = out * s
    return SignalMoments(*out)


def mean_signal_e(model, energies_kev, fluence_per_mm2, line_integrals, **kwargs) -> np.ndarray:
    """Mean signal M [e⁻] per pixel, (r, c); arguments as :func:`signal_moments`."""
    return signal_moments(model, energies_kev, fluence_per_mm2, line_integrals, **kwargs).mean_e


def expected_photons(model, energies_kev, fluence_per_mm2, line_integrals, **kwargs):
    """(incident, absorbed) expected photons per pixel, two (r, c) arrays; see
    :func:`signal_moments`."""
    m = signal_moments(model, energies_kev, fluence_per_mm2, line_integrals, **kwargs)
    return m.incident_photons, m.absorbed_photons


# --------------------------------------------------------------------------- geometry factors


def fluence_scale_for_view(view, spectrum_distance_mm, *, obliquity=True) -> np.ndarray:
    """(r, c) fluence multiplier of a :class:`~phantomgen.core.geometry.View` relative to a spectrum
    given at ``spectrum_distance_mm`` on the central axis: (d_ref / d)² · cos θ.

    d is the source-to-pixel distance and cos θ = SID⊥ / d the obliquity of incidence (photons
    per mm² of detector surface). Pass ``spectrum.distance_mm`` of the spectrum whose fluence
    goes into :func:`signal_moments` (and do not also apply ``at_distance``). The longer oblique
    path in the a-Se (higher η off axis) is ignored.
    """
    from phantomgen.xray.project import _source_to_pixel_mm

    d_ref = _positive("spectrum_distance_mm", spectrum_distance_mm)
    d = _source_to_pixel_mm(view)
    scale = (d_ref / d) ** 2
    if obliquity:
        scale = scale * (view.source_to_detector_mm / d)
    return scale


def heel_factor(shape, pixel_mm, *, strength=0.2, axis=1, reference_mm=None) -> np.ndarray:
    """Approximate anode heel effect: (r, c) fluence multiplier, 1 at the chest wall.

    In mammography the cathode sits at the chest wall and the central ray grazes it; fluence
    falls toward the anode (nipple) side. Model: linear in the ray angle's tangent,

        h(u) = 1 − strength · u / u_ref,    u = distance from the chest-wall pixel row/column,

    with u_ref = ``reference_mm`` (default: the image extent along ``axis``), so the far edge
    loses ``strength`` (default 20 %, the order of magnitude textbooks quote for mammography
    tubes at ~20° from the central ray). This is an empirical, uncalibrated profile: it ignores
    the beam hardening that comes with the heel and the variation across the other axis. The
    chest wall is index 0 along ``axis`` (column 0 in
    :func:`phantomgen.core.geometry.breast_views`).
    """
    rows, cols = (int(n) for n in shape)
    p = _positive("pixel_mm", pixel_mm)
    s = float(strength)
    if not (math.isfinite(s) and 0.0 <= s < 1.0):
        raise DetectorError(f"heel strength must lie in [0, 1), got {strength!r}")
    if axis not in (0, 1):
        raise DetectorError(f"axis must be 0 (rows) or 1 (columns), got {axis!r}")
    n = (rows, cols)[axis]
    u = np.arange(n) * p
    ref = u[-1] if reference_mm is None else _positive("reference_mm", reference_mm)
    prof = np.clip(1.0 - s * u / ref, 0.0, None) if ref > 0 else np.ones(n)
    return np.broadcast_to(prof[None, :] if axis == 1 else prof[:, None], (rows, cols)).copy()


def focal_spot_sigma_mm(
    source_to_detector_mm, object_height_mm, *, focal_spot_mm=FOCAL_SPOT_MM
) -> float:
    """σ [mm, detector plane] of the Gaussian focal-spot blur for an object plane.

    Magnification m = SID / SOD with SOD = SID − h (h = ``object_height_mm`` above the detector,
    e.g. breast-support gap + half the compressed thickness). The penumbra width in the
    detector plane is U = f (m − 1) (f (m − 1)/m referred back to the object plane); the nominal
    focal spot f is taken as the FWHM of a Gaussian, σ = U / 2.355.
    """
    sid = _positive("source_to_detector_mm", source_to_detector_mm)
    h = _nonneg("object_height_mm", object_height_mm)
    f = _nonneg("focal_spot_mm", focal_spot_mm)
    if h >= sid:
        raise DetectorError("object_height_mm must be below the source (< source_to_detector_mm)")
    m = sid / (sid - h)
    return f * (m - 1.0) * _FWHM_TO_SIGMA


# --------------------------------------------------------------------------- MTF and blur


def charge_spread_mtf(freqs_per_mm, sigma_um) -> np.ndarray:
    """MTF of a Gaussian charge spread: exp(−2π² σ² f²), f in cycles/mm, σ in µm."""
    f = np.asarray(freqs_per_mm, dtype=np.float64)
    s = _nonneg("sigma_um", sigma_um) * 1e-3
    return np.exp(-2.0 * np.pi**2 * s * s * f * f)


def aperture_mtf(freqs_per_mm, aperture_mm) -> np.ndarray:
    """MTF of a square pixel aperture: |sinc(f a)| (sinc(x) = sin(πx)/(πx))."""
    f = np.asarray(freqs_per_mm, dtype=np.float64)
    return np.abs(np.sinc(f * _positive("aperture_mm", aperture_mm)))


def detector_mtf(model: DetectorModel, freqs_per_mm) -> np.ndarray:
    """Presampling MTF of the a-Se detector along one axis: aperture × charge spread.

    The aperture width is pixel · √fill_factor. MTF(0) = 1.
    """
    a = model.pixel_mm * math.sqrt(model.fill_factor)
    return aperture_mtf(freqs_per_mm, a) * charge_spread_mtf(freqs_per_mm, model.charge_spread_um)


def _sigma_pair(sigma_px):
    s = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (2,))
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise DetectorError(f"sigma must be finite and >= 0, got {sigma_px!r}")
    return float(s[0]), float(s[1])


def _filter_fft(image, transfer_1d, pad, boundary):
    """Apply a separable transfer function (functions of cycles/pixel) by FFT."""
    import scipy.fft as sfft

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise DetectorError(f"image must be (r, c), got shape {img.shape}")
    if boundary not in ("reflect", "periodic"):
        raise DetectorError(f"boundary must be 'reflect' or 'periodic', got {boundary!r}")
    pr, pc = (int(p) for p in pad) if boundary == "reflect" else (0, 0)
    work = np.pad(img, ((pr, pr), (pc, pc)), mode="symmetric") if pr or pc else img
    n0, n1 = work.shape
    h0 = transfer_1d[0](sfft.fftfreq(n0))
    h1 = transfer_1d[1](sfft.rfftfreq(n1))
    spec = sfft.rfft2(work, workers=-1)
    spec *= h0[:, None] * h1[None, :]
    out = sfft.irfft2(spec, s=(n0, n1), workers=-1)
    return out[pr : pr + img.shape[0], pc : pc + img.shape[1]]


def gaussian_blur(image, sigma_px, *, boundary="reflect", aperture_px=None) -> np.ndarray:
    """Gaussian blur in Fourier space: multiply by exp(−2π² σ² f²) per axis (f cycles/pixel).

    Parameters
    ----------
    image : (r, c) float
    sigma_px : float or (2,)
        σ along rows and columns [pixels], >= 0.
    boundary : "reflect" or "periodic"
        "reflect": half-sample symmetric padding of ⌈4σ⌉ + 1 pixels (a uniform image stays
        uniform); "periodic": the FFT's wrap-around (the image sum is preserved exactly).
    aperture_px : float, optional
        Also multiply by sinc(f a) for a pixel aperture of width a [pixels] (square).

    Returns
    -------
    (r, c) float64; the input is not modified.
    """
    s0, s1 = _sigma_pair(sigma_px)
    a = None if aperture_px is None else _positive("aperture_px", aperture_px)

    def make(s):
        def h(f):
            out = np.exp(-2.0 * np.pi**2 * s * s * f * f)
            return out * np.sinc(f * a) if a is not None else out

        return h

    extra = 0 if a is None else math.ceil(a)
    pad = (math.ceil(4 * s0) + 1 + extra, math.ceil(4 * s1) + 1 + extra)
    return _filter_fft(image, (make(s0), make(s1)), pad, boundary)


def gaussian_noise_variance_factor(shape, sigma_px) -> float:
    """Expected var(out)/var(in) when :func:`gaussian_blur` (periodic) filters white noise:
    the mean of |H(f)|² over the FFT grid (Parseval). ≈ 1/(4π σ₀σ₁) for σ ≳ 1 pixel."""
    import scipy.fft as sfft

    s0, s1 = _sigma_pair(sigma_px)
    f0, f1 = sfft.fftfreq(int(shape[0])), sfft.fftfreq(int(shape[1]))
    h0 = np.exp(-4.0 * np.pi**2 * s0 * s0 * f0 * f0)
    h1 = np.exp(-4.0 * np.pi**2 * s1 * s1 * f1 * f1)
    return float(h0.mean() * h1.mean())


def blur_signal(
    image, model: DetectorModel, *, focal_spot_sigma_mm=0.0, aperture=False, boundary="reflect"
) -> np.ndarray:
    """Detector + focal-spot blur of a mean signal (or variance) image, (r, c) → (r, c).

    One Gaussian of σ² = σ_charge² + σ_focal² (mm → pixels by ``model.pixel_mm``), and the
    pixel aperture sinc when ``aperture`` (for point-sampled projections). Apply to
    :attr:`SignalMoments.mean_e` and ``var_e`` before :func:`add_noise`.
    """
    s = math.hypot(
        model.charge_spread_um * 1e-3, _nonneg("focal_spot_sigma_mm", focal_spot_sigma_mm)
    )
    a = math.sqrt(model.fill_factor) if aperture else None
    return gaussian_blur(image, s / model.pixel_mm, boundary=boundary, aperture_px=a)


# --------------------------------------------------------------------------- noise


def add_noise(
    mean_e,
    var_e,
    model: DetectorModel,
    rng: np.random.Generator,
    *,
    poisson_threshold=100.0,
    electronic=True,
) -> np.ndarray:
    """One noisy realisation [e⁻] of a pixel signal with mean M and quantum variance V.

    Quantum part: g_eff · Poisson(λ), λ = M²/V, g_eff = V/M (exact mean M, variance V) where
    λ <= ``poisson_threshold``; N(M, V) where λ is larger; 0 where M = 0. Then Gaussian
    electronic noise of σ = ``model.electronic_noise_e`` if ``electronic``. Deterministic for
    the generator's state; inputs are not modified.

    Parameters
    ----------
    mean_e, var_e : (r, c) float, >= 0, finite (e.g. from :class:`SignalMoments`)
    rng : numpy.random.Generator
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError("rng must be a numpy.random.Generator (np.random.default_rng(seed))")
    m = np.asarray(mean_e, dtype=np.float64)
    v = np.asarray(var_e, dtype=np.float64)
    if m.shape != v.shape:
        raise DetectorError(f"mean_e {m.shape} and var_e {v.shape} must have the same shape")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(v))):
        raise DetectorError("mean_e and var_e must be finite (no NaN/inf)")
    if np.any(m < 0) or np.any(v < 0):
        raise DetectorError("mean_e and var_e must be >= 0")
    thr = _nonneg("poisson_threshold", poisson_threshold)
    pos = (m > 0) & (v > 0)
    lam = np.zeros_like(m)
    np.divide(m * m, v, out=lam, where=pos)
    out = np.where(pos, 0.0, m)  # zero variance: deterministic
    small = pos & (lam <= thr)
    big = pos & ~small
    # Draw order fixed (Gaussian block, then Poisson, then electronic) for reproducibility.
    out[big] = m[big] + np.sqrt(v[big]) * rng.standard_normal(int(big.sum()))
    if small.any():
        out[small] = (v[small] / m[small]) * rng.poisson(lam[small])
    if electronic and model.electronic_noise_e > 0:
        out = out + model.electronic_noise_e * rng.standard_normal(m.shape)
    return out


# --------------------------------------------------------------------------- scatter and grid


def spr_boone2000(thickness_mm, diameter_mm=None):
    """Scatter-to-primary ratio of a compressed breast without a grid (Boone et al. 2000).

    SPR = [a + b D^−1.5 + c T^−0.5]^−1 with D the semicircular breast diameter [cm] and T the
    compressed thickness [cm], a = −2.35452817439093, b = 22.3960980055927,
    c = 8.85064260299289: J. M. Boone, K. K. Lindfors, V. N. Cooper, J. A. Seibert, "Scatter/
    primary in mammography: comprehensive results", Med Phys 27:2408–2416 (2000). Fitted to
    Monte Carlo SPR for Mo/Mo spectra, a 15 mm air gap, T = 2–8 cm, D = 3–30 cm (average
    error ~1 %); the paper found x-ray energy and 0–100 % glandular composition to change the
    SPR little, so neither enters. ``diameter_mm`` defaults to 150 mm (roughly the median
    projected CC area of 146 cm² reported there, see :func:`breast_diameter_from_area`).
    Raises ``ValueError`` outside T = 20–80 mm or D = 30–300 mm.
    """
    t = np.asarray(thickness_mm, dtype=np.float64)
    d = np.asarray(150.0 if diameter_mm is None else diameter_mm, dtype=np.float64)
    if not (np.all(np.isfinite(t)) and np.all((t >= 20.0) & (t <= 80.0))):
        raise DetectorError(
            f"spr_boone2000: thickness must be within 20–80 mm, got {thickness_mm!r}"
        )
    if not (np.all(np.isfinite(d)) and np.all((d >= 30.0) & (d <= 300.0))):
        raise DetectorError(
            f"spr_boone2000: diameter must be within 30–300 mm, got {diameter_mm!r}"
        )
    a, b, c = -2.35452817439093, 22.3960980055927, 8.85064260299289
    spr = 1.0 / (a + b * (d / 10.0) ** -1.5 + c * (t / 10.0) ** -0.5)
    return float(spr) if spr.ndim == 0 else spr


def breast_diameter_from_area(area_mm2) -> float:
    """Diameter [mm] of the semicircle with a given projected area: D = √(8A/π)."""
    return math.sqrt(8.0 * _positive("area_mm2", area_mm2) / math.pi)


def scatter_signal(
    primary, spr, *, pixel_mm, kernel_sigma_mm=20.0, mask=None, boundary="reflect"
) -> np.ndarray:
    """Scatter image from a primary image and a scatter-to-primary ratio, (r, c).

    S = k · G_σ ∗ (P · mask), with G_σ a wide Gaussian (the scatter point-spread function is
    broad: tens of mm; σ = ``kernel_sigma_mm`` is an assumed value), and k chosen so that
    Σ_mask S / Σ_mask P = ``spr`` (the SPR averaged over the breast). ``mask`` (r, c) bool marks
    the breast (default: every pixel); scatter is generated only by primary through it.
    ``primary`` may be a signal [e⁻] or a photon count; the scatter is in the same unit (i.e.
    scatter is given the primary's spectrum and detector response: an approximation).
    """
    p = np.asarray(primary, dtype=np.float64)
    if p.ndim != 2 or not np.all(np.isfinite(p)) or np.any(p < 0):
        raise DetectorError("primary must be a finite, >= 0 (r, c) array")
    s = _nonneg("spr", spr)
    msk = np.ones(p.shape, bool) if mask is None else np.asarray(mask, dtype=bool)
    if msk.shape != p.shape:
        raise DetectorError(f"mask must have shape {p.shape}, got {msk.shape}")
    src = np.where(msk, p, 0.0)
    sigma_px = _positive("kernel_sigma_mm", kernel_sigma_mm) / _positive("pixel_mm", pixel_mm)
    blurred = np.clip(_wide_gaussian_blur(src, sigma_px, boundary), 0.0, None)
    denom = blurred[msk].sum()
    if s == 0 or denom <= 0:
        return np.zeros_like(p)
    return blurred * (s * src[msk].sum() / denom)


def _wide_gaussian_blur(image, sigma_px, boundary, samples_per_sigma=8):
    """A Gaussian blur of σ ≫ 1 pixel on a block-averaged grid, linearly upsampled.

    The result is smooth on the scale of σ, so blurring ``b × b`` block means
    (b = σ / ``samples_per_sigma``) and interpolating back costs b² less than the
    full-resolution FFT and differs from it by O((b/σ)²).
    """
    b = int(max(1, sigma_px // samples_per_sigma))
    if b == 1:
        return gaussian_blur(image, sigma_px, boundary=boundary)
    r, c = image.shape
    pr, pc = (-r) % b, (-c) % b
    padded = np.pad(image, ((0, pr), (0, pc)), mode="edge")
    small = padded.reshape((r + pr) // b, b, (c + pc) // b, b).mean(axis=(1, 3))
    small = gaussian_blur(small, sigma_px / b, boundary=boundary)

    def upsample(a, n, axis):  # linear interpolation from block centres, edges held
        m = a.shape[axis]
        pos = np.clip((np.arange(n) + 0.5) / b - 0.5, 0, m - 1)
        i0 = np.minimum(pos.astype(np.int64), max(m - 2, 0))
        w = (pos - i0).reshape([n if k == axis else 1 for k in range(2)])
        lo = np.take(a, i0, axis=axis)
        hi = np.take(a, np.minimum(i0 + 1, m - 1), axis=axis)
        return lo * (1 - w) + hi * w

    return upsample(upsample(small, r, 0), c, 1)


@dataclass(frozen=True)
class Grid:
    """Linear anti-scatter grid: ratio (h/D), primary and scatter transmission in [0, 1].

    Transmissions are the fractions of primary and scattered radiation that reach the detector
    (the grid's Tp and Ts); the Bucky factor for a given SPR is (1 + SPR)/(Tp + Ts·SPR).
    """

    ratio: float = 5.0
    primary_transmission: float = 0.73
    scatter_transmission: float = 0.13

    def __post_init__(self):
        _positive("Grid: ratio", self.ratio)
        for name in ("primary_transmission", "scatter_transmission"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise DetectorError(f"Grid: {name} must lie in [0, 1], got {v!r}")
        if self.scatter_transmission > self.primary_transmission:
            raise DetectorError("Grid: scatter_transmission must not exceed primary_transmission")

    def bucky_factor(self, spr) -> float:
        """Exposure increase to keep the detector signal: (1 + SPR) / (Tp + Ts · SPR)."""
        s = _nonneg("spr", spr)
        return (1.0 + s) / (self.primary_transmission + self.scatter_transmission * s)


#: 5:1 linear grid with the transmissions measured on a Siemens FFDM prototype (Tp 73 %,
#: Ts 13 %: Xia, Lo & Floyd, Proc SPIE 5745, 2005, doi:10.1117/12.595960). VICTRE's DM uses a
#: 5:1 grid; its Tp/Ts are not reproduced here.
VICTRE_GRID = Grid(5.0, 0.73, 0.13)


def apply_grid(primary, scatter, grid: Grid | None):
    """(Tp · primary, Ts · scatter); unchanged copies when ``grid`` is None (DBT)."""
    p = np.asarray(primary, dtype=np.float64)
    s = np.asarray(scatter, dtype=np.float64)
    if grid is None:
        return p.copy(), s.copy()
    return p * grid.primary_transmission, s * grid.scatter_transmission


# --------------------------------------------------------------------------- chain


@dataclass(frozen=True)
class DetectorOutput:
    """Result of :func:`detect`; each (r, c) float64 [e⁻ / e⁻²].

    image_e: the noisy image (or the mean when ``noise=False``); mean_e: expected signal after
    blur, scatter and grid; var_e: its quantum variance; primary_e, scatter_e: the two parts
    of mean_e.
    """

    image_e: np.ndarray
    mean_e: np.ndarray
    var_e: np.ndarray
    primary_e: np.ndarray
    scatter_e: np.ndarray


def detect(
    model: DetectorModel,
    energies_kev,
    fluence_per_mm2,
    line_integrals,
    *,
    fluence_scale=None,
    transmission=False,
    **finish,
) -> DetectorOutput:
    """The whole chain for one view: expected signal → blur → scatter → grid → noise.

    Primary M and V from :func:`signal_moments`, then :func:`detect_from_moments` with the
    keyword arguments ``finish`` (``rng``, ``focal_spot_sigma_mm``, ``spr``, ``scatter_mask``,
    ``scatter_kernel_sigma_mm``, ``grid``, ``noise``, ``aperture``).
    """
    mom = signal_moments(
        model,
        energies_kev,
        fluence_per_mm2,
        line_integrals,
        fluence_scale=fluence_scale,
        transmission=transmission,
    )
    return detect_from_moments(model, mom, **finish)


def detect_from_moments(
    model: DetectorModel,
    mom: SignalMoments,
    *,
    rng=None,
    focal_spot_sigma_mm=0.0,
    spr=0.0,
    scatter_mask=None,
    scatter_kernel_sigma_mm=20.0,
    grid: Grid | None = None,
    noise=True,
    aperture=False,
) -> DetectorOutput:
    """:func:`detect` after the expected signal: blur → scatter → grid → noise.

    Scatter S = :func:`scatter_signal` (M, ``spr``) with variance S · V/M (same gain per
    photon as the primary: an approximation); the grid scales primary and scatter (means by
    Tp, Ts; variances likewise, since thinning a Poisson process scales mean and variance
    together); then :func:`add_noise` with ``rng`` (required when ``noise``).

    ``mom`` is additive over energies, so a caller can sum :func:`signal_moments` over
    chunks of energy bins (bounding memory for large detectors) and finish here.
    """
    m = np.clip(
        blur_signal(mom.mean_e, model, focal_spot_sigma_mm=focal_spot_sigma_mm, aperture=aperture),
        0.0,
        None,
    )
    v = np.clip(
        blur_signal(mom.var_e, model, focal_spot_sigma_mm=focal_spot_sigma_mm, aperture=aperture),
        0.0,
        None,
    )
    s = scatter_signal(
        m, spr, pixel_mm=model.pixel_mm, kernel_sigma_mm=scatter_kernel_sigma_mm, mask=scatter_mask
    )
    ratio = np.divide(v, m, out=np.zeros_like(m), where=m > 0)
    p_e, s_e = apply_grid(m, s, grid)
    pv, sv = apply_grid(v, s * ratio, grid)
    mean, var = p_e + s_e, pv + sv
    if noise:
        if rng is None:
            raise DetectorError("detect(noise=True) needs rng=np.random.default_rng(seed)")
        image = add_noise(mean, var, model, rng)
    else:
        image = mean.copy()
    return DetectorOutput(image, mean, var, p_e, s_e)


def to_adu(signal_e, model: DetectorModel) -> np.ndarray:
    """Digitise: clip(round(signal · gain + offset), 0, 2**bits − 1) as uint16/uint32."""
    x = np.asarray(signal_e, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise DetectorError("signal_e must be finite")
    top = 2 ** int(model.bits) - 1
    adu = np.clip(np.rint(x * model.gain_adu_per_e + model.offset_adu), 0, top)
    return adu.astype(np.uint16 if model.bits <= 16 else np.uint32)
