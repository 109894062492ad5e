"""Morph benchmark: speed and memory of one morph, accuracy over a grid, diversity of shapes.

Default (speed): one morph of the shipped library (600 mL, 20 % glandular, seed 0, 1 mm
voxels) in a fresh single-threaded process, with and without surfaces, against the peer in
the same run: phantomgen.subject.synth's procedural subject of the same size and density (0.5 mm
labels, what ``phantomgen run`` used before; VICTRE's procedural generator is the field's
equivalent and takes far longer).  Targets (issue): <= 20 s, <= 4 GB.

    python benchmarks/morph.py --out benchmarks/results/morph.json
    python benchmarks/morph.py --grid --out benchmarks/results/morph_grid.json
    python benchmarks/morph.py --diversity --out benchmarks/results/morph_diversity.json

``--grid``: volumes 200-2000 mL x glandular fractions 5-60 % x seeds, each with surfaces;
reports volume and glandular-fraction errors (label volume and surfaces), surface validity
and the warp's minimum Jacobian.  ``--diversity``: one volume and density at several shape
coordinates; Hausdorff distances between the outer surfaces, and beta / FD of each one's
simulated DM (simple compression to 50 mm, Siemens preset, default AEC).

Each record starts with the command line, a UTC timestamp and the environment
(``benchmarks/_env.py``); every mode runs all of its cases (``"excluded"`` is empty: a morph
that fails stops the run, a surface set that fails validation stays in the grid's rows
with ``"valid"`` its error).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
from _env import record_header  # noqa: E402

from phantomgen.core.atomic import atomic_write_json  # noqa: E402


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _child(kind: str, surfaces: bool) -> dict:
    t0 = time.perf_counter()
    if kind == "morph":
        from templates import MorphRequest, morph

        ph = morph(MorphRequest(600.0, 0.20, seed=0), surfaces=surfaces)
        m = ph.provenance["measured"]
        out = {
            "volume_ml": m.get("volume_ml", m["voxel_volume_ml"]),
            "glandular_fraction": m["glandular_fraction"],
            "templates": [t["name"] for t in ph.provenance["templates"]],
        }
    else:
        from phantomgen.core.phantom import glandular_fraction
        from phantomgen.subject.surfaces import surfaces_from_labels
        from phantomgen.subject.synth import SubjectParams, synthesize

        vol = synthesize(SubjectParams(volume_ml=600.0, glandular_fraction=0.20), 0.5, 0)
        if surfaces:
            surfaces_from_labels(vol)
        out = {"glandular_fraction": glandular_fraction(vol.labels)}
    return {"seconds": time.perf_counter() - t0, "peak_rss_gb": _peak_gb(), **out}


def _run_child(kind: str, surfaces: bool) -> dict:
    cmd = [sys.executable, __file__, "--child", kind] + (["--surfaces"] if surfaces else [])
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def speed() -> dict:
    rows = {}
    for kind in ("morph", "synth"):
        for surfaces in (False, True):
            rows[f"{kind}{'_with_surfaces' if surfaces else '_labels_only'}"] = _run_child(
                kind, surfaces
            )
            print(json.dumps({kind: rows[list(rows)[-1]]}), file=sys.stderr, flush=True)
    m = rows["morph_with_surfaces"]
    return {
        "rows": rows,
        "targets": {
            "morph_s": 20.0,
            "peak_gb": 4.0,
            "met_labels_only": rows["morph_labels_only"]["seconds"] <= 20.0,
            "met_with_surfaces": m["seconds"] <= 20.0 and m["peak_rss_gb"] <= 4.0,
        },
        "speedup_vs_synth_with_surfaces": rows["synth_with_surfaces"]["seconds"] / m["seconds"],
    }


def grid(volumes, densities, seeds) -> dict:
    from phantomgen.core.meshcheck import validate_phantom
    from phantomgen.core.phantom import glandular_fraction
    from templates import MorphRequest, load_library, morph

    lib = load_library()
    rows = []
    for vol in volumes:
        for gf in densities:
            for seed in seeds:
                t0 = time.perf_counter()
                ph = morph(MorphRequest(vol, gf, seed=seed), lib)
                sec = time.perf_counter() - t0
                try:
                    validate_phantom(ph)
                    valid = True
                except ValueError as exc:
                    valid = str(exc)
                vols = {s.name: s.volume_mm3 for s in ph.surfaces}
                gf_surf = (
                    0.25 * vols.get("fgt25", 0.0)
                    + 0.5 * vols.get("fgt75", 0.0)
                    + 0.25 * vols.get("fgt100", 0.0)
                ) / vols["breast"]
                row = {
                    "volume_ml": vol,
                    "glandular_fraction": gf,
                    "seed": seed,
                    "shape_coords": ph.provenance["shape_coords"],
                    "templates": [t["name"] for t in ph.provenance["templates"]],
                    "volume_error": vols["breast"] / 1e3 / vol - 1.0,
                    "gf_labels_error_pp": 100 * (glandular_fraction(ph.label_volume.labels) - gf),
                    "gf_surfaces_error_pp": 100 * (gf_surf - gf),
                    "valid": valid,
                    "min_jacobian": min(t["min_jacobian"] for t in ph.provenance["templates"]),
                    "faces": sum(len(s.faces) for s in ph.surfaces),
                    "seconds": sec,
                }
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    return {
        "rows": rows,
        "max_abs_volume_error": max(abs(r["volume_error"]) for r in rows),
        "max_abs_gf_labels_error_pp": max(abs(r["gf_labels_error_pp"]) for r in rows),
        "max_abs_gf_surfaces_error_pp": max(abs(r["gf_surfaces_error_pp"]) for r in rows),
        "all_valid": all(r["valid"] is True for r in rows),
        "min_jacobian": min(r["min_jacobian"] for r in rows),
    }


def diversity(shapes, volume=600.0, gf=0.2) -> dict:
    import trimesh

    from phantomgen.analysis.realism import analyze
    from phantomgen.compress.simple import compress_simple
    from phantomgen.xray.imaging import ExposureSettings, simulate
    from phantomgen.xray.systems import PRESETS
    from templates import MorphRequest, load_library, morph

    lib = load_library()
    system = PRESETS["siemens-mammomat-inspiration"]
    outer, rows = [], []
    for c in shapes:
        ph = morph(MorphRequest(volume, gf, shape=tuple(c), seed=0), lib)
        comp, _ = compress_simple(ph, 50.0, "cc")
        views, rec = simulate(comp, system, "dm", ExposureSettings(seed=0))
        v = views[0]
        res = analyze(v.presentation.astype(float), v.view.pixel_mm[0], v.path_breast_mm > 0)
        outer.append(trimesh.Trimesh(ph.outer.vertices, ph.outer.faces, process=False))
        rows.append(
            {
                "shape_coords": list(c),
                "templates": [t["name"] for t in ph.provenance["templates"]],
                "volume_ml": ph.outer.volume_mm3 / 1e3,
                "nipple_distance_mm": float(ph.outer.vertices[:, 0].max()),
                "beta": res.beta,
                "beta_std": res.beta_std,
                "fd": res.fd,
                "mgd_mgy": rec.get("mean_glandular_dose_mgy"),
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    n = len(outer)
    hd = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            _, dij, _ = trimesh.proximity.closest_point(outer[j], outer[i].vertices)
            _, dji, _ = trimesh.proximity.closest_point(outer[i], outer[j].vertices)
            hd[i, j] = hd[j, i] = max(dij.max(), dji.max())
    return {
        "volume_ml": volume,
        "glandular_fraction": gf,
        "rows": rows,
        "hausdorff_mm": hd.tolist(),
        "realistic_beta_window": [3.17 - 0.46, 3.17 + 0.46],
        "all_beta_in_window": all(2.71 <= r["beta"] <= 3.63 for r in rows),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", choices=["morph", "synth"], help=argparse.SUPPRESS)
    ap.add_argument("--surfaces", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--grid", action="store_true")
    ap.add_argument("--diversity", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(_child(args.child, args.surfaces)))
        return 0
    header = record_header(argv, script=__file__)
    if args.grid:
        doc = grid((200.0, 700.0, 2000.0), (0.05, 0.25, 0.6), (0, 1))
    elif args.diversity:
        doc = diversity(((0.0, 0.0), (1.5, 0.0), (-1.5, 0.0), (0.0, 1.5), (0.0, -1.5)))
    else:
        doc = speed()
    doc = {
        "benchmark": "morph",
        **header,
        "mode": "grid" if args.grid else "diversity" if args.diversity else "speed",
        "excluded": [],  # every mode runs all its cases (see the module docstring)
        **doc,
    }
    print(json.dumps(doc, indent=1))
    if args.out:
        atomic_write_json(args.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
