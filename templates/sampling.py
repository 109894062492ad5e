"""Joint sampling of breast size and density for virtual-patient cohorts.

Model
-----
Breast volume ``V`` (mL) and volumetric glandular fraction ``g`` (fibroglandular
volume / breast volume, a fraction in 0..1) are drawn jointly from a bivariate
log-normal distribution::

    (ln V, ln g) ~ Normal([mu_v, mu_g], [[s_v**2, rho s_v s_g], [rho s_v s_g, s_g**2]])

with a negative correlation ``rho`` (denser breasts are smaller), restricted to a
rectangle ``volume_range_ml x vgf_range`` (optionally narrowed further to the VGF
bounds of one or more BI-RADS density categories).  The restriction is a true
truncation -- the density inside the rectangle is the bivariate log-normal's,
renormalised -- never a clip, which would pile probability mass onto the bounds.

How a draw is made (exact, vectorised, no per-sample Python loop):

1. the standardised log-VGF ``z_g`` is drawn from the normal truncated to the
   allowed VGF interval(s) by inverse-CDF sampling in log space
   (``log_ndtr`` / ``ndtri_exp``), so narrow or far-tail categories cost nothing;
2. ``ln V`` is drawn from its conditional normal given ``z_g``:
   ``ln V = mu_v + rho s_v z_g + s_v sqrt(1 - rho**2) e``, ``e ~ N(0, 1)``;
3. pairs whose volume (or, through round-off, VGF/category) falls outside the
   allowed region are rejected and redrawn, in geometrically growing batches.

Accepted pairs have density proportional to the bivariate density on the allowed
region, i.e. exactly the truncated joint distribution, and the size distribution
conditional on density is preserved when conditioning on a category.

Calibration (see ``_fit_lognormal_quantiles`` for the closed form)
------------------------------------------------------------------
Volumetric glandular fraction -- Yaffe et al., "The myth of the 50-50 breast",
Med Phys 36(12):5437-5443 (2009), PMC2787062 (abstract confirmed there; title
and pages quoted from memory): over 2831
women the mean composition (percent fibroglandular tissue, skin included) was
19.3 %; 80 % of women were below 27 % and 95 % below 45 %.  A log-normal through
the 80th and 95th percentiles::

    s_g  = ln(0.45 / 0.27) / (z95 - z80) = 0.510826 / (1.644854 - 0.841621) = 0.635962
    mu_g = ln(0.27) - z80 s_g            = -1.309333 - 0.535239           = -1.844573

gives a median of exp(mu_g) = 15.8 % and a mean of exp(mu_g + s_g**2 / 2) =
exp(-1.642349) = 19.35 %, matching the reported mean (19.3 %) without being fitted
to it -- the three published figures are mutually consistent with a log-normal.

Breast volume -- median 886 mL, interquartile range 587-1277 mL (the project's
design notes, ``DESIGN.md``; the primary source of these figures is not cited
there and could not be confirmed)::

    mu_v = ln(886)                          = 6.786717
    s_v  = ln(1277 / 587) / (2 z75)         = 0.777244 / (2 * 0.674490)      = 0.576172

The quartiles are slightly asymmetric about the median in log space, so the model
quartiles are 600.7 and 1306.8 mL (2.3 % off each published quartile, the error
split evenly); the median is exact.

Correlation -- ``rho = -0.5`` is **assumed**.  No published correlation between
(log) breast volume and (log) volumetric glandular fraction could be found.  The
sign and rough size are supported by a UK stepwedge study of 1,289 screening
women (volumetric density vs compressed breast thickness r = -0.65, vs body
weight r = -0.45, vs BMI r = -0.48; Pearson); the value matches the one already
used by ``phantomgen.subject.synth.SubjectParams.draw``.  Pass a different
:class:`SizeDensityModel` to change it.

BI-RADS density categories
--------------------------
BI-RADS (5th edition) density categories a-d are qualitative.  A volumetric
mapping is taken from the Volpara Density Grade (VDG) thresholds on volumetric
breast density: a < 3.5 % <= b < 7.5 % <= c < 15.5 % <= d.  Confirmed from
Yoshida et al., Curr Oncol 28(6):5384-5394 (2021), doi:10.3390/curroncol28060448
(VDG 0-3.4 %, 3.5-7.4 %, 7.5-15.4 %, >= 15.5 %, density reported to 0.1 %) and
from a Volpara/Lunit patient-information page that places categories A-D at
0 / 3.5 / 7.5 / 15.5 % density.  Not confirmed: which Volpara software version
introduced these thresholds, and whether they are the grades aligned with the
4th or the 5th BI-RADS edition (CanRisk's FAQ refers to VDG "based on BI-RADS 4th
Edition").  Caveat: Volpara's volumetric density and breast-CT-style VGF
(Yaffe's figures include the skin) are different scales, so under the calibrated
model about 0.9 / 11.2 / 36.7 / 51.2 % of draws fall in a / b / c / d -- far denser than
the ~10 / 40 / 40 / 10 % split of visual BI-RADS in US screening.  Use the
categories to stratify cohorts, not as a calibrated prevalence.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr, ndtri, ndtri_exp

from phantomgen.core.errors import PhantomgenError


class SamplingError(PhantomgenError):
    """A size/density sampling request outside the published distributions."""

__all__ = [
    "BIRADS_VGF_BOUNDS",
    "DEFAULT_MODEL",
    "SizeDensity",
    "SizeDensityModel",
    "birads_category",
    "draw_size_density",
    "draw_size_density_arrays",
    "population_summary",
]

BIRADS_VGF_BOUNDS: dict[str, tuple[float, float]] = {
    "a": (0.0, 0.035),
    "b": (0.035, 0.075),
    "c": (0.075, 0.155),
    "d": (0.155, 1.0),
}
"""BI-RADS category -> half-open ``[lo, hi)`` volumetric glandular fraction bounds.

