"""Our segmentation against the plain baseline on the family of scanner-like CTs (issue 17).

For each case of ``phantomgen.subject.ctfamily.family`` (24 by default): make the CT and
its truth (``make_case``), run our pipeline (``segment_volume(ct, SegmentParams(surfaces=
False), truth=truth)``; an exception is caught, recorded by type and message, and the run
goes on) and the baseline (``segment.baseline.baseline_segment``), score both with
``segment.evaluation.evaluate`` against the truth on the CT grid, and record per case:
the case parameters, Dice breast / skin / FGT and the glandular-fraction error (pp) of
both, whether ours >= the baseline on skin and FGT, whether the issue's targets hold
(breast >= 0.97, skin >= 0.80, FGT >= 0.85, |dGF| <= 2 pp), the fallbacks the
segmentation record lists (key ``"fallbacks"``, when it has one) and wall times.  The JSON
is rewritten atomically after every case; a table is printed at the end.

    python benchmarks/segmentation_family.py --out benchmarks/results/segmentation_family.json
    python benchmarks/segmentation_family.py --cases 00 07 --seed 0
"""

from __future__ import annotations

import argparse
import time
import traceback

from _env import record_header

from phantomgen.core.atomic import atomic_write_json
from phantomgen.subject.ctfamily import family, make_case
from phantomgen.subject.segment import SegmentParams, segment_volume
from phantomgen.subject.segment.baseline import baseline_segment
from phantomgen.subject.segment.evaluation import evaluate

TARGETS = {"breast": 0.97, "skin": 0.80, "fgt": 0.85, "glandular_fraction_pp": 2.0}


def _scores(ev: dict) -> dict:
    return {
        "breast": ev["dice"]["breast"],
        "skin": ev["dice"]["skin"],
        "fgt": ev["dice"]["fgt"],
        "gf_true": ev["glandular_fraction"]["true"],
        "gf_found": ev["glandular_fraction"]["found"],
        "dgf_pp": ev["glandular_fraction"]["difference_pp"],
    }


def _targets_met(s: dict) -> dict:
    out = {
        "breast": s["breast"] >= TARGETS["breast"],
        "skin": s["skin"] >= TARGETS["skin"],
        "fgt": s["fgt"] >= TARGETS["fgt"],
        "glandular_fraction": abs(s["dgf_pp"]) <= TARGETS["glandular_fraction_pp"],
    }
    out["all"] = all(out.values())
    return out


def run_case(case, seed: int) -> dict:
    rec: dict = {"case_id": case.case_id, "case": case.to_dict(), "seed": seed, "timing_s": {}}
    t0 = time.perf_counter()
    ct, truth, made = make_case(case, seed)
    rec["timing_s"]["make_case"] = time.perf_counter() - t0
    rec["ct"] = {
        "shape": list(ct.shape),
        "voxels": int(ct.values.size),
        "tissue_values": made["tissue_values"],
        "truth": made["truth"],
    }
    t0 = time.perf_counter()
    base = baseline_segment(ct.values, ct.spacing_mm, slice_axis=2)
    rec["timing_s"]["baseline"] = time.perf_counter() - t0
    rec["baseline"] = _scores(evaluate(base, truth.labels))
    rec["baseline"]["targets_met"] = _targets_met(rec["baseline"])
    del base
    t0 = time.perf_counter()
    try:
        res = segment_volume(ct, SegmentParams(surfaces=False), truth=truth)
    except Exception as exc:  # noqa: BLE001  (recorded per case; the run goes on)
        rec["timing_s"]["ours"] = time.perf_counter() - t0
        rec["ours"] = None
        rec["error"] = {
            "type": type(exc).__name__,
            "message": str(exc),
            "where": traceback.format_exc(limit=-3).strip().splitlines()[-3:],
        }
        rec["fallbacks"] = None
        return rec
    rec["timing_s"]["ours"] = time.perf_counter() - t0
    seg = res.record
    rec["timing_s"]["ours_steps"] = seg.get("timings")
    rec["error"] = None
    rec["fallbacks"] = seg.get("fallbacks")
    rec["ours"] = _scores(seg["evaluation"])
    rec["ours"]["targets_met"] = _targets_met(rec["ours"])
    rec["ours_beats_baseline"] = {
        "skin": rec["ours"]["skin"] >= rec["baseline"]["skin"],
        "fgt": rec["ours"]["fgt"] >= rec["baseline"]["fgt"],
    }
    return rec


