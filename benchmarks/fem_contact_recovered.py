"""Exploration: contact pressures from reactions recomputed with the recovered pressure.

Usage::

    python benchmarks/fem_contact_recovered.py [--cases 6:0.4999 7:0.499 ...]
        [--out benchmarks/results/fem_contact_recovered.json]

fem's contact pressure is a node's plate reaction over its tributary area; the reaction is
the internal force B^T σ at the node, with the pressure the equilibrium used (the element
mean p̄ of the raw nodal-J̄ pressure).  At ν ≥ 0.499 fem's robust peak exceeds felupe-MINI's
by 11–19 % on 5–8 k tets and agrees at ν = 0.49 (benchmarks/fem_pressure.py): it grows
with ν, so the question is whether the pressure mode that the recovery removes drives it.
Here the reactions are recomputed with the recovered element pressure p_r
(``Result.pressure_kpa``): f_a + Σ_e (p_r,e − p̄_e) v_e ∇N_a (current volume and
gradients), then scaled per plate so that their normal sum is the equilibrium plate force,
and summarised like the benchmark does.  MINI's summaries are read from
benchmarks/results/fem_pressure.json (same problem, mesh and ν), so felupe is not rerun.

It brings the paddle's robust peak within 0.4–2.7 % of MINI's and takes the support
plate's 10–14 % below it, also at ν = 0.49; ``benchmarks/fem_contact_convergence.py``
then showed that MINI's support peak is the one that does not converge (the problem is
mirror symmetric), and fem adopted the rule as ``Result.contact_forces`` (docs/fem.md).
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import fem_pressure as fp  # sets the thread counts first (through fem_vs_felupe)
import fem_vs_felupe as fvf
import numpy as np
from _env import record_header

import fem
from fem.element import reference_gradients
from phantomgen.compress.fe import contact_pressure_summary, nodal_contact_pressures

RESULTS = Path(__file__).resolve().parent / "results" / "fem_pressure.json"


def recovered_reactions(X, T, result) -> np.ndarray:
    """(n, 3) N: the reactions with the recovered element pressure in place of p̄."""
    x = X + np.asarray(result.displacement)
    grad, v = reference_gradients(x, T)  # current gradients and volumes
    dp = np.asarray(result.pressure_kpa) - np.asarray(result.pressure_raw_kpa)
    df = (dp * v)[:, None, None] * grad  # (m, 4, 3) mN
    dfn = np.stack([np.bincount(T.ravel(), df[:, :, k].ravel(), len(X)) for k in range(3)], 1)
    return np.asarray(result.reactions) + dfn / fvf.MN_PER_N


def one(n_grid: int, nu: float, ref: dict) -> dict:
    fp._set_nu(nu)
    X, T = fvf.build_mesh("breast", n_grid)
    _, r = fp.run_fem(X, T, 10, 1e-8, old=False)
    x = X + np.asarray(r.displacement)
    faces = np.asarray(fem.TetMesh(X, T).boundary_faces)
    r0, r1 = np.asarray(r.reactions), recovered_reactions(X, T, r)
    out = {"n_grid": n_grid, "n_tets": len(T), "nu": nu, "plates": []}
    for i, c in enumerate(ref["contact"]):
        act = np.asarray(r.contact_nodes)[i]
        pf = np.asarray(r.plane_forces)[i]
        nrm = -pf / np.linalg.norm(pf)  # along the reaction on the body: compressive > 0
        if (r0[act] @ nrm).sum() < 0:
            nrm = -nrm
        scale = float((r0[act] @ nrm).sum() / (r1[act] @ nrm).sum())
        row = {"plate": c["plate"], "recovered_force_ratio": 1.0 / scale, "mini": c["mini"]}
        for tag, R in (("equilibrium", r0), ("recovered", r1 * scale)):
            s = contact_pressure_summary(*nodal_contact_pressures(x, faces, R, act, nrm))
            row[tag] = s
            row[f"{tag}_rel_diff"] = {
                "quintiles": [
                    float(a / b - 1)
                    for a, b in zip(s["quintiles_kpa"], c["mini"]["quintiles_kpa"], strict=True)
                ],
                "robust_peak": float(s["robust_peak_kpa"] / c["mini"]["robust_peak_kpa"] - 1),
            }
        out["plates"].append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", nargs="*", default=["4:0.4999", "6:0.49", "7:0.499", "7:0.4999"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    header = record_header(argv, script=__file__)
    cases = json.loads(RESULTS.read_text())["cases"]
    doc = {"benchmark": "fem_contact_recovered", **header, "rows": []}
    for spec in args.cases:
        g, nu = spec.split(":")
        ref = next(c for c in cases if c["n_grid"] == int(g) and c["nu"] == float(nu))
        doc["rows"].append(one(int(g), float(nu), ref))
        brief = [
            (
                p["plate"],
                round(p["equilibrium_rel_diff"]["robust_peak"], 3),
                round(p["recovered_rel_diff"]["robust_peak"], 3),
            )
            for p in doc["rows"][-1]["plates"]
        ]
        print(spec, brief, flush=True)
    text = json.dumps(doc, indent=1, default=float)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
