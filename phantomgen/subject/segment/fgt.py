"""Table 1, FGT differentiation: the FGT voxels' values -> the three FGT classes (25, 75, 100 %).

The adipose class of the same Table 1 row is the breast mask less skin and FGT
(:func:`phantomgen.subject.segment.steps.classify_levels`).
"""

from __future__ import annotations

import numpy as np

from phantomgen.subject.segment.params import SegmentationError


def fgt_levels(
    values: np.ndarray,
    *,
    method: str = "quantile",
    segment_levels=(3, 3, 4, 5),
    adipose_level: float | None = None,
    glandular_level: float | None = None,
) -> tuple[np.ndarray, list[float]]:
    """Density differentiation: four segments of the FGT histogram -> labels.

    Seed: the histogram of the FGT pixels is divided into four segments; the
    first two are 25 % glandular, the third 75 %, the fourth 100 %.  The seed does
    not say how it divides; ``"quantile"`` (default) uses equal counts (quartile
    edges), ``"value"`` equal widths between the 0.5 and 99.5 percentiles, and
    ``"level"`` reads each voxel's glandular fraction ``g = (v − A) / (G − A)`` from the
    adipose and glandular levels ``A``, ``G`` (:func:`adipose_cupping_fit`,
    :func:`threshold_signal`) and takes the nearest class, edges at ``g = 0.5`` (25 | 75 %)
    and ``g = 0.875`` (75 | 100 %), so the class mix follows the data instead of a fixed
    50/25/25 % split.

    Parameters
    ----------
    values : (n,) float
        CT numbers of the FGT voxels.
    method : {"quantile", "value", "level"}
    segment_levels : (4,) int
    adipose_level, glandular_level : float, optional
        ``A`` and ``G``; required by ``"level"``.

    Returns
    -------
    labels : (n,) uint8
    edges : list of 3 floats (the inner segment edges)
    """
    x = np.asarray(values, dtype=np.float64)
    lv = np.asarray(segment_levels, dtype=np.uint8)
    if x.size == 0:
        return np.zeros(0, np.uint8), [float("nan")] * 3
    if method == "quantile":
        edges = np.quantile(x, [0.25, 0.5, 0.75])
    elif method == "value":
        lo, hi = np.percentile(x, [0.5, 99.5])
        edges = lo + (hi - lo) * np.array([0.25, 0.5, 0.75])
    elif method == "level":
        if adipose_level is None or glandular_level is None or not glandular_level > adipose_level:
            raise SegmentationError(
                "the CT shows no glandular contrast: splitting the FGT by level needs "
                f"adipose and glandular levels with G > A (got A={adipose_level}, "
                f"G={glandular_level}); split by histogram instead "
                "(method='quantile'; segment_volume does so itself and records it under "
                "'fallbacks')"
            )
        a, g = float(adipose_level), float(glandular_level)
        edges = a + (g - a) * np.array([0.5, 0.5, 0.875])
    else:
        raise SegmentationError(f"method must be 'quantile', 'value' or 'level', got {method!r}")
    seg = np.searchsorted(edges, x, side="right")
    return lv[seg], [float(e) for e in edges]
