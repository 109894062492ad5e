"""Linear solvers for the Newton systems: PARDISO (optional), SciPy SuperLU, AMG-CG."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import FEMError

__all__ = ["gmres", "have_pardiso", "make_linear_solver"]


def have_pardiso() -> bool:
    try:
        import pypardiso  # noqa: F401
    except Exception:
        return False
    return True


def gmres(matvec, b, precond, x0=None, rtol=1e-8, maxiter=20):
    """Right-preconditioned GMRES without restart (modified Gram–Schmidt, Givens rotations).

    Solves A x = b to ‖b − A x‖ ≤ rtol ‖b‖ (the true residual: with right preconditioning
    the Arnoldi residual is that of the unpreconditioned system).  ``matvec`` and
    ``precond`` map (N,) → (N,).  Returns (x, iterations, converged).
    """
    N = len(b)
    x = np.zeros(N) if x0 is None else x0.copy()
    r = b - matvec(x) if x0 is not None else b.copy()
    bn = np.linalg.norm(b)
    beta = np.linalg.norm(r)
    if bn == 0 or beta <= rtol * bn:
        return x, 0, True
    Vb = np.zeros((maxiter + 1, N))
    Zb = np.zeros((maxiter, N))
    H = np.zeros((maxiter + 1, maxiter))
    cs, sn = np.zeros(maxiter), np.zeros(maxiter)
    g = np.zeros(maxiter + 1)
    g[0] = beta
    Vb[0] = r / beta
    k = 0
    for k in range(maxiter):
        Zb[k] = precond(Vb[k])
        w = matvec(Zb[k])
        for j in range(k + 1):
            H[j, k] = w @ Vb[j]
            w -= H[j, k] * Vb[j]
        H[k + 1, k] = np.linalg.norm(w)
        if H[k + 1, k] > 0:
            Vb[k + 1] = w / H[k + 1, k]
        for j in range(k):  # earlier rotations
            t = cs[j] * H[j, k] + sn[j] * H[j + 1, k]
            H[j + 1, k] = -sn[j] * H[j, k] + cs[j] * H[j + 1, k]
            H[j, k] = t
        d = np.hypot(H[k, k], H[k + 1, k])
        cs[k], sn[k] = H[k, k] / d, H[k + 1, k] / d
        H[k, k], H[k + 1, k] = d, 0.0
        g[k + 1] = -sn[k] * g[k]
        g[k] = cs[k] * g[k]
        if abs(g[k + 1]) <= rtol * bn:
            break
    n_it = k + 1
    y = np.linalg.solve(np.triu(H[:n_it, :n_it]), g[:n_it])
    x += y @ Zb[:n_it]
    res = np.linalg.norm(b - matvec(x))
    return x, n_it, bool(res <= rtol * bn * 1.5)


class _Pardiso:
    """MKL PARDISO, symmetric indefinite (mtype −2) on the augmented matrix.

    The ordering is computed once per pattern.  With ``reuse`` (the default) a
    factorization is kept as the preconditioner of GMRES on the current augmented matrix
    for the following Newton iterations: an inexact Newton step (the caller passes the
    forcing term ``rtol``) then costs a few triangular solves and matrix products instead
    of a factorization.  The matrix is factorized afresh when none is stored, when the
    constrained unknowns or nodal frames changed at more than ``max_changed`` unknowns
    since the stored one, or when GMRES does not reach ``rtol`` in ``reuse_maxiter``
    iterations; after a GMRES solve that needed more than half of them, the next call
    factorizes directly (the tangent has moved too far).
    """

    name = "pardiso"

    def __init__(self, pattern, reuse=True, reuse_maxiter=12, max_changed=6):
        import pypardiso

        self.p = pattern
        self.s = pypardiso.PyPardisoSolver(mtype=-2)
        self.analysed = False
        self.factorizations = 0
        self.solves = 0
        self.gmres_iterations = []
        self.reuse, self.reuse_maxiter, self.max_changed = reuse, reuse_maxiter, max_changed
        self._A = None
        self._key = None
        self._stale = True

    def _call(self, A, b, phase):
        s = self.s
        s.set_phase(phase)
        return np.asarray(s._call_pardiso(A, np.asfortranarray(b.reshape(-1, 1)))).reshape(-1)

    def _factor(self, A):
        self.s._check_A(A)
        if not self.analysed:
            self._call(A, np.zeros(A.shape[0]), 11)
            self.analysed = True
        self._call(A, np.zeros(A.shape[0]), 22)
        self._A = A
        self.factorizations += 1

    def _precond(self, r):
        self.solves += 1
        return self._call(self._A, r, 33)

    def _changed(self, key):
        if self._key is None or key is None:
            return True
        cons, R = key
        c0, R0 = self._key
        moved = np.abs(R - R0).max(axis=(1, 2)) > 1e-12
        return int((cons != c0).sum()) + 3 * int(moved.sum()) > self.max_changed

    def solve(self, data, rhs, system=None):
        A = self.p.matrix(data)
        system = system or {}
        rtol = system.get("rtol")
        key = None
        if "cons" in system and "R" in system:
            key = (np.asarray(system["cons"]).copy(), np.asarray(system["R"]).copy())
        if (
            self.reuse
            and rtol is not None
            and self._A is not None
            and not self._stale
            and not self._changed(key)
        ):
            p = self.p
            x, its, ok = gmres(
                lambda v: p.sym_matvec(data, v),
                rhs,
                self._precond,
                rtol=rtol,
                maxiter=self.reuse_maxiter,
            )
            self.gmres_iterations.append(its)
            if ok:
                self._stale = its > self.reuse_maxiter // 2
                return x
        self._factor(A)
        self._key = key
        self._stale = False
        return self._precond(rhs)

    def close(self):
        try:
            self.s.free_memory(everything=True)
        except Exception:
            pass


class _SuperLU:
    """SciPy SuperLU on the full (both triangles) matrix."""

    name = "scipy"

    def __init__(self, pattern):
        self.p = pattern
        self.factorizations = 0

    def solve(self, data, rhs, system=None):
        U = self.p.matrix(data)
        A = (U + U.T - sp.diags(data[self.p.diag])).tocsc()
        try:
            # COLAMD with a weak diagonal preference: 30x faster than MMD(AᵀA) with default
            # pivoting on the indefinite augmented matrix (measured on 4.7 k unknowns)
            lu = spla.splu(
                A, permc_spec="COLAMD", diag_pivot_thresh=0.01, options={"SymmetricMode": True}
            )
        except RuntimeError as e:
            raise np.linalg.LinAlgError(str(e)) from e
        self.factorizations += 1
        return lu.solve(rhs)

    def close(self):
        pass


class _AMGCG:
    """CG on the condensed tangent, preconditioned by smoothed-aggregation AMG (pyamg) with
    the six rigid-body modes as near-null space."""

    name = "cg"

    def __init__(self, pattern, rtol=1e-10, maxiter=2000):
        self.p = pattern
        self.rtol, self.maxiter = rtol, maxiter
        self.factorizations = 0
        self.iterations = []

    def solve(self, data, rhs, system):
        import pyamg

        p = self.p
        N = 3 * p.n
        U = p.matrix(data)
        A = U + U.T - sp.diags(data[p.diag])
        K = A[:N, :N]
        b = rhs[:N].copy()
        if p.augmented:
            Bt = A[:N, N:]
            Dinv = -data[p.diag[N:]]
            D = 1.0 / Dinv
            K = (K + Bt @ sp.diags(D) @ Bt.T).tocsr()
            b += Bt @ (D * rhs[N:])
        nodes = system["x"]
        R = system["R"]
        c = nodes - nodes.mean(axis=0)
        modes = np.zeros((p.n, 3, 6))
        modes[:, :, :3] = np.eye(3)
        modes[:, :, 3] = np.stack([0 * c[:, 0], -c[:, 2], c[:, 1]], 1)
        modes[:, :, 4] = np.stack([c[:, 2], 0 * c[:, 0], -c[:, 0]], 1)
        modes[:, :, 5] = np.stack([-c[:, 1], c[:, 0], 0 * c[:, 0]], 1)
        modes = np.einsum("nij,njk->nik", R, modes).reshape(N, 6)
        ml = pyamg.smoothed_aggregation_solver(K, B=modes, symmetry="symmetric", max_coarse=500)
        its = [0]

        def cb(_):
            its[0] += 1

        x, info = spla.cg(
            K, b, rtol=self.rtol, maxiter=self.maxiter, M=ml.aspreconditioner(), callback=cb
        )
        self.iterations.append(its[0])
        self.factorizations += 1
        if info != 0:
            raise np.linalg.LinAlgError(f"AMG-CG did not converge in {self.maxiter} iterations")
        out = np.zeros_like(rhs)
        out[:N] = x
        return out

    def close(self):
        pass


def make_linear_solver(kind: str, pattern, n_unknowns: int):
    """``kind`` in {"auto", "direct", "pardiso", "scipy", "cg"}.

    "auto" and "direct" use PARDISO when pypardiso imports, SuperLU otherwise; "auto" switches
    to AMG-CG without PARDISO above 300 000 unknowns.
    """
    if kind in ("auto", "direct"):
        if have_pardiso():
            return _Pardiso(pattern)
        if kind == "auto" and n_unknowns > 300_000:
            return _AMGCG(pattern)
        return _SuperLU(pattern)
    if kind == "pardiso":
        if not have_pardiso():
            raise FEMError("linear='pardiso' needs pypardiso: pip install 'phantomgen[fast]'")
        return _Pardiso(pattern)
    if kind == "scipy":
        return _SuperLU(pattern)
    if kind == "cg":
        return _AMGCG(pattern)
    raise FEMError(f"linear must be 'auto', 'direct', 'pardiso', 'scipy' or 'cg', got {kind!r}")
