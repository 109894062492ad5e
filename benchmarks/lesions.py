"""Lesions: cost per lesion, carried lesions on a grid of breasts, truth boxes and SDNR.

    python benchmarks/lesions.py --out benchmarks/results/lesions.json [--sdnr-run DIR]

1. ``cost``: per lesion kind and size, the time to make the shape, its faces (and those of the
   carving shells of a spiculated mass), the time to insert it into the default breast (the
   600 mL / 20 % template morph: placement, carving, checks) and the extra DM path-length time.
2. ``grid``: six template morphs (400 / 600 / 900 mL × 10 / 30 % glandular, seeds 0-5), each
   with a spiculated:3, a circumscribed:5 and a cluster:8 inserted before an FE CC
   compression to 0.55 of the breast's height; per breast and lesion after compression: the
   surface valid (closed, manifold, outward, not self-intersecting), inside its parent, not
   crossing any other surface, and its DM and central-DBT box holding its path-length
   footprint.  The same for the simple model.
3. ``sdnr``: ``phantomgen run --mass MASS --calc cluster:8 --lesion-seed 1`` (``--sdnr-mass``,
   default spiculated:7) on the default breast (FE CC 50 mm, DM + DBT, AEC): each lesion's DM
   SDNR from ``images/truth.json`` (the lesion-present / -absent pair at the same exposure and
   noise seed), per speck for the cluster.

The peer, VICTRE's breastMass + voxel insertion after compression, is C++ and not installable
here; its published defaults are what the shapes start from (docs/lesions.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from _env import ROOT, record_header

sys.path.insert(0, str(ROOT))


def _default_breast():
    from templates import DEFAULT_REQUEST, morph

    return morph(DEFAULT_REQUEST)


def cost(phantom) -> list[dict]:
    import numpy as np

    from phantomgen.compress.simple import compress_simple
    from phantomgen.core.lesions import lesion_pair
    from phantomgen.subject.lesions import LesionSpec, _make_shape, insert_lesions
    from phantomgen.xray.imaging import imaging_frame, imaging_views, stacked_path_lengths
    from phantomgen.xray.systems import PRESETS

    system = PRESETS["siemens-mammomat-inspiration"]
    rows = []
    for kind, size in (
        ("spiculated", 3),
        ("spiculated", 5),
        ("spiculated", 7),
        ("circumscribed", 7),
        ("lobulated", 7),
        ("cluster", 8),
    ):
        spec = LesionSpec(kind, float(size))
        t0 = time.perf_counter()
        shape = _make_shape(spec, np.random.default_rng(0))
        t_shape = time.perf_counter() - t0
        t0 = time.perf_counter()
        union = insert_lesions(phantom, [spec], seed=0)
        t_insert = time.perf_counter() - t0
        rec = union.provenance["lesions"][0]
        present, absent, _ = lesion_pair(union)
        comp_p, _ = compress_simple(present, 50.0, "cc")
        placed, bounds = imaging_frame(comp_p)
        view = imaging_views(bounds, system, "dm")[0]
        from phantomgen.core.phantom import Surface, SurfacePhantom

        lesion = SurfacePhantom(
            tuple(
                Surface(s.name, s.vertices, s.faces, s.material, None)
                for s in placed.surfaces
                if s.name in rec["surfaces"]
            )
        )
        t0 = time.perf_counter()
        stacked_path_lengths(lesion, view)
        t_proj = time.perf_counter() - t0
        rows.append(
            {
                "lesion": f"{kind}:{size}",
                "shape_s": t_shape,
                "faces": rec["faces"],
                "shell_faces": int(sum(len(f) for sh in (shape.shells or ()) for _, f in sh)),
                "thinnest_mm": rec["thinnest_mm"],
                "extent_mm": 2 * rec["extent_mm"],
                "insert_s": t_insert,
                "carved": rec["carved"],
                "carved_faces": {
                    s.name: len(s.faces) for s in present.surfaces if s.name in rec["carved"]
                },
                "dm_lesion_projection_s": t_proj,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def _checks(present, records, views_of) -> list[dict]:
    import numpy as np

    from phantomgen.core.meshcheck import points_inside, surface_problems
    from phantomgen.subject.lesions import _crossing
    from phantomgen.xray.imaging import imaging_frame
    from phantomgen.xray.project import path_lengths
    from phantomgen.xray.truth import view_boxes

    placed, _ = imaging_frame(present)
    out = []
    boxes = {mode: view_boxes(placed, records, views) for mode, views in views_of.items()}
    for k, rec in enumerate(records):
        row = {"lesion": f"{rec['kind']}:{rec['size']:g}", "parent": rec["parent"]}
        valid, inside, crossing, held, crossed = True, True, 0, True, []
        for name in rec["surfaces"]:
            s = present.surface(name)
            valid &= surface_problems(s.vertices, s.faces) == []
            p = present.surface(s.parent)
            inside &= bool(points_inside(p.vertices, p.faces, s.vertices).all())
            for o in present.surfaces:
                if o.name != name and _crossing(s.vertices, s.faces, o):
                    crossing += 1
                    crossed.append(o.name)
        for mode, views in views_of.items():
            pick = [0] if mode == "dm" else [len(views) // 2]
            for j in pick:
                c0, r0, c1, r1 = boxes[mode][k][j]["box"]
                foot = sum(
                    path_lengths(placed.surface(n).vertices, placed.surface(n).faces, views[j])
                    for n in rec["surfaces"]
                )
                rows, cols = np.nonzero(foot > 0)
                if rows.size:
                    held &= bool(
                        cols.min() >= c0
                        and cols.max() <= c1
                        and rows.min() >= r0
                        and rows.max() <= r1
                    )
        # crossings: how many other surfaces the lesion's surfaces cross (0 when valid)
        row.update(
            valid=valid, inside_parent=inside, crossings=crossing, crossed=crossed, boxes_hold=held
        )
        out.append(row)
    return out


def grid(n_breasts: int) -> list[dict]:
    from phantomgen.compress.fe import FEOptions, compress_fe
    from phantomgen.compress.simple import compress_simple
    from phantomgen.core.lesions import lesion_pair
    from phantomgen.population.cohort import reachable_thickness
    from phantomgen.subject.lesions import LesionSpec, insert_lesions
    from phantomgen.xray.imaging import imaging_frame, imaging_views
    from phantomgen.xray.systems import PRESETS
    from templates import DEFAULT_REQUEST, morph

    system = PRESETS["siemens-mammomat-inspiration"]
    specs = [
        LesionSpec("spiculated", 3.0),
        LesionSpec("circumscribed", 5.0),
        LesionSpec("cluster", 8),
    ]
    rows = []
    for b in range(n_breasts):
        volume, density = (400.0, 600.0, 900.0)[b % 3], (0.10, 0.30)[b // 3 % 2]
        t0 = time.perf_counter()
        breast = morph(
            replace(
                DEFAULT_REQUEST, volume_ml=volume, glandular_fraction=density, seed=b, shape=None
            )
        )
        union = insert_lesions(breast, specs, seed=b)
        height = reachable_thickness(union, "cc", 50.0)[1]
        thickness = reachable_thickness(union, "cc", 0.55 * height)[0]
        for model in ("fe", "simple"):
            t1 = time.perf_counter()
            row = {"breast": b, "volume_ml": volume, "glandular_fraction": density, "model": model}
            try:
                if model == "fe":
                    res = compress_fe(union, FEOptions(thickness_mm=thickness))
                    comp = res.phantom
                else:
                    comp, _ = compress_simple(union, thickness, "cc")
                present, _, _ = lesion_pair(comp)
                _, bounds = imaging_frame(present)
                views_of = {
                    "dm": imaging_views(bounds, system, "dm"),
                    "dbt": imaging_views(
                        bounds,
                        replace(
                            system,
                            geometry=replace(
                                system.geometry, pixel_mm=2 * system.geometry.pixel_mm
                            ),
                        ),
                        "dbt",
                    ),
                }
                row["lesions"] = _checks(present, comp.provenance["lesions"], views_of)
                row["thickness_mm"] = thickness
            except Exception as exc:  # recorded: a failure is a result here
                row["error"] = f"{type(exc).__name__}: {exc}"
            row["time_s"] = time.perf_counter() - t1
            rows.append(row)
            print(json.dumps(row), flush=True)
        print(f"breast {b}: {time.perf_counter() - t0:.0f} s", flush=True)
    return rows


def sdnr(run_dir: Path | None, masses: list[str]) -> dict:
    from phantomgen.pipeline.run import RunConfig, run
    from phantomgen.subject.lesions import parse_lesion

    out = run_dir or Path(tempfile.mkdtemp(prefix="lesion-sdnr-"))
    lesions = tuple(parse_lesion(m) for m in masses) + (parse_lesion("cluster:8", "--calc"),)
    config = RunConfig(lesions=lesions, lesion_seed=1)
    t0 = time.perf_counter()
    from phantomgen.core.version import __version__
    from templates import DEFAULT_LIBRARY, DEFAULT_REQUEST

    record = {  # what `phantomgen run` records for its default subject (a run folder of it
        # made by the CLI is reused)
        "kind": "template-morph",
        "request": DEFAULT_REQUEST.to_dict(),
        "library": str(DEFAULT_LIBRARY.name),
        "software": __version__,
    }
    doc = run(out, _default_breast, record, config)
    truth = json.loads((out / "images" / "truth.json").read_text())
    res = {"folder": str(out), "wall_s": time.perf_counter() - t0, "timings": doc["timings"]}
    res["dm_mas"] = doc["images"]["dm"]["total_mas"]
    res["mgd_mgy"] = doc["images"]["dm"]["mean_glandular_dose_mgy"]
    res["lesions"] = [
        {
            "lesion": f"{e['kind']}:{e['size']:g}",
            "sdnr_dm": e.get("sdnr_dm"),
            "specks": e.get("sdnr_dm_specks"),
            "dm_box": e["dm_boxes"]["box"],
        }
        for e in truth["lesions"]
    ]
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--breasts", type=int, default=6)
    ap.add_argument("--parts", default="cost,grid,sdnr")
    ap.add_argument("--sdnr-run", default=None, help="run folder for the SDNR run (kept)")
    ap.add_argument(
        "--sdnr-mass", action="append", default=None, help="masses of the SDNR run (spiculated:7)"
    )
    args = ap.parse_args(argv)
    parts = args.parts.split(",")
    doc = {"header": record_header(argv)}
    if "cost" in parts:
        doc["cost"] = cost(_default_breast())
    if "grid" in parts:
        doc["grid"] = grid(args.breasts)
        ok = [
            all(
                le["valid"] and le["inside_parent"] and le["crossings"] == 0 and le["boxes_hold"]
                for le in r.get("lesions", [])
            )
            and "error" not in r
            for r in doc["grid"]
        ]
        doc["grid_summary"] = {"cases": len(ok), "all_checks_pass": int(sum(ok))}
    if "sdnr" in parts:
        doc["sdnr"] = sdnr(
            Path(args.sdnr_run) if args.sdnr_run else None, args.sdnr_mass or ["spiculated:7"]
        )
    out = Path(args.out)
    if out.is_file():  # parts run separately are merged into one record
        doc = {**json.loads(out.read_text()), **doc}
    Path(args.out).write_text(json.dumps(doc, indent=1, default=float))
    print(json.dumps({k: v for k, v in doc.items() if k != "header"}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
