"""Table 1, ellipsoidal connection, targeted region growing and volumetric processing.

:func:`ellipsoidal_connection` joins small elongated islands to the next island along
their major axis; :func:`ladder_fill` fills short gaps ("ladders") between islands;
:func:`volumetric_pass` repeats the morphology and both joins on the two other planes.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from phantomgen.subject.segment.kernels import _inplane_structure, _last, _plane_axes
from phantomgen.subject.segment.morphology import bridge, fill_isolated, remove_small_islands
from phantomgen.subject.segment.params import (
    LADDER_ANGLES_DEG,
    SEED_SPACING_MM,
    scale_area,
    scale_length,
)


def island_shapes(
    labels_last: np.ndarray, n: int, spacing_plane=(1.0, 1.0), *, only: np.ndarray | None = None
) -> dict:
    """Area, centroid, eccentricity and orientation of in-plane islands (``regionprops``).

    Second moments per label by ``bincount`` (pixel units, MATLAB's ``+ 1/12`` per
    axis for the pixel's own extent).  ``eccentricity = sqrt(1 − λ₂/λ₁)``,
    ``major = 4 sqrt(λ₁)``, ``direction`` the unit major axis in (axis 0, axis 1)
    pixel coordinates.  Arrays of length ``n + 1`` (index 0 is the background).
    ``only`` ((n + 1,) bool): measure these labels only (the same sums, in the same
    order, as for all); the others' entries are those of an empty label.
    """
    if only is None:
        idx = np.flatnonzero(labels_last)
    else:
        keep = np.asarray(only, dtype=bool).copy()
        keep[0] = False
        idx = np.flatnonzero(keep[labels_last])
    lab = labels_last.reshape(-1)[idx]
    i, j, k = np.unravel_index(idx, labels_last.shape)
    cnt = np.bincount(lab, minlength=n + 1).astype(np.float64)
    c = np.maximum(cnt, 1)
    mi = np.bincount(lab, i, n + 1) / c
    mj = np.bincount(lab, j, n + 1) / c
    di = i - mi[lab]
    dj = j - mj[lab]
    cii = np.bincount(lab, di * di, n + 1) / c + 1 / 12
    cjj = np.bincount(lab, dj * dj, n + 1) / c + 1 / 12
    cij = np.bincount(lab, di * dj, n + 1) / c
    slc = np.zeros(n + 1, dtype=np.int64)
    slc[lab] = k
    tr = cii + cjj
    disc = np.sqrt((cii - cjj) ** 2 + 4 * cij**2)
    l1 = 0.5 * (tr + disc)
    l2 = 0.5 * (tr - disc)
    ecc = np.sqrt(np.clip(1 - l2 / np.maximum(l1, 1e-12), 0, 1))
    ang = 0.5 * np.arctan2(2 * cij, cii - cjj)
    return {
        "area": cnt,
        "centroid": np.stack([mi, mj], axis=1),
        "slice": slc,
        "eccentricity": ecc,
        "major": 4 * np.sqrt(l1),
        "direction": np.stack([np.cos(ang), np.sin(ang)], axis=1),
    }


def ellipsoidal_connection(
    mask: np.ndarray,
    *,
    eccentricity: float = 0.85,
    max_area_px: float = 50.0,
    line_px: float = 20.0,
    slice_axis: int = 2,
    return_info: bool = False,
):
    """Join small elongated islands to the next island along their orientation.

    Seed: an island with eccentricity above 0.85 and area under 50 pixels is a
    candidate; if another group of pixels lies within 20 pixels along its
    orientation the line between them becomes FGT (``imclose`` with a line of 20
    at that angle).  Ours, vectorised over all candidates of all slices: from each
    end of the candidate's major axis a ray of ``line_px`` pixels is cast outward
    along the major axis (sampled every half pixel from one pixel inside the end
    of the equivalent ellipse, ``major / 2`` from the centroid); if it meets a
    pixel of another island, the ray's pixels up to it are set.  Parameters in pixels of
    the data (already scaled).

    Returns
    -------
    (n0, n1, n2) bool, and with ``return_info`` a dict (candidates, joined).
    """
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    lab, n = ndimage.label(m, structure=_inplane_structure(2))
    out = m.copy()
    info = {"candidates": 0, "joined": 0}
    if n == 0:
        res = np.moveaxis(out, 2, slice_axis)
        return (res, info) if return_info else res
    area = np.bincount(lab[lab > 0], minlength=n + 1)  # island pixels only: fast
    small = (area < max_area_px) & (area > 0)
    small[0] = False
    sh = island_shapes(lab, n, only=small)  # moments of the small islands only
    cand = np.flatnonzero(small & (sh["eccentricity"] > eccentricity))
    info["candidates"] = int(cand.size)
    if cand.size:
        d = sh["direction"][cand]  # (c, 2)
        half = 0.5 * sh["major"][cand]
        t = np.arange(-2, int(2 * line_px) + 1) * 0.5  # (t,) from 1 px inside the end, pixels
        joined = 0
        for sign in (1.0, -1.0):  # the two ends of each candidate
            dd = sign * d
            dist = half[:, None] + t[None, :]
            pi = sh["centroid"][cand, 0][:, None] + dd[:, 0:1] * dist
            pj = sh["centroid"][cand, 1][:, None] + dd[:, 1:2] * dist
            ii = np.rint(pi).astype(np.int64)
            jj = np.rint(pj).astype(np.int64)
            inside = (ii >= 0) & (ii < m.shape[0]) & (jj >= 0) & (jj < m.shape[1])
            kk = np.broadcast_to(sh["slice"][cand][:, None], ii.shape)
            hit_lab = np.where(
                inside, lab[np.clip(ii, 0, m.shape[0] - 1), np.clip(jj, 0, m.shape[1] - 1), kk], 0
            )
            other = (hit_lab > 0) & (hit_lab != cand[:, None])
            has = other.any(axis=1)
            first = np.argmax(other, axis=1)
            sel = has[:, None] & (np.arange(t.size)[None, :] < first[:, None]) & inside
            out[ii[sel], jj[sel], kk[sel]] = True
            joined += int(has.sum())
        info["joined"] = joined
    res = np.moveaxis(out, 2, slice_axis)
    return (res, info) if return_info else res


def _line_offsets(angle_deg: float, max_steps: int) -> np.ndarray:
    """(max_steps, 2) integer in-plane offsets of a digital line, one pixel per step
    along its dominant axis (angle from axis 1 towards axis 0)."""
    a = math.radians(angle_deg)
    d = np.array([math.sin(a), math.cos(a)])
    d = d / np.abs(d).max()
    s = np.arange(1, max_steps + 1)[:, None]
    return np.rint(s * d[None, :]).astype(np.int64)


def ladder_fill(
    mask: np.ndarray,
    *,
    max_ladder_px: int = 5,
    angles_deg=LADDER_ANGLES_DEG,
    distinct: bool = True,
    slice_axis: int = 2,
    return_info: bool = False,
    chunk: int = 16,
):
    """Targeted region growing: fill short "ladders" between islands.

    Seed: the distance map (``bwdist``) of each slice is searched at 10° steps from
    −85° to 85° for ladder patterns such as ``[1 2 3 2 1]``, a run of background
    pixels whose distance to the tissue rises and falls again -- a short gap with
    tissue at both ends -- up to 5 pixels long; the run becomes FGT.  Ours finds
    the same runs directly: for each direction the first tissue pixel forward and
    backward within ``max_ladder_px`` steps (shifted label images, one pass per
    step), and a background pixel is filled when both exist, the gap
    ``steps_forward + steps_backward − 1`` is at most ``max_ladder_px`` and, with
    ``distinct`` (the seed's "joined together separated islands"), the two ends
    belong to different islands of the slice.

    Computed ``chunk`` slices at a time, only for the background pixels with tissue
    in the ``(2M + 1)²`` box around them (the others cannot be reached): the label
    image is padded by ``M`` zeros and each step's label gathered at the candidates'
    flat indices plus the step's offset.

    Returns
    -------
    (n0, n1, n2) bool, and with ``return_info`` ``{"filled": count}``.
    """
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    out = m.copy()
    M = int(max_ladder_px)
    if M < 1 or not m.any():
        res = np.moveaxis(out, 2, slice_axis)
        return (res, {"filled": 0}) if return_info else res
    # work inside the bounding box of the tissue (plus the ladder reach)
    nz = np.nonzero(m.any(axis=2))
    i0, i1 = max(nz[0].min() - M, 0), min(nz[0].max() + M + 1, m.shape[0])
    j0, j1 = max(nz[1].min() - M, 0), min(nz[1].max() + M + 1, m.shape[1])
    ks = np.flatnonzero(m.any(axis=(0, 1)))
    offs = [_line_offsets(ang, M) for ang in angles_deg]
    filled = 0
    for c0 in range(int(ks.min()), int(ks.max()) + 1, max(1, int(chunk))):  # slice chunks
        c1 = min(c0 + int(chunk), int(ks.max()) + 1)
        sub = np.ascontiguousarray(m[i0:i1, j0:j1, c0:c1])
        if not sub.any():
            continue
        lab, _ = ndimage.label(sub, structure=_inplane_structure(2))
        ci, cj, ck = np.nonzero(_ladder_candidates(sub, M))
        if ci.size == 0:
            continue
        lp = np.pad(lab, ((M, M), (M, M), (0, 0)))  # 0 outside: no tissue there
        del lab
        flat = lp.reshape(-1)
        st0, st1 = lp.shape[1] * lp.shape[2], lp.shape[2]
        base = ((ci + M) * lp.shape[1] + (cj + M)) * lp.shape[2] + ck
        fill = np.zeros(base.size, dtype=bool)
        for off in offs:  # 18 directions
            step_off = [int(off[s, 0]) * st0 + int(off[s, 1]) * st1 for s in range(M)]
            # forward: the first island pixel within M steps (the still searching shrink)
            f1 = np.zeros(base.size, dtype=lp.dtype)
            s1 = np.zeros(base.size, dtype=np.int16)
            ids = np.arange(base.size)
            pos = base
            for s in range(M):  # steps along the ladder
                got = flat[pos + step_off[s]]
                hit = got > 0
                f1[ids[hit]] = got[hit]
                s1[ids[hit]] = s + 1
                miss = ~hit
                ids, pos = ids[miss], pos[miss]
            # backward, only from a forward hit and within the remaining length
            ids = np.flatnonzero(s1)
            pos = base[ids]
            left = (M + 1 - s1[ids]).astype(np.int16)  # backward steps allowed
            for s in range(M):
                got = flat[pos - step_off[s]]
                hit = got > 0
                if distinct:
                    ok = hit & (got != f1[ids])
                else:
                    ok = hit
                fill[ids[ok]] = True
                go = ~hit & (left > s + 1)
                ids, pos, left = ids[go], pos[go], left[go]
        del lp, flat
        out[i0 + ci[fill], j0 + cj[fill], c0 + ck[fill]] = True
        filled += int(fill.sum())
    res = np.moveaxis(out, 2, slice_axis)
    return (res, {"filled": filled}) if return_info else res


def _ladder_candidates(sub: np.ndarray, M: int) -> np.ndarray:
    """Background pixels that a ladder of at most ``M`` steps can reach (a superset).

    Every direction of :data:`LADDER_ANGLES_DEG` steps at most ``M`` pixels along
    each axis and its two ends lie on opposite sides of the pixel: for |angle| <= 45°
    one end in columns ``j+1..j+M`` and the other in ``j−M..j−1`` (rows within
    ``M``), for |angle| >= 45° likewise in rows.  So a fillable pixel has tissue in
    both the left and right boxes or in both the upper and lower ones.
    """
    t = sub.view(np.uint8)
    out = np.zeros(sub.shape, dtype=bool)
    for ax in (0, 1):  # the side boxes along axis 1 (rows within M), then along axis 0
        band = ndimage.maximum_filter1d(t, 2 * M + 1, axis=ax, mode="constant")
        side = 1 - ax  # the axis along which the two boxes lie
        pad = [(0, 0)] * 3
        pad[side] = (M + 1, M)
        c = np.cumsum(np.pad(band, pad), axis=side, dtype=np.int32)
        n = sub.shape[side]

        def seg(a, b, side=side, c=c, n=n):  # sum over positions j + a .. j + b - 1
            idx = [slice(None)] * 3
            idx[side] = slice(M + 1 + b - 1, M + 1 + b - 1 + n)
            hi = c[tuple(idx)]
            idx[side] = slice(M + a, M + a + n)
            return hi - c[tuple(idx)]

        out |= (seg(1, M + 1) > 0) & (seg(-M, 0) > 0)
        del band, c
    return out & ~sub


def _ladder_reference(m2d: np.ndarray, max_ladder_px: int, angles_deg, distinct=True):
    """Slow reference for :func:`ladder_fill` on one 2D slice (tests only)."""
    lab, _ = ndimage.label(m2d, structure=np.ones((3, 3)))
    n0, n1 = m2d.shape
    out = m2d.copy()
    for i in range(n0):
        for j in range(n1):
            if m2d[i, j]:
                continue
            for ang in angles_deg:
                off = _line_offsets(ang, max_ladder_px)
                ends = []
                for sign in (1, -1):
                    hit = None
                    for s in range(max_ladder_px):
                        ii, jj = i + sign * off[s, 0], j + sign * off[s, 1]
                        if 0 <= ii < n0 and 0 <= jj < n1 and lab[ii, jj] > 0:
                            hit = (lab[ii, jj], s + 1)
                            break
                    ends.append(hit)
                if ends[0] and ends[1] and ends[0][1] + ends[1][1] - 1 <= max_ladder_px:
                    if not distinct or ends[0][0] != ends[1][0]:
                        out[i, j] = True
                        break
    return out


def _plane_pass(m, *, island_px, do_bridge, ecc, area, line, ladder, slice_axis, info, tag):
    """The 2D FGT steps on one family of planes (sizes in pixels of the data; 0 skips a step).

    Records the joins' information in ``info`` under ``{tag}_ellipse`` / ``{tag}_ladder``.
    """
    if island_px:
        m = remove_small_islands(m, island_px, slice_axis=slice_axis)
    if do_bridge:
        m = bridge(m, slice_axis=slice_axis)
    if area and line:
        m, inf = ellipsoidal_connection(
            m,
            eccentricity=ecc,
            max_area_px=area,
            line_px=line,
            slice_axis=slice_axis,
            return_info=True,
        )
        info[f"{tag}_ellipse"] = inf
    if ladder:
        m, inf = ladder_fill(m, max_ladder_px=ladder, slice_axis=slice_axis, return_info=True)
        info[f"{tag}_ladder"] = inf
    return m


def volumetric_pass(
    fgt: np.ndarray,
    *,
    spacing_mm=SEED_SPACING_MM,
    slice_axis: int = 2,
    max_area_px: float = 30.0,
    eccentricity: float = 0.85,
    line_px: float = 20.0,
    ladder_px: float = 3.0,
    island_px: float = 0.0,
    do_bridge: bool = True,
    return_info: bool = False,
):
    """The seed's volumetric processing: the 2D steps on the two other planes.

    Small holes of the axial (slice) planes are filled first (``bwmorph`` fill);
    then on the planes of constant ``a`` for each of the two other array axes
    ``a``: island removal (``island_px``, 0 skips it; ours: off by default),
    bridging, ellipsoidal connection (area 30, eccentricity 0.85, line 20) and
    targeted region growing (ladder 3).  Parameters in seed pixels, scaled by each
    plane's spacing; the seed's pixels in those planes are 0.25 x 0.5 mm.
    """
    sp = np.asarray(spacing_mm, dtype=np.float64)
    seed_sp = np.empty(3)
    seed_sp[slice_axis] = SEED_SPACING_MM[2]
    seed_sp[_plane_axes(slice_axis)] = SEED_SPACING_MM[:2]
    m = fill_isolated(fgt, slice_axis=slice_axis)
    info: dict = {}
    for ax in _plane_axes(slice_axis):  # the two other planes
        pl = _plane_axes(ax)
        spp, ssp = sp[pl], seed_sp[pl]
        # the planes' normal last, in a contiguous copy (a layout change only: every
        # step works on the plane's pixels in the same logical order)
        mt = np.ascontiguousarray(np.moveaxis(m, ax, 2))
        mt = _plane_pass(
            mt,
            island_px=scale_area(island_px, spp, ssp) if island_px else 0,
            do_bridge=do_bridge,
            ecc=eccentricity,
            area=scale_area(max_area_px, spp, ssp),
            line=scale_length(line_px, spp, ssp),
            ladder=int(round(scale_length(ladder_px, spp, ssp))),
            slice_axis=2,
            info=info,
            tag=f"axis{ax}",
        )
        m = np.ascontiguousarray(np.moveaxis(mt, 2, ax))
        del mt
    return (m, info) if return_info else m
