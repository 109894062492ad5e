"""Benchmark: the contact-pressure robust peak of fem and felupe-MINI under mesh refinement.

Usage::

    python benchmarks/fem_contact_convergence.py [--cases 4:0.4999 6:0.4999 7:0.4999 9:0.4999]
        [--out benchmarks/results/fem_contact_convergence.json]

The ``breast`` problem of ``benchmarks/fem_vs_felupe.py`` is symmetric about z = 0: the
half-ellipsoid 60 × 80 × 50 mm is squeezed by a support plate from z = −50 and a paddle
from z = +50 moving 25 mm each, with a frictionless chest wall.  The continuum solution
therefore has the same contact pressure on both plates; the difference between the two
plates' robust peaks (area-weighted 99th percentile of the nodal contact pressure) on one
mesh is discretization error of that mesh (``half_ellipsoid_mesh`` is not mirror
symmetric in z).  Per case (``n_grid``: 24 n³ tets; ν) and per plate, the summaries of

* ``mini``: felupe's TetraMINI, penalty forces over tributary areas
  (``fem_pressure.run_mini``, as in ``benchmarks/fem_pressure.py``);
* ``equilibrium``: fem's ``Result.reactions`` over tributary areas (what
  ``compress_fe`` reports);
* ``recovered``: fem's reactions recomputed with the recovered element pressure
  (``fem_contact_recovered.recovered_reactions``, scaled to the plate force), and
  ``reported``: the same from fem's own ``Result.contact_forces`` (what ``compress_fe``
  reports since this benchmark; absent in rows run with an older fem),

and ``asymmetry`` = support / paddle − 1 of each robust peak.  The JSON is rewritten
after every case, so a long run can be read (and resumed with the remaining cases).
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

import fem_contact_recovered as fcr
import fem_pressure as fp  # sets the thread counts first (through fem_vs_felupe)
import fem_vs_felupe as fvf
import numpy as np
from _env import record_header

import fem
from phantomgen.compress.fe import contact_pressure_summary, nodal_contact_pressures


def one(n_grid: int, nu: float) -> dict:
    fp._set_nu(nu)
    X, T = fvf.build_mesh("breast", n_grid)
    t0 = time.perf_counter()
    fel, _, u_mini, f_mini = fp.run_mini(X, T, 10, 1e-8)
    t_mini = time.perf_counter() - t0
    _, r = fp.run_fem(X, T, 10, 1e-8, old=False)
    faces = np.asarray(fem.TetMesh(X, T).boundary_faces)
    x = X + np.asarray(r.displacement)
    r0, r1 = np.asarray(r.reactions), fcr.recovered_reactions(X, T, r)
    plates = fvf.problem_setup("breast", X)["plates"]
    out = {
        "n_grid": n_grid,
        "n_tets": len(T),
        "nu": nu,
        "mini_converged": bool(fel["converged"]),
        "mini_wall_s": t_mini,
        "paddle_force_N": {
            "fem": float(np.abs(np.asarray(r.plane_forces)).max()),
            "mini": float(abs(fel.get("paddle_force_N", [np.nan] * 3)[2])),
        },
        "plates": {},
    }
    for i, (name, _, nrm, _) in enumerate(plates):
        act = np.asarray(r.contact_nodes)[i]
        nrm = np.asarray(nrm, float)
        if (r0[act] @ nrm).sum() < 0:
            nrm = -nrm
        scale = float((r0[act] @ nrm).sum() / (r1[act] @ nrm).sum())
        act_m = np.linalg.norm(f_mini[i], axis=1) > 0
        nrm_m = nrm if (f_mini[i][act_m] @ nrm).sum() > 0 else -nrm
        out["plates"][name] = {
            "mini": contact_pressure_summary(
                *nodal_contact_pressures(X + u_mini, faces, f_mini[i], act_m, nrm_m)
            ),
            "equilibrium": contact_pressure_summary(
                *nodal_contact_pressures(x, faces, r0, act, nrm)
            ),
            "recovered": contact_pressure_summary(
                *nodal_contact_pressures(x, faces, r1 * scale, act, nrm)
            ),
        }
        if getattr(r, "contact_forces", None) is not None:  # fem's own (the same rule)
            cf = np.asarray(r.contact_forces)[i][:, None] * nrm
            out["plates"][name]["reported"] = contact_pressure_summary(
                *nodal_contact_pressures(x, faces, cf, act, nrm)
            )
    pl = out["plates"]
    out["asymmetry"] = {
        k: pl["support"][k]["robust_peak_kpa"] / pl["paddle"][k]["robust_peak_kpa"] - 1
        for k in ("mini", "equilibrium", "recovered")
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", nargs="*", default=["4:0.4999", "6:0.4999", "7:0.4999", "9:0.4999"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    doc = {
        "benchmark": "fem_contact_convergence",
        **record_header(argv, script=__file__),
        "rows": [],
    }
    for spec in args.cases:
        g, nu = spec.split(":")
        row = one(int(g), float(nu))
        doc["rows"].append(row)
        peaks = {
            p: {k: round(v["robust_peak_kpa"], 3) for k, v in d.items()}
            for p, d in row["plates"].items()
        }
        print(spec, row["n_tets"], peaks, flush=True)
        if args.out:
            Path(args.out).write_text(json.dumps(doc, indent=1, default=float))
    if not args.out:
        print(json.dumps(doc, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
