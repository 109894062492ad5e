"""Validation of phantomgen.subject.segment on simulated breast CT of synthetic subjects
(known truth).

For each subject: synthesize labels (0.5 mm), simulate a CT at the default grid
(0.25 x 0.25 x 0.5 mm, phantomgen.subject.ctsim defaults), segment it with the default
SegmentParams (surfaces off: this measures the segmentation) and compare with the
truth resampled to the CT grid by nearest neighbour.  Prints JSON; with --out writes it.

    python benchmarks/segmentation.py --out benchmarks/results/segmentation.json

Variants (--variants) rerun the "medium" subject with single steps switched to the seed's
choice or off, to report each step's measured effect.

The seed's Table 2 (--roi-noise; default subject "medium", others with --subjects): the
simulated CT denoised with 0, 10 and 40 iterations of denoise_pde (the per-slice noise
sigma as segment_volume estimates it), ten 100 x 100 ROIs across ten slices, 3 mm inside
the breast mask of the raw CT (segment.breast_mask), mean +- sd of the ROI standard
deviations; the same ROIs of the noise-free simulation give the texture alone.

    python benchmarks/segmentation.py --roi-noise --out /tmp/roi_noise.json

Each record starts with the command line, a UTC timestamp and the environment
(``benchmarks/_env.py``); ``"excluded"`` lists the subjects left out by ``--subjects``
(and names it does not know), and the variants when ``--variants`` is not given.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _env import record_header

from phantomgen.core.atomic import atomic_write_json, json_dumps
from phantomgen.subject.ctsim import CTSimParams, noise_sigma, simulate_ct
from phantomgen.subject.segment import (
    SegmentParams,
    breast_mask,
    estimate_noise_sigma,
    roi_noise_table,
    segment_volume,
)
from phantomgen.subject.synth import SubjectParams, synthesize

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


def _subject_header(name, volume_ml, gf, seed, ct_seed, ct):
    """The fields that identify a subject and its simulated CT in every record."""
    return {
        "subject": name,
        "volume_ml": volume_ml,
        "glandular_fraction_requested": gf,
        "seed": seed,
        "ct_seed": ct_seed,
        "ct_shape": list(ct.shape),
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
        **_subject_header(name, volume_ml, gf, seed, ct_seed, ct),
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
        "timing_s": {"synthesize": t_synth, "simulate_ct": t_ct, **rec["timings"]},
    }


#: The seed's Table 2: mean +- sd of the standard deviations of ten 100 x 100 ROIs
#: (units not stated) after 0, 10 and 40 denoising iterations of the projections.
SEED_TABLE2 = {"iterations": [0, 10, 40], "mean": [0.119, 0.07, 0.057], "sd": [0.013, 0.011, 0.011]}


def run_roi_noise(name, volume_ml, gf, seed, ct_seed=1, roi_seed=0):
    """The seed's Table 2 on one simulated subject (see the module docstring)."""
    t0 = time.perf_counter()
    sp = SubjectParams.draw(seed, volume_ml=volume_ml, glandular_fraction=gf)
    labels = synthesize(sp, 0.5, seed)
    p = CTSimParams()
    ct = simulate_ct(labels, seed=ct_seed, params=p)
    clean = simulate_ct(
        labels, seed=ct_seed, params=CTSimParams(noise_sigma_chest_wall=0, noise_sigma_nipple=0)
    )
    v0 = ct.values
    q = SegmentParams()
    # the noise sigma per slice as segment_volume estimates it (rough mask, no opening)
    rough, _ = breast_mask(
        v0, prethreshold=q.breast_prethreshold, opening_px=0, spacing_mm=ct.spacing_mm
    )
    sigma = estimate_noise_sigma(v0, rough)
    del rough
    breast, _ = breast_mask(
        v0,
        prethreshold=q.breast_prethreshold,
        opening_px=q.breast_opening_px,
        spacing_mm=ct.spacing_mm,
    )
    t_prep = time.perf_counter() - t0
    t0 = time.perf_counter()
    tab = roi_noise_table(
        v0,
        breast,
        iterations=(0, 10, 40),
        n_rois=10,
        roi_px=100,
        margin_mm=3.0,
        seed=roi_seed,
        kappa=q.denoise_kappa,
        noise_sigma=sigma,
        spacing_mm=ct.spacing_mm,
        reference=clean.values,
    )
    x_mm = ct.origin_mm[2] + ct.spacing_mm[2] * np.arange(ct.shape[2])
    sig_ct = noise_sigma(x_mm, ct.metadata["breast_length_mm"], p)
    tab["roi_slice_x_mm"] = [float(x_mm[r["slice"]]) for r in tab["rois"]]
    tab["simulated_noise_sigma_at_rois"] = [float(sig_ct[r["slice"]]) for r in tab["rois"]]
    return {
        **_subject_header(name, volume_ml, gf, seed, ct_seed, ct),
        "table": tab,
        "timing_s": {"prepare": t_prep, "table": time.perf_counter() - t0},
    }


def _true_cupping(ct):
    """The simulator's cupping a x² + b x as a polynomial in r (mm), [c2, c1, 0]."""
    md = ct.metadata
    a, b = md["params"]["cupping_coeffs"]
    radius = max(r for r in md["slice_radius_mm"] if r)
    s = md["params"]["cupping_x_edge"] / radius
    return [a * s * s, b * s, 0.0]


def _excluded_subjects(names, reason: str) -> list[dict]:
    """SUBJECTS not in ``names`` (with ``reason``), and names that are no subject."""
    known = [s[0] for s in SUBJECTS]
    out = [{"case": n, "reason": reason} for n in known if n not in names]
    out += [{"case": n, "reason": "unknown subject name: not run"} for n in names if n not in known]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the JSON here too")
    ap.add_argument("--subjects", nargs="*", help="subset of subject names")
    ap.add_argument("--variants", action="store_true", help="also run the variants")
    ap.add_argument("--roi-noise", action="store_true", help="only the seed's Table 2 (ROI noise)")
    args = ap.parse_args(argv)
    header = record_header(argv, script=__file__)
    if args.roi_noise:
        names = args.subjects or ["medium"]
        why = "not in --subjects" if args.subjects else "--roi-noise runs 'medium' by default"
        doc = {
            "benchmark": "segmentation_roi_noise",
            **header,
            "excluded": _excluded_subjects(names, why)
            + (
                [{"case": "variants", "reason": "--variants is ignored with --roi-noise"}]
                if args.variants
                else []
            ),
            "seed_table2": SEED_TABLE2,
            "seed_relative": [m / SEED_TABLE2["mean"][0] for m in SEED_TABLE2["mean"]],
            "subjects": [run_roi_noise(*s) for s in SUBJECTS if s[0] in names],
        }
        if args.out:
            atomic_write_json(args.out, doc)
        print(json_dumps(doc))
        return
    subjects = [s for s in SUBJECTS if not args.subjects or s[0] in args.subjects]
    excluded = _excluded_subjects(args.subjects or [s[0] for s in SUBJECTS], "not in --subjects")
    if not args.variants:
        excluded += [{"case": f"variant {v}", "reason": "--variants not given"} for v in VARIANTS]
    doc = {
        "benchmark": "segmentation",
        **header,
        "excluded": excluded,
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
