"""Batched element kernels against the slow loop reference; global tangent by finite differences."""

import numpy as np
import pytest
import scipy.sparse as sp

from fem import NeoHookean, Problem
from fem.element import (
    deformation_gradient,
    element_kernels,
    pressure_kernels,
    reference_gradients,
    slow_element,
)
from fem.material import volumetric_part
from fem.mesh import box_mesh
from fem.solver import _System


@pytest.mark.parametrize(
    "form,vol", [("uncoupled", "quadratic"), ("uncoupled", "log"), ("coupled", "log")]
)
def test_batched_matches_slow_loop(form, vol):
    rng = np.random.default_rng(0)
    mat = NeoHookean(1.3, 40.0, form=form, volumetric=vol)
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    xs = [X + 0.15 * rng.standard_normal((4, 3)) for _ in range(5)]
    tets = np.arange(20).reshape(5, 4)
    Xall, xall = np.tile(X, (5, 1)), np.concatenate(xs)
    dN, V = reference_gradients(Xall, tets)
    F = deformation_gradient(xall, tets, dN)
    mu, c, kq, kl = mat.coefficients()
    J = np.linalg.det(F)
    U, dU, d2U = volumetric_part(J, V * kq, V * kl)
    # pressure geometric stiffness and the element's own volumetric term folded in
    W, f, Kt, h, J = element_kernels(
        F, dN, V, np.full(5, mu), np.full(5, bool(c)), pv=dU * J, kv=d2U * J**2
    )
    fp, g = pressure_kernels(dU / V, V * J, h)
    for e in range(5):
        Ws, fs, Ks = slow_element(X, xs[e], mat)
        assert W[e] + U[e] == pytest.approx(Ws, rel=1e-12)
        np.testing.assert_allclose(f[e] + fp[e], fs, atol=1e-12 * np.abs(fs).max())
        np.testing.assert_allclose(Kt[e], Ks, atol=1e-11 * np.abs(Ks).max())


@pytest.mark.parametrize("form", ["uncoupled", "coupled"])
def test_slow_element_tangent_by_finite_differences(form):
    rng = np.random.default_rng(1)
    mat = NeoHookean(1.0, 30.0, form=form, volumetric="log")
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    x = X + 0.2 * rng.standard_normal((4, 3))
    W, f, K = slow_element(X, x, mat)
    eps = 1e-6
    Kfd, ffd = np.zeros((12, 12)), np.zeros(12)
    for j in range(12):
        xp, xm = x.ravel().copy(), x.ravel().copy()
        xp[j] += eps
        xm[j] -= eps
        Wp, fp, _ = slow_element(X, xp.reshape(4, 3), mat)
        Wm, fm, _ = slow_element(X, xm.reshape(4, 3), mat)
        Kfd[:, j] = (fp - fm).ravel() / (2 * eps)
        ffd[j] = (Wp - Wm) / (2 * eps)
    np.testing.assert_allclose(ffd, f.ravel(), atol=1e-8 * np.abs(f).max())
    np.testing.assert_allclose(Kfd, K.reshape(12, 12), atol=1e-7 * np.abs(K).max())


@pytest.mark.parametrize("volumetric", ["nodal", "element"])
@pytest.mark.parametrize("form", ["uncoupled", "coupled"])
def test_assembled_tangent_by_finite_differences(volumetric, form):
    """The (augmented → condensed) global tangent is the derivative of the residual."""
    mesh = box_mesh((2, 2, 2))
    pr = Problem(mesh, {0: NeoHookean.from_E_nu(1.0, 0.45, form=form)}, volumetric=volumetric)
    s = _System(pr)
    u = 0.05 * np.random.default_rng(2).standard_normal((s.n, 3))
    ev = s.evaluate(u, 1.0)
    p = s.pattern
    data = p.csr_data(ev["Kb"], ev.get("Bb"), ev.get("Dinv"))
    U = p.matrix(data)
    A = (U + U.T - sp.diags(data[p.diag])).toarray()
    N = 3 * s.n
    K = A[:N, :N]
    if p.augmented:
        Bt = A[:N, N:]
        K = K + Bt @ np.diag(-1 / np.diag(A[N:, N:])) @ Bt.T
    eps = 1e-6
    Kfd = np.zeros((N, N))
    for j in range(N):
        up, um = u.ravel().copy(), u.ravel().copy()
        up[j] += eps
        um[j] -= eps
        rp = s.evaluate(up.reshape(-1, 3), 1.0, False)
        rm = s.evaluate(um.reshape(-1, 3), 1.0, False)
        Kfd[:, j] = (rp["r"] - rm["r"]).ravel() / (2 * eps)
        if j == 7:
            de = (rp["energy"] - rm["energy"]) / (2 * eps)
            assert de == pytest.approx(ev["r"].ravel()[7], rel=1e-6)
    assert np.abs(K - Kfd).max() <= 1e-8 * np.abs(K).max()