Fractions 0..1 (Volpara Density Grade thresholds 3.5 %, 7.5 %, 15.5 %; see the
module docstring for sources).  Category ``d`` includes ``vgf == 1``.
"""

_CATEGORIES = tuple(BIRADS_VGF_BOUNDS)
_EDGES = np.array([BIRADS_VGF_BOUNDS[c][1] for c in _CATEGORIES[:-1]])  # 0.035, 0.075, 0.155

# Published calibration targets (fractions and mL).
VGF_P80 = 0.27
VGF_P95 = 0.45
VGF_MEAN = 0.193
VOLUME_MEDIAN_ML = 886.0
VOLUME_IQR_ML = (587.0, 1277.0)
ASSUMED_RHO = -0.5

_FIRST_BATCH = 1024
_MAX_BATCH = 1 << 18
_MIN_ACCEPTANCE = 1e-5  # below this (after _PROBE_ATTEMPTS tries) the region is hopeless
_PROBE_ATTEMPTS = 1 << 20


def _fit_lognormal_quantiles(q1: float, p1: float, q2: float, p2: float) -> tuple[float, float]:
    """Log-normal ``(mu, sigma)`` passing through two quantiles, in closed form.

    ``ln q_i = mu + sigma * z_i`` with ``z_i = Phi^-1(p_i)``, two linear equations:
    ``sigma = ln(q2 / q1) / (z2 - z1)``, ``mu = ln(q1) - z1 * sigma``.

    Parameters
    ----------
    q1, q2 : float
        Quantile values (same unit as the variable), ``0 < q1 < q2``.
    p1, p2 : float
        Their probabilities, ``0 < p1 < p2 < 1``.

    Returns
    -------
    mu, sigma : float
        Mean and standard deviation of the logarithm (log of the unit used).
    """
    z1, z2 = float(ndtri(p1)), float(ndtri(p2))
    sigma = math.log(q2 / q1) / (z2 - z1)
    return math.log(q1) - z1 * sigma, sigma


@dataclass(frozen=True)
class SizeDensityModel:
    """Parameters of the bivariate log-normal size-density model.

    Parameters
    ----------
    mu_ln_volume, sigma_ln_volume : float
        Mean and standard deviation of ln(volume / 1 mL).
    mu_ln_vgf, sigma_ln_vgf : float
        Mean and standard deviation of ln(volumetric glandular fraction).
    rho : float
        Correlation of the two logarithms, ``-1 < rho < 1``.
    """

    mu_ln_volume: float
    sigma_ln_volume: float
    mu_ln_vgf: float
    sigma_ln_vgf: float
    rho: float

    def __post_init__(self) -> None:
        for name in ("mu_ln_volume", "sigma_ln_volume", "mu_ln_vgf", "sigma_ln_vgf", "rho"):
            if not math.isfinite(getattr(self, name)):
                raise SamplingError(f"{name} must be finite, got {getattr(self, name)}")
        for name in ("sigma_ln_volume", "sigma_ln_vgf"):
            if getattr(self, name) <= 0:
                raise SamplingError(f"{name} must be > 0, got {getattr(self, name)}")
        if not -1.0 < self.rho < 1.0:
            raise SamplingError(f"rho must lie strictly between -1 and 1, got {self.rho}")


def _default_model() -> SizeDensityModel:
    mu_g, s_g = _fit_lognormal_quantiles(VGF_P80, 0.80, VGF_P95, 0.95)
    _, s_v = _fit_lognormal_quantiles(VOLUME_IQR_ML[0], 0.25, VOLUME_IQR_ML[1], 0.75)
    # mu_v from the median (exact), s_v from the IQR: mu_v = 6.786717, s_v = 0.576172;
    # mu_g = -1.844573, s_g = 0.635962 (arithmetic in the module docstring).
    return SizeDensityModel(math.log(VOLUME_MEDIAN_ML), s_v, mu_g, s_g, ASSUMED_RHO)


DEFAULT_MODEL = _default_model()
"""The calibrated model: Yaffe 2009 VGF percentiles, DESIGN.md volumes, rho = -0.5 (assumed)."""


@dataclass(frozen=True)
class SizeDensity:
    """One virtual patient's breast size and density.

    Parameters
    ----------
    volume_ml : float
        Breast volume, mL.
    glandular_fraction : float
        Volumetric glandular fraction (fibroglandular / breast volume), 0..1.
    birads : str
        BI-RADS density category ``"a"``-``"d"`` that ``glandular_fraction``
        falls in under :data:`BIRADS_VGF_BOUNDS`.
    """

    volume_ml: float
    glandular_fraction: float
    birads: str


def birads_category(vgf):
    """BI-RADS density category of a volumetric glandular fraction.

    Bounds are half-open, ``[lo, hi)`` (:data:`BIRADS_VGF_BOUNDS`): 0.035 is
    ``"b"``, 0.075 is ``"c"``, 0.155 is ``"d"``; 1.0 is ``"d"``.

    Parameters
    ----------
    vgf : float or array_like of float
        Volumetric glandular fraction(s), 0..1 (not percent).

    Returns
    -------
    str or numpy.ndarray of str
        ``"a"``, ``"b"``, ``"c"`` or ``"d"``; an array of the input's shape for
        array input, a plain ``str`` for scalar input.

    Raises
    ------
    ValueError
        If any value is NaN or outside [0, 1] (percent passed by mistake, say).
    """
    g = np.asarray(vgf, dtype=float)
    if g.size and not (np.all(g >= 0.0) and np.all(g <= 1.0)):
        bad = g[~((g >= 0.0) & (g <= 1.0))].ravel()[0]
        raise SamplingError(
            f"glandular fraction must be a fraction in [0, 1], got {bad}; "
            "pass fractions (0.19), not percent (19)"
        )
    idx = np.searchsorted(_EDGES, g, side="right")
    cats = np.asarray(_CATEGORIES)[idx]
    return str(cats) if cats.ndim == 0 else cats


def _check_range(name: str, rng_: object, lo_min: float, hi_max: float) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in rng_)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise SamplingError(f"{name} must be a (lo, hi) pair of numbers, got {rng_!r}") from None
    if math.isnan(lo) or math.isnan(hi):
        raise SamplingError(f"{name} must not contain NaN, got {rng_!r}")
    if not lo < hi:
        raise SamplingError(f"{name} is empty ({lo} >= {hi}); pass (lo, hi) with lo < hi")
    if lo < lo_min or hi > hi_max:
        raise SamplingError(f"{name} must lie within [{lo_min}, {hi_max}], got ({lo}, {hi})")
    return lo, hi


def _check_categories(birads: str | Iterable[str] | None) -> tuple[str, ...]:
    if birads is None:
        return _CATEGORIES
    items = (birads,) if isinstance(birads, str) else tuple(birads)
    if not items:
        raise SamplingError("birads is empty; pass None (no conditioning), 'c', or e.g. ('c', 'd')")
    cats = []
    for item in items:
        key = item.lower() if isinstance(item, str) else item
        if key not in BIRADS_VGF_BOUNDS:
            raise SamplingError(
                f"unknown BI-RADS category {item!r}; use one of 'a', 'b', 'c', 'd' "
                "(or a tuple of them)"
            )
        cats.append(key)
    return tuple(c for c in _CATEGORIES if c in cats)  # sorted, deduplicated


def _allowed_vgf_intervals(
    cats: tuple[str, ...], vgf_range: tuple[float, float]
) -> list[tuple[float, float]]:
    """Category bounds intersected with ``vgf_range``, adjacent pieces merged."""
    lo_r, hi_r = vgf_range
    pieces: list[tuple[float, float]] = []
    for c in cats:
        lo_c, hi_c = BIRADS_VGF_BOUNDS[c]
        lo, hi = max(lo_c, lo_r), min(hi_c, hi_r)
        if not lo < hi:
            continue
        if pieces and pieces[-1][1] == lo:
            pieces[-1] = (pieces[-1][0], hi)
        else:
            pieces.append((lo, hi))
    if not pieces:
        bounds = ", ".join(
            f"{c!r}: [{BIRADS_VGF_BOUNDS[c][0]}, {BIRADS_VGF_BOUNDS[c][1]})" for c in cats
        )
        raise SamplingError(
            f"BI-RADS category bounds ({bounds}) do not intersect vgf_range {vgf_range}; "
            "widen vgf_range to overlap them (e.g. vgf_range=(0.01, 0.6) for 'a') "
            "or choose another category"
        )
    return pieces


def _log_mass(a: float, b: float) -> float:
    """log(Phi(b) - Phi(a)) for ``a < b``, accurate in either tail."""
    if a > 0.0:
        a, b = -b, -a  # reflect: the mass is the same, and the lower tail is accurate
    la, lb = float(log_ndtr(a)), float(log_ndtr(b))
    return lb + math.log1p(-math.exp(la - lb)) if la > -math.inf else lb


def _truncated_std_normal(rng: np.random.Generator, a: float, b: float, size: int) -> np.ndarray:
    """Standard normal truncated to ``[a, b]`` by inverse CDF in log space.

    ``Phi(z) = Phi(b) * (r + (1 - r) t)``, ``r = Phi(a) / Phi(b)``, ``t ~ U(0, 1]``,
    evaluated as logs so that neither tail underflows.  Intervals in the upper
    tail are reflected to the lower one, where ``log_ndtr`` is accurate.
    """
    if a > 0.0:
        return -_truncated_std_normal(rng, -b, -a, size)
    la, lb = float(log_ndtr(a)), float(log_ndtr(b))
    r = math.exp(la - lb) if la > -math.inf else 0.0
    t = 1.0 - rng.random(size)  # (0, 1]
    return ndtri_exp(lb + np.log(r + (1.0 - r) * t))


def _as_generator(seed: int | np.random.Generator) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise TypeError(
            f"seed must be an int or numpy.random.Generator, got {type(seed).__name__}; "
            "pass e.g. seed=0 (there is no global random state)"
        )
    return np.random.default_rng(int(seed))


def draw_size_density_arrays(
    seed: int | np.random.Generator,
    n: int,
    *,
    birads: str | Sequence[str] | None = None,
    volume_range_ml: tuple[float, float] = (200.0, 2000.0),
    vgf_range: tuple[float, float] = (0.05, 0.60),
    model: SizeDensityModel = DEFAULT_MODEL,
) -> tuple[np.ndarray, np.ndarray]:
    """Array form of :func:`draw_size_density`: ``n`` joint draws as two arrays.

    Parameters
    ----------
    seed, birads, volume_range_ml, vgf_range, model
        As for :func:`draw_size_density`.
    n : int
        Number of draws, ``>= 1``.

    Returns
    -------
    volume_ml : (n,) float64 ndarray
        Breast volumes, mL.
    glandular_fraction : (n,) float64 ndarray
        Volumetric glandular fractions, 0..1.

    Raises
    ------
    ValueError
        Bad ``n``, ranges or categories (the message names the fix), or a region
        holding a negligible share (< ~1e-5) of the model's probability.
    TypeError
        ``seed`` is neither an int nor a Generator.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise TypeError(f"n must be an int or None, got {type(n).__name__}")
    if n < 1:
        raise SamplingError(f"n must be >= 1, got {n}; pass n=None for a single draw")
    v_lo, v_hi = _check_range("volume_range_ml", volume_range_ml, 0.0, math.inf)
    g_range = _check_range("vgf_range", vgf_range, 0.0, 1.0)
    cats = _check_categories(birads)
    pieces = _allowed_vgf_intervals(cats, g_range)
    if not isinstance(model, SizeDensityModel):
        raise TypeError(f"model must be a SizeDensityModel, got {type(model).__name__}")
    rng = _as_generator(seed)

    m = model

    def to_z(x: float) -> float:  # VGF -> standardised log-VGF; ln(0) = -inf is a valid bound
        return ((math.log(x) if x > 0 else -math.inf) - m.mu_ln_vgf) / m.sigma_ln_vgf

    z_bounds = [(to_z(lo), to_z(hi)) for lo, hi in pieces]
    log_masses = np.array([_log_mass(a, b) for a, b in z_bounds])
    if not np.isfinite(log_masses.max()):
        raise SamplingError(
            f"vgf_range {g_range} (within categories {cats}) has no probability under the "
            "model; widen it towards the population median (~0.16)"
        )
    weights = np.exp(log_masses - log_masses.max())
    weights /= weights.sum()
    allowed = np.array([c in cats for c in _CATEGORIES])
    cond_sd = m.sigma_ln_volume * math.sqrt(1.0 - m.rho**2)

    vols: list[np.ndarray] = []
    vgfs: list[np.ndarray] = []
    have = attempts = 0
    batch = _FIRST_BATCH
    while have < n:
        if len(z_bounds) == 1:
            z_g = _truncated_std_normal(rng, *z_bounds[0], batch)
        else:
            which = rng.choice(len(z_bounds), size=batch, p=weights)
            z_g = np.empty(batch)
            for k, (a, b) in enumerate(z_bounds):
                sel = which == k
                z_g[sel] = _truncated_std_normal(rng, a, b, int(sel.sum()))
        ln_v = (
            m.mu_ln_volume + m.rho * m.sigma_ln_volume * z_g + cond_sd * rng.standard_normal(batch)
        )
        g = np.exp(m.mu_ln_vgf + m.sigma_ln_vgf * z_g)
        v = np.exp(ln_v)
        ok = (v >= v_lo) & (v <= v_hi) & (g >= g_range[0]) & (g <= g_range[1])
        ok &= allowed[np.searchsorted(_EDGES, g, side="right")]  # round-off at category edges
        vols.append(v[ok])
        vgfs.append(g[ok])
        have += int(ok.sum())
        attempts += batch
        if attempts >= _PROBE_ATTEMPTS and have < _MIN_ACCEPTANCE * attempts:
            raise SamplingError(
                f"volume_range_ml ({v_lo}, {v_hi}) x vgf_range {g_range} (categories {cats}) "
                f"holds a negligible share of the model ({have} of {attempts} draws accepted); "
                "widen the ranges or choose a category consistent with the volume range"
            )
        batch = min(2 * batch, _MAX_BATCH)
    return np.concatenate(vols)[:n], np.concatenate(vgfs)[:n]


