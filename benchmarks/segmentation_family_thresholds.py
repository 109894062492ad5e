"""Why a family case misses the FGT target: how far a single global threshold could get.

For each case (default: those whose FGT Dice is under the target in a family record), the
CT is made as ``benchmarks/segmentation_family.py`` makes it (same family seed, CT seed =
1000 × seed + case index) and segmented with the default ``SegmentParams`` (surfaces
off, ``keep_steps``).  Then, inside our own breast-less-skin region (found labels >= 2):

* ``threshold_dice``: the Dice of ``c > f`` against the true FGT for glandular fractions
  ``f`` = 0.125 (the pipeline's rule: halfway to the seed's lowest class, FGT25), 0.2,
  0.3, 0.4, 0.5 (halfway to FGT100), where ``c = (v − A) / (G − A)`` is the corrected CT
  (``steps["corrected"]``) on the scale of the *true* adipose and fully glandular levels
  (medians of the corrected values over the truth's adipose and FGT100 voxels) — a
  diagnostic that reads the truth, not a rule;
* ``stage_dice``: the FGT Dice after each FGT step of the pipeline (initial threshold,
  islands, ellipsoidal connection, region growing, volumetric pass) and the found / true
  FGT volume after it;
* ``applied_fraction``: the pipeline's threshold as a glandular fraction of its own
  ``G − A`` (median over the slices), and ``noise_fraction``: its ``k σ`` term;
* the truth's FGT class mix (fractions of FGT25 / 75 / 100 among the FGT voxels) and the
  share of FGT25 voxels that touch adipose (26-neighbourhood).

    python benchmarks/segmentation_family_thresholds.py \\
        --record benchmarks/results/segmentation_family.json \\
        --out benchmarks/results/segmentation_family_thresholds.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _env import record_header
from scipy import ndimage

from phantomgen.core.atomic import atomic_write_json
from phantomgen.subject.ctfamily import family, make_case
from phantomgen.subject.segment import SegmentParams, segment_volume

FRACTIONS = (0.125, 0.2, 0.3, 0.4, 0.5)
STAGES = ("fgt_initial", "fgt_islands", "fgt_ellipse", "fgt_ladder", "fgt_volumetric")


def _dice(a: np.ndarray, b: np.ndarray) -> float:
    s = int(np.count_nonzero(a)) + int(np.count_nonzero(b))
    return 2.0 * int(np.count_nonzero(a & b)) / s if s else 1.0


def diagnose(case, seed: int, k_sigma: float) -> dict:
    ct, truth, _ = make_case(case, seed)
    t0 = time.perf_counter()
    res = segment_volume(ct, SegmentParams(surfaces=False), truth=truth, keep_steps=True)
    wall = time.perf_counter() - t0
    t = np.asarray(truth.labels)
    found = np.asarray(res.labels.labels)
    true_fgt = t >= 3
    region = found >= 2
    cor = np.asarray(res.steps["corrected"], dtype=np.float64)
    top = 5 if np.any(t == 5) else int(t.max())
    a_true, g_true = float(np.median(cor[t == 2])), float(np.median(cor[t == top]))
    c = (cor - a_true) / (g_true - a_true)
    ts = res.record["threshold_signal"]
    a_p, g_p = ts["adipose_level"], ts["glandular_level"]
    applied = (np.asarray(ts["applied"]) - a_p) / (g_p - a_p)
    noise = k_sigma * np.asarray(ts["sigma"]) / (g_p - a_p)
    n_true = int(np.count_nonzero(true_fgt))
    stages = {}
    for name in STAGES:
        m = np.asarray(res.steps[name], dtype=bool)
        stages[name] = {"dice": _dice(m, true_fgt), "volume_ratio": np.count_nonzero(m) / n_true}
    f_final = found >= 3
    stages["final"] = {
        "dice": _dice(f_final, true_fgt),
        "volume_ratio": np.count_nonzero(f_final) / n_true,
    }
    touch = ndimage.binary_dilation(t == 2, structure=np.ones((3, 3, 3), bool))
    fgt25 = t == 3
    return {
        "case_id": case.case_id,
        "seed": seed,
        "segment_s": wall,
        "true_levels": {"adipose": a_true, "glandular": g_true, "glandular_class": top},
        "pipeline_levels": {"adipose": a_p, "glandular": g_p},
        "applied_fraction": float(np.median(applied)),
        "noise_fraction": float(np.median(noise)),
        "threshold_dice": {f"{f:g}": _dice((c > f) & region, true_fgt) for f in FRACTIONS},
        "stage_dice": stages,
        "truth_fgt_mix": [float(np.count_nonzero(t == k) / n_true) for k in (3, 4, 5)],
        "fgt25_touching_adipose": (
            float(np.count_nonzero(fgt25 & touch) / np.count_nonzero(fgt25))
            if fgt25.any()
            else None
        ),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", help="family record: its cases under the FGT target are run")
    ap.add_argument("--cases", nargs="*", help="case ids or 2-digit prefixes (instead)")
    ap.add_argument("--seed", type=int, default=0, help="family seed")
    ap.add_argument("--target", type=float, default=0.85, help="FGT Dice target")
    ap.add_argument("--out", help="write the JSON here (atomically, after every case)")
    args = ap.parse_args(argv)
    cases = family(24, args.seed)
    if args.cases:
        want = set(args.cases)
    elif args.record:
        rec = json.loads(open(args.record).read())
        want = {
            r["case_id"]
            for r in rec["cases"]
            if r.get("ours") is not None and r["ours"]["fgt"] < args.target
        }
    else:
        ap.error("give --record or --cases")
    run = [c for c in cases if c.case_id in want or c.case_id[:2] in want]
    k_sigma = SegmentParams().threshold_k
    doc = {
        "benchmark": "segmentation_family_thresholds",
        **record_header(argv, script=__file__ if argv is not None else None),
        "family_seed": args.seed,
        "fractions": list(FRACTIONS),
        "cases": [],
    }
    for case in run:
        r = diagnose(case, 1000 * args.seed + cases.index(case), k_sigma)
        doc["cases"].append(r)
        if args.out:
            atomic_write_json(args.out, doc)
        best = max(r["threshold_dice"].items(), key=lambda kv: kv[1])
        print(
            f"{r['case_id']}: final {r['stage_dice']['final']['dice']:.3f} "
            f"(volume x{r['stage_dice']['final']['volume_ratio']:.2f}), applied f "
            f"{r['applied_fraction']:.3f}; threshold "
            + " ".join(f"{k}:{v:.3f}" for k, v in r["threshold_dice"].items())
            + f"; best {best[0]} {best[1]:.3f}",
            flush=True,
        )
    if not args.out:
        print(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