def _fmt(s, key, nd=3):
    return "  -  " if s is None else f"{s[key]:.{nd}f}"


def table(records) -> str:
    head = (
        "| case | voxels M | ours breast | skin | FGT | dGF pp | base breast | skin | FGT | "
        "dGF pp | ours>=base skin/FGT | targets ours / base | ours error |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in records:
        o, b = r["ours"], r["baseline"]
        beat = r.get("ours_beats_baseline")
        beat_s = (
            "-" if beat is None else f"{'y' if beat['skin'] else 'n'}/{'y' if beat['fgt'] else 'n'}"
        )
        tg = f"{'-' if o is None else ('met' if o['targets_met']['all'] else 'no')} / "
        tg += "met" if b["targets_met"]["all"] else "no"
        err = "" if r["error"] is None else f"{r['error']['type']}: {r['error']['message'][:60]}"
        lines.append(
            f"| {r['case_id']} | {r['ct']['voxels'] / 1e6:.1f} | {_fmt(o, 'breast')} | "
            f"{_fmt(o, 'skin')} | {_fmt(o, 'fgt')} | {_fmt(o, 'dgf_pp', 2)} | "
            f"{_fmt(b, 'breast')} | {_fmt(b, 'skin')} | {_fmt(b, 'fgt')} | "
            f"{_fmt(b, 'dgf_pp', 2)} | {beat_s} | {tg} | {err} |"
        )
    return "\n".join(lines)


def summary(records) -> dict:
    n = len(records)
    ok = [r for r in records if r["ours"] is not None]
    fallbacks = sum(len(r["fallbacks"] or []) for r in records)
    return {
        "cases": n,
        "ours_exceptions": n - len(ok),
        "ours_targets_met": sum(r["ours"]["targets_met"]["all"] for r in ok),
        "baseline_targets_met": sum(r["baseline"]["targets_met"]["all"] for r in records),
        "ours_ge_baseline_skin": sum(r["ours_beats_baseline"]["skin"] for r in ok),
        "ours_ge_baseline_fgt": sum(r["ours_beats_baseline"]["fgt"] for r in ok),
        "fallbacks_recorded": fallbacks,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the JSON here (atomically, after every case)")
    ap.add_argument("--cases", nargs="*", help="subset: case ids or their 2-digit prefixes")
    ap.add_argument("--seed", type=int, default=0, help="family seed (cases and their CTs)")
    ap.add_argument("--n", type=int, default=24, help="number of family cases (>= 24)")
    args = ap.parse_args(argv)
    header = record_header(argv, script=__file__ if argv is not None else None)
    cases = family(args.n, args.seed)
    if args.cases:
        want = set(args.cases)
        run = [c for c in cases if c.case_id in want or c.case_id[:2] in want]
    else:
        run = cases
    doc = {
        "benchmark": "segmentation_family",
        **header,
        "family_seed": args.seed,
        "targets": TARGETS,
        "excluded": [
            {"case": c.case_id, "reason": "not in --cases"} for c in cases if c not in run
        ],
        "cases": [],
    }
    for case in run:
        rec = run_case(case, seed=1000 * args.seed + cases.index(case))
        doc["cases"].append(rec)
        doc["summary"] = summary(doc["cases"])
        if args.out:
            atomic_write_json(args.out, doc)
        o = rec["ours"]
        print(
            f"{rec['case_id']}: ours "
            + (
                "ERROR " + rec["error"]["type"]
                if o is None
                else f"{o['breast']:.3f}/{o['skin']:.3f}/{o['fgt']:.3f} {o['dgf_pp']:+.2f}pp"
            )
            + f"  baseline {rec['baseline']['breast']:.3f}/{rec['baseline']['skin']:.3f}/"
            f"{rec['baseline']['fgt']:.3f} {rec['baseline']['dgf_pp']:+.2f}pp  "
            f"({sum(v for k, v in rec['timing_s'].items() if k != 'ours_steps'):.0f} s)",
            flush=True,
        )
    print(table(doc["cases"]))
    print(doc.get("summary"))


if __name__ == "__main__":
    main()