def draw_size_density(
    seed: int | np.random.Generator,
    n: int | None = None,
    *,
    birads: str | Sequence[str] | None = None,
    volume_range_ml: tuple[float, float] = (200.0, 2000.0),
    vgf_range: tuple[float, float] = (0.05, 0.60),
    model: SizeDensityModel = DEFAULT_MODEL,
) -> SizeDensity | list[SizeDensity]:
    """Draw breast size and density jointly (truncated bivariate log-normal).

    Parameters
    ----------
    seed : int or numpy.random.Generator
        Randomness source.  The same int seed and arguments give identical
        output; the sample stream does not depend on ``n``, so
        ``draw_size_density(s, 10)[:3] == draw_size_density(s, 3)``.  A
        Generator is advanced.
    n : int or None
        Number of patients; ``None`` returns a single :class:`SizeDensity`.
    birads : {"a", "b", "c", "d"}, tuple of them, or None
        Condition on the density category(ies): the VGF is truncated to the
        category bounds (:data:`BIRADS_VGF_BOUNDS`) intersected with
        ``vgf_range``; the volume keeps its conditional distribution given the
        VGF.  ``None``: no conditioning.  Case-insensitive.
    volume_range_ml : (float, float)
        Allowed breast volume ``[lo, hi]``, mL.  Draws outside are rejected and
        redrawn (truncation, not clipping).
    vgf_range : (float, float)
        Allowed volumetric glandular fraction ``[lo, hi]``, fractions 0..1.
        The default excludes category ``"a"`` (< 0.035): widen it (e.g.
        ``(0.01, 0.6)``) to draw fatty breasts.
    model : SizeDensityModel
        Distribution parameters; :data:`DEFAULT_MODEL` is calibrated to Yaffe
        2009 (VGF) and the DESIGN.md volume figures with an assumed rho = -0.5.

    Returns
    -------
    SizeDensity or list of SizeDensity
        One draw if ``n`` is None, else a list of ``n``.

    Raises
    ------
    ValueError
        ``n < 1``; empty, NaN or out-of-domain ranges; unknown or empty
        category; categories whose bounds do not intersect ``vgf_range``; a
        region with negligible probability.  Messages name the fix.
    TypeError
        ``seed`` not an int or Generator, ``n`` not an int.

    Examples
    --------
    >>> p = draw_size_density(0)
    >>> 200 <= p.volume_ml <= 2000 and 0.05 <= p.glandular_fraction <= 0.6
    True
    >>> {q.birads for q in draw_size_density(1, 50, birads="d")}
    {'d'}
    """
    vol, g = draw_size_density_arrays(
        seed,
        1 if n is None else n,
        birads=birads,
        volume_range_ml=volume_range_ml,
        vgf_range=vgf_range,
        model=model,
    )
    cats = birads_category(g)
    out = [
        SizeDensity(float(v), float(f), str(c))
        for v, f, c in zip(vol.tolist(), g.tolist(), cats.tolist(), strict=True)
    ]
    return out[0] if n is None else out


