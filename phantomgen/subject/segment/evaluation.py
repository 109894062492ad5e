"""Comparison with known labels (ours; not in the seed): Dice and glandular fractions.

For a CT simulated from a synthetic subject (:mod:`phantomgen.subject.ctsim`) the truth
is resampled onto the CT grid (:func:`truth_on_grid`) and compared (:func:`evaluate`).
"""

from __future__ import annotations

import numpy as np

from phantomgen.core.phantom import LabelVolume


def truth_on_grid(truth: LabelVolume, shape, spacing_mm, origin_mm) -> np.ndarray:
    """Truth labels at the centres of another grid's voxels (nearest neighbour), uint8.

    A voxel centre outside the truth volume is air (0).
    """
    lab = np.asarray(truth.labels)
    idx = []
    inside = []
    for k in range(3):
        c = origin_mm[k] + spacing_mm[k] * np.arange(shape[k])
        i = np.floor((c - (truth.origin_mm[k] - 0.5 * truth.spacing_mm[k])) / truth.spacing_mm[k])
        i = i.astype(np.int64)
        inside.append((i >= 0) & (i < lab.shape[k]))
        idx.append(np.clip(i, 0, lab.shape[k] - 1))
    out = lab[np.ix_(*idx)].copy()
    out[~(inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :])] = 0
    return out


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice coefficient ``2|A∩B| / (|A| + |B|)`` of two boolean arrays (1 if both empty)."""
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    s = int(a.sum()) + int(b.sum())
    return 1.0 if s == 0 else 2.0 * int(np.count_nonzero(a & b)) / s


def evaluate(found: np.ndarray, truth: np.ndarray) -> dict:
    """Dice per class, for the breast and for FGT overall, and glandular fractions.

    Both (n0, n1, n2) uint8 on the same grid.  Glandular fraction as
    :func:`phantomgen.subject.synth.glandular_fraction` (weights 0.25 / 0.75 / 1 over the
    breast voxels).
    """
    from phantomgen.core.phantom import glandular_fraction

    f = np.asarray(found)
    t = np.asarray(truth)
    names = {1: "skin", 2: "adipose", 3: "fgt25", 4: "fgt75", 5: "fgt100"}
    out = {
        "dice": {
            "breast": dice(f >= 1, t >= 1),
            **{nm: dice(f == k, t == k) for k, nm in names.items()},
            "fgt": dice(f >= 3, t >= 3),
        },
        "glandular_fraction": {
            "true": glandular_fraction(t),
            "found": glandular_fraction(f),
        },
        "volume_fraction": {
            "fgt_true": float(np.count_nonzero(t >= 3) / max(np.count_nonzero(t >= 1), 1)),
            "fgt_found": float(np.count_nonzero(f >= 3) / max(np.count_nonzero(f >= 1), 1)),
            "breast_found_over_true": float(
                np.count_nonzero(f >= 1) / max(np.count_nonzero(t >= 1), 1)
            ),
        },
    }
    gf = out["glandular_fraction"]
    gf["difference_pp"] = 100.0 * (gf["found"] - gf["true"])
    return out
