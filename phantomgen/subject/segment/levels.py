"""Tissue levels from the CT's histogram: air, adipose, glandular, skin and the noise (ours).

The segmentation must work on any affine intensity scale -- HU (air -1000), HU + 1000,
the HU + 10000 of :mod:`phantomgen.subject.ctsim`, linear attenuation in cm⁻¹ (air 0,
water ~0.2), a DICOM file's stored values before its RescaleSlope / RescaleIntercept.
:func:`estimate_levels` reads the levels from the histogram of the volume alone, so every
later step can express its intensities in them (the breast pre-threshold) or in their
unit (histogram bins, noise floors) instead of in absolute CT numbers.

Method (deterministic: a fixed stride subsample, no random initialisation):

1. **Sample**: every ``k``-th voxel along each axis (``k`` the smallest stride leaving at
   most ``max_samples``); values equal to the sample's minimum or maximum that hold more
   than 0.2 % of it are dropped (a reconstruction's constant padding outside the field of
   view, clipping) when they lie apart from the rest (a gap of more than 5 % of the
   rest's range between the spike and the rest's 0.1 % quantile, so a few noise outliers
   between them do not hide it; a noise-free air at the minimum is kept).
2. **Air–tissue split**: Otsu's threshold of the sample (the air and tissue classes are
   large and far apart on every scale), refined to the **valley** -- the lowest point of
   the smoothed histogram between the air peak (the highest bin below the split) and
   the first tissue peak above it (the lowest local maximum holding 20 % of the highest
   bin there; not the highest, which in a dense breast is the gland's).  With no valley
   (its height more than half of the lower peak) the Otsu threshold stays (flag
   ``split_fallback``); with no two peaks at all (a histogram without an air and a
   tissue mode) it is an error.
3. **Air** level: the air peak, refined by a parabola through the peak bin and its
   neighbours; **noise** σ: the spread of the air values *below* the air peak
   (half-normal: ``median(air − x) / 0.6745``; above the peak the air is mixed with
   partial-volume voxels), so cupping and anatomy do not enter it.
4. **Tissue** histogram: the values above the split, bins of σ/4 (at least 1/4000 of the
   tissue range), smoothed by a Gaussian of σ/2; a *mode* is a bin that is the maximum
   within ±σ and holds at least 20 % of the highest bin.  **Adipose** is the lowest mode
   (in a dense breast the gland's mode may be the higher one; the partial-volume ramp
   from the air is monotone and forms none); with no mode at all (flag
   ``adipose_fallback``) the median of the tissue values.
5. **Glandular**: the next mode above adipose at least 2σ away holding at least 5 % of
   the highest bin; else (flag ``glandular_fallback``) the 99th percentile of the tissue
   values.  **Skin**: a further mode above the glandular one, else (flag
   ``skin_fallback``) the 99.9th percentile.  On a cupped raw CT these two are rough
   (the cupping spreads adipose over the gland's range); the classifier's glandular
   level is measured again after the scatter correction, and the skin is found by its
   texture, not its level -- both are recorded, not used, by the pipeline.

Derived: ``unit = (adipose − air) / AIR_ADIPOSE_HU``, the size of one "HU-equivalent"
(one CT number on the simulator's scale, where adipose is 858 above air), in which the
steps express their histogram bins and noise floors; the breast ``prethreshold`` is
``air − 0.5 (adipose − air)`` (the seed's 8000 removed only values below air; this does
the same on every scale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from phantomgen.subject.segment.params import SegmentationError

#: Adipose above air on the simulator's scale (9858 − 9000, ICRU-44 at 48 keV, -142 HU): the
#: number of "HU-equivalent" units between the two levels, so that ``unit`` is one CT number
#: on that scale.
AIR_ADIPOSE_HU: float = 858.0


@dataclass(frozen=True)
class TissueLevels:
    """Levels of one CT volume, in its own intensity units.

    Attributes
    ----------
    air, adipose, glandular, skin : float
        The levels (see the module docstring for how each is found).
    noise_sigma : float
        Noise standard deviation (the lower spread of the air peak).
    split : float
        The air–tissue split (the histogram's valley, or Otsu's threshold).
    prethreshold : float
        ``air − 0.5 (adipose − air)``: values below it are no breast.
    unit : float
        One HU-equivalent, ``(adipose − air) / AIR_ADIPOSE_HU``.
    methods : dict
        How each of ``split``, ``air``, ``noise_sigma``, ``adipose``, ``glandular``,
        ``skin`` was found.
    confidence : dict
        ``valley_ratio`` (valley height over the lower of the two peaks; 0 is a clean
        gap), ``separation_sigma`` (``(adipose − air) / noise_sigma``), ``samples``,
        ``dropped_padding`` (voxels of the sample dropped as padding / clipping).
    fallbacks : tuple of str
        The names of the flags set: ``split_fallback``, ``adipose_fallback``,
        ``glandular_fallback``, ``skin_fallback``, ``noise_fallback``.
    """

    air: float
    adipose: float
    glandular: float
    skin: float
    noise_sigma: float
    split: float
    prethreshold: float
    unit: float
    methods: dict = field(default_factory=dict)
    confidence: dict = field(default_factory=dict)
    fallbacks: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        """Plain values for ``segmentation.json`` (the ``levels`` block)."""
        return {
            "air": self.air,
            "adipose": self.adipose,
            "glandular": self.glandular,
            "skin": self.skin,
            "noise_sigma": self.noise_sigma,
            "split": self.split,
            "prethreshold": self.prethreshold,
            "unit": self.unit,
            "methods": dict(self.methods),
            "confidence": dict(self.confidence),
            "fallbacks": list(self.fallbacks),
        }


def check_volume(values) -> np.ndarray:
    """``values`` as an array, or a :class:`SegmentationError` naming what is wrong.

    Refused: not 3-D, non-finite voxels (NaN, inf), a constant volume.
    """
    v = np.asarray(values)
    if v.ndim != 3:
        raise SegmentationError(
            f"the CT is {v.ndim}-D (shape {v.shape}); the segmentation needs a 3-D volume, "
            "a stack of slices: pass the whole series (a DICOM folder, NRRD, NIfTI or MHA "
            "volume), not one slice"
        )
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise SegmentationError(f"the CT's values are {v.dtype}, not real numbers")
    if np.issubdtype(v.dtype, np.floating) and not math.isfinite(
        float(np.sum(v, dtype=np.float64))
    ):
        bad = int(v.size - np.count_nonzero(np.isfinite(v)))
        raise SegmentationError(
            f"the CT has {bad} non-finite voxel(s) (NaN or inf); replace them (e.g. by the "
            "air value) or re-export the volume without them"
        )
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= 0:
        raise SegmentationError(
            f"the CT volume is constant (all {lo:g}); nothing to segment: check that the "
            "file is a breast CT"
        )
    return v


def _sample(v: np.ndarray, max_samples: int) -> np.ndarray:
    """Every ``k``-th voxel along each axis, float64, at most about ``max_samples``."""
    k = max(1, math.ceil((v.size / max(1, max_samples)) ** (1.0 / 3.0)))
    return np.asarray(v[::k, ::k, ::k], dtype=np.float64).ravel()


def _otsu_hist(h: np.ndarray, centres: np.ndarray) -> float:
    """Otsu's threshold of a histogram: the centre of the maximising plateau (bin edge)."""
    w = h.astype(np.float64)
    w0 = np.cumsum(w)[:-1]
    w1 = w.sum() - w0
    cw = np.cumsum(w * centres)[:-1]
    m0 = cw / np.maximum(w0, 1e-300)
    m1 = ((w * centres).sum() - cw) / np.maximum(w1, 1e-300)
    between = w0 * w1 * (m0 - m1) ** 2
    best = np.flatnonzero(between >= between.max() * (1 - 1e-9))
    return 0.5 * (best[0] + best[-1]) + 1.0  # bin edges: between bins i and i + 1 is i + 1


