"""Mean glandular dose: normalized glandular dose coefficients DgN by our own Monte Carlo.

The dosimetry breast model is the standard one (Boone, Radiology 213:23, 1999; Dance, Phys Med
Biol 35:1211, 1990), simulated with a vectorized photon-transport Monte Carlo written here in
numpy, because published DgN tables were not available to us.

Model
-----
- **Geometry.**  A compressed breast of thickness T (mm) with a semicircular cross-section of
  radius R (mm): the half-cylinder ``x >= 0, x² + y² <= R², 0 <= z <= T``, chest wall in the plane
  ``x = 0`` (phantom frame of DESIGN.md; the beam enters at ``z = 0`` and travels towards +z).
  A skin layer of thickness s (default 1.45 mm, Huang et al., Med Phys 35(4):1199, 2008) covers the
  top, the bottom and the curved edge; the chest-wall face has none.  The interior
  (``x >= 0, x² + y² <= (R - s)², s <= z <= T - s``) is a homogeneous mixture *by weight* of
  glandular and adipose tissue (Hammerstein 1979 by default, the ``glandular``/``adipose`` aliases
  of :mod:`phantomgen.xray.materials`), glandular fraction w_g.  ``radius_mm=math.inf`` gives a
  laterally infinite slab (used by the closed-form tests).
- **Beam.**  A *parallel* beam perpendicular to the breast, uniform over the footprint
  (the half-disc of radius R, skin rim included).  No compression paddle, no support table: a
  photon that leaves the breast (through any face, the chest wall included) is lost.  A clinical
  point source 600–700 mm away spreads the beam by the inverse square law inside the breast,
  which lowers DgN by a few per cent relative to this parallel-beam model.
- **Normalization.**  DgN(E) = D_g(E) / K(E), mGy/mGy, with K the incident air kerma of the same
  fluence at the top surface (no backscatter), K = Φ E (μ_en/ρ)_air (NIST air, from
  :func:`phantomgen.xray.spectra.muen_rho_air`).
- **Interactions** (Elam tables in :mod:`xraydb`): photoelectric absorption deposits the full
  photon energy locally (fluorescence neglected: the K edges of H, C, N, O are below 0.6 keV and
  the K-fluorescence yields of the trace elements are small); incoherent scattering uses the
  *bound* total cross-section of xraydb (``kind="incoh"``) with the free-electron Klein–Nishina
  angular and energy distribution (Kahn's sampling), the electron's energy E - E' deposited
  locally; coherent (Rayleigh) scattering uses xraydb's coherent cross-section with the angle
  from Thomson × F²(q) of the mixture (independent-atom approximation,
  F² = Σ_j (w_j/A_j) f0_j(q)², q = sin(θ/2)/λ, xraydb's Waasmaier–Kirfel f0), energy unchanged.
  Unpolarized photons; electrons are not transported (their ranges are below 0.1 mm).
  Photons below :data:`ENERGY_CUTOFF_KEV` deposit their energy where they are.
- **Tracking.**  Woodcock (delta) tracking with the majorant μ_max(E) = max(μ_skin, μ_interior):
  exact for this two-material geometry and needs only a point-in-region test.  Leaving the
  outer (convex) half-cylinder is escape.
- **Glandular dose** (Boone's G-factor approach).  An energy deposit ΔE at photon energy E in the
  interior gives the glandular tissue the share
  G(E) = w_g (μ_en/ρ)_g / [w_g (μ_en/ρ)_g + (1 - w_g)(μ_en/ρ)_a], and the glandular mass is
  w_g × interior mass (skin excluded), so D_g = Σ ΔE (μ_en/ρ)_g / (μ_en/ρ)_mix / M_interior.
  That expression stays finite as w_g -> 0: DgN(w_g = 0) is the dose to an infinitesimal
  glandular inclusion in an all-adipose breast, the limit of the formula.
- **μ_en/ρ.**  xraydb has no energy-absorption coefficients, so
  :func:`mass_energy_absorption_cm2_g` builds them from the elemental mixture as
  τ + σ_incoh · f_KN(E), with f_KN the Klein–Nishina mean fraction of the photon energy given to
  the electron (radiative losses and fluorescence are negligible here) — the same model the
  transport uses for a deposit, so the two are consistent.

Shipped table
-------------
``phantomgen/xray/data/dgn_table.npz`` (built by ``tools/build_dgn_table.py``) holds DgN on an
(energy, thickness, glandular fraction) grid with its statistical uncertainty and the
parameters of the run; :func:`load_dgn_table` reads it and :func:`spectral_dgn` /
:func:`mean_glandular_dose_mgy` interpolate it.

Units: keV, mm (cm where a mass per area is formed), g, mGy/mGy for DgN.
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.xray.materials import Material, load_materials, mixture_by_weight


class DosimetryError(PhantomgenError):
    """A dose-conversion input outside what the table or model covers."""

__all__ = [
    "DEFAULT_TABLE",
    "DGN_TABLE_PROVENANCE",
    "ENERGY_CUTOFF_KEV",
    "ENERGY_RANGE_KEV",
    "DgnResult",
    "DgnTable",
    "coherent_dcs",
    "dgn_monoenergetic",
    "klein_nishina_dcs",
    "klein_nishina_transfer_fraction",
    "load_dgn_table",
    "mass_energy_absorption_cm2_g",
    "mean_glandular_dose_mgy",
    "sample_coherent_cos",
    "sample_klein_nishina",
    "spectral_dgn",
]

#: The shipped DgN table.
DEFAULT_TABLE: Path = Path(__file__).with_name("data") / "dgn_table.npz"

#: Where the shipped DgN table comes from and how it compares with published conversion
#: factors (JSON-ready; for the image metadata).  The comparison numbers are those of
#: ``python benchmarks/dgn_published.py`` (``benchmarks/results/dgn_published.json``);
#: diff = 100 (ours / published - 1) in per cent.
DGN_TABLE_PROVENANCE: dict = {
    "origin": (
        "phantomgen's own Monte Carlo (phantomgen.xray.dosimetry.dgn_monoenergetic); "
        "not a published DgN table"
    ),
    "table": "phantomgen/xray/data/dgn_table.npz",
    "built_by": "python tools/build_dgn_table.py (default --photons 250000)",
    "photons_per_point": {"5 keV": 5_000_000, "6-7 keV": 1_000_000, "8-50 keV": 250_000},
    "seed": 20240501,
    "grid": {
        "energies_kev": "5-50, 1 keV steps",
        "thickness_mm": "20-110, 10 mm steps",
        "glandular_fraction_by_weight": [0.0, 0.1, 0.25, 0.5, 0.75, 1.0],
    },
    "geometry": (
        "semicircular (half-cylinder) breast, radius 100 mm; 1.45 mm ICRU-44 skin on top, "
        "bottom and curved edge; homogeneous interior of Hammerstein glandular and adipose "
        "tissue mixed by weight; parallel beam at normal incidence over the footprint; no "
        "compression paddle or breast support"
    ),
    "physics": (
        "photoelectric (local deposit, no fluorescence), bound incoherent with Klein-Nishina "
        "angles, coherent with Thomson x F^2; xraydb (Elam) cross-sections; Woodcock tracking; "
        "Boone's G-factor with Klein-Nishina mu_en"
    ),
    "normalization": (
        "mGy mean glandular dose per mGy incident air kerma at the top surface, no "
        "backscatter (NIST dry-air mu_en/rho)"
    ),
    "relative_standard_error": "<= 0.66 % at 8-50 keV, <= 1 % at 5 keV",
    "comparison_with_published": {
        "benchmark": "benchmarks/dgn_published.py",
        "results": "benchmarks/results/dgn_published.json",
        "diff_definition": "100 (ours / published - 1), per cent",
        "dance2000_g": {
            "what": (
                "Dance et al. 2000 (Phys Med Biol 45:3225) g-factors, 50 % glandular, HVL "
                "0.30-0.60 mm Al, 2-11 cm, vs our spectral DgN of a Mo/Mo 28 kVp spectrum "
                "hardened with Al to the HVL (table values from a secondary transcription)"
            ),
            "n": 77,
            "median_diff_pct": 7.98,
            "median_abs_diff_pct": 7.98,
            "max_abs_diff_pct": 19.0,
            "diff_pct_range": [-3.9, 19.0],
            "trend": "-3.9 to -0.1 at 2 cm, +0.6 to +2.2 at 3 cm, +11 to +19 at 11 cm",
        },
        "dance_s": {
            "what": (
                "s-factors Mo/Rh 1.017, Rh/Rh 1.061, W/Rh 1.042 (Dance et al. 2000) and W/Ag "
                "1.042 (Dance et al. 2009, Phys Med Biol 54:4361) vs our DgN ratio to Mo/Mo of "
                "the same HVL (median over 26-32 kVp and 30-80 mm)"
            ),
            "n": 4,
            "median_diff_pct": 2.8,
            "median_abs_diff_pct": 2.8,
            "max_abs_diff_pct": 5.25,
            "diff_pct_range": [1.94, 5.25],
        },
        "dance_g_times_s": {
            "what": (
                "g (interpolated at the spectrum's HVL) x s vs our DgN for Mo/Rh, Rh/Rh, W/Rh, "
                "W/Ag spectra at 26-32 kVp, 3-8 cm, 50 % glandular"
            ),
            "n": 78,
            "median_diff_pct": 10.98,
            "median_abs_diff_pct": 10.98,
            "max_abs_diff_pct": 22.91,
            "diff_pct_range": [-0.4, 22.91],
        },
        "not_found": [
            "Boone 1999 (Radiology 213:23) monoenergetic and spectral DgN tables",
            "Boone 2002 (Med Phys 29:869) DgN fits",
            "Nosratieh et al. 2015 (Phys Med Biol 60:7179) DgN tables",
            "Dance et al. 2000 c-factors",
        ],
    },
}

#: Photon energies the Monte Carlo accepts, keV (f0 tables hold to q = 6 /Å, i.e. ~74 keV).
ENERGY_RANGE_KEV: tuple[float, float] = (2.0, 70.0)

#: Photons below this energy deposit it locally, keV.
ENERGY_CUTOFF_KEV: float = 1.0

#: Electron rest energy, keV.
_MEC2_KEV = 510.99895
#: hc, keV·Å (λ[Å] = 12.398 / E[keV]).
_HC_KEV_A = 12.398419843320026

# Energy grid of the cross-section tables (log-spaced, linear interpolation in value).
_GRID_LO_KEV, _GRID_HI_KEV, _GRID_N = 0.9, 75.0, 2400
_GRID_LOG = np.linspace(math.log(_GRID_LO_KEV), math.log(_GRID_HI_KEV), _GRID_N)
_GRID_DLOG = float(_GRID_LOG[1] - _GRID_LOG[0])
# Momentum-transfer grid of the coherent form-factor tables, q = sin(θ/2)/λ in 1/Å.
_Q_MAX = _GRID_HI_KEV / _HC_KEV_A
_Q_GRID = np.linspace(0.0, _Q_MAX, 6001)


# --------------------------------------------------------------------------- checks


def _finite_float(what: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{what} must be a real number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise DosimetryError(f"{what} must be finite, got {v!r}")
    return v


def _check_fraction(value) -> float:
    g = _finite_float("glandular_fraction", value)
    if not 0.0 <= g <= 1.0:
        raise DosimetryError(f"glandular_fraction must lie in [0, 1] (by weight), got {g!r}")
    return g


def _check_energies(energies_kev, lo: float, hi: float, what: str = "energies_kev") -> np.ndarray:
    e = np.atleast_1d(np.asarray(energies_kev, dtype=np.float64))
    if e.ndim != 1 or e.size == 0:
        raise DosimetryError(
            f"{what} must be a scalar or non-empty (n,) array, got shape {e.shape}"
        )
    if not np.all(np.isfinite(e)):
        raise DosimetryError(f"{what} must be finite (got NaN or inf)")
    if e.min() < lo or e.max() > hi:
        raise DosimetryError(
            f"{what} must lie within {lo:g}-{hi:g} keV, got {e.min():g} to {e.max():g} keV"
        )
    return e


# --------------------------------------------------------------------------- cross-sections


def klein_nishina_dcs(energy_kev, cos_theta) -> np.ndarray:
    """Klein–Nishina differential cross-section per electron, dσ/dΩ / r_e² (dimensionless).

    ½ (E'/E)² (E'/E + E/E' - sin²θ), E'/E = 1 / (1 + k (1 - cos θ)), k = E / m_e c².
    Broadcasts ``energy_kev`` (keV) against ``cos_theta``.
    """
    k = np.asarray(energy_kev, dtype=np.float64) / _MEC2_KEV
    c = np.asarray(cos_theta, dtype=np.float64)
    r = 1.0 / (1.0 + k * (1.0 - c))
    return 0.5 * r * r * (r + 1.0 / r - (1.0 - c * c))


@functools.lru_cache(maxsize=1)
def _gauss_legendre(n: int = 256):
    x, w = np.polynomial.legendre.leggauss(n)
    x.flags.writeable = False
    w.flags.writeable = False
    return x, w


def klein_nishina_transfer_fraction(energies_kev) -> np.ndarray:
    """Mean fraction of the photon energy given to the electron in a Klein–Nishina scatter.

    f_KN(E) = ∫ dσ/dΩ (1 - E'/E) dΩ / ∫ dσ/dΩ dΩ (256-point Gauss–Legendre in cos θ; exact to
    machine precision for this smooth integrand).  ``energies_kev`` (n,) keV -> (n,) float.
    About 0.037 at 20 keV, 0.085 at 50 keV.
    """
    e = np.atleast_1d(np.asarray(energies_kev, dtype=np.float64))
    x, w = _gauss_legendre()
    dcs = klein_nishina_dcs(e[:, None], x[None, :])
    ratio = 1.0 / (1.0 + (e[:, None] / _MEC2_KEV) * (1.0 - x[None, :]))
    return (dcs * (1.0 - ratio)) @ w / (dcs @ w)


def _mu_elam(element: str, energies_kev: np.ndarray, kind: str) -> np.ndarray:
    import xraydb  # a declared dependency; imported at use as in phantomgen.xray.materials

    e_ev = np.asarray(energies_kev, dtype=np.float64) * 1e3
    return np.asarray(xraydb.mu_elam(element, e_ev, kind=kind), dtype=np.float64).reshape(
        e_ev.shape
    )


def _partial_cm2_g(material: Material, energies_kev: np.ndarray) -> dict[str, np.ndarray]:
    """{'photo', 'incoh', 'coh'}: mixture-rule partial mass attenuation coefficients, cm²/g."""
    out = {k: np.zeros(energies_kev.shape) for k in ("photo", "incoh", "coh")}
    for el, w in material.composition.items():
        for k in out:
            out[k] += w * _mu_elam(el, energies_kev, k)
    return out


def _as_material(material: Material | str) -> Material:
    if isinstance(material, Material):
        return material
    table = load_materials()
    try:
        return table[material]
    except KeyError:
        raise KeyError(f"no material {material!r} in the table; have {sorted(table)}") from None


def mass_energy_absorption_cm2_g(material: Material | str, energies_kev) -> np.ndarray:
    """Mass energy-absorption coefficient μ_en/ρ, cm²/g, from the elemental mixture.

    μ_en/ρ = Σ_j w_j [τ_j + σ_incoh,j · f_KN(E)] with τ, σ_incoh from ``xraydb.mu_elam``
    (photoelectric, bound incoherent) and f_KN from :func:`klein_nishina_transfer_fraction`.
    Fluorescence escape, binding-energy effects on the Compton electron and radiative losses
    are neglected (below 1 % for soft tissue at 5–70 keV; for dry air, whose argon fluoresces,
    this agrees with NIST μ_en/ρ to about 1 % at 10–50 keV).

    Parameters
    ----------
    material : Material or str (name or alias in the shipped material table)
    energies_kev : float or (n,) array, keV, within 1–75 keV.

    Returns
    -------
    (n,) float64 ndarray.
    """
    m = _as_material(material)
    e = _check_energies(energies_kev, 1.0, _GRID_HI_KEV)
    p = _partial_cm2_g(m, e)
    return p["photo"] + p["incoh"] * klein_nishina_transfer_fraction(e)


def _form_factor_sq(material: Material, q: np.ndarray) -> np.ndarray:
    """Σ_j (w_j / A_j) f0_j(q)² (independent-atom molecular F², per gram up to N_A); (m,)."""
    import xraydb

    out = np.zeros(q.shape)
    for el, w in material.composition.items():
        f = np.asarray(xraydb.f0(el, q), dtype=np.float64).reshape(q.shape)
        out += (w / xraydb.atomic_mass(el)) * f * f
    return out


def coherent_dcs(material: Material | str, energy_kev, cos_theta) -> np.ndarray:
    """Coherent (Rayleigh) angular distribution, Thomson × F²(q), arbitrary normalization.

    ½ (1 + cos²θ) · Σ_j (w_j / A_j) f0_j(q)², q = sin(θ/2) E / hc (1/Å).  ``energy_kev`` (keV)
    is a scalar, ``cos_theta`` any shape; returns an array of its shape.
    """
    m = _as_material(material)
    c = np.asarray(cos_theta, dtype=np.float64)
    q = np.sqrt(np.clip((1.0 - c) / 2.0, 0.0, None)) * float(energy_kev) / _HC_KEV_A
    return 0.5 * (1.0 + c * c) * _form_factor_sq(m, q.ravel()).reshape(c.shape)


@dataclass(frozen=True, eq=False)
class _Medium:
    """Interpolation tables of one material on the shared energy grid (internal)."""

    material: Material
    mu_tot: np.ndarray  # (g,) 1/mm
    mu_photo: np.ndarray  # (g,) 1/mm
    mu_incoh: np.ndarray  # (g,) 1/mm
    muen_cm2_g: np.ndarray  # (g,) cm²/g
    ff_x: np.ndarray  # (m,) x = q², 1/Å²
    ff_cum: np.ndarray  # (m,) ∫_0^x F²(x') dx', increasing


def _medium(material: Material) -> _Medium:
    """Tables of ``material`` (cached by density and composition; Materials are unhashable)."""
    return _medium_cached(
        material.name, material.density_g_cm3, tuple(material.composition.items())
    )


@functools.lru_cache(maxsize=128)
def _element_tables(element: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(photo, incoh, coh) cm²/g on the energy grid and (f0²/A) on the q grid of one element."""
    import xraydb

    e = np.exp(_GRID_LOG)
    out = tuple(_mu_elam(element, e, k) for k in ("photo", "incoh", "coh"))
    f = np.asarray(xraydb.f0(element, _Q_GRID), dtype=np.float64).reshape(_Q_GRID.shape)
    out = (*out, f * f / xraydb.atomic_mass(element))
    for a in out:
        a.flags.writeable = False
    return out


@functools.lru_cache(maxsize=64)
def _medium_cached(name: str, density: float, composition: tuple) -> _Medium:
    material = Material(name, density, dict(composition))
    photo, incoh, coh, f2 = (np.zeros(_GRID_N),) * 3 + (np.zeros(_Q_GRID.size),)
    for el, w in material.composition.items():
        pe, inc, co, ff = _element_tables(el)
        photo, incoh, coh, f2 = photo + w * pe, incoh + w * inc, coh + w * co, f2 + w * ff
    rho_mm = material.density_g_cm3 / 10.0
    x = _Q_GRID**2
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (f2[1:] + f2[:-1]) * np.diff(x))))
    arrays = dict(
        mu_tot=(photo + incoh + coh) * rho_mm,
        mu_photo=photo * rho_mm,
        mu_incoh=incoh * rho_mm,
        muen_cm2_g=photo + incoh * _kn_transfer_on_grid(),
        ff_x=x,
        ff_cum=cum,
    )
    for a in arrays.values():
        a.flags.writeable = False
    return _Medium(material, **arrays)


