"""Tetrahedral meshes of a breast's outer surface, for the finite-element compression model.

The FE solver (:mod:`fem`) works on linear tetrahedra of roughly uniform size — 20 k to
200 k of them, edges of 3–8 mm — while a phantom's outer surface has 30–120 k vertices at
about 1 mm.  Meshing the fine surface directly would force 1 mm tets along the whole skin
(millions of elements), so the surface is first checked, repaired if asked, and coarsened
to about the target edge length; only then is its interior filled with tets.

* :func:`prepare_surface` — a quick watertight / manifold / winding check by edge
  counting, an optional repair (trimesh), isotropic remeshing to the target edge that
  keeps the chest-wall rim (``gpytoolbox.remesh_botsch``), removal of flat valence-3
  vertices, the chest wall (the flat face at the smallest x, x = 0 in a phantom) put back
  exactly on its plane, one normal offset that restores the enclosed volume, and the full
  :func:`phantomgen.core.meshcheck.surface_problems` check of the coarse result.  Near-
  equilateral surface triangles matter: with quadric decimation (``fast_simplification``)
  the needle triangles it leaves along creases (the chest-wall rim) made TetGen produce
  tets of 1e-10 h³ that ``fem.TetMesh`` rejects.
* :func:`tetrahedralize` — ``method="tetgen"`` (default): TetGen's constrained Delaunay
  quality mesher with a volume bound, keeping the prepared surface as its boundary
  (``-Y``), so the mesh encloses exactly the coarse surface's volume (= the input's);
  1.3–2.4 s for 20 k tets and ~5 s for 100 k on one core, bit-for-bit reproducible; a
  handful of tets (~0.1 %) stay below 10°, the smallest at about 4°.
  ``method="ftetwild"``: fTetWild's envelope-based mesher, which also takes dirty input
  (holes, non-manifold or self-intersecting sheets) and gives better angles (min dihedral
  12–16°), but is 3–6x slower and not reproducible run to run (an upstream property,
  wildmeshing/fTetWild#72).
* :func:`mesh_quality` — volumes, dihedral angles, radius–edge and radius ratios, all
  vectorized over the tets.

Every returned mesh is positively oriented, has no unused node and is accepted by
``fem.TetMesh``.  Lengths are in mm, volumes in mm³, angles in degrees.  Inputs are never
modified.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.mesh import signed_tet_volumes, vertex_normals
from phantomgen.core.meshcheck import surface_problems
from phantomgen.core.phantom import mesh_volume

__all__ = [
    "DEFAULT_TARGET_TETS",
    "METHODS",
    "TetMeshError",
    "TetResult",
    "dihedral_angles",
    "edge_for_tets",
    "edge_problems",
    "faces_for_edge",
    "mesh_quality",
    "prepare_surface",
    "signed_tet_volumes",
    "tetrahedralize",
    "triangle_quality",
]

#: Meshers understood by :func:`tetrahedralize`.
METHODS = ("tetgen", "ftetwild")
#: Default element count (a 600 mL breast: edge 5.9 mm with TetGen).
DEFAULT_TARGET_TETS = 30_000
#: Accepted (estimated) element counts.
MIN_TETS, MAX_TETS = 1_000, 2_000_000
#: Mean tet volume in units of edge_mm³ per mesher, n_tets ≈ V / (β h³); a regular tet of
#: edge h has 1/(6√2) ≈ 0.118 h³.  Measured on a 600 mL phantom at 20 k–100 k tets:
#: TetGen 0.095–0.099 (0.10–0.105 on 50–80 mm ellipsoids), fTetWild 0.09–0.14 (it jumps
#: with h; see :func:`_ftetwild_near_target`).
TET_VOLUME_FACTOR = {"tetgen": 0.096, "ftetwild": 0.115}
#: TetGen volume bound as a multiple of the regular tet of the target edge: 1.5 makes the
#: interior edges about as long as the surface edges (with 1.0 they are 0.88 h).
_MAXVOLUME_FACTOR = 1.5
#: TetGen mesh optimization: work on tets with a dihedral angle above 170° (slivers), deeper
#: flips and more smoothing than its defaults (177°, 3, 3, 7); measured: the tets below 10°
#: drop 2-3x and the smallest angle of a 20 k mesh rises from 1.6° to 4-6°, for ~30 % more
#: time.  The radius-edge / dihedral bounds themselves change little (1.3-2.0, 5-18°).
_TETGEN_OPTIMIZE = {
    "optmaxdihedral": 170.0,
    "opt_max_flip_level": 8,
    "opt_iterations": 10,
    "smooth_maxiter": 20,
}
#: Accepted TetGen bounds (wider ones blow up the count or may never finish).
_MIN_DIHEDRAL_RANGE = (0.0, 20.0)
_MIN_RADIUS_EDGE = 1.1
#: Largest accepted relative volume difference between a tet mesh and its boundary input.
_VOLUME_TOL = 0.02
#: Secant steps of the volume-restoring offset (:func:`_restore_volume`), its target
#: (relative volume error) and the error above which the coarse surface is refused (between
#: the two it is kept, with ``volume_restore_converged`` False in the report).
_RESTORE_STEPS = 4
_RESTORE_TOL = 1e-9
_RESTORE_LIMIT = 1e-3
#: Iterations of the isotropic remeshing (:func:`_remesh`; its default).
_REMESH_ITERATIONS = 10
#: Chest-wall vertices moved back onto their plane when within this fraction of edge_mm
#: and on a coarse face whose normal is within this angle of -x.
_SNAP_FRACTION = 0.1
_WALL_ANGLE_DEG = 5.0
#: fTetWild settings: envelope (fraction of the bounding-box diagonal, its default) and the
#: AMIPS energy at which its optimization stops (its default 10 takes 1.4–1.7x the time).
_FTETWILD_EPSILON = 1e-3
_FTETWILD_STOP_ENERGY = 20.0
#: A kept fTetWild mesh with a dihedral angle below this is re-run at its default energy.
_FTETWILD_RETRY_DIHEDRAL_DEG = 8.0
_FTETWILD_DEFAULT_ENERGY = 10.0
#: fTetWild is re-run with a rescaled edge when its count is off the target by more.
_FTETWILD_COUNT_FACTOR = 1.4

# Tet edges (i, j) and, for each, the two faces that meet there (the faces opposite the
# other two corners).  Face k is the face opposite corner k, wound outward for a positive
# tet (inward for a negative one: the dihedral angles are the same either way).
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
_EDGE_FACES = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]])
_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
# Opposite edge pairs (indices into _EDGES) for the circumradius formula.
_OPPOSITE = np.array([[0, 5], [1, 4], [2, 3]])


class TetMeshError(PhantomgenError):
    """A surface that cannot be meshed, or a meshing request that cannot be met."""


@dataclass(frozen=True)
class TetResult:
    """A tetrahedral mesh of a closed surface and how it was made.

    Attributes
    ----------
    nodes : (n, 3) float64 ndarray, mm
        Node coordinates (read-only).
    tets : (m, 4) int64 ndarray
        Node ids per tet, positive signed volume (read-only).
    surface : tuple of ((k, 3) float64 ndarray, (f, 3) int64 ndarray)
        The boundary given to the mesher (vertices in mm, outward faces): the coarsened
        surface for TetGen, the coarsened or raw surface for fTetWild (read-only).
    quality : dict
        :func:`mesh_quality` of the mesh.
    method : str
        ``"tetgen"`` or ``"ftetwild"``.
    parameters : dict
        Every setting used (target count, edge length, mesher options) and the surface
        preparation report; JSON-serializable.
    wall_time_s : float
        Total time of :func:`tetrahedralize`, s.
    timings : dict
        Every time measurement, s: ``prepare_s`` (:func:`prepare_surface`, None for fTetWild
        on a raw surface), ``mesher_s``, ``total_s`` (= ``wall_time_s``).  ``parameters`` and
        ``quality`` hold none, so they are the same for the same input.
    """

    nodes: np.ndarray
    tets: np.ndarray
    surface: tuple[np.ndarray, np.ndarray]
    quality: dict
    method: str
    parameters: dict
    wall_time_s: float
    timings: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- quality


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


def _tet_arrays(nodes, tets) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(nodes, dtype=np.float64)
    t = np.asarray(tets)
    if x.ndim != 2 or x.shape[1] != 3:
        raise TetMeshError(f"nodes must be (n, 3), got shape {x.shape}")
    if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
        raise TetMeshError(f"tets must be (m, 4) with m >= 1, got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise TetMeshError(f"tets must be integer node ids, got dtype {t.dtype}")
    if t.min() < 0 or t.max() >= len(x):
        raise TetMeshError(f"tets reference node ids outside 0..{len(x) - 1}; renumber them")
    return x, t.astype(np.int64)


def dihedral_angles(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m, 6) float64 interior dihedral angles per tet, degrees.

    Column ``k`` is the angle at edge ``_EDGES[k]`` = (0,1), (0,2), (0,3), (1,2), (1,3),
    (2,3): π minus the angle between the outward normals of the two faces meeting there,
    ``atan2(|n_a × n_b|, −n_a · n_b)`` (accurate near 0° and 180°).  A degenerate tet
    gives 0° or 180° where its faces fold flat.
    """
    x = np.asarray(nodes, dtype=np.float64)[np.asarray(tets)]
    f = x[:, _FACES]  # (m, 4, 3 corners, 3)
    n = np.cross(f[:, :, 1] - f[:, :, 0], f[:, :, 2] - f[:, :, 0])  # (m, 4, 3)
    na, nb = n[:, _EDGE_FACES[:, 0]], n[:, _EDGE_FACES[:, 1]]  # (m, 6, 3)
    sin = np.linalg.norm(np.cross(na, nb), axis=2)
    cos = -np.einsum("ijk,ijk->ij", na, nb)
    return np.degrees(np.arctan2(sin, cos))


