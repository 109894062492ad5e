"""Conforming edge refinement of triangle surfaces, and refinement that follows a map.

A carried surface is the flat-triangle interpolation of its moved vertices.  Where the map
bends over a triangle, the flat image departs from the true image of that triangle by about
|D²φ| e² / 8 (e the edge); two nested surfaces only a few hundredths of a millimetre apart, with
different triangulations, then cross although the map itself keeps them apart.
:func:`refine_to_map` splits the edges whose mapped midpoint is farther than a tolerance from
the mean of their mapped ends, round after round, so the flat image stays within that tolerance
of the true one.

:func:`split_edges` is red–green refinement: a triangle with all three edges marked splits into
four (red), one with a single marked edge into two (green); a triangle with two marked edges
has its third edge marked too (closure), so neighbours always agree on every split edge and a
closed, manifold, consistently oriented surface stays so.  New vertices are edge midpoints of
the reference surface, which therefore keeps its shape exactly (same area and volume).
"""

from __future__ import annotations

import numpy as np

from phantomgen.core.errors import PhantomgenError


class RefineError(PhantomgenError):
    """A surface that cannot be refined as asked."""

__all__ = ["refine_to_map", "split_edges", "unique_edges"]


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges of a triangle mesh and, per face, the index of each of its edges.

    Returns
    -------
    edges : (e, 2) int64
        Vertex pairs, sorted within each pair and lexicographically.
    face_edges : (m, 3) int64
        ``face_edges[f, k]`` is the edge from corner k to corner k+1 (mod 3) of face f.
    """
    f = np.asarray(faces, np.int64)
    e = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2))
    base = np.int64(f.max() + 1) if f.size else np.int64(1)
    # one int64 key per pair (1-D unique is far faster than unique over rows; same order)
    keys, inverse = np.unique(e[:, 0] * base + e[:, 1], return_inverse=True)
    edges = np.stack([keys // base, keys % base], axis=1)
    return edges, inverse.reshape(-1, 3)


def split_edges(
    vertices: np.ndarray, faces: np.ndarray, marked: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split marked edges at their midpoints (red–green, with closure).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
        Triangles, each edge shared by at most two faces.
    marked : (e,) bool
        Per edge of :func:`unique_edges` (same order); more edges may be split (closure).

    Returns
    -------
    vertices : (n + s, 3) float64
        The old vertices, then one midpoint per split edge.
    faces : (m', 3) int64
        Same orientation as the input.
    split : (s,) int64
        Index (into :func:`unique_edges` of the input) of the edge each new vertex halves, in
        the order of the new vertices.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    edges, fe = unique_edges(f)
    mark = np.array(marked, bool)
    if mark.shape != (len(edges),):
        raise RefineError(f"marked must have one flag per edge ({len(edges)}), got {mark.shape}")
    while True:  # closure: a face with two split edges gets its third split too
        two = mark[fe].sum(axis=1) == 2
        if not two.any():
            break
        mark[fe[two].ravel()] = True
    new_id = np.full(len(edges), -1, np.int64)
    new_id[mark] = len(v) + np.arange(int(mark.sum()))
    split = np.flatnonzero(mark)
    v_out = np.concatenate([v, v[edges[split]].mean(axis=1)])

    count = mark[fe].sum(axis=1)
    keep = f[count == 0]
    # red: corners a, b, c with midpoints ab, bc, ca
    red = np.flatnonzero(count == 3)
    a, b, c = f[red, 0], f[red, 1], f[red, 2]
    ab, bc, ca = new_id[fe[red, 0]], new_id[fe[red, 1]], new_id[fe[red, 2]]
    red_faces = np.concatenate(
        [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
    )
    # green: rotate each face so its split edge runs from corner 0 to corner 1
    green = np.flatnonzero(count == 1)
    k = np.argmax(mark[fe[green]], axis=1)
    rows = green[:, None]
    rot = f[rows, (k[:, None] + np.arange(3)) % 3]
    m = new_id[fe[green, k]]
    green_faces = np.concatenate(
        [np.stack([rot[:, 0], m, rot[:, 2]], axis=1), np.stack([m, rot[:, 1], rot[:, 2]], axis=1)]
    )
    return v_out, np.concatenate([keep, red_faces, green_faces]), split


def refine_to_map(vertices, faces, mapping, tol_mm: float, max_rounds: int = 4):
    """Refine a surface until its flat mapped image is within ``tol_mm`` of the map's.

    Parameters
    ----------
    vertices : (n, 3) float
        Reference (undeformed) vertices, mm.
    faces : (m, 3) int
    mapping : callable
        ``mapping(points (p, 3)) -> (p, 3)``: where the map sends reference points, mm.
    tol_mm : float
        Largest accepted distance between an edge's mapped midpoint and the midpoint of its
        mapped ends, mm.
    max_rounds : int
        Rounds of splitting (each halves the split edges: the error falls about fourfold).

    Returns
    -------
    reference : (n', 3) float64
        Refined reference vertices (the first n are the input's), mm.
    faces : (m', 3) int64
    mapped : (n', 3) float64
        ``mapping(reference)``, mm.
    report : dict
        Rounds, edges split per round, vertices added, largest deviation left (mm).
    """
    ref = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    mapped = np.asarray(mapping(ref), np.float64)
    edges, _ = unique_edges(f)
    dev = _deviation(mapping, ref, mapped, edges)
    split_per_round = []
    while (dev > tol_mm).any() and len(split_per_round) < max_rounds:
        n_old = len(ref)
        ref, f, split = split_edges(ref, f, dev > tol_mm)
        mapped = np.concatenate([mapped, np.asarray(mapping(ref[n_old:]), np.float64)])
        split_per_round.append(int(len(split)))
        # only edges with a new end are new: the others keep their deviation
        edges_new, _ = unique_edges(f)
        fresh = (edges_new >= n_old).any(axis=1)
        dev_new = np.zeros(len(edges_new))
        keys_old = edges[:, 0] * (len(ref) + 1) + edges[:, 1]
        keys_new = edges_new[~fresh, 0] * (len(ref) + 1) + edges_new[~fresh, 1]
        dev_new[~fresh] = dev[np.searchsorted(keys_old, keys_new)]
        dev_new[fresh] = _deviation(mapping, ref, mapped, edges_new[fresh])
        edges, dev = edges_new, dev_new
    dev_max = float(dev.max()) if len(dev) else 0.0
    return (
        ref,
        f,
        mapped,
        {
            "rounds": len(split_per_round),
            "edges_split": split_per_round,
            "vertices_added": int(len(ref) - len(vertices)),
            "tol_mm": float(tol_mm),
            "max_deviation_mm": dev_max,
        },
    )


def _deviation(mapping, ref, mapped, edges) -> np.ndarray:
    """(e,) distance between the mapped edge midpoints and the midpoints of the mapped ends."""
    mid = np.asarray(mapping(ref[edges].mean(axis=1)), np.float64)
    return np.linalg.norm(mid - mapped[edges].mean(axis=1), axis=1)
