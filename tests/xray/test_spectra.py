"""Tests for phantomgen.xray.spectra (SpekPy spectra, HVL, air kerma, rebinning)."""

import math

import numpy as np
import pytest

from phantomgen.xray import spectra
from phantomgen.xray.spectra import (
    MUEN_AIR_NIST,
    PRESETS,
    Spectrum,
    SpectrumSpec,
    air_kerma_from_fluence,
    hvl_from_fluence,
    make_spectrum,
    muen_rho_air,
    rebin_fluence,
)

RH_K_EDGE_KEV = 23.22  # xraydb.xray_edge("Rh", "K") = 23220 eV


# --- spec validation (no SpekPy call) ----------------------------------------------------------


def test_default_spec_is_the_w_rh_preset():
    assert SpectrumSpec() == PRESETS["W/Rh"]
    assert SpectrumSpec().label == "W/Rh 28 kVp"
    assert hash(SpectrumSpec()) == hash(PRESETS["W/Rh"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"target": "Cu"}, "unknown target 'Cu'"),
        ({"kvp": 80.0}, "outside the mammography range"),
        ({"kvp": 15.0}, "outside the mammography range"),
        ({"bin_kev": 0.25}, "bin_kev=0.25 must be within 0.5–1.0"),
        ({"bin_kev": 2.0}, "rebin"),
        ({"filter_mm": -0.05}, "filter_mm must be a finite thickness"),
        ({"filter_material": ""}, "filter_material must be a material name"),
        ({"extra_filters": [("Be", 0.5)]}, "tuple of \\(material, mm\\) tuples"),
        ({"extra_filters": (("Be", float("nan")),)}, "thickness of 'Be'"),
        ({"air_mm": -1.0}, "air_mm"),
        ({"anode_angle_deg": 0.0}, "anode_angle_deg"),
    ],
)
def test_bad_specs_name_problem_and_fix(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpectrumSpec(**kwargs)


def test_unknown_filter_material_is_a_clear_error():
    with pytest.raises(ValueError, match="does not know the filter material 'Unobtainium'"):
        make_spectrum(SpectrumSpec(filter_material="Unobtainium"))
    with pytest.raises(TypeError, match="SpectrumSpec"):
        make_spectrum({"target": "W"})


def test_filters_maps_aliases_and_appends_air():
    spec = SpectrumSpec(extra_filters=(("Be", 0.5), ("PMMA", 2.5)), air_mm=650.0)
    assert spec.filters() == (("Rh", 0.05), ("Be", 0.5), ("Perspex", 2.5), ("Air", 650.0))


# --- physics ----------------------------------------------------------------------------------


def test_w_rh_28_hvl_realistic_and_methods_agree():
    # Published W/Rh 28 kVp, 50 µm Rh: ~0.45–0.55 mm Al (e.g. Dance et al. 2000, PMB 45:3225,
    # typical HVLs; the higher end includes the compression paddle).
    s = make_spectrum()
    assert 0.44 <= s.spekpy_hvl_mm_al <= 0.55
    assert 0.44 <= s.hvl_mm_al <= 0.55
    assert abs(s.hvl_mm_al / s.spekpy_hvl_mm_al - 1) < 0.03
    paddle = make_spectrum(SpectrumSpec(extra_filters=(("Be", 0.5), ("PMMA", 2.5))))
    assert paddle.hvl_mm_al > s.hvl_mm_al
    assert 0.47 <= paddle.hvl_mm_al <= 0.56


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_build_and_hvls_agree(name):
    s = make_spectrum(PRESETS[name])
    assert s.spec == PRESETS[name]
    assert s.energies_kev.shape == s.fluence.shape and s.fluence.sum() > 0
    assert np.all(s.fluence >= 0)
    np.testing.assert_allclose(np.diff(s.energies_kev), s.bin_kev)
    assert 0.2 < s.hvl_mm_al < 0.7
    rep = s.hvl_report()
    assert abs(rep["rel_diff"]) < 0.03
    # our kerma uses NIST μen/ρ, SpekPy's default uses PENELOPE-based μen/ρ: a few % apart
    ratio = s.air_kerma_ugy_per_mas(1000.0) / s.spekpy_air_kerma_ugy_per_mas_1m
    assert abs(ratio - 1) < 0.04


@pytest.mark.parametrize("kvp, bin_kev", [(28.0, 0.5), (28.3, 1.0), (35.0, 0.5)])
def test_no_fluence_above_kvp(kvp, bin_kev):
    s = make_spectrum(SpectrumSpec(kvp=kvp, bin_kev=bin_kev))
    assert np.all(s.energies_kev + s.bin_kev / 2 <= kvp + 1e-9)
    assert s.energies_kev[-1] + s.bin_kev / 2 == pytest.approx(kvp)


def test_rh_k_edge_drop_in_w_rh():
    s = make_spectrum()
    e, f = s.energies_kev, s.fluence
    below = f[(e > RH_K_EDGE_KEV - 1.0) & (e < RH_K_EDGE_KEV)].mean()
    above = f[(e > RH_K_EDGE_KEV) & (e < RH_K_EDGE_KEV + 1.0)].mean()
    assert above < 0.1 * below
    # an Al filter has no edge there: the spectrum is smooth across 23.2 keV
    a = make_spectrum(PRESETS["W/Al"])
    e, f = a.energies_kev, a.fluence
    assert f[(e > 23.2) & (e < 24.2)].mean() > 0.8 * f[(e > 22.2) & (e < 23.2)].mean()


def test_mean_energy_increases_with_kvp():
    import spekpy

    means = [make_spectrum(SpectrumSpec(kvp=k)).mean_energy_kev for k in (24, 28, 32, 36)]
    assert np.all(np.diff(means) > 0)
    # the fluence-weighted mean energy of SpekPy's own spectrum (18.64 keV at 28 kVp)
    sp = spekpy.Spek(kvp=28.0, th=12.0, targ="W", dk=0.5).filter("Rh", 0.05).filter("Be", 0.5)
    assert means[1] == pytest.approx(sp.get_emean(), rel=1e-9)


def test_cached_deterministic_and_read_only():
    a = make_spectrum(SpectrumSpec())
    b = make_spectrum(SpectrumSpec())
    assert a is b
    spectra._make_spectrum_cached.cache_clear()
    c = make_spectrum(SpectrumSpec())
    np.testing.assert_array_equal(a.fluence, c.fluence)
    with pytest.raises(ValueError):
        a.fluence[0] = 1.0


def test_units_photons_per_mm2_at_1m():
    spec = SpectrumSpec()
    import spekpy

    s = make_spectrum(spec)
    sp = spekpy.Spek(kvp=28.0, th=12.0, targ="W", dk=0.5).filter("Rh", 0.05).filter("Be", 0.5)
    assert s.distance_mm == 1000.0
    assert s.total_fluence == pytest.approx(sp.get_flu() / 100.0, rel=1e-12)


# --- distance, kerma, rebinning ----------------------------------------------------------------


def test_inverse_square():
    s = make_spectrum()
    near = s.at_distance(650.0)
    np.testing.assert_allclose(near.fluence, s.fluence * (1000.0 / 650.0) ** 2, rtol=1e-12)
    assert near.distance_mm == 650.0
    assert near.air_kerma_ugy_per_mas() == pytest.approx(s.air_kerma_ugy_per_mas(650.0))
    assert s.air_kerma_ugy_per_mas(2000.0) == pytest.approx(s.air_kerma_ugy_per_mas() / 4)
    np.testing.assert_allclose(near.at_distance(1000.0).fluence, s.fluence, rtol=1e-12)
    assert near.mean_energy_kev == pytest.approx(s.mean_energy_kev)
    assert near.hvl_mm_al == pytest.approx(s.hvl_mm_al, rel=1e-6)
    with pytest.raises(ValueError, match="distance_mm"):
        s.at_distance(0.0)


def _rebin_slow(e, f, w, new_w):
    """Obviously-correct reference: share each old bin by overlap length."""
    lo0 = e[0] - w / 2
    m = math.ceil((e[-1] + w / 2 - lo0) / new_w - 1e-9)
    out = np.zeros(m)
    for ei, fi in zip(e, f, strict=True):
        a, b = ei - w / 2, ei + w / 2
        for j in range(m):
            c, d = lo0 + j * new_w, lo0 + (j + 1) * new_w
            overlap = max(0.0, min(b, d) - max(a, c))
            out[j] += fi * overlap / w
    return lo0 + new_w * (np.arange(m) + 0.5), out


@pytest.mark.parametrize("new_bin", [0.5, 0.75, 1.0, 2.5])
def test_rebin_preserves_total_and_matches_reference(new_bin):
    s = make_spectrum()
    before = s.fluence.copy()
    e, f = rebin_fluence(s.energies_kev, s.fluence, s.bin_kev, new_bin)
    assert f.sum() == pytest.approx(s.fluence.sum(), rel=1e-12)
    e_ref, f_ref = _rebin_slow(s.energies_kev, s.fluence, s.bin_kev, new_bin)
    np.testing.assert_allclose(e, e_ref)
    np.testing.assert_allclose(f, f_ref, rtol=1e-10, atol=1e-9 * f.max())
    np.testing.assert_array_equal(s.fluence, before)  # input untouched


def test_rebin_spectrum_half_to_one_kev():
    s = make_spectrum()
    r = s.rebin(1.0)
    assert r.bin_kev == 1.0 and r.total_fluence == pytest.approx(s.total_fluence)
    np.testing.assert_allclose(np.diff(r.energies_kev), 1.0)
    assert r.mean_energy_kev == pytest.approx(s.mean_energy_kev, abs=0.05)
    direct = make_spectrum(SpectrumSpec(bin_kev=1.0))
    assert r.total_fluence == pytest.approx(direct.total_fluence, rel=0.01)
    with pytest.raises(ValueError, match="finer"):
        s.rebin(0.25)


# --- the pieces of our Beer–Lambert HVL --------------------------------------------------------


def test_muen_air_reproduces_nist_nodes_and_checks_range():
    table = np.asarray(MUEN_AIR_NIST)
    keep = table[:, 0] != 3.2029
    np.testing.assert_allclose(muen_rho_air(table[keep, 0]), table[keep, 1], rtol=1e-12)
    assert muen_rho_air(3.2) < muen_rho_air(3.21)  # Ar K edge
    with pytest.raises(ValueError, match="1.0–150.0 keV"):
        muen_rho_air([0.5])


def test_hvl_monoenergetic_is_ln2_over_mu():
    mu = spectra._mu_al_per_mm([20.0])
    hvl = hvl_from_fluence([20.0], [1.0])
    assert hvl == pytest.approx(math.log(2) / mu[0], rel=1e-6)
    # xraydb Al at 20 keV: μ/ρ ≈ 3.44 cm²/g (NIST 3.441) → HVL ≈ 0.746 mm
    assert hvl == pytest.approx(0.746, rel=0.02)


def test_hvl_two_energies_solves_kerma_half():
    e = np.array([15.0, 25.0])
    phi = np.array([1.0, 3.0])
    mu = np.array([1.0, 0.3])
    t = hvl_from_fluence(e, phi, mu_per_mm=mu)
    w = phi * e * muen_rho_air(e)
    assert np.sum(w * np.exp(-mu * t)) / w.sum() == pytest.approx(0.5, abs=1e-6)
    with pytest.raises(ValueError, match="no air kerma"):
        hvl_from_fluence(e, [0.0, 0.0], mu_per_mm=mu)


def test_air_kerma_monoenergetic_by_hand():
    # 1e6 photons/mm² at 20 keV: K = Φ E μen/ρ = 1e8 cm⁻² · 20 keV · 0.5389 cm²/g
    k = air_kerma_from_fluence([20.0], [1e6])
    expected = 1e8 * 20.0 * 1.602176634e-16 * 0.5389 * 1e3 * 1e6
    assert k == pytest.approx(expected, rel=1e-12)


def test_spectrum_validates_arrays():
    spec = SpectrumSpec()
    with pytest.raises(ValueError, match="\\(k,\\)"):
        Spectrum(np.zeros(3), np.zeros(4), spec, 0.5)
    with pytest.raises(ValueError, match="≥ 0"):
        Spectrum(np.array([10.0]), np.array([-1.0]), spec, 0.5)