def mesh_quality(nodes: np.ndarray, tets: np.ndarray) -> dict:
    """Size and shape statistics of a tet mesh, vectorized over the tets.

    Parameters
    ----------
    nodes : (n, 3) float ndarray, mm
    tets : (m, 4) int ndarray

    Returns
    -------
    dict
        ``n_nodes`` (used by the tets), ``n_tets``; ``volume_mm3`` (sum of signed volumes),
        ``min_volume_mm3``, ``inverted`` (tets with signed volume <= 0);
        ``min_dihedral_deg``, ``max_dihedral_deg``, ``mean_min_dihedral_deg`` (mean over
        tets of each tet's smallest angle), ``frac_min_dihedral_below_10deg``;
        ``max_radius_edge_ratio`` (circumradius / shortest edge: √6/4 ≈ 0.612 for the
        regular tet, unbounded for slivers-to-be); ``min_radius_ratio`` and
        ``mean_radius_ratio`` (3 r_in / R_circ: 1 for the regular tet, 0 for a degenerate
        one); ``median_edge_mm`` (over the unique edges).  Plain Python numbers.

    Notes
    -----
    With ``V`` the volume, ``A_i`` the face areas and ``a, A`` lengths of opposite edges:
    ``r_in = 3 |V| / Σ A_i`` and ``R = √((aA+bB+cC)(aA+bB−cC)(aA−bB+cC)(−aA+bB+cC)) / (24 |V|)``.
    Dihedral angles come from the face normals (:func:`dihedral_angles`).
    """
    x, t = _tet_arrays(nodes, tets)
    p = x[t]
    edges = p[:, _EDGES[:, 1]] - p[:, _EDGES[:, 0]]  # (m, 6, 3)
    length = np.linalg.norm(edges, axis=2)  # (m, 6)
    vol = np.einsum("ij,ij->i", edges[:, 0], np.cross(edges[:, 1], edges[:, 2])) / 6.0
    f = p[:, _FACES]
    area = 0.5 * np.linalg.norm(np.cross(f[:, :, 1] - f[:, :, 0], f[:, :, 2] - f[:, :, 0]), axis=2)
    prod = length[:, _OPPOSITE[:, 0]] * length[:, _OPPOSITE[:, 1]]  # (m, 3): aA, bB, cC
    s = prod.sum(axis=1)
    heron = s * (s - 2 * prod[:, 0]) * (s - 2 * prod[:, 1]) * (s - 2 * prod[:, 2])
    absvol = np.abs(vol)
    with np.errstate(divide="ignore", invalid="ignore"):
        circum = np.sqrt(np.maximum(heron, 0.0)) / (24.0 * absvol)
        inrad = 3.0 * absvol / area.sum(axis=1)
        radius_ratio = np.where(absvol > 0, 3.0 * inrad / circum, 0.0)
        radius_edge = np.where(absvol > 0, circum / length.min(axis=1), np.inf)
    radius_ratio = np.nan_to_num(radius_ratio, nan=0.0)
    dih = dihedral_angles(x, t)
    min_dih = dih.min(axis=1)
    pairs = np.unique(np.sort(t[:, _EDGES].reshape(-1, 2), axis=1), axis=0)
    edge_len = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1)
    return {
        "n_nodes": int(len(np.unique(t))),
        "n_tets": int(len(t)),
        "volume_mm3": float(vol.sum()),
        "min_volume_mm3": float(vol.min()),
        "inverted": int((vol <= 0).sum()),
        "min_dihedral_deg": float(min_dih.min()),
        "max_dihedral_deg": float(dih.max()),
        "mean_min_dihedral_deg": float(min_dih.mean()),
        "frac_min_dihedral_below_10deg": float((min_dih < 10.0).mean()),
        "max_radius_edge_ratio": float(radius_edge.max()),
        "min_radius_ratio": float(radius_ratio.min()),
        "mean_radius_ratio": float(radius_ratio.mean()),
        "median_edge_mm": float(np.median(edge_len)),
    }


