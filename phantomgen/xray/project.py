"""The L-buffer projector: path length through closed surfaces for cone-beam views.

For a closed, outward-oriented surface and the ray from source ``s`` to a pixel
``p``, the length of the ray inside the surface is ``Σ sign(n·d) · t`` over the
crossed triangles (``t`` the distance from the source, ``d = p − s``): exits
add, entries subtract.  Central projection maps a triangle to a triangle, so
"the ray to pixel p hits the triangle" is exactly "p's centre lies inside the
projected triangle".  Every triangle is therefore rasterized in detector space:

1. project the vertices onto the detector (pixel coordinates, float64);
2. for each triangle and each detector row it spans, the column interval
   between its edges (a conservative span, one pixel of slack);
3. inside each span the exact edge-function test, with a top-left tie rule so
   that a pixel centre on an edge or vertex shared by two triangles counts once;
4. per covered (pixel, triangle) pair the signed distance term, accumulated per
   pixel with ``np.bincount``.

Triangles go through in chunks of bounded (pixel, triangle) pairs, so memory
stays bounded whatever the mesh or detector size.  Cost is O(V + T + C) with C
the number of covered pairs; there is no per-ray loop and no acceleration
structure.  ``Σ sign = 0`` per pixel is checked for free: a non-zero sum means
the mesh is not closed.

Exactness of the tie rule: each edge function is evaluated from the edge's two
endpoints in a canonical order (lower vertex index first) in product form
``dx·(py − ay) − dy·(px − ax)``, so two triangles sharing an edge see bitwise
opposite values, and a pixel centre at a vertex gives exactly zero.  A zero is
resolved as if the pixel centre were moved by (ε, ε²): an edge owns its zeros
when its direction (counter-clockwise orientation) has dy < 0, or dy = 0 and
dx > 0.  Exactly one of two opposite directions owns, and exactly one triangle
of a fan around a vertex contains the moved point.
"""

from __future__ import annotations

import numbers

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.geometry import (
    MAX_DETECTOR_GIB,
    PIXEL_MM_RANGE,
    GeometryError,
    View,
    check_detector_memory,
)
from phantomgen.core.meshcheck import MeshCheckError, check_surface, mesh_arrays

# (a, b) corner pairs of the three triangle edges, in triangle order.
_EDGES = ((0, 1), (1, 2), (2, 0))


class ProjectionError(PhantomgenError):
    """The mesh cannot be projected for this view (behind the source, not closed ...)."""


def project_vertices(vertices: np.ndarray, view: View) -> np.ndarray:
    """Central projection of points onto the detector, in pixel coordinates.

    Parameters
    ----------
    vertices : (n, 3) float
        Points, mm.
    view : View

    Returns
    -------
    (n, 2) float64
        (column, row) coordinates; pixel centres are at integers.

    Raises
    ------
    ProjectionError
        If any point is not strictly between the source plane and the detector
        plane (the source inside or behind the mesh, or the mesh through the
        detector).
    """
    s = np.asarray(view.source_mm)
    o = np.asarray(view.detector_origin_mm)
    u, v, w = np.asarray(view.u_axis), np.asarray(view.v_axis), view.normal
    d = np.asarray(vertices, dtype=np.float64) - s
    depth = d @ w
    sod = (o - s) @ w
    frac = depth / sod  # 0 at the source plane, 1 at the detector plane
    if np.any(frac <= 0):
        raise ProjectionError(
            f"{int(np.count_nonzero(frac <= 0))} vertices lie at or behind the source plane: the "
            "source is inside the mesh or the mesh wraps around it; move the source out "
            "(source_mm) or check the mesh units"
        )
    if np.any(frac >= 1):
        raise ProjectionError(
            f"{int(np.count_nonzero(frac >= 1))} vertices lie at or beyond the detector plane; "
            "move the detector (detector_origin_mm) below the object"
        )
    hit = d / frac[:, None]  # from the source to the detector plane
    rel = (s - o) + hit
    xy = np.stack([(rel @ u) / view.pixel_mm[0], (rel @ v) / view.pixel_mm[1]], axis=1)
    if not np.isfinite(xy).all():
        k = int(np.flatnonzero(~np.isfinite(xy).all(axis=1))[0])
        raise ProjectionError(
            f"point {k} does not project to a finite detector position (it is NaN, infinite, "
            "or too far off the detector for float64); check the coordinates (mm)"
        )
    return xy


