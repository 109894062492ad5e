"""The solver's parts one by one: NewtonOptions, the contact active-set update, the Newton
direction, the contact step limit, the step acceptance (backtracking), one load step's
Newton iteration, and the load-stepping driver with its step cutting."""

from dataclasses import FrozenInstanceError

import numpy as np
import pytest

from fem import FEMError, NeoHookean, NewtonOptions, Problem, RigidPlane, solve
from fem.linear import make_linear_solver
from fem.mesh import box_mesh
from fem.solver import (
    _accept_step,
    _Constraints,
    _contact_step_limit,
    _drive,
    _free_norm,
    _in_frames,
    _linearized,
    _newton,
    _newton_direction,
    _rotate,
    _stagnates,
    _State,
    _StepFailed,
    _System,
    _track_released,
    _update_active,
)

H = 10.0


def pushed_cube(force_n, cells=2, **kw):
    """A cube of ``cells``³ cells fixed at z = 0 whose top nodes carry ``force_n`` (3,) N."""
    mesh = box_mesh((cells,) * 3, size=(H, H, H))
    X = mesh.nodes
    top = np.flatnonzero(X[:, 2] > H - 1e-9)
    bot = np.flatnonzero(X[:, 2] < 1e-9)
    return Problem(
        mesh,
        {0: NeoHookean.from_E_nu(5.0, 0.49)},
        fixed=bot,
        forces=(top, np.tile(force_n, (len(top), 1))),
        **kw,
    )


def parts(problem, mixed=False):
    """System, constraints, a SuperLU solver and the unloaded start state."""
    s = _System(problem)
    lin = make_linear_solver("scipy", s.pattern, s.pattern.size)
    u = np.zeros((s.n, 3))
    start = _State(
        load=0.0,
        u=u,
        active=[np.zeros(s.n, bool) for _ in problem.planes],
        ev=s.evaluate(u, 0.0, tangent=False),
        Jb=np.ones(s.n) if mixed else None,
    )
    return s, _Constraints(s), lin, start


# -- NewtonOptions -------------------------------------------------------------------------


def test_newton_options_defaults_and_load_step_limit():
    o = NewtonOptions()
    assert (o.steps, o.max_steps, o.max_iter, o.easy_iterations) == (10, 200, 25, 5)
    assert (o.tol, o.energy_tol, o.min_dload, o.max_dload) == (1e-8, 1e-12, 1e-4, None)
    assert (o.cut_factor, o.grow_factor) == (0.5, 1.5)
    assert o.line_search and o.predictor and o.mixed
    assert o.dload_limit == 0.2  # 2 / steps
    assert NewtonOptions(steps=4).dload_limit == 0.5
    assert NewtonOptions(steps=4, max_dload=0.3).dload_limit == 0.3
    with pytest.raises(FrozenInstanceError):
        o.tol = 1e-6


@pytest.mark.parametrize(
    ("name", "value", "need"),
    [
        ("tol", -1e-8, "a number > 0"),
        ("tol", 0.0, "a number > 0"),
        ("tol", float("nan"), "a number > 0"),
        ("energy_tol", -1.0, "a number > 0"),
        ("steps", 0, "an integer ≥ 1"),
        ("steps", 2.5, "an integer ≥ 1"),
        ("steps", True, "an integer ≥ 1"),
        ("max_steps", 0, "an integer ≥ 1"),
        ("max_iter", -3, "an integer ≥ 1"),
        ("easy_iterations", -1, "an integer ≥ 0"),
        ("min_dload", 0.0, "a number > 0"),
        ("max_dload", -0.1, "None or a number > 0"),
        ("cut_factor", 1.0, r"a number in \(0, 1\)"),
        ("cut_factor", 0.0, r"a number in \(0, 1\)"),
        ("grow_factor", 0.9, "a number ≥ 1"),
        ("mixed", "yes", "True or False"),
        ("line_search", 1, "True or False"),
    ],
)
def test_newton_options_reject_bad_values_naming_the_option(name, value, need):
    with pytest.raises(FEMError, match=rf"NewtonOptions\.{name} must be {need}, got "):
        NewtonOptions(**{name: value})


