"""Solver verification: patch test, the frictionless-plate cube against its closed form (by
prescribed displacement and by rigid-plate contact), Newton's quadratic rate, near-zero
volume change, setup errors, failure checkpoints and VTU output."""

import importlib.util
import platform

import meshio
import numpy as np
import pytest
from fem_problems import pressed_half_ellipsoid
from scipy.optimize import brentq

from fem import FEMError, NeoHookean, Problem, RigidPlane, TetMesh, load_state, solve, write_vtu
from fem.mesh import box_mesh, orient

E_KPA, H = 5.0, 10.0

#: pypardiso is a default dependency on these machines only (pyproject.toml's marker);
#: elsewhere it comes with the optional ``fast`` extra.
PARDISO_MACHINES = ("x86_64", "AMD64")
needs_pardiso = pytest.mark.skipif(
    platform.machine() not in PARDISO_MACHINES,
    reason=f"pypardiso is a default dependency on {'/'.join(PARDISO_MACHINES)} only",
)


def closed_form(nu, s):
    """Cube between frictionless plates, F = diag(t, t, s), coupled neo-Hookean (DESIGN.md)."""
    m = NeoHookean.from_E_nu(E_KPA, nu, form="coupled")
    mu, lam = m.mu_kpa, m.lambda_kpa
    t = brentq(lambda t: mu * (t * t - 1) + lam * np.log(s * t * t), 0.5, 3.0)
    return t, mu * (s * s - t * t) / s


def pushed_cube(force_n):
    """A 3×3×3-cell cube fixed at z = 0 whose top nodes carry ``force_n`` (3,) N each."""
    mesh = box_mesh((3, 3, 3), size=(H, H, H))
    X = mesh.nodes
    top = np.flatnonzero(X[:, 2] > H - 1e-9)
    bot = np.flatnonzero(X[:, 2] < 1e-9)
    return Problem(
        mesh,
        {0: NeoHookean.from_E_nu(E_KPA, 0.49)},
        fixed=bot,
        forces=(top, np.tile(force_n, (len(top), 1))),
    )




def test_closed_form_reference_numbers():
    t, P = closed_form(0.49, 0.5)
    assert (round(t, 4), round(P, 3)) == (1.4004, -5.742)
    t, P = closed_form(0.499, 0.5)
    assert (round(t, 4), round(P, 3)) == (1.4128, -5.824)


def _symmetry_rollers(X):
    return [
        (np.flatnonzero(X[:, 0] < 1e-9), (1, 0, 0)),
        (np.flatnonzero(X[:, 1] < 1e-9), (0, 1, 0)),
    ]


@pytest.mark.parametrize("nu", [0.49, 0.499])
@pytest.mark.parametrize("s", [0.9, 0.7, 0.5])
def test_cube_prescribed_matches_closed_form(nu, s):
    mesh = box_mesh((2, 2, 2), size=(H, H, H))
    X = mesh.nodes
    top, bot = np.flatnonzero(X[:, 2] > H - 1e-9), np.flatnonzero(X[:, 2] < 1e-9)
    d = np.full((len(top), 3), np.nan)
    d[:, 2] = (s - 1) * H  # z prescribed, x and y free (frictionless)
    pr = Problem(
        mesh,
        {0: NeoHookean.from_E_nu(E_KPA, nu, form="coupled")},
        rollers=[(bot, (0, 0, 1)), *_symmetry_rollers(X)],
        prescribed=(top, d),
    )
    r = solve(pr, steps=4)
    t, P = closed_form(nu, s)
    P_fe = r.boundary_forces["prescribed"][2] * 1000 / H**2  # N -> mN = kPa mm²; nominal
    assert P_fe == pytest.approx(P, rel=1e-8)
    assert 1 + r.displacement[:, 0].max() / H == pytest.approx(t, rel=1e-8)


