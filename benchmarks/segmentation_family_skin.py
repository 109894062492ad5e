r"""The skin from the CT's depth profile against the seed's texture rule and the baseline (#17).

For each case of ``phantomgen.subject.ctfamily.family`` (24 by default): make the CT and its
truth, run the baseline, run our pipeline's first five steps once (denoise, breast mask,
scatter correction, skin mask, histogram classification; ``SegmentParams(surfaces=False)``)
and the remaining steps twice from that state -- ``skin_method="texture"`` (the seed's rule,
the default before) and ``"profile"`` (the skin from the data) -- so the two differ only
in the skin definition and what follows it.  Recorded per case: Dice breast / skin / FGT
and the glandular-fraction error of the baseline and of both, the fallbacks, the
``skin`` record (method used, the estimate without its profile) and the true skin
thickness.  The JSON is rewritten atomically after every case.

    python benchmarks/segmentation_family_skin.py \
        --out benchmarks/results/segmentation_family_skin.json
    python benchmarks/segmentation_family_skin.py --cases 00 12 --out /tmp/skin.json
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from _env import record_header

from phantomgen.core.atomic import atomic_write_json
from phantomgen.subject.ctfamily import family, make_case
from phantomgen.subject.segment import SegmentParams
from phantomgen.subject.segment.baseline import baseline_segment
from phantomgen.subject.segment.evaluation import evaluate
from phantomgen.subject.segment.pipeline import _orient, run_steps
from phantomgen.subject.segment.steps import STEPS, Context, State

#: The steps shared by both skin rules (up to the histogram classification).
N_SHARED = [s.name for s in STEPS].index("skin_definition")


def _scores(ev: dict) -> dict:
    return {
        "breast": ev["dice"]["breast"],
        "skin": ev["dice"]["skin"],
        "fgt": ev["dice"]["fgt"],
        "dgf_pp": ev["glandular_fraction"]["difference_pp"],
    }


def run_case(case, seed: int) -> dict:
    t0 = time.perf_counter()
    ct, truth, _ = make_case(case, seed)
    base = baseline_segment(ct.values, ct.spacing_mm, slice_axis=2)
    rec = {
        "case": case.case_id,
        "skin_mm_true": case.skin_mm,
        "baseline": _scores(evaluate(base, truth.labels)),
    }
    del base
    p = SegmentParams(surfaces=False)
    v0, sp, org = _orient(ct, 2)
    first = run_steps(STEPS[:N_SHARED], Context(p, sp, org, 2, truth), State(ct=v0))
    for method in ("texture", "profile"):
        pm = dataclasses.replace(p, skin_method=method)
        rest = run_steps(STEPS[N_SHARED:], Context(pm, sp, org, 2, truth), first.state)
        r = {**first.record, **rest.record}
        sk = r.get("skin") or {}
        rec[method] = {
            **_scores(r["evaluation"]),
            "fallbacks": r.get("fallbacks"),
            "skin_record": {k: v for k, v in sk.items() if k != "estimate"},
            "estimate": {k: v for k, v in (sk.get("estimate") or {}).items() if k != "profile"},
        }
    rec["time_s"] = time.perf_counter() - t0
    return rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the JSON here (atomically, after every case)")
    ap.add_argument("--cases", nargs="*", help="subset: case ids or their 2-digit prefixes")
    ap.add_argument("--seed", type=int, default=0, help="family seed (cases and their CTs)")
    args = ap.parse_args(argv)
    cases = family(24, args.seed)
    want = set(args.cases or ())
    doc = {
        "benchmark": "segmentation_family_skin",
        **record_header(argv, script=__file__ if argv is not None else None),
        "family_seed": args.seed,
        "cases": {},
    }
    for i, case in enumerate(cases):
        if want and case.case_id not in want and case.case_id[:2] not in want:
            continue
        rec = run_case(case, seed=1000 * args.seed + i)
        doc["cases"][case.case_id] = rec
        if args.out:
            atomic_write_json(args.out, doc)
        b, t, q = rec["baseline"], rec["texture"], rec["profile"]
        print(
            f"{case.case_id}: skin base {b['skin']:.3f} texture {t['skin']:.3f} profile "
            f"{q['skin']:.3f} | FGT {b['fgt']:.3f} {t['fgt']:.3f} {q['fgt']:.3f} | dGF "
            f"{t['dgf_pp']:+.2f} {q['dgf_pp']:+.2f} | T {q['estimate'].get('thickness_mm')} "
            f"({rec['time_s']:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
