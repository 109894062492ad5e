"""Density: the seed's tissue classes at an exact volumetric glandular fraction.

The glandular structure comes from a smooth glandular score carried with the morph (the
template's glandular weights smoothed at three scales, see :mod:`templates.morph`).  The
fibroglandular region is a level set of that score — the ``N`` highest-scoring voxels of the
region allowed to hold gland (inside the subcutaneous fat margin and in front of the
retromammary fat) — with ``N`` chosen so that the glandular fraction is the requested one
to one voxel.  Inside it, a second score (the finest-scale weight) splits the seed's three
levels fgt25 / fgt75 / fgt100 in the template's proportions.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import GLANDULAR_WEIGHTS

_W25, _W75, _W100 = GLANDULAR_WEIGHTS[3], GLANDULAR_WEIGHTS[4], GLANDULAR_WEIGHTS[5]


class DensityError(PhantomgenError):
    """The requested glandular fraction cannot be reached in this breast."""


def depth_below_skin(breast: np.ndarray, spacing_mm, max_mm: float) -> np.ndarray:
    """Distance of each breast voxel centre from the outer surface, not the chest wall, mm.

    Parameters
    ----------
    breast : (nz, ny, nx) bool
        Breast mask, chest wall at the x = 0 side of the array (axis 2, index 0).
    spacing_mm : (3,) float
        (dz, dy, dx), mm.
    max_mm : float
        Distances are capped here (only the shell near the skin matters).

    Returns
    -------
    (nz, ny, nx) float32
        Distance to the nearest air voxel centre minus half a voxel (so a voxel on the
        surface has depth ~ h/2), capped at ``max_mm``; 0 outside the breast.  The mask is
        continued behind the chest wall, so the cut face is not skin.
    """
    sp = np.asarray(spacing_mm, dtype=np.float64)
    nb = int(np.ceil(max_mm / sp[2])) + 2
    ext = np.concatenate([np.repeat(breast[:, :, :1], nb, axis=2), breast], axis=2)
    ext = np.pad(ext, 1)
    d = ndimage.distance_transform_edt(ext, sampling=sp)[1:-1, 1:-1, nb + 1 : -1]
    d = np.minimum(d - 0.5 * sp.min(), max_mm).astype(np.float32)
    d[~breast] = 0.0
    return d


def level_counts(
    n_breast: int, n_candidate: int, glandular_fraction: float, level_fractions
) -> tuple[int, int, int]:
    """Voxel counts of fgt25, fgt75, fgt100 that give the glandular fraction exactly.

    The FGT voxels are split in ``level_fractions``; if that needs more voxels than the
    candidate region holds, the mix shifts towards fgt100 (denser tissue in less room).

    Raises
    ------
    DensityError
        The fraction exceeds what the candidate region can hold even as pure fgt100.
    """
    target = glandular_fraction * n_breast  # glandular weight to place, in voxels
    if target > n_candidate * _W100 + 0.5:
        raise DensityError(
            f"a glandular fraction of {glandular_fraction:.3f} needs {target:.0f} voxels of "
            f"pure gland but only {n_candidate} voxels ({n_candidate / n_breast:.1%} of the "
            "breast) lie inside the skin, fat margin and chest-wall margin; lower the "
            "density or the margins, or request a larger breast"
        )
    r = np.asarray(level_fractions, dtype=np.float64)
    r = r / r.sum()
    w_mix = r @ np.array([_W25, _W75, _W100])
    n_fgt = target / w_mix
    if n_fgt > n_candidate:  # shift the mix: (1 - t) r + t (0, 0, 1)
        t = (target / n_candidate - w_mix) / (_W100 - w_mix)
        r = (1.0 - t) * r + t * np.array([0.0, 0.0, 1.0])
        n_fgt = float(n_candidate)
    n75, n100 = int(round(n_fgt * r[1])), int(round(n_fgt * r[2]))
    # fgt25 absorbs the rounding: solve the weight equation for it.
    n25 = int(round((target - _W75 * n75 - _W100 * n100) / _W25))
    n25 = max(0, min(n25, n_candidate - n75 - n100))
    return n25, n75, n100


def assign_tissues(
    breast: np.ndarray,
    score: np.ndarray,
    level_score: np.ndarray,
    glandular_fraction: float,
    level_fractions,
    spacing_mm,
    *,
    skin_mm: float = 1.5,
    fat_margin_mm: float = 2.0,
    chest_wall_margin_mm: float = 4.0,
    x0_mm: float = 0.0,
    depth: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Seed-class labels at an exact glandular fraction.

    Parameters
    ----------
    breast : (nz, ny, nx) bool
        Breast mask (chest wall on the low-x side).
    score : (nz, ny, nx) float
        Glandular score; only its order matters (higher = gland first).
    level_score : (nz, ny, nx) float
        Order of the FGT levels inside the gland (higher = denser level).
    glandular_fraction : float
        Target volumetric glandular fraction of the whole breast (skin included), 0-1.
    level_fractions : (3,) float
        Shares of fgt25 / fgt75 / fgt100 in the FGT voxels.
    spacing_mm : (3,) float
        (dz, dy, dx).
    skin_mm, fat_margin_mm, chest_wall_margin_mm : float
        Skin thickness; subcutaneous fat below it and retromammary fat in front of the
        chest wall kept free of gland, mm.
    x0_mm : float
        x of the first voxel centre (the chest wall is x = 0).
    depth : (nz, ny, nx) float, optional
        :func:`depth_below_skin` of ``breast`` (capped at least at skin + fat margin);
        pass it when calling repeatedly with the same breast.

    Returns
    -------
    labels : (nz, ny, nx) uint8
        0 air, 1 skin, 2 adipose, 3-5 fgt25/75/100.
    info : dict
        Counts, the reached glandular fraction and the score threshold.
    """
    if not 0.0 <= glandular_fraction <= 1.0:
        raise DensityError(f"glandular fraction must be in [0, 1], got {glandular_fraction}")
    breast = np.asarray(breast, dtype=bool)
    sp = np.asarray(spacing_mm, dtype=np.float64)
    if depth is None:
        depth = depth_below_skin(breast, sp, skin_mm + fat_margin_mm + 2 * sp.max())
    x = x0_mm + sp[2] * np.arange(breast.shape[2])
    candidate = breast & (depth >= skin_mm + fat_margin_mm) & (x >= chest_wall_margin_mm)
    labels = np.zeros(breast.shape, dtype=np.uint8)
    labels[breast] = 2
    labels[breast & (depth < skin_mm)] = 1
    n_breast = int(np.count_nonzero(breast))
    cand_idx = np.flatnonzero(candidate)
    n25, n75, n100 = level_counts(n_breast, len(cand_idx), glandular_fraction, level_fractions)
    n_fgt = n25 + n75 + n100
    s = np.asarray(score).reshape(-1)[cand_idx]
    # Ties broken by voxel index (stable sort): deterministic.
    order = np.argsort(-s, kind="stable")[:n_fgt]
    fgt_idx = cand_idx[order]
    ls = np.asarray(level_score).reshape(-1)[fgt_idx]
    by_level = fgt_idx[np.argsort(-ls, kind="stable")]
    flat = labels.reshape(-1)
    flat[by_level[n100 + n75 :]] = 3
    flat[by_level[n100 : n100 + n75]] = 4
    flat[by_level[:n100]] = 5
    reached = (_W25 * n25 + _W75 * n75 + _W100 * n100) / n_breast if n_breast else 0.0
    info = {
        "breast_voxels": n_breast,
        "candidate_voxels": int(len(cand_idx)),
        "fgt_voxels": [n25, n75, n100],
        "glandular_fraction": float(reached),
        "score_threshold": float(s[order[-1]]) if n_fgt else None,
    }
    return labels, info


