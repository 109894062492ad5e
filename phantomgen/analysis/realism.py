"""Realism analysis of (simulated) mammograms: power-law exponent β and fractal dimension.

The seed paper validates its simulated mammogram with the fractal dimension (FD) of ten
150 × 150 ROIs near the nipple, estimated with the circular average power spectrum method:
the 2-D power spectrum of each ROI (zero padding, radial Hamming window), averaged linearly
over rings of radial frequency, plotted log-log and fitted with a line whose slope is turned
into an FD as described by Tourassi et al. (Phys. Med. Biol. 51:1299, 2006).  This module does
exactly that, vectorized over a stack of ROIs:

1. :func:`select_rois` -- ROIs fully inside the breast, a margin away from the skin line, the
   ones nearest the nipple first (the retroareolar region), non-overlapping where possible;
2. :func:`radial_power_spectrum` -- mean removal, :func:`radial_hamming_window`, zero padding,
   ``|FFT|²`` normalized as a noise power spectrum, ring average with ``np.bincount``;
3. :func:`fit_power_law` -- ``log10 P = log10 K − β log10 f`` by least squares over a band;
4. :func:`fractal_dimension` -- ``FD = (8 − β) / 2``.

:func:`analyze` chains these, :func:`plot_analysis` draws the fitted spectrum and the ROIs, and
:func:`analyze_file` is the ``phantomgen analyze IMAGE`` logic (load, analyze, write
``analysis.json`` and ``analysis.png``).  See ``docs/analysis.md`` for the method and sources.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import atomic_write_json
from phantomgen.core.errors import PhantomgenError


class RealismError(PhantomgenError):
    """An image or region that the realism measures cannot use."""

#: Default fit band, cycles/mm: the mid frequencies dominated by anatomical structure, above the
#: DC / ROI-size region and below the quantum-noise / MTF-dominated high end (docs/analysis.md).
DEFAULT_BAND_CYC_PER_MM = (0.1, 1.0)

#: The anatomical band ends where the ROI-averaged spectrum falls to this multiple of the
#: quantum-noise floor (anatomical power = noise power), as Chen et al. (Med. Phys.
#: 39:1435, 2012) fit β only over "a specific frequency range corresponding to anatomical
#: noise"; noisy low-dose views (DBT projections) otherwise flatten β towards 0.
NOISE_FLOOR_RATIO = 2.0

#: The noise floor is the median ROI-averaged power between these fractions of the Nyquist
#: frequency, where anatomical power has fallen orders of magnitude below the noise.
NOISE_FLOOR_BAND = (0.6, 0.95)

#: The lowest fitted frequency is at least this many fundamentals 1 / (size · pixel) of the ROI:
#: the Hamming window's main lobe smears the lowest rings into DC.
MIN_FUNDAMENTALS = 3.0

_IMAGE_SUFFIXES = (".npy", ".tif", ".tiff", ".png", ".dcm", ".dicom")


# --- window, spectrum, fit --------------------------------------------------------------------


def radial_hamming_window(size: int) -> np.ndarray:
    """Rotationally symmetric Hamming window on a ``size × size`` grid.

    ``w(r) = 0.54 + 0.46 cos(π r / R)`` for ``r ≤ R`` and ``0`` outside, with ``r`` the distance
    in pixels from the grid centre ``((size − 1)/2, (size − 1)/2)`` and ``R = size / 2``: the 1-D
    Hamming window rotated about its centre (the "radial Hamming window" the seed takes from
    Chen et al., Invest. Radiol. 29:624, 1994 and Heine & Velthuizen, Med. Phys. 27:2644, 2000).
    It is 1 at the centre, 0.08 at ``r = R`` (the Hamming pedestal) and 0 in the corners.

    Parameters
    ----------
    size : int
        Side, pixels (≥ 2).

    Returns
    -------
    (size, size) float64
    """
    size = _positive_int(size, "size", minimum=2)
    c = (size - 1) / 2.0
    y, x = np.ogrid[:size, :size]
    r = np.hypot(y - c, x - c)
    big_r = size / 2.0
    return np.where(r <= big_r, 0.54 + 0.46 * np.cos(np.pi * np.minimum(r, big_r) / big_r), 0.0)


def _square_stack(array, name: str):
    """(k, N, N) float64 view of an (N, N) or (k, N, N) input, and whether it was a stack."""
    a = np.asarray(array, dtype=np.float64)
    stack = a.ndim == 3
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1] != a.shape[2]:
        raise RealismError(
            f"{name} must be square, (N, N) or (k, N, N); got shape {np.shape(array)}"
        )
    return a, stack


def radial_average(power2d: np.ndarray, df: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear ring average of 2-D spectra in FFT order (DC at [0, 0]), DC excluded.

    Bin ``k`` (``k = 1 … M/2``) holds the grid points whose radial frequency ``ρ`` rounds to
    ``k · df``; its frequency is the mean ``ρ`` of those points and its value the mean power.
    Points beyond the axial Nyquist frequency (the corners) are left out.

    Parameters
    ----------
    power2d : (M, M) or (k, M, M) float
        Spectra in ``np.fft.fft2`` order (DC at ``[0, 0]``).
    df : float
        Grid spacing of the spectrum, cycles/mm (``1 / (M · pixel_mm)``).

    Returns
    -------
    frequencies : (M // 2,) float64
        Mean radial frequency of each ring, cycles/mm.
    power : (M // 2,) or (k, M // 2) float64
        Ring-averaged power.
    """
    p, stack = _square_stack(power2d, "power2d")
    m = p.shape[1]
    k = np.fft.fftfreq(m) * m  # integer grid frequencies
    rho = np.hypot(k[:, None], k[None, :])
    ring = np.rint(rho).astype(np.int64)
    nb = m // 2
    keep = (ring >= 1) & (ring <= nb)
    idx = ring[keep] - 1
    counts = np.bincount(idx, minlength=nb)
    freq = np.bincount(idx, weights=rho[keep], minlength=nb) / counts * df
    n = p.shape[0]
    flat_idx = (idx[None, :] + nb * np.arange(n)[:, None]).ravel()
    sums = np.bincount(flat_idx, weights=p[:, keep].ravel(), minlength=n * nb).reshape(n, nb)
    power = sums / counts
    return freq, (power if stack else power[0])