@pytest.mark.parametrize("nu", [0.49, 0.499])
@pytest.mark.parametrize("s", [0.9, 0.7, 0.5])
def test_cube_between_rigid_plates_matches_closed_form(nu, s):
    mesh = box_mesh((3, 3, 3), size=(H, H, H))
    X = mesh.nodes
    planes = [
        RigidPlane((0, 0, 0), (0, 0, 1), name="support"),
        RigidPlane((0, 0, H), (0, 0, -1), travel=(0, 0, (s - 1) * H), name="paddle"),
    ]
    pr = Problem(
        mesh,
        {0: NeoHookean.from_E_nu(E_KPA, nu, form="coupled")},
        rollers=_symmetry_rollers(X),
        planes=planes,
    )
    r = solve(pr, steps=4)
    t, P = closed_form(nu, s)
    assert r.plane_forces[1][2] * 1000 / H**2 == pytest.approx(P, rel=5e-3)
    assert r.plane_forces[0][2] == pytest.approx(-r.plane_forces[1][2], rel=1e-8)
    assert r.contact_area_mm2[1] == pytest.approx((t * H) ** 2, rel=5e-3)
    gap = planes[1].gap(X + r.displacement, 1.0)
    assert gap.min() > -0.01 * mesh.edge_length.min()  # penetration < 1 % of an edge
    # uniform contact pressure equals the Cauchy stress |P| / t²
    p = r.contact_pressure_kpa[1][r.contact_nodes[1]]
    assert np.median(p) == pytest.approx(-P / t**2, rel=5e-2)
    # homogeneous state: the recovered pressure is the raw one, so the contact forces are
    # the reactions' normal components, and they sum to the plate force
    for i, pl in enumerate(planes):
        act = r.contact_nodes[i]
        lam = r.reactions[act] @ np.asarray(pl.normal)
        assert np.allclose(r.contact_forces[i][act], lam, rtol=1e-6, atol=1e-9 * abs(lam).max())
        assert r.contact_forces[i].sum() == pytest.approx(np.linalg.norm(r.plane_forces[i]))


@pytest.mark.slow
def test_contact_pressure_peak_is_the_same_on_both_plates_of_a_mirror_symmetric_squeeze():
    """A half-ellipsoid 60 × 80 × 50 mm (5 184 tets) squeezed to 50 % by two plates moving
    25 mm each, ν = 0.4999: the continuum's contact pressure is the same on both plates
    (mirror symmetry in z; the mesh is not).  The raw reactions differ by ~12 % between
    the plates at the 99th percentile (a contact-edge spike of the pressure checkerboard);
    the recovered contact forces must not (< 3 %), and each plate's peak must lie within
    10 % of felupe-MINI's converged paddle peak on this mesh (4.03 kPa,
    benchmarks/results/fem_contact_convergence.json)."""
    from fem.mesh import half_ellipsoid_mesh

    mesh = half_ellipsoid_mesh((60.0, 80.0, 50.0), n=6)
    X = mesh.nodes
    tol = 1e-9 * np.ptp(X)
    rollers = [
        (np.flatnonzero(X[:, 0] < tol), (1.0, 0.0, 0.0)),
        (np.flatnonzero(np.abs(X[:, 1]) < tol), (0.0, 1.0, 0.0)),
    ]
    planes = [
        RigidPlane((0, 0, -50.0), (0, 0, 1.0), (0, 0, 25.0), name="support"),
        RigidPlane((0, 0, 50.0), (0, 0, -1.0), (0, 0, -25.0), name="paddle"),
    ]
    law = NeoHookean.from_E_nu(5.0, 0.4999, form="uncoupled", volumetric="quadratic")
    r = solve(Problem(mesh, {0: law}, rollers=rollers, planes=planes), steps=10, max_dload=0.1)
    assert r.converged
    peaks, raw = [], []
    for i, pl in enumerate(planes):
        act = r.contact_nodes[i]
        p = r.contact_pressure_kpa[i][act]
        area = r.contact_forces[i][act] * 1000.0 / p
        peaks.append(np.percentile(p, 99))
        raw.append(np.percentile(1000.0 * (r.reactions[act] @ np.asarray(pl.normal)) / area, 99))
        assert r.contact_forces[i].sum() == pytest.approx(np.linalg.norm(r.plane_forces[i]))
    assert abs(peaks[0] / peaks[1] - 1) < 0.03
    assert abs(raw[0] / raw[1] - 1) > 0.08  # what the recovery removes
    for pk in peaks:
        assert pk == pytest.approx(4.03, rel=0.10)