# --------------------------------------------------------------------------- surfaces


def _check_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Float64 (n, 3) vertices and int64 (m, 3) faces, or TetMeshError saying what is wrong."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise TetMeshError(f"vertices must be (n, 3) mm, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 4:
        raise TetMeshError(f"faces must be (m, 3) with m >= 4 triangles, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise TetMeshError(f"faces must be integer vertex ids, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise TetMeshError(f"faces reference vertex ids outside 0..{len(v) - 1}; fix the face list")
    bad = ~np.isfinite(v[np.unique(f)]).all(axis=1)  # unused vertices may hold NaN
    if bad.any():
        raise TetMeshError(
            f"{int(bad.sum())} vertices used by faces have NaN or inf coordinates; fix the "
            "vertex positions (or re-extract the surface) before meshing"
        )
    used, inv = np.unique(f, return_inverse=True)
    if len(used) < len(v):  # drop unreferenced vertices (they may hold anything)
        v, f = v[used], inv.reshape(f.shape)
    return v, f


def edge_problems(faces: np.ndarray) -> dict:
    """Quick closedness / manifoldness / winding check by counting edge uses.

    Parameters
    ----------
    faces : (m, 3) int ndarray

    Returns
    -------
    dict
        ``boundary_edges`` (used by one face), ``nonmanifold_edges`` (by more than two),
        ``misoriented_edges`` (two faces traversing the edge the same way); all 0 for a
        closed, edge-manifold, consistently wound surface.
    """
    f = np.asarray(faces, dtype=np.int64)
    src, dst = f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)
    n = int(f.max()) + 1
    undirected = np.minimum(src, dst) * n + np.maximum(src, dst)
    _, count = np.unique(undirected, return_counts=True)
    _, dcount = np.unique(src * n + dst, return_counts=True)
    return {
        "boundary_edges": int((count == 1).sum()),
        "nonmanifold_edges": int((count > 2).sum()),
        "misoriented_edges": int((dcount > 1).sum()),
    }


def _describe(problems: dict) -> str:
    words = {
        "boundary_edges": "boundary edges (holes)",
        "nonmanifold_edges": "edges shared by more than two faces",
        "misoriented_edges": "edges traversed the same way by both faces (flipped faces)",
    }
    return ", ".join(f"{v} {words[k]}" for k, v in problems.items() if v)


