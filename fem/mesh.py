"""Linear tetrahedral meshes: validation, boundary faces and small structured generators."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .errors import FEMError

__all__ = ["TetMesh", "box_mesh", "half_ellipsoid_mesh", "orient", "signed_volumes"]

# Kuhn split of a hex into 6 tets sharing the main diagonal (corner 0 -> corner 7);
# corners are numbered by bits (i, j, k) -> 4 i + 2 j + k.  Conforming on structured grids.
_KUHN = ((4, 6), (6, 2), (2, 3), (3, 1), (1, 5), (5, 4))


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of each tet, (m,) float, mm³ (positive for right-handed node order)."""
    x = nodes[tets]
    d = x[:, 1:] - x[:, :1]
    return np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) / 6.0


def orient(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Copy of ``tets`` (m, 4) int with columns 2 and 3 swapped where the volume is negative."""
    tets = np.array(tets, dtype=np.int64, copy=True)
    neg = signed_volumes(np.asarray(nodes, float), tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class TetMesh:
    """A linear tetrahedral mesh with one material id per tet.

    Parameters
    ----------
    nodes : (n, 3) float, mm
        Reference (undeformed) node coordinates.
    tets : (m, 4) int
        Node ids of each tet, ordered so the signed volume is positive.
    material : (m,) int, optional
        Material id of each tet (keys of the material dict given to ``Problem``);
        all zero if omitted.

    The arrays are copied and stored read-only.  Inverted or degenerate tets, ids out of
    range and unused nodes are errors (:class:`FEMError`) that name the offending tets.
    """

    nodes: np.ndarray
    tets: np.ndarray
    material: np.ndarray = field(default=None)

    def __post_init__(self):
        nodes = np.asarray(self.nodes, dtype=np.float64)
        tets = np.asarray(self.tets)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) < 4:
            raise FEMError(f"nodes must be (n, 3) with n >= 4, got shape {nodes.shape}")
        if not np.isfinite(nodes).all():
            raise FEMError("nodes contain NaN or inf; clean the mesh before solving")
        if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
            raise FEMError(f"tets must be (m, 4) with m >= 1, got shape {tets.shape}")
        if not np.issubdtype(tets.dtype, np.integer):
            raise FEMError(f"tets must be integer node ids, got dtype {tets.dtype}")
        tets = tets.astype(np.int64)
        bad = (tets < 0) | (tets >= len(nodes))
        if bad.any():
            rows = np.flatnonzero(bad.any(axis=1))
            raise FEMError(
                f"{len(rows)} tets reference node ids outside 0..{len(nodes) - 1} "
                f"(first: tet {rows[0]} = {tets[rows[0]].tolist()}); renumber the nodes"
            )
        vol = signed_volumes(nodes, tets)
        scale = np.ptp(nodes, axis=0).max() ** 3
        tiny = np.abs(vol) <= 1e-14 * scale
        if tiny.any():
            rows = np.flatnonzero(tiny)
            raise FEMError(
                f"{len(rows)} degenerate (zero-volume) tets, first {rows[:5].tolist()}; "
                "remove slivers or remesh"
            )
        if (vol < 0).any():
            rows = np.flatnonzero(vol < 0)
            raise FEMError(
                f"{len(rows)} inverted tets (negative signed volume), first {rows[:5].tolist()}; "
                "reorder their nodes (swap the last two, e.g. with fem.mesh.orient)"
            )
        used = np.zeros(len(nodes), bool)
        used[tets.ravel()] = True
        if not used.all():
            raise FEMError(
                f"{int((~used).sum())} nodes belong to no tet (first {np.flatnonzero(~used)[:5]}"
                "); drop them (they would make the stiffness matrix singular)"
            )
        mat = np.zeros(len(tets), np.int64) if self.material is None else np.asarray(self.material)
        if mat.shape != (len(tets),) or not np.issubdtype(mat.dtype, np.integer):
            raise FEMError(
                f"material must be (m,) = ({len(tets)},) int, got {mat.shape} {mat.dtype}"
            )
        object.__setattr__(self, "nodes", _readonly(nodes))
        object.__setattr__(self, "tets", _readonly(tets))
        object.__setattr__(self, "material", _readonly(mat.astype(np.int64)))

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_tets(self) -> int:
        return len(self.tets)

    @cached_property
    def volumes(self) -> np.ndarray:
        """(m,) float, mm³: reference volume of each tet."""
        return _readonly(signed_volumes(self.nodes, self.tets))

    @cached_property
    def boundary_faces(self) -> np.ndarray:
        """(f, 3) int: faces used by one tet only, ordered with outward normals."""
        t = self.tets
        faces = np.concatenate([t[:, [1, 2, 3]], t[:, [0, 3, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 1]]])
        key = np.sort(faces, axis=1)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return _readonly(faces[cnt[inv.ravel()] == 1])

    @cached_property
    def boundary_nodes(self) -> np.ndarray:
        """(b,) int: ids of nodes on the boundary."""
        return _readonly(np.unique(self.boundary_faces))

    @cached_property
    def edge_length(self) -> np.ndarray:
        """(n,) float, mm: mean length of the edges at each node (the local mesh size)."""
        t = self.tets
        e = np.concatenate([t[:, [i, j]] for i in range(4) for j in range(i + 1, 4)])
        e = np.unique(np.sort(e, axis=1), axis=0)
        ln = np.linalg.norm(self.nodes[e[:, 0]] - self.nodes[e[:, 1]], axis=1)
        s = np.bincount(e.ravel(), np.repeat(ln, 2), self.n_nodes)
        return _readonly(s / np.bincount(e.ravel(), minlength=self.n_nodes))


def _grid_tets(shape: tuple[int, int, int]) -> np.ndarray:
    nx, ny, nz = shape
    idx = np.arange((nx + 1) * (ny + 1) * (nz + 1)).reshape(nx + 1, ny + 1, nz + 1)
    c = [
        idx[i : nx + i, j : ny + j, k : nz + k].ravel()
        for i in (0, 1)
        for j in (0, 1)
        for k in (0, 1)
    ]
    return np.concatenate([np.stack([c[0], c[a], c[b], c[7]], 1) for a, b in _KUHN])


def box_mesh(shape: tuple[int, int, int], size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)) -> TetMesh:
    """Structured tet mesh of a box: ``shape`` cells per axis, 6 tets per cell.

    Node ``(i, j, k)`` has id ``(i (ny+1) + j) (nz+1) + k``; coordinates in mm.
    """
    nx, ny, nz = shape
    ax = [np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, size, shape, strict=True)]
    nodes = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    tets = _grid_tets((nx, ny, nz))
    return TetMesh(nodes, orient(nodes, tets))


def half_ellipsoid_mesh(axes=(60.0, 80.0, 50.0), n: int = 8) -> TetMesh:
    """Half-ellipsoid x >= 0 with semi-axes ``axes`` (mm), flat face on x = 0 (a chest wall).

    A structured cube of 2n x 2n x n... cells mapped smoothly onto the half-ball
    (cube-to-sphere map) and scaled: 6 (2n)² n tets, e.g. n = 16 gives 98 304 tets.
    """
    m = _grid_tets((n, 2 * n, 2 * n))
    g = np.stack(
        np.meshgrid(
            np.linspace(0, 1, n + 1),
            np.linspace(-1, 1, 2 * n + 1),
            np.linspace(-1, 1, 2 * n + 1),
            indexing="ij",
        ),
        -1,
    ).reshape(-1, 3)
    x, y, z = g.T
    x2, y2, z2 = x * x, y * y, z * z
    p = np.stack(
        [
            x * np.sqrt(1 - y2 / 2 - z2 / 2 + y2 * z2 / 3),
            y * np.sqrt(1 - z2 / 2 - x2 / 2 + z2 * x2 / 3),
            z * np.sqrt(1 - x2 / 2 - y2 / 2 + x2 * y2 / 3),
        ],
        1,
    ) * np.asarray(axes, float)
    return TetMesh(p, orient(p, m))
