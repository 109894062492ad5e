"""The seed's Table 2: ROI noise of the volume after 0, 10 and 40 denoising iterations.

Not a step of the pipeline: a measurement of :func:`phantomgen.subject.segment.denoise.denoise_pde`
on square in-plane ROIs placed inside the breast (:func:`roi_positions`).
"""

from __future__ import annotations

import numpy as np

from phantomgen.subject.segment.denoise import denoise_pde, estimate_noise_sigma
from phantomgen.subject.segment.kernels import _inplane_edt, _last, _plane_axes
from phantomgen.subject.segment.params import SEED_SPACING_MM, SegmentationError


def roi_positions(
    breast: np.ndarray,
    *,
    n_rois: int = 10,
    roi_px: int = 100,
    margin_mm: float = 3.0,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    seed: int | np.random.Generator | None = 0,
) -> list[dict]:
    """Square in-plane ROIs for the seed's Table 2: one per slice, ``n_rois`` slices.

    A slice qualifies when a ``roi_px`` x ``roi_px`` window lies wholly inside the
    breast mask shrunk by ``margin_mm`` in plane (away from the skin and its blur;
    3 mm = the skin band of :func:`skin_mask`).  The slices are spread evenly through
    the qualifying ones (``linspace`` over their list, both ends included) and in each
    the window's corner is drawn uniformly from the positions that fit (``seed``), so
    the same mask and seed give the same ROIs.

    Returns
    -------
    list of dict
        ``slice``, ``i0``, ``j0`` (corner; rows ``i0 : i0 + roi_px`` of array axis 0 and
        columns ``j0 : j0 + roi_px`` of axis 1 with the slice axis last).

    Raises
    ------
    ValueError
        Fewer than ``n_rois`` slices hold such a window.
    """
    b = _last(np.asarray(breast, dtype=bool), slice_axis)
    sp_all = np.asarray(spacing_mm, dtype=np.float64)
    sp = tuple(sp_all[_plane_axes(slice_axis)])
    r = int(roi_px)
    n0, n1, ns = b.shape
    if r < 1 or r > min(n0, n1):
        raise SegmentationError(f"roi_px must be 1..{min(n0, n1)}, got {roi_px}")
    inner = _inplane_edt(b, sp) > margin_mm
    c = np.zeros((n0 + 1, n1 + 1, ns), dtype=np.int32)  # summed-area table per slice
    np.cumsum(inner, axis=0, dtype=np.int32, out=c[1:, 1:])
    np.cumsum(c[1:, 1:], axis=1, out=c[1:, 1:])
    win = c[r:, r:] - c[:-r, r:] - c[r:, :-r] + c[:-r, :-r]
    fits = win == r * r
    good = np.flatnonzero(fits.any(axis=(0, 1)))
    if good.size < n_rois:
        raise SegmentationError(
            f"only {good.size} slice(s) hold a {r} x {r} ROI {margin_mm:g} mm inside the "
            f"breast mask; need {n_rois}: pass a smaller roi_px, margin_mm or n_rois"
        )
    pick = good[np.round(np.linspace(0, good.size - 1, int(n_rois))).astype(np.int64)]
    rng = np.random.default_rng(seed)
    out = []
    for k in pick:  # one ROI per chosen slice
        cand = np.flatnonzero(fits[:, :, k])
        i0, j0 = np.unravel_index(cand[int(rng.integers(cand.size))], fits.shape[:2])
        out.append({"slice": int(k), "i0": int(i0), "j0": int(j0)})
    return out


def roi_std(values: np.ndarray, rois, roi_px: int, *, slice_axis: int = 2) -> np.ndarray:
    """Population standard deviation (float64) of ``values`` in each ROI (:func:`roi_positions`)."""
    v = _last(values, slice_axis)
    r = int(roi_px)
    return np.array(
        [
            float(
                np.std(
                    np.asarray(
                        v[q["i0"] : q["i0"] + r, q["j0"] : q["j0"] + r, q["slice"]],
                        dtype=np.float64,
                    )
                )
            )
            for q in rois
        ]
    )


