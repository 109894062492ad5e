"""Sparsity pattern computed once; element arrays scattered into it by ``np.bincount``.

The linear system is stored as the upper triangle of a symmetric CSR matrix in "local"
nodal frames (a rotation per node, so that roller and contact constraints on oblique
planes become plain Dirichlet conditions).  With the nodal volumetric formulation the
matrix is the *augmented* form

    [ K_e   Bᵀ ] [Δu]   [−r]
    [ B   −D⁻¹ ] [ y] = [ 0]

of the condensed tangent K = K_e + Bᵀ D B (B: ∂(nodal volume)/∂x, D: nodal volumetric
stiffness).  Both give the same Δu, but the augmented matrix keeps the element-local
sparsity, while Bᵀ D B couples every node to its neighbours' neighbours: on a 98 k-tet mesh
MKL PARDISO factorizes the augmented form in 8 s against 18 s for the condensed one (and
2.7 s for plain displacement tets).  See docs/fem.md.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["Pattern"]


class Pattern:
    """Index bookkeeping for one mesh (``tets`` (m, 4)) and ``n`` nodes.

    ``augmented=True`` adds one unknown per node (the nodal-volume multiplier y).
    """

    def __init__(self, tets: np.ndarray, n: int, augmented: bool):
        self.n, self.m, self.augmented = n, len(tets), augmented
        self.tets = tets
        a = np.repeat(tets, 4, axis=1)  # (m, 16) row node
        b = np.tile(tets, (1, 4))  # (m, 16) col node
        key = (a * n + b).ravel()
        ukey, inv = np.unique(key, return_inverse=True)
        self.eb = inv.reshape(self.m, 4, 4).astype(np.int64)  # element corner pair -> block
        self.brow, self.bcol = ukey // n, ukey % n
        nb = len(ukey)
        # scalar entries of the blocks, upper triangle only
        bi = np.repeat(np.arange(nb), 9)
        ii = np.tile(np.repeat(np.arange(3), 3), nb)
        kk = np.tile(np.tile(np.arange(3), 3), nb)
        r = 3 * self.brow[bi] + ii
        c = 3 * self.bcol[bi] + kk
        up = r <= c
        rows, cols, src = [r[up]], [c[up]], [np.flatnonzero(up)]
        kind = [np.zeros(up.sum(), np.int8)]
        N = 3 * n
        if augmented:
            # B^T entries: row 3b+i (u), column 3n + a (group a = node a); B block (a, b) = block
            # pattern (a, b).  Each block's 3 entries (i = 0..2).
            bi3 = np.repeat(np.arange(nb), 3)
            i3 = np.tile(np.arange(3), nb)
            rows.append(3 * self.bcol[bi3] + i3)
            cols.append(N + self.brow[bi3])
            src.append(np.arange(3 * nb))
            kind.append(np.ones(3 * nb, np.int8))
            rows.append(N + np.arange(n))
            cols.append(N + np.arange(n))
            src.append(np.arange(n))
            kind.append(np.full(n, 2, np.int8))
            N += n
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        src, kind = np.concatenate(src), np.concatenate(kind)
        order = np.lexsort((cols, rows))
        rows, cols, src, kind = rows[order], cols[order], src[order], kind[order]
        self.size = N
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=N))])
        self.indices = cols.astype(np.int32)
        self.rows = rows
        self.cols = cols
        self.nnz = len(rows)
        pos = np.arange(self.nnz)
        self.posK, self.srcK = pos[kind == 0], src[kind == 0]
        self.posB, self.srcB = pos[kind == 1], src[kind == 1]
        self.posD, self.srcD = pos[kind == 2], src[kind == 2]
        self.diag = np.flatnonzero(rows == cols)  # position of (d, d) for every unknown d
        assert len(self.diag) == N
        self.nb = nb
        # scatter indices
        self._kidx = (
            self.eb[:, :, :, None, None] * 9 + (np.arange(3)[:, None] * 3 + np.arange(3))
        ).reshape(self.m, 4, 4, 3, 3)
        self._bidx = self.eb[:, :, :, None] * 3 + np.arange(3)  # (m, a, b, i)
        self._dof = (3 * tets[:, :, None] + np.arange(3)).reshape(self.m, 12)

    # -- element arrays -> blocks ------------------------------------------------------------
    def blocks(self, Ke: np.ndarray) -> np.ndarray:
        """(m, 4, 3, 4, 3) element tangents -> (nb, 3, 3) summed node-pair blocks."""
        w = Ke.transpose(0, 1, 3, 2, 4)  # (m, a, b, i, k)
        return np.bincount(self._kidx.ravel(), w.ravel(), self.nb * 9).reshape(self.nb, 3, 3)

    def bblocks(self, ge: np.ndarray, share: float = 0.25) -> np.ndarray:
        """(m, 4, 3) element ∂v/∂x -> (nb, 3): B block (group a, node b) = Σ share g_e[b]."""
        w = np.broadcast_to(share * ge[:, None, :, :], (self.m, 4, 4, 3))
        return np.bincount(self._bidx.ravel(), w.ravel(), self.nb * 3).reshape(self.nb, 3)

    def vector(self, fe: np.ndarray) -> np.ndarray:
        """(m, 4, 3) element vectors -> (n, 3) nodal sums."""
        return np.bincount(self._dof.ravel(), fe.ravel(), 3 * self.n).reshape(self.n, 3)

    def nodal(self, ve: np.ndarray) -> np.ndarray:
        """(m,) element scalar -> (n,) sum of ve/4 over the elements at each node."""
        return np.bincount(self.tets.ravel(), np.repeat(ve / 4.0, 4), self.n)

    # -- CSR -------------------------------------------------------------------------------
    def csr_data(self, Kb, Bb=None, Dinv=None) -> np.ndarray:
        data = np.empty(self.nnz)
        data[self.posK] = Kb.reshape(-1)[self.srcK]
        if self.augmented:
            data[self.posB] = Bb.reshape(-1)[self.srcB]
            data[self.posD] = -Dinv[self.srcD]
        return data

    def matrix(self, data) -> sp.csr_matrix:
        """Upper-triangle CSR matrix with these data."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))

    def sym_matvec(self, data, x) -> np.ndarray:
        U = self.matrix(data)
        return U @ x + U.T @ x - data[self.diag] * x

    def constrain(self, data, cons_unknown: np.ndarray, scale: float) -> np.ndarray:
        """Zero the rows/columns of constrained unknowns (bool, (size,)), unit-ish diagonal."""
        out = data.copy()
        hit = cons_unknown[self.rows] | cons_unknown[self.cols]
        out[hit] = 0.0
        out[self.diag[cons_unknown]] = scale
        return out
