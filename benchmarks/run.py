"""``phantomgen run`` end to end: the record the README's figures come from.

Runs, one after the other on the same machine, each in a fresh output folder:

* ``fe``: ``phantomgen run`` as shipped (FE compression, one projection pass);
* ``simple``: ``phantomgen run --compression simple`` (the seed's model, one projection pass);
* ``before``: the ``phantomgen run`` of commit ``--before`` (the simple model and the old
  double projection: 26 path-length views, then the imaging chain projected again), from a
  ``git worktree`` of that commit.

For each: wall time, the child's peak memory (``os.wait4``), the stage timings of its
``run.json``, the DM exposure, entrance air kerma and mean glandular dose, the compressed
thickness and force, and β / FD of the DM "for presentation" image
(:func:`phantomgen.analysis.realism.analyze`, default breast mask and ROIs).  The figures
and the saved seconds are printed as JSON and written to ``benchmarks/results/run.json``.

    python benchmarks/run.py                      # all three (about 10 minutes on 2 cores)
    python benchmarks/run.py --cases fe,simple    # without the old commit
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _env import ROOT, record_header

BEFORE = "69edb7a"  # main before the subpackage layout: simple model, double projection

CASES = {
    "fe": ["run"],
    "simple": ["run", "--compression", "simple"],
    "before": ["run"],
}


def _child(argv: list[str], cwd: Path, env: dict) -> tuple[float, float, int]:
    """Run ``argv``; (wall s, peak RSS MB, exit code)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=cwd, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return wall, usage.ru_maxrss / 1024.0, proc.returncode


def _dm_realism(images: Path) -> dict:
    import numpy as np
    import pydicom

    from phantomgen.analysis.realism import analyze

    ds = pydicom.dcmread(images / "dm_for_presentation.dcm")
    img = ds.pixel_array.astype(np.float64)
    res = analyze(img, float(ds.PixelSpacing[0]))
    return {"beta": res.beta, "beta_std": res.beta_std, "fd": res.fd}


def _summary(out: Path, wall: float, peak_mb: float) -> dict:
    doc = json.loads((out / "run.json").read_text())
    dm = json.loads((out / "images" / "dm.json").read_text())
    dbt_path = out / "images" / "dbt.json"
    dbt = json.loads(dbt_path.read_text()) if dbt_path.is_file() else None
    comp = json.loads((out / "compressed" / "compression.json").read_text())
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {
        "wall_s": wall,
        "peak_rss_mb": peak_mb,
        "written_mb": size / 1e6,
        "stage_timings_s": doc["timings"],
        "path_length_views": len(doc["projections"]),
        "compression_model": comp.get("model"),
        "thickness_mm": dm["thickness_mm"],
        "plate_force_N": comp.get("plate_force_N"),
        "checks": comp.get("checks"),
        "linear_solver": comp.get("linear_solver"),
        "dm_mas": dm["total_mas"],
        "dm_entrance_air_kerma_mgy": dm["entrance_air_kerma_mgy"],
        "dm_mgd_mgy": dm["mean_glandular_dose_mgy"],
        "dbt_total_mas": None if dbt is None else dbt["total_mas"],
        "dbt_mgd_mgy": None if dbt is None else dbt["mean_glandular_dose_mgy"],
        "dm_realism": _dm_realism(out / "images"),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--cases", default="fe,simple,before", help="comma-separated of fe,simple,before"
    )
    ap.add_argument("--before", default=BEFORE, help="commit of the 'before' case")
    ap.add_argument("--keep", default=None, help="keep the run folders here (default: removed)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "run.json"))
    args = ap.parse_args(argv)
    header = record_header(argv, script=__file__)
    cases = [c for c in args.cases.split(",") if c]
    unknown = set(cases) - set(CASES)
    if unknown:
        ap.error(f"unknown cases {sorted(unknown)}; choose from {sorted(CASES)}")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="phantomgen-run-"))
    work.mkdir(parents=True, exist_ok=True)
    record = {
        "benchmark": "run",
        **header,
        "before_commit": args.before,
        "cases": {},
        "excluded": [
            {"case": c, "reason": "not selected (--cases)"} for c in CASES if c not in cases
        ],
    }
    env = dict(os.environ)
    tree = None
    try:
        for case in cases:
            out = work / case
            shutil.rmtree(out, ignore_errors=True)
            cmd = [*CASES[case], "--out", str(out)]
            if case == "before":
                tree = work / "before-tree"
                if not tree.is_dir():
                    subprocess.run(
                        ["git", "worktree", "add", "--detach", str(tree), args.before],
                        cwd=ROOT,
                        check=True,
                        capture_output=True,
                    )
                code = "import sys; from cli import main; sys.exit(main(sys.argv[1:]))"
                argv_c = [sys.executable, "-c", code, *cmd]
                child_env = {**env, "PYTHONPATH": str(tree)}
                cwd = tree
            else:
                argv_c = [
                    sys.executable,
                    "-c",
                    "import sys; from cli import main; sys.exit(main(sys.argv[1:]))",
                    *cmd,
                ]
                child_env, cwd = env, ROOT
            print(f"== {case}: phantomgen {' '.join(cmd)}", file=sys.stderr, flush=True)
            wall, peak, code_ = _child(argv_c, cwd, child_env)
            if code_ != 0:
                record["excluded"].append({"case": case, "reason": f"exit code {code_}"})
                continue
            record["cases"][case] = {
                "command": "phantomgen " + " ".join(cmd[:-2]),
                **_summary(out, wall, peak),
            }
            print(json.dumps({case: record["cases"][case]["wall_s"]}), file=sys.stderr)
    finally:
        if tree is not None and tree.is_dir():
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True
            )
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    c = record["cases"]
    if "simple" in c and "before" in c:
        record["saved_s_one_projection_pass"] = c["before"]["wall_s"] - c["simple"]["wall_s"]
    if "fe" in c and "before" in c:
        record["fe_minus_before_s"] = c["fe"]["wall_s"] - c["before"]["wall_s"]
    if "fe" in c and "simple" in c:
        record["fe_compression_extra_s"] = c["fe"]["wall_s"] - c["simple"]["wall_s"]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps(record, indent=1))
    return record


if __name__ == "__main__":
    main()