def test_patch_test_affine_field_is_exact():
    rng = np.random.default_rng(3)
    m = box_mesh((3, 3, 3), size=(H, H, H))
    X = m.nodes.copy()
    inner = np.all((X > 1e-9) & (X < H - 1e-9), axis=1)
    X[inner] += rng.uniform(-1.0, 1.0, (inner.sum(), 3))  # distorted interior
    mesh = TetMesh(X, orient(X, m.tets))
    F0 = np.array([[1.1, 0.1, 0.0], [0.0, 0.95, 0.05], [0.02, 0.0, 0.9]])
    bnd = np.flatnonzero(~inner)
    for vol in ("nodal", "element"):
        pr = Problem(
            mesh,
            {0: NeoHookean.from_E_nu(E_KPA, 0.499)},
            volumetric=vol,
            prescribed=(bnd, X[bnd] @ (F0 - np.eye(3)).T),
        )
        r = solve(pr, steps=2)
        np.testing.assert_allclose(r.displacement, X @ (F0 - np.eye(3)).T, atol=1e-9 * H)
        np.testing.assert_allclose(r.J, np.linalg.det(F0), rtol=1e-10)


def test_newton_converges_quadratically():
    pr = pushed_cube([2e-4, 0.0, -3e-4])  # N, shear + push
    # the displacement-only Newton (mixed=False); the mixed default is tested below
    r = solve(pr, steps=1, tol=1e-12, energy_tol=1e-20, max_iter=12, mixed=False)
    res = np.array(r.history[0]["residuals"])
    # quadratic: r_{k+1} <= C r_k² once r_k is small (and above the round-off floor)
    pairs = [(a, b) for a, b in zip(res[:-1], res[1:], strict=True) if 1e-10 < a < 1e-2]
    assert len(pairs) >= 2
    assert all(b <= 10 * a * a for a, b in pairs)
    assert np.log(pairs[-1][1] / pairs[-1][0]) / np.log(pairs[-2][1] / pairs[-2][0]) > 1.8


def test_mixed_newton_converges_quadratically_in_fewer_iterations():
    # N: ten times the load above, so that more iterates lie in the quadratic range
    pr = pushed_cube([2e-3, 0.0, -3e-3])
    kw = dict(steps=1, tol=1e-12, energy_tol=1e-20, max_iter=12)
    r = solve(pr, **kw)
    res = np.array(r.history[0]["residuals"])
    pairs = [(a, b) for a, b in zip(res[:-1], res[1:], strict=True) if 1e-10 < a < 1e-2]
    assert len(pairs) >= 2
    assert all(b <= 10 * a * a for a, b in pairs)
    assert len(r.history) == 1  # one step; the displacement-only Newton has to cut it
    rd = solve(pr, **kw, mixed=False)
    assert len(rd.history) > 1 and rd.history[0]["iterations"] is None
    np.testing.assert_allclose(r.displacement, rd.displacement, atol=1e-9 * H)


def test_plate_compression_newton_iteration_budget():
    """Regression guard for the mixed Newton + semi-smooth contact set: a half-ellipsoid
    compressed to 50 % at ν = 0.499 took 21 steps / 148 factorizations with the
    displacement Newton and ring-by-ring contact growth, 6 steps / 27 now."""
    h = 25.0
    pr = pressed_half_ellipsoid(0.499, h)
    r = solve(pr)
    its = sum(e["iterations"] or 0 for e in r.history)
    assert its <= 40 and r.history[-1]["factorizations"] <= 40
    assert sum(e["iterations"] is None for e in r.history) <= 1  # at most one cut step
    rd = solve(pr, mixed=False)  # same solution as the displacement Newton
    assert r.plane_forces[1][2] == pytest.approx(rd.plane_forces[1][2], rel=1e-8)
    # nothing holds the body in y (frictionless plates, x-rollers): compare up to that shift
    d, dd = r.displacement.copy(), rd.displacement.copy()
    d[:, 1] -= d[:, 1].mean()
    dd[:, 1] -= dd[:, 1].mean()
    np.testing.assert_allclose(d, dd, atol=1e-7 * h)
    np.testing.assert_array_equal(r.contact_nodes, rd.contact_nodes)


def test_volume_is_preserved_at_nu_04999_under_50_percent_compression():
    h = 25.0
    pr = pressed_half_ellipsoid(0.4999, h)
    mesh, X = pr.mesh, pr.mesh.nodes
    nodes_before = mesh.nodes.copy()
    r = solve(pr, steps=8)
    V0 = mesh.volumes.sum()
    dV = (r.J * mesh.volumes).sum() / V0 - 1
    assert abs(dV) < 1e-3
    z = (X + r.displacement)[:, 2]
    assert z.max() - z.min() == pytest.approx(h, abs=1e-6)  # thickness reached
    assert r.plane_forces[1][2] < 0 and r.contact_area_mm2.min() > 0
    np.testing.assert_array_equal(mesh.nodes, nodes_before)  # inputs never modified
    assert not mesh.nodes.flags.writeable