def roi_noise_table(
    values: np.ndarray,
    breast: np.ndarray,
    *,
    iterations=(0, 10, 40),
    n_rois: int = 10,
    roi_px: int = 100,
    margin_mm: float = 3.0,
    seed: int | np.random.Generator | None = 0,
    kappa: float = 2.0,
    noise_sigma=None,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    reference: np.ndarray | None = None,
) -> dict:
    """The seed's Table 2 on a volume: mean ± sd of ROI standard deviations per denoising.

    Seed: the projections were denoised with 0, 10 and 40 iterations before
    reconstruction; ten 100 x 100 ROIs across ten slices of the reconstructed volume,
    the mean of their standard deviations reported (0.119 ± 0.013, 0.07 ± 0.011,
    0.057 ± 0.011).  Here the *volume* is denoised with :func:`denoise_pde` (as
    :func:`segment_volume` does; iterations not rescaled), the ROIs placed once by
    :func:`roi_positions` (inside ``breast`` and ``margin_mm`` from its edge) and the
    same ROIs measured at every iteration count.  The standard deviation of an ROI
    includes the anatomy inside it (adipose / gland texture), as in the seed; with
    ``reference`` (e.g. the noise-free simulation) that texture alone is reported too.

    The iteration counts are run incrementally (0 → 10 → 40 is 10 then 30 more
    iterations with the same per-slice noise sigma, identical to running each count
    from the start).

    Parameters
    ----------
    values : (n0, n1, n2) float
        CT numbers, not modified.
    breast : (n0, n1, n2) bool
    iterations : sequence of int
        Ascending or not; reported in the given order.
    n_rois, roi_px, margin_mm, seed
        See :func:`roi_positions` (``roi_px`` in pixels of the data).
    kappa, noise_sigma
        For :func:`denoise_pde`; ``noise_sigma`` default :func:`estimate_noise_sigma`
        over ``breast``.
    spacing_mm : (3,) float
    slice_axis : int
    reference : (n0, n1, n2) float, optional

    Returns
    -------
    dict
        ``iterations``, ``roi_std`` (per count: ``n_rois`` values), ``mean``, ``sd``
        (sample sd over the ROIs, ddof 1, as a "±"), ``relative`` (``mean`` over the
        mean at the first count, 0 by default), ``rois``, ``roi_px``, ``margin_mm``,
        ``seed``, ``noise_sigma_first_last``, and with ``reference``
        ``reference_roi_std`` / ``reference_mean`` / ``reference_sd`` (the reference's
        own ROI std: the texture alone) and ``residual_roi_std`` / ``residual_mean`` /
        ``residual_sd`` per count (std of the denoised minus the reference: the noise
        left plus what the diffusion took from the texture).
    """
    its = [int(n) for n in iterations]
    if not its or min(its) < 0:
        raise SegmentationError(f"iterations must be counts >= 0, got {iterations}")
    rois = roi_positions(
        breast,
        n_rois=n_rois,
        roi_px=roi_px,
        margin_mm=margin_mm,
        spacing_mm=spacing_mm,
        slice_axis=slice_axis,
        seed=seed,
    )
    if noise_sigma is None:
        noise_sigma = estimate_noise_sigma(values, breast, slice_axis=slice_axis)
    sig = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), (values.shape[slice_axis],))
    kw = dict(kappa=kappa, noise_sigma=sig, spacing_mm=spacing_mm, slice_axis=slice_axis)
    stds: dict[int, np.ndarray] = {}
    resid: dict[int, np.ndarray] = {}
    u = np.asarray(values)
    done = 0
    for n in sorted(set(its)):  # incremental: each count continues from the previous
        if n > done:
            u = denoise_pde(u, iterations=n - done, **kw)
            done = n
        stds[n] = roi_std(u, rois, roi_px, slice_axis=slice_axis)
        if reference is not None:
            resid[n] = _roi_residual_std(u, reference, rois, roi_px, slice_axis)
    del u
    mean = [float(stds[n].mean()) for n in its]
    out = {
        "iterations": its,
        "roi_std": [[float(a) for a in stds[n]] for n in its],
        "mean": mean,
        "sd": [float(np.std(stds[n], ddof=1)) if len(rois) > 1 else 0.0 for n in its],
        "relative": [m / mean[0] if mean[0] > 0 else float("nan") for m in mean],
        "rois": rois,
        "roi_px": int(roi_px),
        "margin_mm": float(margin_mm),
        "seed": seed if isinstance(seed, (int, np.integer)) or seed is None else repr(seed),
        "noise_sigma_first_last": [float(sig[0]), float(sig[-1])],
    }
    if reference is not None:
        ref = roi_std(reference, rois, roi_px, slice_axis=slice_axis)
        out["reference_roi_std"] = [float(a) for a in ref]
        out["reference_mean"] = float(ref.mean())
        out["reference_sd"] = float(np.std(ref, ddof=1)) if len(rois) > 1 else 0.0
        out["residual_roi_std"] = [[float(a) for a in resid[n]] for n in its]
        out["residual_mean"] = [float(resid[n].mean()) for n in its]
        out["residual_sd"] = [
            float(np.std(resid[n], ddof=1)) if len(rois) > 1 else 0.0 for n in its
        ]
    return out


def _roi_residual_std(u, reference, rois, roi_px, slice_axis) -> np.ndarray:
    """Standard deviation of ``u − reference`` in each ROI (the noise left, anatomy removed)."""
    a = _last(u, slice_axis)
    b = _last(reference, slice_axis)
    r = int(roi_px)
    out = []
    for q in rois:
        win = (slice(q["i0"], q["i0"] + r), slice(q["j0"], q["j0"] + r), q["slice"])
        out.append(float(np.std(np.asarray(a[win], np.float64) - np.asarray(b[win], np.float64))))
    return np.array(out)
