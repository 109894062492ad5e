"""Benchmark: fem's recovered pressure and contact pressure against felupe's MINI element.

Usage::

    python benchmarks/fem_pressure.py [--sizes 1536 5184 8232] [--nus 0.49 0.499 0.4999]
                                      [--out benchmarks/results/fem_pressure.json]

The ``breast`` problem of ``benchmarks/fem_vs_felupe.py`` (half-ellipsoid 60 × 80 × 50 mm,
compressed to 50 % between two frictionless plates, chest wall on rollers, E = 5 kPa,
uncoupled neo-Hookean with K/2 (J − 1)²), solved with that benchmark's functions
(``build_mesh``, ``run_fem``, ``run_felupe`` with TetraMINI, multiplier 1e4, 10 steps,
tol 1e-8) at each mesh size × ν.  The fields compared live on the mesh vertices:

* ``mini``: felupe's P1 pressure field (``FieldsMixed`` field 1) at the vertices;
* ``raw``: fem's ``Result.pressure_nodal_raw_kpa`` (U'(J̄_a)/V_a, the field before any
  recovery);
* ``new``: fem's ``Result.pressure_nodal_kpa`` (``fem.recovery.recover_pressure`` with its
  defaults ``METHOD`` = "patch", ``PASSES`` = 1: Zienkiewicz–Zhu patch recovery of the
  element pressure at interior nodes, consistent L2 projection at boundary nodes); and,
  for the choice of the method, the variants ``consistent_1`` (the L2 projection
  everywhere: fem before this change), ``consistent_2`` (two cycles of it),
  ``patch_2`` (two cycles of the default), ``lumped_1`` / ``lumped_2`` (one / two
  volume-weighted element→node passes).

Per field: ``corr_mini`` (Pearson correlation with MINI over the vertices; also over the
``interior`` and the ``boundary`` vertices apart), ``neighbour_corr`` (Pearson
correlation of the two end values over all mesh edges, each edge counted both ways),
``std`` (kPa), ``p01`` / ``p99`` (1st / 99th percentile, kPa), each also as a ratio to
MINI's (``range_ratio``: (p99 − p01) over MINI's).  Forces: the paddle force of fem and
MINI, and their relative difference.

Contact pressure (``contact``, per plate): for both codes the nodal contact forces
(fem: ``Result.contact_forces``, the reactions with the recovered pressure, what
``compress_fe`` reports; ``fem_equilibrium``: the raw reactions, fem before that)
divided by tributary areas, ``phantomgen.compress.fe.nodal_contact_pressures`` (deformed
boundary triangles, a third of each projected area per node, a node in contact gets the
area of all its boundary triangles), summarised by ``contact_pressure_summary``
(area-weighted quintiles, 99th-percentile robust peak, max).  fem: the forces above
and ``Result.contact_nodes``.  MINI: the penalty forces of felupe's ``ContactRigidPlane``
at the converged state, −ε_n g n on every vertex with g < 0 (ε_n: the multiplier in
effect, ``contact.multipliers.normal``; recomputed here from the contact's own kinematics
rather than re-assembled, which would update the multiplier); their sum is checked
against MINI's plate force (``force_sum_N``).  Relative differences fem / MINI − 1.

Timing: fem's ``solve`` wall time with the default recovery (``new``) and with the
recovery of fem before this change (``old``: ``method="consistent"``), same process, best
of ``--repeats``; the displacements and plane forces of both runs are compared bit for
bit (``identity``; with threaded PARDISO two runs of the *same* code can differ in the
last bits too, so ``new_vs_new`` is recorded, and ``--linear scipy`` (SuperLU) gives a
reproducible solve).  ``recovery_s``: the recovery alone per method, best of 5.

Threads: 2 cores (set by ``fem_vs_felupe`` before numpy is imported).
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import fem_vs_felupe as fvf  # sets the thread counts and the affinity first
import numpy as np
from _env import record_header

import fem
import fem.solver
from fem.recovery import METHOD, PASSES, boundary_node_mask, recover_pressure
from phantomgen.compress.fe import contact_pressure_summary, nodal_contact_pressures


def _set_nu(nu: float) -> None:
    fvf.NU = nu
    fvf.MU_KPA = fvf.E_KPA / (2 * (1 + nu))
    fvf.K_KPA = fvf.E_KPA / (3 * (1 - 2 * nu))


def _edges(T: np.ndarray) -> np.ndarray:
    pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    e = np.concatenate([np.sort(T[:, list(p)], axis=1) for p in pairs])
    return np.unique(e, axis=0)


def field_stats(p: np.ndarray, edges: np.ndarray, ref: np.ndarray | None, bnd=None) -> dict:
    a = np.concatenate([p[edges[:, 0]], p[edges[:, 1]]])
    b = np.concatenate([p[edges[:, 1]], p[edges[:, 0]]])
    out = {
        "neighbour_corr": float(np.corrcoef(a, b)[0, 1]),
        "std": float(p.std()),
        "p01": float(np.percentile(p, 1)),
        "p99": float(np.percentile(p, 99)),
        "min": float(p.min()),
        "max": float(p.max()),
        "mean": float(p.mean()),
    }
    if ref is not None:
        out["corr_mini"] = float(np.corrcoef(p, ref)[0, 1])
        if bnd is not None:
            out["corr_mini_interior"] = float(np.corrcoef(p[~bnd], ref[~bnd])[0, 1])
            out["corr_mini_boundary"] = float(np.corrcoef(p[bnd], ref[bnd])[0, 1])
        out["std_ratio"] = out["std"] / float(ref.std())
        out["p01_ratio"] = out["p01"] / float(np.percentile(ref, 1))
        out["p99_ratio"] = out["p99"] / float(np.percentile(ref, 99))
        out["range_ratio"] = (out["p99"] - out["p01"]) / float(
            np.percentile(ref, 99) - np.percentile(ref, 1)
        )
    return out


def run_mini(X, T, steps, tol):
    """fvf.run_felupe (TetraMINI) plus its vertex pressure, displacement and, per plate,
    the nodal contact forces (N, on the body) at the converged state."""
    import felupe as fe

    box = {"contacts": []}
    orig_f, orig_c = fe.FieldsMixed, fe.ContactRigidPlane

    def capture(*a, **k):
        box["field"] = orig_f(*a, **k)
        return box["field"]

    def capture_contact(*a, **k):
        c = orig_c(*a, **k)
        box["contacts"].append(c)
        return c

    fe.FieldsMixed, fe.ContactRigidPlane = capture, capture_contact
    try:
        out = fvf.run_felupe("breast", X, T, steps, tol, "mini", 1e4, True)
    finally:
        fe.FieldsMixed, fe.ContactRigidPlane = orig_f, orig_c
    field = box["field"]
    p = np.asarray(field[1].values).reshape(-1)[: len(X)]
    u = np.asarray(field[0].values)[: len(X)]
    forces = []
    for c in box["contacts"]:
        # ContactRigidPlane._evaluate's normal force, without its multiplier update
        g, nrm, _ = c._kinematics(c._gap_vectors())
        act = g < 0.0
        f = np.zeros((len(X), 3))
        f[c.points[act]] = -c.multipliers.normal * g[act, None] * nrm[act]
        forces.append(f / fvf.MN_PER_N)
    return out, p, u, forces


def contact_compare(X, T, u_fem, r_fem, u_mini, f_mini, plates) -> list[dict]:
    """Per plate: contact_pressure_summary of fem and MINI and their relative differences."""
    faces = np.asarray(fem.TetMesh(X, T).boundary_faces)
    out = []
    for i, (name, _, nrm, _) in enumerate(plates):
        cn = np.asarray(r_fem.contact_nodes)[i]
        unit = np.asarray(nrm, float) / np.linalg.norm(nrm)
        pf, af = nodal_contact_pressures(
            X + u_fem, faces, np.asarray(r_fem.contact_forces)[i][:, None] * unit, cn, nrm
        )
        pe, ae = nodal_contact_pressures(X + u_fem, faces, r_fem.reactions, cn, nrm)
        act = np.linalg.norm(f_mini[i], axis=1) > 0
        pm, am = nodal_contact_pressures(X + u_mini, faces, f_mini[i], act, nrm)
        sf, sm = contact_pressure_summary(pf, af), contact_pressure_summary(pm, am)
        se = contact_pressure_summary(pe, ae)

        def rel(a, b):
            return float(a / b - 1) if b else float("nan")

        out.append(
            {
                "plate": name,
                "fem": sf,
                "fem_equilibrium": se,
                "mini": sm,
                "mini_force_sum_N": float(f_mini[i].sum(axis=0) @ np.asarray(nrm)),
                "fem_force_sum_N": float(
                    np.asarray(r_fem.reactions)[np.asarray(r_fem.contact_nodes)[i]].sum(axis=0)
                    @ np.asarray(nrm)
                ),
                "rel_diff": {
                    "quintiles": [
                        rel(a, b)
                        for a, b in zip(sf["quintiles_kpa"], sm["quintiles_kpa"], strict=True)
                    ],
                    "robust_peak": rel(sf["robust_peak_kpa"], sm["robust_peak_kpa"]),
                    "robust_peak_equilibrium": rel(se["robust_peak_kpa"], sm["robust_peak_kpa"]),
                    "max": rel(sf["max_kpa"], sm["max_kpa"]),
                    "tributary_area": rel(sf["tributary_area_mm2"], sm["tributary_area_mm2"]),
                },
            }
        )
    return out


LINEAR = "auto"  # fem's linear solver (--linear)


def run_fem(X, T, steps, tol, old: bool):
    """fvf.run_fem plus its Result; ``old`` runs it with fem's former recovery (the
    consistent L2 projection everywhere)."""
    box = {}
    orig_solve, orig_rec = fem.solve, fem.solver.recover_pressure

    def capture(*a, **k):
        k.setdefault("linear", LINEAR)
        box["result"] = orig_solve(*a, **k)
        return box["result"]

    fem.solve = capture
    if old:
        fem.solver.recover_pressure = functools.partial(orig_rec, method="consistent")
    try:
        out = fvf.run_fem("breast", X, T, steps, tol)
    finally:
        fem.solve, fem.solver.recover_pressure = orig_solve, orig_rec
    return out, box["result"]


VARIANTS = (("consistent", 1), ("consistent", 2), ("patch", 2), ("lumped", 1), ("lumped", 2))


def case(n_grid: int, nu: float, steps: int, tol: float, repeats: int) -> dict:
    _set_nu(nu)
    X, T = fvf.build_mesh("breast", n_grid)
    edges = _edges(T)
    fel, p_mini, u_mini, f_mini = run_mini(X, T, steps, tol)
    runs = {"old": [], "new": []}
    res = {"old": [], "new": []}
    for _ in range(repeats):
        for tag in ("old", "new"):
            o, r = run_fem(X, T, steps, tol, old=tag == "old")
            runs[tag].append(o["solve_s"])
            res[tag].append((o, r))
    o_new, r_new = res["new"][-1]
    o_old, r_old = res["old"][-1]

    def same(a, b):
        return bool(
            np.array_equal(a.displacement, b.displacement)
            and np.array_equal(a.plane_forces, b.plane_forces)
        )

    def du(a, b):
        return float(np.abs(np.asarray(a.displacement) - np.asarray(b.displacement)).max())

    identical = same(r_new, r_old)
    # run-to-run noise of the solve itself (threaded PARDISO is not bitwise reproducible)
    rr = [r for _, r in res["new"]]
    identity = {
        "linear_solver": r_new.linear_solver,
        "old_vs_new_bit_identical": identical,
        "old_vs_new_max_du_mm": du(r_new, r_old),
        "old_vs_new_force_diff_N": float(
            np.abs(np.asarray(r_new.plane_forces) - np.asarray(r_old.plane_forces)).max()
        ),
        "new_vs_new_bit_identical": same(rr[0], rr[-1]) if len(rr) > 1 else None,
        "new_vs_new_max_du_mm": du(rr[0], rr[-1]) if len(rr) > 1 else None,
    }
    V = np.asarray(fem.TetMesh(X, T).volumes)
    bnd = boundary_node_mask(T, len(X))
    raw = np.asarray(r_new.pressure_nodal_raw_kpa)
    fields = {
        "mini": field_stats(p_mini, edges, None),
        "raw": field_stats(raw, edges, p_mini, bnd),
        "new": field_stats(np.asarray(r_new.pressure_nodal_kpa), edges, p_mini, bnd),
    }
    recovery_s = {}
    for method, k in ((METHOD, PASSES), *VARIANTS):
        best = np.inf
        for _ in range(5):
            t = time.perf_counter()
            pk, _ = recover_pressure(
                T, V, len(X), p_nodal=raw, method=method, passes=k, nodes=X, boundary=bnd
            )
            best = min(best, time.perf_counter() - t)
        recovery_s[f"{method}_{k}"] = best
        if (method, k) != (METHOD, PASSES):
            fields[f"{method}_{k}"] = field_stats(pk, edges, p_mini, bnd)
        else:  # the Result's field is the default recovery, recomputed here
            assert np.allclose(pk, r_new.pressure_nodal_kpa, rtol=1e-12, atol=1e-12)
    contact = contact_compare(
        X,
        T,
        np.asarray(r_new.displacement),
        r_new,
        u_mini,
        f_mini,
        fvf.problem_setup("breast", X)["plates"],
    )
    f_fem = float(o_new["paddle_force_N"][2])
    f_mini = fel.get("paddle_force_N", [np.nan] * 3)[2]
    t_old, t_new = min(runs["old"]), min(runs["new"])
    return {
        "n_grid": n_grid,
        "n_tets": len(T),
        "n_nodes": len(X),
        "nu": nu,
        "K_over_mu": fvf.K_KPA / fvf.MU_KPA,
        "mini_converged": bool(fel["converged"]),
        "mini_cutbacks": fel["cutbacks"],
        "fem_converged": bool(o_new["converged"]),
        "paddle_force_N": {"fem": f_fem, "mini": f_mini, "rel_diff": f_fem / f_mini - 1},
        "fem_solve_s": {
            "old": t_old,
            "new": t_new,
            "ratio": t_new / t_old,
            "old_all": runs["old"],
            "new_all": runs["new"],
        },
        "recovery_s": recovery_s,
        "n_boundary_nodes": int(bnd.sum()),
        "contact": contact,
        "mini_wall_s": fel["wall_s"],
        "solution_bit_identical": identical,
        "identity": identity,
        "fields": fields,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1536, 5184, 8232])
    ap.add_argument("--nus", type=float, nargs="+", default=[0.49, 0.499, 0.4999])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cores", type=int, default=2)  # read by fem_vs_felupe on import
    ap.add_argument("--linear", default="auto", help="fem's linear solver (solve(linear=))")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    global LINEAR
    LINEAR = a.linear
    t0 = time.perf_counter()
    rec = record_header(
        argv, script=__file__ if argv is not None else None, packages=("felupe", "pypardiso")
    )
    rec.update(
        problem="fem_vs_felupe breast (half-ellipsoid 60x80x50 mm to 50 %), E = 5 kPa",
        recovery=f'fem.recovery.recover_pressure (method="{METHOD}", passes={PASSES})',
        old_recovery='fem.recovery.recover_pressure (method="consistent", passes=1)',
        cases=[],
        partial=True,
    )
    for size in a.sizes:
        for nu in a.nus:
            c = case(fvf.grid_n("breast", size), nu, a.steps, a.tol, a.repeats)
            rec["cases"].append(c)
            print(json.dumps(_brief(c)), flush=True)
            if a.out:
                Path(a.out).write_text(json.dumps(rec, indent=1))
    rec["partial"] = False
    rec["total_wall_s"] = time.perf_counter() - t0
    if a.out:
        Path(a.out).write_text(json.dumps(rec, indent=1))
    print(json.dumps({"table": [_brief(c) for c in rec["cases"]]}, indent=1))
    return 0


def _brief(c: dict) -> dict:
    f = c["fields"]
    pad = c["contact"][1]
    return {
        "n_tets": c["n_tets"],
        "nu": c["nu"],
        "corr_mini": {k: round(f[k]["corr_mini"], 3) for k in f if k != "mini"},
        "neighbour_corr": {k: round(f[k]["neighbour_corr"], 3) for k in f},
        "std_ratio": {k: round(f[k]["std_ratio"], 3) for k in f if k != "mini"},
        "p01_p99_ratio": {
            k: [round(f[k]["p01_ratio"], 3), round(f[k]["p99_ratio"], 3)] for k in f if k != "mini"
        },
        "force_rel_diff": round(c["paddle_force_N"]["rel_diff"], 5),
        "paddle_contact_rel_diff": {
            "quintiles": [round(v, 3) for v in pad["rel_diff"]["quintiles"]],
            "robust_peak": round(pad["rel_diff"]["robust_peak"], 3),
            "max": round(pad["rel_diff"]["max"], 3),
        },
        "solve_ratio_new_old": round(c["fem_solve_s"]["ratio"], 3),
        "bit_identical": c["solution_bit_identical"],
    }


if __name__ == "__main__":
    raise SystemExit(main())
