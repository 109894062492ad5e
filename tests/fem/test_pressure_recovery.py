"""Pressure recovery (fem.recovery): exact on homogeneous states and (patch recovery) on
linear fields, free of the nodal checkerboard at ν = 0.4999, a fast patch kernel equal to
a node-by-node twin, and post-processing only (the solution is bit-identical)."""

import numpy as np
import pytest
from fem_problems import pressed_half_ellipsoid
from scipy.optimize import brentq

import fem.solver
from fem import NeoHookean, Problem, solve
from fem.mesh import box_mesh, half_ellipsoid_mesh
from fem.recovery import (
    boundary_node_mask,
    consistent_projection,
    element_mean,
    nodal_projection,
    patch_recovery,
    recover_pressure,
)

E_KPA, H = 5.0, 10.0


def _edges(T):
    pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    return np.unique(np.concatenate([np.sort(T[:, list(p)], axis=1) for p in pairs]), axis=0)


def neighbour_corr(p, T):
    """Pearson correlation of the pressures at the two ends of every mesh edge."""
    e = _edges(np.asarray(T))
    a = np.concatenate([p[e[:, 0]], p[e[:, 1]]])
    b = np.concatenate([p[e[:, 1]], p[e[:, 0]]])
    return float(np.corrcoef(a, b)[0, 1])


# ------------------------------------------------------------------ the operators alone


def test_constant_field_is_reproduced_and_null_patterns_removed():
    mesh = half_ellipsoid_mesh((30.0, 40.0, 25.0), n=3)
    T, V, n = np.asarray(mesh.tets), np.asarray(mesh.volumes), mesh.n_nodes
    c = -3.25
    X = np.asarray(mesh.nodes)
    for method in ("patch", "consistent", "lumped"):
        pn, pe = recover_pressure(T, V, n, p_nodal=np.full(n, c), method=method, nodes=X)
        np.testing.assert_allclose(pn, c, rtol=1e-10)
        np.testing.assert_allclose(pe, c, rtol=1e-10)
        pn, pe = recover_pressure(T, V, n, p_elem=np.full(len(T), c), method=method, nodes=X)
        np.testing.assert_allclose(pn, c, rtol=1e-10)
    # a linear field: the consistent L2 projection of its element means onto P1 is not
    # the field itself, but close (O(h²)) and much closer than the raw checkerboard
    lin = 0.1 * X[:, 0] - 0.05 * X[:, 2]
    pn = consistent_projection(element_mean(lin, T), T, V, n)
    assert np.abs(pn - lin).max() < 0.2 * np.ptp(lin)
    # the consistent projection solves M p = b (checked against an assembled M)
    import scipy.sparse as sp

    r, cc = np.repeat(T, 4, axis=1).ravel(), np.tile(T, (1, 4)).ravel()
    M = sp.csr_matrix(((V[:, None, None] / 20 * (1 + np.eye(4))).ravel(), (r, cc)), (n, n))
    pe = np.random.default_rng(0).normal(size=len(T))
    b = np.bincount(T.ravel(), np.repeat(V * pe / 4, 4), n)
    np.testing.assert_allclose(M @ consistent_projection(pe, T, V, n), b, atol=1e-9 * abs(b).max())
    # lumped projection: volume-weighted mean of the element values at each node
    w = np.bincount(T.ravel(), np.repeat(V, 4), n)
    np.testing.assert_allclose(nodal_projection(pe, T, V, n) * w, 4 * b)
    with pytest.raises(ValueError):
        recover_pressure(T, V, n, p_nodal=np.zeros(n), passes=0)
    with pytest.raises(ValueError):
        recover_pressure(T, V, n, p_nodal=np.zeros(n), method="spr")
    with pytest.raises(ValueError, match="nodes"):
        recover_pressure(T, V, n, p_nodal=np.zeros(n))  # patch needs the coordinates


def _slow_patch(pe, X, T, V, n):
    """Node by node: weighted least-squares linear fit to the centroid values of the
    node's tets (np.linalg.lstsq), evaluated at the node; NaN where the fit is not
    determined."""
    cen = X[T].mean(axis=1)
    out = np.full(n, np.nan)
    for a in range(n):
        els = np.flatnonzero((T == a).any(axis=1))
        P = np.column_stack([np.ones(len(els)), cen[els] - X[a]])
        w = np.sqrt(V[els])
        coef, _, rank, _ = np.linalg.lstsq(P * w[:, None], pe[els] * w, rcond=None)
        if rank == 4:
            out[a] = coef[0]
    return out


