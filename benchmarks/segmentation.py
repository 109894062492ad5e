"""Validation of phantomgen.segment on simulated breast CT of synthetic subjects (known truth).

For each subject: synthesize labels (0.5 mm), simulate a CT at the default grid
(0.25 x 0.25 x 0.5 mm, phantomgen.ctsim defaults), segment it with the default
SegmentParams (surfaces off: this measures the segmentation) and compare with the
truth resampled to the CT grid by nearest neighbour.  Prints JSON; with --out writes it.

    python benchmarks/segmentation.py --out benchmarks/results/segmentation.json

Variants (--variants) rerun the "medium" subject with single steps switched to the seed's
choice or off, to report each step's measured effect.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

from phantomgen._io import atomic_write_json, json_dumps
from phantomgen.ctsim import CTSimParams, simulate_ct
from phantomgen.segment import SegmentParams, segment_volume
from phantomgen.synth import SubjectParams, synthesize
from phantomgen.version import __version__

#: (name, volume mL, glandular fraction, shape/texture seed)
SUBJECTS = (
    ("small_dense", 300.0, 0.35, 11),
    ("medium", 600.0, 0.20, 12),
    ("large_fatty", 900.0, 0.10, 13),
    ("small_very_dense", 250.0, 0.50, 14),
    ("xlarge_fatty", 1500.0, 0.08, 15),
)

#: Variants run on the medium subject: name -> SegmentParams overrides.
VARIANTS = {
    "seed_threshold_isodata": {"threshold_rule": "isodata", "fgt_split": "quantile"},
    "seed_scatter_ring_quantile": {"scatter_method": "seed"},
    "seed_scatter_minimum": {"scatter_method": "seed", "scatter_quantile": 0.0},
    "previous_default": {
        "scatter_method": "seed",
        "threshold_rule": "adipose_mode",
        "threshold_k": 4.0,
        "fgt_split": "quantile",
    },
    "no_scatter_correction": {"scatter": False},
    "denoise_0": {"denoise_iterations": 0},
    "no_ellipse_no_ladder_no_volumetric": {
        "ellipse_connection": False,
        "region_growing": False,
        "volumetric": False,
    },
    "fgt_split_value": {"fgt_split": "value"},
    "fgt_split_quantile": {"fgt_split": "quantile"},
}


def run_subject(name, volume_ml, gf, seed, overrides=None, ct_seed=1):
    t0 = time.perf_counter()
    sp = SubjectParams.draw(seed, volume_ml=volume_ml, glandular_fraction=gf)
    labels = synthesize(sp, 0.5, seed)
    t_synth = time.perf_counter() - t0
    t0 = time.perf_counter()
    ct = simulate_ct(labels, seed=ct_seed, params=CTSimParams())
    t_ct = time.perf_counter() - t0
    params = SegmentParams(surfaces=False, **(overrides or {}))
    res = segment_volume(ct, params, truth=labels)
    rec = res.record
    ev = rec["evaluation"]
    return {
        "subject": name,
        "volume_ml": volume_ml,
        "glandular_fraction_requested": gf,
        "seed": seed,
        "ct_seed": ct_seed,
        "ct_shape": list(ct.shape),
        "overrides": overrides or {},
        "dice": ev["dice"],
        "glandular_fraction": ev["glandular_fraction"],
        "volume_fraction": ev["volume_fraction"],
        "scatter_coeffs_mm": rec["scatter_correction"]["coeffs_mm"],
        "adipose_level": rec["scatter_correction"]["adipose_level"],
        "glandular_level": rec["threshold_signal"].get("glandular_level"),
        "true_cupping_coeffs_mm": _true_cupping(ct),
        "threshold_applied_median": sorted(rec["threshold_signal"]["applied"])[
            len(rec["threshold_signal"]["applied"]) // 2
        ],
        "timing_s": {"synthesize": t_synth, "simulate_ct": t_ct, **rec["timing_s"]},
    }


def _true_cupping(ct):
    """The simulator's cupping a x² + b x as a polynomial in r (mm), [c2, c1, 0]."""
    md = ct.metadata
    a, b = md["params"]["cupping_coeffs"]
    radius = max(r for r in md["slice_radius_mm"] if r)
    s = md["params"]["cupping_x_edge"] / radius
    return [a * s * s, b * s, 0.0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the JSON here too")
    ap.add_argument("--subjects", nargs="*", help="subset of subject names")
    ap.add_argument("--variants", action="store_true", help="also run the variants")
    args = ap.parse_args(argv)
    subjects = [s for s in SUBJECTS if not args.subjects or s[0] in args.subjects]
    doc = {
        "benchmark": "segmentation",
        "command": "python benchmarks/segmentation.py " + " ".join(argv or sys.argv[1:]),
        "phantomgen": __version__,
        "machine": {"python": platform.python_version(), "processor": platform.machine()},
        "acceptance": {"breast": 0.97, "skin": 0.80, "fgt": 0.85, "glandular_fraction_pp": 2.0},
        "subjects": [],
        "variants": [],
    }
    for s in subjects:
        r = run_subject(*s)
        doc["subjects"].append(r)
        print(json.dumps({k: r[k] for k in ("subject", "dice", "glandular_fraction")}), flush=True)
    if args.variants:
        s = next(x for x in SUBJECTS if x[0] == "medium")
        for vname, ov in VARIANTS.items():
            r = run_subject(*s, overrides=ov)
            r["variant"] = vname
            doc["variants"].append(r)
            print(json.dumps({"variant": vname, "fgt": r["dice"]["fgt"]}), flush=True)
    ok = all(
        r["dice"]["breast"] >= 0.97
        and r["dice"]["skin"] >= 0.80
        and r["dice"]["fgt"] >= 0.85
        and abs(r["glandular_fraction"]["difference_pp"]) <= 2.0
        for r in doc["subjects"]
    )
    doc["acceptance"]["met"] = ok
    if args.out:
        atomic_write_json(args.out, doc)
    print(json_dumps(doc))


if __name__ == "__main__":
    main()
