"""Table 1, the skin: the skin mask (masking row) and the skin definition (skin removal row).

:func:`skin_mask` marks the band near the air where the local standard deviation is
high (the seed's ``stdfilt``, normalised, cut at 0.1, dilated); :func:`define_skin`
splits the classifier's non-adipose voxels into skin (inside that mask) and FGT.

The skin from the data (ours, the default): :func:`depth_profile` (median value against
the depth below the air), :func:`fit_skin_profile` (the blurred slab of
:func:`slab_profile` fitted to it: thickness, boundary, blur, levels) and
:func:`skin_from_profile` (the breast voxels above the boundary);
:func:`depth_array_border_inside` and :func:`fov_padding` keep a cut by the array's edge
or a padded field of view from counting as air.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from phantomgen.subject.segment.kernels import (
    _depth_3d,
    _disk_any,
    _disk_count,
    _last,
    _plane_axes,
    disk_sum,
)
from phantomgen.subject.segment.params import SEED_SPACING_MM, scale_length


def local_std(
    values: np.ndarray, radius_px: float, *, slice_axis: int = 2, chunk: int = 16
) -> np.ndarray:
    """Standard deviation over the in-plane disk of ``radius_px`` pixels (MATLAB ``stdfilt``).

    The seed's structuring element is a ``strel('ball', 6, 6)``; ``stdfilt`` uses
    its neighbourhood, the disk of radius 6 in the slice.  Edge pixels use
    replicated values.  Population standard deviation (``stdfilt`` uses the
    sample one, a factor sqrt(n / (n - 1)) = 1.004 for n = 113; irrelevant after
    normalisation).  Sums in float64 about the volume's median, ``chunk`` slices at
    a time (bounded memory).

    Returns
    -------
    (n0, n1, n2) float32, CT units.
    """
    v = _last(values, slice_axis)
    c = float(np.median(v[::7, ::7, ::3]))
    out = np.empty(v.shape, dtype=np.float32)
    for s0 in range(0, v.shape[2], chunk):  # bounded-memory slice chunks
        out[:, :, s0 : s0 + chunk] = _local_std_block(v[:, :, s0 : s0 + chunk], radius_px, c)
    return np.moveaxis(out, 2, slice_axis)


def _local_std_block(v: np.ndarray, radius_px: float, c: float) -> np.ndarray:
    """:func:`local_std` of a block of slices (slice axis last) about the level ``c``."""
    x = np.asarray(v, dtype=np.float64) - c
    n = _disk_count(radius_px)
    s1 = disk_sum(x, radius_px, chunk=x.shape[2])
    s2 = disk_sum(x * x, radius_px, chunk=x.shape[2])
    var = np.maximum(s2 / n - (s1 / n) ** 2, 0.0)
    return np.sqrt(var).astype(np.float32)


def skin_mask(
    values: np.ndarray,
    breast: np.ndarray,
    *,
    radius_px: float = 6.0,
    threshold: float = 0.1,
    dilation_px: float = 6.0,
    depth_mm: np.ndarray | None = None,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    chunk: int = 16,
) -> np.ndarray:
    """The skin mask: local std, normalised per slice, thresholded, dilated, kept near the air.

    Seed: ``stdfilt`` with a ball of radius 6, normalised, cut at 0.1, dilated
    with a disk of radius 6.  Normalisation is by each slice's maximum (the
    air/skin edge).  On denoised data the glandular edges inside the breast also
    pass 0.1, so (ours) the mask is limited to breast voxels within
    ``radius + dilation`` seed pixels (3 mm) of the air in 3D (``depth_mm``, the
    chest-wall face not counting), the band the seed's construction covers at the
    surface.

    Parameters
    ----------
    values : (n0, n1, n2) float
    breast : (n0, n1, n2) bool
    radius_px, threshold, dilation_px : float
        Seed pixels (radius and dilation scaled).
    depth_mm : (n0, n1, n2) float, optional
        Distance to the air; default computed from ``breast`` with the chest wall at
        slice 0.
    spacing_mm : (3,) float
    slice_axis : int
    chunk : int
        Slices per block (all steps are per slice; bounded memory).

    Returns
    -------
    (n0, n1, n2) bool
    """
    sp_all = np.asarray(spacing_mm, dtype=np.float64)
    sp = tuple(sp_all[_plane_axes(slice_axis)])
    r = scale_length(radius_px, sp)
    rd = scale_length(dilation_px, sp)
    v = _last(values, slice_axis)
    b = _last(breast, slice_axis)
    band = (radius_px + dilation_px) * math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    if depth_mm is None:
        sp_last = (sp[0], sp[1], float(sp_all[slice_axis]))
        depth = _depth_3d(b, sp_last, max_mm=band)
    else:
        depth = _last(depth_mm, slice_axis)
    c = float(np.median(v[::7, ::7, ::3]))  # local_std's level
    out = np.empty(v.shape, dtype=bool)
    for s0 in range(0, v.shape[2], chunk):  # slice chunks: every step is per slice
        ks = slice(s0, s0 + chunk)
        sd = _local_std_block(v[:, :, ks], r, c)
        mx = sd.max(axis=(0, 1), keepdims=True)
        edge = _disk_any(sd > threshold * np.maximum(mx, 1e-12), rd)
        out[:, :, ks] = edge & b[:, :, ks] & (depth[:, :, ks] <= band)
    return np.moveaxis(out, 2, slice_axis)


def define_skin(
    dense: np.ndarray,
    skin_m: np.ndarray,
    breast: np.ndarray,
    depth_mm: np.ndarray,
    *,
    rim_mm: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Split the classifier's non-adipose voxels into skin and FGT.

    Seed: all non-adipose voxels inside the skin mask are skin; the rest is FGT.
    Ours: breast voxels within ``rim_mm`` of the air are skin too (a voxel on the
    air edge is darker than the skin it contains and falls below the adipose
    threshold).

    Returns
    -------
    skin, fgt : (n0, n1, n2) bool
    """
    skin = (dense & skin_m) | (breast & (depth_mm <= rim_mm))
    fgt = dense & ~skin & ~skin_m
    return skin, fgt


