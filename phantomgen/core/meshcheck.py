"""Validation of closed triangle surfaces and of their nesting in a phantom.

A phantom surface must be a closed, consistently and outward-oriented,
edge- and vertex-manifold triangle mesh without degenerate faces or
self-intersections, and every surface must lie inside its parent.  The checks
are vectorized NumPy / SciPy (no Python loop over faces, edges or vertices):

* topology from the sorted half-edge list (:func:`surface_problems`);
* orientation from the signed volume of each connected component and the
  generalized winding number just in front of / behind one face of it;
* intersections from bounding-box candidates (k-d trees on the box centres,
  one per face-size class) followed by an exact separating-axis
  triangle-triangle test run on all candidate pairs at once, in chunks
  (:func:`self_intersecting_pairs`, :func:`surfaces_intersect`);
* containment from the generalized winding number (:func:`points_inside`).

All lengths are in the units of the vertex coordinates (mm in a phantom).
Inputs are never modified.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from itertools import chain
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import PhantomFormatError, Surface, SurfacePhantom


class MeshCheckError(PhantomgenError):
    """A mesh given to a check in a shape the check cannot read."""


__all__ = [
    "check_surface",
    "mesh_arrays",
    "nesting_problems",
    "points_inside",
    "self_intersecting_pairs",
    "surface_problems",
    "surfaces_intersect",
    "validate_phantom",
    "validate_surface",
]

#: Candidate pairs tested at once by the exact triangle-triangle kernel.
_CHUNK = 200_000
#: Face-size classes for candidates: radius steps of 2**_SIZE_CLASS_STEP, at most this many.
_N_SIZE_CLASSES = 24
_SIZE_CLASS_STEP = 0.5
#: Cross-class queries with at most this many faces on one side go point by point.
_SMALL_CLASS = 4000
#: Size classes are merged upwards until a group holds this fraction of the faces.
_MERGE_FRACTION = 0.1
#: A face is degenerate when |e1 x e2| <= this * (longest edge)^2 (sine of its largest angle).
_DEGENERATE_REL_AREA = 1e-12


# --------------------------------------------------------------------------- helpers


def _as_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Float64 (n, 3) vertices and int64 (m, 3) faces (copies only when needed)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshCheckError(f"vertices must be (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshCheckError(f"faces must be (m, 3), got {f.shape}")
    return v, f


def _half_edges(faces: np.ndarray):
    """Half-edge table of an (m, 3) face array.

    Half-edge ``h = 3 * face + corner`` runs from ``faces[face, corner]`` to
    ``faces[face, (corner + 1) % 3]``.

    Returns
    -------
    src, dst : (3m,) int64 ndarray
        Start and end vertex of each half-edge.
    edge : (3m,) int64 ndarray
        Index of the undirected edge of each half-edge (into ``count``).
    first : (3m,) int64 ndarray
        A representative half-edge (the first) of the same undirected edge.
    count : (e,) int64 ndarray
        Number of half-edges (face uses) of each undirected edge.
    """
    src = faces.reshape(-1)
    dst = faces[:, [1, 2, 0]].reshape(-1)
    lo = np.minimum(src, dst)
    hi = np.maximum(src, dst)
    n = int(faces.max()) + 1 if faces.size else 1
    key = lo * n + hi
    _, first_idx, edge, count = np.unique(
        key, return_index=True, return_inverse=True, return_counts=True
    )
    return src, dst, edge.reshape(-1), first_idx[edge.reshape(-1)], count


def _used_vertices(n: int, faces: np.ndarray) -> np.ndarray:
    """(n,) bool: the vertex is referenced by some face."""
    used = np.zeros(n, bool)
    used[faces.reshape(-1)] = True
    return used


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3, 3) float64 corner coordinates."""
    return vertices[faces]


def _fmt_point(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in p) + ")"


# --------------------------------------------------------------------------- intersections


def _size_classes(h: np.ndarray, hmax: float) -> np.ndarray:
    """Class 0 for the largest boxes, -1 for 2**-_SIZE_CLASS_STEP smaller, ... (clipped)."""
    rel = np.where(h > 0, h, 0.0) / hmax if hmax > 0 else np.zeros(len(h))
    with np.errstate(divide="ignore"):
        cls = np.floor(np.log2(rel) / _SIZE_CLASS_STEP)
    cls = np.nan_to_num(cls, nan=-_N_SIZE_CLASSES, neginf=-_N_SIZE_CLASSES)
    return np.clip(cls, 1 - _N_SIZE_CLASSES, 0).astype(np.int64)


