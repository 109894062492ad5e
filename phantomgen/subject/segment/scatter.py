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


def _adipose_level(xc, ref, s, ns, k_select, unit, fallbacks):
    """Adipose level and per-slice noise (``_lower_sigma``) of cupping-corrected values.

    ``xc`` (n,) corrected values of slices ``s``; ``ref`` the field's reference level.  The
    level is ``ref`` plus the lowest peak of the voxels within ``-4 σ … k_select σ`` of the
    first estimate (the lowest peak of all of them when 100 or fewer remain: appended to
    ``fallbacks``).  Returns ``(level, sigma (ns,))``.
    """
    e = xc - ref
    m = _lowest_peak(e, unit=unit)
    sig = _lower_sigma(e - m, s, ns, floor=unit)
    sel = (e - m < k_select * sig[s]) & (e - m > -4.0 * sig[s])
    if sel.sum() > 100:
        level = ref + _lowest_peak(e[sel], unit=unit)
    else:
        level = ref + m
        fallbacks.append(
            {
                "failed": f"{int(sel.sum())} voxels classified adipose (need 101)",
                "used": "the lowest peak of all corrected values",
            }
        )
    return level, _lower_sigma(xc - level, s, ns, floor=unit)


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
    level, sig = _adipose_level(xc, coef[-1], s, ns, k_select, unit, fallbacks)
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


# --------------------------------------------------------------------------- general field


