"""Pressure recovery: a stable nodal and element pressure from the nodal-J̄ solution.

With the nodal volumetric formulation the equilibrium sees the nodal pressures
p_a = U'(J̄_a)/V_a only through their element means p̄_e = ¼ Σ_{a∈e} p_a (the force is
Σ_e p̄_e ∂v_e/∂x).  A nodal pattern whose element means (nearly) vanish — the
checkerboard of nodally averaged tets — is hardly controlled by equilibrium and shows up
as noise in p_a at ν ≥ 0.499.  The recovery keeps what the equilibrium sees: the
L2 projection of the element pressure p̄ onto continuous linear (P1) fields,

    M p = b,   M_ab = ∫ N_a N_b dV (consistent P1 "mass"),   b_a = Σ_{e∋a} V_e p̄_e / 4,

i.e. p = M⁻¹ M₁ p_raw with M₁ = Aᵀ diag(V) A the one-point (centroid) mass matrix and A
the element-mean operator.  M₁ is singular on every null pattern of A, M is not: on one
tet M has eigenvalue V/4 on constants (as M₁) and V/20 on the three patterns with zero
mean (M₁: 0), so the projection keeps the smooth part (constants exactly) and removes
the checkerboard.  A pattern with small but non-zero element means is only damped
(``passes`` > 1 repeats the cycle element mean → projection; the default is one).
Unlike a lumped (volume-weighted) average, the consistent projection diffuses the
smooth part little:
compare felupe-MINI's spread and extremes in benchmarks/fem_pressure.py (docs/fem.md)
with those of lumped passes (``method="lumped"``).

Cost: M is applied element-wise (two ``bincount`` s, no matrix assembled) inside a
Jacobi-preconditioned conjugate gradient solve; M's condition number after Jacobi
scaling is bounded independently of the mesh size (≤ 5 per tet), so ~25 iterations
reach 1e-12 — O(m), nothing next to one Newton iteration.  Post-processing only: the
displacements and forces of the solve are not touched.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "PASSES",
    "consistent_projection",
    "element_mean",
    "lumped_projection",
    "nodal_projection",
    "recover_pressure",
]


#: Default number of projection cycles (element mean → P1 projection).  One cycle is
#: the L2 projection itself; it reproduces felupe-MINI's spread and extremes
#: (benchmarks/fem_pressure.py).  A second cycle smooths further (interior correlation
#: with MINI 0.92 → 0.98 at ν = 0.4999) but flattens the extremes by ~20 %.
PASSES = 1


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


def recover_pressure(
    tets: np.ndarray,
    V: np.ndarray,
    n: int,
    p_nodal: np.ndarray | None = None,
    p_elem: np.ndarray | None = None,
    method: str = "consistent",
    passes: int = PASSES,
):
    """Recovered pressure: (nodal (n,), element (m,)), kPa.

    Start from the raw nodal pressure ``p_nodal`` (nodal formulation; its element means
    are the element field projected) or from an element field ``p_elem`` (element
    formulation).  ``method``: "consistent" (default; L2 projection with the consistent
    mass) or "lumped" (volume-weighted average); ``passes`` ≥ 1 element→node→element
    cycles.  The element field returned is the element mean of the nodal one, so the
    two are consistent.
    """
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    if method not in ("consistent", "lumped"):
        raise ValueError(f"method must be 'consistent' or 'lumped', got {method!r}")
    proj = consistent_projection if method == "consistent" else nodal_projection
    tets = np.asarray(tets)
    V = np.asarray(V, float)
    e = element_mean(p_nodal, tets) if p_elem is None else np.asarray(p_elem, float)
    for _ in range(passes):
        p = proj(e, tets, V, n)
        e = element_mean(p, tets)
    return p, e
