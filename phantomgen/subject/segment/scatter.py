"""Table 1, scatter correction: the radial cupping profile, fitted and subtracted.

:func:`scatter_correction` is the seed's (the minimum of each ring, a polynomial per
slice, averaged); :func:`adipose_cupping_fit` (ours, the default) fits the profile to the
voxels classified adipose and also gives the adipose level and residual noise that the
histogram classifier's default rule uses.  Both subtract ``P(r) − P(0)`` on breast voxels.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from phantomgen.subject.segment.kernels import _inplane_edt, _last, _plane_axes, _slice_index
from phantomgen.subject.segment.params import SEED_SPACING_MM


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
    if keys.size == 0:  # no samples: no groups
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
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


def _lowest_peak(x: np.ndarray, smooth: float = 3.0, frac: float = 0.1, unit: float = 1.0) -> float:
    """The lowest local maximum of the histogram of ``x`` in bins of ``unit`` (smoothed by a
    Gaussian of ``smooth`` bins) that holds at least ``frac`` of the highest; the adipose
    peak.  ``unit`` is one HU-equivalent of the CT's scale (:class:`TissueLevels`); at most
    200 000 bins (coarser beyond)."""
    x = np.asarray(x, dtype=np.float64)
    lo, hi = np.percentile(x, [0.05, 99.95])
    w = max(float(unit), (hi - lo) / 200_000, np.finfo(float).tiny)
    nb = int(np.ceil((hi - lo) / w)) + 1
    h = np.bincount(np.clip(np.floor((x - lo) / w).astype(np.int64), 0, nb - 1), minlength=nb)
    h = ndimage.gaussian_filter1d(h.astype(np.float64), smooth, mode="constant")
    pk = (h >= np.roll(h, 1)) & (h > np.roll(h, -1)) & (h >= frac * h.max())
    return float(lo + ((int(np.argmax(pk)) if pk.any() else int(np.argmax(h))) + 0.5) * w)


def _lower_sigma(dev: np.ndarray, s: np.ndarray, ns: int, floor: float = 1.0) -> np.ndarray:
    """Per-slice spread below the adipose level, ``sqrt(mean(dev² | dev < 0))`` (slice ``s``).

    Slices without such voxels take the nearest slice's value; at least ``floor`` (one
    HU-equivalent of the CT's scale, the caller's ``unit``).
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
    unit: float = 1.0,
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

    Histogram bins and the noise floor are in ``unit``, one HU-equivalent of the CT's
    scale (:attr:`TissueLevels.unit`; 1 on the simulator's scale), so the fit gives the
    same result on any affine intensity scale.

    When a part of the fit cannot be made it falls back, and says so in
    ``info["fallbacks"]`` (``failed``, ``used``): fewer rings than the degree needs --
    the degree is lowered to what the rings support; a refit round with too few rings
    of at least ``min_ring`` adipose voxels -- the previous round's profile is kept;
    100 or fewer voxels classified adipose -- the level is the mode of all residuals.
    With fewer than ``10 (degree + 1)`` samples deep enough there is no profile and no
    level (``coeffs_mm`` and ``adipose_level`` None, ``info["failed"]`` says why; the
    caller decides).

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
        round), ``centre_mm``, ``fallbacks`` (list of ``{"failed", "used"}``).
    """
    unit = float(unit)
    fallbacks: list[dict] = []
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
        info.update(
            coeffs_mm=None,
            adipose_level=None,
            adipose_sigma=None,
            rounds=[],
            fallbacks=fallbacks,
            failed=f"{x.size} breast voxels sampled deeper than {margin_px * seed_pix:g} mm "
            f"(need {10 * (degree + 1)} for degree {degree})",
        )
        return np.moveaxis(v.astype(np.float32), 2, slice_axis).copy(), info
    key = (rr / bin_mm).astype(np.int64)

    def fit(keys_, stat_, cnt_, robust):
        rc = (keys_ + 0.5) * bin_mm
        w = cnt_.astype(np.float64)
        c = np.polyfit(rc, stat_, degree, w=np.sqrt(w))
        for _ in range(3 if robust else 0):  # lower envelope: drop rings far above the fit
            res = stat_ - np.polyval(c, rc)
            mad = 1.4826 * np.median(np.abs(res)) + 1e-9 * unit
            keep = res <= 2.0 * mad
            if keep.sum() <= degree + 1:
                break
            c = np.polyfit(rc[keep], stat_[keep], degree, w=np.sqrt(w[keep]))
        return c

    uq, q0, n_q = group_quantile(key, x, init_quantile)
    if uq.size <= degree:
        fallbacks.append(
            {
                "failed": f"{uq.size} rings of {bin_mm:g} mm hold the samples, too few for "
                f"a degree-{degree} profile",
                "used": f"a degree-{uq.size - 1} profile",
            }
        )
        degree = uq.size - 1
    coef = fit(uq, q0, n_q, robust=True)
    hist = [{"coeffs_mm": [float(c) for c in coef], "mode": None, "adipose_voxels": None}]
    med = uq_m = uq_m_prev = med_prev = None
    for _ in range(int(rounds)):  # classify adipose, refit the profile to it
        e = x - np.polyval(coef, rr)
        m = _lowest_peak(e, unit=unit)
        sig = _lower_sigma(e - m, s, ns, floor=unit)
        sel = (e - m < k_select * sig[s]) & (e - m > -4.0 * sig[s])
        uq_m, med, n_m = group_quantile(key[sel], x[sel], 0.5)
        good = n_m >= min_ring
        if good.sum() <= degree + 1:
            fallbacks.append(
                {
                    "failed": f"round {len(hist)}: {int(good.sum())} rings with at least "
                    f"{min_ring} adipose voxels (need {degree + 2})",
                    "used": "the previous round's profile",
                }
            )
            uq_m, med = uq_m_prev, med_prev
            break
        coef = fit(uq_m[good], med[good], n_m[good], robust=False)
        uq_m, med = uq_m[good], med[good]
        uq_m_prev, med_prev = uq_m, med
        hist.append(
            {"coeffs_mm": [float(c) for c in coef], "mode": m, "adipose_voxels": int(sel.sum())}
        )
    # the adipose level and noise on the corrected values
    xc = x - (np.polyval(coef, rr) - coef[-1])
    e = xc - coef[-1]
    m = _lowest_peak(e, unit=unit)
    sig = _lower_sigma(e - m, s, ns, floor=unit)
    sel = (e - m < k_select * sig[s]) & (e - m > -4.0 * sig[s])
    if sel.sum() > 100:
        level = coef[-1] + _lowest_peak(e[sel], unit=unit)
    else:
        level = coef[-1] + m
        fallbacks.append(
            {
                "failed": f"{int(sel.sum())} voxels classified adipose (need 101)",
                "used": "the lowest peak of all corrected values",
            }
        )
    sig = _lower_sigma(xc - level, s, ns, floor=unit)
    out = _subtract_profile(v, b, r, coef)
    info.update(
        coeffs_mm=[float(c) for c in coef],
        adipose_level=float(level),
        adipose_sigma=[float(a) for a in sig],
        rounds=hist,
        radius_mm=[] if uq_m is None else [float((k + 0.5) * bin_mm) for k in uq_m],
        profile=[] if med is None else [float(a) for a in med],
        fallbacks=fallbacks,
    )
    return np.moveaxis(out, 2, slice_axis), info
