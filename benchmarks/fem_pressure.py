"""Benchmark: fem's recovered pressure against felupe's locking-free MINI element.

Usage::

    python benchmarks/fem_pressure.py [--sizes 1536 5184 8232] [--nus 0.49 0.499 0.4999]
                                      [--out benchmarks/results/fem_pressure.json]

The ``breast`` problem of ``benchmarks/fem_vs_felupe.py`` (half-ellipsoid 60 × 80 × 50 mm,
compressed to 50 % between two frictionless plates, chest wall on rollers, E = 5 kPa,
uncoupled neo-Hookean with K/2 (J − 1)²), solved with that benchmark's functions
(``build_mesh``, ``run_fem``, ``run_felupe`` with TetraMINI, multiplier 1e4, 10 steps,
tol 1e-8) at each mesh size × ν.  The fields compared live on the mesh vertices:

* ``mini``: felupe's P1 pressure field (``FieldsMixed`` field 1) at the vertices;
* ``raw``: fem's ``Result.pressure_nodal_raw_kpa`` (U'(J̄_a)/V_a, the field before the
  recovery);
* ``new``: fem's ``Result.pressure_nodal_kpa`` (``fem.recovery``: the consistent L2
  projection of the element pressure onto P1, ``fem.recovery.PASSES`` = 1 cycle); and,
  for the choice of the method, the variants ``lumped_1`` / ``lumped_2`` (one / two
  volume-weighted element→node passes) and ``consistent_2`` (two cycles element mean →
  projection).

Per field: ``corr_mini`` (Pearson correlation with MINI over the vertices),
``neighbour_corr`` (Pearson correlation of the two end values over all mesh edges, each
edge counted both ways), ``std`` (kPa), ``p01`` / ``p99`` (1st / 99th percentile, kPa),
each also as a ratio to MINI's (``range_ratio``: (p99 − p01) over MINI's).  Forces: the
paddle force of fem and MINI, and their relative difference.  Timing: fem's ``solve``
wall time with the recovery (``new``) and with it replaced by the raw field (``old``: the
code before it), same process, best of ``--repeats``; the displacements and plane
forces of both runs are compared bit for bit (``identity``; with threaded PARDISO two
runs of the *same* code can differ in the last bits too, so ``new_vs_new`` is recorded,
and ``--linear scipy`` (SuperLU) gives a reproducible solve).

Threads: 2 cores (set by ``fem_vs_felupe`` before numpy is imported).
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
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
from fem.recovery import PASSES, recover_pressure


def _set_nu(nu: float) -> None:
    fvf.NU = nu
    fvf.MU_KPA = fvf.E_KPA / (2 * (1 + nu))
    fvf.K_KPA = fvf.E_KPA / (3 * (1 - 2 * nu))


def _edges(T: np.ndarray) -> np.ndarray:
    pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    e = np.concatenate([np.sort(T[:, list(p)], axis=1) for p in pairs])
    return np.unique(e, axis=0)


def field_stats(p: np.ndarray, edges: np.ndarray, ref: np.ndarray | None) -> dict:
    a = np.concatenate([p[edges[:, 0]], p[edges[:, 1]]])
    b = np.concatenate([p[edges[:, 1]], p[edges[:, 0]]])
    out = {
        "neighbour_corr": float(np.corrcoef(a, b)[0, 1]),
        "std": float(p.std()),
        "p01": float(np.percentile(p, 1)),
        "p99": float(np.percentile(p, 99)),
        "mean": float(p.mean()),
    }
    if ref is not None:
        out["corr_mini"] = float(np.corrcoef(p, ref)[0, 1])
        out["std_ratio"] = out["std"] / float(ref.std())
        out["p01_ratio"] = out["p01"] / float(np.percentile(ref, 1))
        out["p99_ratio"] = out["p99"] / float(np.percentile(ref, 99))
        out["range_ratio"] = (out["p99"] - out["p01"]) / float(
            np.percentile(ref, 99) - np.percentile(ref, 1)
        )
    return out


def run_mini(X, T, steps, tol):
    """fvf.run_felupe (TetraMINI) plus its vertex pressure field."""
    import felupe as fe

    box = {}
    orig = fe.FieldsMixed

    def capture(*a, **k):
        box["field"] = orig(*a, **k)
        return box["field"]

    fe.FieldsMixed = capture
    try:
        out = fvf.run_felupe("breast", X, T, steps, tol, "mini", 1e4, True)
    finally:
        fe.FieldsMixed = orig
    p = np.asarray(box["field"][1].values).reshape(-1)[: len(X)]
    return out, p


LINEAR = "auto"  # fem's linear solver (--linear)


def run_fem(X, T, steps, tol, raw: bool):
    """fvf.run_fem plus its Result; ``raw`` replaces the recovery by the raw field."""
    box = {}
    orig_solve, orig_rec = fem.solve, fem.solver.recover_pressure

    def capture(*a, **k):
        k.setdefault("linear", LINEAR)
        box["result"] = orig_solve(*a, **k)
        return box["result"]

    def no_recovery(tets, V, n, p_nodal=None, p_elem=None, **_):
        return p_nodal, p_nodal[tets].mean(axis=1)

    fem.solve = capture
    if raw:
        fem.solver.recover_pressure = no_recovery
    try:
        out = fvf.run_fem("breast", X, T, steps, tol)
    finally:
        fem.solve, fem.solver.recover_pressure = orig_solve, orig_rec
    return out, box["result"]


def case(n_grid: int, nu: float, steps: int, tol: float, repeats: int) -> dict:
    _set_nu(nu)
    X, T = fvf.build_mesh("breast", n_grid)
    edges = _edges(T)
    fel, p_mini = run_mini(X, T, steps, tol)
    runs = {"old": [], "new": []}
    res = {"old": [], "new": []}
    for _ in range(repeats):
        for tag in ("old", "new"):
            o, r = run_fem(X, T, steps, tol, raw=tag == "old")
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
    raw = np.asarray(r_new.pressure_nodal_raw_kpa)
    fields = {
        "mini": field_stats(p_mini, edges, None),
        "raw": field_stats(raw, edges, p_mini),
        "new": field_stats(np.asarray(r_new.pressure_nodal_kpa), edges, p_mini),
    }
    for method, k in (("lumped", 1), ("lumped", 2), ("consistent", 2)):
        pk, _ = recover_pressure(T, V, len(X), p_nodal=raw, method=method, passes=k)
        fields[f"{method}_{k}"] = field_stats(pk, edges, p_mini)
    t = time.perf_counter()
    recover_pressure(T, V, len(X), p_nodal=raw)
    recovery_s = time.perf_counter() - t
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
        recovery=f'fem.recovery.recover_pressure (method="consistent", passes={PASSES})',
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
    return {
        "n_tets": c["n_tets"],
        "nu": c["nu"],
        "corr_mini": {k: round(f[k]["corr_mini"], 3) for k in f if k != "mini"},
        "neighbour_corr": {k: round(f[k]["neighbour_corr"], 3) for k in f},
        "std_ratio": {k: round(f[k]["std_ratio"], 3) for k in f if k != "mini"},
        "range_ratio": {k: round(f[k]["range_ratio"], 3) for k in f if k != "mini"},
        "p01_p99_kpa": {k: [round(f[k]["p01"], 2), round(f[k]["p99"], 2)] for k in f},
        "force_rel_diff": round(c["paddle_force_N"]["rel_diff"], 5),
        "solve_ratio_new_old": round(c["fem_solve_s"]["ratio"], 3),
        "bit_identical": c["solution_bit_identical"],
    }


if __name__ == "__main__":
    raise SystemExit(main())