def _class_trees(cen: np.ndarray, h: np.ndarray, hmax: float):
    """[(face indices, class max half-size, cKDTree of their box centres)] per class.

    Classes are merged upwards (into the next larger size) until a group holds
    at least _MERGE_FRACTION of the faces, so a tail of small slivers does not
    cost a tree query per class pair (its faces are then searched with the
    larger radius, which costs little because they are few).
    """
    cls = _size_classes(h, hmax)
    ks = np.unique(cls)
    groups, pending = [], np.empty(0, np.int64)
    for n, k in enumerate(ks):  # at most _N_SIZE_CLASSES iterations, small to large
        pending = np.concatenate([pending, np.flatnonzero(cls == k)])
        if n + 1 < len(ks) and len(pending) < _MERGE_FRACTION * len(cls):
            continue
        groups.append(pending)
        pending = np.empty(0, np.int64)
    return [(idx, float(h[idx].max()), cKDTree(cen[idx])) for idx in groups]


def _cross_pairs(ta: cKDTree, tb: cKDTree, rad: float) -> np.ndarray:
    """(k, 2) local index pairs (in a, in b) of points within Chebyshev distance ``rad``."""
    if min(ta.n, tb.n) > _SMALL_CLASS:
        s = ta.sparse_distance_matrix(tb, rad, p=np.inf, output_type="ndarray")
        return np.column_stack([s["i"], s["j"]])
    swap = ta.n > tb.n
    small, big = (tb, ta) if swap else (ta, tb)
    hits = big.query_ball_point(small.data, rad, p=np.inf)  # one list per point of small
    n = np.fromiter(map(len, hits), np.int64, len(hits))
    j = np.fromiter(chain.from_iterable(hits), np.int64, int(n.sum()))
    p = np.column_stack([np.repeat(np.arange(len(hits), dtype=np.int64), n), j])
    return p[:, ::-1] if swap else p