_TINY = np.finfo(np.float64).smallest_subnormal  # val > 0  <=>  val >= _TINY, exactly


def _triangle_tables(vertices, faces, view):
    """Per-triangle constants in detector space (float64), as a dict of (m,) arrays."""
    xy = project_vertices(vertices, view)
    f = np.asarray(faces, dtype=np.int64)
    p = xy[f]  # (m, 3, 2)
    x, y = p[..., 0], p[..., 1]
    area2 = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (y[:, 1] - y[:, 0]) * (x[:, 2] - x[:, 0])
    orient = np.sign(area2)
    tab = {"orient": orient}

    for k, (a, b) in enumerate(_EDGES):
        swap = f[:, a] > f[:, b]  # canonical order: lower vertex index first
        ax = np.where(swap, x[:, b], x[:, a])
        ay = np.where(swap, y[:, b], y[:, a])
        dx = np.where(swap, x[:, a], x[:, b]) - ax
        dy = np.where(swap, y[:, a], y[:, b]) - ay
        sigma = orient * np.where(swap, -1.0, 1.0)  # inside: sigma * E_canon > 0
        sdx, sdy = sigma * dx, sigma * dy  # exact: sigma is ±1
        # (sdx, sdy) is the edge's direction in the counter-clockwise triangle; it owns the
        # pixel centres on it (E = 0) when sdy < 0, or sdy = 0 and sdx > 0.
        own = (sdy < 0) | ((sdy == 0) & (sdx > 0))
        tab[f"ax{k}"], tab[f"ay{k}"], tab[f"sdx{k}"], tab[f"sdy{k}"] = ax, ay, sdx, sdy
        tab[f"thr{k}"] = np.where(own, 0.0, _TINY)

    # Row spans: vertices sorted by y (top t, middle m, bottom b); the long edge t->b on one
    # side, t->m then m->b on the other.  Slopes of horizontal edges are never used.
    order = np.argsort(y, axis=1, kind="stable")
    ys = np.take_along_axis(y, order, axis=1)
    xs = np.take_along_axis(x, order, axis=1)

    def slope(i, j):
        dy = ys[:, j] - ys[:, i]
        flat = dy == 0
        return np.where(flat, 0.0, (xs[:, j] - xs[:, i]) / np.where(flat, 1.0, dy))

    tab["slope_long"], tab["slope_1"], tab["slope_2"] = slope(0, 2), slope(0, 1), slope(1, 2)
    tab["xt"], tab["yt"], tab["xm"], tab["ym"] = xs[:, 0], ys[:, 0], xs[:, 1], ys[:, 1]
    tab["ymin"], tab["ymax"] = ys[:, 0], ys[:, 2]
    tab["xmin"] = np.minimum(np.minimum(x[:, 0], x[:, 1]), x[:, 2])
    tab["xmax"] = np.maximum(np.maximum(x[:, 0], x[:, 1]), x[:, 2])

    # Depth term: sign(n·d)·lambda = (n·(v0 − s)) / |n·d|, d(c, r) = (o − s) + c·du·u + r·dv·v.
    s = np.asarray(view.source_mm)
    vtx = np.asarray(vertices, dtype=np.float64)
    v0 = vtx[f[:, 0]]
    e1, e2 = vtx[f[:, 1]] - v0, vtx[f[:, 2]] - v0
    n = np.empty_like(v0)  # e1 × e2, written out: np.cross is slow on (m, 3)
    n[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    n[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    n[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    r = v0 - s
    tab["a_num"] = r[:, 0] * n[:, 0] + r[:, 1] * n[:, 1] + r[:, 2] * n[:, 2]
    tab["b0"] = n @ (np.asarray(view.detector_origin_mm) - s)
    tab["cu"] = (n @ np.asarray(view.u_axis)) * view.pixel_mm[0]
    tab["cv"] = (n @ np.asarray(view.v_axis)) * view.pixel_mm[1]
    return tab


def _row_extent(tab, rows, cols):
    """First row, number of rows, and the clipped column bounds of each triangle."""
    r0 = np.clip(np.ceil(tab["ymin"]), 0, rows).astype(np.int64)
    r1 = np.clip(np.floor(tab["ymax"]), -1, rows - 1).astype(np.int64)
    c0 = np.clip(np.ceil(tab["xmin"]), 0, cols).astype(np.int64)
    c1 = np.clip(np.floor(tab["xmax"]), -1, cols - 1).astype(np.int64)
    nrow = np.where((tab["orient"] != 0) & (c1 >= c0), np.maximum(r1 - r0 + 1, 0), 0)
    return r0, c0, c1, nrow


def _span_columns(tab, tri, row, c0, c1):
    """Conservative column interval of each (triangle, row): its x-extent at y = row, ±1 pixel."""
    yr = row.astype(np.float64)
    x_long = tab["xt"][tri] + (yr - tab["yt"][tri]) * tab["slope_long"][tri]
    upper = yr < tab["ym"][tri]
    x_short = np.where(
        upper,
        tab["xt"][tri] + (yr - tab["yt"][tri]) * tab["slope_1"][tri],
        tab["xm"][tri] + (yr - tab["ym"][tri]) * tab["slope_2"][tri],
    )
    lo = np.maximum(np.floor(np.minimum(x_long, x_short)), c0[tri]).astype(np.int64)
    hi = np.minimum(np.ceil(np.maximum(x_long, x_short)), c1[tri]).astype(np.int64)
    return lo, hi


def path_lengths(
    vertices: np.ndarray,
    faces: np.ndarray,
    view: View,
    *,
    max_pairs: int = 1 << 21,
    dtype=np.float32,
    check_closed: bool = True,
    return_crossings: bool = False,
    check: bool = True,
):
    """Length of each pixel's ray inside a closed surface.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions, mm.
    faces : (m, 3) int
        Outward-oriented triangles.
    view : View
        Source and detector.
    max_pairs : int
        Upper bound on the (pixel, triangle) candidate pairs held at once (the
        memory knob: ~100 bytes per pair; a single triangle larger than this
        still goes through on its own).
    dtype : numpy dtype
        Output dtype; sums always run in float64 (``np.float64`` is the
        "float64 mode" used against the brute-force reference).
    check_closed : bool
        Verify ``Σ sign(n·d) = 0`` at every pixel and raise if not.
    return_crossings : bool
        Also return the (rows, cols) int32 number of crossings per pixel.
    check : bool
        Check the surface first, as ``phantomgen validate`` does (closed, manifold,
        outward, no degenerate faces, not self-intersecting:
        :func:`phantomgen.core.meshcheck.check_surface`; remembered per mesh content, so a
        mesh projected on many views is checked once).  Off, only the O(n + m) checks
        below run.

    Returns
    -------
    (rows, cols) ndarray of ``dtype``
        Path length in mm.  Inputs are not modified.

    Raises
    ------
    ProjectionError
        Always checked, before any allocation: the view's pitch within
        :data:`~phantomgen.core.geometry.PIXEL_MM_RANGE` and its arrays within
        :data:`~phantomgen.core.geometry.MAX_DETECTOR_GIB`; a mesh that is empty, of the
        wrong shape, with a NaN / infinite vertex, non-integer or out-of-range face indices.
        With ``check``: the surface problems.  Always: vertices behind the source or beyond
        the detector, an open or inward mesh seen by the rays.
    """
    if not isinstance(view, View):
        raise ProjectionError(
            f"view must be a View (phantomgen.core.geometry.read_view), got {type(view).__name__}"
        )
    if not isinstance(max_pairs, numbers.Integral) or max_pairs < 1:
        raise ProjectionError(f"max_pairs must be an integer >= 1, got {max_pairs!r}")
    check_view(view, bytes_per_pixel=_BYTES_PER_PIXEL + 8 * bool(return_crossings))
    try:
        vertices, f = (check_surface if check else mesh_arrays)(vertices, faces, "mesh")
    except MeshCheckError as exc:
        raise ProjectionError(f"cannot project {exc}") from exc
    rows, cols = view.shape
    tab = _triangle_tables(vertices, f, view)
    r0, c0, c1, nrow = _row_extent(tab, rows, cols)
    est = nrow * np.maximum(c1 - c0 + 1, 0)  # bounding-box pairs: an upper bound for chunking
    tri_sign = np.sign(tab["a_num"])

    acc = np.zeros(rows * cols, dtype=np.float64)
    cross = np.zeros(rows * cols, dtype=np.float64) if check_closed else None
    count = np.zeros(rows * cols, dtype=np.int64) if return_crossings else None
    order = np.flatnonzero(est > 0)
    order = order[np.argsort(r0[order], kind="stable")]  # chunks cover compact row bands
    csum = np.cumsum(est[order])
    starts = np.searchsorted(csum, np.arange(0, csum[-1] if len(csum) else 0, max_pairs), "left")
    bounds = np.unique(np.concatenate([starts, [len(order)]]))
    for i0, i1 in zip(bounds[:-1], bounds[1:], strict=True):
        tris = order[i0 : max(i1, i0 + 1)]
        pix, t, w = _covered_pairs(tab, tris, r0, c0, c1, nrow, cols)
        if len(pix) == 0:
            continue
        lo, hi = pix.min(), pix.max()
        local = pix - lo
        acc[lo : hi + 1] += np.bincount(local, weights=w, minlength=hi - lo + 1)
        if cross is not None:
            cross[lo : hi + 1] += np.bincount(local, weights=tri_sign[t], minlength=hi - lo + 1)
        if count is not None:
            count[lo : hi + 1] += np.bincount(local, minlength=hi - lo + 1)

    # |d| per pixel: distance from the source to the pixel centre.
    out = acc.reshape(rows, cols) * _source_to_pixel_mm(view)
    if check_closed:
        bad = np.count_nonzero(cross)
        if bad:
            raise ProjectionError(
                f"the mesh is not closed: at {bad} pixels a ray enters without leaving "
                "(Σ sign(n·d) ≠ 0); repair holes or flipped faces before projecting"
            )
    if out.size and out.min() < -1e-6 * max(1.0, float(np.abs(out).max())):
        raise ProjectionError(
            "negative path lengths: the mesh is inward-oriented (faces wound clockwise seen from "
            "outside); flip the face winding (faces[:, ::-1])"
        )
    out = out.astype(dtype, copy=False)
    if return_crossings:
        return out, count.reshape(rows, cols).astype(np.int32)
    return out


#: Peak bytes per detector pixel of :func:`path_lengths` (float64 sums, closedness check,
#: source distances and the output): 62 measured with tracemalloc, rounded up.
_BYTES_PER_PIXEL = 72


def check_view(
    view: View, *, bytes_per_pixel: float = _BYTES_PER_PIXEL, max_gib: float = MAX_DETECTOR_GIB
) -> None:
    """Refuse a view :func:`path_lengths` should not project, before allocating anything.

    The pitch must lie in :data:`~phantomgen.core.geometry.PIXEL_MM_RANGE` (10 µm to 5 mm)
    and the detector's arrays (``rows × cols × bytes_per_pixel``) within ``max_gib`` GiB.

    Raises
    ------
    ProjectionError
    """
    lo, hi = PIXEL_MM_RANGE
    if not all(lo <= p <= hi for p in view.pixel_mm):
        raise ProjectionError(
            f"pixel_mm {list(view.pixel_mm)} is outside {lo:g}–{hi:g} mm (10 µm to 5 mm; "
            "mammography detectors have 0.05–0.14 mm); give the pitch in mm"
        )
    try:
        check_detector_memory(
            "path_lengths", view.shape, view.pixel_mm, bytes_per_pixel, max_gib=max_gib
        )
    except GeometryError as exc:
        raise ProjectionError(str(exc)) from exc


def _source_to_pixel_mm(view: View) -> np.ndarray:
    """(rows, cols) distance from the source to each pixel centre, mm (u ⟂ v)."""
    rows, cols = view.shape
    d0 = np.asarray(view.detector_origin_mm) - np.asarray(view.source_mm)
    cu = np.arange(cols) * view.pixel_mm[0]
    rv = np.arange(rows) * view.pixel_mm[1]
    along_u = cu * (cu + 2 * (d0 @ np.asarray(view.u_axis)))
    along_v = rv * (rv + 2 * (d0 @ np.asarray(view.v_axis)))
    return np.sqrt((d0 @ d0 + along_v)[:, None] + along_u[None, :])


def _covered_pairs(tab, tris, r0, c0, c1, nrow, cols):
    """Covered (pixel, triangle) pairs of a chunk of triangles and their depth terms.

    Returns
    -------
    pix : (k,) int64
        Flat pixel index ``row * cols + col``.
    tri : (k,) int64
        Triangle index.
    w : (k,) float64
        ``sign(n·d) · lambda`` with ``lambda`` the crossing's distance as a
        fraction of the source-to-pixel distance.
    """
    # Level 1: (triangle, row) spans.
    k = nrow[tris]
    span_tri = np.repeat(tris, k)
    first = np.cumsum(k) - k
    span_row = r0[span_tri] + (np.arange(len(span_tri)) - np.repeat(first, k))
    lo, hi = _span_columns(tab, span_tri, span_row, c0, c1)
    n = np.maximum(hi - lo + 1, 0)
    ok = n > 0
    span_tri, span_row, lo, n = span_tri[ok], span_row[ok], lo[ok], n[ok]
    if len(n) == 0:
        empty = np.empty(0, dtype=np.int64)
        return empty, empty, np.empty(0)
    # Per span, each edge: val = sdx*(row - ay) - sdy*(col - ax); the row term is per span.
    rowf = span_row.astype(np.float64)
    per_span = []
    for e in range(3):
        t = span_tri
        per_span.append(
            (
                tab[f"sdx{e}"][t] * (rowf - tab[f"ay{e}"][t]),
                tab[f"sdy{e}"][t],
                tab[f"ax{e}"][t],
                tab[f"thr{e}"][t],
            )
        )
    # Level 2: pixels of each span.
    start = np.cumsum(n) - n
    sid = np.repeat(np.arange(len(n)), n)
    col = np.repeat(lo - start, n) + np.arange(len(sid))
    colf = col.astype(np.float64)
    inside = None
    for row_term, sdy, ax, thr in per_span:
        val = np.repeat(row_term, n) - np.repeat(sdy, n) * (colf - np.repeat(ax, n))
        ok = val >= np.repeat(thr, n)  # top-left rule: thr is 0 on owned edges, else tiniest > 0
        inside = ok if inside is None else inside & ok
    sid, col = sid[inside], col[inside]
    t = span_tri[sid]
    pix = span_row[sid] * cols + col
    denom = np.abs((tab["b0"][span_tri] + rowf * tab["cv"][span_tri])[sid] + col * tab["cu"][t])
    return pix, t, tab["a_num"][t] / denom