def conform_to_surfaces(
    labels: np.ndarray, spacing_mm, sigma_vox: float | None = None
) -> np.ndarray:
    """The labels the phantom's surfaces will enclose (surfaces_from_labels' blur, level 1/2).

    ``phantomgen.subject.surfaces.surfaces_from_labels`` blurs each level's indicator and takes its
    level-1/2 surface, so sheets thinner than ~1.35 sigma and tiny components vanish: the
    surfaces hold ~1-2 percentage points less gland than the labels they come from.  Labels
    rebuilt from the same blurred, nested fields (a voxel's class is the number of fields
    >= 1/2 at its centre) are what the surfaces represent; the morph reaches its glandular
    fraction on these.

    Parameters
    ----------
    labels : (nz, ny, nx) uint8
        Seed classes.
    spacing_mm : (3,) float
    sigma_vox : float, optional
        The surfaces' blur, voxels (default: theirs, ``default_sampling``).

    Returns
    -------
    (nz, ny, nx) uint8
    """
    from phantomgen.subject.surfaces import SEED_LEVELS, default_sampling, level_fields

    sigma = default_sampling(spacing_mm)[1] if sigma_vox is None else float(sigma_vox)
    pad = int(np.ceil(3.0 * sigma)) + 1
    fields = level_fields(np.asarray(labels), SEED_LEVELS, sigma, 8, 0.02, pad)
    out = np.zeros(np.shape(labels), dtype=np.uint8)
    inner = (slice(pad, -pad),) * 3
    for f in fields:  # nested: each field lies below its parent's
        if f is None:
            break
        out += f[inner] >= 0.5
    return out