def test_newton_options_accept_numpy_scalars():
    o = NewtonOptions(steps=np.int64(4), tol=np.float64(1e-9), mixed=np.bool_(False))
    assert o.dload_limit == 0.5 and o.tol == 1e-9 and not o.mixed


def test_solve_takes_options_or_keywords_with_identical_results():
    pr = pushed_cube([2e-4, 0.0, -3e-4])
    kw = dict(steps=2, tol=1e-10, max_iter=12, mixed=False)
    a = solve(pr, linear="scipy", **kw)
    b = solve(pr, linear="scipy", options=NewtonOptions(**kw))
    # keywords override the options' values
    c = solve(
        pr,
        linear="scipy",
        options=NewtonOptions(steps=7, mixed=False),
        steps=2,
        tol=1e-10,
        max_iter=12,
    )
    for r in (b, c):
        np.testing.assert_array_equal(r.displacement, a.displacement)
        assert [h["residuals"] for h in r.history] == [h["residuals"] for h in a.history]
    assert len(a.history) == 2 and all(h["status"] == "converged" for h in a.history)
    with pytest.raises(TypeError, match=r"\['stpes'\].*steps, max_steps"):
        solve(pr, stpes=2)
    with pytest.raises(TypeError, match="options must be a fem.NewtonOptions"):
        solve(pr, options={"steps": 2})
    with pytest.raises(FEMError, match=r"NewtonOptions\.steps must be an integer ≥ 1, got 0"):
        solve(pr, steps=0)


# -- active set ----------------------------------------------------------------------------


def test_update_active_on_a_two_node_toy_contact():
    # a floor z = 0 (normal +z into the body) and two candidate nodes: node 0 1e-3 mm
    # below it, node 1 exactly on it; node 2 is not a candidate
    plane = RigidPlane((0, 0, 0), (0, 0, 1), travel=(0, 0, 0.5), name="floor")
    x = np.array([[0.0, 0.0, -1e-3], [1.0, 0.0, 0.0], [2.0, 0.0, -5.0]])
    cand = np.array([0, 1])
    gap_tol = np.full(3, 1e-6)
    none = [np.zeros(3, bool)]
    act, changed = _update_active([plane], cand, gap_tol, x, 0.0, none)
    assert changed and act[0].tolist() == [True, False, False]  # penetrating only
    assert not none[0].any()  # input untouched
    act, changed = _update_active([plane], cand, gap_tol, x, 0.0, none, touch=True)
    assert changed and act[0].tolist() == [True, True, False]  # touching too
    # at load 0.01 the floor has risen by 5e-3 mm: both penetrate
    act, _ = _update_active([plane], cand, gap_tol, x, 0.01, none)
    assert act[0].tolist() == [True, True, False]
    # release: node 0 is pressed (r·n = +2 mN), node 1 pulls (r·n = −1e-9 mN, ref 1 mN)
    both = [np.array([True, True, False])]
    r = np.array([[0.0, 0.0, 2.0], [5.0, 0.0, -1e-9], [0.0, 0.0, 0.0]])
    act, changed = _update_active([plane], cand, gap_tol, x + [0, 0, 1], 0.0, both, r, 1.0)
    assert changed and act[0].tolist() == [True, False, False]
    # a pull below 1e-10 of the force scale is round-off: kept; and release=False keeps all
    act, changed = _update_active([plane], cand, gap_tol, x + [0, 0, 1], 0.0, both, r, 100.0)
    assert not changed and act[0].tolist() == [True, True, False]
    act, changed = _update_active(
        [plane], cand, gap_tol, x + [0, 0, 1], 0.0, both, r, 1.0, release=False
    )
    assert not changed and act[0].tolist() == [True, True, False]


def test_track_released_detects_a_returning_node():
    prev = [np.array([True, True, False])]
    now = [np.array([True, False, False])]  # node 1 released
    rel, cycled = _track_released(now, prev, [np.zeros(3, bool)])
    assert rel[0].tolist() == [False, True, False] and not cycled
    back = [np.array([True, True, True])]  # node 1 comes back, node 2 is new
    rel2, cycled = _track_released(back, now, rel)
    assert cycled and rel2[0].tolist() == [False, True, False]
    _, cycled = _track_released([np.array([True, False, True])], now, rel)
    assert not cycled  # a new node alone is no cycle