def _parabola(h: np.ndarray, i: int) -> float:
    """Sub-bin position of the peak at bin ``i`` (parabola through ``i − 1, i, i + 1``)."""
    if 0 < i < h.size - 1:
        a, b, c = h[i - 1], h[i], h[i + 1]
        den = a - 2 * b + c
        if den < 0:
            return i + 0.5 * (a - c) / den
    return float(i)


def _modes(h: np.ndarray, half_window: int, frac: float) -> np.ndarray:
    """Bins that are the maximum within ``± half_window`` bins and hold ``frac`` of the top."""
    size = 2 * max(1, int(half_window)) + 1
    mx = ndimage.maximum_filter1d(h, size=size, mode="constant", cval=0.0)
    pk = (h >= mx) & (h > 0) & (h >= frac * h.max())
    # a plateau counts once: its first bin
    pk[1:] &= ~pk[:-1] | (h[1:] != h[:-1])
    return np.flatnonzero(pk)


def estimate_levels(values, *, max_samples: int = 2_000_000, nbins: int = 1024) -> TissueLevels:
    """Air, adipose, glandular and skin levels and the noise of a CT, from its histogram.

    Any affine intensity scale (see the module docstring for the method); vectorised
    and deterministic (a fixed-stride subsample).

    Parameters
    ----------
    values : (n0, n1, n2) real array
        The CT; not modified.
    max_samples : int
        At most about this many voxels are read (a stride along every axis).
    nbins : int
        Bins of the whole-range histogram (the air–tissue split).

    Returns
    -------
    TissueLevels

    Raises
    ------
    SegmentationError
        Not 3-D, non-finite or constant values (:func:`check_volume`), or a histogram
        with no separate air and tissue peaks (no breast in air).
    """
    v = check_volume(values)
    x = _sample(v, max_samples)
    n_all = x.size
    fallbacks: list[str] = []
    methods: dict = {}
    # 1. constant padding / clipping at the ends of the range
    dropped = 0
    for end in (x.min(), x.max()):
        same = x == end
        cnt = int(np.count_nonzero(same))
        if cnt <= 0.002 * n_all or cnt >= x.size - 100:
            continue
        rest = x[~same]
        r_lo, r_hi = np.quantile(rest, [1e-3, 1 - 1e-3])
        # the gap to the rest's robust end, not to its extreme voxel: a few noise outliers
        # of the air between the padding and the air peak must not hide the padding
        gap = float(r_lo - end) if end < r_lo else float(end - r_hi)
        if r_hi > r_lo and gap > 0.05 * float(r_hi - r_lo):  # a spike apart: padding
            x = rest
            dropped += cnt
    if x.size < 100 or float(np.ptp(x)) <= 0:
        raise SegmentationError(
            "the CT holds almost nothing but its padding value: no breast in air to segment "
            "(check the file and that it is a breast CT)"
        )
    # 2. the air–tissue split
    lo, hi = np.quantile(x, [1e-4, 1 - 1e-4])
    if not hi > lo:
        lo, hi = float(x.min()), float(x.max())
    width = (hi - lo) / nbins
    h = np.bincount(
        np.clip(((x - lo) / width).astype(np.int64), 0, nbins - 1), minlength=nbins
    ).astype(np.float64)
    hs = ndimage.gaussian_filter1d(h, 2.0, mode="constant")
    t_bin = _otsu_hist(h, np.arange(nbins) + 0.5)
    cut = int(math.floor(t_bin)) - 1  # bins 0..cut below the split
    below, above = hs[: cut + 1], hs[cut + 1 :]
    if below.size == 0 or above.size == 0 or below.max() <= 0 or above.max() <= 0:
        raise _no_contrast(x)
    i_air = int(np.argmax(below))
    # the first tissue peak above the split (holding 20 % of the highest): the valley lies
    # between air and the lowest tissue, not in a gap between two tissues
    i_tis = cut + 1 + int(_modes(above, 2, 0.2)[0])
    seg = hs[i_air : i_tis + 1]
    i_val = i_air + int(np.argmin(seg))
    ratio = float(hs[i_val] / min(hs[i_air], hs[i_tis]))
    if ratio > 0.8 or i_val in (i_air, i_tis):
        raise _no_contrast(x)
    if ratio <= 0.5:
        split = lo + (i_val + 0.5) * width
        methods["split"] = "valley of the smoothed histogram between the air and tissue peaks"
    else:
        split = lo + t_bin * width
        methods["split"] = "Otsu (no clear valley between the air and tissue peaks)"
        fallbacks.append("split_fallback")
    # 3. air and the noise
    air = lo + (_parabola(hs, i_air) + 0.5) * width
    lower = x[(x < air) & (x >= lo)]
    if lower.size >= 50:
        sigma = float(np.median(air - lower)) / 0.6745
        methods["noise_sigma"] = "spread below the air peak (half-normal median)"
    else:
        sigma = 0.0
    methods["air"] = "peak of the histogram below the split"
    t = x[x > split]
    if not sigma > 0:
        # noise-free or one-sided air: a small fraction of the tissue range
        sigma = float(np.quantile(t, 0.99) - split) / 200.0
        methods["noise_sigma"] = "no spread below the air peak: 1/200 of the tissue range"
        fallbacks.append("noise_fallback")
    # 4. tissue modes
    t_hi = float(np.quantile(t, 0.999))
    t_lo = float(split)
    bw = max(sigma / 4.0, (t_hi - t_lo) / 4000.0, np.finfo(float).tiny)
    nb_t = max(3, int(math.ceil((t_hi - t_lo) / bw)) + 1)
    ht = np.bincount(
        np.clip(((t - t_lo) / bw).astype(np.int64), 0, nb_t - 1), minlength=nb_t
    ).astype(np.float64)
    ht[-1] = 0.0  # the clipped top
    hts = ndimage.gaussian_filter1d(ht, 2.0, mode="constant")  # sigma / 2
    win = 4  # ± sigma, in bins of sigma / 4
    modes = _modes(hts, win, 0.2)
    if modes.size:
        i_ad = int(modes[0])
        adipose = t_lo + (_parabola(hts, i_ad) + 0.5) * bw
        methods["adipose"] = "lowest tissue mode"
    else:
        i_ad = None
        adipose = float(np.median(t))
        methods["adipose"] = "no tissue mode: median of the tissue values"
        fallbacks.append("adipose_fallback")
    # 5. glandular and skin
    gland = skin = None
    if i_ad is not None:
        up = [int(m) for m in _modes(hts, win, 0.05) if m > i_ad + 2 * win]
        if up:
            gland = t_lo + (_parabola(hts, up[0]) + 0.5) * bw
            methods["glandular"] = "second tissue mode"
            more = [m for m in up if m > up[0] + 2 * win]
            if more:
                skin = t_lo + (_parabola(hts, more[0]) + 0.5) * bw
                methods["skin"] = "third tissue mode"
    if gland is None:
        gland = float(np.quantile(t, 0.99))
        methods["glandular"] = "no second tissue mode: 99th percentile of the tissue values"
        fallbacks.append("glandular_fallback")
    if skin is None:
        skin = float(np.quantile(t, 0.999))
        methods["skin"] = "no third tissue mode: 99.9th percentile of the tissue values"
        fallbacks.append("skin_fallback")
    contrast = adipose - air
    if not contrast > 0:
        raise _no_contrast(x)
    return TissueLevels(
        air=float(air),
        adipose=float(adipose),
        glandular=float(gland),
        skin=float(skin),
        noise_sigma=float(sigma),
        split=float(split),
        prethreshold=float(air - 0.5 * contrast),
        unit=float(contrast / AIR_ADIPOSE_HU),
        methods=methods,
        confidence={
            "valley_ratio": ratio,
            "separation_sigma": float(contrast / sigma),
            "samples": int(n_all),
            "dropped_padding": int(dropped),
        },
        fallbacks=tuple(fallbacks),
    )


def _no_contrast(x: np.ndarray) -> SegmentationError:
    """The error for a histogram with no separate air and tissue peaks."""
    q = np.quantile(x, [0.01, 0.5, 0.99])
    return SegmentationError(
        "the CT's histogram shows no separate air and tissue peaks (values "
        f"{q[0]:.4g} / {q[1]:.4g} / {q[2]:.4g} at the 1 / 50 / 99 % quantiles): no breast in "
        "air to segment; check that the file is a breast CT with air around the breast"
    )