def _legendre_cols(x: np.ndarray, degree: int) -> np.ndarray:
    """(n, degree + 1) float64: Legendre polynomials ``P_0 .. P_degree`` at ``x`` (in [-1, 1])."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty((x.size, degree + 1))
    out[:, 0] = 1.0
    if degree >= 1:
        out[:, 1] = x
    for n in range(1, degree):  # Bonnet's recursion
        out[:, n + 1] = ((2 * n + 1) * x * out[:, n] - n * out[:, n - 1]) / (n + 1)
    return out


def _field_terms(plane_degree: int, slice_degree: int) -> np.ndarray:
    """(m, 3) int: the exponents ``(i, j, k)`` of the field's terms ``P_i(u) P_j(w) P_k(t)``,
    ``i + j <= plane_degree``, ``k <= slice_degree``."""
    return np.array(
        [
            (i, j, k)
            for k in range(slice_degree + 1)
            for i in range(plane_degree + 1)
            for j in range(plane_degree + 1 - i)
        ],
        dtype=np.int64,
    )


def _field_design(u, w, t, terms: np.ndarray) -> np.ndarray:
    """(n, m) design matrix of the terms at normalised points ``(u, w, t)``."""
    dp = int(terms[:, :2].max())
    ds = int(terms[:, 2].max())
    pu, pw, pt = _legendre_cols(u, dp), _legendre_cols(w, dp), _legendre_cols(t, ds)
    return pu[:, terms[:, 0]] * pw[:, terms[:, 1]] * pt[:, terms[:, 2]]


def _field_at(u, w, t, terms: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """The field at points ``(u, w, t)``, (n,) float64; in chunks of 200 000 points."""
    out = np.empty(np.asarray(u).size)
    for a in range(0, out.size, 200_000):
        sl = slice(a, a + 200_000)
        out[sl] = _field_design(u[sl], w[sl], t[sl], terms) @ coef
    return out


def _field_volume(shape, frame: dict, terms: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """The field on the whole (n0, n1, n_slices) grid, float32; separable: per slice
    ``F = P(u) C_t P(w)ᵀ`` with ``C_t[i, j] = Σ_k c_ijk P_k(t)``."""
    n0, n1, ns = shape
    dp = int(terms[:, :2].max())
    ds = int(terms[:, 2].max())
    pu = _legendre_cols(frame["u"], dp)  # (n0, dp + 1)
    pw = _legendre_cols(frame["w"], dp)  # (n1, dp + 1)
    pt = _legendre_cols(frame["t"], ds)  # (ns, ds + 1)
    c3 = np.zeros((dp + 1, dp + 1, ds + 1))
    c3[terms[:, 0], terms[:, 1], terms[:, 2]] = coef
    ct = np.einsum("ijk,tk->tij", c3, pt)  # (ns, dp + 1, dp + 1)
    out = np.empty(shape, dtype=np.float32)
    for a in range(0, ns, 16):  # slices in chunks: bounded float64 temporaries
        sl = slice(a, a + 16)
        out[:, :, sl] = np.einsum("ai,tij,bj->abt", pu, ct[sl], pw).astype(np.float32)
    return out


def _weighted_lstsq(a: np.ndarray, y: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """Weighted least squares ``min Σ wt (a c − y)²`` (normal equations, a tiny ridge)."""
    aw = a * wt[:, None]
    ata = aw.T @ a
    ata[np.diag_indices_from(ata)] += 1e-10 * np.trace(ata) / ata.shape[0]
    return np.linalg.solve(ata, aw.T @ y)


def adipose_field_fit(
    values: np.ndarray,
    breast: np.ndarray,
    *,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    exclude: np.ndarray | None = None,
    depth_mm: np.ndarray | None = None,
    margin_px: float = 8.0,
    plane_degree: int = 4,
    slice_degree: int = 1,
    rounds: int = 4,
    k_select: float = 2.0,
    tile_mm: float = 3.0,
    init_quantile: float = 0.02,
    stride: int = 2,
    min_tile: int = 20,
    min_share: float = 0.5,
    prior_weight: float = 0.0,
    max_samples: int = 1_000_000,
    unit: float = 1.0,
) -> tuple[np.ndarray, dict]:
    """A smooth additive cupping / bias field fitted to the voxels classified adipose (ours).

    :func:`adipose_cupping_fit` assumes the cupping is one radial profile about each slice's
    breast centroid.  Scatter and beam hardening make a smooth, low-frequency additive
    field, but its centre is the scanner's rotation axis and the object's own scatter
    distribution -- not necessarily the breast's centroid (a breast off the axis) -- and
    its shape need not be a parabola (an exponential rise towards the edge).  Here the
    field is a general smooth function: a polynomial of total degree ``plane_degree`` in
    the two in-plane coordinates (Legendre in ``u, w`` in [-1, 1], the breast's bounding
    box with one scale for both axes) whose coefficients vary along the slices as a
    polynomial of degree ``slice_degree`` (the cupping grows with the slice's size
    towards the chest wall, slowly), fitted by robust least squares:

    0. **Start** (coarse: a quadratic in plane, the same on every slice): the samples
       (breast voxels deeper than ``margin_px`` seed pixels, not in ``exclude``; every
       ``stride``-th in plane, a slice stride keeping at most ``max_samples``) are
       grouped in columns of ``tile_mm`` in plane, all slices pooled (as the radial fits
       pool their rings: the fat of the small anterior slices covers the centre that a
       dense chest-wall slice fills with gland, so a column holds adipose where a tile
       of one slice would not); the ``init_quantile`` quantile of each column (adipose
       less ~2σ where it holds a few % adipose), at its mean sample position, is fitted,
       weighted by the count, with three lower-envelope reweightings (columns more than
       2 MADs above the fit dropped).
    1. **Classify**: residuals ``e = v − F``; their adipose mode ``m`` (lowest peak, as in
       :func:`adipose_cupping_fit`), the per-slice spread below it ``σ_s``; adipose:
       ``−4 σ_s < e − m < k_select σ_s``.
    2. **Refit** ``F`` to the medians of the adipose-classified voxels (the first round
       still coarse, on columns; then the full degrees on tiles of ``tile_mm`` in plane
       and along the slices) with at least ``min_tile`` of them and, for the tiles, at
       least ``min_share`` (0.5) of their samples (in a tile mostly of gland the few voxels
       classified adipose are the gland's low tail and partial volume: fitting them
       lets the field creep up into the gland round by round), weighted by their
       counts; optionally (``prior_weight`` > 0, off by default) every other tile is
       given the coarse field's value there with ``prior_weight`` of the median tile
       weight (measured: it keeps a dense breast's field from swinging inside the
       gland when the slice degree is 2, but pulls an exponential field towards the
       quadratic; with the default slice degree 1 it is not needed); trimmed twice of tiles
       more than 3 MADs off the fit (either side: gland partial volume, a skin remnant).
       Steps 1-2 ``rounds`` times.  (On a coarse grid the tiles grow, one voxel per
       axis at a time, until they can hold ``2 min_tile`` samples.)

    The subtracted correction is ``F − F_ref``, ``F_ref`` the field at the slices' breast
    centroids averaged over the breast voxels, so the adipose level stays that of the
    breast's centre (as ``P(r) − P(0)`` does for the radial fits); on breast voxels only.
    Any radial centre, the seed's polynomial and exponential profiles are all within
    the model (to its degree).  Vectorised: the tiles are one sort, the fit a small
    normal-equation solve, the field is evaluated separably per slice.

    Fallbacks (``info["fallbacks"]``): fewer tiles than three times the number of terms
    -- the plane degree is lowered until they suffice (then the slice degree); a refit
    round with too few tiles -- the previous round's field is kept; 100 or fewer voxels
    classified adipose -- the level is the lowest peak of all corrected values.  With
    fewer than ``10 × terms`` samples of a degree-0 field there is no field and no level
    (``info["failed"]``; the caller decides), as :func:`adipose_cupping_fit`.

    Returns
    -------
    corrected : (n0, n1, n2) float32
    info : dict
        ``field`` (``terms`` (i, j, k), ``coeffs``, ``frame``: centre, scale, slice
        range in mm / indices), ``field_ref``, ``adipose_level``, ``adipose_sigma``
        (per slice), ``rounds`` (per round: tiles, adipose voxels, mode, rms of the tile
        residuals), ``coeffs_mm`` None (no radial profile), ``fallbacks``.
    """
    unit = float(unit)
    fallbacks: list[dict] = []
    sp_all = np.asarray(spacing_mm, dtype=np.float64)
    sp = tuple(sp_all[_plane_axes(slice_axis)])
    hs = float(sp_all[slice_axis])
    v = _last(values, slice_axis)
    b = _last(breast, slice_axis)
    n0, n1, ns = v.shape
    seed_pix = math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    edge_d = _inplane_edt(b, sp) if depth_mm is None else _last(depth_mm, slice_axis)
    ok = b & (edge_d > margin_px * seed_pix)
    if exclude is not None:
        ok &= ~_last(exclude, slice_axis)
    st = max(1, int(stride))
    n_est = int(np.count_nonzero(ok[::st, ::st, :]))
    st_s = max(1, int(math.ceil(n_est / max(1, max_samples))))
    ok_s = ok[::st, ::st, ::st_s]
    ii, jj, kk = np.nonzero(ok_s)
    ii, jj, kk = ii * st, jj * st, kk * st_s
    x = v[ii, jj, kk].astype(np.float64)
    info: dict = {"coeffs_mm": None, "radius_mm": [], "profile": []}
    # the frame: the breast's bounding box, one in-plane scale
    any_u, any_w, any_t = b.any(axis=(1, 2)), b.any(axis=(0, 2)), b.any(axis=(0, 1))
    if not any_t.any():
        any_u = any_w = any_t = np.ones(1, bool)
    iu, iw, it = (np.flatnonzero(a_) for a_ in (any_u, any_w, any_t))
    cu = 0.5 * sp[0] * (iu[0] + iu[-1])
    cw = 0.5 * sp[1] * (iw[0] + iw[-1])
    half = max(0.5 * sp[0] * (iu[-1] - iu[0]), 0.5 * sp[1] * (iw[-1] - iw[0]), 1e-6)
    ct_ = 0.5 * (it[0] + it[-1])
    ht = max(0.5 * (it[-1] - it[0]), 0.5)
    frame = {
        "u": (sp[0] * np.arange(n0) - cu) / half,
        "w": (sp[1] * np.arange(n1) - cw) / half,
        "t": np.clip((np.arange(ns) - ct_) / ht, -1.0, 1.0),
    }
    u_s, w_s, t_s = frame["u"][ii], frame["w"][jj], frame["t"][kk]
    slice_degree = int(slice_degree) if it[-1] > it[0] else 0
    plane_degree = int(plane_degree)
    # tiles
    tu = max(1, int(round(tile_mm / sp[0])))
    tw = max(1, int(round(tile_mm / sp[1])))
    tt = max(1, int(round(tile_mm / hs)))
    while -(-tu // st) * -(-tw // st) * -(-tt // st_s) < 2 * min_tile:  # coarse grids
        tu, tw, tt = tu + 1, tw + 1, tt + 1  # tiles that can hold 2 min_tile samples
    nku, nkw = n0 // tu + 1, n1 // tw + 1
    key = ((kk // tt) * nkw + jj // tw) * nku + ii // tu
    _, tile3 = np.unique(key, return_inverse=True)
    # columns: the same in-plane tiles with all slices pooled (the coarse rounds)
    _, column = np.unique(jj // tw * nku + ii // tu, return_inverse=True)
    n_tiles = int(tile3.max()) + 1 if tile3.size else 0
    start = (plane_degree, slice_degree)
    while True:  # the degree the tiles support
        terms = _field_terms(plane_degree, slice_degree)
        if n_tiles >= 3 * len(terms) or (plane_degree == 0 and slice_degree == 0):
            break
        if plane_degree > 0:
            plane_degree -= 1
        else:
            slice_degree -= 1
    if (plane_degree, slice_degree) != start:
        fallbacks.append(
            {
                "failed": f"{n_tiles} tiles of {tile_mm:g} mm, too few for plane / slice "
                f"degree {start[0]} / {start[1]} ({3 * len(_field_terms(*start))} needed)",
                "used": f"plane / slice degree {plane_degree} / {slice_degree}",
            }
        )
    if x.size < 10 * len(terms):
        info.update(
            adipose_level=None,
            adipose_sigma=None,
            rounds=[],
            fallbacks=fallbacks,
            failed=f"{x.size} breast voxels sampled deeper than {margin_px * seed_pix:g} mm "
            f"(need {10 * len(terms)})",
        )
        return np.moveaxis(v.astype(np.float32), 2, slice_axis).copy(), info

    def tile_fit(sel, stat_q, robust_low, terms, prior=None):
        """Fit to per-tile statistics of the samples ``sel``; returns coef, tiles, rms.
        Terms constant along the slices: columns; else 3-D tiles.  ``prior``
        (coefficients over ``full_terms``): tiles without enough adipose get its value
        as an observation of weight ``prior_weight`` times the median tile weight."""
        tile_of = column if int(terms[:, 2].max()) == 0 else tile3
        n_tiles = int(tile_of.max()) + 1 if tile_of.size else 0
        tk = tile_of[sel]
        cnt = np.bincount(tk, minlength=n_tiles)
        keep_t = cnt >= (min_tile if not robust_low else 1)
        if not robust_low and tile_of is tile3:  # tiles mostly adipose (see step 2)
            keep_t &= cnt >= min_share * np.bincount(tile_of, minlength=n_tiles)
        if np.count_nonzero(keep_t) < 3 * len(terms):
            return None, int(np.count_nonzero(keep_t)), float("nan")
        _, qv, _ = group_quantile(tk, x[sel], stat_q)
        present = np.flatnonzero(cnt)
        stat = np.zeros(n_tiles)
        stat[present] = qv
        # tile design: the terms at the mean position of its samples
        cc = np.maximum(cnt, 1)
        pos = [np.bincount(tk, weights=q[sel], minlength=n_tiles) / cc for q in (u_s, w_s, t_s)]
        at = _field_design(pos[0][keep_t], pos[1][keep_t], pos[2][keep_t], terms)
        y = stat[keep_t]
        wt = cnt[keep_t].astype(np.float64)
        n_obs = y.size
        if prior is not None:
            n_all = np.bincount(tile_of, minlength=n_tiles)
            gap = (n_all > 0) & ~keep_t
            if gap.any():
                ca = np.maximum(n_all, 1)
                pa = [
                    np.bincount(tile_of, weights=q, minlength=n_tiles) / ca for q in (u_s, w_s, t_s)
                ]
                yp = _field_at(pa[0][gap], pa[1][gap], pa[2][gap], full_terms, prior)
                at = np.vstack([at, _field_design(pa[0][gap], pa[1][gap], pa[2][gap], terms)])
                y = np.concatenate([y, yp])
                wt = np.concatenate([wt, np.full(yp.size, prior_weight * np.median(wt))])
        c = _weighted_lstsq(at, y, wt)
        use = np.ones(y.size, bool)
        for _ in range(3 if robust_low else 2):
            res = y - at @ c
            mad = 1.4826 * np.median(np.abs(res[:n_obs][use[:n_obs]])) + 1e-9 * unit
            use = res <= 2.0 * mad if robust_low else np.abs(res) <= 3.0 * mad
            use[n_obs:] = True  # the prior's observations are not trimmed
            if use[:n_obs].sum() < 3 * len(terms):
                break
            c = _weighted_lstsq(at[use], y[use], wt[use])
        use, res = use[:n_obs], (y - at @ c)[:n_obs]
        wt = wt[:n_obs]
        return c, int(use.sum()), float(np.sqrt(np.average(res[use] ** 2, weights=wt[use])))

    full_terms = terms
    # coarse to fine: the start and the first refit with a quadratic in plane, the same
    # for every slice (the slices pooled, as the radial fits pool their rings: the fat of
    # the small anterior slices covers the centre that a dense chest-wall slice fills
    # with gland), then the full degrees from an adipose classification already right
    coarse = _field_terms(min(plane_degree, 2), 0)

    def padded(c_small, t_small):
        """Coefficients of ``t_small`` as a vector over ``full_terms``."""
        out_c = np.zeros(len(full_terms))
        pos = {tuple(t_): n for n, t_ in enumerate(full_terms.tolist())}
        for n, t_ in enumerate(t_small.tolist()):
            out_c[pos[tuple(t_)]] = c_small[n]
        return out_c

    coef, nt, rms = tile_fit(np.ones(x.size, bool), init_quantile, True, coarse)
    if coef is None:  # too few tiles even for the quadratic: a constant field
        coef = np.zeros(len(coarse))
        coef[0] = float(np.quantile(x, init_quantile))
    coef = padded(coef, coarse)
    coef_coarse = coef
    hist = [
        {"tiles": nt, "adipose_voxels": None, "mode": None, "tile_rms": rms, "terms": len(coarse)}
    ]
    s_idx = kk
    for r_ in range(int(rounds)):
        e = x - _field_at(u_s, w_s, t_s, terms, coef)
        m = _lowest_peak(e, unit=unit)
        sig = _lower_sigma(e - m, s_idx, ns, floor=unit)
        sel = (e - m < k_select * sig[s_idx]) & (e - m > -4.0 * sig[s_idx])
        t_round = coarse if r_ == 0 and int(rounds) > 1 else full_terms
        c_new, nt, rms = tile_fit(
            sel, 0.5, False, t_round, prior=None if t_round is coarse else coef_coarse
        )
        if c_new is not None:
            c_new = padded(c_new, t_round)
            if t_round is coarse:
                coef_coarse = c_new
        if c_new is None:
            fallbacks.append(
                {
                    "failed": f"round {r_ + 1}: {nt} tiles with at least {min_tile} adipose "
                    f"voxels (need {3 * len(terms)})",
                    "used": "the previous round's field",
                }
            )
            break
        coef = c_new
        hist.append(
            {
                "tiles": nt,
                "adipose_voxels": int(sel.sum()),
                "mode": float(m),
                "tile_rms": rms,
                "terms": len(t_round),
            }
        )
    # the reference: the field at each slice's breast centroid, breast-voxel weighted
    cnt_s = b.sum(axis=(0, 1)).astype(np.float64)
    has = cnt_s > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        cen_u = np.einsum("ijk,i->k", b, frame["u"], dtype=np.float64) / cnt_s
        cen_w = np.einsum("ijk,j->k", b, frame["w"], dtype=np.float64) / cnt_s
    if has.any():
        f_cen = _field_design(cen_u[has], cen_w[has], frame["t"][has], terms) @ coef
        ref = float(np.average(f_cen, weights=cnt_s[has]))
    else:
        ref = float(coef[0])
    fx = _field_at(u_s, w_s, t_s, terms, coef) - ref
    xc = x - fx
    level, sig = _adipose_level(xc, ref, s_idx, ns, k_select, unit, fallbacks)
    field = _field_volume(v.shape, frame, terms, coef)
    field -= np.float32(ref)
    out = np.empty(v.shape, dtype=np.float32)
    for a in range(0, ns, 16):  # slices in chunks: bounded temporaries
        sl = slice(a, a + 16)
        out[:, :, sl] = np.where(b[:, :, sl], v[:, :, sl] - field[:, :, sl], v[:, :, sl])
    info.update(
        field={
            "terms": terms.tolist(),
            "coeffs": [float(c) for c in coef],
            "tile_voxels": [tu, tw, tt],
            "plane_degree": plane_degree,
            "slice_degree": slice_degree,
            "frame": {
                "centre_mm": [float(cu), float(cw)],
                "half_width_mm": float(half),
                "slice_centre": float(ct_),
                "slice_half_width": float(ht),
            },
            "range_on_breast": [float(field[b].min()), float(field[b].max())]
            if b.any()
            else [0.0, 0.0],
        },
        field_ref=ref,
        adipose_level=float(level),
        adipose_sigma=[float(a) for a in sig],
        rounds=hist,
        fallbacks=fallbacks,
    )
    return np.moveaxis(out, 2, slice_axis), info