def test_stagnation_needs_nine_iterations_without_halving_the_residual():
    assert not _stagnates([1.0] * 8)
    assert _stagnates([1.0] * 9)
    assert not _stagnates([1.0] * 5 + [0.4] * 4)  # the last four below half the four before
    assert _stagnates([1.0] * 5 + [0.6, 0.55, 0.6, 0.7])  # the best is not below half


def test_frames_and_free_norm():
    R = np.array([np.eye(3), [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    v = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(
        _in_frames(v, R, np.array([False, True])), [[1, 2, 3], [2, -1, 3]]
    )
    assert _in_frames(v, R, np.array([False, False])) is v
    free = np.array([[True, False, False], [False, True, True]])
    assert _free_norm(v, free) == pytest.approx(np.sqrt(1 + 4 + 9))
    ev = {"r": v, "rm": 2 * v}
    assert _linearized(ev)["r"] is ev["rm"] and _linearized({"r": v})["r"] is v


# -- Newton direction and step acceptance --------------------------------------------------


def _frames(s, cons, load, u):
    R, rot, c, tgt = cons.build([], load, u)
    return R, rot, c, np.where(c, tgt - _in_frames(u, R, rot), 0.0)


def test_newton_direction_meets_constraints_and_zeroes_the_linearized_residual():
    # prescribed top (x, z) with y free, fixed bottom, from an iterate off equilibrium and
    # off the constraints: the direction carries the constraint increments and makes the
    # first-order residual vanish on the free dofs
    mesh = box_mesh((2, 2, 2), size=(H, H, H))
    X = mesh.nodes
    top = np.flatnonzero(X[:, 2] > H - 1e-9)
    bot = np.flatnonzero(X[:, 2] < 1e-9)
    d = np.tile([0.3, np.nan, -0.5], (len(top), 1))  # mm
    pr = Problem(mesh, {0: NeoHookean.from_E_nu(5.0, 0.49)}, fixed=bot, prescribed=(top, d))
    s, cons, lin, _ = parts(pr)
    u = 0.05 * np.random.default_rng(1).standard_normal((s.n, 3))  # mm
    ev = s.evaluate(u, 1.0, tangent=True)
    R, rot, c, delta = _frames(s, cons, 1.0, u)
    loc = _rotate(ev, R, rot, s.pattern)
    cons_max = np.abs(delta).max()
    du, dJb, work = _newton_direction(s, lin, loc, ev, R, rot, c, delta, cons_max, 1.0, u, False)
    assert dJb is None
    np.testing.assert_allclose(
        (u + du)[top][:, [0, 2]], np.tile([0.3, -0.5], (len(top), 1)), atol=1e-13
    )
    np.testing.assert_allclose((u + du)[bot], 0.0, atol=1e-13)
    # central difference of the residual along du: K du = −r on the free dofs
    eps = 1e-5
    rp = s.evaluate(u + eps * du, 1.0, tangent=False)["r"]
    rm = s.evaluate(u - eps * du, 1.0, tangent=False)["r"]
    Kdu = (rp - rm) / (2 * eps)
    free = ~c
    scale = np.abs(ev["r"][free]).max()
    assert scale > 1e-2  # mN: off equilibrium
    np.testing.assert_allclose(Kdu[free], -ev["r"][free], atol=1e-7 * scale)
    assert work == pytest.approx(np.sum(np.where(free, du * ev["r"], 0.0)), rel=1e-12)


def test_mixed_newton_direction_linearizes_both_block_rows():
    pr = pushed_cube([2e-4, 0.0, -3e-4])
    s, cons, lin, _ = parts(pr, mixed=True)
    u = np.zeros((s.n, 3))
    Jb = 1.0 + 1e-3 * np.sin(np.arange(s.n))  # independent volumes off their u-values
    ev = s.evaluate(u, 1.0, tangent=True, Jbar=Jb)
    R, rot, c, delta = _frames(s, cons, 1.0, u)
    loc = _rotate(_linearized(ev), R, rot, s.pattern)
    du, dJb, work = _newton_direction(s, lin, loc, ev, R, rot, c, delta, 0.0, 1.0, u, True)
    eps = 1e-5
    ep = s.evaluate(u + eps * du, 1.0, tangent=False, Jbar=Jb + eps * dJb)
    em = s.evaluate(u - eps * du, 1.0, tangent=False, Jbar=Jb - eps * dJb)
    free = ~c
    drm = (ep["rm"] - em["rm"]) / (2 * eps)
    np.testing.assert_allclose(drm[free], -ev["rm"][free], atol=1e-6 * np.abs(drm[free]).max())
    drc = (ep["rc"] - em["rc"]) / (2 * eps)
    np.testing.assert_allclose(drc, -ev["rc"], atol=1e-6 * np.abs(ev["rc"]).max())
    assert np.abs(ev["rc"]).max() > 1e-4  # mm³: there was a mismatch to remove
    assert np.isfinite(work)


def test_contact_step_limit_caps_the_entry_depth():
    floor = RigidPlane((0, 0, 0), (0, 0, 1))
    cand = np.array([0, 1])
    x = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.05]])  # mm above the floor
    h = np.array([1.0, 1.0])
    du = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, -0.1]])
    free = [np.zeros(2, bool)]
    # node 0 would end 1 mm deep: stop it at 0.2 edge lengths, eta = (−0.2 − 1) / −2;
    # node 1 ends 0.05 mm deep, within the allowance
    assert _contact_step_limit([floor], free, cand, x, du, h, 0.0) == pytest.approx(0.6)
    # an active node is constrained, not limited; nor is a node moving away
    assert _contact_step_limit([floor], [np.array([True, False])], cand, x, du, h, 0.0) == 1.0
    assert _contact_step_limit([floor], free, cand, x, -du, h, 0.0) == 1.0
    # a huge step is cut at the floor of 0.05
    assert _contact_step_limit([floor], free, cand, x, 100 * du, h, 0.0) == 0.05
    assert _contact_step_limit([], [], cand, x, du, h, 0.0) == 1.0


