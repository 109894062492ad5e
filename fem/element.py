"""Linear-tet kinematics and element kernels (total Lagrangian), batched over elements.

Notation per element: dN (4, 3) reference shape-function gradients, V reference volume,
F = Σ_a x_a ⊗ dN_a, h_a = F⁻ᵀ dN_a (current gradients), v = J V (current volume).

The element part (isochoric for the uncoupled form) gives

    f_ai = V μ (α F dN_a + β h_a)_i
    K_aibk = V μ [α δ_ik dN_a·dN_b + g1 (h_ai (F dN_b)_k + (F dN_a)_i h_bk) + g2 h_ai h_bk
                  + g3 h_bi h_ak]

and a pressure p acting on the current volume gives f_ai = p v h_ai, geometric stiffness
p v (h_ai h_bk − h_bi h_ak) and ∂v/∂x_bi = v h_bi.  The tangent is built without 12 × 12
einsums: one batched rank-2 matrix product, one outer product read transposed, and a
diagonal update (~4× faster than term-by-term einsums on 100 k tets).  ``slow_element``
is the loop-by-loop reference these batched kernels are tested against.
"""

from __future__ import annotations

import numpy as np

from .material import NeoHookean, element_part, volumetric_part

__all__ = [
    "reference_gradients",
    "deformation_gradient",
    "element_kernels",
    "pressure_kernels",
    "slow_element",
]


def reference_gradients(nodes: np.ndarray, tets: np.ndarray):
    """dN (m, 4, 3) 1/mm and V (m,) mm³ of linear tets."""
    X = nodes[tets]
    D = np.swapaxes(X[:, 1:] - X[:, :1], 1, 2)  # (m, 3, 3): columns are edge vectors
    Dinv = np.linalg.inv(D)  # rows: gradients of N1..N3
    dN = np.concatenate([-Dinv.sum(axis=1, keepdims=True), Dinv], axis=1)
    V = np.linalg.det(D) / 6.0
    return dN, V


def deformation_gradient(x: np.ndarray, tets: np.ndarray, dN: np.ndarray) -> np.ndarray:
    """F (m, 3, 3) from current coordinates x (n, 3)."""
    return np.einsum("mai,maJ->miJ", x[tets], dN)


def element_kernels(F, dN, V, mu, coupled, tangent=True, pv=None, kv=None):
    """Element part: energy (m,), force (m, 4, 3), tangent (m, 4, 3, 4, 3) or None, h, J.

    ``pv`` (m,) kPa·mm³ (pressure times current volume) adds the geometric stiffness of a
    pressure p on the current volume, p v (h_ai h_bk − h_bi h_ak); ``kv`` (m,) kPa·mm adds
    the rank-one volumetric term kv h_ai h_bk (``U''/V² · v²`` for a law on the element's
    own J).  Both go into the same batched products, so the whole element tangent is built
    by one (m, 12, 2) @ (m, 2, 12) product plus two broadcast updates.

    Units: kPa·mm³ for energy, kPa·mm² (= mN) for forces, kPa·mm for the tangent.
    """
    W, al, be, g1, g2, g3, J = element_part(F, mu, coupled)
    Finv = np.linalg.inv(F)
    h = np.matmul(dN, Finv)  # h_a = F^-T dN_a
    FdN = np.matmul(dN, np.swapaxes(F, 1, 2))  # F dN_a
    c = V * mu
    f = c[:, None, None] * (al[:, None, None] * FdN + be[:, None, None] * h)
    if not tangent:
        return V * W, f, None, h, J
    m = len(F)
    a_hh = c * g2 + (0.0 if pv is None else pv) + (0.0 if kv is None else kv)
    a_sw = c * g3 - (0.0 if pv is None else pv)
    cg1 = (c * g1)[:, None]
    h12, F12 = h.reshape(m, 12), FdN.reshape(m, 12)
    # h ⊗ (a_hh h + c g1 F dN) + (F dN) ⊗ (c g1 h) as one batched rank-2 product
    P = np.stack([h12, F12], axis=2)
    Q = np.stack([a_hh[:, None] * h12 + cg1 * F12, cg1 * h12], axis=1)
    K = np.matmul(P, Q).reshape(m, 4, 3, 4, 3)
    # a_sw h_bi h_ak: the outer product h_ak h_bi read with i and k swapped
    hh = np.matmul((a_sw[:, None] * h12)[:, :, None], h12[:, None, :])  # (faster than *)
    K += hh.reshape(m, 4, 3, 4, 3).transpose(0, 1, 4, 3, 2)
    G = (c * al)[:, None, None] * np.einsum("maJ,mbJ->mab", dN, dN)
    for i in range(3):  # α dN_a·dN_b δ_ik
        K[:, :, i, :, i] += G
    return V * W, f, K, h, J


