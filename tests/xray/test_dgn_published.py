"""phantomgen's own Monte Carlo DgN table against a handful of published conversion factors.

The full comparison is ``python benchmarks/dgn_published.py`` (``benchmarks/results/
dgn_published.json``, ``docs/dosimetry.md`` "Against published conversion factors"); the
published numbers and where they were found are listed there.  Here:

* Dance et al. 2000 (Phys Med Biol 45:3225) g-factors, 50 % glandular, mGy/mGy per incident air
  kerma at the top surface (no backscatter) — the same normalization as our DgN, so no unit
  conversion.  Values as transcribed in a public GitHub file (see the benchmark's SOURCES).
  Ours: the table's spectral DgN for SpekPy Mo/Mo (30 µm Mo, 0.5 mm Be, 28 kVp) hardened with Al
  until our Beer–Lambert first HVL equals the tabulated HVL.
* Dance et al. 2000 s-factor for W/Rh, 1.042 (same source), as g(HVL) · s against our DgN of
  the W/Rh 28 kVp preset.

Tolerances, measured first (benchmark run of the shipped table):

* **3 cm breasts agree**: measured |diff| 0.6–2.2 % over all seven HVLs; asserted |diff| ≤ 3 %
  (the measured maximum plus 0.8 %, the table's documented interpolation error, which also
  covers its ~0.2 % statistical error).
* **4–8 cm breasts do not**: ours exceeds Dance's g by +3 to +15 %, more for thicker breasts
  (a finding, not a tolerance).  Each point is pinned to its measured difference ± 1.5
  percentage points: 0.8 (interpolation between the 10 mm grid points) + 3 × 0.2 (statistical
  error of a spectral DgN), rounded up.  A change of the table or of the spectra that moves a
  point by more must be looked at and the docs updated.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from phantomgen.xray import dosimetry as dos
from phantomgen.xray.spectra import (
    AL_DENSITY_G_CM3,
    PRESETS,
    SpectrumSpec,
    hvl_from_fluence,
    make_spectrum,
)

ROOT = Path(__file__).resolve().parents[2]

#: (HVL mm Al, thickness cm, Dance 2000 g) at 3 cm, all within THIN_TOL_PCT.
THIN = [(0.30, 3.0, 0.274), (0.40, 3.0, 0.342), (0.50, 3.0, 0.406), (0.60, 3.0, 0.466)]
THIN_TOL_PCT = 3.0

#: (HVL mm Al, thickness cm, Dance 2000 g, measured diff %) where ours is higher.
BAND = [
    (0.50, 4.5, 0.285, 4.41),
    (0.40, 5.0, 0.209, 7.44),
    (0.30, 6.0, 0.135, 11.48),
    (0.60, 6.0, 0.261, 5.41),
    (0.40, 8.0, 0.126, 13.05),
]
BAND_TOL_PP = 1.5

#: W/Rh 28 kVp preset, 5 cm: Dance g at 0.45 and 0.50 mm Al (5 cm) and s(W/Rh).
G_5CM_045, G_5CM_050, S_W_RH = 0.232, 0.258, 1.042
W_RH_5CM_DIFF_PCT = 8.00


def _mo_mo_at_hvl(hvl):
    import xraydb

    s = make_spectrum(SpectrumSpec("Mo", "Mo", 0.030, 28.0))
    e, f = s.energies_kev, s.fluence
    mu = np.asarray(xraydb.material_mu("Al", e * 1e3, density=AL_DENSITY_G_CM3)) / 10.0
    lo, hi = 0.0, 4.0
    assert hvl_from_fluence(e, f) < hvl < hvl_from_fluence(e, f * np.exp(-mu * hi))
    while hi - lo > 1e-6:
        mid = 0.5 * (lo + hi)
        if hvl_from_fluence(e, f * np.exp(-mu * mid)) < hvl:
            lo = mid
        else:
            hi = mid
    return e, f * np.exp(-mu * 0.5 * (lo + hi))


def _ours_g(hvl, t_cm):
    e, f = _mo_mo_at_hvl(hvl)
    return dos.spectral_dgn(e, f, 10.0 * t_cm, 0.5)


def _pct(ours, published):
    return 100.0 * (ours / published - 1.0)


@pytest.mark.parametrize(("hvl", "t_cm", "g"), THIN)
def test_thin_breasts_agree_with_dance_g(hvl, t_cm, g):
    d = _pct(_ours_g(hvl, t_cm), g)
    assert abs(d) <= THIN_TOL_PCT, f"HVL {hvl}, {t_cm} cm: ours vs Dance g {d:+.2f} %"


@pytest.mark.parametrize(("hvl", "t_cm", "g", "measured"), BAND)
def test_thicker_breasts_exceed_dance_g_by_the_measured_amount(hvl, t_cm, g, measured):
    d = _pct(_ours_g(hvl, t_cm), g)
    assert abs(d - measured) <= BAND_TOL_PP, (
        f"HVL {hvl}, {t_cm} cm: ours vs Dance g {d:+.2f} %, measured {measured:+.2f} % "
        f"(update benchmarks/results/dgn_published.json and docs/dosimetry.md if intended)"
    )


def test_excess_over_dance_grows_with_thickness():
    hvl, cols = 0.40, {3.0: 0.342, 5.0: 0.209, 8.0: 0.126}
    d = [_pct(_ours_g(hvl, t), g) for t, g in cols.items()]
    assert d[0] < d[1] < d[2]
    assert d[2] - d[0] > 8.0  # measured 11.9 percentage points


def test_w_rh_preset_against_dance_g_times_s():
    s = make_spectrum(PRESETS["W/Rh"])
    hvl = s.hvl_mm_al
    assert 0.45 < hvl < 0.50  # 0.458 measured
    g = float(np.interp(hvl, [0.45, 0.50], [G_5CM_045, G_5CM_050]))
    d = _pct(dos.spectral_dgn(s.energies_kev, s.fluence, 50.0, 0.5), g * S_W_RH)
    assert abs(d - W_RH_5CM_DIFF_PCT) <= BAND_TOL_PP, f"W/Rh 28 kVp, 5 cm: {d:+.2f} %"


def test_provenance_is_json_ready_and_says_own_monte_carlo():
    p = dos.DGN_TABLE_PROVENANCE
    assert json.loads(json.dumps(p)) == p
    assert "own Monte Carlo" in p["origin"] and "not a published" in p["origin"]
    assert p["seed"] == dos.load_dgn_table().seed
    cmp_ = p["comparison_with_published"]
    # the quoted figures are the committed benchmark's, recomputed from its per-point rows
    bench = json.loads((ROOT / cmp_["results"]).read_text(encoding="utf-8"))
    for key in ("dance2000_g", "dance_s", "dance_g_times_s"):
        s = cmp_[key]
        diff = np.array([row["diff_pct"] for row in bench["comparisons"][key]])
        assert s["n"] == diff.size
        assert s["median_diff_pct"] == pytest.approx(np.median(diff), abs=0.01)  # 2 decimals
        assert s["median_abs_diff_pct"] == pytest.approx(np.median(np.abs(diff)), abs=0.01)
        assert s["max_abs_diff_pct"] == pytest.approx(np.abs(diff).max(), abs=0.01)
        assert s["diff_pct_range"] == pytest.approx([diff.min(), diff.max()], abs=0.01)
    # and the points pinned above are the benchmark's measured differences
    rows = {(r["hvl_mm_al"], r["thickness_cm"]): r for r in bench["comparisons"]["dance2000_g"]}
    for hvl, t_cm, g, measured in BAND:
        assert rows[(hvl, t_cm)]["published"] == g
        assert rows[(hvl, t_cm)]["diff_pct"] == pytest.approx(measured, abs=0.005)