def test_accept_step_halves_through_inversions_and_residual_blowups():
    seen = []

    def evaluate(t, valid_below=0.3, big_above=2.0):
        seen.append(t)
        return {"valid": t <= valid_below, "norm": 1e4 if t > big_above else 1.0}

    eta, ev = _accept_step(evaluate, lambda e: e["norm"], 1.0, 1.0)
    assert (eta, seen) == (0.25, [1.0, 0.5, 0.25]) and ev["valid"]
    # the residual safeguard: 1e4 > 1e3 · 1 above t = 0.1, so 0.25 → 0.125 → 0.0625
    seen.clear()
    eta, _ = _accept_step(lambda t: evaluate(t, big_above=0.1), lambda e: e["norm"], 1.0, 1.0)
    assert eta == 0.0625 and seen == [1.0, 0.5, 0.25, 0.125, 0.0625]
    eta, _ = _accept_step(
        lambda t: evaluate(t, big_above=0.1), lambda e: e["norm"], 1.0, 1.0, search=False
    )
    assert eta == 0.25
    # at most four backtracks, and never to an inverted state
    eta, _ = _accept_step(lambda t: evaluate(t, big_above=0.0), lambda e: e["norm"], 1.0, 1.0)
    assert eta == 0.25 / 16
    eta, _ = _accept_step(
        lambda t: evaluate(t, valid_below=0.3 if t > 0.2 else -1, big_above=0.0),
        lambda e: e["norm"],
        0.3,
        1.0,
    )
    assert eta == 0.3
    with pytest.raises(_StepFailed, match="inverts along the Newton direction"):
        _accept_step(lambda t: {"valid": False}, None, 1.0, 1.0)


