"""Compression benchmark: the FE model end to end, a grid of breasts, and the model comparison.

Default (speed): the default breast (``phantomgen run``'s subject: the shipped templates morphed
to 600 mL, 20 % glandular, seed 0) compressed CC to 50 % of its thickness by the FE model, end
to end — tetrahedralization, tissue assignment, FE solve, carrying and checking the five
surfaces — in a fresh process on the machine's cores, timed per stage, with the peak memory.
In the same run the seed's simple model compresses the same breast (the baseline; VICTRE's
FEBio compression, the field's FE peer, takes tens of minutes to hours per breast and is not
installable here).  Targets (issue): <= 90 s on 2 cores, <= 6 GB.

    python benchmarks/compression.py --out benchmarks/results/compression.json
    python benchmarks/compression.py --grid --out benchmarks/results/compression_grid_synth.json
    python benchmarks/compression.py --grid --source default \
        --out benchmarks/results/compression_grid_default.json
    python benchmarks/compression.py --compare --out benchmarks/results/compression_compare.json

``--grid``: synthetic subjects 200–2000 mL (``phantomgen.subject.synth``, 1 mm), each CC to
50 %, CC to
the VICTRE thickness of its density class that it can reach (60/55/45/35 mm), and MLO to 50 %;
per run the thickness reached, force, pressure, volume change, min J, inverted elements,
surface validity and time.  ``--compare``: FE against the simple model on three breasts
(the default and two morphs of other sizes and densities), the tables of docs/compression.md.

Each record starts with the command line, a UTC timestamp and the environment
(``benchmarks/_env.py``); ``"excluded"`` lists the grid's cases left out of its summary, with
the reason (a subject that could not be built, a VICTRE thickness the breast does not exceed,
a failed FE compression, ``--subjects`` under ``--source default``); empty otherwise.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
from _env import record_header

from phantomgen.core.atomic import atomic_write_json

VICTRE = [(0.05, 60.0), (0.15, 55.0), (0.34, 45.0), (0.60, 35.0)]  # (gland fraction, mm)


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _default_breast():
    from templates import DEFAULT_REQUEST, morph

    return morph(DEFAULT_REQUEST)


def _summary(r: dict) -> dict:
    keys = (
        "thickness_reached_mm",
        "plate_separation_mm",
        "uncompressed_thickness_mm",
        "plate_force_N",
        "mean_contact_pressure_kpa",
        "peak_contact_pressure_kpa",
        "contact_area_mm2",
        "mesh_volume_change",
        "max_abs_relative_volume_change",
        "min_J",
        "inverted_elements",
        "max_principal_stretch",
        "newton_iterations",
        "timings",
    )
    out = {k: r[k] for k in keys}
    out["n_tets"] = r["mesh"]["n_tets"]
    out["min_dihedral_deg"] = r["mesh"]["quality"]["min_dihedral_deg"]
    out["carry"] = r["carry"]
    out["checks"] = r.get("checks")  # measured before the squeeze, with their limits
    return out


def _child() -> dict:
    """One end-to-end FE compression of the default breast (timed from the phantom)."""
    from phantomgen.compress.fe import FEOptions, compress_fe
    from phantomgen.compress.simple import compress_simple
    from phantomgen.core.meshcheck import validate_phantom

    ph = _default_breast()
    h = float(np.ptp(ph.outer.vertices[:, 2]))
    t0 = time.perf_counter()
    res = compress_fe(ph, FEOptions(thickness_mm=0.5 * h))
    fe_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    validate_phantom(res.phantom)
    validate_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compress_simple(ph, 0.5 * h, "cc")
    simple_s = time.perf_counter() - t0
    return {
        "fe_end_to_end_s": fe_s,
        "validate_phantom_s": validate_s,
        "simple_model_s": simple_s,
        "peak_rss_gb": _peak_gb(),
        "record": _summary(res.record),
    }


def speed() -> dict:
    p = subprocess.run(
        [sys.executable, __file__, "--child"], capture_output=True, text=True, check=True
    )
    r = json.loads(p.stdout.strip().splitlines()[-1])
    r["targets"] = {
        "end_to_end_s": 90.0,
        "peak_gb": 6.0,
        "met": bool(r["fe_end_to_end_s"] <= 90.0 and r["peak_rss_gb"] <= 6.0),
    }
    return r


def _one(ph, options) -> dict:
    from phantomgen.compress.fe import compress_fe
    from phantomgen.compress.simple import CompressionError
    from phantomgen.core.meshcheck import validate_phantom
    from phantomgen.core.phantom import PhantomFormatError

    t0 = time.perf_counter()
    try:
        res = compress_fe(ph, options)
    except CompressionError as exc:
        return {"error": str(exc), "wall_s": time.perf_counter() - t0}
    out = _summary(res.record)
    try:
        validate_phantom(res.phantom)
        out["surfaces_valid"] = True
    except PhantomFormatError as exc:
        out["surfaces_valid"] = False
        out["validation_error"] = str(exc)[:500]
    out["wall_s"] = time.perf_counter() - t0
    return out


def grid(subjects, source: str = "synth", seed: int = 1, surface_edge_mm=None) -> dict:
    from phantomgen.compress.fe import FEOptions
    from phantomgen.subject.synth import SubjectParams, synthesize_phantom
    from templates import DEFAULT_REQUEST, MorphRequest, morph

    excluded = []
    if source == "default":  # phantomgen run's subject
        default = (DEFAULT_REQUEST.volume_ml, DEFAULT_REQUEST.glandular_fraction)
        excluded += [
            {"case": f"{v:g} mL / {g:.0%}", "reason": "--source default ignores --subjects"}
            for v, g in subjects
            if (v, g) != default
        ]
        subjects = [default]
    rows = []
    axis_mlo = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5)])
    for vol, gf in subjects:
        subject = f"{vol:g} mL / {gf:.0%}"
        g_class, t_victre = min(VICTRE, key=lambda c: abs(c[0] - gf))
        try:
            if source == "default":
                ph = morph(DEFAULT_REQUEST)
            elif source == "morph":
                ph = morph(MorphRequest(vol, gf, seed=seed))
            else:
                p = SubjectParams.draw(seed, volume_ml=vol, glandular_fraction=gf)
                ph = synthesize_phantom(p, voxel_mm=1.0, seed=seed)
        except ValueError as exc:  # the subject itself could not be built
            rows.append(
                {"volume_ml": vol, "glandular_fraction": gf, "error": f"synth: {exc}"[:400]}
            )
            excluded.append(
                {"case": subject, "reason": f"subject not built ({source}): {exc}"[:400]}
            )
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
            continue
        h_cc = float(np.ptp(ph.outer.vertices[:, 2]))
        h_mlo = float(np.ptp(ph.outer.vertices @ axis_mlo))
        cases = [("cc", 0.5 * h_cc, "50 %"), ("mlo", 0.5 * h_mlo, "50 %")]
        if t_victre < h_cc:
            cases.insert(1, ("cc", t_victre, f"VICTRE {g_class:.0%} class"))
        else:
            excluded.append(
                {
                    "case": f"{subject} cc VICTRE {g_class:.0%} class",
                    "reason": f"VICTRE thickness {t_victre:g} mm not below the uncompressed"
                    f" {h_cc:.1f} mm",
                }
            )
        for view, t, label in cases:
            r = _one(ph, FEOptions(thickness_mm=t, view=view, surface_edge_mm=surface_edge_mm))
            r.update(
                volume_ml=vol,
                glandular_fraction=gf,
                view=view,
                case=label,
                target_thickness_mm=t,
                uncompressed_mm=h_cc if view == "cc" else h_mlo,
            )
            rows.append(r)
            brief = (
                "volume_ml",
                "view",
                "case",
                "target_thickness_mm",
                "thickness_reached_mm",
                "plate_force_N",
                "mesh_volume_change",
                "inverted_elements",
                "surfaces_valid",
                "wall_s",
                "error",
            )
            print(json.dumps({k: r.get(k) for k in brief}), file=sys.stderr, flush=True)
            if "error" in r:
                excluded.append(
                    {
                        "case": f"{subject} {view} {label}",
                        "reason": f"FE compression failed: {r['error']}"[:400],
                    }
                )
    ok = [r for r in rows if "error" not in r]
    return {
        "rows": rows,
        "excluded": excluded,  # left out of the maxima and all_valid below
        "all_converged": len(ok) == len(rows),
        "max_thickness_error_mm": max(
            abs(r["thickness_reached_mm"] - r["target_thickness_mm"]) for r in ok
        )
        if ok
        else None,
        "max_abs_volume_change": max(abs(r["mesh_volume_change"]) for r in ok) if ok else None,
        "all_valid": all(r.get("surfaces_valid") for r in ok),
    }


def compare() -> dict:
    from phantomgen.compress.fe import FEOptions
    from phantomgen.pipeline.compare import compare_models
    from templates import MorphRequest, morph

    breasts = [
        ("default 600 mL / 20 %", MorphRequest(600.0, 0.20, seed=0)),
        ("300 mL / 35 %", MorphRequest(300.0, 0.35, seed=1)),
        ("1200 mL / 10 %", MorphRequest(1200.0, 0.10, seed=2)),
    ]
    rows = []
    for name, req in breasts:
        ph = morph(req)
        h = float(np.ptp(ph.outer.vertices[:, 2]))
        t0 = time.perf_counter()
        table, *_ = compare_models(ph, FEOptions(thickness_mm=0.5 * h))
        table["breast"] = name
        table["wall_s"] = time.perf_counter() - t0
        rows.append(table)
        print(name, f"{table['wall_s']:.0f} s", file=sys.stderr, flush=True)
    return {"rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--grid", action="store_true")
    ap.add_argument("--compare", action="store_true")
    ap.add_argument(
        "--subjects",
        default="200:0.35,700:0.20,2000:0.08",
        help="volume_mL:glandular_fraction pairs of the grid (denser breasts are smaller)",
    )
    ap.add_argument(
        "--source",
        choices=["synth", "morph", "default"],
        default="synth",
        help="grid subjects: phantomgen.subject.synth at 1 mm, morphs of the shipped templates, or "
        "the default breast (phantomgen run's subject; --subjects ignored)",
    )
    ap.add_argument(
        "--seed",
        type=int,
        default=1,
        help="subject seed of the grid (synth and morph)",
    )
    ap.add_argument(
        "--surface-edge",
        type=float,
        default=None,
        help="grid: edge of the tet mesh's outer surface, mm (default: the interior edge)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(_child()))
        return 0
    header = record_header(argv, script=__file__)
    t0 = time.perf_counter()
    if args.grid:
        pairs = [tuple(float(x) for x in p.split(":")) for p in args.subjects.split(",")]
        result = grid(pairs, args.source, args.seed, args.surface_edge)
        result["surface_edge_mm"] = args.surface_edge
        result["source"] = args.source
        result["seed"] = args.seed
    elif args.compare:
        result = compare()
    else:
        result = speed()
    doc = {
        "benchmark": "compression",
        **header,
        "mode": "grid" if args.grid else "compare" if args.compare else "speed",
        "excluded": [],  # speed and compare run every case; grid() fills its own
        **result,
        "total_wall_s": time.perf_counter() - t0,
    }
    text = json.dumps(doc, indent=1, default=float)
    print(text)
    if args.out:
        atomic_write_json(args.out, json.loads(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
