"""Cook's membrane (3D, one layer, plane strain by u_z = 0) at ν = 0.4999.

The nodal-volume tets converge under refinement to the tip displacement of an independent
reference element written here — quadratic tets (T10) with one constant pressure per
element (P2/P0, mean dilatation), slow but plain — while plain displacement tets lock.
"""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem import NeoHookean, Problem, TetMesh, solve
from fem.contact import tributary_areas
from fem.material import element_part, volumetric_part
from fem.mesh import box_mesh, orient

NU = 0.4999
MU = 1.0  # kPa
KAPPA = MU * 2 * (1 + NU) / (3 * (1 - 2 * NU))
FORCE_N = 3e-4  # total shear on the free end, N


def cook_geometry(n):
    m = box_mesh((n, n, 1))
    xi, eta, z = m.nodes.T
    X = np.stack([48 * xi, 44 * xi + eta * (44 - 28 * xi), z], 1)  # mm
    return X, orient(X, m.tets)


def cook_tip(n, volumetric):
    X, tets = cook_geometry(n)
    mesh = TetMesh(X, tets)
    left = np.flatnonzero(X[:, 0] < 1e-9)
    right = np.flatnonzero(X[:, 0] > 48 - 1e-9)
    f = mesh.boundary_faces
    a = tributary_areas(X, f[np.isin(f, right).all(axis=1)])[right]
    F = np.zeros((len(right), 3))
    F[:, 1] = FORCE_N * a / a.sum()
    pr = Problem(
        mesh,
        {0: NeoHookean(MU, KAPPA)},
        fixed=left,
        rollers=[(np.arange(len(X)), (0, 0, 1))],
        forces=(right, F),
        volumetric=volumetric,
    )
    r = solve(pr, steps=2)
    tip = np.flatnonzero((X[:, 0] > 48 - 1e-9) & (X[:, 1] > 60 - 1e-9))
    return float(r.displacement[tip, 1].mean())


# --- reference: T10 with element-constant pressure (P2/P0) ---------------------------------

A_, B_ = 0.5854101966249685, 0.1381966011250105
QP = np.full((4, 4), B_) + np.eye(4) * (A_ - B_)  # barycentric coords of the 4 points
EDGES = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]


def t10_mesh(X, tets):
    e = np.concatenate([tets[:, list(p)] for p in EDGES])
    es = np.sort(e, axis=1)
    u, inv = np.unique(es, axis=0, return_inverse=True)
    mid = 0.5 * (X[u[:, 0]] + X[u[:, 1]])
    conn = np.concatenate([tets, len(X) + inv.reshape(6, -1).T], axis=1)
    return np.vstack([X, mid]), conn


def dshape(L):
    """d N / d L (10, 4) at barycentric L (4,)."""
    d = np.zeros((10, 4))
    for i in range(4):
        d[i, i] = 4 * L[i] - 1
    for k, (i, j) in enumerate(EDGES):
        d[4 + k, i] = 4 * L[j]
        d[4 + k, j] = 4 * L[i]
    return d


