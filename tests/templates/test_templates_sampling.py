"""Tests for templates.sampling: joint size-density draws for virtual cohorts."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from templates.sampling import (
    BIRADS_VGF_BOUNDS,
    DEFAULT_MODEL,
    SizeDensity,
    SizeDensityModel,
    birads_category,
    draw_size_density,
    draw_size_density_arrays,
    population_summary,
)

WIDE = dict(volume_range_ml=(1.0, 1e5), vgf_range=(1e-4, 0.999))


@pytest.fixture(scope="module")
def wide_summary():
    """200k draws with the truncation made negligible: the untruncated model."""
    return population_summary(draw_size_density(20240601, 200_000, **WIDE))


def _truncated_lognormal_cdf(x, mu, sigma, lo, hi):
    f = lambda t: stats.norm.cdf((np.log(t) - mu) / sigma)  # noqa: E731
    return (f(np.clip(x, lo, hi)) - f(lo)) / (f(hi) - f(lo))


# --- calibration -----------------------------------------------------------------------------


def test_default_model_parameters_are_the_closed_form_fit():
    m = DEFAULT_MODEL
    assert m.mu_ln_volume == pytest.approx(math.log(886.0))
    assert m.sigma_ln_volume == pytest.approx(math.log(1277 / 587) / (2 * 0.6744897502))
    assert m.sigma_ln_vgf == pytest.approx(math.log(0.45 / 0.27) / (1.6448536270 - 0.8416212336))
    assert m.mu_ln_vgf == pytest.approx(math.log(0.27) - 0.8416212336 * m.sigma_ln_vgf)
    # the numbers quoted in the module docstring
    assert (m.mu_ln_volume, m.sigma_ln_volume) == pytest.approx((6.786717, 0.576172), abs=1e-6)
    assert (m.mu_ln_vgf, m.sigma_ln_vgf) == pytest.approx((-1.844573, 0.635962), abs=1e-6)
    assert m.rho == -0.5
    # the log-normal through the 80th/95th percentiles reproduces Yaffe's mean (19.3 %) unfitted
    assert math.exp(m.mu_ln_vgf + m.sigma_ln_vgf**2 / 2) == pytest.approx(0.193, abs=0.002)


def test_wide_ranges_reproduce_calibration_targets(wide_summary):
    s = wide_summary
    assert s["n"] == 200_000
    assert s["volume_ml_median"] == pytest.approx(886.0, rel=0.02)
    assert s["volume_ml_q1"] == pytest.approx(587.0, rel=0.03)
    assert s["volume_ml_q3"] == pytest.approx(1277.0, rel=0.03)
    assert s["vgf_p80"] == pytest.approx(0.27, abs=0.01)
    assert s["vgf_p95"] == pytest.approx(0.45, abs=0.015)
    assert s["vgf_mean"] == pytest.approx(0.19, abs=0.015)
    assert s["log_pearson"] == pytest.approx(DEFAULT_MODEL.rho, abs=0.02)
    spearman = 6 / math.pi * math.asin(DEFAULT_MODEL.rho / 2)  # bivariate normal
    assert s["log_spearman"] == pytest.approx(spearman, abs=0.02)
    assert sum(s["birads_counts"].values()) == 200_000
    assert set(s["birads_counts"]) == set("abcd")


def test_category_shares_match_the_model(wide_summary):
    m = DEFAULT_MODEL
    cdf = lambda g: stats.norm.cdf((math.log(g) - m.mu_ln_vgf) / m.sigma_ln_vgf)  # noqa: E731
    share = {
        c: cdf(min(hi, 0.999)) - cdf(max(lo, 1e-4)) for c, (lo, hi) in BIRADS_VGF_BOUNDS.items()
    }
    total = sum(share.values())
    for c, count in wide_summary["birads_counts"].items():
        assert count / 200_000 == pytest.approx(share[c] / total, abs=0.005)


# --- truncation, not clipping ----------------------------------------------------------------


def test_default_ranges_are_respected_without_piling_on_bounds():
    vol, g = draw_size_density_arrays(7, 100_000)
    assert vol.min() >= 200.0 and vol.max() <= 2000.0
    assert g.min() >= 0.05 and g.max() <= 0.60
    # a clip would put ~8 % of volumes at 2000 mL and ~2 % of VGFs at 0.6; the
    # truncated density there is ~1e-4 per mL (per 0.001 VGF)
    assert np.mean(vol > 1999.0) < 1e-3
    assert np.mean(vol < 201.0) < 1e-3
    assert np.mean(g > 0.599) < 1e-3
    assert np.mean(g < 0.051) < 5e-3
    assert len(np.unique(vol)) == vol.size


def test_vgf_given_category_is_the_exact_truncated_lognormal():
    m = DEFAULT_MODEL
    _, g = draw_size_density_arrays(3, 20_000, birads="c", volume_range_ml=(1e-3, 1e7))
    cdf = lambda x: _truncated_lognormal_cdf(x, m.mu_ln_vgf, m.sigma_ln_vgf, 0.075, 0.155)  # noqa: E731
    assert stats.kstest(g, cdf).pvalue > 0.01


def test_fast_sampler_matches_naive_joint_rejection():
    """Slow, obviously correct reference: bivariate normal draws, reject outside the box."""
    m = DEFAULT_MODEL
    cov = [
        [m.sigma_ln_volume**2, m.rho * m.sigma_ln_volume * m.sigma_ln_vgf],
        [m.rho * m.sigma_ln_volume * m.sigma_ln_vgf, m.sigma_ln_vgf**2],
    ]
    x = np.exp(
        np.random.default_rng(11).multivariate_normal(
            [m.mu_ln_volume, m.mu_ln_vgf], cov, size=400_000
        )
    )
    inside = (x[:, 0] >= 200) & (x[:, 0] <= 2000) & (x[:, 1] >= 0.035) & (x[:, 1] < 0.075)
    ref = x[inside][:20_000]
    assert len(ref) == 20_000
    vol, g = draw_size_density_arrays(12, 20_000, birads="b", vgf_range=(0.01, 0.6))
    assert stats.ks_2samp(vol, ref[:, 0]).pvalue > 0.01
    assert stats.ks_2samp(g, ref[:, 1]).pvalue > 0.01


# --- conditioning on BI-RADS -----------------------------------------------------------------


def test_conditioning_gives_only_that_category_and_smaller_denser_breasts():
    means = []
    for c in "abcd":
        draws = draw_size_density(5, 5_000, birads=c, vgf_range=(0.01, 0.6))
        assert {d.birads for d in draws} == {c}
        lo, hi = BIRADS_VGF_BOUNDS[c]
        g = np.array([d.glandular_fraction for d in draws])
        assert g.min() >= max(lo, 0.01) and g.max() < hi and g.max() <= 0.6
        means.append(np.mean([d.volume_ml for d in draws]))
    assert all(a > b for a, b in zip(means, means[1:], strict=False)), means


def test_tuple_of_categories_and_case():
    draws = draw_size_density(8, 4_000, birads=("c", "A"), vgf_range=(0.01, 0.6))
    counts = population_summary(draws)["birads_counts"]
    assert counts["b"] == counts["d"] == 0 and counts["a"] > 0 and counts["c"] > counts["a"]
    merged = draw_size_density(8, 2_000, birads=("d", "c"))  # adjacent: one merged interval
    assert {d.birads for d in merged} == {"c", "d"}


# --- determinism and the return type ---------------------------------------------------------


def test_same_seed_same_values_different_seed_different():
    a = draw_size_density(42, 50)
    assert a == draw_size_density(42, 50)
    assert a != draw_size_density(43, 50)
    assert draw_size_density(42, 50, birads="d") == draw_size_density(42, 50, birads="d")
    # the sample stream does not depend on n
    assert draw_size_density(42, 5) == a[:5]
    assert draw_size_density(42) == a[0]


def test_generator_seed_is_used_and_advanced():
    rng = np.random.default_rng(9)
    first, second = draw_size_density(rng, 3), draw_size_density(rng, 3)
    assert first != second
    assert first == draw_size_density(np.random.default_rng(9), 3)


def test_single_draw_is_a_frozen_consistent_record():
    p = draw_size_density(0)
    assert isinstance(p, SizeDensity)
    assert isinstance(p.volume_ml, float) and isinstance(p.birads, str)
    assert p.birads == birads_category(p.glandular_fraction)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.volume_ml = 1.0
    many = draw_size_density(0, 3)
    assert isinstance(many, list) and len(many) == 3


def test_custom_model():
    indep = SizeDensityModel(math.log(500.0), 0.3, math.log(0.2), 0.4, 0.0)
    s = population_summary(draw_size_density(1, 20_000, model=indep, **WIDE))
    assert s["volume_ml_median"] == pytest.approx(500.0, rel=0.02)
    assert abs(s["log_pearson"]) < 0.03


# --- birads_category -------------------------------------------------------------------------


def test_birads_category_boundaries():
    assert birads_category(0.0) == "a"
    assert birads_category(0.0349999) == "a"
    assert birads_category(0.035) == "b"
    assert birads_category(0.0749999) == "b"
    assert birads_category(0.075) == "c"
    assert birads_category(0.155) == "d"
    assert birads_category(1.0) == "d"
    assert type(birads_category(0.2)) is str
    out = birads_category(np.array([[0.01, 0.05], [0.1, 0.5]]))
    assert out.shape == (2, 2) and out.tolist() == [["a", "b"], ["c", "d"]]


def test_birads_bounds_tile_zero_to_one():
    edges = [BIRADS_VGF_BOUNDS[c] for c in "abcd"]
    assert edges[0][0] == 0.0 and edges[-1][1] == 1.0
    assert all(a[1] == b[0] for a, b in zip(edges, edges[1:], strict=False))
    assert [e[1] for e in edges[:3]] == [0.035, 0.075, 0.155]


@pytest.mark.parametrize("bad", [19.0, -0.1, float("nan")])
def test_birads_category_rejects_non_fractions(bad):
    with pytest.raises(ValueError, match="fraction in"):
        birads_category(bad)


# --- validation ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        (dict(birads="e"), "unknown BI-RADS category 'e'"),
        (dict(birads=("c", "x")), "unknown BI-RADS category 'x'"),
        (dict(birads=()), "birads is empty"),
        (dict(n=0), "n must be >= 1"),
        (dict(n=-3), "n must be >= 1"),
        (dict(volume_range_ml=(2000.0, 200.0)), "volume_range_ml is empty"),
        (dict(vgf_range=(0.3, 0.3)), "vgf_range is empty"),
        (dict(vgf_range=(0.1, 1.5)), "vgf_range must lie within"),
        (dict(volume_range_ml=(-5.0, 100.0)), "volume_range_ml must lie within"),
        (dict(vgf_range=(float("nan"), 0.5)), "must not contain NaN"),
        (dict(vgf_range=(0.5,)), "must be a (lo, hi) pair"),
        (dict(birads="a"), "do not intersect vgf_range"),
        (dict(birads="d", vgf_range=(0.05, 0.155)), "do not intersect vgf_range"),
        (dict(volume_range_ml=(1e5, 1e6)), "negligible share"),
    ],
)
def test_bad_inputs_raise_value_error(kwargs, fragment):
    kwargs = {"n": 10, **kwargs}
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        draw_size_density(0, **kwargs)


def test_bad_types_raise_type_error():
    with pytest.raises(TypeError, match="seed must be an int"):
        draw_size_density(None)
    with pytest.raises(TypeError, match="n must be an int"):
        draw_size_density(0, 2.5)


def test_bad_model_raises():
    with pytest.raises(ValueError, match="rho must lie strictly between"):
        SizeDensityModel(6.0, 0.5, -1.8, 0.6, -1.0)
    with pytest.raises(ValueError, match="sigma_ln_vgf must be > 0"):
        SizeDensityModel(6.0, 0.5, -1.8, 0.0, -0.5)


def test_population_summary_small_and_empty():
    s = population_summary(SizeDensity(500.0, 0.2, "d"))
    assert s["n"] == 1 and s["volume_ml_median"] == 500.0 and math.isnan(s["log_pearson"])
    assert s["birads_counts"] == {"a": 0, "b": 0, "c": 0, "d": 1}
    with pytest.raises(ValueError, match="at least one draw"):
        population_summary([])