def test_inputs_are_copied_and_not_modified():
    m = box_mesh((1, 1, 1))
    nodes, tets = m.nodes.copy(), m.tets.copy()
    n0, t0 = nodes.copy(), tets.copy()
    mesh = TetMesh(nodes, tets)
    ids = np.array([0, 1, 2, 3])
    d = np.zeros((4, 3))
    pr = Problem(mesh, {0: NeoHookean(1.0, 100.0)}, fixed=ids)
    solve(pr, steps=1)
    np.testing.assert_array_equal(nodes, n0)
    np.testing.assert_array_equal(tets, t0)
    assert ids.tolist() == [0, 1, 2, 3] and not d.any()


def test_setup_errors_name_the_problem():
    m = box_mesh((1, 1, 1), size=(H, H, H))
    bad = m.tets.copy()
    bad[0, [2, 3]] = bad[0, [3, 2]]
    with pytest.raises(FEMError, match="inverted"):
        TetMesh(m.nodes, bad)
    with pytest.raises(FEMError, match="outside"):
        TetMesh(m.nodes, m.tets + 100)
    mat = {0: NeoHookean(1.0, 100.0)}
    with pytest.raises(FEMError, match="no material"):
        Problem(m, {1: NeoHookean(1.0, 100.0)})
    with pytest.raises(FEMError, match="outside"):
        Problem(m, mat, fixed=[999])
    # a fixed face taller than the final gap: the paddle would cross fixed nodes
    fixed = np.flatnonzero(m.nodes[:, 0] < 1e-9)
    paddle = RigidPlane((0, 0, H), (0, 0, -1), (0, 0, -H / 2), name="paddle")
    with pytest.raises(FEMError, match="would cross"):
        Problem(m, mat, fixed=fixed, planes=[paddle])
    with pytest.raises(FEMError, match="start inside"):
        Problem(m, mat, planes=[RigidPlane((0, 0, H / 2), (0, 0, -1))])
    with pytest.raises(FEMError, match="nu must be"):
        NeoHookean.from_E_nu(5.0, 0.5)


def test_failed_solve_saves_last_converged_state(tmp_path):
    m = box_mesh((2, 2, 2), size=(H, H, H))
    X = m.nodes
    bot, top = np.flatnonzero(X[:, 2] < 1e-9), np.flatnonzero(X[:, 2] > H - 1e-9)
    d = np.zeros((len(top), 3))
    d[:, 2] = -1.5 * H  # through the floor: elements must invert
    pr = Problem(m, {0: NeoHookean.from_E_nu(E_KPA, 0.49)}, fixed=bot, prescribed=(top, d))
    path = tmp_path / "state.npz"
    with pytest.raises(FEMError, match="state.npz") as ei:
        solve(pr, steps=2, min_dload=0.05, checkpoint=path)
    err = ei.value
    assert err.result is not None and not err.result.converged
    assert 0.0 < err.result.load < 1.0
    st = load_state(path)
    np.testing.assert_array_equal(st["displacement"], err.result.displacement)
    assert st["converged"] is False


def test_vtu_output(tmp_path):
    mesh = box_mesh((2, 2, 2), size=(H, H, H))
    X = mesh.nodes
    planes = [RigidPlane((0, 0, 0), (0, 0, 1)), RigidPlane((0, 0, H), (0, 0, -1), (0, 0, -2.0))]
    r = solve(
        Problem(
            mesh,
            {0: NeoHookean.from_E_nu(E_KPA, 0.49)},
            rollers=_symmetry_rollers(X),
            planes=planes,
        ),
        steps=2,
    )
    write_vtu(tmp_path / "out.vtu", mesh, r)
    back = meshio.read(tmp_path / "out.vtu")
    np.testing.assert_allclose(back.point_data["displacement"], r.displacement)
    assert back.cells[0].data.shape == (mesh.n_tets, 4)
    assert r.history and all("iterations" in h for h in r.history)