def radial_power_spectrum(
    roi: np.ndarray,
    pixel_mm: float,
    pad_to: int | None = None,
    window: bool = True,
    detrend: str = "mean",
) -> tuple[np.ndarray, np.ndarray]:
    """Circularly averaged power spectrum of a square ROI (or a stack of them).

    Steps: remove the mean (the window-weighted mean when windowed, so that the windowed ROI
    has exactly zero DC; ``detrend="plane"`` removes a weighted least-squares plane instead),
    multiply by :func:`radial_hamming_window`, zero-pad to ``pad_to × pad_to``, take
    ``P = |FFT|² · Δx² / Σ w²`` (a noise power spectrum: white noise of variance σ² gives
    ``P = σ² Δx²`` whatever the window), and ring-average it with :func:`radial_average`.

    Parameters
    ----------
    roi : (N, N) or (k, N, N) float
        ROI(s), any intensity unit; must be finite.
    pixel_mm : float
        Pixel pitch, mm.
    pad_to : int, optional
        FFT size ``M ≥ N``; default the next power of two ≥ 2N (256 for N = 128, 512 for 150).
    window : bool
        Apply the radial Hamming window (default True).
    detrend : {"mean", "plane"}

    Returns
    -------
    frequencies : (M // 2,) float64
        Radial frequency of each ring, cycles/mm (DC excluded, up to the axial Nyquist).
    power : (M // 2,) or (k, M // 2) float64
        Ring-averaged power, unit² · mm².
    """
    a, stack = _square_stack(roi, "roi")
    n = a.shape[1]
    if n < 8:
        raise RealismError(f"roi is {n} × {n} pixels; need at least 8 × 8")
    if not np.all(np.isfinite(a)):
        raise RealismError(f"roi has {int(np.count_nonzero(~np.isfinite(a)))} non-finite pixels")
    pixel_mm = _positive_float(pixel_mm, "pixel_mm")
    m = 1 << int(math.ceil(math.log2(2 * n))) if pad_to is None else int(pad_to)
    if m < n:
        raise RealismError(f"pad_to = {m} is smaller than the ROI side {n}")
    w = radial_hamming_window(n) if window else np.ones((n, n))
    a = _detrend(a, w, detrend)
    spec = np.abs(np.fft.fft2(a * w, s=(m, m))) ** 2 * (pixel_mm**2 / np.sum(w**2))
    f, p = radial_average(spec, 1.0 / (m * pixel_mm))
    return f, (p if stack else p[0])


def _detrend(a: np.ndarray, w: np.ndarray, how: str) -> np.ndarray:
    """Remove the w-weighted mean or least-squares plane of each (N, N) slice of ``a``."""
    if how == "mean":
        return a - (np.tensordot(a, w, axes=([1, 2], [0, 1])) / w.sum())[:, None, None]
    if how == "plane":
        n = a.shape[1]
        y, x = np.mgrid[:n, :n].astype(np.float64)
        basis = np.stack([np.ones_like(x), x, y]).reshape(3, -1)  # (3, N²)
        sw = np.sqrt(w.ravel())
        coef, *_ = np.linalg.lstsq((basis * sw).T, (a.reshape(a.shape[0], -1) * sw).T, rcond=None)
        return a - (coef.T @ basis).reshape(a.shape)
    raise RealismError(f"detrend must be 'mean' or 'plane', got {how!r}")


