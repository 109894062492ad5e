"""X-ray spectra for mammography and breast tomosynthesis.

Spectra come from `SpekPy <https://bitbucket.org/spekpy/spekpy_release>`_ (Poludniowski et al.,
Med Phys 48:3630, 2021; mammography models: Med Phys 48:3615, 2021), a deterministic model of
bremsstrahlung and characteristic emission from W, Mo and Rh anodes. SpekPy is an optional
dependency: importing this module never needs it, :func:`make_spectrum` does.

Units and conventions
---------------------
- Energies in keV; ``energies_kev`` are bin centres, bins are contiguous and ``bin_kev`` wide.
- ``fluence[i]`` is photons per mm² per mAs in bin ``i`` (not per keV) at ``distance_mm`` from the
  focal spot, on the central axis. SpekPy returns photons per cm² (per keV when ``diff=True``) at
  its default 100 cm and 1 mAs; :func:`make_spectrum` asks for per-bin values and divides by 100
  (cm² → mm²), so a fresh spectrum is at ``distance_mm = 1000``. :meth:`Spectrum.at_distance`
  rescales by the inverse square law only (no extra air attenuation).
- Air attenuation between the focal spot and the point of interest is *not* included unless asked
  for with ``air_mm`` (a filter of dry air). HVL and air kerma conventions follow SpekPy: kerma
  in µGy, HVL in mm of Al of density 2.70 g/cm³.

Half-value layers are reported twice: SpekPy's own ``get_hvl1()`` and an independent
Beer–Lambert calculation (:func:`hvl_from_fluence`) that uses xraydb attenuation for Al (Elam
tables) and the NIST μ_en/ρ of dry air (:data:`MUEN_AIR_NIST`) as the kerma weight. xraydb only
offers total/photo cross-sections, not energy-absorption coefficients, hence the table.
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass, field, replace

import numpy as np

from phantomgen.core.errors import PhantomgenError


class SpectrumError(PhantomgenError):
    """An x-ray spectrum request that cannot be modelled."""


__all__ = [
    "AL_DENSITY_G_CM3",
    "KVP_RANGE",
    "MATERIAL_ALIASES",
    "MUEN_AIR_NIST",
    "PRESETS",
    "TARGETS",
    "Spectrum",
    "SpectrumSpec",
    "air_kerma_from_fluence",
    "hvl_from_fluence",
    "make_spectrum",
    "muen_rho_air",
    "rebin",
    "rebin_fluence",
]

#: Anode materials accepted. SpekPy also models Cr, Cu, Ag and Au anodes, which are not used
#: in breast imaging.
TARGETS = ("W", "Mo", "Rh")

#: Tube potentials accepted [kV]. SpekPy's non-W anodes are limited to 10–50 kV; breast imaging
#: uses roughly 20–49 kV, so the same window is applied to every anode.
KVP_RANGE = (20.0, 50.0)

#: Energy bin widths accepted [keV], inclusive.
BIN_RANGE_KEV = (0.5, 1.0)

#: Common names → SpekPy material names (SpekPy has no "PMMA" entry).
MATERIAL_ALIASES = {
    "PMMA": "Perspex",
    "pmma": "Perspex",
    "acrylic": "Perspex",
    "air": "Air",
    "Aluminium": "Al",
    "aluminum": "Al",
    "beryllium": "Be",
}

#: Al density used by both HVL calculations [g/cm³]; SpekPy's ``Al.comp`` and xraydb use 2.70.
AL_DENSITY_G_CM3 = 2.70

#: NIST mass energy-absorption coefficients μ_en/ρ of dry air (near sea level) [cm²/g] versus
#: photon energy [keV], 1–150 keV: J. H. Hubbell and S. M. Seltzer, "Tables of X-Ray Mass
#: Attenuation Coefficients and Mass Energy-Absorption Coefficients", NISTIR 5632 (1995),
#: Table 4, https://physics.nist.gov/PhysRefData/XrayMassCoef/ComTab/air.html . The Ar K edge
#: (3.2029 keV) appears twice: value just below, then just above.
MUEN_AIR_NIST = (
    (1.0, 3599.0),
    (1.5, 1188.0),
    (2.0, 526.2),
    (3.0, 161.4),
    (3.2029, 133.0),
    (3.2029, 146.0),
    (4.0, 76.36),
    (5.0, 39.31),
    (6.0, 22.70),
    (8.0, 9.446),
    (10.0, 4.742),
    (15.0, 1.334),
    (20.0, 0.5389),
    (30.0, 0.1537),
    (40.0, 0.06833),
    (50.0, 0.04098),
    (60.0, 0.03041),
    (80.0, 0.02407),
    (100.0, 0.02325),
    (150.0, 0.02496),
)

_KEV_TO_J = 1.602176634e-16
_AR_K_EDGE_KEV = 3.2029


def muen_rho_air(energies_kev):
    """NIST μ_en/ρ of dry air [cm²/g] at ``energies_kev`` ((k,) float, 1–150 keV).

    Log–log interpolation of :data:`MUEN_AIR_NIST` (the interpolation NIST recommends), done
    separately below and above the Ar K edge. Raises ``ValueError`` outside 1–150 keV.
    """
    e = np.asarray(energies_kev, dtype=float)
    table = np.asarray(MUEN_AIR_NIST)
    if np.any(e < table[0, 0]) or np.any(e > table[-1, 0]):
        raise SpectrumError(
            f"muen_rho_air: energies must lie in {table[0, 0]}–{table[-1, 0]} keV (the tabulated "
            f"range); got {e.min():.3g}–{e.max():.3g} keV"
        )
    split = int(np.flatnonzero(table[:, 0] == _AR_K_EDGE_KEV)[0]) + 1
    lo, hi = table[:split], table[split:]
    loge = np.log(e)
    below = np.interp(loge, np.log(lo[:, 0]), np.log(lo[:, 1]))
    above = np.interp(loge, np.log(hi[:, 0]), np.log(hi[:, 1]))
    return np.exp(np.where(e < _AR_K_EDGE_KEV, below, above))


def _mu_al_per_mm(energies_kev):
    """Linear attenuation coefficient of Al [1/mm] from xraydb (Elam), density 2.70 g/cm³."""
    try:
        import xraydb
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "our Beer–Lambert HVL needs xraydb for Al attenuation: pip install xraydb"
        ) from exc
    e_ev = np.asarray(energies_kev, dtype=float) * 1e3
    return np.asarray(xraydb.material_mu("Al", e_ev, density=AL_DENSITY_G_CM3)) / 10.0


def air_kerma_from_fluence(energies_kev, fluence_per_mm2):
    """Air kerma [µGy] of a binned fluence.

    ``energies_kev`` (k,) bin centres; ``fluence_per_mm2`` (k,) photons per mm² in each bin.
    K = Σ Φ_i E_i (μ_en/ρ)_air(E_i), with μ_en/ρ from :func:`muen_rho_air`.
    """
    e = np.asarray(energies_kev, dtype=float)
    phi_cm2 = np.asarray(fluence_per_mm2, dtype=float) * 100.0  # per mm² → per cm²
    gy = np.sum(phi_cm2 * e * _KEV_TO_J * muen_rho_air(e) * 1e3)  # cm²/g → cm²/kg
    return float(gy * 1e6)


def hvl_from_fluence(energies_kev, fluence, *, mu_per_mm=None, tol_mm=1e-7):
    """First half-value layer [mm] by Beer–Lambert over a binned spectrum.

    ``energies_kev`` (k,) bin centres; ``fluence`` (k,) photons per bin (any scale);
    ``mu_per_mm`` (k,) linear attenuation of the absorber [1/mm] (default: Al from xraydb).
    Finds t with K(t) = K(0)/2, K(t) = Σ Φ_i E_i (μ_en/ρ)_air,i exp(−μ_i t), by bisection
    (K is strictly decreasing, so the root is unique). Raises ``ValueError`` on an empty spectrum.
    """
    e = np.asarray(energies_kev, dtype=float)
    w = np.asarray(fluence, dtype=float) * e * muen_rho_air(e)
    mu = _mu_al_per_mm(e) if mu_per_mm is None else np.asarray(mu_per_mm, dtype=float)
    if e.shape != w.shape or mu.shape != e.shape:
        raise SpectrumError("energies_kev, fluence and mu_per_mm must all have shape (k,)")
    k0 = w.sum()
    if not k0 > 0:
        raise SpectrumError("hvl_from_fluence: the spectrum carries no air kerma")

    def frac(t):
        return np.sum(w * np.exp(-mu * t)) / k0

    lo, hi = 0.0, 1.0 / float(mu[w > 0].max())
    while frac(hi) > 0.5:
        lo, hi = hi, 2.0 * hi
    while hi - lo > tol_mm:
        mid = 0.5 * (lo + hi)
        if frac(mid) > 0.5:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _material(name):
    return MATERIAL_ALIASES.get(name, name)


@dataclass(frozen=True)
class SpectrumSpec:
    """What to ask SpekPy for. Hashable, so spectra are cached per spec.

    target: anode, one of :data:`TARGETS`.
    filter_material, filter_mm: the added (K-edge or Al) filter and its thickness [mm].
    kvp: tube potential [kV], within :data:`KVP_RANGE`.
    anode_angle_deg: anode angle [deg]; 12° is SpekPy's default and its mammography-validation
        geometry; clinical tubes use roughly 0–16° (with tube tilt).
    bin_kev: energy bin width [keV], 0.5–1.0.
    extra_filters: further ``(material, mm)`` layers, e.g. the Be tube window (mammography tubes
        have ~0.5–1 mm Be) and a compression paddle (``("PMMA", 2.5)``; "PMMA" maps to SpekPy's
        "Perspex", ρ 1.19). Material names are SpekPy names or :data:`MATERIAL_ALIASES`.
    air_mm: dry air between focal spot and point of interest [mm] (0: none, SpekPy's default).
    """

    target: str = "W"
    filter_material: str = "Rh"
    filter_mm: float = 0.05
    kvp: float = 28.0
    anode_angle_deg: float = 12.0
    bin_kev: float = 0.5
    extra_filters: tuple[tuple[str, float], ...] = (("Be", 0.5),)
    air_mm: float = 0.0

    def __post_init__(self):
        if self.target not in TARGETS:
            raise SpectrumError(
                f"SpectrumSpec: unknown target {self.target!r}; use one of {TARGETS} "
                "(W for W/Rh, W/Ag, W/Al; Mo for Mo/Mo, Mo/Rh)"
            )
        if not isinstance(self.filter_material, str) or not self.filter_material:
            raise SpectrumError(
                f"SpectrumSpec: filter_material must be a material name such as 'Rh', 'Ag', "
                f"'Mo' or 'Al'; got {self.filter_material!r}"
            )
        _check_mm("filter_mm", self.filter_mm)
        lo, hi = KVP_RANGE
        if not (_is_real(self.kvp) and lo <= self.kvp <= hi):
            raise SpectrumError(
                f"SpectrumSpec: kvp={self.kvp!r} is outside the mammography range {lo:g}–{hi:g} kV "
                "(SpekPy models Mo/Rh anodes only up to 50 kV); pick e.g. kvp=28.0"
            )
        if not (_is_real(self.anode_angle_deg) and 0 < self.anode_angle_deg < 90):
            raise SpectrumError(
                f"SpectrumSpec: anode_angle_deg={self.anode_angle_deg!r} must be in (0, 90) deg; "
                "mammography tubes use about 0–16 deg (SpekPy default 12)"
            )
        blo, bhi = BIN_RANGE_KEV
        if not (_is_real(self.bin_kev) and blo <= self.bin_kev <= bhi):
            raise SpectrumError(
                f"SpectrumSpec: bin_kev={self.bin_kev!r} must be within {blo}–{bhi} keV; use "
                f"bin_kev=0.5 and rebin() to coarser bins if needed"
            )
        filters = self.extra_filters
        if not isinstance(filters, tuple) or not all(
            isinstance(f, tuple) and len(f) == 2 and isinstance(f[0], str) for f in filters
        ):
            raise SpectrumError(
                "SpectrumSpec: extra_filters must be a tuple of (material, mm) tuples, e.g. "
                f"(('Be', 0.5), ('PMMA', 2.5)); got {filters!r}"
            )
        for name, mm in filters:
            _check_mm(f"extra_filters thickness of {name!r}", mm)
        _check_mm("air_mm", self.air_mm)

    @property
    def label(self):
        """Short label like ``"W/Rh 28 kVp"``."""
        return f"{self.target}/{self.filter_material} {self.kvp:g} kVp"

    def filters(self):
        """All filter layers as SpekPy ``(material, mm)`` pairs, in beam order."""
        layers = [(self.filter_material, self.filter_mm), *self.extra_filters]
        if self.air_mm > 0:
            layers.append(("Air", self.air_mm))
        return tuple((_material(m), float(t)) for m, t in layers)


def _is_real(value):
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check_mm(what, value):
    if not (_is_real(value) and math.isfinite(value) and value >= 0):
        raise SpectrumError(
            f"SpectrumSpec: {what} must be a finite thickness ≥ 0 in mm; got {value!r}"
        )


#: Typical clinical target/filter combinations (no compression paddle; 0.5 mm Be window, 12°).
#: Filter thicknesses: W/Rh 50 µm Rh and W/Ag 50 µm Ag (Hologic Selenia Dimensions 2D; W/Rh
#: 50 µm is also Siemens Mammomat Inspiration and the VICTRE seed spectrum, Badano et al., JAMA
#: Netw Open 1:e185474, 2018); W/Al 0.7 mm Al (Hologic Selenia Dimensions tomosynthesis);
#: Mo/Mo 30 µm Mo and Mo/Rh 25 µm Rh (GE Senographe and older units; the values used in the
#: dosimetry tables of Dance et al., Phys Med Biol 45:3225, 2000). The kVp values are typical
#: of a ~50 mm breast, not any vendor's AEC table.
PRESETS = {
    "W/Rh": SpectrumSpec("W", "Rh", 0.050, 28.0),
    "W/Ag": SpectrumSpec("W", "Ag", 0.050, 30.0),
    "Mo/Mo": SpectrumSpec("Mo", "Mo", 0.030, 28.0),
    "Mo/Rh": SpectrumSpec("Mo", "Rh", 0.025, 28.0),
    "W/Al": SpectrumSpec("W", "Al", 0.70, 30.0),
}


@dataclass(frozen=True, eq=False)
class Spectrum:
    """A binned x-ray spectrum on the central axis.

    energies_kev: (k,) float bin centres [keV], contiguous bins ``bin_kev`` wide.
    fluence: (k,) float photons per mm² per mAs in each bin, at ``distance_mm``.
    spec: the :class:`SpectrumSpec` it was made from.
    bin_kev: bin width [keV].
    distance_mm: focal-spot distance the fluence refers to [mm] (1000 from SpekPy).
    spekpy_hvl_mm_al: SpekPy's ``get_hvl1()`` [mm Al] (None if not from SpekPy).
    spekpy_air_kerma_ugy_per_mas_1m: SpekPy's ``get_kerma(norm=True)`` at 1 m [µGy/mAs].

    Arrays are read-only (spectra are cached and shared).
    """

    energies_kev: np.ndarray
    fluence: np.ndarray
    spec: SpectrumSpec
    bin_kev: float
    distance_mm: float = 1000.0
    spekpy_hvl_mm_al: float | None = None
    spekpy_air_kerma_ugy_per_mas_1m: float | None = field(default=None)

    def __post_init__(self):
        e = np.array(self.energies_kev, dtype=float)
        f = np.array(self.fluence, dtype=float)
        if e.ndim != 1 or e.shape != f.shape or e.size == 0:
            raise SpectrumError("Spectrum: energies_kev and fluence must be (k,) arrays, k ≥ 1")
        if np.any(f < 0) or not np.all(np.isfinite(f)):
            raise SpectrumError("Spectrum: fluence must be finite and ≥ 0")
        d = _as_float(self.distance_mm)
        if d is None or not (math.isfinite(d) and d > 0):
            raise SpectrumError(
                f"Spectrum: distance_mm must be a finite number > 0; got {self.distance_mm!r}"
            )
        e.flags.writeable = False
        f.flags.writeable = False
        object.__setattr__(self, "energies_kev", e)
        object.__setattr__(self, "fluence", f)

    @property
    def total_fluence(self):
        """Photons per mm² per mAs at ``distance_mm``."""
        return float(self.fluence.sum())

    @property
    def normalized(self):
        """(k,) fluence divided by its sum (a probability per bin)."""
        return self.fluence / self.fluence.sum()

    @property
    def mean_energy_kev(self):
        """Fluence-weighted mean photon energy [keV]."""
        return float(np.sum(self.energies_kev * self.fluence) / self.fluence.sum())

    @property
    def hvl_mm_al(self):
        """First HVL [mm Al], our Beer–Lambert (xraydb Al, NIST air μ_en/ρ)."""
        return hvl_from_fluence(self.energies_kev, self.fluence)

    def hvl_report(self):
        """``{"spekpy": ..., "beer_lambert": ..., "rel_diff": ...}`` first HVLs [mm Al]."""
        ours = self.hvl_mm_al
        theirs = self.spekpy_hvl_mm_al
        rel = None if theirs is None else (ours - theirs) / theirs
        return {"spekpy": theirs, "beer_lambert": ours, "rel_diff": rel}

    def air_kerma_ugy_per_mas(self, distance_mm=None):
        """Air kerma per mAs [µGy/mAs] at ``distance_mm`` (default: ``self.distance_mm``).

        Computed from the binned fluence with NIST μ_en/ρ of air, inverse-square scaled (no air
        attenuation beyond ``spec.air_mm``).
        """
        k = air_kerma_from_fluence(self.energies_kev, self.fluence)
        if distance_mm is None:
            return k
        return k * (self.distance_mm / _positive("distance_mm", distance_mm)) ** 2

    def at_distance(self, distance_mm):
        """The same spectrum with fluence referred to ``distance_mm`` (inverse square)."""
        d = _positive("distance_mm", distance_mm)
        scale = (self.distance_mm / d) ** 2
        return replace(self, fluence=self.fluence * scale, distance_mm=d)

    def rebin(self, bin_kev):
        """Coarser bins of width ``bin_kev`` preserving total fluence; see :func:`rebin`."""
        return rebin(self, bin_kev)


def _as_float(value):
    """``float(value)`` for a number (also a 0-d array), None for a string, bool or non-number."""
    if isinstance(value, (str, bytes, bool)):
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _positive(what, value):
    v = _as_float(value)
    if v is None or not (math.isfinite(v) and v > 0):
        raise SpectrumError(f"{what} must be a positive finite number of mm; got {value!r}")
    return v


def rebin_fluence(energies_kev, fluence, bin_kev, new_bin_kev):
    """Rebin a contiguous binned fluence to width ``new_bin_kev``, preserving the total.

    ``energies_kev`` (k,) centres of bins ``bin_kev`` wide; ``fluence`` (k,) counts per bin.
    New bins start at the first old lower edge; the last new bin may stick out past the old
    upper edge (it then holds only what lies below it). Fluence is assumed uniform within an
    old bin, so a bin split between two new bins is shared by overlap. Returns
    ``(centres (m,), fluence (m,))``. ``new_bin_kev`` must be ≥ ``bin_kev``.
    """
    e = np.asarray(energies_kev, dtype=float)
    f = np.asarray(fluence, dtype=float)
    if e.ndim != 1 or e.shape != f.shape:
        raise SpectrumError("rebin_fluence: energies_kev and fluence must both be (k,)")
    if _as_float(new_bin_kev) is None or not math.isfinite(_as_float(new_bin_kev)):
        raise SpectrumError(
            f"rebin_fluence: new_bin_kev must be a finite number of keV; got {new_bin_kev!r}"
        )
    if not new_bin_kev >= bin_kev * (1 - 1e-9):
        raise SpectrumError(
            f"rebin_fluence: new_bin_kev={new_bin_kev} is finer than the current {bin_kev} keV; "
            "only coarsening preserves information — make the spectrum at the finer bin instead"
        )
    old_edges = np.append(e - bin_kev / 2, e[-1] + bin_kev / 2)
    span = old_edges[-1] - old_edges[0]
    m = max(1, int(math.ceil(span / new_bin_kev - 1e-9)))
    new_edges = old_edges[0] + new_bin_kev * np.arange(m + 1)
    cum = np.concatenate(([0.0], np.cumsum(f)))
    cum_new = np.interp(new_edges, old_edges, cum)  # piecewise linear = uniform within bins
    return 0.5 * (new_edges[:-1] + new_edges[1:]), np.diff(cum_new)


def rebin(spectrum, bin_kev):
    """A :class:`Spectrum` with bins ``bin_kev`` wide (≥ current), total fluence preserved."""
    e, f = rebin_fluence(spectrum.energies_kev, spectrum.fluence, spectrum.bin_kev, bin_kev)
    return replace(spectrum, energies_kev=e, fluence=f, bin_kev=float(bin_kev))


def make_spectrum(spec=None):
    """The SpekPy spectrum for ``spec`` (default: :class:`SpectrumSpec`'s W/Rh 28 kVp).

    Deterministic and cached per spec (the returned :class:`Spectrum` is shared, its arrays
    read-only). Fluence is photons per mm² per mAs per bin at 1000 mm. Raises ``ImportError``
    if SpekPy is missing and ``ValueError`` for a material SpekPy does not know.
    """
    if spec is None:
        spec = SpectrumSpec()
    if not isinstance(spec, SpectrumSpec):
        raise TypeError(f"make_spectrum expects a SpectrumSpec; got {type(spec).__name__}")
    return _make_spectrum_cached(spec)


@functools.lru_cache(maxsize=128)
def _make_spectrum_cached(spec):
    try:
        import spekpy
    except ImportError as exc:
        raise ImportError(
            "make_spectrum needs SpekPy: pip install spekpy (it is an optional dependency)"
        ) from exc
    s = spekpy.Spek(
        kvp=float(spec.kvp),
        th=float(spec.anode_angle_deg),
        targ=spec.target,
        dk=float(spec.bin_kev),
    )
    for material, mm in spec.filters():
        if mm == 0:
            continue
        try:
            s.filter(material, mm)
        except Exception as exc:  # SpekPy raises a bare Exception for unknown materials
            raise SpectrumError(
                f"SpekPy does not know the filter material {material!r}; use an element symbol "
                f"('Rh', 'Ag', 'Mo', 'Al', 'Be'), a SpekPy material name ('Perspex', 'Air') or "
                f"one of {sorted(MATERIAL_ALIASES)}"
            ) from exc
    energies, per_cm2 = s.get_spectrum(edges=False, flu=True, diff=False)
    return Spectrum(
        energies_kev=np.asarray(energies, dtype=float),
        fluence=np.asarray(per_cm2, dtype=float) / 100.0,  # photons/cm² → photons/mm²
        spec=spec,
        bin_kev=float(spec.bin_kev),
        distance_mm=1000.0,
        spekpy_hvl_mm_al=float(s.get_hvl1(matl="Al")),
        spekpy_air_kerma_ugy_per_mas_1m=float(s.get_kerma(norm=True)),
    )