def test_linear_solvers_agree():
    mesh = box_mesh((2, 2, 3), size=(H, H, H))
    X = mesh.nodes
    bot, top = np.flatnonzero(X[:, 2] < 1e-9), np.flatnonzero(X[:, 2] > H - 1e-9)
    pr = Problem(
        mesh,
        {0: NeoHookean.from_E_nu(E_KPA, 0.49)},
        fixed=bot,
        forces=(top, np.tile([1e-4, 0.0, 0.0], (len(top), 1))),
    )
    ref = solve(pr, steps=1, linear="scipy").displacement
    np.testing.assert_allclose(
        solve(pr, steps=1, linear="cg").displacement, ref, atol=1e-6 * np.abs(ref).max()
    )
    if platform.machine() in PARDISO_MACHINES or importlib.util.find_spec("pypardiso"):
        # a default dependency here (or installed with the fast extra): it must agree
        np.testing.assert_allclose(
            solve(pr, steps=1, linear="pardiso").displacement, ref, atol=1e-8 * np.abs(ref).max()
        )
    else:  # not installed: asking for it is a clear error that names the fix
        with pytest.raises(FEMError, match=r"needs pypardiso: pip install 'phantomgen\[fast\]'"):
            solve(pr, steps=1, linear="pardiso")


def test_gmres_against_dense_solve():
    """The right-preconditioned GMRES of the factorization reuse, against numpy.linalg."""
    from fem.linear import gmres

    rng = np.random.default_rng(3)
    n = 80
    A = np.eye(n) * 4 + rng.standard_normal((n, n)) / np.sqrt(n)
    b = rng.standard_normal(n)
    x_ref = np.linalg.solve(A, b)
    # preconditioner: the exact inverse of a nearby matrix (a reused factorization)
    M = np.linalg.inv(A + 0.05 * rng.standard_normal((n, n)) / np.sqrt(n))
    x, its, ok = gmres(lambda v: A @ v, b, lambda v: M @ v, rtol=1e-12, maxiter=30)
    assert ok and its <= 12
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-10 * np.abs(x_ref).max())
    # without a good preconditioner it needs (many) more iterations, and says so if capped
    x1, its1, ok1 = gmres(lambda v: A @ v, b, lambda v: v, rtol=1e-12, maxiter=5)
    assert not ok1 and its1 == 5
    assert np.linalg.norm(A @ x1 - b) > 1e-6 * np.linalg.norm(b)


@needs_pardiso
def test_pardiso_reuses_factorizations_with_the_same_answer():
    pr = pushed_cube([2e-4, 0.0, -3e-4])
    r = solve(pr, steps=2, linear="pardiso")
    its = sum(e["iterations"] for e in r.history)
    # constraints never change here: after the first factorization most Newton updates are
    # GMRES solves preconditioned by a stored factorization
    assert r.history[-1]["factorizations"] < its
    ref = solve(pr, steps=2, linear="scipy")
    np.testing.assert_allclose(r.displacement, ref.displacement, atol=1e-8 * H)


def test_history_forces_and_stop_callback():
    pr = pressed_half_ellipsoid(0.49)
    full = solve(pr, steps=4)
    ok = [h for h in full.history if h["status"] == "converged"]
    # the last step's plane forces are the result's (normal components, compressive > 0)
    assert ok[-1]["plane_forces"][1] == pytest.approx(-full.plane_forces[1][2], rel=1e-12)
    assert ok[-1]["plane_forces"][0] == pytest.approx(full.plane_forces[0][2], rel=1e-12)
    assert ok[-1]["plane_offsets"] == pytest.approx([12.5, 12.5])
    f = [h["plane_forces"][1] for h in ok]
    assert all(b > a for a, b in zip(f, f[1:], strict=False))  # stiffening under compression
    # stop once the paddle force passes a force between two steps: the state of that step
    half = 0.5 * (f[-3] + f[-2])
    part = solve(pr, steps=4, stop=lambda e: e["plane_forces"][1] >= half)
    assert part.converged and part.load < 1.0
    assert part.history[-1]["plane_forces"][1] >= half
    assert [h["plane_forces"][1] for h in part.history if h["status"] == "converged"][-2] < half


def test_vtu_extra_cell_data(tmp_path):
    mesh = box_mesh((1, 1, 1), size=(H, H, H))
    write_vtu(tmp_path / "m.vtu", mesh, extra_cell_data={"fraction": np.arange(mesh.n_tets)})
    back = meshio.read(tmp_path / "m.vtu")
    np.testing.assert_array_equal(back.cell_data["fraction"][0], np.arange(mesh.n_tets))
    with pytest.raises(ValueError, match="rows for"):
        write_vtu(tmp_path / "m.vtu", mesh, extra_cell_data={"bad": np.zeros(2)})
