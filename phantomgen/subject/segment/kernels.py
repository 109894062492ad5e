"""Array kernels the steps share: in-plane disks, distances, hole filling, depth below the air.

Every kernel works on ``(n0, n1, n_slices)`` arrays with the slice axis last (the
:func:`_last` view) and touches each slice's pixels only, unless named 3D
(:func:`_depth_3d`).  Fast forms are exact re-arrangements of a plain computation; the
``_reference`` loops are their slow oracles for the tests.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage


def _last(a: np.ndarray, slice_axis: int) -> np.ndarray:
    """View of ``a`` with the slice axis moved last."""
    return np.moveaxis(a, slice_axis, 2)


def _plane_axes(slice_axis: int) -> list[int]:
    """The two array axes of a slice, in order."""
    return [a for a in range(3) if a != slice_axis]


def _inplane_structure(connectivity: int = 2) -> np.ndarray:
    """(3, 3, 3) structure connecting only within a slice (slice axis last)."""
    s = np.zeros((3, 3, 3), dtype=bool)
    s[:, :, 1] = ndimage.generate_binary_structure(2, connectivity)
    return s


def _slice_index(shape) -> np.ndarray:
    """(n0, n1, n_slices) int64 read-only view: each voxel's slice index."""
    return np.broadcast_to(np.arange(shape[2], dtype=np.int64)[None, None, :], shape)


def _disk_rows(radius_px: float) -> list[tuple[int, int]]:
    """(row offset, half width) of the digital disk ``du² + dv² <= r²``."""
    r = float(radius_px)
    m = int(math.floor(r))
    return [(du, int(math.floor(math.sqrt(max(r * r - du * du, 0.0))))) for du in range(-m, m + 1)]


def disk_sum(a: np.ndarray, radius_px: float, chunk: int = 16) -> np.ndarray:
    """Sum of ``a`` over the in-plane disk of ``radius_px`` around each pixel (float64).

    ``a`` is (n0, n1, n_slices) with the slice axis last; outside the image counts
    as the nearest edge value (``np.pad`` mode ``edge``).  The disk is decomposed
    into its rows: a cumulative sum along axis 1 gives each row's run sum in two
    look-ups, and the rows are added at their offsets along axis 0, so the cost
    is ``2 (2r + 1)`` array operations instead of ``π r²``.  Processed ``chunk``
    slices at a time to bound memory.
    """
    rows = _disk_rows(radius_px)
    m = max(abs(du) for du, _ in rows)
    n0, n1, ns = a.shape
    out = np.empty((n0, n1, ns), dtype=np.float64)
    for s0 in range(0, ns, chunk):  # bounded-memory chunks; each is one vectorised pass
        blk = np.asarray(a[:, :, s0 : s0 + chunk], dtype=np.float64)
        p = np.pad(blk, ((m, m), (m + 1, m), (0, 0)), mode="edge")
        p[:, 0, :] = 0.0  # the leading zero of the cumulative sum
        c = np.cumsum(p, axis=1)
        acc = np.zeros(blk.shape, dtype=np.float64)
        for du, w in rows:  # the disk's rows
            rs = slice(m + du, m + du + n0)
            acc += c[rs, m + 1 + w : m + 1 + w + n1, :]
            acc -= c[rs, m - w : m - w + n1, :]
        out[:, :, s0 : s0 + chunk] = acc
    return out


def _disk_sum_reference(a: np.ndarray, radius_px: float) -> np.ndarray:
    """Slow reference for :func:`disk_sum`: an explicit loop over pixels (tests only)."""
    rows = _disk_rows(radius_px)
    n0, n1, ns = a.shape
    out = np.zeros(a.shape)
    for i in range(n0):
        for j in range(n1):
            for du, w in rows:
                for dv in range(-w, w + 1):
                    ii = min(max(i + du, 0), n0 - 1)
                    jj = min(max(j + dv, 0), n1 - 1)
                    out[i, j, :] += a[ii, jj, :]
    return out


def _disk_count(radius_px: float) -> int:
    """Pixels in the digital disk of :func:`_disk_rows`."""
    return sum(2 * w + 1 for _, w in _disk_rows(radius_px))