@pytest.mark.parametrize("mesh_kind", ["box", "ellipsoid"])
def test_patch_recovery_equals_its_slow_twin_and_reproduces_linear_fields(mesh_kind):
    if mesh_kind == "box":
        mesh = box_mesh((4, 3, 3), size=(12.0, 9.0, 7.0))
    else:
        mesh = half_ellipsoid_mesh((30.0, 40.0, 25.0), n=2)
    X, T, V, n = (
        np.asarray(mesh.nodes),
        np.asarray(mesh.tets),
        np.asarray(mesh.volumes),
        mesh.n_nodes,
    )
    pe = np.random.default_rng(1).normal(size=len(T))
    fast, ok = patch_recovery(pe, X, T, V, n)
    slow = _slow_patch(pe, X, T, V, n)
    assert np.array_equal(ok, np.isfinite(slow))
    np.testing.assert_allclose(fast[ok], slow[ok], rtol=1e-9, atol=1e-9)
    assert np.all(fast[~ok] == 0.0)
    bnd = boundary_node_mask(T, n)
    assert np.array_equal(np.flatnonzero(bnd), np.asarray(mesh.boundary_nodes))
    assert ok[~bnd].all()  # every interior patch determines a linear fit
    # a linear field: its element means are its centroid values, and the patch fit is exact
    lin = 2.0 + 0.3 * X[:, 0] - 0.2 * X[:, 1] + 0.1 * X[:, 2]
    fit, _ = patch_recovery(element_mean(lin, T), X, T, V, n)
    np.testing.assert_allclose(fit[ok], lin[ok], rtol=0, atol=1e-12 * np.abs(lin).max())
    # recover_pressure("patch"): the patch fit inside, the consistent projection on the
    # boundary (not exact for a linear field there: O(h²))
    pn, _ = recover_pressure(T, V, n, p_nodal=lin, nodes=X)
    np.testing.assert_allclose(pn[~bnd], lin[~bnd], rtol=0, atol=1e-12 * np.abs(lin).max())
    pc = consistent_projection(element_mean(lin, T), T, V, n)
    np.testing.assert_array_equal(pn[bnd], pc[bnd])
    # the boundary given as ids or as a mask, or found from the tets: the same field
    for b in (np.asarray(mesh.boundary_nodes), bnd, None):
        np.testing.assert_array_equal(recover_pressure(T, V, n, lin, nodes=X, boundary=b)[0], pn)


def test_checkerboard_is_removed():
    """The nodal patterns the element means do not see (the smallest right-singular
    vectors of diag(√V) A, A the element-mean operator) are removed by every method."""
    mesh = box_mesh((4, 4, 4), size=(10.0, 10.0, 10.0))
    X, T, V, n = (
        np.asarray(mesh.nodes),
        np.asarray(mesh.tets),
        np.asarray(mesh.volumes),
        mesh.n_nodes,
    )
    A = np.zeros((len(T), n))
    np.put_along_axis(A, T, 0.25, axis=1)
    _, sv, Vt = np.linalg.svd(np.sqrt(V)[:, None] * A)
    assert sv[-1] < 1e-10 * sv[0]  # this mesh has exact null patterns (a checkerboard)
    null = Vt[sv < 1e-10 * sv[0]]
    smooth = 1.0 + 0.02 * X[:, 0] - 0.01 * X[:, 1]
    for v in null:
        v = v / np.abs(v).max()
        np.testing.assert_allclose(element_mean(v, T), 0.0, atol=1e-12)
        for method in ("patch", "consistent", "lumped"):
            pn, _ = recover_pressure(T, V, n, p_nodal=v, method=method, nodes=X)
            np.testing.assert_allclose(pn, 0.0, atol=1e-10)
            # added to a linear field: the field comes back (exactly inside, for "patch")
            pn, _ = recover_pressure(T, V, n, p_nodal=smooth + v, method=method, nodes=X)
            pn0, _ = recover_pressure(T, V, n, p_nodal=smooth, method=method, nodes=X)
            np.testing.assert_allclose(pn, pn0, atol=1e-10)
    bnd = boundary_node_mask(T, n)
    pn, _ = recover_pressure(T, V, n, p_nodal=smooth + null[0], nodes=X)
    np.testing.assert_allclose(pn[~bnd], smooth[~bnd], atol=1e-10)


# ------------------------------------------------------------------ homogeneous compression


def _closed_form_coupled(nu, s):
    """Cube between frictionless plates, F = diag(t, t, s), coupled law: t, nominal P, p."""
    m = NeoHookean.from_E_nu(E_KPA, nu, form="coupled")
    mu, lam = m.mu_kpa, m.lambda_kpa
    t = brentq(lambda t: mu * (t * t - 1) + lam * np.log(s * t * t), 0.5, 3.0)
    J = t * t * s
    return t, mu * (s * s - t * t) / s, lam * np.log(J) / J  # U'(J) of λ/2 (ln J)²


