"""Pressure recovery: a stable nodal and element pressure from the nodal-J̄ solution.

With the nodal volumetric formulation the equilibrium sees the nodal pressures
p_a = U'(J̄_a)/V_a only through their element means p̄_e = ¼ Σ_{a∈e} p_a (the force is
Σ_e p̄_e ∂v_e/∂x).  A nodal pattern whose element means (nearly) vanish — the
checkerboard of nodally averaged tets — is hardly controlled by equilibrium and shows up
as noise in p_a at ν ≥ 0.499.  Every recovery here starts from what the equilibrium
sees, the element field p̄.

Default (``METHOD = "patch"``): at interior nodes the Zienkiewicz–Zhu superconvergent
patch recovery (:func:`patch_recovery`: the volume-weighted least-squares linear fit to
p̄ at the centroids of the node's tets, evaluated at the node), at boundary nodes the L2
projection of p̄ onto continuous linear (P1) fields (:func:`consistent_projection`),

    M p = b,   M_ab = ∫ N_a N_b dV (consistent P1 "mass"),   b_a = Σ_{e∋a} V_e p̄_e / 4,

i.e. p = M⁻¹ M₁ p_raw with M₁ = Aᵀ diag(V) A the one-point (centroid) mass matrix and A
the element-mean operator.  Both reproduce constants and remove the exact null patterns
of A (p̄ = 0 there).  The projection's gain on a pattern lies in [0, 1] (per tet
M − M₁ = V/20 (I − ¼ 11ᵀ) ≥ 0) and is only partial on the near-null patterns, which
survive in the interior at ν = 0.4999; the patch fit reproduces linear fields exactly
and averages each node over the 20–30 element means of its patch, which removes them.
At a boundary node the patch lies on one side and the fit extrapolates (noise and rim
gradients amplified), so the boundary keeps the projection.  ``passes`` > 1 repeats the
cycle element mean → recovery (smoother, flatter extremes; the default is one).  The
measurements behind the choice (against felupe-MINI, benchmarks/fem_pressure.py) and
the rejected alternatives are in docs/fem.md.

Cost: the patch fit is 14 ``bincount`` s over the (tet, corner) pairs and one batched
4 × 4 solve; M is applied element-wise (two ``bincount`` s, no matrix assembled) inside
a Jacobi-preconditioned conjugate gradient solve whose condition number after Jacobi
scaling is bounded independently of the mesh size (≤ 5 per tet), so ~25 iterations
reach 1e-12 — O(m), nothing next to one Newton iteration.  Post-processing only: the
displacements and forces of the solve are not touched.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "METHOD",
    "PASSES",
    "boundary_node_mask",
    "consistent_projection",
    "element_mean",
    "lumped_projection",
    "nodal_projection",
    "patch_recovery",
    "recover_pressure",
]


#: Default number of recovery cycles (element mean → nodal recovery).  One cycle keeps
#: felupe-MINI's spread and extremes (benchmarks/fem_pressure.py); a second smooths
#: further but flattens the spread to ~0.8–0.9x and the 99th percentile to ~0.6x MINI's.
PASSES = 1

#: Default method: "patch" (Zienkiewicz–Zhu patch recovery of the element pressure at
#: interior nodes, the consistent L2 projection at boundary nodes); see
#: :func:`recover_pressure` and docs/fem.md for the choice.
METHOD = "patch"

_METHODS = ("patch", "consistent", "lumped")


def element_mean(p_nodal: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(n,) nodal field -> (m,) mean over each tet's four nodes."""
    return np.asarray(p_nodal)[tets].mean(axis=1)


def nodal_projection(p_elem: np.ndarray, tets: np.ndarray, V: np.ndarray, n: int) -> np.ndarray:
    """(m,) element field -> (n,) volume-weighted mean over the tets at each node
    (the lumped L2 projection)."""
    w = np.bincount(tets.ravel(), np.repeat(V, 4), n)
    s = np.bincount(tets.ravel(), np.repeat(V * p_elem, 4), n)
    return s / np.where(w > 0, w, 1.0)


lumped_projection = nodal_projection


def _mass_apply(p, tets, V, n):
    """Consistent P1 mass times p: per tet V/20 (p_a + Σ_b p_b)."""
    pl = p[tets]
    y = (V / 20.0)[:, None] * (pl + pl.sum(axis=1, keepdims=True))
    return np.bincount(tets.ravel(), y.ravel(), n)


def consistent_projection(
    p_elem: np.ndarray,
    tets: np.ndarray,
    V: np.ndarray,
    n: int,
    rtol: float = 1e-12,
    max_iter: int = 500,
) -> np.ndarray:
    """(m,) element field -> (n,) its L2 projection onto continuous P1: M p = b.

    Jacobi-preconditioned CG started from the lumped projection; stops at
    ‖r‖ ≤ rtol ‖b‖.  Nodes in no tet get 0.
    """
    tets = np.asarray(tets)
    b = np.bincount(tets.ravel(), np.repeat(V * p_elem / 4.0, 4), n)
    d = np.bincount(tets.ravel(), np.repeat(V / 10.0, 4), n)  # diag(M)
    used = d > 0
    dinv = np.where(used, 1.0 / np.where(used, d, 1.0), 0.0)
    x = nodal_projection(p_elem, tets, V, n)
    r = b - _mass_apply(x, tets, V, n)
    bn = float(np.linalg.norm(b))
    if bn == 0.0:
        return np.zeros(n)
    if not np.isfinite(bn):
        return np.full(n, np.nan)
    z = dinv * r
    q = z.copy()
    rz = float(r @ z)
    for _ in range(max_iter):
        if np.linalg.norm(r) <= rtol * bn:
            break
        Mq = _mass_apply(q, tets, V, n)
        alpha = rz / float(q @ Mq)
        x += alpha * q
        r -= alpha * Mq
        z = dinv * r
        rz_new = float(r @ z)
        q = z + (rz_new / rz) * q
        rz = rz_new
    return x