def pressure_kernels(p, v, h):
    """Pressure p (m,) kPa on current volume v (m,) mm³: force f (m, 4, 3) mN and
    g = ∂v/∂x (m, 4, 3) mm².  Its geometric stiffness is added by
    :func:`element_kernels` (``pv = p v``)."""
    g = v[:, None, None] * h
    return p[:, None, None] * g, g


def slow_element(X: np.ndarray, x: np.ndarray, mat: NeoHookean):
    """Slow reference for one tet with the volumetric law on the element's own J.

    X, x : (4, 3) reference and current coordinates, mm.
    Returns energy (kPa·mm³), force (4, 3) mN, tangent (4, 3, 4, 3) kPa·mm, written with
    explicit loops over the 4th-order tensor ∂P/∂F derived term by term.
    """
    D = np.array([X[1] - X[0], X[2] - X[0], X[3] - X[0]]).T
    V = np.linalg.det(D) / 6
    Dinv = np.linalg.inv(D)
    dN = np.vstack([-Dinv.sum(axis=0), Dinv])
    F = np.zeros((3, 3))
    for a in range(4):
        F += np.outer(x[a], dN[a])
    mu, cflag, kq, kl = mat.coefficients()
    J = np.linalg.det(F)
    Fi = np.linalg.inv(F)
    FiT = Fi.T
    I1 = np.sum(F * F)
    U, dU, d2U = volumetric_part(np.array([J]), kq, kl)
    U, dU, d2U = U[0], dU[0], d2U[0]
    d = np.eye(3)
    if cflag:
        W = mu / 2 * (I1 - 3) - mu * np.log(J) + U
        P = mu * F - mu * FiT + dU * J * FiT
    else:
        a_ = J ** (-2 / 3)
        W = mu / 2 * (a_ * I1 - 3) + U
        P = mu * a_ * (F - I1 / 3 * FiT) + dU * J * FiT
    A = np.zeros((3, 3, 3, 3))
    for i in range(3):
        for jj in range(3):
            for k in range(3):
                for ll in range(3):
                    dFiT = -FiT[i, ll] * FiT[k, jj]  # d(F^-T)_iJ / dF_kL
                    dJ = J * FiT[k, ll]
                    # volumetric: d(dU J F^-T)/dF
                    val = (d2U * J + dU) * FiT[i, jj] * dJ + dU * J * dFiT
                    if cflag:
                        val += mu * d[i, k] * d[jj, ll] - mu * dFiT
                    else:
                        a_ = J ** (-2 / 3)
                        da = -2 / 3 * a_ * FiT[k, ll]
                        dI1 = 2 * F[k, ll]
                        val += mu * (
                            da * (F[i, jj] - I1 / 3 * FiT[i, jj])
                            + a_ * (d[i, k] * d[jj, ll] - dI1 / 3 * FiT[i, jj] - I1 / 3 * dFiT)
                        )
                    A[i, jj, k, ll] = val
    f = np.zeros((4, 3))
    K = np.zeros((4, 3, 4, 3))
    for a in range(4):
        for i in range(3):
            f[a, i] = V * sum(P[i, jj] * dN[a, jj] for jj in range(3))
            for b in range(4):
                for k in range(3):
                    K[a, i, b, k] = V * sum(
                        dN[a, jj] * A[i, jj, k, ll] * dN[b, ll]
                        for jj in range(3)
                        for ll in range(3)
                    )
    return V * W, f, K
