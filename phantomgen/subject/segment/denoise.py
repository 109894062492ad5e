"""Table 1, noise reduction: the partial-diffusion denoising of the volume and its noise level.

The seed (after Xia et al.) denoised the projections; we have the reconstructed volume
and apply the same kind of spatially adaptive equation to it in 3D (:func:`denoise_pde`),
its edge threshold following each slice's noise (:func:`estimate_noise_sigma`).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from phantomgen.subject.segment.kernels import _last
from phantomgen.subject.segment.params import SEED_SPACING_MM


def estimate_noise_sigma(values: np.ndarray, mask: np.ndarray, *, slice_axis: int = 2):
    """Noise standard deviation per slice from in-plane neighbour differences.

    ``σ_s = 1.4826 · median(|v[i+1, j] − v[i, j]|) / √2`` over pairs inside ``mask``
    in slice ``s`` (the median absolute difference, robust to tissue edges).
    Slices with under 100 pairs take the nearest valid slice's value.

    Parameters
    ----------
    values : (n0, n1, n2) float
    mask : (n0, n1, n2) bool
    slice_axis : int

    Returns
    -------
    (n_slices,) float64, CT units.
    """
    v = _last(values, slice_axis)
    m = _last(mask, slice_axis)
    d = np.abs(np.diff(v[:, ::2, :], axis=0)).astype(np.float32)
    ok = m[1:, ::2, :] & m[:-1, ::2, :]
    d[~ok] = np.nan
    n = ok.sum(axis=(0, 1))
    with np.errstate(all="ignore"):
        with warnings.catch_warnings():  # all-NaN slices: no pairs inside the mask
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(d.reshape(-1, d.shape[2]), axis=0)
    sigma = 1.4826 * med / math.sqrt(2.0)
    good = (n >= 100) & np.isfinite(sigma)
    if not good.any():
        return np.full(v.shape[2], float(np.std(v)), dtype=np.float64)
    idx = np.arange(v.shape[2])
    return np.interp(idx, idx[good], sigma[good]).astype(np.float64)


def denoise_pde(
    values: np.ndarray,
    *,
    iterations: int = 10,
    kappa: float = 2.0,
    noise_sigma=None,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    chunk: int = 16,
) -> np.ndarray:
    """Spatially adaptive partial-diffusion (Perona–Malik) denoising of a volume.

    The seed (after Xia et al.) denoised the *projections* with a spatially
    adaptive partial-diffusion equation, 40 iterations (10 recommended); we have
    no projections and apply the same kind of equation to the *volume*, in 3D:

    ``u ← u + Δt Σ_axes w_a [c(∇⁺u) ∇⁺u − c(∇⁻u) ∇⁻u]``,
    ``c(g) = exp(−(g / K)²)``, ``K = kappa · σ(slice)``,

    with ``w_a = (h_min / h_a)²`` for the voxel spacing and ``Δt = 1 / (2 Σ w_a + 1)``
    (1/7 for cubic voxels; stable).  "Spatially adaptive": ``K`` follows the
    noise level of each slice (the noise grows towards the chest wall),
    ``noise_sigma`` or :func:`estimate_noise_sigma`.  Differences across the
    slice axis use the ``K`` of the lower slice.  Insulated boundaries (no flux
    out of the volume).

    Each time step is computed in chunks of ``chunk`` planes along an axis other
    than the slice axis, updated in place behind the chunk (the last plane of the
    previous chunk is kept from before its update): memory is the volume plus
    chunk-sized temporaries, and every voxel's terms are added in the same order as
    a whole-volume update, so the result is the same to the bit.

    Parameters
    ----------
    values : (n0, n1, n2) float32 or float64
        Not modified.
    iterations : int
        0 returns a copy.
    kappa : float
        Edge threshold in noise sigmas.
    noise_sigma : float or (n_slices,) array, optional
        Noise sigma per slice; default estimated over the whole volume.
    spacing_mm : (3,) float
        Voxel size in array order.
    slice_axis : int
    chunk : int
        Planes per chunk.

    Returns
    -------
    (n0, n1, n2) array of the input's float dtype (float32 for other dtypes).
    """
    dtype = values.dtype if values.dtype in (np.float32, np.float64) else np.float32
    u = np.array(values, dtype=dtype, copy=True)
    if iterations <= 0:
        return u
    ns = u.shape[slice_axis]
    if noise_sigma is None:
        noise_sigma = estimate_noise_sigma(u, np.ones(u.shape, bool), slice_axis=slice_axis)
    sig = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), (ns,))
    # a floor relative to the noise (or, noise-free, to the values' range): no absolute
    # CT number, so the diffusion is the same on any affine intensity scale
    top = float(np.max(kappa * sig)) if sig.size else 0.0
    floor = 1e-6 * (top if top > 0 else max(float(np.ptp(u)), np.finfo(np.float64).tiny))
    kk = np.maximum(kappa * sig, floor)
    shape = [1, 1, 1]
    shape[slice_axis] = ns
    inv_k2 = (1.0 / kk**2).astype(dtype).reshape(shape)
    ik_slice = np.take(inv_k2, np.arange(ns - 1), axis=slice_axis)  # the lower slice's K
    h = np.asarray(spacing_mm, dtype=np.float64)
    w = (h.min() / h) ** 2
    dt = 1.0 / (2.0 * w.sum() + 1.0)
    coef = [dtype.type(dt * wa) for wa in w]
    ca = 0 if slice_axis != 0 else 1  # the chunked axis (never the slice axis)
    n = u.shape[ca]
    step = max(1, int(chunk))

    def sl(ax, a, b):
        t = [slice(None)] * 3
        t[ax] = slice(a, b)
        return tuple(t)

    def flux(g, ik, c):
        """``c · g · exp(−g² / K²)``, in place of ``g``'s temporaries."""
        t = np.multiply(g, g)
        np.negative(t, out=t)
        t *= ik
        np.exp(t, out=t)
        t *= g
        t *= c
        return t

    for _ in range(int(iterations)):  # the time steps of the PDE
        prev = None  # the previous chunk's last row, before its update
        for a in range(0, n, step):  # chunks of axis ``ca``: bounded temporaries
            b = min(a + step, n)
            blk = u[sl(ca, a, b)]
            acc = np.zeros(blk.shape, dtype=dtype)
            # per voxel the terms are added in the order of the whole-volume update:
            # axis 0 forward, axis 0 backward, axis 1 forward, ...
            for ax in range(3):
                if ax == ca:
                    parts = [prev] if prev is not None else []
                    parts.append(blk)
                    if b < n:
                        parts.append(u[sl(ca, b, b + 1)])
                    ext = np.concatenate(parts, axis=ca) if len(parts) > 1 else blk
                    off = 1 if prev is not None else 0  # row ``a`` in ``ext``
                    fx = flux(np.diff(ext, axis=ca), inv_k2, coef[ax])
                    # fx[p] is the flux between global rows a - off + p and a - off + p + 1
                    top = min(b, n - 1) - a  # rows a..a+top-1 have a forward pair
                    if top > 0:
                        acc[sl(ca, 0, top)] += fx[sl(ca, off, off + top)]
                    first = 1 if a == 0 else 0  # rows with a backward pair
                    if b - a - first > 0:
                        p0 = off - 1 + first
                        acc[sl(ca, first, b - a)] -= fx[sl(ca, p0, p0 + b - a - first)]
                    del ext, fx
                else:
                    if blk.shape[ax] < 2:
                        continue
                    ik = ik_slice if ax == slice_axis else inv_k2
                    fx = flux(np.diff(blk, axis=ax), ik, coef[ax])
                    acc[sl(ax, 0, -1)] += fx
                    acc[sl(ax, 1, None)] -= fx
                    del fx
            prev = u[sl(ca, b - 1, b)].copy()
            blk += acc
    return u


def _denoise_reference(values, *, iterations, kappa, noise_sigma, spacing_mm, slice_axis=2):
    """Slow reference for :func:`denoise_pde`: explicit loops over voxels (tests only)."""
    u = np.array(values, dtype=np.float64)
    ns = u.shape[slice_axis]
    sig = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), (ns,))
    h = np.asarray(spacing_mm, dtype=np.float64)
    w = (h.min() / h) ** 2
    dt = 1.0 / (2.0 * w.sum() + 1.0)
    n = u.shape
    for _ in range(iterations):
        new = u.copy()
        for i in range(n[0]):
            for j in range(n[1]):
                for k in range(n[2]):
                    p = (i, j, k)
                    total = 0.0
                    for ax in range(3):
                        for step in (-1, 1):
                            q = list(p)
                            q[ax] += step
                            if not 0 <= q[ax] < n[ax]:
                                continue
                            q = tuple(q)
                            g = u[q] - u[p]
                            s_lo = min(p[slice_axis], q[slice_axis])
                            kk = kappa * sig[s_lo if ax == slice_axis else p[slice_axis]]
                            total += w[ax] * g * math.exp(-((g / kk) ** 2))
                    new[p] = u[p] + dt * total
        u = new
    return u
