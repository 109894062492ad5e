"""Linear solvers for the Newton systems: PARDISO (optional), SciPy SuperLU, AMG-CG."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import FEMError

__all__ = ["make_linear_solver", "have_pardiso"]


def have_pardiso() -> bool:
    try:
        import pypardiso  # noqa: F401
    except Exception:
        return False
    return True


class _Pardiso:
    """MKL PARDISO, symmetric indefinite (mtype −2) on the augmented matrix.

    The ordering is computed once per pattern.  A factorization is reused across Newton
    iterations (and steps) as the preconditioner of CG on the condensed tangent, which
    converges in a few iterations while the tangent changes little; when it does not
    within ``reuse_maxiter`` the matrix is factorized afresh.
    """

    name = "pardiso"

    def __init__(self, pattern, reuse=False, reuse_maxiter=8, rtol=1e-10):
        import pypardiso

        self.p = pattern
        self.s = pypardiso.PyPardisoSolver(mtype=-2)
        self.analysed = False
        self.factorizations = 0
        self.solves = 0
        self.cg_iterations = []
        self.reuse, self.reuse_maxiter, self.rtol = reuse, reuse_maxiter, rtol
        self._A = None
        self._skip = False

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

    def solve(self, data, rhs, system=None):
        A = self.p.matrix(data)
        if self.reuse and self._A is not None and not self._skip:
            x = self._pcg(data, rhs)
            if x is not None:
                return x
            self._skip = True  # the tangent moves fast: factorize directly next time too
        else:
            self._skip = False
        self._factor(A)
        return self._precond(rhs)

    def _pcg(self, data, rhs):
        """CG on the condensed system, preconditioned by the stored factorization."""
        p = self.p
        N = 3 * p.n
        A = p.matrix(data)
        At = A.T.tocsr()
        dg = data[p.diag]

        def full(v):
            return A @ v + At @ v - dg * v

        if p.augmented:
            Dinv = -dg[N:]
            Bt = A[:N, N:].tocsr()

            def op(x):
                z = np.zeros(p.size)
                z[:N] = x
                y = full(z)  # [K x; B x]
                return y[:N] + Bt @ (y[N:] / Dinv)

            b = rhs[:N] + Bt @ (rhs[N:] / Dinv)
        else:
            op = full
            b = rhs

        def prec(r):
            z = np.zeros(p.size)
            z[: len(r)] = r
            return self._precond(z)[: len(r)]

        x = prec(b)
        r = b - op(x)
        z = prec(r)
        d = z.copy()
        rz = r @ z
        bn = np.linalg.norm(b) + 1e-300
        for k in range(self.reuse_maxiter):
            if np.linalg.norm(r) <= self.rtol * bn:
                self.cg_iterations.append(k)
                break
            q = op(d)
            dq = d @ q
            if not dq > 0:
                return None
            a = rz / dq
            x += a * d
            r -= a * q
            z = prec(r)
            rz, rz_old = r @ z, rz
            d = z + (rz / rz_old) * d
        else:
            if np.linalg.norm(r) > self.rtol * bn:
                return None
            self.cg_iterations.append(self.reuse_maxiter)
        if not p.augmented:
            return x
        out = np.zeros(p.size)
        out[:N] = x
        # y = D (B x - b2) is not needed by the caller (only Δu), leave zeros
        return out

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