def _repair(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """trimesh repair: merge duplicates, drop degenerate faces, fill small holes, fix winding."""
    import trimesh

    m = trimesh.Trimesh(v, f, process=True, validate=True)
    trimesh.repair.fill_holes(m)
    trimesh.repair.fix_normals(m)
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _area(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) shape quality ``4√3 · area / Σ edge²`` per triangle: 1 equilateral, 0 degenerate."""
    t = np.asarray(vertices, np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    e2 = ((t[:, [1, 2, 0]] - t) ** 2).sum(axis=(1, 2))
    return 4.0 * np.sqrt(3.0) * area / np.maximum(e2, np.finfo(float).tiny)


def faces_for_edge(area_mm2: float, edge_mm: float) -> int:
    """Triangle count that tiles ``area_mm2`` with equilateral triangles of edge ``edge_mm``.

    ``round(area / (√3/4 · edge²))``.
    """
    return int(round(area_mm2 / (np.sqrt(3.0) / 4.0 * edge_mm**2)))


def _wall_faces(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, float]:
    """(m,) bool: faces lying in the plane x = min x (the chest wall), and that x."""
    x0 = float(v[np.unique(f), 0].min())
    tol = 1e-9 * float(np.ptp(v[np.unique(f)], axis=0).max())
    return (v[f, 0] <= x0 + tol).all(axis=1), x0


def _distances(pts: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(p,) distance, mm, from each point to the triangle mesh ``(v, f)`` (libigl AABB tree)."""
    import igl

    d2 = igl.point_mesh_squared_distance(
        np.ascontiguousarray(pts, np.float64), np.ascontiguousarray(v), np.ascontiguousarray(f)
    )[0]
    return np.sqrt(np.maximum(d2, 0.0))


def _wall_rim(f: np.ndarray, wall: np.ndarray) -> np.ndarray:
    """(r, 2) edges bounding the chest-wall faces ``f[wall]`` (each in exactly one of them)."""
    e = np.sort(f[wall][:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    return edges[count == 1]


def _remesh(v, f, edge_mm: float, rim: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing to ``edge_mm`` with the chest-wall rim kept (gpytoolbox).

    Botsch & Kobbelt's split / collapse / flip / tangential-relaxation iterations, projected
    back onto the input (``gpytoolbox.remesh_botsch``).  The rim edges are feature edges:
    they are split and collapsed only along the rim and their vertices stay on it, so the
    coarse wall face keeps the breast's outline (a shortest-edge collapse cut the crease and
    left the coarse wall face 1.6–6.6 mm inside it, median, at 5.4–10.8 mm edges).
    """
    import warnings

    with warnings.catch_warnings():  # gpytoolbox 0.3 imports numpy.core (deprecated)
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    kwargs = {} if rim is None or not len(rim) else {"feature_edges": rim.astype(np.int32)}
    out = gpytoolbox.remesh_botsch(
        np.array(v, np.float64, order="C"),  # writeable copies: the binding requires them
        np.array(f, np.int32, order="C"),
        i=_REMESH_ITERATIONS,
        h=float(edge_mm),
        project=True,
        **kwargs,
    )
    return np.ascontiguousarray(out[0], np.float64), np.ascontiguousarray(out[1], np.int64)


def _drop_flat_valence3(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Remove nearly flat valence-3 vertices (their three faces become one triangle).

    With the surface kept as given (TetGen ``-Y``), a vertex with three faces and its three
    neighbours must form one tet, a flat one when the vertex lies near the plane of its
    neighbours (within a quarter of √(area) of their triangle).  Vertices next to another
    candidate are left for the next of up to four passes.  Returns vertices (compacted),
    faces and the number removed.
    """
    removed = 0
    for _ in range(4):
        n = len(v)
        corners = f.reshape(-1)
        val = np.bincount(corners, minlength=n)
        pos = np.flatnonzero(val[corners] == 3)
        if len(pos) == 0:
            break
        face, k = pos // 3, pos % 3
        vert = corners[pos]
        order = np.argsort(vert, kind="stable")
        face, k, vert = face[order], k[order], vert[order]
        x = f[face, (k + 1) % 3].reshape(-1, 3)  # directed link edges x -> y, three per vertex
        y = f[face, (k + 2) % 3].reshape(-1, 3)
        c = vert[::3]
        third = (y * (x == y[:, :1])).sum(axis=1)
        tri = np.stack([x[:, 0], y[:, 0], third], axis=1)
        p = v[tri]
        nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        area2 = np.linalg.norm(nrm, axis=1)
        height = np.abs(np.einsum("ij,ij->i", v[c] - p[:, 0], nrm)) / np.maximum(area2, 1e-300)
        cand = np.zeros(n, bool)
        cand[c] = True
        lone = ~cand[x].any(axis=1)
        key = np.sort(tri, axis=1) @ np.array([n * n, n, 1])
        exists = np.isin(key, np.sort(f, axis=1) @ np.array([n * n, n, 1]))
        ok = lone & ~exists & (area2 > 0) & (height < 0.25 * np.sqrt(0.5 * area2))
        if not ok.any():
            break
        drop = np.zeros(len(f), bool)
        drop[face.reshape(-1, 3)[ok].reshape(-1)] = True
        f = np.concatenate([f[~drop], tri[ok]])
        removed += int(ok.sum())
        used, inv = np.unique(f, return_inverse=True)
        v, f = v[used], inv.reshape(f.shape)
    return v, f, removed


def _restore_volume(v, f, volume: float, fixed_x: np.ndarray | None) -> tuple[np.ndarray, float]:
    """Offset every vertex along its normal by one δ so that the enclosed volume is ``volume``.

    Vertices in ``fixed_x`` keep their x (the chest-wall plane).  δ starts at
    ``ΔV / area`` and is refined by secant steps (the volume is nearly linear in δ).
    Returns the new vertices and δ, mm.
    """
    normals = vertex_normals(v, f)
    if fixed_x is not None:
        normals[fixed_x, 0] = 0.0

    def moved(delta: float) -> np.ndarray:
        return v + delta * normals

    v_start = mesh_volume(v, f)
    d0, e0 = 0.0, v_start - volume
    d1 = -e0 / _area(v, f)
    for _ in range(_RESTORE_STEPS):
        e1 = mesh_volume(moved(d1), f) - volume
        if e1 == e0 or abs(e1) <= _RESTORE_TOL * volume:
            break
        d0, e0, d1 = d1, e1, d1 - e1 * (d1 - d0) / (e1 - e0)
    return moved(d1), float(d1)


def _snap_wall(vc: np.ndarray, fc: np.ndarray, x0: float, tol: float) -> np.ndarray:
    """Vertices of the coarse chest-wall faces, put exactly on the plane x = x0 (in place).

    Chest-wall faces: normal within :data:`_WALL_ANGLE_DEG` of −x and every corner within
    ``tol`` of the plane.  Returns the ids of the snapped vertices.
    """
    t = vc[fc]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    cos = -n[:, 0] / np.maximum(np.linalg.norm(n, axis=1), np.finfo(float).tiny)
    flat = (cos >= np.cos(np.radians(_WALL_ANGLE_DEG))) & (np.abs(t[:, :, 0] - x0) <= tol).all(1)
    ids = np.unique(fc[flat])
    vc[ids, 0] = x0
    return ids


def _closed_outward(v, f, repair: bool) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """The surface, repaired if needed and allowed, closed, manifold and outward."""
    problems = edge_problems(f)
    repaired = None
    if any(problems.values()):
        if not repair:
            raise TetMeshError(
                f"outer surface is not watertight and manifold: {_describe(problems)}; repair "
                "it with `phantomgen validate` / pass repair=True, or mesh it with "
                "method='ftetwild', which accepts open or non-manifold surfaces"
            )
        v, f = _repair(v, f)
        after = edge_problems(f) if len(f) >= 4 else problems
        if any(after.values()):
            raise TetMeshError(
                f"outer surface is not watertight and manifold: {_describe(problems)}; the "
                f"automatic repair left {_describe(after)}. Fix the surface (e.g. rebuild it "
                "from its label volume) or mesh it with method='ftetwild'"
            )
        repaired = {k: n for k, n in problems.items() if n}
    volume = mesh_volume(v, f)
    if volume <= 0:
        if not repair:
            raise TetMeshError(
                f"outer surface encloses a non-positive volume ({volume:.6g} mm³): its faces "
                "are wound inward; flip them (faces[:, ::-1]) or pass repair=True"
            )
        f = f[:, ::-1].copy()
        repaired = {**(repaired or {}), "inward_winding": 1}
    return v, f, repaired


def prepare_surface(
    vertices: np.ndarray, faces: np.ndarray, *, edge_mm: float, repair: bool = True
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Check, optionally repair and coarsen a closed surface for tetrahedralization.

    Parameters
    ----------
    vertices : (n, 3) float ndarray, mm
    faces : (m, 3) int ndarray
        Counter-clockwise seen from outside.
    edge_mm : float
        Target edge length of the coarse surface, mm.
    repair : bool
        Try to repair a surface that is not closed, manifold and outward (trimesh: merge
        duplicate vertices, drop degenerate and duplicate faces, fill one-triangle and quad
        holes, make the winding consistent and outward) before giving up.

    Returns
    -------
    vertices : (k, 3) float64 ndarray, mm
    faces : (g, 3) int64 ndarray
        Closed, manifold, outward, self-intersection-free surface with edges of about
        ``edge_mm`` (not remeshed when the input has fewer than 1/0.9 times the faces of
        equilateral triangles of that edge) and the input's enclosed volume.
    report : dict
        ``edge_mm``, ``faces_before``, ``faces_after``, ``target_faces``,
        ``volume_before_mm3``, ``volume_after_mm3``, ``volume_relative_change``,
        ``volume_offset_mm`` (see Notes), ``hausdorff_mm`` (largest vertex-to-surface
        distance, both ways), ``median_edge_mm``, ``min_triangle_quality``
        (4√3·area / Σ edge², 1 equilateral), ``repaired`` (what the repair fixed, or None),
        ``valence3_removed`` (flat valence-3 vertices dropped), ``chest_wall_x_mm`` and
        ``chest_wall_snapped`` (coarse vertices put on the flat face at the smallest x; None
        without such a face), ``volume_restore_converged`` (the volume-restoring offset
        reached ``volume_restore_tolerance``; refused beyond 0.1 %), ``timings``
        (``{"total_s": s}``, the only time-dependent entry).

    Raises
    ------
    TetMeshError
        Bad arrays, NaN coordinates, a surface that is not (and cannot be repaired into) a
        closed outward manifold, or a coarse surface that fails
        :func:`phantomgen.core.meshcheck.surface_problems`.

    Notes
    -----
    Coarsening is isotropic remeshing (Botsch & Kobbelt 2004, ``gpytoolbox.remesh_botsch``,
    projected onto the input): near-equilateral triangles of about ``edge_mm`` everywhere,
    which TetGen needs to avoid slivers.  (Quadric decimation, ``fast_simplification``,
    keeps the shape but leaves needle triangles along creases such as the chest-wall rim,
    and TetGen then makes near-degenerate tets there.)  The rim of the chest wall (the flat
    face at the smallest x, x = 0 in a phantom) is a feature line the remeshing keeps, so
    the coarse wall face has the breast's outline: the shortest-edge collapse used before
    (``igl.decimate``) cut the crease, leaving the wall face 8–21 % smaller and the
    breast's own wall ring outside the tet mesh (``compress_fe`` then refused 5–20 k tet
    meshes of the default breast for the wall pull; benchmarks/chest_wall_meshes.py).
    Chords lie inside a convex surface, so every vertex is then moved out along its normal
    by one offset ``δ`` that restores the enclosed volume (secant steps from ΔV / area;
    0.1–0.4 mm).  The wall stays flat: vertices of coarse faces facing −x within 5° and
    within ``0.1 · edge_mm`` of its plane are put exactly on it and keep their x in the
    offset.
    """
    t0 = time.perf_counter()
    edge_mm = _positive(edge_mm, "edge_mm", " of mm")
    v, f = _check_arrays(vertices, faces)
    v, f, repaired = _closed_outward(v, f, repair)
    vol0 = mesh_volume(v, f)
    area = _area(v, f)
    target = max(faces_for_edge(area, edge_mm), 64)
    wall, x0 = _wall_faces(v, f)
    has_wall = bool(wall.any()) and _area(v, f[wall]) > 0.01 * area
    problems: list[str] = []
    rim = _wall_rim(f, wall) if has_wall else None
    # at least 64 faces; a surface not finer than the target is kept as it is
    edge_eff = min(edge_mm, float(np.sqrt(area / (64 * np.sqrt(3.0) / 4.0))))
    for grow in (1.0, 1.5, 2.25):  # retry finer if coarsening broke the surface
        if target >= 0.9 * len(f):
            vc, fc = v.copy(), f.copy()
        else:
            vc, fc = _remesh(v, f, edge_eff / np.sqrt(grow), rim)
        vc, fc, n_valence3 = _drop_flat_valence3(vc, fc)
        snapped = _snap_wall(vc, fc, x0, _SNAP_FRACTION * edge_mm) if has_wall else None
        vc, offset = _restore_volume(vc, fc, vol0, snapped)
        problems = surface_problems(vc, fc)
        if not problems:
            break
    else:
        raise TetMeshError(
            "the coarsened outer surface is not a valid closed surface ("
            + "; ".join(problems)
            + "); the input probably self-intersects or has very thin parts: check it with "
            "`phantomgen validate`, choose a smaller edge, or use method='ftetwild'"
        )
    vol1 = mesh_volume(vc, fc)
    restore_err = float(vol1 / vol0 - 1.0)
    if not abs(restore_err) <= _RESTORE_LIMIT:
        raise TetMeshError(
            f"the coarsened outer surface encloses {vol1:.6g} mm³ instead of the input's "
            f"{vol0:.6g} mm³ (relative {restore_err:+.2g}) after {_RESTORE_STEPS} secant steps "
            f"of the volume-restoring offset (limit {_RESTORE_LIMIT:.2g}); the surface probably "
            "has very thin parts: choose a smaller edge, or use method='ftetwild'"
        )
    haus = max(_distances(vc, v, f).max(), _distances(v[np.unique(f)], vc, fc).max())
    t = vc[fc]
    edge = np.linalg.norm(t[:, [1, 2, 0]] - t, axis=2)
    report = {
        "edge_mm": float(edge_mm),
        "faces_before": int(len(f)),
        "faces_after": int(len(fc)),
        "target_faces": int(target),
        "volume_before_mm3": float(vol0),
        "volume_after_mm3": float(vol1),
        "volume_relative_change": float(vol1 / vol0 - 1.0),
        "volume_offset_mm": offset,
        # the secant offset's target is 1e-9; a result within _RESTORE_LIMIT is kept
        "volume_restore_tolerance": _RESTORE_TOL,
        "volume_restore_converged": bool(abs(vol1 - vol0) <= _RESTORE_TOL * abs(vol0)),
        "hausdorff_mm": float(haus),
        "median_edge_mm": float(np.median(edge)),
        "min_triangle_quality": float(triangle_quality(vc, fc).min()),
        "repaired": repaired,
        "valence3_removed": n_valence3,
        "chest_wall_x_mm": x0 if has_wall else None,
        "chest_wall_snapped": int(len(snapped)) if has_wall else None,
        "timings": {"total_s": time.perf_counter() - t0},  # the one time-dependent entry
    }
    return vc, fc, report


# --------------------------------------------------------------------------- meshing


def edge_for_tets(volume_mm3: float, n_tets: float, method: str = "tetgen") -> float:
    """Target edge length, mm, that gives about ``n_tets`` tets in ``volume_mm3``.

    ``h = (V / (β · N))^(1/3)`` with β = :data:`TET_VOLUME_FACTOR` [method], the mean tet
    volume in units of h³ measured on breast phantoms.
    """
    return float((volume_mm3 / (TET_VOLUME_FACTOR[method] * n_tets)) ** (1.0 / 3.0))


def _finish(nodes, tets) -> tuple[np.ndarray, np.ndarray]:
    """Positively oriented int64 tets over the used nodes only (renumbered in order)."""
    nodes = np.asarray(nodes, np.float64)
    tets = np.asarray(tets, np.int64)
    used, inv = np.unique(tets, return_inverse=True)
    nodes, tets = nodes[used], inv.reshape(tets.shape)
    neg = signed_tet_volumes(nodes, tets) < 0
    tets[neg] = tets[neg][:, [0, 1, 3, 2]]
    return nodes, tets


@contextlib.contextmanager
def _scratch_cwd():
    """Run a mesher in a temporary working directory, removed afterwards.

    fTetWild writes ``__tracked_surface.stl`` and a failed TetGen ``-Y`` run writes
    ``_skipped.face`` / ``_skipped.node`` into the current directory.  (The working
    directory is per process: do not mesh from several threads at once.)
    """
    old = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="phantomgen-tetmesh-") as tmp:
        os.chdir(tmp)
        try:
            yield
        finally:
            os.chdir(old)


def _run_tetgen(v, f, h: float, min_dihedral_deg, max_radius_edge, n_est: float):
    """TetGen quality mesh; first keeping the surface (``-Y``), else letting TetGen split it."""
    import tetgen

    opts = {
        "quality": True,
        "minratio": float(max_radius_edge),
        "mindihedral": float(min_dihedral_deg),
        "fixedvolume": True,
        "maxvolume": float(_MAXVOLUME_FACTOR * h**3 / (6.0 * np.sqrt(2.0))),
        "nobisect": True,
        "steinerleft": int(max(100_000, 2 * n_est)),
        **_TETGEN_OPTIMIZE,
    }
    try:
        with _scratch_cwd():
            nodes, tets = tetgen.TetGen(v, f).tetrahedralize(**opts)[:2]
    except RuntimeError:
        opts["nobisect"] = False
        try:
            with _scratch_cwd():
                nodes, tets = tetgen.TetGen(v, f).tetrahedralize(**opts)[:2]
        except RuntimeError as exc:
            raise TetMeshError(
                f"TetGen failed on the prepared surface ({exc}); the surface may self-"
                "intersect after coarsening: choose a smaller edge or use method='ftetwild'"
            ) from exc
    return nodes, tets, opts


def _run_ftetwild(v, f, h: float, stop_energy: float = _FTETWILD_STOP_ENERGY):
    """One fTetWild run with target edge ``h``; returns nodes, tets and the options used."""
    import pytetwild

    opts = {
        "edge_length_abs": float(h),
        "epsilon": _FTETWILD_EPSILON,
        "stop_energy": float(stop_energy),
        "optimize": True,
        "num_threads": 1,
    }
    try:
        with _scratch_cwd():
            nodes, tets = pytetwild.tetrahedralize(
                np.ascontiguousarray(v, np.float64),
                np.ascontiguousarray(f, np.int32),
                quiet=True,
                **opts,
            )
    except RuntimeError as exc:
        raise TetMeshError(f"fTetWild failed ({exc}); check the surface") from exc
    return nodes, tets, opts


def _ftetwild_near_target(v, f, h: float, n_target: float | None):
    """fTetWild, re-run (at most twice) with a rescaled edge when the count misses the target.

    fTetWild's count is not smooth in the edge length (on a 50 mm sphere: 16.9 k tets at
    h = 7.7 mm, 6.9 k at 8.3 mm), so when a run lands outside a factor
    :data:`_FTETWILD_COUNT_FACTOR` of ``n_target`` the edge is scaled by
    (count / target)^(1/3), and if that overshoots the other way, bisected geometrically;
    the run closest to the target (in log count) is kept.  A kept mesh with a dihedral angle
    below :data:`_FTETWILD_RETRY_DIHEDRAL_DEG` is re-run at fTetWild's default stop energy
    (the raised one is 1.4-1.7x faster but leaves a sliver on some inputs).  Returns nodes,
    tets, options and the attempts ``[{"edge_mm", "n_tets"}]``, the kept one first.
    """
    runs = [(h, *_run_ftetwild(v, f, h))]
    if n_target is not None:
        tol = np.log(_FTETWILD_COUNT_FACTOR)

        def miss(run) -> float:  # signed log of count / target
            return float(np.log(max(len(run[2]), 1) / n_target))

        if abs(miss(runs[0])) > tol:
            h1 = h * np.exp(miss(runs[0]) / 3.0)
            runs.append((h1, *_run_ftetwild(v, f, h1)))
            if abs(miss(runs[1])) > tol and miss(runs[0]) * miss(runs[1]) < 0:
                h2 = float(np.sqrt(h * h1))
                runs.append((h2, *_run_ftetwild(v, f, h2)))
        runs.sort(key=lambda run: abs(miss(run)))
    attempts = [{"edge_mm": float(e), "n_tets": int(len(t))} for e, _, t, _ in runs]
    h_kept, nodes, tets, opts = runs[0]
    if _min_dihedral(nodes, tets) < _FTETWILD_RETRY_DIHEDRAL_DEG:
        # a sliver the optimization left at the raised stop energy: fTetWild's own default
        # removes it (16 of 16 runs where 20 left 3.8-4.7 deg in 11 of 16, a 50 mm sphere)
        nodes, tets, opts = _run_ftetwild(v, f, h_kept, stop_energy=_FTETWILD_DEFAULT_ENERGY)
        attempts.insert(0, {"edge_mm": float(h_kept), "n_tets": int(len(tets))})
    return nodes, tets, opts, attempts


def _min_dihedral(nodes, tets) -> float:
    """Smallest dihedral angle (degrees) of a raw mesher output, oriented as `_finish` does."""
    n, t = _finish(nodes, tets)
    return float(dihedral_angles(n, t).min()) if len(t) else 0.0


def _is_number(x) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)


def _positive(x, name: str, unit: str = "") -> float:
    if not (_is_number(x) and np.isfinite(x) and x > 0):
        raise TetMeshError(f"{name} must be a positive number{unit}, got {x!r}")
    return float(x)


def _edge_and_estimate(volume: float, method: str, target_tets, edge_mm) -> tuple[float, float]:
    """Edge length (mm) and the estimated tet count, checked against MIN_TETS / MAX_TETS."""
    if target_tets is not None and edge_mm is not None:
        raise TetMeshError("give target_tets or edge_mm, not both")
    if edge_mm is None:
        n = DEFAULT_TARGET_TETS if target_tets is None else target_tets
        h = edge_for_tets(volume, _positive(n, "target_tets"), method)
    else:
        h = _positive(edge_mm, "edge_mm", " of mm")
    n_est = volume / (TET_VOLUME_FACTOR[method] * h**3)
    if not MIN_TETS <= n_est <= MAX_TETS:
        lo, hi = edge_for_tets(volume, MAX_TETS, method), edge_for_tets(volume, MIN_TETS, method)
        raise TetMeshError(
            f"an edge of {h:.3g} mm gives about {n_est:.3g} tets in this {volume / 1e3:.4g} mL "
            f"surface; the mesher accepts {MIN_TETS} to {MAX_TETS} tets (edge {lo:.3g} to "
            f"{hi:.3g} mm): choose target_tets or edge_mm in that range"
        )
    return h, n_est


def _check_bounds(min_dihedral_deg, max_radius_edge) -> None:
    """TetGen quality bounds that terminate with about the requested count."""
    lo, hi = _MIN_DIHEDRAL_RANGE
    if not (_is_number(min_dihedral_deg) and lo <= min_dihedral_deg <= hi):
        raise TetMeshError(
            f"min_dihedral_deg must be within {lo}-{hi}°, got {min_dihedral_deg!r}: TetGen "
            "cannot enforce more (25° gave 7x the target count and 10x the time)"
        )
    if not (_is_number(max_radius_edge) and max_radius_edge >= _MIN_RADIUS_EDGE):
        raise TetMeshError(
            f"max_radius_edge must be >= {_MIN_RADIUS_EDGE}, got {max_radius_edge!r}: TetGen "
            "may not terminate for tighter radius-edge bounds"
        )


def _check_mesh(method, nodes, tets, quality, surf_volume) -> float:
    """Relative volume error vs the boundary input; TetMeshError when the mesh is unusable."""
    err = quality["volume_mm3"] / surf_volume - 1.0 if surf_volume else 0.0
    if abs(err) > _VOLUME_TOL:
        raise TetMeshError(
            f"the {method} mesh encloses {quality['volume_mm3']:.6g} mm³ but its boundary "
            f"input {surf_volume:.6g} mm³ ({err:+.1%}); the surface is probably not closed or "
            "self-intersects: repair it, or try the other method"
        )
    scale = float(np.ptp(nodes, axis=0).max()) ** 3
    if quality["min_volume_mm3"] <= 1e-14 * scale:
        raise TetMeshError(
            f"{method} produced degenerate (zero-volume) tets (smallest "
            f"{quality['min_volume_mm3']:.3g} mm³), which fem.TetMesh rejects; try the other "
            "method or a slightly different edge length"
        )
    return err


def tetrahedralize(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    method: str = "tetgen",
    target_tets: int | None = None,
    edge_mm: float | None = None,
    min_dihedral_deg: float = 10.0,
    max_radius_edge: float = 1.5,
    repair: bool = True,
    surface_edge_mm: float | None = None,
) -> TetResult:
    """Fill a closed surface (a breast's outer skin) with linear tetrahedra.

    Parameters
    ----------
    vertices : (n, 3) float ndarray, mm
    faces : (m, 3) int ndarray
        Closed, outward surface (``method="ftetwild"`` also takes open, non-manifold or
        self-intersecting ones).
    method : {"tetgen", "ftetwild"}
    target_tets : int, optional
        Approximate element count; :data:`DEFAULT_TARGET_TETS` when neither it nor
        ``edge_mm`` is given.  The edge length is then ``h = (V / (β · N))^(1/3)`` with V
        the enclosed volume and β = :data:`TET_VOLUME_FACTOR` [method] (the mean tet volume
        in units of h³; see :func:`edge_for_tets`).  Measured counts: TetGen 0.96–0.99 N
        on a 600 mL breast (20 k–100 k) and 0.93–0.97 N on 50–80 mm ellipsoids; fTetWild,
        re-run when more than 1.4x off, 0.66–1.3 N.
    edge_mm : float, optional
        Target edge length instead of ``target_tets``, mm.
    min_dihedral_deg : float
        TetGen's dihedral-angle goal (``-q/d``), 0–20°; a goal of its refinement and
        optimization, not a guarantee (see ``quality``): 10° (default) and 18° both leave a
        smallest angle of about 4° on breasts, and 18° costs 30 % more tets.
    max_radius_edge : float
        TetGen's radius–edge bound (``-q``), >= 1.1; 1.5 (default) vs 1.3 or 2.0 changes the
        count and angles by a few per cent only.
    repair : bool
        Passed to :func:`prepare_surface`.
    surface_edge_mm : float, optional
        Edge length of the coarsened boundary surface, mm (default: the interior edge h).
        A finer boundary keeps the mesh close to the input surface (the surfaces carried by
        the FE field then lie inside the mesh) while the interior grades out to h; the
        element count then exceeds the ``target_tets`` estimate.

    Returns
    -------
    TetResult

    Raises
    ------
    TetMeshError
        Unknown method, TetGen bounds outside the ranges above, both or invalid
        ``target_tets`` / ``edge_mm``, an estimate below
        1 000 or above 2 000 000 tets, a surface that cannot be prepared (see
        :func:`prepare_surface`), a mesher failure, a mesh whose volume differs from its
        boundary input by more than 2 %, or degenerate tets.

    Notes
    -----
    TetGen meshes the prepared surface (edge h) with ``-pq{max_radius_edge}/
    {min_dihedral_deg}a{1.5 h³/(6√2)}Y`` (the volume bound of 1.5 regular tets of edge h)
    plus stronger sliver optimization (:data:`_TETGEN_OPTIMIZE`); ``-Y`` keeps the surface
    as the mesh boundary, and if TetGen cannot recover it that way it is run again allowing
    Steiner points on the surface.  fTetWild gets the prepared surface when it can be
    prepared (much faster and lets it keep the chest-wall plane) and the raw input
    otherwise, with ``edge_length_abs = h``, envelope ``1e-3`` of the bounding-box diagonal,
    AMIPS stop energy 20 and one thread; given a target count it is re-run (at most twice)
    with a rescaled edge when its count is off by more than 1.4x (``ftetwild_attempts`` in
    ``parameters``).
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise TetMeshError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    _check_bounds(min_dihedral_deg, max_radius_edge)
    v, f = _check_arrays(vertices, faces)
    clean = not any(edge_problems(f).values())
    # of an open surface only a rough size for the edge length
    volume = abs(mesh_volume(v, f))
    h, n_est = _edge_and_estimate(volume, method, target_tets, edge_mm)
    sh = (
        h
        if surface_edge_mm is None
        else min(_positive(surface_edge_mm, "surface_edge_mm", " of mm"), h)
    )
    prep, prepare_error, attempts = None, None, None
    if method == "tetgen":
        sv, sf, prep = prepare_surface(v, f, edge_mm=sh, repair=repair)
        t_mesher = time.perf_counter()
        nodes, tets, opts = _run_tetgen(sv, sf, h, min_dihedral_deg, max_radius_edge, n_est)
    else:
        try:
            sv, sf, prep = prepare_surface(v, f, edge_mm=sh, repair=repair)
        except TetMeshError as exc:
            sv, sf, prepare_error = v, f, str(exc)
        n_target = None if edge_mm is not None else (target_tets or DEFAULT_TARGET_TETS)
        t_mesher = time.perf_counter()
        nodes, tets, opts, attempts = _ftetwild_near_target(sv, sf, h, n_target)
    mesher_s = time.perf_counter() - t_mesher
    timings = {"prepare_s": None, "mesher_s": mesher_s}
    if prep is not None:  # its time goes to the timings, the rest into the parameters
        prep = dict(prep)
        timings["prepare_s"] = prep.pop("timings")["total_s"]
    if len(tets) == 0:
        raise TetMeshError(f"{method} returned no tets; check that the surface is closed")
    nodes, tets = _finish(nodes, tets)
    quality = mesh_quality(nodes, tets)
    closed = prep is not None or clean
    surf_volume = abs(mesh_volume(sv, sf)) if closed else None
    err = _check_mesh(method, nodes, tets, quality, surf_volume)
    parameters = {
        "method": method,
        "target_tets": None if edge_mm is not None else int(target_tets or DEFAULT_TARGET_TETS),
        "edge_mm": h,
        "surface_edge_mm": sh,
        "estimated_tets": float(n_est),
        "tet_volume_factor": TET_VOLUME_FACTOR[method],
        "min_dihedral_deg": float(min_dihedral_deg) if method == "tetgen" else None,
        "max_radius_edge": float(max_radius_edge) if method == "tetgen" else None,
        "repair": bool(repair),
        "mesher_options": opts,
        "input_faces": int(len(f)),
        "input_closed": bool(clean),
        "input_volume_mm3": float(volume),
        "surface_volume_mm3": surf_volume,
        "mesh_volume_error_vs_surface": float(err) if closed else None,
        "mesh_volume_error_vs_input": float(quality["volume_mm3"] / volume - 1.0),
        "prepare": prep,
        "prepare_error": prepare_error,
        "ftetwild_attempts": attempts,
        # fTetWild's count (re-run at most twice) ended within the factor of the target; when
        # False the mesh is kept (the attempts say how far off it is)
        "ftetwild_count_within_factor": _within_factor(attempts, edge_mm, target_tets),
    }
    total = time.perf_counter() - t0
    return TetResult(
        nodes=_readonly(nodes),
        tets=_readonly(tets),
        surface=(_readonly(sv), _readonly(sf)),
        quality=quality,
        method=method,
        parameters=parameters,
        wall_time_s=total,
        timings={**timings, "total_s": total},
    )


def _within_factor(attempts, edge_mm, target_tets) -> bool | None:
    """Whether fTetWild's kept count is within :data:`_FTETWILD_COUNT_FACTOR` of the target
    (None without a target count or for TetGen)."""
    if attempts is None or edge_mm is not None:
        return None
    target = int(target_tets or DEFAULT_TARGET_TETS)
    miss = abs(np.log(max(attempts[0]["n_tets"], 1) / target))
    return bool(miss <= np.log(_FTETWILD_COUNT_FACTOR))