@functools.lru_cache(maxsize=1)
def _kn_transfer_on_grid() -> np.ndarray:
    out = klein_nishina_transfer_fraction(np.exp(_GRID_LOG))
    out.flags.writeable = False
    return out


def _grid_weights(energies_kev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = (np.log(energies_kev) - _GRID_LOG[0]) / _GRID_DLOG
    i = np.clip(t.astype(np.int64), 0, _GRID_N - 2)
    return i, t - i


def _lookup(table: np.ndarray, i: np.ndarray, f: np.ndarray) -> np.ndarray:
    return table[..., i] * (1.0 - f) + table[..., i + 1] * f


# --------------------------------------------------------------------------- samplers


def sample_klein_nishina(energies_kev, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Sample free-electron Klein–Nishina scatters by Kahn's rejection method.

    Parameters
    ----------
    energies_kev : (n,) float array, photon energies before the scatter, keV.
    rng : numpy.random.Generator

    Returns
    -------
    cos_theta : (n,) float64, cosine of the polar scattering angle.
    scattered_kev : (n,) float64, E' = E / (1 + k (1 - cos θ)).

    Vectorized: a loop over rejection rounds (acceptance ≥ 0.6 per round), never over photons.
    """
    e = np.atleast_1d(np.asarray(energies_kev, dtype=np.float64))
    k = e / _MEC2_KEV
    ratio = np.empty_like(e)  # ξ = E / E'
    todo = np.arange(e.size)
    while todo.size:
        kk = k[todo]
        r1, r2, r3 = rng.random((3, todo.size))
        branch1 = r1 <= (1.0 + 2.0 * kk) / (9.0 + 2.0 * kk)
        xi = np.where(branch1, 1.0 + 2.0 * kk * r2, (1.0 + 2.0 * kk) / (1.0 + 2.0 * kk * r2))
        mu = 1.0 - (xi - 1.0) / kk
        accept = np.where(
            branch1, r3 <= 4.0 * (1.0 / xi - 1.0 / (xi * xi)), 2.0 * r3 <= mu * mu + 1.0 / xi
        )
        ratio[todo[accept]] = xi[accept]
        todo = todo[~accept]
    cos_theta = np.clip(1.0 - (ratio - 1.0) / k, -1.0, 1.0)
    return cos_theta, e / ratio


def _sample_coherent(medium: _Medium, energies_kev: np.ndarray, rng) -> np.ndarray:
    e = energies_kev
    xmax = (e / _HC_KEV_A) ** 2  # q_max² at θ = π
    cmax = np.interp(xmax, medium.ff_x, medium.ff_cum)
    cos = np.empty_like(e)
    todo = np.arange(e.size)
    while todo.size:
        u1, u2 = rng.random((2, todo.size))
        x = np.interp(u1 * cmax[todo], medium.ff_cum, medium.ff_x)
        c = np.clip(1.0 - 2.0 * x / xmax[todo], -1.0, 1.0)
        accept = 2.0 * u2 <= 1.0 + c * c
        cos[todo[accept]] = c[accept]
        todo = todo[~accept]
    return cos


def sample_coherent_cos(
    material: Material | str, energies_kev, rng: np.random.Generator
) -> np.ndarray:
    """Sample cos θ of coherent scatters from Thomson × F²(q) (see :func:`coherent_dcs`).

    q² is drawn from the tabulated cumulative of F² (6001-point q grid, trapezoid rule) on
    [0, q_max²(E)], then accepted with probability ½(1 + cos²θ).  ``energies_kev`` (n,) keV
    within :data:`ENERGY_RANGE_KEV`; returns (n,) float64.
    """
    e = _check_energies(energies_kev, *ENERGY_RANGE_KEV)
    return _sample_coherent(_medium(_as_material(material)), e, rng)


def _rotate(u, v, w, cos_t, rng):
    """New unit directions after scattering by polar cos_t and uniform azimuth; (n,) arrays."""
    phi = 2.0 * np.pi * rng.random(cos_t.size)
    sin_t = np.sqrt(np.clip(1.0 - cos_t * cos_t, 0.0, None))
    cp, sp = np.cos(phi), np.sin(phi)
    s = np.sqrt(np.clip(1.0 - w * w, 0.0, None))
    near_pole = s < 1e-8
    s_safe = np.where(near_pole, 1.0, s)
    un = sin_t * (u * w * cp - v * sp) / s_safe + u * cos_t
    vn = sin_t * (v * w * cp + u * sp) / s_safe + v * cos_t
    wn = -sin_t * cp * s + w * cos_t
    if near_pole.any():
        sign = np.where(w >= 0, 1.0, -1.0)
        un = np.where(near_pole, sin_t * cp, un)
        vn = np.where(near_pole, sin_t * sp, vn)
        wn = np.where(near_pole, sign * cos_t, wn)
    norm = np.sqrt(un * un + vn * vn + wn * wn)
    return un / norm, vn / norm, wn / norm


# --------------------------------------------------------------------------- transport


@dataclass(frozen=True, eq=False)
class DgnResult:
    """Monte Carlo result for monoenergetic beams on one breast model.

    Per-energy arrays are (n,) float64, in the order of ``energies_kev``; energies per incident
    photon in keV.

    Attributes
    ----------
    energies_kev : (n,) incident photon energies, keV.
    dgn : (n,) normalized glandular dose, mGy per mGy of incident air kerma.
    dgn_sigma : (n,) one standard error of ``dgn`` (statistical, from the per-photon scores).
    deposited_interior_kev, deposited_skin_kev : (n,) mean energy deposited per incident photon
        in the interior (adipose/glandular mixture) and in the skin, keV.
    escaped_kev : (n,) mean energy leaving the breast per incident photon, keV (with
        ``scatter=False`` this includes the energy of the scattered photons removed).
    glandular_kev : (n,) mean glandular-weighted interior deposit Σ ΔE μ_en,g/μ_en,mix, keV.
    mean_interactions : (n,) mean number of real interactions per incident photon.
    n_photons : photons per energy.
    thickness_mm, glandular_fraction, skin_mm, radius_mm : the breast model.
    interior_mass_per_area_g_cm2 : interior mass per unit footprint area, g/cm².
    seed : the seed given (None for a Generator or fresh entropy).
    scatter : whether scattered photons were followed.
    """

    energies_kev: np.ndarray
    dgn: np.ndarray
    dgn_sigma: np.ndarray
    deposited_interior_kev: np.ndarray
    deposited_skin_kev: np.ndarray
    escaped_kev: np.ndarray
    glandular_kev: np.ndarray
    mean_interactions: np.ndarray
    n_photons: int
    thickness_mm: float
    glandular_fraction: float
    skin_mm: float
    radius_mm: float
    interior_mass_per_area_g_cm2: float
    seed: object
    scatter: bool

    @property
    def rel_sigma(self) -> np.ndarray:
        """(n,) relative standard error of ``dgn``."""
        return self.dgn_sigma / self.dgn


def _breast_media(glandular_fraction: float, skin: str, adipose: str, glandular: str):
    table = load_materials()
    g = glandular_fraction
    interior = mixture_by_weight(
        f"breast_g{g:g}",
        [(_as_material_in(table, glandular), g), (_as_material_in(table, adipose), 1.0 - g)],
        source=f"{g:g} glandular by weight ({glandular} + {adipose})",
    )
    return (
        _as_material_in(table, skin),
        interior,
        _as_material_in(table, glandular),
        _as_material_in(table, adipose),
    )


def _as_material_in(table: Mapping[str, Material], name: Material | str) -> Material:
    if isinstance(name, Material):
        return name
    try:
        return table[name]
    except KeyError:
        raise KeyError(f"no material {name!r} in the table; have {sorted(table)}") from None


def _region(x, y, z, t_mm, s_mm, r_mm):
    """0 outside, 1 skin, 2 interior; (n,) int8."""
    inside = (z >= 0.0) & (z <= t_mm)
    core = (z >= s_mm) & (z <= t_mm - s_mm)
    if math.isfinite(r_mm):
        rr = x * x + y * y
        half = x >= 0.0
        inside &= half & (rr <= r_mm * r_mm)
        core &= half & (rr <= (r_mm - s_mm) ** 2)
    core &= inside
    return inside.astype(np.int8) + core.astype(np.int8)


def dgn_monoenergetic(
    energies_kev,
    thickness_mm: float,
    glandular_fraction: float,
    *,
    skin_mm: float = 1.45,
    radius_mm: float = 100.0,
    n_photons: int = 100_000,
    seed: int | Sequence[int] | np.random.Generator | None = 0,
    scatter: bool = True,
    skin: Material | str = "skin",
    adipose: Material | str = "adipose",
    glandular: Material | str = "glandular",
    chunk_photons: int = 1 << 18,
) -> DgnResult:
    """Normalized glandular dose DgN(E) by Monte Carlo in the dosimetry breast model.

    See the module docstring for the model.  The photons of all energies are transported
    together (one array, a Python loop over interaction generations only).

    Parameters
    ----------
    energies_kev : float or (n,) array
        Incident photon energies, keV, within :data:`ENERGY_RANGE_KEV`.
    thickness_mm : float
        Compressed thickness T, mm, > 2 ``skin_mm``.
    glandular_fraction : float
        Glandular fraction of the interior by weight, [0, 1] (0 gives the limit described in
        the module docstring).
    skin_mm : float
        Skin thickness, mm, >= 0 (1.45 mm: Huang et al. 2008; older tables used 4 or 5 mm).
    radius_mm : float
        Radius of the semicircular cross-section, mm, > ``skin_mm``; ``math.inf`` for a
        laterally infinite slab (no chest-wall plane).
    n_photons : int
        Incident photons per energy, >= 2.
    seed : int, sequence of ints, numpy.random.Generator or None
        Same seed (and same inputs, ``chunk_photons`` included) -> identical numbers.
    scatter : bool
        ``False``: primary-only deposition (a scattered photon is removed, the Compton electron
        energy still deposited); for closed-form checks.
    skin, adipose, glandular : Material or name in the shipped material table.
    chunk_photons : int
        Photons transported at once (memory ~ 150 bytes each); part of the random stream.

    Returns
    -------
    DgnResult

    Raises
    ------
    ValueError
        NaN or out-of-range input (negative thickness, fraction outside [0, 1], ...).
    """
    e_in = _check_energies(energies_kev, *ENERGY_RANGE_KEV)
    t_mm = _finite_float("thickness_mm", thickness_mm)
    g = _check_fraction(glandular_fraction)
    s_mm = _finite_float("skin_mm", skin_mm)
    if s_mm < 0:
        raise DosimetryError(f"skin_mm must be >= 0, got {s_mm!r}")
    if not t_mm > 2.0 * s_mm or t_mm <= 0:
        raise DosimetryError(
            f"thickness_mm must be positive and exceed twice skin_mm ({2 * s_mm:g} mm), "
            f"got {t_mm!r}"
        )
    if isinstance(radius_mm, bool) or not isinstance(radius_mm, numbers.Real):
        raise TypeError(f"radius_mm must be a real number, got {type(radius_mm).__name__}")
    r_mm = float(radius_mm)
    if math.isnan(r_mm) or not r_mm > s_mm:
        raise DosimetryError(f"radius_mm must exceed skin_mm ({s_mm:g} mm) or be inf, got {r_mm!r}")
    if isinstance(n_photons, bool) or not isinstance(n_photons, numbers.Integral) or n_photons < 2:
        raise DosimetryError(f"n_photons must be an integer >= 2, got {n_photons!r}")
    n_photons = int(n_photons)
    if not isinstance(chunk_photons, numbers.Integral) or chunk_photons < 1:
        raise DosimetryError(f"chunk_photons must be a positive integer, got {chunk_photons!r}")

    skin_m, interior_m, gland_m, adip_m = _breast_media(g, skin, adipose, glandular)
    med_s, med_i = _medium(skin_m), _medium(interior_m)
    muen_g = _medium(gland_m).muen_cm2_g
    ratio_g = muen_g / med_i.muen_cm2_g  # μ_en,g / μ_en,mix
    mu_max = np.maximum(med_s.mu_tot, med_i.mu_tot) if s_mm > 0 else med_i.mu_tot
    # rows: 0 μ_max, 1-3 skin tot/photo/incoh, 4-6 interior tot/photo/incoh, 7 ratio_g
    tables = np.stack(
        [mu_max, med_s.mu_tot, med_s.mu_photo, med_s.mu_incoh]
        + [med_i.mu_tot, med_i.mu_photo, med_i.mu_incoh, ratio_g]
    )
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    n_e = e_in.size
    total = n_e * n_photons
    sums = np.zeros((6, n_e))  # interior, skin, escaped, glandular, glandular², interactions
    for start in range(0, total, int(chunk_photons)):
        stop = min(total, start + int(chunk_photons))
        ebin = np.arange(start, stop) // n_photons
        tallies = _transport_chunk(
            e_in[ebin], ebin, n_e, tables, med_s, med_i, t_mm, s_mm, r_mm, scatter, rng
        )
        sums += tallies

    mean = sums / n_photons
    var = np.clip(mean[4] - mean[3] ** 2, 0.0, None) * n_photons / (n_photons - 1)
    sigma_g = np.sqrt(var / n_photons)
    t_int_cm = (t_mm - 2.0 * s_mm) / 10.0
    area_frac = ((r_mm - s_mm) / r_mm) ** 2 if math.isfinite(r_mm) else 1.0
    m_area = interior_m.density_g_cm3 * t_int_cm * area_frac  # g/cm²
    from phantomgen.xray.spectra import muen_rho_air

    kerma_per_fluence = e_in * muen_rho_air(e_in)  # keV cm²/g
    scale = 1.0 / (m_area * kerma_per_fluence)
    return DgnResult(
        energies_kev=_ro(e_in),
        dgn=_ro(mean[3] * scale),
        dgn_sigma=_ro(sigma_g * scale),
        deposited_interior_kev=_ro(mean[0]),
        deposited_skin_kev=_ro(mean[1]),
        escaped_kev=_ro(mean[2]),
        glandular_kev=_ro(mean[3]),
        mean_interactions=_ro(mean[5]),
        n_photons=n_photons,
        thickness_mm=t_mm,
        glandular_fraction=g,
        skin_mm=s_mm,
        radius_mm=r_mm,
        interior_mass_per_area_g_cm2=float(m_area),
        seed=None if isinstance(seed, np.random.Generator) else seed,
        scatter=bool(scatter),
    )


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


def _transport_chunk(e, ebin, n_e, tables, med_s, med_i, t_mm, s_mm, r_mm, scatter, rng):
    """Transport one chunk of photons; return (6, n_e) per-energy sums (see caller)."""
    n = e.size
    if math.isfinite(r_mm):  # uniform over the half-disc footprint
        rad = r_mm * np.sqrt(rng.random(n))
        phi = np.pi * (rng.random(n) - 0.5)
        x, y = rad * np.cos(phi), rad * np.sin(phi)
    else:
        x, y = np.zeros(n), np.zeros(n)
    z = np.zeros(n)
    u, v, w = np.zeros(n), np.zeros(n), np.ones(n)
    pid = np.arange(n)
    score = np.zeros(n)  # per-photon glandular-weighted deposit
    dep_int = np.zeros(n_e)
    dep_skin = np.zeros(n_e)
    escaped = np.zeros(n_e)
    inter = np.zeros(n_e)
    e = e.copy()

    def add(acc, idx, val):
        acc += np.bincount(ebin[idx], weights=val, minlength=n_e)

    while pid.size:
        i, f = _grid_weights(e)
        mu_max = _lookup(tables[0], i, f)
        step = -np.log1p(-rng.random(pid.size)) / mu_max
        x, y, z = x + u * step, y + v * step, z + w * step
        reg = _region(x, y, z, t_mm, s_mm, r_mm)
        out = reg == 0
        if out.any():
            add(escaped, pid[out], e[out])
        in_skin = reg == 1
        rows = np.where(in_skin, 1, 4)
        mu_tot = tables[rows, i] * (1.0 - f) + tables[rows, i + 1] * f
        r = rng.random(pid.size) * mu_max
        real = (~out) & (r < mu_tot)
        # interaction type by partial cross-sections of the region's medium
        mu_pe = tables[rows + 1, i] * (1.0 - f) + tables[rows + 1, i + 1] * f
        mu_in = tables[rows + 2, i] * (1.0 - f) + tables[rows + 2, i + 1] * f
        photo = real & (r < mu_pe)
        incoh = real & ~photo & (r < mu_pe + mu_in)
        coh = real & ~photo & ~incoh
        ratio = _lookup(tables[7], i, f)
        add(inter, pid[real], np.ones(int(real.sum())))
        alive = ~out & ~photo
        de = np.where(photo, e, 0.0)  # energy deposited at this generation's interaction
        if incoh.any():
            ci = np.flatnonzero(incoh)
            cos_c, e_new = sample_klein_nishina(e[ci], rng)
            de[ci] = e[ci] - e_new
            if scatter:
                low = e_new < ENERGY_CUTOFF_KEV
                de[ci[low]] += e_new[low]
                alive[ci[low]] = False
                u[ci], v[ci], w[ci] = _rotate(u[ci], v[ci], w[ci], cos_c, rng)
                e[ci] = e_new
            else:
                add(escaped, pid[ci], e_new)
                alive[ci] = False
        if coh.any():
            hi = np.flatnonzero(coh)
            if scatter:
                sk = in_skin[hi]
                cos_h = np.empty(hi.size)
                for med, sel in ((med_s, sk), (med_i, ~sk)):
                    if sel.any():
                        cos_h[sel] = _sample_coherent(med, e[hi[sel]], rng)
                u[hi], v[hi], w[hi] = _rotate(u[hi], v[hi], w[hi], cos_h, rng)
            else:
                add(escaped, pid[hi], e[hi])
                alive[hi] = False
        hit = np.flatnonzero(real & (de > 0))
        sk = in_skin[hit]
        add(dep_skin, pid[hit[sk]], de[hit[sk]])
        core = hit[~sk]
        add(dep_int, pid[core], de[core])
        score[pid[core]] += de[core] * ratio[core]
        keep = np.flatnonzero(alive)
        x, y, z, u, v, w, e, pid = (a[keep] for a in (x, y, z, u, v, w, e, pid))

    all_ids = np.arange(n)
    g_sum = np.bincount(ebin[all_ids], weights=score, minlength=n_e)
    g_sq = np.bincount(ebin[all_ids], weights=score * score, minlength=n_e)
    return np.stack([dep_int, dep_skin, escaped, g_sum, g_sq, inter])


# --------------------------------------------------------------------------- the shipped table


@dataclass(frozen=True, eq=False)
class DgnTable:
    """A tabulated DgN(E, T, w_g) with its statistical uncertainty and provenance.

    Attributes
    ----------
    energies_kev : (ne,) increasing, keV.
    thickness_mm : (nt,) increasing, mm.
    glandular_fraction : (ng,) increasing, by weight.
    dgn : (ne, nt, ng) float64, mGy/mGy.
    dgn_sigma : (ne, nt, ng) float64, one standard error, mGy/mGy.
    n_photons : (ne,) int, photons per grid point at each energy.
    seed : base seed; the build's seeding scheme is in ``tools/build_dgn_table.py``.
    skin_mm, radius_mm : the breast model.
    materials : ``"skin=..., adipose=..., glandular=..."`` table names.
    version : phantomgen version that built it.
    build_seconds : wall time of the build.
    path : the file read (None if built in memory).
    """

    energies_kev: np.ndarray
    thickness_mm: np.ndarray
    glandular_fraction: np.ndarray
    dgn: np.ndarray
    dgn_sigma: np.ndarray
    n_photons: np.ndarray
    seed: int
    skin_mm: float
    radius_mm: float
    materials: str
    version: str
    build_seconds: float
    path: Path | None = None

    def __post_init__(self):
        arrs = {}
        for name in ("energies_kev", "thickness_mm", "glandular_fraction", "dgn", "dgn_sigma"):
            a = np.array(getattr(self, name), dtype=np.float64)
            a.flags.writeable = False
            arrs[name] = a
            object.__setattr__(self, name, a)
        shape = (arrs["energies_kev"].size, arrs["thickness_mm"].size)
        shape += (arrs["glandular_fraction"].size,)
        for name in ("energies_kev", "thickness_mm", "glandular_fraction"):
            a = arrs[name]
            if a.ndim != 1 or a.size < 2 or np.any(np.diff(a) <= 0):
                raise DosimetryError(f"DgnTable: {name} must be increasing with >= 2 entries")
        if arrs["dgn"].shape != shape or arrs["dgn_sigma"].shape != shape:
            raise DosimetryError(f"DgnTable: dgn and dgn_sigma must have shape {shape}")
        n = np.array(np.broadcast_to(self.n_photons, shape[:1]), dtype=np.int64)
        n.flags.writeable = False
        object.__setattr__(self, "n_photons", n)
        if not np.all(arrs["dgn"] > 0):
            raise DosimetryError("DgnTable: dgn must be positive everywhere (log interpolation)")

    @property
    def rel_sigma(self) -> np.ndarray:
        """(ne, nt, ng) relative standard error."""
        return self.dgn_sigma / self.dgn

    def _check_point(self, thickness_mm, glandular_fraction):
        t = _finite_float("thickness_mm", thickness_mm)
        g = _check_fraction(glandular_fraction)
        tlo, thi = self.thickness_mm[0], self.thickness_mm[-1]
        if not tlo <= t <= thi:
            raise DosimetryError(
                f"thickness_mm={t:g} is outside the tabulated range {tlo:g}-{thi:g} mm"
            )
        glo, ghi = self.glandular_fraction[0], self.glandular_fraction[-1]
        if not glo <= g <= ghi:
            raise DosimetryError(
                f"glandular_fraction={g:g} is outside the tabulated range {glo:g}-{ghi:g}"
            )
        return t, g

    def dgn_at(self, energies_kev, thickness_mm: float, glandular_fraction: float) -> np.ndarray:
        """Interpolated DgN, mGy/mGy: (n,) for energies (n,) keV at one (T, w_g).

        ln DgN is interpolated with a monotone cubic (PCHIP) in ln T — ln-ln because
        DgN ~ 1/T for thick breasts — then linearly in w_g and in E.  Measured against fresh
        runs between grid points the interpolation error is below 1 % (docs/dosimetry.md).
        Raises ``ValueError`` outside the tabulated ranges.
        """
        from scipy.interpolate import PchipInterpolator

        t, g = self._check_point(thickness_mm, glandular_fraction)
        e = _check_energies(energies_kev, self.energies_kev[0], self.energies_kev[-1])
        gg = self.glandular_fraction
        jg = int(np.clip(np.searchsorted(gg, g) - 1, 0, gg.size - 2))
        fg = (g - gg[jg]) / (gg[jg + 1] - gg[jg])
        log_d = np.log(self.dgn[:, :, jg : jg + 2])  # (ne, nt, 2)
        cols = PchipInterpolator(np.log(self.thickness_mm), log_d, axis=1)(math.log(t))
        plane = cols[:, 0] * (1.0 - fg) + cols[:, 1] * fg
        return np.exp(np.interp(e, self.energies_kev, plane))


def load_dgn_table(path: str | Path | None = None) -> DgnTable:
    """Read a DgN table (default: the shipped ``phantomgen/xray/data/dgn_table.npz``).

    Raises ``FileNotFoundError`` (with the regeneration command) if it is missing.
    """
    p = DEFAULT_TABLE if path is None else Path(path)
    return _load_table_cached(p.resolve(), p.stat().st_mtime_ns if p.is_file() else -1)


@functools.lru_cache(maxsize=4)
def _load_table_cached(p: Path, _mtime: int) -> DgnTable:
    if not p.is_file():
        raise FileNotFoundError(
            f"{p}: DgN table not found; regenerate it with: python tools/build_dgn_table.py"
        )
    with np.load(p, allow_pickle=False) as z:
        return DgnTable(
            energies_kev=z["energies_kev"],
            thickness_mm=z["thickness_mm"],
            glandular_fraction=z["glandular_fraction"],
            dgn=z["dgn"],
            dgn_sigma=z["dgn_sigma"],
            n_photons=z["n_photons"],
            seed=int(z["seed"]),
            skin_mm=float(z["skin_mm"]),
            radius_mm=float(z["radius_mm"]),
            materials=str(z["materials"]),
            version=str(z["version"]),
            build_seconds=float(z["build_seconds"]),
            path=p,
        )


#: Air-kerma fraction of a spectrum allowed outside the table's energy range (dropped).
MAX_KERMA_OUTSIDE = 1e-4


def spectral_dgn(
    spectrum_energies_kev,
    fluence,
    thickness_mm: float,
    glandular_fraction: float,
    table: DgnTable | None = None,
) -> float:
    """Spectral DgN = Σ DgN(E_i) K_i / Σ K_i, mGy/mGy, K_i = Φ_i E_i (μ_en/ρ)_air(E_i).

    Parameters
    ----------
    spectrum_energies_kev : (k,) bin centres, keV.
    fluence : (k,) photons per bin (any scale), >= 0.
    thickness_mm, glandular_fraction : the breast, within the table's ranges.
    table : DgnTable, default :func:`load_dgn_table`.

    Bins outside the table's energy range are dropped if they carry at most
    :data:`MAX_KERMA_OUTSIDE` of the air kerma (SpekPy spectra have ~1e-20 below 5 keV);
    otherwise ``ValueError`` naming the range.
    """
    tab = load_dgn_table() if table is None else table
    e = np.atleast_1d(np.asarray(spectrum_energies_kev, dtype=np.float64))
    phi = np.atleast_1d(np.asarray(fluence, dtype=np.float64))
    if e.ndim != 1 or e.shape != phi.shape or e.size == 0:
        raise DosimetryError(
            "spectral_dgn: energies and fluence must be (k,) arrays of equal shape"
        )
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(phi))) or np.any(phi < 0):
        raise DosimetryError("spectral_dgn: energies must be finite and fluence finite and >= 0")
    tab._check_point(thickness_mm, glandular_fraction)
    from phantomgen.xray.spectra import muen_rho_air

    ok_e = (e >= 1.0) & (e <= 150.0)
    kerma = np.zeros_like(e)
    kerma[ok_e] = phi[ok_e] * e[ok_e] * muen_rho_air(e[ok_e])
    lo, hi = tab.energies_kev[0], tab.energies_kev[-1]
    inside = (e >= lo) & (e <= hi)
    total = kerma.sum() + np.sum(phi[~ok_e] * e[~ok_e])  # (crude weight off the air table)
    if not total > 0:
        raise DosimetryError("spectral_dgn: the spectrum has no air kerma")
    outside = 1.0 - kerma[inside].sum() / total
    if outside > MAX_KERMA_OUTSIDE:
        raise DosimetryError(
            f"spectral_dgn: {outside:.3g} of the air kerma lies outside the tabulated energy "
            f"range {lo:g}-{hi:g} keV (at most {MAX_KERMA_OUTSIDE:g} allowed)"
        )
    d = tab.dgn_at(e[inside], thickness_mm, glandular_fraction)
    return float(np.sum(d * kerma[inside]) / kerma[inside].sum())


def mean_glandular_dose_mgy(
    spectrum,
    thickness_mm: float,
    glandular_fraction: float,
    entrance_air_kerma_mgy: float,
    table: DgnTable | None = None,
) -> float:
    """Mean glandular dose, mGy = spectral DgN × incident air kerma at the top surface.

    ``spectrum`` is a :class:`phantomgen.xray.spectra.Spectrum` (or anything with ``energies_kev``
    and ``fluence``); ``entrance_air_kerma_mgy`` the incident air kerma (no backscatter) at the
    top breast surface, mGy, >= 0.
    """
    k = _finite_float("entrance_air_kerma_mgy", entrance_air_kerma_mgy)
    if k < 0:
        raise DosimetryError(f"entrance_air_kerma_mgy must be >= 0, got {k!r}")
    dgn = spectral_dgn(
        spectrum.energies_kev, spectrum.fluence, thickness_mm, glandular_fraction, table
    )
    return dgn * k


#: Glandular weight fraction of the phantom materials that make up breast tissue for dosimetry.
#: Skin (and any other material, e.g. a lesion) is not breast tissue here: DgN's glandular mass
#: is that of the interior, as in Boone's and Dance's breast models.
GLANDULAR_WEIGHT_OF_MATERIAL: Mapping[str, float] = MappingProxyType(
    {"adipose": 0.0, "fgt25": 0.25, "fgt75": 0.75, "fgt100": 1.0, "glandular": 1.0}
)


def breast_glandular_fraction_by_weight(phantom) -> float:
    """Glandular fraction by weight of a phantom's breast tissue (skin excluded).

    Each surface bounds a region of its material minus the surfaces nested directly inside
    it (their ``parent`` is this surface); the region's mass is its enclosed-volume difference
    times the material's density (:func:`phantomgen.xray.materials.load_materials`).  The result is
    Σ w_m M_m / Σ M_m over the regions whose material is in
    :data:`GLANDULAR_WEIGHT_OF_MATERIAL`, the homogeneous-breast composition a DgN table needs.

    Parameters
    ----------
    phantom : SurfacePhantom

    Returns
    -------
    float
        In [0, 1].
    """
    table = load_materials()
    surfaces = list(phantom.surfaces)
    volume = {s.name: abs(s.volume_mm3) for s in surfaces}
    inner = {s.name: 0.0 for s in surfaces}
    for s in surfaces:
        if s.parent in inner:
            inner[s.parent] += volume[s.name]
    mass = gland = 0.0
    for s in surfaces:
        w = GLANDULAR_WEIGHT_OF_MATERIAL.get(s.material)
        if w is None:
            continue
        rho = _as_material_in(table, s.material).density_g_cm3
        m = max(volume[s.name] - inner[s.name], 0.0) * rho
        mass += m
        gland += w * m
    if mass <= 0:
        raise DosimetryError(
            "the phantom has no breast tissue for dosimetry: no surface of material "
            f"{sorted(GLANDULAR_WEIGHT_OF_MATERIAL)}; check the surfaces' materials"
        )
    return gland / mass