def _disk_any(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """``disk_sum(mask, radius_px) > 0.5`` (the dilation by the in-plane disk) by
    integer cumulative sums; ``mask`` (n0, n1, k) bool, slice axis last."""
    rows = _disk_rows(radius_px)
    m = max(abs(du) for du, _ in rows)
    n0, n1, _ = mask.shape
    p = np.pad(np.asarray(mask, dtype=bool), ((m, m), (m + 1, m), (0, 0)), mode="edge")
    p[:, 0, :] = False  # the leading zero of the cumulative sum
    c = np.cumsum(p, axis=1, dtype=np.int32)
    acc = np.zeros(mask.shape, dtype=np.int32)
    for du, w in rows:  # the disk's rows
        rs = slice(m + du, m + du + n0)
        acc += c[rs, m + 1 + w : m + 1 + w + n1, :]
        acc -= c[rs, m - w : m - w + n1, :]
    return acc > 0


def _slice_boxes(mask: np.ndarray, margin: int = 0):
    """Per slice with any True pixel: ``(k, i0, i1, j0, j1)``, its in-plane bounding box
    grown by ``margin`` pixels and clipped to the image (``mask`` slice axis last)."""
    n0, n1, _ = mask.shape
    rows = mask.any(axis=1)  # (n0, ns)
    cols = mask.any(axis=0)  # (n1, ns)
    out = []
    for k in np.flatnonzero(rows.any(axis=0)):  # the slices holding True pixels
        ri = np.flatnonzero(rows[:, k])
        cj = np.flatnonzero(cols[:, k])
        out.append(
            (
                int(k),
                max(int(ri[0]) - margin, 0),
                min(int(ri[-1]) + 1 + margin, n0),
                max(int(cj[0]) - margin, 0),
                min(int(cj[-1]) + 1 + margin, n1),
            )
        )
    return out


def _inplane_edt(mask: np.ndarray, spacing_plane) -> np.ndarray:
    """In-plane Euclidean distance (mm, float32) of each True pixel to the nearest False one.

    ``mask`` is (n0, n1, n_slices); outside the image counts as False.  Computed
    slice by slice (2D ``distance_transform_edt``) on each slice's bounding box of
    True pixels padded by one False pixel: a False pixel outside the box is never
    nearer than the box's padding (clamp it onto the padding ring), so the result
    equals the 2D transform of the whole padded slice.  False pixels get 0.
    """
    out = np.zeros(mask.shape, dtype=np.float32)
    sp = (float(spacing_plane[0]), float(spacing_plane[1]))
    for k, i0, i1, j0, j1 in _slice_boxes(mask):  # slices: bounded memory
        sub = np.pad(mask[i0:i1, j0:j1, k], 1)
        d = ndimage.distance_transform_edt(sub, sampling=sp)
        out[i0:i1, j0:j1, k] = d[1:-1, 1:-1]
    return out


def _inplane_within(feature: np.ndarray, r_mm: float, spacing_plane) -> np.ndarray:
    """``_inplane_edt(~feature) <= r_mm``: pixels within ``r_mm`` (in plane) of a True pixel
    of ``feature`` or of the outside of the image (bool, slice axis last).

    The distance is the minimum over the True pixels and the image border, so the test
    splits into a fixed border band (one 2D transform of an empty slice) and, per
    slice, a transform of the True pixels' bounding box grown by more than ``r_mm``
    (a pixel outside it is farther than ``r_mm`` from every True pixel).  Each
    distance is rounded to float32 before the comparison, as ``_inplane_edt`` does.
    """
    n0, n1, ns = feature.shape
    sp = (float(spacing_plane[0]), float(spacing_plane[1]))
    ring = ndimage.distance_transform_edt(np.pad(np.ones((n0, n1), bool), 1), sampling=sp)
    band = ring[1:-1, 1:-1].astype(np.float32) <= r_mm
    out = np.repeat(band[:, :, None], ns, axis=2)
    margin = int(math.floor(r_mm / min(sp))) + 2
    for k, i0, i1, j0, j1 in _slice_boxes(feature, margin):
        sub = ~feature[i0:i1, j0:j1, k]
        d = ndimage.distance_transform_edt(sub, sampling=sp).astype(np.float32)
        out[i0:i1, j0:j1, k] |= d <= r_mm
    return out


def _fill_holes_inplane(mask: np.ndarray) -> np.ndarray:
    """``binary_fill_holes`` per slice (4-connected background, slice axis last).

    A background pixel stays background when its 4-connected background component
    of the slice reaches the image border; the rest (holes) are filled.  One
    ``label`` of the background instead of the iterated dilation.
    """
    lab, n = ndimage.label(~mask, structure=_inplane_structure(1))
    if n == 0:
        return np.array(mask, dtype=bool, copy=True)
    outer = np.zeros(n + 1, dtype=bool)
    for face in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        outer[face] = True
    outer[0] = False
    return ~outer[lab]


def _depth_3d(
    mask_last: np.ndarray,
    spacing_last,
    chest_wall_first: bool = True,
    max_mm: float | None = None,
    chunk: int = 48,
) -> np.ndarray:
    """3D distance (mm, float32) of each mask voxel to the air, the chest-wall face not counting.

    ``mask_last`` has the slice axis last with the chest wall at index 0; the
    mask is continued behind it (its first slice repeated) as :mod:`phantomgen.subject.synth`
    does for the truth's skin.

    ``max_mm`` None: the exact transform (``distance_transform_edt`` of the whole
    volume; memory about 60 bytes per voxel).  With ``max_mm``: distances up to
    ``max_mm`` exactly; a deeper voxel gets a value above ``max_mm`` (the distance to
    the nearest air voxel inside its window box) or ``+inf`` (every use compares the
    depth with a few mm, so nothing changes):
    the separable squared distance with windows of ``max_mm`` -- along the slice
    axis the nearest air slice, then along axis 1 and axis 0 the minimum of
    ``g + (Δ h)²`` over the window -- computed in float32 inside the mask's bounding
    box (plus one air voxel), in chunks of ``chunk`` rows of axis 0 with a halo of the
    axis-0 window.  A voxel whose nearest air voxel
    is within ``max_mm`` has it inside all three windows, so its minimum is the
    exact squared distance; at spacings that are binary fractions (0.25, 0.5 mm)
    every term and sum is exact, and the float32 square root equals the rounded
    float64 one, so the values equal the full transform's.
    """
    nb = 8
    ext = np.concatenate([np.repeat(mask_last[:, :, :1], nb, axis=2), mask_last], axis=2)
    ext = np.pad(ext, ((1, 1), (1, 1), (0, 1)))
    if max_mm is None:
        d = ndimage.distance_transform_edt(ext, sampling=spacing_last)
        return d[1:-1, 1:-1, nb:-1].astype(np.float32)
    h = [float(x) for x in spacing_last]
    kw = [int(math.floor(float(max_mm) / x + 1e-9)) for x in h]
    c2 = [[np.float32((d * x) ** 2) for d in range(k + 1)] for k, x in zip(kw, h, strict=True)]
    out = np.zeros(mask_last.shape, dtype=np.float32)
    if not mask_last.any():
        return out
    # the mask's bounding box plus one air voxel each side (a farther air voxel is never
    # nearer than the box's air face): voxels outside it are air, depth 0
    box = []
    for ax in range(3):
        hit = np.flatnonzero(ext.any(axis=tuple(a for a in range(3) if a != ax)))
        box.append((max(int(hit[0]) - 1, 0), min(int(hit[-1]) + 2, ext.shape[ax])))
    ext = ext[box[0][0] : box[0][1], box[1][0] : box[1][1], box[2][0] : box[2][1]]
    # the box in output coordinates (ext is out shifted by 1, 1, nb)
    ob = [(box[0][0] - 1, box[0][1] - 1), (box[1][0] - 1, box[1][1] - 1)]
    ob.append((box[2][0] - nb, box[2][1] - nb))
    n0 = ext.shape[0]
    inf = np.float32(np.inf)
    for a in range(0, n0, chunk):  # output rows a..b-1 of the box, in bounded chunks
        b = min(a + chunk, n0)
        lo, hi = max(a - kw[0], 0), min(b + kw[0], n0)
        e = ext[lo:hi]
        # along the slice axis: squared distance to the nearest air voxel in the window
        g = np.where(e, inf, np.float32(0))
        air = ~e
        for d in range(1, kw[2] + 1):
            c = c2[2][d]
            gv = g[:, :, :-d]
            np.copyto(gv, c, where=air[:, :, d:] & (gv > c))
            gv = g[:, :, d:]
            np.copyto(gv, c, where=air[:, :, :-d] & (gv > c))
        del air
        # along axis 1
        f = g.copy()
        tmp = np.empty_like(g)
        for d in range(1, kw[1] + 1):
            c = c2[1][d]
            np.add(g[:, d:], c, out=tmp[:, :-d])
            np.minimum(f[:, :-d], tmp[:, :-d], out=f[:, :-d])
            np.add(g[:, :-d], c, out=tmp[:, d:])
            np.minimum(f[:, d:], tmp[:, d:], out=f[:, d:])
        del g, tmp
        # along axis 0, for the output rows only
        o = a - lo
        q = f[o : o + (b - a)].copy()
        for d in range(1, kw[0] + 1):
            c = c2[0][d]
            t1 = min(b - a, hi - lo - o - d)  # rows with a neighbour d below
            if t1 > 0:
                np.minimum(q[:t1], f[o + d : o + d + t1] + c, out=q[:t1])
            t0 = max(0, d - o)  # rows with a neighbour d above
            if t0 < b - a:
                np.minimum(q[t0:], f[o - d + t0 : o - d + (b - a)] + c, out=q[t0:])
        del f
        np.sqrt(q, out=q)
        # the box rows / columns / slices that are voxels of the output
        r0, r1 = max(ob[0][0] + a, 0), min(ob[0][0] + b, out.shape[0])
        c0, c1 = max(ob[1][0], 0), min(ob[1][1], out.shape[1])
        k0, k1 = max(ob[2][0], 0), min(ob[2][1], out.shape[2])
        if r1 > r0 and c1 > c0 and k1 > k0:
            out[r0:r1, c0:c1, k0:k1] = q[
                r0 - ob[0][0] - a : r1 - ob[0][0] - a,
                c0 - ob[1][0] : c1 - ob[1][0],
                k0 - ob[2][0] : k1 - ob[2][0],
            ]
    return out