def boundary_node_mask(tets: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: nodes on a face that belongs to one tet only."""
    t = np.asarray(tets)
    key = np.sort(
        np.concatenate([t[:, [1, 2, 3]], t[:, [0, 2, 3]], t[:, [0, 1, 3]], t[:, [0, 1, 2]]]), axis=1
    )
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    mask = np.zeros(n, bool)
    mask[key[cnt[inv.ravel()] == 1].ravel()] = True
    return mask


# upper triangle of the symmetric 4 x 4 normal matrix, and its mirror
_IU = np.triu_indices(4)


def patch_recovery(
    p_elem: np.ndarray,
    nodes: np.ndarray,
    tets: np.ndarray,
    V: np.ndarray,
    n: int,
    rcond: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray]:
    """Superconvergent patch recovery (Zienkiewicz–Zhu 1992) of an element field.

    For every node a, the linear polynomial q(x) = c₀ + c·(x − x_a)/h_a that fits the
    element values ``p_elem`` at the centroids of the tets containing a in the
    volume-weighted least-squares sense, min Σ_{e∋a} V_e (q(x̄_e) − p_e)², evaluated at
    the node: q(x_a) = c₀ (h_a: cube root of the mean volume of the patch, for scaling
    only).  Reproduces every linear field sampled at the centroids exactly (the element
    mean of a linear nodal field is its value at the centroid).

    Vectorized: the 4 × 4 normal equations of all nodes by ``bincount`` over the (tet,
    corner) pairs, one batched solve.  Returns (values (n,), ok (n,) bool); ``ok`` is
    False where the patch does not determine a linear fit (smallest eigenvalue of the
    scaled normal matrix ≤ ``rcond`` × largest, e.g. a node in one tet), value 0 there.
    """
    X = np.asarray(nodes, float)
    t = np.asarray(tets)
    V = np.asarray(V, float)
    pe = np.asarray(p_elem, float)
    node = t.ravel()
    el = np.repeat(np.arange(len(t)), 4)
    cnt = np.bincount(node, minlength=n)
    vsum = np.bincount(node, np.repeat(V, 4), n)
    h = np.cbrt(vsum / np.maximum(cnt, 1))
    h = np.where(h > 0, h, 1.0)
    cen = X[t].mean(axis=1)
    P = np.empty((len(node), 4))
    P[:, 0] = 1.0
    P[:, 1:] = (cen[el] - X[node]) / h[node][:, None]
    w = V[el]
    A = np.zeros((n, 4, 4))
    for i, j in zip(*_IU, strict=True):
        A[:, i, j] = A[:, j, i] = np.bincount(node, w * P[:, i] * P[:, j], n)
    b = np.stack([np.bincount(node, w * P[:, i] * pe[el], n) for i in range(4)], axis=1)
    ev = np.linalg.eigvalsh(A)
    ok = (cnt > 0) & (ev[:, 0] > rcond * np.maximum(ev[:, -1], 1e-300))
    c0 = np.zeros(n)
    if ok.any():
        c0[ok] = np.linalg.solve(A[ok], b[ok][..., None])[:, 0, 0]
    return c0, ok


def recover_pressure(
    tets: np.ndarray,
    V: np.ndarray,
    n: int,
    p_nodal: np.ndarray | None = None,
    p_elem: np.ndarray | None = None,
    method: str = METHOD,
    passes: int = PASSES,
    nodes: np.ndarray | None = None,
    boundary: np.ndarray | None = None,
):
    """Recovered pressure: (nodal (n,), element (m,)), kPa.

    Start from the raw nodal pressure ``p_nodal`` (nodal formulation; its element means
    are the element field recovered) or from an element field ``p_elem`` (element
    formulation).  ``method``:

    * "patch" (default): :func:`patch_recovery` of the element field at interior nodes
      (reference coordinates ``nodes`` required), the consistent L2 projection at the
      nodes of ``boundary`` ((n,) bool or node ids; default: the nodes of faces used by
      one tet) and wherever the patch is rank-deficient — a boundary node's patch lies
      on one side of it, and the linear fit extrapolated to the node amplifies the noise
      (docs/fem.md);
    * "consistent": the L2 projection with the consistent mass everywhere;
    * "lumped": the volume-weighted average.

    ``passes`` ≥ 1 element → node → element cycles.  The element field returned is the
    element mean of the nodal one, so the two are consistent.
    """
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    tets = np.asarray(tets)
    V = np.asarray(V, float)
    if method == "patch":
        if nodes is None:
            raise ValueError('method="patch" needs the node coordinates (nodes=)')
        if boundary is None:
            bmask = boundary_node_mask(tets, n)
        else:
            b = np.asarray(boundary)
            bmask = b.astype(bool) if b.dtype == bool else np.isin(np.arange(n), b)

        def proj(e, tets, V, n):
            pc = consistent_projection(e, tets, V, n)
            ps, ok = patch_recovery(e, nodes, tets, V, n)
            return np.where(ok & ~bmask, ps, pc)

    else:
        proj = consistent_projection if method == "consistent" else nodal_projection
    e = element_mean(p_nodal, tets) if p_elem is None else np.asarray(p_elem, float)
    for _ in range(passes):
        p = proj(e, tets, V, n)
        e = element_mean(p, tets)
    return p, e
