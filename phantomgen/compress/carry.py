"""Carrying fine surfaces with a finite-element displacement field.

The FE compression model solves on a tetrahedral mesh built from a coarsened
copy of the outer breast surface, but the phantom is its fine tissue surfaces
(hundreds of thousands of vertices).  Each fine vertex is located once in the
*undeformed* tet mesh and given its barycentric coordinates there; the moved
vertex is then ``sum_i bary_i (node_i + u_i)``.  Inside a linear tet that is
exactly how the FE solution interpolates, so the carried surfaces follow the
computed deformation and nothing else.

The fine outer surface is not the tet mesh's boundary, so a few vertices lie
just outside the mesh (typically under 1-2 mm).  They use the affine map of the
nearest tet -- the one owning the nearest boundary face -- i.e. their
barycentric coordinates w.r.t. that tet, some negative.  An affine displacement
field is therefore reproduced exactly everywhere, inside or out.

Point location is vectorized NumPy / SciPy, chunked so memory stays bounded
(no Python loop over points or tets; loops run over chunks and a few rounds):

1. candidates: the ``k`` tets with the nearest centroids (k-d tree); the
   barycentric coordinates of all (point, candidate) pairs come at once from
   each tet's precomputed inverse edge matrix, and the candidate whose smallest
   coordinate is largest wins if that coordinate is ``>= -tol``;
2. points not found: a few steps of the face-to-face walk from that candidate
   (cross the face opposite the most negative coordinate), all points at once;
3. points still not found: *every* tet whose bounding box holds the point (a
   uniform grid of bins over the tet boxes, then a box test, then barycentric
   coordinates).  This round is complete, so a point left now is outside the
   mesh, also where the mesh is not convex;
4. outside points: the nearest boundary face by exact point-triangle distance
   (k-d tree candidates on the face centroids, ``k`` grown until the centroid
   bound proves no unseen face can be closer); its tet gives the extrapolation.
   The work grows with the distance outside (about the number of faces within
   that distance), small for the 1-2 mm of a fine outer surface.

All lengths are in the units of the node coordinates (mm).  Inputs are never
modified.  Locate the points of all surfaces in one call: the set-up (tet
inverses, trees, boundary faces) is then paid once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from phantomgen.core.errors import PhantomgenError


class CarryError(PhantomgenError):
    """Points or fields that cannot be carried through the mesh."""

__all__ = ["PointLocation", "carry_points", "locate_points", "tet_barycentric"]

#: Points handled at once (bounds the (point, candidate) work arrays).
_CHUNK = 32_768
#: Nearest tet centroids tried per point in the first round.
_K_NEAREST = 4
#: Steps of the face-to-face walk from the best first-round candidate.
_WALK_STEPS = 6
#: (point, tet) pairs evaluated at once in the exhaustive bin round.
_PAIR_CHUNK = 250000
#: First number of nearest boundary-face centroids tried for an outside point (then x4).
_K_FACES = 32
#: A tet is degenerate when |det(edges)| <= this * (mesh extent)^3 (as in fem.mesh).
_DEGENERATE_REL_DET = 6e-14
#: Bin size of the exhaustive round, as a fraction of the median tet bounding-box extent.
_BIN_SIZE = 0.5
#: Bin registrations allowed per tet before the bins are made coarser.
_MAX_BINS_PER_TET = 64
#: Faces of a tet opposite each corner (outward for positive tets, as in fem.mesh).
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


@dataclass(frozen=True)
class PointLocation:
    """Where each point lies in a tet mesh.

    Attributes
    ----------
    tet : (p,) int64 ndarray
        Containing tet of each point; for a point outside the mesh the tet that
        owns the nearest boundary face (whose affine map extrapolates it).
    bary : (p, 4) float64 ndarray
        Barycentric coordinates in ``tet`` (rows sum to 1; all ``>= -tol``
        inside, some negative outside), so that
        ``point = sum_i bary[:, i] * nodes[tets[tet, i]]``.
    inside : (p,) bool ndarray
        The point is in the mesh (up to the location tolerance).
    distance_mm : (p,) float64 ndarray
        0 inside; outside, the exact distance from the point to the mesh, which
        is also its distance to ``tet`` (the nearest point of the solid mesh is
        on the nearest boundary face, a face of ``tet``), mm.

    The arrays are stored read-only.
    """

    tet: np.ndarray
    bary: np.ndarray
    inside: np.ndarray
    distance_mm: np.ndarray

    def __post_init__(self):
        tet = _readonly(self.tet, np.int64)
        bary = _readonly(self.bary, np.float64)
        inside = _readonly(self.inside, bool)
        dist = _readonly(self.distance_mm, np.float64)
        p = len(tet)
        if tet.shape != (p,) or bary.shape != (p, 4) or inside.shape != (p,) or dist.shape != (p,):
            raise CarryError(
                "PointLocation needs tet (p,), bary (p, 4), inside (p,), distance_mm (p,); got "
                f"{tet.shape}, {bary.shape}, {inside.shape}, {dist.shape}"
            )
        for name, value in (
            ("tet", tet),
            ("bary", bary),
            ("inside", inside),
            ("distance_mm", dist),
        ):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.tet)

    @property
    def n_outside(self) -> int:
        """Number of points outside the mesh (extrapolated)."""
        return int(np.count_nonzero(~self.inside))


# --------------------------------------------------------------------------- validation


def _readonly(a, dtype) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.flags.writeable = False
    return a


def _as_points(a, name: str, n: int | None = None, shape: str = "(p, 3)") -> np.ndarray:
    """Finite float64 (n, 3) array (no copy when already one)."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and len(a) != n):
        want = shape if n is None else f"({n}, 3)"
        raise CarryError(f"{name} must be {want} float, got shape {a.shape}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise CarryError(
            f"{name}: NaN or inf in {int(bad.sum())} rows (first: row "
            f"{int(np.flatnonzero(bad)[0])}); clean them first"
        )
    return a