def _shares_vertex(fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    """(k,) bool: faces ``fa[i]`` and ``fb[i]`` (both (k, 3)) have a vertex index in common."""
    out = np.zeros(len(fa), bool)
    for x in range(3):
        for y in range(3):
            out |= fa[:, x] == fb[:, y]
    return out


def _box_pairs(lo1, hi1, lo2=None, hi2=None, faces=None) -> np.ndarray:
    """Face pairs whose closed axis-aligned bounding boxes overlap.

    Parameters
    ----------
    lo1, hi1 : (m1, 3) float ndarray
        Box corners of the faces of mesh 1.
    lo2, hi2 : (m2, 3) float ndarray, optional
        Those of mesh 2; without them, pairs ``i < j`` within mesh 1.
    faces : (m1, 3) int ndarray, optional
        With a single mesh: drop the pairs of faces that share a vertex.

    Returns
    -------
    (k, 2) int64 ndarray
        Candidate pairs, in no particular order.

    Notes
    -----
    Boxes are grouped in classes of similar size (max half-extent within a
    factor 2**_SIZE_CLASS_STEP); for each pair of classes a k-d tree on the box
    centres finds the pairs within Chebyshev distance of the sum of the class
    maxima, a superset of the overlapping boxes, which the exact box test then
    filters (in chunks, to bound memory).
    """
    self_pairs = lo2 is None
    if self_pairs:
        lo2, hi2 = lo1, hi1
    if len(lo1) == 0 or len(lo2) == 0:
        return np.empty((0, 2), np.int64)
    c1, h1 = (lo1 + hi1) / 2, ((hi1 - lo1) / 2).max(axis=1)
    c2, h2 = (lo2 + hi2) / 2, ((hi2 - lo2) / 2).max(axis=1)
    hmax = float(max(h1.max(), h2.max()))
    scale = float(max(np.abs(lo1).max(), np.abs(hi1).max(), np.abs(lo2).max(), np.abs(hi2).max()))
    slack = 1e-9 * scale + 1e-300
    t1 = _class_trees(c1, h1, hmax)
    t2 = t1 if self_pairs else _class_trees(c2, h2, hmax)
    parts = [np.empty((0, 2), np.int64)]
    for a, (ia, ha, ta) in enumerate(t1):
        for b, (ib, hb, tb) in enumerate(t2):
            if self_pairs and b < a:
                continue
            rad = (ha + hb) * (1 + 1e-9) + slack
            if self_pairs and a == b:
                loc = ta.query_pairs(rad, p=np.inf, output_type="ndarray")
            else:
                loc = _cross_pairs(ta, tb, rad)
            for s in range(0, len(loc), _CHUNK):
                i, j = ia[loc[s : s + _CHUNK, 0]], ib[loc[s : s + _CHUNK, 1]]
                ok = ~((hi1[i] < lo2[j]) | (hi2[j] < lo1[i])).any(axis=1)
                if faces is not None:
                    ok &= ~_shares_vertex(faces[i], faces[j])
                i, j = i[ok], j[ok]
                if self_pairs:
                    i, j = np.minimum(i, j), np.maximum(i, j)
                parts.append(np.column_stack([i, j]))
    return np.concatenate(parts).astype(np.int64, copy=False)


def _separated(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Projections (k, 3) of two triangles on an axis do not overlap (closed intervals)."""
    return (pa.max(axis=1) < pb.min(axis=1)) | (pb.max(axis=1) < pa.min(axis=1))


def _tri_tri_intersect(ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """Exact separating-axis test for triangle pairs.

    Parameters
    ----------
    ta, tb : (k, 3, 3) float64 ndarray
        Corner coordinates of the k pairs.

    Returns
    -------
    (k,) bool ndarray
        True where the closed triangles share at least one point.

    Notes
    -----
    Two convex sets are disjoint iff some axis separates their projections.
    For triangles the candidates are the two face normals, the nine edge-edge
    cross products and, for (nearly) coplanar pairs, the six in-plane edge
    normals ``n x e``.  Every candidate is tested (a separating axis always
    proves disjointness), survivors being compacted after each axis, so the
    cheap plane tests reject most pairs first.  Coordinates are taken relative
    to one corner of each pair to limit cancellation.
    """
    k = len(ta)
    hit = np.zeros(k, bool)
    if k == 0:
        return hit
    origin = ta[:, :1, :]
    a = ta - origin
    b = tb - origin
    alive = np.arange(k)

    def keep(mask):
        nonlocal alive, a, b
        alive, a, b = alive[mask], a[mask], b[mask]

    # plane of a (a's projection on its normal is the single value n . a0 = 0)
    na = np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0])
    db = np.einsum("kvd,kd->kv", b, na)
    keep(~((db > 0).all(axis=1) | (db < 0).all(axis=1)))
    # plane of b
    nb = np.cross(b[:, 1] - b[:, 0], b[:, 2] - b[:, 0])
    da = np.einsum("kvd,kd->kv", a - b[:, :1, :], nb)
    keep(~((da > 0).all(axis=1) | (da < 0).all(axis=1)))
    # edge-edge cross products, then the in-plane edge normals of a and of b
    axes = [("ee", i, j) for i in range(3) for j in range(3)]
    axes += [("na", i, 0) for i in range(3)] + [("nb", 0, j) for j in range(3)]
    for kind, i, j in axes:  # 15 axes, each over all surviving pairs at once
        if len(alive) == 0:
            return hit
        ea = a[:, (i + 1) % 3] - a[:, i]
        eb = b[:, (j + 1) % 3] - b[:, j]
        if kind == "ee":
            ax = np.cross(ea, eb)
        elif kind == "na":
            ax = np.cross(np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]), ea)
        else:
            ax = np.cross(np.cross(b[:, 1] - b[:, 0], b[:, 2] - b[:, 0]), eb)
        pa = np.einsum("kvd,kd->kv", a, ax)
        pb = np.einsum("kvd,kd->kv", b, ax)
        keep(~_separated(pa, pb))
    hit[alive] = True
    return hit


def _filter_intersecting(tri1: np.ndarray, tri2: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """The candidate pairs whose triangles intersect (exact test in chunks), sorted."""
    keep = [np.empty((0, 2), np.int64)]
    for s in range(0, len(pairs), _CHUNK):
        p = pairs[s : s + _CHUNK]
        keep.append(p[_tri_tri_intersect(tri1[p[:, 0]], tri2[p[:, 1]])])
    out = np.concatenate(keep)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def self_intersecting_pairs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Pairs of faces of one mesh that intersect, ignoring pairs that share a vertex.

    Parameters
    ----------
    vertices : (n, 3) float ndarray
        Vertex positions (e.g. mm).
    faces : (m, 3) int ndarray
        Vertex indices of each triangle.

    Returns
    -------
    (k, 2) int64 ndarray
        Face index pairs ``(i, j)``, ``i < j``, sorted lexicographically, whose
        closed triangles share a point (touching counts).  Pairs that share a
        vertex index are excluded: adjacent faces meet at their common edge or
        vertex by construction (an overlap of two such faces beyond the shared
        vertex is therefore not reported).

    Notes
    -----
    Candidates are the pairs whose axis-aligned bounding boxes overlap (k-d
    trees on the box centres, one per face-size class, so a few large faces do
    not inflate the search radius of the small ones), then an exact
    separating-axis test over all candidates at once, in chunks of bounded
    memory.
    """
    v, f = _as_mesh(vertices, faces)
    if len(f) < 2:
        return np.empty((0, 2), np.int64)
    tri = _triangles(v, f)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    return _filter_intersecting(tri, tri, _box_pairs(lo, hi, faces=f))


def surfaces_intersect(
    v1: np.ndarray, f1: np.ndarray, v2: np.ndarray, f2: np.ndarray
) -> np.ndarray:
    """Pairs of triangles of two meshes that intersect.

    Parameters
    ----------
    v1, v2 : (n1, 3), (n2, 3) float ndarray
        Vertex positions of the two meshes (same units).
    f1, f2 : (m1, 3), (m2, 3) int ndarray
        Their faces.

    Returns
    -------
    (k, 2) int64 ndarray
        ``(face in mesh 1, face in mesh 2)`` pairs whose closed triangles share
        a point, sorted lexicographically.  No adjacency is excluded.
    """
    v1, f1 = _as_mesh(v1, f1)
    v2, f2 = _as_mesh(v2, f2)
    if len(f1) == 0 or len(f2) == 0:
        return np.empty((0, 2), np.int64)
    t1, t2 = _triangles(v1, f1), _triangles(v2, f2)
    pairs = _box_pairs(t1.min(axis=1), t1.max(axis=1), t2.min(axis=1), t2.max(axis=1))
    return _filter_intersecting(t1, t2, pairs)


# --------------------------------------------------------------------------- inside test


def points_inside(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Which points lie inside a closed, outward-oriented surface.

    Parameters
    ----------
    vertices : (n, 3) float ndarray
        Vertex positions.
    faces : (m, 3) int ndarray
        Triangles, counter-clockwise seen from outside.
    points : (p, 3) float ndarray
        Query positions, same units.

    Returns
    -------
    (p,) bool ndarray
        True where the generalized winding number (``igl.fast_winding_number``)
        exceeds 0.5.  Points on the surface are undecided (winding ~0.5).
    """
    v, f = _as_mesh(vertices, faces)
    q = np.asarray(points, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise MeshCheckError(f"points must be (p, 3), got {q.shape}")
    if len(q) == 0 or len(f) == 0:
        return np.zeros(len(q), bool)
    return _winding_numbers(v, f, q) > 0.5


def _winding_numbers(v: np.ndarray, f: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(p,) generalized winding numbers of points ``q`` w.r.t. the mesh ``(v, f)``."""
    import igl

    return np.asarray(
        igl.fast_winding_number(
            np.ascontiguousarray(v), np.ascontiguousarray(f), np.ascontiguousarray(q)
        )
    )


# --------------------------------------------------------------------------- problems


def _degenerate_problem(tri: np.ndarray, f: np.ndarray) -> list[str]:
    e = tri[:, [1, 2, 0]] - tri
    cross = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
    longest2 = (e**2).sum(axis=2).max(axis=1)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    bad = np.flatnonzero(repeated | (cross <= _DEGENERATE_REL_AREA * longest2))
    if len(bad) == 0:
        return []
    return [
        f"{len(bad)} degenerate faces (repeated vertex index or zero area, e.g. face {bad[0]} "
        f"with vertices {f[bad[0]].tolist()}); remove them and merge duplicate vertices"
    ]


def _edge_problems(src, dst, edge, first, count) -> tuple[list[str], bool]:
    """Closedness, edge-manifoldness and consistent orientation; also 'closed and consistent'."""
    problems = []
    h_count = count[edge]
    boundary = np.flatnonzero(h_count == 1)
    if len(boundary):
        h = boundary[0]
        problems.append(
            f"not closed: {len(boundary)} boundary edges (e.g. between vertices {src[h]} and "
            f"{dst[h]}); fill the holes or re-run marching cubes on a padded volume"
        )
    nonman = np.flatnonzero(h_count > 2)
    if len(nonman):
        h = nonman[0]
        problems.append(
            f"non-manifold: {int((count > 2).sum())} edges shared by more than 2 faces (e.g. "
            f"between vertices {src[h]} and {dst[h]}, used by {h_count[h]} faces); split the "
            "touching sheets (duplicate the shared vertices) or remove the extra faces"
        )
    two = np.flatnonzero((h_count == 2) & (np.arange(len(edge)) != first))
    same_dir = two[src[two] == src[first[two]]]
    if len(same_dir):
        h = same_dir[0]
        problems.append(
            f"inconsistently oriented: {len(same_dir)} edges traversed in the same direction by "
            f"both their faces (e.g. faces {first[h] // 3} and {h // 3} at edge {src[h]}-"
            f"{dst[h]}); make the winding consistent (e.g. trimesh.repair.fix_winding)"
        )
    return problems, not (len(boundary) or len(nonman) or len(same_dir))


def _vertex_manifold_problem(f, src, first) -> list[str]:
    """Vertices whose faces form more than one fan.

    Nodes are corners ``3 * face + k`` (vertex ``f[face, k]`` in that face).  For
    every half-edge, its corners at both end vertices are joined to the
    corners at the same vertices in the representative half-edge of the same
    undirected edge, i.e. the corner is joined to the next face around the
    vertex.  The corners of a vertex then split into one component per fan.
    """
    m3 = f.size
    h = np.arange(m3)
    nxt = h - h % 3 + (h % 3 + 1) % 3  # corner of dst in the same face
    g = first
    g_nxt = g - g % 3 + (g % 3 + 1) % 3
    same = src == src[g]  # representative runs the same way
    # corner at src[h] in face h//3 is h; in face g//3 it is g if same else g_nxt
    rows = np.concatenate([h, nxt])
    cols = np.concatenate([np.where(same, g, g_nxt), np.where(same, g_nxt, g)])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(m3, m3))
    ncomp, lab = connected_components(graph, directed=False)
    comp_vertex = np.empty(ncomp, np.int64)
    comp_vertex[lab] = f.reshape(-1)  # every component lies at a single vertex
    fans = np.bincount(comp_vertex)
    bad = np.flatnonzero(fans > 1)
    if len(bad) == 0:
        return []
    return [
        f"non-manifold: {len(bad)} vertices where separate fans of faces touch (e.g. vertex "
        f"{bad[0]}, {fans[bad[0]]} fans); duplicate the vertex once per fan or remove the pinch"
    ]


def _orientation_problems(v, f, tri, first, self_intersecting: bool) -> list[str]:
    """Outward orientation of each edge-connected component (closed, consistent mesh only).

    A component is correct when the winding number of the whole mesh is ~0 just
    in front of its largest face and ~1 just behind it: an outer boundary with
    positive volume, or a cavity (negative volume) inside another component.
    When the mesh self-intersects the winding number is ill-defined and only
    the sign of the volume is used.
    """
    m = len(f)
    h = np.arange(3 * m)
    graph = coo_matrix((np.ones(3 * m, np.int8), (h // 3, first // 3)), shape=(m, m))
    ncomp, lab = connected_components(graph, directed=False)
    used = v[_used_vertices(len(v), f)]
    centred = tri - used.mean(axis=0)
    det = np.einsum("ij,ij->i", centred[:, 0], np.cross(centred[:, 1], centred[:, 2]))
    vol = np.bincount(lab, weights=det, minlength=ncomp) / 6.0
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(nrm, axis=1)
    order = np.lexsort((area2, lab))
    last = np.flatnonzero(np.r_[lab[order][1:] != lab[order][:-1], True])
    rep = order[last]  # largest face of each component, components in label order
    ext = np.ptp(used, axis=0).max()
    tiny = 1e-12 * max(ext, np.finfo(float).tiny) ** 3
    problems = []
    flat = np.flatnonzero(np.abs(vol) <= tiny)
    if len(flat):
        problems.append(
            f"{len(flat)} of {ncomp} connected components enclose no volume (e.g. the one with "
            f"face {rep[flat[0]]}); remove them"
        )
    solid = np.abs(vol) > tiny
    if self_intersecting:
        inward = np.flatnonzero(solid & (vol < 0))
        nested = np.empty(0, np.int64)
    else:
        unit = nrm[rep] / np.maximum(area2[rep], np.finfo(float).tiny)[:, None]
        eps = (1e-3 * np.sqrt(area2[rep] / 2))[:, None]
        cen = tri[rep].mean(axis=1)
        w = _winding_numbers(v, f, np.concatenate([cen + eps * unit, cen - eps * unit]))
        front, back = w[:ncomp], w[ncomp:]
        ok = (front < 0.5) & (back > 0.5)
        inward = np.flatnonzero(solid & ~ok & (vol < 0))
        nested = np.flatnonzero(solid & ~ok & (vol > 0))
    if len(inward):
        k = inward[0]
        problems.append(
            f"inward-oriented (negative volume): {len(inward)} of {ncomp} connected components "
            f"(e.g. the one with face {rep[k]}, volume {vol[k]:.6g}); flip the face winding"
        )
    if len(nested):
        k = nested[0]
        problems.append(
            f"nested shells: {len(nested)} of {ncomp} outward-oriented components lie inside "
            f"another outward-oriented one or outside every shell (e.g. the one with face "
            f"{rep[k]}, volume {vol[k]:.6g}); remove them or flip them to make cavities"
        )
    return problems


def surface_problems(vertices: np.ndarray, faces: np.ndarray) -> list[str]:
    """Everything that keeps a triangle mesh from being a valid phantom surface.

    Parameters
    ----------
    vertices : (n, 3) float ndarray
        Vertex positions (mm in a phantom).
    faces : (m, 3) int ndarray
        Vertex indices, counter-clockwise seen from outside.

    Returns
    -------
    list of str
        One human-readable entry per problem, naming it, how often it occurs,
        an example and the fix; empty when the mesh is valid.  Checked:
        degenerate faces; closed (every edge used by exactly two faces);
        edge-manifold; consistently oriented; vertex-manifold (one fan of
        faces per vertex); outward-oriented (each edge-connected component
        encloses positive volume, or is a cavity inside another component);
        not self-intersecting (see :func:`self_intersecting_pairs`).
    """
    v, f = _as_mesh(vertices, faces)
    if len(f) == 0:
        return ["no faces; the surface is empty"]
    if f.min() < 0 or f.max() >= len(v):
        return [f"face index out of range (vertices 0..{len(v) - 1}); fix the face list"]
    if not np.isfinite(v[_used_vertices(len(v), f)]).all():
        return ["vertices contain NaN or inf; fix the vertex coordinates"]
    tri = _triangles(v, f)
    problems = _degenerate_problem(tri, f)
    src, dst, edge, first, count = _half_edges(f)
    edge_probs, closed_consistent = _edge_problems(src, dst, edge, first, count)
    problems += edge_probs
    problems += _vertex_manifold_problem(f, src, first)
    pairs = self_intersecting_pairs(v, f)
    if closed_consistent:
        problems += _orientation_problems(v, f, tri, first, len(pairs) > 0)
    if len(pairs):
        i, j = pairs[0]
        near = _fmt_point(tri[[i, j]].reshape(-1, 3).mean(axis=0))
        problems.append(
            f"self-intersecting: {len(pairs)} pairs of non-adjacent faces intersect (e.g. faces "
            f"{i} and {j} near {near}); smooth or remesh the surface, or rebuild it from its "
            "label volume"
        )
    return problems


# --------------------------------------------------------------------------- before use


#: Coordinates beyond 100 m are a unit error, and their squares overflow the checks' float64.
MAX_COORDINATE_MM = 1e5


def mesh_arrays(vertices, faces, what: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Float64 (n, 3) vertices and int64 (m, 3) faces, or a :class:`MeshCheckError` naming why not.

    The O(n + m) checks any computation on a mesh needs: numbers (face indices integers,
    ``2.0`` accepted, ``2.5`` not), the shapes, at least one vertex and one face, finite
    vertices, face indices within the vertex list.  Topology, orientation and
    intersections: :func:`check_surface`.

    Parameters
    ----------
    vertices : (n, 3) array_like of float
    faces : (m, 3) array_like of int
    what : str
        What the mesh is, for the message (``"mesh"``, ``"surface 'breast'"``).
    """
    v = _numeric(vertices, "vertices", what)
    f = _numeric(faces, "faces", what)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshCheckError(f"{what}: vertices must be an (n, 3) array (mm), got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshCheckError(
            f"{what}: faces must be an (m, 3) array of vertex indices (triangles), "
            f"got shape {f.shape}"
        )
    if len(v) == 0 or len(f) == 0:
        raise MeshCheckError(
            f"{what}: the mesh is empty ({len(v)} vertices, {len(f)} faces); give a closed "
            "triangle surface"
        )
    v = v.astype(np.float64, copy=False)
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if len(bad):
        k = bad[0]
        kind = "NaN" if np.isnan(v[k]).any() else "infinite"
        raise MeshCheckError(
            f"{what}: vertex {k} is {kind}: {_fmt_point(v[k])} ({len(bad)} of {len(v)} "
            "vertices are not finite); fix or remove them"
        )
    far = np.flatnonzero((np.abs(v) > MAX_COORDINATE_MM).any(axis=1))
    if len(far):
        raise MeshCheckError(
            f"{what}: vertex {far[0]} has coordinates {_fmt_point(v[far[0]])}, beyond "
            f"±{MAX_COORDINATE_MM:g} mm ({len(far)} of {len(v)} vertices); phantoms are in mm "
            "— is the mesh in µm?"
        )
    if f.dtype.kind == "f":
        frac = np.flatnonzero(~(np.isfinite(f) & (f == np.round(f))).all(axis=1))
        if len(frac):
            k = frac[0]
            raise MeshCheckError(
                f"{what}: faces must be integer vertex indices; face {k} is {f[k].tolist()}"
            )
    elif f.dtype.kind not in "iu":
        raise MeshCheckError(f"{what}: faces must be integer vertex indices, got dtype {f.dtype}")
    if f.dtype.kind == "u" and f.size and f.max() > np.iinfo(np.int64).max:
        k = int(np.flatnonzero((f > np.iinfo(np.int64).max).any(axis=1))[0])
        raise MeshCheckError(
            f"{what}: face {k} refers to vertex {int(f[k].max())} but the mesh has {len(v)} "
            f"vertices (indices 0..{len(v) - 1})"
        )
    f = f.astype(np.int64, copy=False)
    out = (f < 0) | (f >= len(v))
    rows = np.flatnonzero(out.any(axis=1))
    if len(rows):
        k = rows[0]
        i = int(f[k][out[k]][0])
        raise MeshCheckError(
            f"{what}: face {k} refers to vertex {i} but the mesh has {len(v)} vertices "
            f"(indices 0..{len(v) - 1}; {len(rows)} of {len(f)} faces out of range); fix the "
            "face list"
        )
    return v, f


def _problems_welded_if_soup(v: np.ndarray, f: np.ndarray) -> list[str]:
    """:func:`surface_problems`, of the mesh with coincident vertices merged if it is open
    as given and has coincident vertices (a triangle soup read from STL)."""
    src, dst, *_, count = _half_edges(f)
    if count.min() >= 2:  # no boundary edge: check as given, as phantomgen validate does
        return surface_problems(v, f)
    used = np.unique(f)
    uniq, inverse = np.unique(v[used], axis=0, return_inverse=True)
    if len(uniq) == len(used):
        return surface_problems(v, f)
    remap = np.zeros(len(v), np.int64)
    remap[used] = inverse.reshape(-1)
    problems = surface_problems(uniq, remap[f])
    if problems:
        problems[0] = f"(with {len(used) - len(uniq)} coincident vertices merged) {problems[0]}"
    return problems


def _numeric(a, name, what) -> np.ndarray:
    if a is None or isinstance(a, (str, bytes)):
        raise MeshCheckError(f"{what}: {name} must be an array of numbers, got {a!r}")
    try:
        arr = np.asarray(a)
    except (TypeError, ValueError) as exc:
        raise MeshCheckError(
            f"{what}: {name} must be a rectangular array of numbers ({exc})"
        ) from exc
    if arr.dtype.kind not in "iuf":
        raise MeshCheckError(f"{what}: {name} must be an array of numbers, got dtype {arr.dtype}")
    return arr


#: Digests of meshes :func:`check_surface` has checked, and their problems (most recent last).
_CHECKED: OrderedDict[bytes, tuple[str, ...]] = OrderedDict()
_CHECKED_MAX = 256


def _mesh_digest(v: np.ndarray, f: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=20)
    for a in (v, f):
        h.update(repr(a.shape).encode())
        h.update(np.ascontiguousarray(a).data)
    return h.digest()


def check_surface(vertices, faces, what: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """:func:`mesh_arrays`, then the checks of :func:`surface_problems`; or :class:`MeshCheckError`.

    The same checks as ``phantomgen validate`` runs on each surface (closed, manifold,
    consistently and outward oriented, no degenerate faces, not self-intersecting).  A
    triangle soup (STL stores every triangle with its own three vertices) is checked with
    exactly coincident vertices merged, when it has boundary edges as given.

    Cheap enough to run before every projection because the result is remembered per mesh
    content (a BLAKE2 digest of the arrays: 10–30 ms for 330 000 faces), so a mesh projected
    on many views is checked once.  The first check of a mesh costs about as much as one
    projection of it on a 1883 × 1883 detector: 0.4 s for 80 000 faces, 1.9 s for 330 000
    (half of it the self-intersection test; icospheres, one core, measured against 0.6 s and
    1.2 s for the projection).

    Returns
    -------
    vertices : (n, 3) float64, faces : (m, 3) int64
    """
    v, f = mesh_arrays(vertices, faces, what)
    key = _mesh_digest(v, f)
    problems = _CHECKED.get(key)
    if problems is None:
        problems = tuple(_problems_welded_if_soup(v, f))
        _CHECKED[key] = problems
        while len(_CHECKED) > _CHECKED_MAX:
            _CHECKED.popitem(last=False)
    else:
        _CHECKED.move_to_end(key)
    if problems:
        raise MeshCheckError(f"{what}: " + "; ".join(problems))
    return v, f


# --------------------------------------------------------------------------- surfaces / phantoms


def _where(surface: Surface, source) -> str:
    if source is None:
        return f"surface {surface.name!r}"
    return f"{Path(source) / (surface.name + '.ply')}: surface {surface.name!r}"


def validate_surface(surface: Surface, source: str | Path | None = None) -> None:
    """Raise :class:`PhantomFormatError` listing every problem of one surface.

    Parameters
    ----------
    surface : Surface
        The surface to check (see :func:`surface_problems`).
    source : str or Path, optional
        The phantom folder it was read from; the message then names the file
        ``source / (surface.name + '.ply')``.
    """
    problems = surface_problems(surface.vertices, surface.faces)
    if problems:
        raise PhantomFormatError(f"{_where(surface, source)}: " + "; ".join(problems))


def nesting_problems(child: Surface, parent: Surface) -> list[str]:
    """Why ``child`` is not inside ``parent`` (vertices outside, crossing triangles); [] if fine."""
    used = np.flatnonzero(_used_vertices(len(child.vertices), child.faces))
    pts = child.vertices[used]
    outside = np.flatnonzero(~points_inside(parent.vertices, parent.faces, pts))
    out = []
    if len(outside):
        k = outside[0]
        out.append(
            f"{len(outside)} of {len(pts)} vertices outside (e.g. vertex {used[k]} at "
            f"{_fmt_point(pts[k])})"
        )
    hits = surfaces_intersect(child.vertices, child.faces, parent.vertices, parent.faces)
    if len(hits):
        out.append(
            f"{len(hits)} triangle pairs intersect the parent (e.g. face {hits[0, 0]} of "
            f"{child.name!r} and face {hits[0, 1]} of {parent.name!r})"
        )
    return out


def validate_phantom(phantom: SurfacePhantom, source: str | Path | None = None) -> None:
    """Check every surface and that each lies inside its parent.

    Parameters
    ----------
    phantom : SurfacePhantom
        The phantom to check.
    source : str or Path, optional
        The folder it was read from, named in the message.

    Raises
    ------
    PhantomFormatError
        Listing every invalid surface (see :func:`validate_surface`) or, when
        all surfaces are valid, every surface not inside its parent: some of
        its vertices outside the parent (winding number) or triangles of the
        two surfaces intersecting.
    """
    head = "phantom" if source is None else f"phantom {source}"
    errors = []
    for s in phantom.surfaces:
        try:
            validate_surface(s, source)
        except PhantomFormatError as exc:
            errors.append(str(exc))
    if errors:
        raise PhantomFormatError(f"{head}: " + " | ".join(errors))
    for s in phantom.surfaces:
        if s.parent is None:
            continue
        probs = nesting_problems(s, phantom.surface(s.parent))
        if probs:
            errors.append(
                f"surface {s.name!r} is not inside its parent {s.parent!r}: " + "; ".join(probs)
            )
    if errors:
        raise PhantomFormatError(f"{head}: " + " | ".join(errors))