# -- one load step -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mixed", "expected"),
    [(False, [1.0, 0.15134, 2.0631e-5, 2.0109e-10]), (True, [1.0, 0.15134, 9.4191e-6])],
)
def test_newton_load_step_converges_quadratically(mixed, expected):
    pr = pushed_cube([2e-4, 0.0, -3e-4])  # N per top node: shear + push, 2³ cells
    s, cons, lin, start = parts(pr, mixed)
    opts = NewtonOptions(tol=1e-12, energy_tol=1e-20, max_iter=12, mixed=mixed)
    state, its, res, ens = _newton(s, cons, lin, 1.0, start, None, opts=opts, semismooth=mixed)
    assert its == 4 and len(res) == 5 and len(ens) == 4
    assert state.load == 1.0 and (state.Jb is not None) == mixed
    assert res[0] == 1.0  # the full external load, unbalanced
    np.testing.assert_allclose(res[: len(expected)], expected, rtol=1e-4)
    # quadratic: r_{k+1} ≤ r_k² while above round-off, and log r_{k+1} / log r_k → 2
    above = [r for r in res if r > 1e-12]
    assert all(b <= a * a for a, b in zip(above[1:-1], above[2:], strict=True))
    assert np.log(above[-1]) / np.log(above[-2]) > 1.9
    assert res[-1] <= 1e-12
    # the energy norms fall quadratically as well (they scale with the residual squared)
    assert ens[0] == 1.0 and all(b <= a * a for a, b in zip(ens[1:], ens[2:], strict=False))
    # the same iterates as a one-step solve
    r = solve(pr, steps=1, tol=1e-12, energy_tol=1e-20, max_iter=12, mixed=mixed, linear="scipy")
    np.testing.assert_array_equal(r.displacement, state.u)
    assert r.history[0]["residuals"] == res


def test_newton_load_step_fails_after_max_iter_with_its_residuals():
    pr = pushed_cube([2e-4, 0.0, -3e-4])
    s, cons, lin, start = parts(pr)
    opts = NewtonOptions(tol=1e-12, energy_tol=1e-20, max_iter=2, mixed=False)
    with pytest.raises(_StepFailed, match="no convergence in 2 iterations") as ei:
        _newton(s, cons, lin, 1.0, start, None, opts=opts, semismooth=False)
    np.testing.assert_allclose(ei.value.residuals, [1.0, 0.15134], rtol=1e-4)


def test_newton_load_step_with_plate_contact_converges_to_an_active_set():
    # a 2³ cube on rollers at its base pressed 1 mm by a plate on top
    mesh = box_mesh((2, 2, 2), size=(H, H, H))
    X = mesh.nodes
    pr = Problem(
        mesh,
        {0: NeoHookean.from_E_nu(5.0, 0.49)},
        rollers=[
            (np.flatnonzero(X[:, 2] < 1e-9), (0, 0, 1)),
            (np.flatnonzero(X[:, 0] < 1e-9), (1, 0, 0)),
            (np.flatnonzero(X[:, 1] < 1e-9), (0, 1, 0)),
        ],
        planes=[RigidPlane((0, 0, H), (0, 0, -1), travel=(0, 0, -1.0), name="paddle")],
    )
    s, cons, lin, start = parts(pr, mixed=True)
    state, its, res, _ = _newton(
        s, cons, lin, 1.0, start, None, opts=NewtonOptions(), semismooth=True
    )
    top = X[:, 2] > H - 1e-9
    np.testing.assert_array_equal(state.active[0], top)  # the whole top face, nothing else
    np.testing.assert_allclose(state.u[top, 2], -1.0, atol=1e-12)
    assert its <= 6 and res[-1] <= 1e-8


# -- load stepping -------------------------------------------------------------------------


def fake_step(max_dload, iterations=2, calls=None):
    """A 'Newton' for u(load) = load (every dof): it fails when asked to step too far."""

    def step(load, state, u_pred):
        if calls is not None:
            calls.append((load, None if u_pred is None else float(u_pred[0, 0])))
        if load - state.load > max_dload:
            raise _StepFailed("too far", [1.0, 0.9])
        return _State(load, np.full((1, 3), load), [], {}), iterations, [1.0, 1e-9], [1.0]

    return step


def _start():
    return _State(0.0, np.zeros((1, 3)), [], {})