def _as_mesh(nodes, tets) -> tuple[np.ndarray, np.ndarray]:
    """Validated float64 (n, 3) nodes and int64 (m, 4) tets."""
    nodes = _as_points(nodes, "nodes", shape="(n, 3)")
    t = np.asarray(tets)
    if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
        raise CarryError(f"tets must be (m, 4) with m >= 1, got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise CarryError(f"tets must be integer node ids, got dtype {t.dtype}")
    t = t.astype(np.int64, copy=False)
    bad = ((t < 0) | (t >= len(nodes))).any(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise CarryError(
            f"{int(bad.sum())} tets reference node ids outside 0..{len(nodes) - 1} "
            f"(first: tet {first} = {t[first].tolist()})"
        )
    return nodes, t


# --------------------------------------------------------------------------- barycentric kernel


def _edge_inverses(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corner 0 (m, 3) and inverse edge matrix (m, 3, 3) of each tet.

    ``bary[1:] = inv @ (x - corner0)``.  Degenerate tets (no inverse) are errors.
    """
    x = nodes[tets]
    edges = (x[:, 1:] - x[:, :1]).transpose(0, 2, 1)  # columns: x1 - x0, x2 - x0, x3 - x0
    det = np.linalg.det(edges)
    extent = float(np.ptp(nodes, axis=0).max()) if len(nodes) else 0.0
    tiny = np.abs(det) <= _DEGENERATE_REL_DET * extent**3
    if tiny.any():
        raise CarryError(
            f"{int(tiny.sum())} degenerate (zero-volume) tets, first "
            f"{np.flatnonzero(tiny)[:5].tolist()}; barycentric coordinates are undefined there"
        )
    return x[:, 0], np.linalg.inv(edges)


def _bary(corner0: np.ndarray, inv: np.ndarray, tet_ids: np.ndarray, points: np.ndarray):
    """(..., 4) barycentric coordinates of ``points`` (..., 3) in tets ``tet_ids`` (...)."""
    lam = np.einsum("...ij,...j->...i", inv[tet_ids], points - corner0[tet_ids])
    return np.concatenate([1.0 - lam.sum(axis=-1, keepdims=True), lam], axis=-1)


def tet_barycentric(nodes, tets, tet_ids, points) -> np.ndarray:
    """Barycentric coordinates of each point in a given tet.

    Parameters
    ----------
    nodes : (n, 3) float
        Node coordinates, mm.
    tets : (m, 4) int
        Node ids of each tet.
    tet_ids : (p,) int
        Tet of each point (need not contain it: outside, some coordinates are negative).
    points : (p, 3) float
        Points, mm.

    Returns
    -------
    bary : (p, 4) float64 ndarray
        ``bary`` with rows summing to 1 and ``sum_i bary[:, i] * nodes[tets[tet_ids, i]]
        == points``.
    """
    nodes, tets = _as_mesh(nodes, tets)
    points = _as_points(points, "points")
    ids = np.asarray(tet_ids)
    if ids.shape != (len(points),) or not np.issubdtype(ids.dtype, np.integer):
        raise CarryError(f"tet_ids must be ({len(points)},) int, got {ids.shape} {ids.dtype}")
    if ((ids < 0) | (ids >= len(tets))).any():
        raise CarryError(f"tet_ids must lie in 0..{len(tets) - 1}")
    used, local = np.unique(ids, return_inverse=True)
    corner0, inv = _edge_inverses(nodes, tets[used])
    return _bary(corner0, inv, local.reshape(-1), points)


# --------------------------------------------------------------------------- inside: candidates


def _best_of(bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the candidate with the largest smallest coordinate along axis -2, and that min."""
    score = bary.min(axis=-1)
    best = score.argmax(axis=-1)
    return best, np.take_along_axis(score, best[..., None], axis=-1)[..., 0]


def _nearest_centroid_round(corner0, inv, centroids, points, tol, chunk):
    """First round: best of the ``_K_NEAREST`` tets with the nearest centroids.

    Returns tet (p,) int64, bary (p, 4), found (p,) bool.
    """
    p = len(points)
    k = min(_K_NEAREST, len(centroids))
    tree = cKDTree(centroids)
    tet = np.zeros(p, np.int64)
    bary = np.zeros((p, 4))
    found = np.zeros(p, bool)
    for s in range(0, p, chunk):  # a few dozen chunks: bounds the (chunk, k, 3, 3) gather
        pts = points[s : s + chunk]
        _, cand = tree.query(pts, k=k, workers=-1)
        cand = cand.reshape(len(pts), k)
        b = _bary(corner0, inv, cand, pts[:, None, :])
        best, score = _best_of(b)
        rows = np.arange(len(pts))
        tet[s : s + chunk] = cand[rows, best]
        bary[s : s + chunk] = b[rows, best]
        found[s : s + chunk] = score >= -tol
    return tet, bary, found


def _bin_grid(nodes: np.ndarray, tets: np.ndarray, tol: float):
    """Uniform bins over the tets' bounding boxes: every tet is listed in each bin its box meets.

    Bins of half the median box extent: a point then meets fewer tets than with larger bins,
    for about 17 registrations per tet.  The boxes are padded so that a point with smallest
    barycentric coordinate ``>= -tol`` is in its tet's box.

    Returns (lo, hi (m, 3) padded boxes, origin (3,), bin size, dims (3,),
    sorted unique bin keys, CSR starts, tet ids).
    """
    x = nodes[tets]
    lo, hi = x.min(axis=1), x.max(axis=1)
    del x
    pad = (hi - lo).max(axis=1, keepdims=True) * (4.0 * tol + 1e-12)
    lo, hi = lo - pad, hi + pad
    origin = lo.min(axis=0)
    size = _BIN_SIZE * float(np.median((hi - lo).max(axis=1)))
    while True:  # coarsen until registrations are bounded (a few rounds at most)
        dims = np.floor((hi.max(axis=0) - origin) / size).astype(np.int64) + 1
        ilo = np.floor((lo - origin) / size).astype(np.int64)
        span = np.floor((hi - origin) / size).astype(np.int64) - ilo + 1
        count = span.prod(axis=1)
        if count.sum() <= _MAX_BINS_PER_TET * len(tets) and float(np.prod(dims)) < 2.0**62:
            break
        size *= 2.0
    keys, owners = [], []
    for s in range(0, len(tets), _CHUNK):  # tet chunks bound the temporaries
        cnt, sp, il = count[s : s + _CHUNK], span[s : s + _CHUNK], ilo[s : s + _CHUNK]
        owner = np.repeat(np.arange(len(cnt)), cnt)
        local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        sx, sy = sp[owner, 0], sp[owner, 1]
        # Bin (i, j, k) of registration `local` of a tet, folded into one int64 key in place.
        key = il[owner, 0] + local % sx
        key *= dims[1]
        key += il[owner, 1] + (local // sx) % sy
        key *= dims[2]
        key += il[owner, 2] + local // (sx * sy)
        keys.append(key)
        owners.append((owner + s).astype(np.int32 if len(tets) < 2**31 else np.int64))
    key = np.concatenate(keys)
    del keys
    order = np.argsort(key)
    key = key[order]
    owner = np.concatenate(owners)[order]
    del order, owners
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    return lo, hi, origin, size, dims, key[starts], np.append(starts, len(key)), owner


def _bin_round(nodes, tets, corner0, inv, points, tol):
    """Exhaustive round: the best of all tets whose (padded) bounding box holds the point.

    Complete (a tet containing a point has a box holding it), so a point not
    found here is outside the mesh.  Returns tet (p,) int64, bary (p, 4), found (p,) bool.
    """
    p = len(points)
    tet = np.zeros(p, np.int64)
    bary = np.zeros((p, 4))
    found = np.zeros(p, bool)
    if p == 0:
        return tet, bary, found
    lo, hi, origin, size, dims, keys, starts, members = _bin_grid(nodes, tets, tol)
    # Clipped before the cast: far points must not overflow (they are off the grid anyway).
    ijk = np.clip(np.floor((points - origin) / size), -1, dims).astype(np.int64)
    in_grid = ((ijk >= 0) & (ijk < dims)).all(axis=1)
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    pos = np.clip(np.searchsorted(keys, key), 0, len(keys) - 1)
    hit = in_grid & (keys[pos] == key)
    first = np.where(hit, starts[pos], 0)
    n_cand = np.where(hit, starts[pos + 1] - starts[pos], 0)
    # Split the points so each slice has about _PAIR_CHUNK pairs (one point may exceed it).
    csum = np.cumsum(n_cand)
    cuts = np.unique(np.searchsorted(csum, np.arange(_PAIR_CHUNK, csum[-1], _PAIR_CHUNK)))
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, p], strict=True):  # a few slices
        idx = np.arange(a, b)[n_cand[a:b] > 0]
        if idx.size == 0:
            continue
        cnt = n_cand[idx]
        pair_pt = np.repeat(idx, cnt)
        cand = members[np.repeat(first[idx] - (np.cumsum(cnt) - cnt), cnt) + np.arange(cnt.sum())]
        q = points[pair_pt]
        # Cheap box test first: only a few of a bin's tets have a box holding the point.
        keep = ((lo[cand] <= q) & (q <= hi[cand])).all(axis=1)
        pair_pt, cand, q = pair_pt[keep], cand[keep], q[keep]
        if pair_pt.size == 0:
            continue
        lam = _bary(corner0, inv, cand, q)
        score = lam.min(axis=1)
        seg = np.flatnonzero(np.r_[True, pair_pt[1:] != pair_pt[:-1]])  # pairs grouped by point
        top = np.maximum.reduceat(score, seg)
        pt = pair_pt[seg]
        is_top = score == np.repeat(top, np.diff(np.r_[seg, len(score)]))
        pick = np.flatnonzero(is_top)[np.unique(pair_pt[is_top], return_index=True)[1]]
        tet[pt], bary[pt], found[pt] = cand[pick], lam[pick], top >= -tol
    return tet, bary, found


def _neighbours(tets: np.ndarray) -> np.ndarray:
    """(m, 4) int64: the tet across the face opposite each corner, -1 on the boundary."""
    key = np.sort(tets[:, _TET_FACES].reshape(-1, 3), axis=1)  # row 4 t + c: tet t, corner c
    order = np.lexsort(key.T[::-1])
    ks = key[order]
    same = np.flatnonzero((ks[1:] == ks[:-1]).all(axis=1))  # a shared face: rows i, i + 1
    nbr = np.full(4 * len(tets), -1, np.int64)
    nbr[order[same]] = order[same + 1] // 4
    nbr[order[same + 1]] = order[same] // 4
    return nbr.reshape(-1, 4)


def _walk(corner0, inv, nbr, points, tet, bary, todo, tol):
    """Walk the points ``todo`` from their tets towards the containing one, in place.

    Each step crosses the face opposite the most negative coordinate (the
    greedy visibility walk); a point stops when found, or at the boundary, or
    after ``_WALK_STEPS``.  Returns (p,) bool: found.
    """
    found = np.zeros(len(points), bool)
    for _ in range(_WALK_STEPS):  # a few steps: the start is one of the nearest tets
        if todo.size == 0:
            break
        nxt = nbr[tet[todo], bary[todo].argmin(axis=1)]
        todo = todo[nxt >= 0]  # the others left through the boundary: the bin round decides
        tet[todo] = nxt[nxt >= 0]
        bary[todo] = _bary(corner0, inv, tet[todo], points[todo])
        ok = bary[todo].min(axis=1) >= -tol
        found[todo[ok]] = True
        todo = todo[~ok]
    return found


# --------------------------------------------------------------------------- outside: boundary


def _boundary_faces_with_owner(tets: np.ndarray, nbr: np.ndarray | None = None):
    """Faces used by one tet only, (f, 3) int64, and the tet owning each, (f,) int64."""
    nbr = _neighbours(tets) if nbr is None else nbr
    rows = np.flatnonzero(nbr.reshape(-1) < 0)
    return tets[:, _TET_FACES].reshape(-1, 3)[rows], rows // 4


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (..., 3) arrays (cheaper than a reduction over a length-3 axis)."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def _triangle_distance(p, a, ab, ac, e11, e12, e22) -> np.ndarray:
    """Exact distance from ``p`` to the triangle ``(a, a + ab, a + ac)`` (Ericson's regions).

    ``p, a, ab, ac`` are (..., 3) and ``e11 = ab.ab, e12 = ab.ac, e22 = ac.ac`` are (...),
    all broadcast.  The closest point is ``a + s ab + t ac``; each Voronoi region of the
    triangle fixes ``(s, t)``, so only scalars are selected.
    """
    ap = p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = d1 - e11, d2 - e12  # ab.(p - b), ac.(p - b)
    d5, d6 = d1 - e12, d2 - e22  # ab.(p - c), ac.(p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN only in regions not selected
        s, t = vb / (va + vb + vc), vc / (va + vb + vc)  # interior
        # Regions in reverse order of Ericson's tests, so the first test that holds wins.
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        s, t = np.where(bc, 1.0 - w, s), np.where(bc, w, t)
        w = d2 / (d2 - d6)
        ca = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        s, t = np.where(ca, 0.0, s), np.where(ca, w, t)
        vtx_c = (d6 >= 0) & (d5 <= d6)
        s, t = np.where(vtx_c, 0.0, s), np.where(vtx_c, 1.0, t)
        w = d1 / (d1 - d3)
        ab_edge = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        s, t = np.where(ab_edge, w, s), np.where(ab_edge, 0.0, t)
        vtx_b = (d3 >= 0) & (d4 <= d3)
        s, t = np.where(vtx_b, 1.0, s), np.where(vtx_b, 0.0, t)
        vtx_a = (d1 <= 0) & (d2 <= 0)
        s, t = np.where(vtx_a, 0.0, s), np.where(vtx_a, 0.0, t)
    r = ap - s[..., None] * ab - t[..., None] * ac
    return np.sqrt(_dot(r, r))


def _nearest_boundary_face(nodes, faces, points, chunk: int = _CHUNK):
    """Exact nearest face of a triangle set for each point.

    Parameters
    ----------
    nodes : (n, 3) float
        Vertex coordinates, mm.
    faces : (f, 3) int
        Triangles (any orientation, non-degenerate).
    points : (p, 3) float
        Query points, mm.
    chunk : int
        (point, face) pairs evaluated at once.

    Returns
    -------
    face : (p,) int64 ndarray
        Index of a nearest face (ties: any one).
    distance : (p,) float64 ndarray
        Exact distance to it, mm.
    """
    tri = nodes[faces]
    a, ab, ac = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    geometry = (a, ab, ac, _dot(ab, ab), _dot(ab, ac), _dot(ac, ac))
    cen = tri.mean(axis=1)
    # No face is nearer than (centroid distance - largest centroid-to-corner distance).
    reach = float(np.linalg.norm(tri - cen[:, None], axis=2).max())
    tree = cKDTree(cen)
    face = np.zeros(len(points), np.int64)
    dist = np.full(len(points), np.inf)

    def nearest_of(idx: np.ndarray, k: int) -> np.ndarray:
        """Best of the k nearest centroids for points idx (in place); (len(idx),) k-th distance."""
        kth = np.empty(len(idx))
        step = max(1, chunk // k)
        for s in range(0, len(idx), step):  # chunks of about `chunk` (point, face) pairs
            sel = idx[s : s + step]
            dc, cand = tree.query(points[sel], k=k, workers=-1)
            dc, cand = dc.reshape(len(sel), k), cand.reshape(len(sel), k)
            d = _triangle_distance(points[sel][:, None, :], *(g[cand] for g in geometry))
            j = d.argmin(axis=1)
            rows = np.arange(len(sel))
            better = d[rows, j] < dist[sel]
            face[sel[better]], dist[sel[better]] = cand[rows, j][better], d[rows, j][better]
            kth[s : s + step] = dc[:, -1]
        return kth

    k = min(_K_FACES, len(faces))
    todo = np.arange(len(points))
    kth = nearest_of(todo, k)
    # A face nearer than the best so far has its centroid within best + reach: count those,
    # and query that many (rounded up to a power of 2, so a handful of distinct k).
    todo = todo[(k < len(faces)) & (kth - reach < dist)]
    if todo.size:
        need = tree.query_ball_point(points[todo], dist[todo] + reach, return_length=True)
        need = np.minimum(2 ** np.ceil(np.log2(np.maximum(need, k + 1))), len(faces)).astype(int)
        for kk in np.unique(need):  # distinct powers of 2: a few
            nearest_of(todo[need == kk], int(kk))
    return face, dist


# --------------------------------------------------------------------------- public API


def locate_points(nodes, tets, points, *, tol: float = 1e-9, chunk: int = _CHUNK) -> PointLocation:
    """Locate points in an (undeformed) tet mesh; extrapolate those outside it.

    Parameters
    ----------
    nodes : (n, 3) float
        Node coordinates, mm.
    tets : (m, 4) int
        Node ids of each tet (non-degenerate; orientation does not matter).
    points : (p, 3) float
        Points to locate, mm (e.g. the vertices of all fine surfaces, stacked).
    tol : float
        A point is inside a tet when its smallest barycentric coordinate is
        ``>= -tol`` (dimensionless: a fraction of the tet's height), so points
        on shared faces or on the boundary are found.
    chunk : int
        Points handled at once; bounds the work arrays (about 1 kB per point of
        chunk; the mesh set-up takes about 1 kB per tet).

    Returns
    -------
    PointLocation
        Tet, barycentric coordinates, inside flag and distance to the mesh of
        each point.  Inside, the tet contains the point (on a shared face or
        edge: any of the tets that hold it).  Outside, it is the
        tet owning the nearest boundary face (exact point-triangle distance),
        and ``bary`` extrapolates its affine map.

    Raises
    ------
    ValueError
        Wrong shapes, NaN / inf coordinates, node ids out of range,
        degenerate tets, or a non-positive ``chunk``.
    """
    nodes, tets = _as_mesh(nodes, tets)
    points = _as_points(points, "points")
    if int(chunk) < 1:
        raise CarryError(f"chunk must be a positive number of points, got {chunk!r}")
    if not np.isfinite(tol) or tol < 0:
        raise CarryError(f"tol must be a non-negative number, got {tol!r}")
    chunk = int(chunk)
    corner0, inv = _edge_inverses(nodes, tets)
    centroids = nodes[tets].mean(axis=1)
    tet, bary, inside = _nearest_centroid_round(corner0, inv, centroids, points, tol, chunk)

    nbr = None
    rest = np.flatnonzero(~inside)
    if rest.size:
        nbr = _neighbours(tets)
        inside |= _walk(corner0, inv, nbr, points, tet, bary, rest, tol)
        rest = np.flatnonzero(~inside)
    if rest.size:
        t2, b2, f2 = _bin_round(nodes, tets, corner0, inv, points[rest], tol)
        hit = rest[f2]
        tet[hit], bary[hit], inside[hit] = t2[f2], b2[f2], True

    distance = np.zeros(len(points))
    out = np.flatnonzero(~inside)
    if out.size:
        faces, owner = _boundary_faces_with_owner(tets, nbr)
        face, distance[out] = _nearest_boundary_face(nodes, faces, points[out], chunk)
        tet[out] = owner[face]
        bary[out] = _bary(corner0, inv, tet[out], points[out])
    return PointLocation(tet, bary, inside, distance)


def carry_points(
    nodes, tets, displacement, points, *, location: PointLocation | None = None
) -> tuple[np.ndarray, PointLocation]:
    """Move points with a nodal displacement field by barycentric interpolation.

    Parameters
    ----------
    nodes : (n, 3) float
        Undeformed node coordinates, mm.
    tets : (m, 4) int
        Node ids of each tet.
    displacement : (n, 3) float
        Nodal displacement, mm (e.g. the FE solution).
    points : (p, 3) float
        Points in the undeformed configuration, mm.
    location : PointLocation, optional
        ``locate_points(nodes, tets, points)`` computed before (reuse it to
        carry the same points by several fields).  Checked against ``points``.

    Returns
    -------
    moved : (p, 3) float64 ndarray
        ``sum_i bary_i (nodes + displacement)[tets[tet, i]]``, mm; points
        outside the mesh follow the affine map of their nearest tet.
    location : PointLocation
        The location used.

    Raises
    ------
    ValueError
        Bad shapes or values, or a ``location`` that does not belong to these
        points and this mesh.
    """
    nodes, tets = _as_mesh(nodes, tets)
    u = _as_points(displacement, "displacement", len(nodes))
    points = _as_points(points, "points")
    if location is None:
        location = locate_points(nodes, tets, points)
    if len(location) != len(points):
        raise CarryError(f"location has {len(location)} points, points has {len(points)}")
    if len(points) and not ((location.tet >= 0) & (location.tet < len(tets))).all():
        raise CarryError(f"location.tet must lie in 0..{len(tets) - 1}: it is for another mesh")
    corners = tets[location.tet]
    recon = _interpolate(location.bary, corners, nodes)
    # The reused coordinates must reproduce the points (else: other points or another mesh).
    extent = float(np.ptp(nodes, axis=0).max())
    err = np.linalg.norm(recon - points, axis=1)
    bad = err > 1e-6 * (extent + location.distance_mm)
    if bad.any():
        raise CarryError(
            f"location does not match these points and this mesh: {int(bad.sum())} points are "
            f"off by up to {err.max():.3g} mm; recompute it with locate_points"
        )
    return _interpolate(location.bary, corners, nodes + u), location


def _interpolate(bary: np.ndarray, corners: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(p, 3) ``sum_i bary[:, i] * x[corners[:, i]]`` (one corner at a time: no (p, 4, 3) temp)."""
    out = bary[:, :1] * x[corners[:, 0]]
    for i in range(1, 4):  # the four corners
        out += bary[:, i : i + 1] * x[corners[:, i]]
    return out
