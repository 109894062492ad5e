"""Table 1, iterative histogram classification: the per-slice threshold and its application.

:func:`threshold_signal` finds one threshold per slice (the seed's intermeans iteration, or
ours from the adipose level), smoothed along the slices as the seed does;
:func:`classify_slices` marks the voxels above it (FGT and skin).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from phantomgen.subject.segment.kernels import _last
from phantomgen.subject.segment.params import _RULES, SegmentationError
from phantomgen.subject.segment.scatter import _lower_sigma


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """``n``-point centred moving average of a (n_slices,) signal; ends repeat the edge value."""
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
    unit: float = 1.0,
    glandular_level: float | None = None,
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
    glandular_level : float, optional
        ``G`` for ``"adipose_fit"`` (e.g. :func:`glandular_level`); default the
        ``glandular_quantile`` quantile of the region's values.
    moving_average, degree, keep_first : int
        Slice counts already scaled to the data.
    min_voxels : int
        Slices with fewer region voxels, or under 2 % of the largest slice's, have no
        raw value (interpolated from their neighbours, left out of the fit).
    tol : float
        Convergence of the isodata iteration, in ``unit``.
    unit : float
        One HU-equivalent of the CT's scale (:attr:`TissueLevels.unit`; 1 on the
        simulator's scale): the histogram bins of ``"adipose_mode"``, the isodata
        tolerance and the floor of the noise sigma are in it, so the threshold moves
        with any affine change of the intensity scale.

    Returns
    -------
    dict
        ``raw``, ``smoothed`` (moving average), ``fit``, ``applied``: (n_slices,)
        float lists (NaN-free), ``valid``: (n_slices,) bool list, ``rule``; for
        ``"isodata"`` also ``isodata`` (iterations, converged, last change, tolerance:
        a centre still moving after ``max_iter`` is kept and reported, not hidden).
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
            f"(need {min_voxels}): the breast mask is empty or tiny; check that the CT shows "
            "a breast and that --slice-axis names the scanner's slice axis"
        )
    unit = float(unit)
    if rule == "isodata":
        lo, hi = _group_extremes(s, x, ns)
        c = np.where(valid, 0.5 * (lo + hi), 0.0)
        done, iterations, change = False, 0, float("inf")
        while not done and iterations < max_iter:  # the seed's iteration, all slices at once
            iterations += 1
            below = x <= c[s]
            nl = np.bincount(s[below], minlength=ns)
            sl = np.bincount(s[below], weights=x[below], minlength=ns)
            sr = np.bincount(s, weights=x, minlength=ns) - sl
            nr = n - nl
            with np.errstate(invalid="ignore", divide="ignore"):
                ml = np.where(nl > 0, sl / np.maximum(nl, 1), c)
                mr = np.where(nr > 0, sr / np.maximum(nr, 1), c)
            c_new = np.where(valid, 0.5 * (ml + mr), 0.0)
            change = float(np.max(np.abs(c_new - c)))
            done = change < tol * unit
            c = c_new
        raw = c
        # reported, never silent: an unconverged centre is still a usable threshold
        isodata = {
            "iterations": iterations,
            "converged": bool(done),
            "last_change": change,
            "tolerance": float(tol * unit),
        }
    elif rule == "adipose_mode":
        lo, hi = np.percentile(x[:: max(1, x.size // 2_000_000)], [0.05, 99.95])
        bw = max(unit, (hi - lo) / 20_000, np.finfo(float).tiny)  # bins of one unit
        nbin = int(np.ceil((hi - lo) / bw)) + 1
        bi = np.clip(np.floor((x - lo) / bw).astype(np.int64), 0, nbin - 1)
        hist = np.bincount(s * nbin + bi, minlength=ns * nbin).reshape(ns, nbin).astype(float)
        hist = ndimage.gaussian_filter1d(hist, 3.0, axis=1, mode="constant")
        # the lowest local maximum holding >= 10 % of the slice's highest: the adipose
        # peak, also where FGT outnumbers adipose (dense breasts)
        peak = (hist >= np.roll(hist, 1, axis=1)) & (hist > np.roll(hist, -1, axis=1))
        peak &= hist >= 0.1 * hist.max(axis=1, keepdims=True)
        peak[:, 0] = peak[:, 0] | ~peak.any(axis=1)
        mode = lo + (np.argmax(peak, axis=1) + 0.5) * bw
        # the breast-wide adipose peak caps each slice's: in a dense slice the adipose
        # voxels form no peak of their own (they sit on the FGT's lower flank)
        hg = ndimage.gaussian_filter1d(hist.sum(axis=0), 3.0, mode="constant")
        pg = (hg >= np.roll(hg, 1)) & (hg > np.roll(hg, -1)) & (hg >= 0.1 * hg.max())
        mode_g = lo + ((int(np.argmax(pg)) if pg.any() else int(np.argmax(hg))) + 0.5) * bw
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
                "threshold_signal(rule='adipose_fit') needs adipose_level (from "
                "adipose_cupping_fit or estimate_levels); pass it, or another rule "
                "(Python API only)"
            )
        a_lev = float(adipose_level)
        if adipose_sigma is None:
            sig = _lower_sigma(x - a_lev, s, ns, floor=unit)
        else:
            sig = np.broadcast_to(np.asarray(adipose_sigma, dtype=np.float64), (ns,))
        if glandular_level is None:
            g_lev = float(np.quantile(x[:: max(1, x.size // 4_000_000)], glandular_quantile))
        else:
            g_lev = float(glandular_level)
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
    if rule == "isodata":
        out["isodata"] = isodata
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


def glandular_level(
    values: np.ndarray,
    *,
    adipose_level: float,
    sigma: float,
    quantile: float = 0.995,
    lower_fraction: float = 0.4,
    min_share: float = 0.1,
    max_samples: int = 4_000_000,
) -> tuple[float, dict]:
    """The glandular (100 % FGT) level ``G``: the glandular mode of the interior histogram (ours).

    ``values`` are the corrected values of the breast's interior (the caller leaves out
    the skin mask and the band near the air where the skin lies).  The ``quantile``
    quantile ``Q`` of them (the earlier rule, 0.995) is an upper bound of ``G``: the
    brightest interior voxels are gland plus noise, or skin left in (denser than gland).
    Skin is about as far above gland as gland is above adipose (ICRU-44 1.09 / 1.02 /
    0.95 g/cm³; the HU levels of the CT family alike), so ``G ≥ A + ½ (Q − A)`` even when
    skin sets ``Q``; a margin for the noise gives the search range
    ``[A + max(3σ, lower_fraction (Q − A)), Q]``, ``lower_fraction`` = 0.4 (below it
    lie the FGT-25 % partial-volume voxels, whose mode is no glandular level).  In that
    range the histogram (bins of σ/4, smoothed by σ/2) is searched for modes -- a bin
    that is the maximum within ± σ and at least 1.2 times the histogram 2σ to either
    side -- and ``G`` is the highest-valued mode holding at
    least ``min_share`` of the tallest one there (the fully glandular class is the
    brightest tissue of the interior; FGT-75 % voxels may form a mode below it), refined
    by a parabola.  Noise and a few skin voxels move a quantile; they do not make a mode.

    With no mode in the range (too little fully glandular tissue to form a peak; a very
    fatty breast) ``G = Q`` and ``method["fallback"]`` says so.

    Parameters
    ----------
    values : (n,) float
    adipose_level : float
        ``A`` (:func:`adipose_cupping_fit` / :func:`adipose_field_fit`).
    sigma : float
        Residual noise σ after denoising (the median of the per-slice adipose σ).

    Returns
    -------
    G : float
    method : dict
        ``method`` ("glandular mode of the interior histogram" or the fallback's
        name), ``quantile_level`` ``Q``, ``search_from``, ``fallback`` (str or None).
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[:: max(1, x.size // max_samples)]
    a = float(adipose_level)
    if x.size == 0:
        return float("nan"), {
            "method": "no interior voxels",
            "quantile_level": None,
            "search_from": None,
            "fallback": "no interior voxels: no glandular level",
        }
    q = float(np.quantile(x, quantile))
    sig = max(float(sigma), 1e-12 * max(1.0, abs(a)))
    lo = a + max(3.0 * sig, lower_fraction * max(q - a, 0.0))
    info = {"quantile_level": q, "search_from": float(lo)}
    t = x[(x >= lo - 2 * sig) & (x <= q + 2 * sig)]
    fallback = None
    g = None
    if q > lo and t.size >= 100:
        bw = max(sig / 4.0, (q - lo + 4 * sig) / 4000.0)
        base = lo - 2 * sig
        nb = int(np.ceil((q + 2 * sig - base) / bw)) + 1
        h = np.bincount(np.clip(((t - base) / bw).astype(np.int64), 0, nb - 1), minlength=nb)
        hs = ndimage.gaussian_filter1d(h.astype(np.float64), 2.0, mode="constant")
        mx = ndimage.maximum_filter1d(hs, size=9, mode="constant", cval=0.0)  # ± σ
        centres = base + (np.arange(nb) + 0.5) * bw
        inside = (centres >= lo) & (centres <= q)
        pk = (hs >= mx) & (hs > 0) & inside
        # a peak, not the range's falling edge nor a wiggle of a flat partial-volume ramp:
        # at least 1.2 times the histogram 2σ to either side (a normal peak alone: 7.4 times)
        pk &= (1.2 * np.roll(hs, 8) <= hs) & (1.2 * np.roll(hs, -8) <= hs)
        idx = np.flatnonzero(pk)
        if idx.size:
            idx = idx[hs[idx] >= min_share * hs[idx].max()]
            i = int(idx[-1])
            off = 0.0
            if 0 < i < nb - 1:
                den = hs[i - 1] - 2 * hs[i] + hs[i + 1]
                if den < 0:
                    off = 0.5 * (hs[i - 1] - hs[i + 1]) / den
            g = base + (i + off + 0.5) * bw
    if g is None:
        g = q
        fallback = (
            f"no glandular mode in the interior histogram between {lo:.6g} and {q:.6g}: "
            f"the {quantile:g} quantile"
        )
        info["method"] = f"{quantile:g} quantile of the interior (fallback)"
    else:
        info["method"] = "glandular mode of the interior histogram"
    info["fallback"] = fallback
    return float(g), info
