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
    doc = json.loads((out / "run.json").read_text(encoding="utf-8"))
    dm = json.loads((out / "images" / "dm.json").read_text(encoding="utf-8"))
    dbt_path = out / "images" / "dbt.json"
    dbt = json.loads(dbt_path.read_text(encoding="utf-8")) if dbt_path.is_file() else None
    comp = json.loads((out / "compressed" / "compression.json").read_text(encoding="utf-8"))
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


README = ROOT / "README.md"
BLOCK = ("<!-- run-figures: written by benchmarks/run.py --readme -->", "<!-- /run-figures -->")


def readme_block(record: dict) -> str:
    """The README's figures of ``phantomgen run``, from a record of this script."""
    c = record["cases"]
    env = record["environment"]
    lines = [BLOCK[0]]

    def row(name, label):
        r = c[name]
        st = r["stage_timings_s"]
        stages = ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in st.items())
        dm = r["dm_realism"]
        dbt = "" if r["dbt_total_mas"] is None else f"; DBT {r['dbt_total_mas']:.1f} mAs"
        force = "" if r["plate_force_N"] is None else f", {r['plate_force_N']:.1f} N"
        lines.append(
            f"| {label} | {r['wall_s']:.0f} s ({stages}) | {r['peak_rss_mb'] / 1024:.2f} GB | "
            f"{r['thickness_mm']:.1f} mm{force} | {r['dm_mas']:.1f} mAs{dbt} | "
            f"{r['dm_entrance_air_kerma_mgy']:.2f} mGy | {r['dm_mgd_mgy']:.2f} mGy | "
            f"{dm['beta']:.2f} ± {dm['beta_std']:.2f}, FD {dm['fd']:.2f} |"
        )

    lines += [
        "",
        f"Measured by `python benchmarks/run.py` on {env.get('os_cpu_count', '?')} cores "
        f"({record['timestamp_utc'][:10]}; record `benchmarks/results/run.json`), each case in "
        "a fresh folder, one after the other:",
        "",
        "| case | wall time (stages) | peak memory | thickness, force | DM exposure | "
        "entrance air kerma | DM MGD | DM β, FD |",
        "|---|---|---|---|---|---|---|---|",
    ]
    labels = {
        "fe": "`phantomgen run` (FE, one projection pass)",
        "simple": "`phantomgen run --compression simple`",
        "before": f"before this layout (`{record['before_commit']}`: simple, projected twice)",
    }
    for name, label in labels.items():
        if name in c:
            row(name, label)
    if "saved_s_one_projection_pass" in record:
        lines += [
            "",
            f"Projecting once saves {record['saved_s_one_projection_pass']:.0f} s (simple model, "
            "this layout against the one before); the FE compression costs "
            f"{record.get('fe_compression_extra_s', float('nan')):.0f} s more than the simple one.",
        ]
    lines.append(BLOCK[1])
    return "\n".join(lines)


def write_readme(record: dict) -> None:
    text = README.read_text(encoding="utf-8")
    start, end = text.index(BLOCK[0]), text.index(BLOCK[1]) + len(BLOCK[1])
    README.write_text(text[:start] + readme_block(record) + text[end:], encoding="utf-8")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--cases", default="fe,simple,before", help="comma-separated of fe,simple,before"
    )
    ap.add_argument("--before", default=BEFORE, help="commit of the 'before' case")
    ap.add_argument("--keep", default=None, help="keep the run folders here (default: removed)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "run.json"))
    ap.add_argument(
        "--readme",
        action="store_true",
        help="only rewrite README.md's figures from the record at --out (no run)",
    )
    args = ap.parse_args(argv)
    if args.readme:
        record = json.loads(Path(args.out).read_text(encoding="utf-8"))
        write_readme(record)
        return record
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
    Path(args.out).write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    print(json.dumps(record, indent=1))
    return record


if __name__ == "__main__":
    main()