# --------------------------------------------------------------------------- skin from the data


def _phi(x):
    """The standard normal CDF (vectorised)."""
    from scipy.special import ndtr

    return ndtr(x)


def slab_profile(d, air, skin, tissue, surface_mm, thickness_mm, sigma_mm):
    """The blurred air / skin / tissue profile along the depth ``d`` (mm), closed form.

    A flat skin layer of ``thickness_mm`` whose outer surface lies at depth
    ``surface_mm``, between air (level ``air``, ``d < surface_mm``) and the tissue
    below (``tissue``), blurred by a Gaussian of standard deviation ``sigma_mm`` along
    the depth:

        air + (skin − air) Φ((d − d0) / σ) − (skin − tissue) Φ((d − d0 − T) / σ).

    Returns an array shaped like ``d``.
    """
    d = np.asarray(d, dtype=np.float64)
    s = max(float(sigma_mm), 1e-9)
    d0, d1 = float(surface_mm), float(surface_mm) + float(thickness_mm)
    return air + (skin - air) * _phi((d - d0) / s) - (skin - tissue) * _phi((d - d1) / s)


def depth_profile(
    values: np.ndarray,
    breast: np.ndarray,
    depth_mm: np.ndarray,
    *,
    bin_mm: float = 0.1,
    max_mm: float = 5.0,
    min_count: int = 50,
    max_samples: int = 4_000_000,
) -> dict:
    """Median CT value of the breast voxels as a function of their depth below the air.

    The breast voxels no deeper than ``max_mm`` are put in bins of ``bin_mm`` by
    ``depth_mm`` (the distance of each voxel centre to the nearest air voxel centre,
    as :func:`~phantomgen.subject.segment.kernels._depth_3d` gives it); each bin with
    at least ``min_count`` voxels gives the median value and the mean depth of its
    voxels (the depths are discrete -- sums of squared voxel steps -- so a bin's mean
    depth, not its centre, is where its median was measured).  At most about
    ``max_samples`` voxels are read (a fixed stride over the selected ones).

    Parameters
    ----------
    values : (n0, n1, n2) float
    breast : (n0, n1, n2) bool
    depth_mm : (n0, n1, n2) float
    bin_mm, max_mm : float
    min_count : int
    max_samples : int

    Returns
    -------
    dict
        ``depth_mm``, ``median``, ``count``: (m,) arrays of the bins kept, by depth.
    """
    sel = breast & (depth_mm <= max_mm)
    v = np.asarray(values[sel], dtype=np.float64)
    d = np.asarray(depth_mm[sel], dtype=np.float64)
    del sel
    if v.size > max_samples:
        k = int(math.ceil(v.size / max_samples))
        v, d = v[::k], d[::k]
    if v.size == 0:
        return {"depth_mm": np.zeros(0), "median": np.zeros(0), "count": np.zeros(0, int)}
    b = np.floor(d / bin_mm).astype(np.int64)
    order = np.lexsort((v, b))
    b, v, d = b[order], v[order], d[order]
    nb = int(b[-1]) + 1
    cnt = np.bincount(b, minlength=nb)
    start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    keep = cnt >= max(int(min_count), 1)
    st, ct = start[keep], cnt[keep]
    med = 0.5 * (v[st + (ct - 1) // 2] + v[st + ct // 2])
    dmean = np.bincount(b, weights=d, minlength=nb)[keep] / ct
    return {"depth_mm": dmean, "median": med, "count": ct}


def fit_skin_profile(
    depth_mm: np.ndarray,
    median: np.ndarray,
    *,
    air: float,
    adipose: float,
    min_contrast: float = 0.03,
    window_mm: float = 1.5,
) -> dict:
    """The skin's thickness, edge blur and levels from a depth profile (:func:`depth_profile`).

    Values are first put on the scale of the CT's levels, ``y = (v − air) /
    (adipose − air)`` (air 0, adipose 1), so the fit is the same on every affine
    intensity scale.  Then:

    1. **Without a model**: the skin plateau is the profile's maximum, the tissue level
       the minimum deeper than it; the skin ends where the profile falls below their
       midpoint (linear interpolation between bins), ``d_half``.
    2. **Blur-aware**: :func:`slab_profile` with the air fixed at 0 (the CT's air
       level) is fitted by robust (soft-L1) least squares to the bins shallower than
       ``d_half + window_mm`` -- skin and tissue levels, the surface depth ``d0``
       (where the rising edge from the air is half-way; near half a voxel for a mask
       thresholded between air and tissue), the thickness ``T`` and the edge's σ; the
       skin level at least the observed peak (blur only lowers it) and at most
       ``trough + 3 (peak − trough)``.  The skin/tissue boundary is ``d0 + T``: where
       a blurred step of the skin contrast is half-way, whatever the blur, and also
       where the plateau is not reached (a skin thin against the blur, whose peak
       stays below the skin level and whose midpoint crossing in step 1 is then
       biased: 0.33 mm too deep for 0.8 mm under σ = 0.35 mm, measured).

    The partial-volume rim (voxels straddling the air) is the rising edge: the
    model's ``d0`` and σ account for it, so it does not shift ``T``.

    Returns
    -------
    dict
        ``ok`` (bool), ``failed`` (why not, or None), ``thickness_mm`` (T),
        ``boundary_mm`` (``d0 + T``, on the scale of ``depth_mm``), ``surface_mm``
        (``d0``), ``sigma_mm``, ``skin``, ``tissue`` (levels on the CT's scale),
        ``contrast`` (``(skin − tissue) / (adipose − air)``), ``half_depth_mm`` (step
        1), ``rms`` (fit residual on the air-0 / adipose-1 scale), ``bins`` (used).
    """
    from scipy.optimize import least_squares

    d = np.asarray(depth_mm, dtype=np.float64)
    unit = float(adipose) - float(air)
    out = {
        "ok": False,
        "failed": None,
        "thickness_mm": None,
        "boundary_mm": None,
        "surface_mm": None,
        "sigma_mm": None,
        "skin": None,
        "tissue": None,
        "contrast": None,
        "half_depth_mm": None,
        "rms": None,
        "bins": int(d.size),
    }
    if not unit > 0 or not math.isfinite(unit):
        out["failed"] = f"no air-adipose contrast (air {air}, adipose {adipose})"
        return out
    if d.size < 8:
        out["failed"] = f"{d.size} depth bins with enough voxels (8 needed)"
        return out
    y = (np.asarray(median, dtype=np.float64) - float(air)) / unit
    ys = ndimage.uniform_filter1d(y, 3, mode="nearest")  # the step-1 levels, 3-bin smoothed
    i_pk = int(np.argmax(ys))
    if i_pk >= d.size - 2:
        out["failed"] = "the profile rises to the deepest bin: no skin brighter than below"
        return out
    i_tr = i_pk + int(np.argmin(ys[i_pk:]))
    peak, trough = float(ys[i_pk]), float(ys[i_tr])
    if not peak - trough >= min_contrast:
        out["failed"] = (
            f"skin contrast {peak - trough:.3f} of the air-adipose difference, under "
            f"{min_contrast}: no skin layer brighter than the tissue below"
        )
        return out
    half = 0.5 * (peak + trough)
    j = i_pk + int(np.flatnonzero(ys[i_pk : i_tr + 1] < half)[0])
    f = (ys[j - 1] - half) / (ys[j - 1] - ys[j])
    d_half = float(d[j - 1] + f * (d[j] - d[j - 1]))
    out["half_depth_mm"] = d_half
    w = d <= d_half + window_mm
    dw, yw = d[w], y[w]
    d_rise = float(d[0])  # the shallowest bin: the rim, above the rising edge's midpoint
    d0_guess = min(0.5 * d_rise, d_half - 0.05)
    x0 = [peak, trough, d0_guess, d_half - d0_guess, 0.2]

    def resid(p):
        return slab_profile(dw, 0.0, p[0], p[1], p[2], p[3], p[4]) - yw

    # blur only lowers a slab's peak: the skin level is at least the observed one; a
    # peak under a third of the contrast (a skin much thinner than the blur) is not
    # resolved, so the level is at most ``trough + 3 (peak - trough)``
    c0 = peak - trough
    lo = [peak, trough - c0, -2.0, 0.0, 0.01]
    hi = [trough + 3.0 * c0, trough + c0, d_half, float(d[-1]), 3.0]
    x0 = np.clip(x0, np.array(lo) + 1e-6, np.array(hi) - 1e-6)
    try:
        r = least_squares(
            resid, x0, bounds=(lo, hi), x_scale="jac", loss="soft_l1", f_scale=0.02,
            max_nfev=2000,
        )  # fmt: skip
    except (ValueError, np.linalg.LinAlgError) as exc:  # pragma: no cover - defensive
        out["failed"] = f"the profile fit raised {type(exc).__name__}: {exc}"
        return out
    s_lv, t_lv, d0, th, sg = (float(x) for x in r.x)
    rms = float(np.sqrt(np.mean(r.fun**2)))
    out.update(
        thickness_mm=th,
        boundary_mm=d0 + th,
        surface_mm=d0,
        sigma_mm=sg,
        skin=float(air) + unit * s_lv,
        tissue=float(air) + unit * t_lv,
        contrast=s_lv - t_lv,
        rms=rms,
    )
    if not r.success:
        out["failed"] = f"the profile fit did not converge ({r.message})"
    elif not s_lv - t_lv >= min_contrast:
        out["failed"] = f"fitted skin contrast {s_lv - t_lv:.3f} under {min_contrast}"
    elif not (0.0 < th < float(d[-1]) - 0.5):
        out["failed"] = f"fitted thickness {th:.3f} mm outside (0, {float(d[-1]) - 0.5:.2f})"
    elif not rms <= 0.5 * (s_lv - t_lv):
        out["failed"] = f"fit residual {rms:.3f} above half the skin contrast {s_lv - t_lv:.3f}"
    else:
        out["ok"] = True
    return out


def skin_from_profile(
    values: np.ndarray,
    breast: np.ndarray,
    depth_mm: np.ndarray,
    *,
    air: float,
    adipose: float,
    bin_mm: float = 0.1,
    max_mm: float = 5.0,
    min_contrast: float = 0.03,
) -> tuple[np.ndarray | None, dict]:
    """The skin from the CT's own depth profile: breast voxels above the fitted boundary.

    :func:`depth_profile` of ``values`` over the breast, then :func:`fit_skin_profile`;
    the skin is ``breast & (depth_mm < boundary_mm)``, the voxels whose centre lies
    shallower than where the blurred skin-to-tissue step is half-way.  The boundary is
    on the scale of ``depth_mm`` itself, so a breast mask that sits a little outside
    or inside the true surface moves the surface depth ``d0`` of the fit, not the
    labelled skin.

    Parameters
    ----------
    values : (n0, n1, n2) float
        The CT (after noise reduction and cupping correction, in the pipeline).
    breast : (n0, n1, n2) bool
    depth_mm : (n0, n1, n2) float
        Distance of each voxel centre to the nearest air voxel centre; exact at
        least to ``max_mm``.
    air, adipose : float
        The CT's levels (:class:`~phantomgen.subject.segment.levels.TissueLevels`):
        the fit's intensity scale.
    bin_mm, max_mm, min_contrast : float
        See :func:`depth_profile` and :func:`fit_skin_profile`.

    Returns
    -------
    skin : (n0, n1, n2) bool or None
        None when the fit failed (``info["failed"]`` says why).
    info : dict
        The fit (:func:`fit_skin_profile`) and the ``profile`` (bins, medians, counts).
    """
    prof = depth_profile(values, breast, depth_mm, bin_mm=bin_mm, max_mm=max_mm)
    fit = fit_skin_profile(
        prof["depth_mm"], prof["median"], air=air, adipose=adipose, min_contrast=min_contrast
    )
    info = {
        **fit,
        "profile": {
            "depth_mm": [round(float(x), 4) for x in prof["depth_mm"]],
            "median": [float(x) for x in prof["median"]],
            "count": [int(x) for x in prof["count"]],
        },
    }
    if not fit["ok"]:
        return None, info
    return breast & (depth_mm < fit["boundary_mm"]), info


def depth_array_border_inside(
    breast: np.ndarray, spacing_mm, *, max_mm: float, not_air: np.ndarray | None = None
) -> np.ndarray | None:
    """Depth below the air where the array border (and ``not_air``) do not count as air.

    A breast cut by the array's edge in the slice plane, or by a reconstruction's
    circular field of view padded with a constant (``not_air``: those voxels), has no
    skin on the cut: the mask (with ``not_air`` added) is continued beyond the in-plane
    border (``ceil(max_mm / h) + 1`` voxels, edge values repeated) before the depth
    (:func:`~phantomgen.subject.segment.kernels._depth_3d`, exact to ``max_mm``), as the
    baseline and the truth generators do for the border.  None when the breast touches
    neither (the pipeline's depth map is then the same).

    Parameters
    ----------
    breast : (n0, n1, n_slices) bool
        Slice axis last, chest wall at slice 0.
    spacing_mm : (3,) float
    max_mm : float
    not_air : (n0, n1, n_slices) bool, optional
        Voxels outside the breast that are no air (the padding outside the field of view).
    """
    b = np.asarray(breast, dtype=bool)
    edge = b[0].any() or b[-1].any() or b[:, 0].any() or b[:, -1].any()
    touches = False
    if not_air is not None and not_air.any():
        touches = bool((ndimage.binary_dilation(b) & not_air & ~b).any())
    if not edge and not touches:
        return None
    m = (b | not_air) if touches else b
    k0 = int(math.ceil(max_mm / float(spacing_mm[0]))) + 1
    k1 = int(math.ceil(max_mm / float(spacing_mm[1]))) + 1
    padded = np.pad(m, ((k0, k0), (k1, k1), (0, 0)), mode="edge")
    d = _depth_3d(padded, tuple(float(x) for x in spacing_mm), max_mm=max_mm)
    return np.where(b, d[k0:-k0, k1:-k1], np.float32(0))


def fov_padding(values: np.ndarray, spacing_mm) -> np.ndarray | None:
    """The voxels of a constant padding outside a circular field of view, or None.

    As :func:`~phantomgen.subject.segment.baseline.baseline_segment` detects it: every
    voxel outside each slice's inscribed circle holds one value (slice axis last);
    the padding is then the voxels holding that value outside the circle.
    """
    from phantomgen.subject.segment.baseline import _inscribed_circle

    v = np.asarray(values)
    circle = _inscribed_circle(v.shape, spacing_mm, 2)
    out = v[~circle]
    if out.size == 0 or out.min() != out.max():
        return None
    return (v == out.min()) & ~circle