def solve_t10(X, tets, mu, kappa, fixed_nodes, load_nodes, load_vec, steps=2):
    Xq, conn = t10_mesh(X, tets)
    m = len(conn)
    n = len(Xq)
    # reference gradients: dN/dX = dN/dL · dL/dX with dL/dX from the corner geometry (affine)
    Xc = X[tets]
    D = np.swapaxes(Xc[:, 1:] - Xc[:, :1], 1, 2)
    Dinv = np.linalg.inv(D)
    dLdX = np.concatenate([-Dinv.sum(axis=1, keepdims=True), Dinv], axis=1)  # (m, 4, 3)
    V = np.linalg.det(D) / 6
    dN = np.stack([np.einsum("al,mlj->maj", dshape(QP[q]), dLdX) for q in range(4)], 1)  # m,q,10,3
    w = 0.25
    dof = (3 * conn[:, :, None] + np.arange(3)).reshape(m, 30)
    rows = np.repeat(dof, 30, axis=1).ravel()
    cols = np.tile(dof, (1, 30)).ravel()
    cons = np.zeros((n, 3), bool)
    cons[:, 2] = True
    cons[fixed_nodes] = True
    free = np.flatnonzero(~cons.ravel())
    fext = np.zeros(3 * n)
    np.add.at(fext, 3 * load_nodes + 1, load_vec)
    u = np.zeros(3 * n)
    mu_e = np.full(m, mu)
    cpl = np.zeros(m, bool)
    for st in range(1, steps + 1):
        lam = st / steps
        for it in range(30):
            x = Xq + u.reshape(-1, 3)
            xe = x[conn]
            f = np.zeros((m, 10, 3))
            K = np.zeros((m, 10, 3, 10, 3))
            Jbar = np.zeros(m)
            gbar = np.zeros((m, 10, 3))
            Hbar = np.zeros((m, 10, 3, 10, 3))
            for q in range(4):
                F = np.einsum("mai,maj->mij", xe, dN[:, q])
                W, al, be, g1, g2, g3, J = element_part(F, mu_e, cpl)
                h = np.einsum("mji,maj->mai", np.linalg.inv(F), dN[:, q])
                FdN = np.einsum("mij,maj->mai", F, dN[:, q])
                c = w * V * mu
                f += (c * al)[:, None, None] * FdN + (c * be)[:, None, None] * h
                G = np.einsum("maj,mbj->mab", dN[:, q], dN[:, q])
                hh = np.einsum("mai,mbk->maibk", h, h)
                hx = np.einsum("mbi,mak->maibk", h, h)
                K += np.einsum("mab,ik->maibk", (c * al)[:, None, None] * G, np.eye(3))
                K += (c * g1)[:, None, None, None, None] * (
                    np.einsum("mai,mbk->maibk", h, FdN) + np.einsum("mai,mbk->maibk", FdN, h)
                )
                K += (c * g2)[:, None, None, None, None] * hh + (c * g3)[
                    :, None, None, None, None
                ] * hx
                Jbar += w * J
                gbar += (w * J)[:, None, None] * h
                Hbar += (w * J)[:, None, None, None, None] * (hh - hx)
            U, dU, d2U = volumetric_part(Jbar, kappa, 0.0)
            f += (V * dU)[:, None, None] * gbar
            K += (V * d2U)[:, None, None, None, None] * np.einsum("mai,mbk->maibk", gbar, gbar) + (
                V * dU
            )[:, None, None, None, None] * Hbar
            r = np.bincount(dof.ravel(), f.ravel(), 3 * n) - lam * fext
            rn = np.linalg.norm(r[free])
            if rn < 1e-7 * max(np.linalg.norm(lam * fext), 1e-300) and it > 0:
                break
            Kg = sp.coo_matrix(
                (K.reshape(m, 30, 30).ravel(), (rows, cols)), shape=(3 * n, 3 * n)
            ).tocsr()
            du = spla.spsolve(Kg[free][:, free].tocsc(), -r[free])
            u[free] += du
        else:
            raise RuntimeError("T10 reference did not converge")
    return Xq, conn, u.reshape(-1, 3)


def t10_tip(n):
    X, tets = cook_geometry(n)
    Xq, conn = t10_mesh(X, tets)
    onr = Xq[:, 0] > 48 - 1e-9
    # uniform traction on a P2 face: each edge-midpoint node gets a third of the face area
    faces = [(1, 2, 3, 5, 9, 8), (0, 2, 3, 6, 9, 7), (0, 1, 3, 4, 8, 7), (0, 1, 2, 4, 5, 6)]
    fl = np.zeros(len(Xq))
    for tl in faces:
        ids = conn[:, list(tl)]
        on = onr[ids].all(axis=1)
        P = Xq[ids[on, :3]]
        A = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
        np.add.at(fl, ids[on, 3:].ravel(), np.repeat(A / 3, 3))
    ln = np.flatnonzero(fl > 0)
    left = np.flatnonzero(Xq[:, 0] < 1e-9)
    Xq, conn, u = solve_t10(X, tets, MU, KAPPA, left, ln, 1000 * FORCE_N * fl[ln] / fl.sum())
    tip = np.flatnonzero((Xq[:, 0] > 48 - 1e-9) & (Xq[:, 1] > 60 - 1e-9))
    return float(u[tip, 1].mean())


@pytest.fixture(scope="module")
def cook():
    ns = np.array([4, 8, 16, 24])
    nodal = np.array([cook_tip(n, "nodal") for n in ns])
    plain = np.array([cook_tip(n, "element") for n in ns[:3]])
    t6, t12 = t10_tip(6), t10_tip(12)
    ref = t12 + (t12 - t6) / 3  # Richardson, T10 converges at second order here
    return ns, nodal, plain, ref, (t6, t12)


def test_reference_element_is_converged(cook):
    *_, ref, (t6, t12) = cook
    assert abs(t12 - ref) < 0.02 * ref
    assert ref == pytest.approx(1.867, rel=0.005)


def test_nodal_tets_converge_to_the_reference(cook):
    ns, nodal, plain, ref, _ = cook
    err = np.abs(nodal - ref)
    rate = np.polyfit(np.log(1.0 / ns), np.log(err), 1)[0]  # err ~ h^rate
    assert rate > 1.0
    assert np.all(np.diff(err) < 0)
    assert err[-1] < 0.1 * ref


def test_plain_tets_lock(cook):
    ns, nodal, plain, ref, _ = cook
    assert plain.max() < 0.35 * ref
    assert plain[-1] / plain[0] < 1.1  # refinement barely helps a locked element
