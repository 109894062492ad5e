"""Benchmark: phantomgen's own DgN table against published mammography dose conversion factors.

Usage::

    python benchmarks/dgn_published.py [--no-mc] [--mc-photons N] [--out FILE.json]

phantomgen's normalized glandular dose table (``phantomgen/xray/data/dgn_table.npz``) is the
output of **our own** Monte Carlo (``tools/build_dgn_table.py``, :mod:`phantomgen.xray.dosimetry`),
not a published table.  This script puts it next to the published numbers we could find, with
their source, and prints / writes the comparison (``benchmarks/results/dgn_published.json``).

Like with like
--------------
* Dance's protocol: MGD = K · g · c · s, K the incident air kerma at the top breast surface
  (no backscatter).  g (mGy/mGy) is tabulated against HVL (mm Al) and thickness for a 50 %
  glandular breast and Mo/Mo spectra; c converts to other glandularities (c = 1 at 50 %);
  s converts from Mo/Mo to other target/filter combinations (s = 1 for Mo/Mo).  Our DgN is
  also mGy of mean glandular dose per mGy of incident air kerma at the top surface without
  backscatter, so **g(HVL, T) is compared with our spectral DgN of a Mo/Mo spectrum of that
  HVL, T and 50 % glandularity** and g · s with our spectral DgN of the other spectrum at
  its own HVL.  No unit conversion is needed.  (Tables in mrad/R, e.g. Boone's, would be
  converted with 1 R = 8.76 mGy air kerma, 1 mrad = 0.01 mGy: DgN[mGy/mGy] =
  DgN[mrad/R] / 876; none were found, see ``NOT_FOUND``.)
* Mo/Mo spectrum of a given HVL: SpekPy Mo anode, 28 kVp, 12°, 30 µm Mo, 0.5 mm Be (the
  ``PRESETS["Mo/Mo"]`` spectrum, first HVL 0.28 mm Al by our Beer–Lambert), plus the
  aluminium thickness (found by bisection) that brings our Beer–Lambert first HVL
  (:func:`phantomgen.xray.spectra.hvl_from_fluence`) to the tabulated HVL.  The g-table
  does not say how its HVLs were produced, so the same is done from 25 and 31 kVp; the
  spread of the three is reported as ``spectral_shape_sensitivity``.
* Our s: s_ours(X, T) = DgN_ours(X, T, 50 %) / DgN_ours(Mo/Mo of the same HVL, T, 50 %),
  at T = 30–80 mm and a few kVp; its median and range are compared with Dance's single value.
* % difference = 100 (ours / published − 1).

Optional Monte Carlo diagnostic (default on, ``--no-mc`` skips it, ~15 s on one core):
fresh runs of :func:`phantomgen.xray.dosimetry.dgn_monoenergetic` (1 keV steps, 5 keV to the
kVp, kerma-weighted over the Mo/Mo spectrum as ``spectral_dgn`` does) at a few g-table points
with (a) the table's model (1.45 mm skin), (b) 4 mm skin and (c) a 5 mm adipose shell instead of
skin, to show how much of the difference a thicker outer layer would explain.

The record starts with the command line, a UTC timestamp and the environment
(``benchmarks/_env.py``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from _env import record_header  # noqa: E402

DEFAULT_OUT = HERE / "results" / "dgn_published.json"

# --------------------------------------------------------------------------- published data

#: Where each published number comes from.  ``found_in`` is what we could actually read here.
SOURCES = {
    "dance2000_g": {
        "citation": (
            "Dance D R, Skinner C L, Young K C, Beckett J R, Kotre C J 2000, 'Additional factors "
            "for the estimation of mean glandular breast dose using the UK mammography dosimetry "
            "protocol', Phys Med Biol 45:3225-3240, doi:10.1088/0031-9155/45/11/308: g-factors "
            "(mGy/mGy) for 50 % glandular breasts, HVL 0.30-0.60 mm Al, thickness 2-11 cm"
        ),
        "found_in": (
            "secondary transcription: a public GitHub file (Streamlit 'Calculadora de Dose "
            "Glandular Media (DGM)', Portuguese; dict g_values in calcular_fator_g, HVL rows "
            "0.30-0.60, columns 2, 3, 4, 4.5, 5, 6, 7, 8, 9, 10, 11 cm). The search index "
            "exposes the file only by id (37738014283; identical numbers in id 37166055870), not "
            "by repository and path. The file does not name Dance; the attribution rests on the "
            "table's layout (HVL 0.30-0.60, 2-11 cm including 4.5 cm), the same file's s-factors "
            "(Mo/Mo 1.000, Mo/Rh 1.017, Rh/Rh 1.061, Rh/Al 1.044, W/Rh 1.042) and glandularity "
            "tables for ages 40-49 and 50-64, which match the paper's abstract "
            "(https://eprints.ncl.ac.uk/94765: 50 % glandularity factors, extended to 11 cm, "
            "typical glandularities for ages 40-49 and 50-64)"
        ),
        "caveat": (
            "not checked against the paper itself; see g_table_smoothness for entries that "
            "break the table's smooth HVL dependence (possible transcription errors)"
        ),
    },
    "dance2000_s": {
        "citation": (
            "Dance et al. 2000, Phys Med Biol 45:3225 (as above): s-factors Mo/Mo 1.000, "
            "Mo/Rh 1.017, Rh/Rh 1.061, Rh/Al 1.044, W/Rh 1.042"
        ),
        "found_in": "the same public GitHub file as dance2000_g (dict alvo_filtro_options)",
        "caveat": "filter thicknesses are not given there; we use 25 µm Rh and 50 µm Rh (W/Rh)",
    },
    "dance2009_s": {
        "citation": (
            "Dance D R, Young K C, van Engen R E 2009, 'Further factors for the estimation of mean "
            "glandular dose using the United Kingdom, European and IAEA breast dosimetry "
            "protocols', Phys Med Biol 54:4361-4372, doi:10.1088/0031-9155/54/14/002: 'for the "
            "tungsten/silver target/filter combination [50-75 µm Ag], a single s-factor of 1.042 "
            "can be used'"
        ),
        "found_in": "abstract, https://peeref.com/works/14692734",
    },
}

#: Published tables searched for and not found (abstracts only) in this sandbox.
NOT_FOUND = [
    {
        "what": "Boone 1999 monoenergetic DgN(E) and spectral DgN tables",
        "citation": "Boone J M 1999, Radiology 213:23-37, doi:10.1148/radiology.213.1.r99oc3923",
        "found": (
            "abstract only (https://scilit.com/publications/32d16831dfed3020429d95308b4d00d5, "
            "http://radiology.rsnajnls.org/cgi/content/full/213/1/23): semicircular breast, 2-12 "
            "cm, 0-100 % glandular, skin 4-5 mm, 1e6 photons per 1 keV; no numbers"
        ),
    },
    {
        "what": "Boone 2002 DgN fit coefficients for Mo/Mo, Mo/Rh, Rh/Rh, W spectra",
        "citation": "Boone J M 2002, Med Phys 29:869",
        "found": "nothing beyond the citation",
    },
    {
        "what": "Nosratieh et al. 2015 DgN tables (W/Rh, W/Ag, ..., 3-8 cm, 0-100 %)",
        "citation": "Nosratieh A et al. 2015, Phys Med Biol 60:7179-7190",
        "found": (
            "abstract only (https://pmc.ncbi.nlm.nih.gov/articles/PMC4639529): computed from "
            "Boone's monoenergetic DgN, TASMICS W spectra, PMMA to vary HVL, glandularity 0, "
            "12.5, 25, 37.5, 50, 100 %, 3-8 cm; no table numbers retrievable"
        ),
    },
    {
        "what": "Dance 1990 g-factors (as a separate table) and Dance 2000 c-factors",
        "citation": "Dance D R 1990, Phys Med Biol 35:1211; Dance et al. 2000 (as above)",
        "found": (
            "no c-factor table: the only c data found are a third-party app's own cubic fits "
            "(not the published numbers), which are not used"
        ),
    },
]

#: Dance et al. 2000 g-factors (50 % glandular), see SOURCES["dance2000_g"].
G_HVL_MM_AL = (0.30, 0.35, 0.40, 0.45, 0.50, 0.55, 0.60)
G_THICKNESS_CM = (2.0, 3.0, 4.0, 4.5, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0)
G_TABLE = (
    (0.390, 0.274, 0.207, 0.183, 0.164, 0.135, 0.114, 0.098, 0.0859, 0.0763, 0.0687),
    (0.433, 0.309, 0.235, 0.208, 0.187, 0.154, 0.130, 0.112, 0.0981, 0.0873, 0.0783),
    (0.473, 0.342, 0.261, 0.232, 0.209, 0.172, 0.145, 0.126, 0.1106, 0.0986, 0.0887),
    (0.509, 0.374, 0.289, 0.258, 0.232, 0.192, 0.163, 0.140, 0.1233, 0.1096, 0.0988),
    (0.543, 0.406, 0.318, 0.285, 0.258, 0.214, 0.177, 0.154, 0.1357, 0.1207, 0.1088),
    (0.573, 0.437, 0.346, 0.311, 0.287, 0.236, 0.202, 0.175, 0.1543, 0.1375, 0.1240),
    (0.587, 0.466, 0.374, 0.339, 0.310, 0.261, 0.224, 0.195, 0.1723, 0.1540, 0.1385),
)

#: s-factors: (label, published s, source key, (target, filter, filter_mm), kVp values for ours).
S_FACTORS = (
    ("Mo/Rh", 1.017, "dance2000_s", ("Mo", "Rh", 0.025), (28.0, 30.0, 32.0)),
    ("Rh/Rh", 1.061, "dance2000_s", ("Rh", "Rh", 0.025), (28.0, 30.0, 32.0)),
    ("W/Rh", 1.042, "dance2000_s", ("W", "Rh", 0.050), (26.0, 28.0, 30.0, 32.0)),
    ("W/Ag", 1.042, "dance2009_s", ("W", "Ag", 0.050), (28.0, 30.0, 32.0)),
)
#: Rh/Al (s = 1.044) is listed by the source but not evaluated: its Al thickness is not given.

GLANDULAR_FRACTION = 0.5
MO_MO_KVP = 28.0  # the main Mo/Mo family; 25 and 31 kVp give the spectral-shape spread
MO_MO_FAMILIES_KVP = (25.0, 28.0, 31.0)
S_THICKNESS_MM = (30.0, 40.0, 50.0, 60.0, 70.0, 80.0)
MC_POINTS = tuple((h, t) for h in (0.30, 0.40, 0.50) for t in (30.0, 50.0, 70.0))
MC_MODELS = {
    "table_model_skin_1.45mm": {"skin_mm": 1.45, "skin": "skin"},
    "skin_4mm": {"skin_mm": 4.0, "skin": "skin"},
    "adipose_shell_5mm": {"skin_mm": 5.0, "skin": "adipose"},
}
#: |leave-one-out residual| above which a g-table entry is flagged as breaking smoothness.
SMOOTHNESS_FLAG_PCT = 2.0


# --------------------------------------------------------------------------- ours


def _spectrum(target, filt, mm, kvp):
    from phantomgen.xray.spectra import SpectrumSpec, make_spectrum

    return make_spectrum(SpectrumSpec(target, filt, float(mm), float(kvp)))


def mo_mo_at_hvl(hvl_mm_al, kvp=MO_MO_KVP):
    """(energies_kev, fluence, added_al_mm) of Mo/Mo at ``kvp`` hardened with Al to the HVL.

    None if the unfiltered spectrum's HVL already exceeds the target.
    """
    import numpy as np
    import xraydb

    from phantomgen.xray.spectra import AL_DENSITY_G_CM3, hvl_from_fluence

    s = _spectrum("Mo", "Mo", 0.030, kvp)
    e, f = s.energies_kev, s.fluence
    if hvl_from_fluence(e, f) > hvl_mm_al:
        return None
    mu = np.asarray(xraydb.material_mu("Al", e * 1e3, density=AL_DENSITY_G_CM3)) / 10.0
    lo, hi = 0.0, 1.0
    while hvl_from_fluence(e, f * np.exp(-mu * hi)) < hvl_mm_al:
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-6:
        mid = 0.5 * (lo + hi)
        if hvl_from_fluence(e, f * np.exp(-mu * mid)) < hvl_mm_al:
            lo = mid
        else:
            hi = mid
    t = 0.5 * (lo + hi)
    return e, f * np.exp(-mu * t), t


def our_dgn(energies, fluence, thickness_mm, glandular=GLANDULAR_FRACTION):
    from phantomgen.xray.dosimetry import spectral_dgn

    return spectral_dgn(energies, fluence, thickness_mm, glandular)


def pct(ours, published):
    return 100.0 * (ours / published - 1.0)


def g_published(hvl, thickness_cm):
    """Dance g at a tabulated thickness, linear in HVL between tabulated HVLs."""
    import numpy as np

    j = G_THICKNESS_CM.index(thickness_cm)
    return float(np.interp(hvl, G_HVL_MM_AL, [row[j] for row in G_TABLE]))


def compare_g():
    rows, spread = [], []
    for i, hvl in enumerate(G_HVL_MM_AL):
        fams = {kv: mo_mo_at_hvl(hvl, kv) for kv in MO_MO_FAMILIES_KVP}
        for j, t_cm in enumerate(G_THICKNESS_CM):
            pub = G_TABLE[i][j]
            vals = {kv: our_dgn(r[0], r[1], 10.0 * t_cm) for kv, r in fams.items() if r}
            ours = vals[MO_MO_KVP]
            rows.append(
                {
                    "quantity": "g (50 % glandular), Mo/Mo",
                    "hvl_mm_al": hvl,
                    "thickness_cm": t_cm,
                    "glandular_fraction": GLANDULAR_FRACTION,
                    "published": pub,
                    "ours": round(ours, 5),
                    "diff_pct": round(pct(ours, pub), 2),
                    "ours_spectrum": (
                        f"Mo/Mo 30 um Mo, 0.5 mm Be, {MO_MO_KVP:g} kVp + "
                        f"{fams[MO_MO_KVP][2]:.3f} mm Al"
                    ),
                    "source": "dance2000_g",
                }
            )
            if len(vals) > 1:
                v = list(vals.values())
                spread.append(
                    {
                        "hvl_mm_al": hvl,
                        "thickness_cm": t_cm,
                        "ours_by_kvp": {f"{k:g}": round(x, 5) for k, x in vals.items()},
                        "spread_pct_of_28kvp": round(100.0 * (max(v) - min(v)) / ours, 2),
                    }
                )
    return rows, spread


def g_table_smoothness():
    """Leave-one-out quadratic-in-HVL residual of the interior g-table entries, per thickness.

    Only the interior HVL rows (0.35-0.55) are checked: at 0.30 and 0.60 the left-out fit
    would be an extrapolation.
    """
    import numpy as np

    out = []
    h = np.array(G_HVL_MM_AL)
    for j, t_cm in enumerate(G_THICKNESS_CM):
        col = np.array([row[j] for row in G_TABLE])
        for i in range(1, h.size - 1):
            keep = np.arange(h.size) != i
            p = np.polyfit(h[keep], col[keep], 2)
            r = 100.0 * (col[i] / np.polyval(p, h[i]) - 1.0)
            if abs(r) > SMOOTHNESS_FLAG_PCT:
                out.append(
                    {
                        "hvl_mm_al": float(h[i]),
                        "thickness_cm": t_cm,
                        "published": float(col[i]),
                        "smooth_estimate": round(float(np.polyval(p, h[i])), 4),
                        "residual_pct": round(float(r), 2),
                    }
                )
    return out


def compare_s():
    import numpy as np

    rows_s, rows_gs = [], []
    for label, s_pub, src, (targ, filt, mm), kvps in S_FACTORS:
        ratios = []
        for kvp in kvps:
            sp = _spectrum(targ, filt, mm, kvp)
            hvl = sp.hvl_mm_al
            ref = mo_mo_at_hvl(hvl)
            for t in S_THICKNESS_MM:
                d_x = our_dgn(sp.energies_kev, sp.fluence, t)
                ratios.append(d_x / our_dgn(ref[0], ref[1], t))
                t_cm = t / 10.0
                if G_HVL_MM_AL[0] <= hvl <= G_HVL_MM_AL[-1] and t_cm in G_THICKNESS_CM:
                    pub = g_published(hvl, t_cm) * s_pub
                    rows_gs.append(
                        {
                            "quantity": f"g x s, {label}",
                            "spectrum": (f"{targ}/{filt} {1000 * mm:g} um, 0.5 mm Be, {kvp:g} kVp"),
                            "hvl_mm_al": round(hvl, 4),
                            "thickness_cm": t_cm,
                            "glandular_fraction": GLANDULAR_FRACTION,
                            "published": round(pub, 5),
                            "published_from": (
                                f"g({hvl:.3f} mm Al, {t_cm:g} cm) interpolated linearly in HVL "
                                f"x s = {s_pub}"
                            ),
                            "ours": round(d_x, 5),
                            "diff_pct": round(pct(d_x, pub), 2),
                            "source": f"dance2000_g + {src}",
                        }
                    )
        r = np.array(ratios)
        med = float(np.median(r))
        rows_s.append(
            {
                "quantity": f"s, {label}",
                "spectrum": f"{targ}/{filt} {1000 * mm:g} um, 0.5 mm Be, kVp {list(kvps)}",
                "thickness_mm": list(S_THICKNESS_MM),
                "glandular_fraction": GLANDULAR_FRACTION,
                "published": s_pub,
                "ours": round(med, 4),
                "ours_min": round(float(r.min()), 4),
                "ours_max": round(float(r.max()), 4),
                "diff_pct": round(pct(med, s_pub), 2),
                "diff_pct_range": [round(pct(r.min(), s_pub), 2), round(pct(r.max(), s_pub), 2)],
                "ours_definition": (
                    "DgN_ours(spectrum) / DgN_ours(Mo/Mo 28 kVp + Al of the same HVL), median "
                    "over the kVp values and 30-80 mm"
                ),
                "source": src,
            }
        )
    return rows_s, rows_gs


def mc_diagnostic(n_photons, seed=20250101):
    """Fresh MC spectral DgN at MC_POINTS for the three outer-layer models."""
    import numpy as np

    from phantomgen.xray.dosimetry import dgn_monoenergetic
    from phantomgen.xray.spectra import muen_rho_air

    out = []
    t0 = time.perf_counter()
    for hvl, t_mm in MC_POINTS:
        e, f, _ = mo_mo_at_hvl(hvl)
        sel = (e >= 5.0) & (f > 0)
        grid = np.arange(5.0, np.ceil(e[sel].max()) + 1.0)
        k = f[sel] * e[sel] * muen_rho_air(e[sel])
        pub = G_TABLE[G_HVL_MM_AL.index(hvl)][G_THICKNESS_CM.index(t_mm / 10.0)]
        row = {"hvl_mm_al": hvl, "thickness_mm": t_mm, "published": pub, "models": {}}
        for name, kw in MC_MODELS.items():
            r = dgn_monoenergetic(
                grid, t_mm, GLANDULAR_FRACTION, n_photons=n_photons, seed=seed, **kw
            )
            d = float(np.sum(np.interp(e[sel], grid, r.dgn) * k) / k.sum())
            sig = float(np.sqrt(np.sum((np.interp(e[sel], grid, r.dgn_sigma) * k) ** 2)) / k.sum())
            row["models"][name] = {
                "dgn": round(d, 5),
                "sigma_uncorrelated_bins": round(sig, 5),
                "diff_pct_vs_published": round(pct(d, pub), 2),
            }
        base = row["models"]["table_model_skin_1.45mm"]["dgn"]
        for name in MC_MODELS:
            row["models"][name]["ratio_to_table_model"] = round(
                row["models"][name]["dgn"] / base, 4
            )
        row["table_interpolated"] = round(our_dgn(e, f, t_mm), 5)
        out.append(row)
    return {
        "photons_per_energy": n_photons,
        "energies": "1 keV steps from 5 keV to the kVp, interpolated linearly onto the spectrum",
        "models": MC_MODELS,
        "points": out,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _summary(rows):
    import numpy as np

    d = np.array([r["diff_pct"] for r in rows])
    a = np.abs(d)
    return {
        "n": int(d.size),
        "median_diff_pct": round(float(np.median(d)), 2),
        "median_abs_diff_pct": round(float(np.median(a)), 2),
        "max_abs_diff_pct": round(float(a.max()), 2),
        "diff_pct_range": [round(float(d.min()), 2), round(float(d.max()), 2)],
    }


def _summary_by_thickness(rows):
    out = {}
    for t in G_THICKNESS_CM:
        sub = [r for r in rows if r["thickness_cm"] == t]
        out[f"{t:g} cm"] = _summary(sub)
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-mc", action="store_true", help="skip the Monte Carlo diagnostic")
    ap.add_argument("--mc-photons", type=int, default=20_000, help="photons per energy (MC)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output JSON")
    args = ap.parse_args(argv)
    header = record_header(argv, script=__file__, packages=("spekpy", "xraydb"))
    t0 = time.perf_counter()

    from phantomgen.xray.dosimetry import load_dgn_table

    tab = load_dgn_table()
    g_rows, spread = compare_g()
    s_rows, gs_rows = compare_s()
    flagged = g_table_smoothness()
    flagged_keys = {(f["hvl_mm_al"], f["thickness_cm"]) for f in flagged}
    g_clean = [r for r in g_rows if (r["hvl_mm_al"], r["thickness_cm"]) not in flagged_keys]
    g_2_8 = [r for r in g_rows if r["thickness_cm"] <= 8.0]

    record = {
        **header,
        "description": (
            "phantomgen's own Monte Carlo DgN table against published conversion factors "
            "(Dance et al. 2000 g and s, Dance et al. 2009 s); % diff = 100 (ours/published - 1)"
        ),
        "table": {
            "path": str(tab.path),
            "origin": "phantomgen Monte Carlo (tools/build_dgn_table.py), not a published table",
            "skin_mm": tab.skin_mm,
            "radius_mm": tab.radius_mm,
            "version": tab.version,
        },
        "units": (
            "g, g x s and DgN: mGy mean glandular dose per mGy incident air kerma at the top "
            "surface, no backscatter (no conversion needed; mrad/R would be divided by 876)"
        ),
        "sources": SOURCES,
        "not_found": NOT_FOUND,
        "comparisons": {"dance2000_g": g_rows, "dance_s": s_rows, "dance_g_times_s": gs_rows},
        "summary": {
            "dance2000_g": _summary(g_rows),
            "dance2000_g_2_to_8_cm": _summary(g_2_8),
            "dance2000_g_without_flagged_entries": _summary(g_clean),
            "dance2000_g_by_thickness": _summary_by_thickness(g_rows),
            "dance_s": _summary(s_rows),
            "dance_g_times_s": _summary(gs_rows),
        },
        "g_table_smoothness": {
            "method": (
                "per thickness, quadratic fit of g against HVL without the entry (interior HVL "
                "rows 0.35-0.55 only); entries whose value differs from the fit by more than "
                f"{SMOOTHNESS_FLAG_PCT} % are listed"
            ),
            "flagged": flagged,
        },
        "spectral_shape_sensitivity": {
            "what": (
                "our g-equivalent from Mo/Mo spectra of the same HVL made from 25, 28 and 31 kVp "
                "(+ Al); spread = (max - min) / value at 28 kVp"
            ),
            "max_spread_pct": max(s["spread_pct_of_28kvp"] for s in spread),
            "median_spread_pct": statistics.median(s["spread_pct_of_28kvp"] for s in spread),
            "points": spread,
        },
    }
    if not args.no_mc:
        record["model_sensitivity_mc"] = mc_diagnostic(args.mc_photons)
    record["seconds"] = round(time.perf_counter() - t0, 1)

    text = json.dumps(record, indent=1, ensure_ascii=False)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    return record


if __name__ == "__main__":
    main()