def population_summary(draws: SizeDensity | Iterable[SizeDensity]) -> dict:
    """Summary statistics of a cohort, for checks and documentation.

    Parameters
    ----------
    draws : SizeDensity or iterable of SizeDensity
        The cohort (e.g. the output of :func:`draw_size_density`).

    Returns
    -------
    dict
        ``n``; ``volume_ml_median``, ``volume_ml_q1``, ``volume_ml_q3`` (mL);
        ``vgf_mean``, ``vgf_p80``, ``vgf_p95`` (fractions); ``log_pearson``
        (Pearson correlation of ln volume and ln VGF; estimates the model's
        ``rho`` when truncation is mild) and ``log_spearman`` (rank correlation,
        the same for logs or raw values; ``(6 / pi) asin(rho / 2)`` = -0.483 for
        a bivariate normal with rho = -0.5) -- NaN for fewer than two draws or
        constant values; ``birads_counts``: category -> count for all
        of ``"a"``-``"d"`` (counts from each draw's recorded ``birads``).

    Raises
    ------
    ValueError
        Empty cohort.
    """
    items = [draws] if isinstance(draws, SizeDensity) else list(draws)
    if not items:
        raise SamplingError("population_summary needs at least one draw, got an empty cohort")
    vol = np.array([d.volume_ml for d in items], dtype=float)
    g = np.array([d.glandular_fraction for d in items], dtype=float)
    counts = dict.fromkeys(_CATEGORIES, 0)
    for d in items:
        counts[d.birads] = counts.get(d.birads, 0) + 1
    q1, med, q3 = np.percentile(vol, [25.0, 50.0, 75.0])
    p80, p95 = np.percentile(g, [80.0, 95.0])
    return {
        "n": len(items),
        "volume_ml_median": float(med),
        "volume_ml_q1": float(q1),
        "volume_ml_q3": float(q3),
        "vgf_mean": float(g.mean()),
        "vgf_p80": float(p80),
        "vgf_p95": float(p95),
        "log_pearson": _pearson(np.log(vol), np.log(g)),
        "log_spearman": _pearson(_ranks(vol), _ranks(g)),
        "birads_counts": counts,
    }


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share the mean rank), 1-based."""
    from scipy.stats import rankdata

    return rankdata(x)


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 2:
        return math.nan
    dx, dy = x - x.mean(), y - y.mean()
    den = math.sqrt(float(dx @ dx) * float(dy @ dy))
    return float(dx @ dy) / den if den > 0 else math.nan
