"""Chest-wall detection on real tet meshes: the default synthetic breast at several mesh sizes.

The default synthetic subject (``phantomgen.subject.synth``: ``default_subject_params()``,
600 mL, 20 % glandular, texture seed ``DEFAULT_SEED``, at 1 mm voxels as in the compression
grid) is compressed CC to a 50 mm plate separation by the FE model (``compress_fe``) on
TetGen meshes of about 5, 10, 20 and 40 k tets (tracker issue 16, item 3).  With the former
surface coarsening (shortest-edge collapse) the mesher left chest-wall nodes off the plane
x = 0 (0.18 mm behind it at 20 k), which the former fixed tolerance (2 % of the median edge)
rejected, and cut the wall rim, so the carrying check refused the 5-20 k meshes for the wall
pull; ``snap_chest_wall`` and the rim-keeping remeshing (``compress.tetmesh``) fix both.

Per size: the tets, whether the former check (:func:`phantomgen.compress.fe.chest_wall_nodes`
with 2 % of the median edge) accepts the unsnapped mesh, the snapped nodes and the largest
snap distance, whether the compression succeeded, the paddle force, the contact pressures
(mean; the tributary-area quintiles, robust peak and max; and ``former_peak``, the solver's
``contact_pressure_kpa`` max, which divided rim forces by fully-in-contact faces only until
fem's ``contact_forces``: since then it uses the same tributary areas and equals the max) and
the wall time.  A size whose FE solve converged but whose carried surfaces a check refused
(``FECheckError``: on the coarser meshes the wall pull, docs/compression.md "Checks that can
fail") is rerun with ``max_wall_pull_mm`` relaxed (``--relaxed-wall-pull``, default 9.9 mm,
past the default 5 mm) under ``"relaxed"``: the limit changes no FE result, so its force and
contact pressures are the refused run's.  The record is rewritten after every size, so an
interrupted run keeps what finished.

    python benchmarks/chest_wall_meshes.py --out benchmarks/results/chest_wall_meshes.json
    python benchmarks/chest_wall_meshes.py --mesher ftetwild --sizes 20000 --out ...
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _env import record_header

from phantomgen.core.atomic import atomic_write_json


def _former_check(tet) -> dict:
    """Would the former chest-wall check (2 % of the median edge) accept this mesh?"""
    import fem
    from phantomgen.compress.fe import chest_wall_nodes
    from phantomgen.compress.simple import CompressionError

    mesh = fem.TetMesh(tet.nodes, tet.tets, np.zeros(len(tet.tets), np.int64))
    tol = 0.02 * float(np.median(mesh.edge_length))
    out = {"tol_mm": tol, "min_x_mm": float(tet.nodes[:, 0].min())}
    try:
        out["wall_nodes"] = int(len(chest_wall_nodes(np.asarray(tet.nodes), tol)))
        out["accepted"] = True
    except CompressionError as exc:
        out["accepted"] = False
        out["error"] = str(exc)
    return out


def one(ph, mesher: str, target: int, thickness_mm: float, **options) -> dict:
    from phantomgen.compress.fe import FEOptions, compress_fe, snap_chest_wall
    from phantomgen.compress.simple import CompressionError
    from phantomgen.compress.tetmesh import TetMeshError, tetrahedralize

    row: dict = {"mesher": mesher, "target_tets": target, "options": options}
    try:
        tet = tetrahedralize(ph.outer.vertices, ph.outer.faces, method=mesher, target_tets=target)
    except TetMeshError as exc:
        row.update(ok=False, error=f"mesher: {exc}"[:500])
        return row
    row["former_check"] = _former_check(tet)
    try:  # the snap on this mesh (compress_fe meshes the same surface the same way)
        row["chest_wall_snap"] = snap_chest_wall(tet.nodes, tet.tets)[2]
    except CompressionError as exc:
        row["chest_wall_snap"] = {"error": str(exc)}
    steps = []  # the solver's load steps, for the force of a run that a later check refuses

    def progress(stage, info):
        if stage == "solve" and info.get("status") == "converged":
            steps.append({"load": info.get("load"), "plane_forces": info.get("plane_forces")})

    t0 = time.perf_counter()
    try:
        res = compress_fe(
            ph,
            FEOptions(thickness_mm=thickness_mm, mesher=mesher, target_tets=target, **options),
            progress=progress,
        )
    except CompressionError as exc:
        last = steps[-1] if steps else {}
        forces = last.get("plane_forces")
        row.update(
            ok=False,
            error_type=type(exc).__name__,
            error=str(exc)[:500],
            solve_load_reached=last.get("load"),
            plate_force_N=float(forces[1]) if forces is not None else None,
            wall_s=time.perf_counter() - t0,
        )
        return row
    r = res.record
    old = np.asarray(res.result.contact_pressure_kpa)
    row.update(
        ok=True,
        n_tets=r["mesh"]["n_tets"],
        n_nodes=r["mesh"]["n_nodes"],
        chest_wall_snap=r["mesh"]["chest_wall_snap"],
        checks={k: r["checks"].get(k) for k in ("wall_pull_mm", "chest_wall_drift_mm")},
        thickness_reached_mm=r["thickness_reached_mm"],
        plate_separation_mm=r["plate_separation_mm"],
        plate_force_N=r["plate_force_N"],
        contact_area_mm2=r["contact_area_mm2"]["paddle"],
        mean_contact_pressure_kpa=r["mean_contact_pressure_kpa"],
        peak_contact_pressure_kpa=r["peak_contact_pressure_kpa"],
        max_contact_pressure_kpa=r["max_contact_pressure_kpa"],
        pressure_quintiles_kpa=r["contact_pressure_kpa"]["paddle"]["quintiles_kpa"],
        former_peak_contact_pressure_kpa=float(old[1].max()) if old.size else 0.0,
        min_J=r["min_J"],
        inverted_elements=r["inverted_elements"],
        checks_passed=True,  # compress_fe raises FECheckError otherwise
        wall_s=time.perf_counter() - t0,
        timings={k: v for k, v in r["timings"].items() if k != "newton_steps_s"},
    )
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="5000,10000,20000,40000", help="target tet counts")
    ap.add_argument("--mesher", default="tetgen", choices=["tetgen", "ftetwild"])
    ap.add_argument("--thickness", type=float, default=50.0, help="plate separation, mm")
    ap.add_argument("--voxel", type=float, default=1.0, help="subject voxel size, mm")
    ap.add_argument(
        "--relaxed-wall-pull",
        type=float,
        default=9.9,
        help="rerun a size refused by a carrying check with this max_wall_pull_mm (0: no rerun)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    header = record_header(argv, script=__file__)
    from phantomgen.subject.synth import DEFAULT_SEED, default_subject_params, synthesize_phantom

    t0 = time.perf_counter()
    params = default_subject_params()
    ph = synthesize_phantom(params, voxel_mm=args.voxel, seed=DEFAULT_SEED)
    synth_s = time.perf_counter() - t0
    doc = {
        "benchmark": "chest_wall_meshes",
        **header,
        "subject": {
            "kind": "synthetic default",
            "volume_ml": params.volume_ml,
            "glandular_fraction": params.glandular_fraction,
            "seed": DEFAULT_SEED,
            "voxel_mm": args.voxel,
            "uncompressed_thickness_mm": float(np.ptp(ph.outer.vertices[:, 2])),
            "synth_s": synth_s,
        },
        "view": "cc",
        "plate_separation_mm": args.thickness,
        "mesher": args.mesher,
        "rows": [],
    }
    for n in (int(s) for s in args.sizes.split(",")):
        row = one(ph, args.mesher, n, args.thickness)
        if row.get("error_type") == "FECheckError" and args.relaxed_wall_pull:
            # the FE solve converged and a carrying check refused the surfaces: the same
            # compression with that limit relaxed, for its contact pressures
            row["relaxed"] = one(
                ph, args.mesher, n, args.thickness, max_wall_pull_mm=args.relaxed_wall_pull
            )
        doc["rows"].append(row)
        doc["total_wall_s"] = time.perf_counter() - t0
        text = json.dumps(doc, indent=1, default=float)
        if args.out:
            atomic_write_json(args.out, json.loads(text))
        print(json.dumps(doc["rows"][-1], default=float), flush=True)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
