"""Cohort throughput: patients per hour on this machine for the default spec and a DM-only one.

    python benchmarks/population.py --patients 4 --out benchmarks/results/population.json

Runs ``phantomgen population``'s engine (:func:`phantomgen.population.cohort.run_cohort`,
a LocalCluster of one process per core, one BLAS / solver thread per patient) on

* ``full``: ``docs/population.toml`` (template morph of a jointly drawn size and density, FE CC
  to the Yaffe thickness of its volume, DM + 25-view DBT at 2× binning, β of the DM), and
* ``dm``: the same with ``modes = ["dm"]``,

``--patients`` each, and reports wall time, patients per hour, the per-stage split (mean
seconds per patient, from the manifest) and the failures.  Then patient 0 of ``full`` is made
again alone (``--only 0``) and compared byte for byte with its cohort copy (every file but
``timings.json``): the FE path's reproducibility check.

The issue's goal is >= 30 full patients per hour on 2 cores (<= 4 min per patient per core).
The peer figure is VICTRE's: "hours per phantom" (procedural phantom, FEBio compression, GPU
Monte Carlo projection; Badano et al. 2018), which cannot be run here.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

from _env import ROOT, record_header


def _rows(folder: Path) -> list[dict]:
    with open(folder / "manifest.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _stage_means(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    cols = [c for c in (ok[0] if ok else {}) if c.startswith("time.")]
    out = {}
    for c in cols:
        vals = [float(r[c]) for r in ok if r.get(c)]
        if vals:
            out[c[len("time.") :]] = sum(vals) / len(vals)
    return out


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != "timings.json"
    }


def _cohort(spec, out: Path, subjects, workers: int | None) -> dict:
    from phantomgen.population.cohort import run_cohort

    t0 = time.perf_counter()
    summary = run_cohort(spec, out, subjects, n_workers=workers)
    wall = time.perf_counter() - t0
    rows = _rows(out)
    ok = [r for r in rows if r["status"] == "ok"]
    return {
        "summary": summary,
        "wall_s": wall,
        "patients_per_hour": 3600.0 * len(ok) / wall if ok else 0.0,
        "stage_means_s": _stage_means(rows),
        "failures": {r["id"]: r["error"] for r in rows if r["status"] != "ok"},
        "patients": [
            {
                k: r.get(k)
                for k in (
                    "id",
                    "status",
                    "subject.volume_ml",
                    "subject.glandular_fraction",
                    "subject.birads",
                    "fe-cc.thickness_mm",
                    "fe-cc.force_n",
                    "fe-cc.mgd_mgy",
                    "fe-cc.beta",
                )
            }
            for r in rows
        ],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--patients", type=int, default=4)
    p.add_argument("--workers", type=int, default=None, help="default: one per core")
    p.add_argument("--out", default=None, help="JSON record (default: stdout only)")
    p.add_argument("--keep", default=None, help="keep the cohort folders here")
    args = p.parse_args(argv)

    from phantomgen.population.spec import load_spec
    from templates.cohort import CohortSubjects

    base = load_spec(ROOT / "docs" / "population.toml")
    full = replace(base, cohort=replace(base.cohort, size=args.patients, name="bench-full"))
    dm = replace(
        full,
        cohort=replace(full.cohort, name="bench-dm"),
        imaging=replace(full.imaging, modes=("dm",)),
    )
    subjects = CohortSubjects(**asdict(base.subject))
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="pg-population-"))
    record = record_header(argv)
    record["spec"] = str(ROOT / "docs" / "population.toml")
    record["patients"] = args.patients
    try:
        record["full"] = _cohort(full, work / "full", subjects, args.workers)
        print(json.dumps({"full": record["full"]["patients_per_hour"]}), file=sys.stderr)
        record["dm"] = _cohort(dm, work / "dm", subjects, args.workers)
        print(json.dumps({"dm": record["dm"]["patients_per_hour"]}), file=sys.stderr)
        from phantomgen.population.cohort import run_cohort

        t0 = time.perf_counter()
        run_cohort(full, work / "only0", subjects, only=[0], n_workers=1)
        a = _files(work / "full" / "patients" / "patient-0000")
        b = _files(work / "only0" / "patients" / "patient-0000")
        record["only_0"] = {
            "wall_s": time.perf_counter() - t0,
            "files": len(a),
            "identical": sorted(a) == sorted(b) and all(a[k] == b[k] for k in a),
            "different": sorted(k for k in a if k in b and a[k] != b[k])
            + sorted(set(a) ^ set(b)),
        }
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    goal = 30.0
    record["goal_full_patients_per_hour"] = goal
    record["goal_met"] = record["full"]["patients_per_hour"] >= goal
    text = json.dumps(record, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