def test_drive_cuts_too_large_steps_and_grows_easy_ones():
    calls = []
    opts = NewtonOptions(steps=1, min_dload=1e-3)
    state, hist, failure = _drive(fake_step(0.3, calls=calls), _start(), opts)
    assert failure is None and state.load == 1.0
    got = [(h["status"], h["load"], h["dload"]) for h in hist]
    assert got == [
        ("cut: too far", 1.0, 1.0),
        ("cut: too far", 0.5, 0.5),
        ("converged", 0.25, 0.25),
        ("cut: too far", 0.625, 0.375),  # grown by 1.5, then too far
        ("converged", 0.4375, 0.1875),
        ("converged", 0.71875, 0.28125),
        ("converged", 1.0, 0.28125),  # 0.421875 capped by the remaining load
    ]
    assert hist[0]["residuals"] == [1.0, 0.9] and hist[0]["iterations"] is None
    assert hist[2]["iterations"] == 2 and hist[2]["active"] == [] and hist[2]["plane_forces"] == []
    # the predictor extrapolates the last converged increment: exact for u = load
    assert [p for _, p in calls] == [None, None, None, 0.625, 0.4375, 0.71875, 1.0]


def test_drive_without_growth_predictor_or_with_other_factors():
    # two iterations per step are not "easy" at easy_iterations=1: no growth
    opts = NewtonOptions(steps=4, predictor=False, easy_iterations=1)
    calls = []
    _, hist, failure = _drive(fake_step(1.0, calls=calls), _start(), opts)
    assert failure is None and [h["dload"] for h in hist] == [0.25] * 4
    assert all(p is None for _, p in calls)
    opts = NewtonOptions(steps=2, cut_factor=0.25, grow_factor=2.0, max_dload=0.5)
    _, hist, failure = _drive(fake_step(0.2), _start(), opts)
    got = [(h["status"][:3], h["dload"]) for h in hist[:6]]
    # cut to a quarter; doubled after each easy step, at most to max_dload
    assert got == [
        ("cut", 0.5),
        ("con", 0.125),
        ("cut", 0.25),
        ("con", 0.0625),
        ("con", 0.125),
        ("cut", 0.25),
    ]
    assert failure is None


def test_drive_reports_why_it_gave_up_and_honours_stop():
    state, hist, failure = _drive(fake_step(0.01), _start(), NewtonOptions(steps=2, min_dload=0.1))
    assert failure == "step size fell below min_dload=0.1 (too far)"
    assert state.load == 0.0 and [h["dload"] for h in hist] == [0.5, 0.25, 0.125]
    state, hist, failure = _drive(fake_step(1.0), _start(), NewtonOptions(steps=10, max_steps=3))
    assert failure == "gave up after 3 step attempts" and state.load == pytest.approx(
        0.1 + 0.15 + 0.2
    )
    seen = []
    state, hist, failure = _drive(
        fake_step(1.0),
        _start(),
        NewtonOptions(steps=4),
        progress=seen.append,
        stop=lambda e: e["load"] >= 0.5,
    )
    assert failure is None and state.load == 0.625 and seen == hist and len(hist) == 2


def test_step_cutting_on_a_real_too_large_load_step():
    # ten times the load of the quadratic test in one step: the displacement-only Newton
    # stagnates at full load and at half the remaining load, and succeeds at a quarter
    pr = pushed_cube([2e-3, 0.0, -3e-3], cells=3)
    r = solve(pr, steps=1, tol=1e-12, energy_tol=1e-20, max_iter=12, mixed=False, linear="scipy")
    got = [(h["status"], h["load"], h["dload"], h["iterations"]) for h in r.history]
    assert got == [
        ("cut: Newton stagnates", 1.0, 1.0, None),
        ("converged", 0.5, 0.5, 6),
        ("cut: Newton stagnates", 1.0, 0.5, None),
        ("converged", 0.75, 0.25, 5),
        ("converged", 1.0, 0.25, 5),
    ]
    assert len(r.history[0]["residuals"]) == 9  # the stagnation test needs nine
    assert r.converged and r.load == 1.0
