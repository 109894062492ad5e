"""Benchmark: the imaging chain on the default phantom, path lengths to DICOM, one core.

Usage::

    python benchmarks/imaging.py [--quick] [--out FILE.json]

Times ``phantomgen.xray.imaging.simulate`` + ``write_images`` for a DM image and a
25-view DBT sweep (Siemens Mammomat Inspiration preset; the field of view follows
the compressed breast) of the default subject compressed to 50 mm, and reports the
peak RSS.  Targets (imaging-chain issue): DM <= 15 s, sweep <= 300 s on one core.
``--quick``: DM only, on a 1 mm-voxel subject (a smoke test; the sweep is listed under
``"excluded"``).  The record starts with the command line, a UTC timestamp and the
environment (``benchmarks/_env.py``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

from _env import record_header  # noqa: E402

from phantomgen.compress.simple import compress_simple  # noqa: E402
from phantomgen.subject.synth import DEFAULT_SEED, default_subject_params, synthesize_phantom  # noqa: E402
from phantomgen.xray.imaging import ExposureSettings, simulate, write_images  # noqa: E402
from phantomgen.xray.systems import PRESETS  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    header = record_header(argv, script=__file__)
    voxel = 1.0 if args.quick else 0.5
    subject = synthesize_phantom(default_subject_params(), voxel_mm=voxel, seed=DEFAULT_SEED)
    phantom, _ = compress_simple(subject, 50.0, "cc")
    system = PRESETS["siemens-mammomat-inspiration"]
    results = {
        "benchmark": "imaging",
        **header,
        "quick": args.quick,
        "excluded": (
            [{"case": "dbt", "reason": "--quick: DM only (the 25-view sweep is not run)"}]
            if args.quick
            else []
        ),
        "phantom_faces": sum(len(s.faces) for s in phantom.surfaces),
        "voxel_mm": voxel,
    }
    for mode in ("dm",) if args.quick else ("dm", "dbt"):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            views, record = simulate(phantom, system, mode, ExposureSettings(seed=1))
            t1 = time.perf_counter()
            files = write_images(views, record, system, tmp)
            t2 = time.perf_counter()
        results[mode] = {
            "views": len(views),
            "shape": list(views[0].view.shape),
            "simulate_s": t1 - t0,
            "write_s": t2 - t1,
            "total_s": t2 - t0,
            "files": len(files),
            "total_mas": record["total_mas"],
            "entrance_air_kerma_mgy": record["entrance_air_kerma_mgy"],
        }
    results["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results["targets"] = {
        "dm_le_15s": results["dm"]["total_s"] <= 15.0,
        **({"dbt_le_300s": results["dbt"]["total_s"] <= 300.0} if "dbt" in results else {}),
    }
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