def fit_power_law(
    f: np.ndarray,
    P: np.ndarray,
    f_min: float = DEFAULT_BAND_CYC_PER_MM[0],
    f_max: float = DEFAULT_BAND_CYC_PER_MM[1],
) -> tuple[float, float, float]:
    """Fit ``P(f) = K / f^β`` by linear regression of ``log10 P`` on ``log10 f``.

    Every ring with ``f_min ≤ f ≤ f_max`` and ``P > 0`` counts once (unweighted, as in the
    seed's "linear regression" on the log-log plot).  The default band, 0.1–1 cycles/mm, is the
    mid-frequency range where the mammographic spectrum is a power law (docs/analysis.md).

    Parameters
    ----------
    f : (n,) float
        Frequencies, cycles/mm.
    P : (n,) float
        Power at ``f``.
    f_min, f_max : float
        Fit band, cycles/mm.

    Returns
    -------
    beta : float
        Exponent (minus the log-log slope).
    K : float
        Amplitude, ``P`` units at f = 1 cycle/mm.
    r2 : float
        Coefficient of determination of the log-log fit.
    """
    f = np.asarray(f, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    if f.shape != P.shape or f.ndim != 1:
        raise RealismError(f"f and P must be 1-D of equal length, got {f.shape} and {P.shape}")
    if not (0 < f_min < f_max):
        raise RealismError(f"need 0 < f_min < f_max, got f_min = {f_min}, f_max = {f_max}")
    sel = (f >= f_min) & (f <= f_max) & (P > 0) & np.isfinite(P)
    if np.count_nonzero(sel) < 3:
        raise RealismError(
            f"only {int(np.count_nonzero(sel))} spectrum points with P > 0 lie in the band "
            f"[{f_min:g}, {f_max:g}] cycles/mm (spectrum covers {f.min():.3g}–{f.max():.3g}); "
            "widen the band or check pixel_mm"
        )
    x, y = np.log10(f[sel]), np.log10(P[sel])
    slope, intercept = np.polyfit(x, y, 1)
    resid = y - (slope * x + intercept)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else 1.0
    return float(-slope), float(10.0**intercept), r2


def fractal_dimension(beta):
    """Fractal dimension of an image surface from its power-law exponent: ``FD = (8 − β) / 2``.

    For a fractional Brownian surface ``z(x, y)`` with Hurst exponent ``H`` the 2-D power
    spectrum falls as ``f^−(2H + 2)`` and the surface has ``FD = 3 − H``; eliminating ``H``
    gives ``FD = (8 − β) / 2`` (the convention of Tourassi et al. 2006, used by the seed).  It is
    meaningful for ``2 < β < 4`` (``2 < FD < 3``); outside that range it is returned as is.

    Parameters
    ----------
    beta : float or array

    Returns
    -------
    float or array
    """
    b = np.asarray(beta, dtype=np.float64)
    return (8.0 - b) / 2.0 if b.ndim else float((8.0 - b) / 2.0)


# --- ROIs ---------------------------------------------------------------------------------------


def nipple_position(mask: np.ndarray, chest_wall: str = "left") -> tuple[int, int]:
    """The breast pixel farthest from the chest wall: ``(row, col)``.

    In the CC geometry the chest wall is column 0 and the nipple lies towards increasing
    column (``chest_wall="left"``); ``"right"`` mirrors it.  Of the mask pixels in the extreme
    column, the median row is returned.

    Parameters
    ----------
    mask : (rows, cols) bool
    chest_wall : {"left", "right"}

    Returns
    -------
    (int, int)
    """
    mask = _as_mask(mask)
    cols = np.flatnonzero(mask.any(axis=0))
    if chest_wall == "left":
        c = int(cols[-1])
    elif chest_wall == "right":
        c = int(cols[0])
    else:
        raise RealismError(f"chest_wall must be 'left' or 'right', got {chest_wall!r}")
    rows = np.flatnonzero(mask[:, c])
    return int(rows[(len(rows) - 1) // 2]), c


def select_rois(
    image: np.ndarray,
    breast_mask: np.ndarray,
    nipple_rc: tuple[float, float],
    n: int = 10,
    size: int = 150,
    seed: int = 0,
    margin_px: int | None = None,
    stride: int | None = None,
) -> np.ndarray:
    """``n`` square ROIs inside the breast, nearest the nipple, non-overlapping where possible.

    Candidate top-left corners lie on a grid of pitch ``stride`` (default ``size // 10``) with
    an offset drawn from ``seed``.  A candidate is valid when all its pixels are in the mask
    eroded by ``margin_px`` (distance to the nearest non-breast pixel > margin; the image border
    is not skin, so ROIs may touch the chest-wall edge).  Valid candidates are taken in order
    of the distance of their centre to the nipple, greedily: the next ROI is the nearest
    candidate disjoint from all ROIs picked so far; when none is left, the nearest one that
    overlaps them by at most 1/4 of its area, then 1/2, 3/4, any.  The nearest valid ROIs are
    the retroareolar ones just behind the nipple, since the breast narrows towards it.  If
    fewer than ``n`` candidates exist, fewer ROIs are returned.

    Parameters
    ----------
    image : (rows, cols) array
        Only its shape is used (and checked against the mask).
    breast_mask : (rows, cols) bool
    nipple_rc : (row, col)
        Nipple position, pixels.
    n : int
        Number of ROIs.
    size : int
        ROI side, pixels.
    seed : int
        Seed of the grid offset (same seed, same ROIs).
    margin_px : int, optional
        Distance kept from the skin line, pixels (default ``size // 10``).
    stride : int, optional
        Candidate grid pitch, pixels (default ``max(1, size // 10)``).

    Returns
    -------
    (n, 4) int64
        ``(row0, col0, row1, col1)`` of each ROI, end-exclusive, in the order picked.
    """
    from scipy.ndimage import distance_transform_edt

    shape = np.shape(image)
    if len(shape) != 2:
        raise RealismError(f"image must be 2-D, got shape {shape}")
    mask = _as_mask(breast_mask)
    if mask.shape != shape:
        raise RealismError(f"breast_mask shape {mask.shape} differs from image shape {shape}")
    n = _positive_int(n, "n")
    size = _positive_int(size, "size", minimum=8)
    if size > min(shape):
        raise RealismError(f"ROI size {size} is larger than the image {shape[0]} × {shape[1]}")
    margin = size // 10 if margin_px is None else int(margin_px)
    if margin < 0:
        raise RealismError(f"margin_px must be ≥ 0, got {margin}")
    stride = max(1, size // 10) if stride is None else _positive_int(stride, "stride")
    nr, nc = (float(v) for v in nipple_rc)

    if mask.all():
        inner = mask
    else:  # pad with breast: the image border is not skin (chest wall, cropped breast)
        padded = np.pad(mask, margin + 1, constant_values=True)
        inner = distance_transform_edt(padded)[margin + 1 : -margin - 1, margin + 1 : -margin - 1]
        inner = inner > margin
    sat = np.zeros((shape[0] + 1, shape[1] + 1), dtype=np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(inner, axis=0), axis=1)
    rng = np.random.default_rng(seed)
    off_r, off_c = (int(v) for v in rng.integers(0, stride, size=2))
    r0 = np.arange(off_r, shape[0] - size + 1, stride)
    c0 = np.arange(off_c, shape[1] - size + 1, stride)
    if r0.size == 0:
        r0 = np.array([0])
    if c0.size == 0:
        c0 = np.array([0])
    rr, cc = np.meshgrid(r0, c0, indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    inside = sat[rr + size, cc + size] - sat[rr, cc + size] - sat[rr + size, cc] + sat[rr, cc]
    ok = inside == size * size
    if not ok.any():
        raise RealismError(
            f"no {size} × {size} ROI fits inside the breast mask with a {margin}-pixel margin "
            f"from the skin line (mask has {int(mask.sum())} pixels); use smaller ROIs, a "
            "smaller margin, or check the mask"
        )
    rr, cc = rr[ok], cc[ok]
    half = (size - 1) / 2.0
    dist = np.hypot(rr + half - nr, cc + half - nc)
    order = np.lexsort((cc, rr, dist))  # by distance, ties by position: deterministic
    rr, cc = rr[order], cc[order]

    # Greedy, nearest first, by overlap class: 0 = disjoint from every pick so far, then
    # overlap ≤ 1/4, ≤ 1/2, ≤ 3/4 of an ROI's area, then any.  max_ov is updated per pick.
    max_ov = np.zeros(rr.size)
    picked: list[int] = []
    for _ in range(min(n, rr.size)):
        level = np.ceil(max_ov * 4.0 - 1e-9)
        level[picked] = np.inf
        i = int(np.argmin(level))  # lowest class, and within it the nearest (sorted order)
        picked.append(i)
        ov_r = np.clip(size - np.abs(rr - rr[i]), 0, None)
        ov_c = np.clip(size - np.abs(cc - cc[i]), 0, None)
        max_ov = np.maximum(max_ov, ov_r * ov_c / float(size * size))
    sel = np.asarray(picked, dtype=np.int64)
    return np.stack([rr[sel], cc[sel], rr[sel] + size, cc[sel] + size], axis=1).astype(np.int64)


def breast_mask_from_image(image: np.ndarray, chest_wall: str = "left") -> np.ndarray:
    """A breast mask for an image with no path lengths at hand: Otsu's threshold.

    Of the two Otsu classes the breast is the one at the middle of the chest-wall edge; holes
    are filled and only the connected component touching that point is kept.  With path
    lengths at hand, pass ``L > 0`` to :func:`analyze` instead.

    Parameters
    ----------
    image : (rows, cols) float
    chest_wall : {"left", "right"}

    Returns
    -------
    (rows, cols) bool
    """
    from scipy import ndimage
    from skimage.filters import threshold_otsu

    img = _as_image(image)
    if np.ptp(img) == 0:
        return np.ones(img.shape, dtype=bool)
    hi = img > threshold_otsu(img)
    if chest_wall not in ("left", "right"):
        raise RealismError(f"chest_wall must be 'left' or 'right', got {chest_wall!r}")
    seed_rc = (img.shape[0] // 2, 0 if chest_wall == "left" else img.shape[1] - 1)
    cls = hi if hi[seed_rc] else ~hi
    labels, _ = ndimage.label(ndimage.binary_fill_holes(cls))
    return labels == labels[seed_rc]


def noise_limited_f_max(
    f: np.ndarray,
    P: np.ndarray,
    pixel_mm: float,
    f_min: float,
    ratio: float = NOISE_FLOOR_RATIO,
) -> tuple[float, float]:
    """Upper edge of the anatomical band: where ``P`` falls to ``ratio`` × the noise floor.

    The floor is the median of ``P`` over :data:`NOISE_FLOOR_BAND` of the Nyquist frequency
    (quantum noise is close to white there; anatomy, falling as ``f^-3``, is negligible).  The
    edge is the first ring above ``f_min`` with ``P < ratio · floor``, or the Nyquist
    frequency if ``P`` never gets there.

    Parameters
    ----------
    f : (m,) float
        Ring frequencies, cycles/mm, increasing.
    P : (m,) float
        ROI-averaged power.
    pixel_mm : float
    f_min : float
        Lower edge of the fit band, cycles/mm.
    ratio : float
        ``> 1``.

    Returns
    -------
    f_edge : float
        cycles/mm.
    floor : float
        The noise floor, ``P`` units.
    """
    if not ratio > 1.0:
        raise RealismError(f"noise floor ratio must be > 1, got {ratio}")
    f = np.asarray(f, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    nyquist = 0.5 / pixel_mm
    top = (f >= NOISE_FLOOR_BAND[0] * nyquist) & (f <= NOISE_FLOOR_BAND[1] * nyquist)
    if not top.any():
        raise RealismError("the spectrum has no rings near the Nyquist frequency to estimate noise")
    floor = float(np.median(P[top]))
    below = np.nonzero((f > f_min) & (P < ratio * floor))[0]
    return (float(f[below[0]]) if below.size else nyquist), floor


# --- the whole analysis -------------------------------------------------------------------------


@dataclass(frozen=True)
class AnalysisResult:
    """Power-law / fractal analysis of one image.

    Attributes
    ----------
    beta, beta_std : float
        Mean and standard deviation (ddof = 1; 0 for one ROI) of the per-ROI exponents.
    fd, fd_std : float
        Same for ``FD = (8 − β) / 2``.
    roi_beta, roi_fd, roi_r2 : (n,) float64
        Per-ROI exponent, fractal dimension and log-log R².
    roi_boxes : (n, 4) int64
        ``(row0, col0, row1, col1)``, end-exclusive.
    frequencies : (m,) float64
        Ring frequencies, cycles/mm.
    power : (m,) float64
        ROI-averaged spectrum, unit² · mm².
    fit_band : (float, float)
        Band actually fitted, cycles/mm.
    noise_floor : float or None
        Quantum-noise floor of the ROI-averaged spectrum (``None`` when the band was not
        noise-limited), ``power`` units.
    beta_mean_spectrum, K_mean_spectrum, r2_mean_spectrum : float
        Fit of the ROI-averaged spectrum (the line drawn by :func:`plot_analysis`).
    pixel_mm : float
    roi_size : int
    nipple_rc : (int, int)
    """

    beta: float
    beta_std: float
    fd: float
    fd_std: float
    roi_beta: np.ndarray
    roi_fd: np.ndarray
    roi_r2: np.ndarray
    roi_boxes: np.ndarray
    frequencies: np.ndarray
    power: np.ndarray
    fit_band: tuple[float, float]
    noise_floor: float | None
    beta_mean_spectrum: float
    K_mean_spectrum: float
    r2_mean_spectrum: float
    pixel_mm: float
    roi_size: int
    nipple_rc: tuple[int, int]
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-able summary (arrays as lists)."""
        return {
            "beta": self.beta,
            "beta_std": self.beta_std,
            "fd": self.fd,
            "fd_std": self.fd_std,
            "n_rois": int(len(self.roi_beta)),
            "roi_size_px": self.roi_size,
            "pixel_mm": self.pixel_mm,
            "fit_band_cyc_per_mm": list(self.fit_band),
            "noise_floor": self.noise_floor,
            "beta_mean_spectrum": self.beta_mean_spectrum,
            "K_mean_spectrum": self.K_mean_spectrum,
            "r2_mean_spectrum": self.r2_mean_spectrum,
            "nipple_rc": list(self.nipple_rc),
            "rois": [
                {
                    "box_r0_c0_r1_c1": [int(v) for v in b],
                    "beta": float(be),
                    "fd": float(fd),
                    "r2": float(r2),
                }
                for b, be, fd, r2 in zip(
                    self.roi_boxes, self.roi_beta, self.roi_fd, self.roi_r2, strict=True
                )
            ],
            "spectrum": {
                "frequency_cyc_per_mm": self.frequencies.tolist(),
                "power": self.power.tolist(),
            },
            "settings": dict(self.settings),
        }


def analyze(
    image: np.ndarray,
    pixel_mm: float,
    breast_mask: np.ndarray | None = None,
    *,
    nipple_rc: tuple[float, float] | None = None,
    n_rois: int = 10,
    roi_size: int = 150,
    margin_mm: float = 10.0,
    f_min: float = DEFAULT_BAND_CYC_PER_MM[0],
    f_max: float = DEFAULT_BAND_CYC_PER_MM[1],
    noise_limited: bool = True,
    pad_to: int | None = None,
    window: bool = True,
    detrend: str = "mean",
    chest_wall: str = "left",
    seed: int = 0,
) -> AnalysisResult:
    """β and FD of an image from ROIs near the nipple (the seed's validation).

    Parameters
    ----------
    image : (rows, cols) float
        Mammogram (any monotonic intensity; log-transformed or not), finite everywhere.
    pixel_mm : float
        Pixel pitch, mm.
    breast_mask : (rows, cols) bool, optional
        Breast pixels (e.g. path length > 0); default :func:`breast_mask_from_image`.
    nipple_rc : (row, col), optional
        Default :func:`nipple_position` of the mask.
    n_rois, roi_size : int
        Ten 150 × 150 ROIs as in the seed.
    margin_mm : float
        Distance kept from the skin line, mm.  The default, 10 mm, keeps the ROIs off the
        projected skin band: a skin layer ``s`` thick on a surface of radius ``R`` is seen
        tangentially over ``≈ sqrt(2 R s)`` (≈ 9 mm for s = 1.5 mm, R = 25 mm at 50 mm
        compression), and that bright band's sharp inner edge would add ``f^-3`` edge power
        unrelated to the parenchyma (docs/analysis.md).
    f_min, f_max : float
        Fit band, cycles/mm; ``f_min`` is raised to ``MIN_FUNDAMENTALS / (roi_size · pixel_mm)``
        and ``f_max`` lowered to the Nyquist frequency where needed (``fit_band`` reports the
        band used).
    noise_limited : bool
        Also lower ``f_max`` to where the ROI-averaged spectrum falls to
        :data:`NOISE_FLOOR_RATIO` × its quantum-noise floor (:func:`noise_limited_f_max`), so
        the fit covers the anatomical band only; at least a factor 2 in frequency must remain.
    pad_to, window, detrend
        See :func:`radial_power_spectrum`.
    chest_wall : {"left", "right"}
    seed : int
        See :func:`select_rois`.

    Returns
    -------
    AnalysisResult
    """
    img = _as_image(image)
    pixel_mm = _positive_float(pixel_mm, "pixel_mm")
    roi_size = _positive_int(roi_size, "roi_size", minimum=8)
    if roi_size > min(img.shape):
        raise RealismError(f"ROI size {roi_size} is larger than the image {img.shape}")
    mask = breast_mask_from_image(img, chest_wall) if breast_mask is None else _as_mask(breast_mask)
    if mask.shape != img.shape:
        raise RealismError(f"breast_mask shape {mask.shape} differs from image shape {img.shape}")
    if nipple_rc is None:
        nipple_rc = nipple_position(mask, chest_wall)
    boxes = select_rois(
        img,
        mask,
        nipple_rc,
        n=n_rois,
        size=roi_size,
        seed=seed,
        margin_px=int(round(margin_mm / pixel_mm)),
    )
    rows = boxes[:, 0, None] + np.arange(roi_size)  # (n, size)
    cols = boxes[:, 1, None] + np.arange(roi_size)
    stack = img[rows[:, :, None], cols[:, None, :]]  # (n, size, size)
    f, p = radial_power_spectrum(stack, pixel_mm, pad_to=pad_to, window=window, detrend=detrend)

    lo = max(float(f_min), MIN_FUNDAMENTALS / (roi_size * pixel_mm))
    hi = min(float(f_max), 0.5 / pixel_mm)
    if not lo < hi:
        raise RealismError(
            f"empty fit band: [{f_min:g}, {f_max:g}] cycles/mm limited to [{lo:.3g}, {hi:.3g}] "
            f"by the ROI ({roi_size} px × {pixel_mm:g} mm) and the Nyquist frequency"
        )
    mean_p = p.mean(axis=0)
    floor = None
    if noise_limited:
        edge, floor = noise_limited_f_max(f, mean_p, pixel_mm, lo)
        if edge < 2.0 * lo:
            raise RealismError(
                f"the image is noise-dominated: its spectrum reaches {NOISE_FLOOR_RATIO:g} × the "
                f"noise floor at {edge:.3g} cycles/mm, less than twice the lowest fitted "
                f"frequency {lo:.3g}; use larger ROIs, a higher dose, or noise_limited=False"
            )
        hi = min(hi, edge)
    fits = np.array([fit_power_law(f, pi, lo, hi) for pi in p])  # (n, 3): β, K, r²
    b_m, k_m, r2_m = fit_power_law(f, mean_p, lo, hi)
    roi_beta = fits[:, 0]
    roi_fd = fractal_dimension(roi_beta)
    ddof = 1 if len(roi_beta) > 1 else 0
    return AnalysisResult(
        beta=float(roi_beta.mean()),
        beta_std=float(roi_beta.std(ddof=ddof)),
        fd=float(roi_fd.mean()),
        fd_std=float(roi_fd.std(ddof=ddof)),
        roi_beta=_frozen(roi_beta),
        roi_fd=_frozen(roi_fd),
        roi_r2=_frozen(fits[:, 2]),
        roi_boxes=_frozen(boxes),
        frequencies=_frozen(f),
        power=_frozen(mean_p),
        fit_band=(lo, hi),
        noise_floor=floor,
        beta_mean_spectrum=b_m,
        K_mean_spectrum=k_m,
        r2_mean_spectrum=r2_m,
        pixel_mm=pixel_mm,
        roi_size=roi_size,
        nipple_rc=(int(round(nipple_rc[0])), int(round(nipple_rc[1]))),
        settings={
            "n_rois": int(n_rois),
            "margin_mm": float(margin_mm),
            "f_min": float(f_min),
            "f_max": float(f_max),
            "noise_limited": bool(noise_limited),
            "pad_to": pad_to,
            "window": bool(window),
            "detrend": detrend,
            "chest_wall": chest_wall,
            "seed": int(seed),
            "mask": "given" if breast_mask is not None else "otsu",
        },
    )


def plot_analysis(result: AnalysisResult, path, image: np.ndarray | None = None) -> Path:
    """Log-log ROI-averaged spectrum with the fitted line (and the image with its ROIs).

    Parameters
    ----------
    result : AnalysisResult
    path : str or Path
        Output figure (any format matplotlib writes, e.g. ``.png``).
    image : (rows, cols) float, optional
        When given, a second panel shows it with the ROI boxes and the nipple.

    Returns
    -------
    Path
    """
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.patches import Rectangle
    except ImportError as exc:  # pragma: no cover - matplotlib is a docs extra
        raise ImportError("plot_analysis needs matplotlib: pip install 'phantomgen[docs]'") from exc

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ncol = 2 if image is not None else 1
    fig, axes = plt.subplots(1, ncol, figsize=(5.2 * ncol, 4.4), squeeze=False)
    ax = axes[0, 0]
    f, p = result.frequencies, result.power
    ax.loglog(f, p, ".", ms=3, color="0.55", label="ROI-averaged spectrum")
    lo, hi = result.fit_band
    band = (f >= lo) & (f <= hi)
    ax.loglog(f[band], p[band], ".", ms=3, color="C0", label="fitted band")
    ff = np.array([lo, hi])
    ax.loglog(
        ff,
        result.K_mean_spectrum * ff ** (-result.beta_mean_spectrum),
        "-",
        color="C3",
        lw=1.5,
        label=f"fit β = {result.beta_mean_spectrum:.2f}",
    )
    ax.axvspan(lo, hi, color="C0", alpha=0.07)
    ax.set(
        xlabel="radial frequency (cycles/mm)",
        ylabel="power (unit² mm²)",
        title=f"β = {result.beta:.2f} ± {result.beta_std:.2f}, "
        f"FD = {result.fd:.3f} ± {result.fd_std:.3f} ({len(result.roi_beta)} ROIs)",
    )
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8, loc="lower left")
    if image is not None:
        ax = axes[0, 1]
        img = np.asarray(image, dtype=np.float64)
        ext = (0, img.shape[1] * result.pixel_mm, img.shape[0] * result.pixel_mm, 0)
        ax.imshow(img, cmap="gray", extent=ext)
        px = result.pixel_mm
        for i, (r0, c0, r1, c1) in enumerate(result.roi_boxes):
            ax.add_patch(
                Rectangle(
                    (c0 * px, r0 * px), (c1 - c0) * px, (r1 - r0) * px, fill=False, ec="C1", lw=0.9
                )
            )
            ax.text(c0 * px + 1, r0 * px + 1, str(i), color="C1", fontsize=6, va="top")
        ax.plot(result.nipple_rc[1] * px, result.nipple_rc[0] * px, "x", color="C3", ms=7)
        ax.set(xlabel="mm", ylabel="mm", title="ROIs (× nipple)")
        ax.title.set_fontsize(9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- files ------------------------------------------------------------------------------------


def load_image(path) -> tuple[np.ndarray, float | None]:
    """Read a 2-D image and, where the file has one, its pixel pitch.

    ``.npy`` (any numeric 2-D array), ``.tif``/``.tiff``/``.png`` through Pillow (8/16-bit or
    float grey; RGB is converted to grey), ``.dcm``/``.dicom`` through pydicom (optional: an
    ``ImportError`` naming it is raised on use).  DICOM pitch comes from ``PixelSpacing``, else
    ``ImagerPixelSpacing``; DICOM rescale slope/intercept are applied.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    image : (rows, cols) float64
    pixel_mm : float or None
        Pitch (mean of row and column spacing when they differ) or None if unknown.
    """
    path = Path(path)
    if not path.is_file():
        raise RealismError(f"no such image file: {path}")
    suffix = path.suffix.lower()
    try:
        img, pixel_mm = _read_image(path, suffix)
    except RealismError:
        raise
    except ImportError:
        raise
    except Exception as exc:  # numpy, Pillow and pydicom raise many types for a bad file
        raise RealismError(
            f"{path}: cannot read it as a {suffix or 'suffix-less'} image "
            f"({type(exc).__name__}: {exc}); is the file complete and in that format?"
        ) from exc
    img = np.asarray(img)
    if img.ndim == 3 and 1 in img.shape:
        img = img.squeeze()
    if img.ndim != 2:
        raise RealismError(f"{path.name}: expected a 2-D image, got shape {img.shape}")
    if not np.issubdtype(img.dtype, np.number) or np.issubdtype(img.dtype, np.complexfloating):
        raise RealismError(f"{path.name}: pixel type {img.dtype} is not real numeric")
    return img.astype(np.float64), pixel_mm


def _read_image(path: Path, suffix: str) -> tuple[np.ndarray, float | None]:
    pixel_mm = None
    if suffix == ".npy":
        img = np.load(path, allow_pickle=False)
    elif suffix in (".tif", ".tiff", ".png"):
        from PIL import Image

        with Image.open(path) as im:
            if im.mode in ("RGB", "RGBA", "P", "LA", "CMYK"):
                im = im.convert("L")
            img = np.asarray(im)
    elif suffix in (".dcm", ".dicom"):
        try:
            import pydicom
        except ImportError as exc:
            raise ImportError(
                f"reading DICOM ({path.name}) needs the optional pydicom: pip install pydicom"
            ) from exc
        ds = pydicom.dcmread(path)
        img = ds.pixel_array.astype(np.float64)
        img = img * float(getattr(ds, "RescaleSlope", 1.0)) + float(
            getattr(ds, "RescaleIntercept", 0.0)
        )
        spacing = getattr(ds, "PixelSpacing", None) or getattr(ds, "ImagerPixelSpacing", None)
        if spacing is not None:
            pixel_mm = float(np.mean([float(s) for s in spacing]))
    else:
        raise RealismError(
            f"unsupported image type {suffix!r} for {path.name}; use one of "
            + ", ".join(_IMAGE_SUFFIXES)
        )
    return img, pixel_mm


def analyze_file(path, pixel_mm: float | None = None, out_dir=None, **kwargs) -> dict:
    """``phantomgen analyze IMAGE``: load, :func:`analyze`, write results.

    Parameters
    ----------
    path : str or Path
        Image file (see :func:`load_image`).
    pixel_mm : float, optional
        Pixel pitch, mm; overrides the file's (required when the file has none).
    out_dir : str or Path, optional
        Where ``analysis.json`` and ``analysis.png`` go (nothing is written without it).
    **kwargs
        Passed to :func:`analyze` (``n_rois``, ``roi_size``, ``f_min``, ``f_max`` ...).

    Returns
    -------
    dict
        JSON-able :meth:`AnalysisResult.to_dict` plus ``"image"``, ``"pixel_mm_source"`` and,
        when written, ``"outputs"``.
    """
    img, file_mm = load_image(path)
    if pixel_mm is not None:
        mm, source = _positive_float(pixel_mm, "pixel_mm (--pixel-mm)"), "argument"
    elif file_mm is not None:
        mm, source = file_mm, "file"
    else:
        raise RealismError(
            f"{Path(path).name} carries no pixel spacing; give it with --pixel-mm (e.g. 0.085)"
        )
    lo, hi = PIXEL_MM_RANGE
    if not lo <= mm <= hi:
        raise RealismError(
            f"pixel pitch {mm:g} mm ({'--pixel-mm' if source == 'argument' else 'from the file'})"
            f" is outside {lo:g}-{hi:g} mm (mammography detectors: 0.05-0.2 mm); is it in mm?"
        )
    res = analyze(img, mm, **kwargs)
    doc = {"image": str(path), "pixel_mm_source": source, **res.to_dict()}
    if out_dir is not None:
        from phantomgen.core.atomic import atomic_folder

        out = Path(out_dir)
        doc["outputs"] = {"json": str(out / "analysis.json"), "png": str(out / "analysis.png")}
        with atomic_folder(out) as tmp:  # the figure and its record land together
            plot_analysis(res, tmp / "analysis.png", image=img)
            atomic_write_json(tmp / "analysis.json", doc)
    return doc


# --- synthetic textures -----------------------------------------------------------------------


def power_law_texture(
    shape: tuple[int, int], beta: float, pixel_mm: float = 0.1, seed: int = 0
) -> np.ndarray:
    """Isotropic Gaussian texture with power spectrum ``∝ f^−β`` (Burgess-style filtered noise).

    White Gaussian noise is filtered in the Fourier domain by ``f^(−β/2)`` (DC set to 0) and
    normalized to unit standard deviation.  The field is periodic; cut ROIs from a larger field
    to get non-periodic ones like a real image.

    Parameters
    ----------
    shape : (rows, cols)
    beta : float
        Exponent (0 = white noise).
    pixel_mm : float
        Pitch, mm (only the scale of f; β does not depend on it).
    seed : int

    Returns
    -------
    (rows, cols) float64
    """
    rows, cols = (_positive_int(s, "shape") for s in shape)
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(rows, d=pixel_mm)[:, None]
    fx = np.fft.rfftfreq(cols, d=pixel_mm)[None, :]
    f = np.hypot(fy, fx)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2.0)
    amp[0, 0] = 0.0
    noise = np.fft.rfft2(rng.standard_normal((rows, cols)))
    tex = np.fft.irfft2(noise * amp, s=(rows, cols))
    return tex / tex.std()


# --- helpers ----------------------------------------------------------------------------------


def _frozen(a) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


def _positive_int(v, name: str, minimum: int = 1) -> int:
    try:
        iv = int(v)
    except (TypeError, ValueError):
        raise RealismError(f"{name} must be an integer, got {v!r}") from None
    if iv != v or iv < minimum:
        raise RealismError(f"{name} must be an integer ≥ {minimum}, got {v!r}")
    return iv


#: Pixel pitches (mm) analyze_file accepts: a whole image binned to 2 mm still holds ROIs.
PIXEL_MM_RANGE = (0.005, 2.0)


def _positive_float(v, name: str) -> float:
    try:
        fv = float(v)
    except (TypeError, ValueError):
        raise RealismError(f"{name} must be a number, got {v!r}") from None
    if not (math.isfinite(fv) and fv > 0):
        raise RealismError(f"{name} must be finite and > 0, got {v!r}")
    return fv


def _as_image(image) -> np.ndarray:
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise RealismError(f"image must be 2-D, got shape {img.shape}")
    bad = ~np.isfinite(img)
    if bad.any():
        raise RealismError(f"image has {int(bad.sum())} non-finite pixels (NaN or inf)")
    if img.size and img.min() == img.max():
        raise RealismError(
            f"image is constant (every pixel {img.flat[0]:g}): it has no texture to analyze"
        )
    return img


def _as_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 2:
        raise RealismError(f"breast_mask must be 2-D, got shape {m.shape}")
    m = m.astype(bool)
    if not m.any():
        raise RealismError("breast_mask is empty: no breast pixels")
    return m