@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_homogeneous_compression_pressure_is_exact(volumetric):
    nu, s = 0.499, 0.5
    mesh = box_mesh((2, 2, 2), size=(H, H, H))
    X = mesh.nodes
    top, bot = np.flatnonzero(X[:, 2] > H - 1e-9), np.flatnonzero(X[:, 2] < 1e-9)
    d = np.full((len(top), 3), np.nan)
    d[:, 2] = (s - 1) * H
    pr = Problem(
        mesh,
        {0: NeoHookean.from_E_nu(E_KPA, nu, form="coupled")},
        rollers=[
            (bot, (0, 0, 1)),
            (np.flatnonzero(X[:, 0] < 1e-9), (1, 0, 0)),
            (np.flatnonzero(X[:, 1] < 1e-9), (0, 1, 0)),
        ],
        prescribed=(top, d),
        volumetric=volumetric,
    )
    r = solve(pr, steps=4)
    t, P, p = _closed_form_coupled(nu, s)
    for field in (r.pressure_kpa, r.pressure_nodal_kpa, r.pressure_raw_kpa):
        np.testing.assert_allclose(field, p, rtol=1e-7)
    np.testing.assert_allclose(r.pressure_nodal_raw_kpa, p, rtol=1e-7)
    sig = np.asarray(r.cauchy_stress)
    np.testing.assert_allclose(sig[:, 2, 2], P / t**2, rtol=1e-7)  # force / current area
    np.testing.assert_allclose(sig[:, 0, 0], 0.0, atol=1e-7 * abs(P))  # free lateral faces
    np.testing.assert_allclose(sig[:, 1, 1], 0.0, atol=1e-7 * abs(P))


# ------------------------------------------------------------------ ν = 0.4999


@pytest.fixture(scope="module")
def pressed():
    pr = pressed_half_ellipsoid(0.4999)
    # SuperLU: bitwise reproducible (threaded PARDISO can differ in the last bits run to run)
    return pr, solve(pr, linear="scipy")


def test_recovered_pressure_is_smooth_where_the_raw_one_oscillates(pressed):
    pr, r = pressed
    T = np.asarray(pr.mesh.tets)
    raw = neighbour_corr(np.asarray(r.pressure_nodal_raw_kpa), T)
    new = neighbour_corr(np.asarray(r.pressure_nodal_kpa), T)
    # measured 2026-12-23 (648 tets, 146 of 196 nodes on the boundary, ν = 0.4999): raw
    # 0.098; recovered (patch inside, projection on the boundary) 0.452, the projection
    # everywhere 0.431; two cycles 0.627 / 0.613.  felupe-MINI on the benchmark's
    # coarsest breast (1 536 tets): 0.58
    assert raw < 0.2
    assert new > 0.42
    X, V, n = np.asarray(pr.mesh.nodes), pr.mesh.volumes, pr.mesh.n_nodes
    p_raw = r.pressure_nodal_raw_kpa
    cons = neighbour_corr(recover_pressure(T, V, n, p_raw, method="consistent")[0], T)
    assert 0.40 < cons < new
    assert neighbour_corr(recover_pressure(T, V, n, p_raw, passes=2, nodes=X)[0], T) > 0.6
    # the element field is the element mean of the nodal one; σ uses it
    np.testing.assert_allclose(r.pressure_kpa, element_mean(r.pressure_nodal_kpa, T))
    sig = np.asarray(r.cauchy_stress)
    np.testing.assert_allclose(np.trace(sig, axis1=1, axis2=2) / 3, r.pressure_kpa, atol=1e-6)


def test_recovery_leaves_the_solution_bit_identical(pressed, monkeypatch):
    pr, r = pressed

    def raw_only(tets, V, n, p_nodal=None, p_elem=None, **_):
        return p_nodal, element_mean(p_nodal, tets)

    monkeypatch.setattr(fem.solver, "recover_pressure", raw_only)
    r0 = solve(pr, linear="scipy")
    for k in ("displacement", "plane_forces", "reactions", "J", "J_nodal", "contact_nodes"):
        assert np.array_equal(getattr(r, k), getattr(r0, k)), k
    assert r.energy == r0.energy
    # without the recovery, pressure_kpa is the raw field (fem before the recovery)
    assert np.array_equal(r0.pressure_kpa, r.pressure_raw_kpa)
    assert np.array_equal(r0.pressure_nodal_raw_kpa, r.pressure_nodal_raw_kpa)
    # the deviatoric part of σ is untouched; only the hydrostatic part changed
    d = np.asarray(r.cauchy_stress) - np.asarray(r0.cauchy_stress)
    np.testing.assert_allclose(
        d, (r.pressure_kpa - r0.pressure_kpa)[:, None, None] * np.eye(3), atol=1e-9
    )


def test_vtu_and_state_carry_both_fields(pressed, tmp_path):
    import meshio

    from fem import load_state, save_state, write_vtu

    pr, r = pressed
    write_vtu(tmp_path / "p.vtu", pr.mesh, r)
    back = meshio.read(tmp_path / "p.vtu")
    np.testing.assert_allclose(back.point_data["pressure_nodal_kpa"], r.pressure_nodal_kpa)
    np.testing.assert_allclose(back.point_data["pressure_nodal_raw_kpa"], r.pressure_nodal_raw_kpa)
    np.testing.assert_allclose(back.cell_data["pressure_kpa"][0], r.pressure_kpa)
    save_state(tmp_path / "s.npz", r)
    st = load_state(tmp_path / "s.npz")
    for k in ("pressure_kpa", "pressure_nodal_kpa", "pressure_nodal_raw_kpa", "pressure_raw_kpa"):
        np.testing.assert_array_equal(st[k], getattr(r, k))
