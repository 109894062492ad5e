"""Tests for phantomgen.xray.detector: analytic slabs, compound-Poisson noise, blur, scatter,
grid."""

import math

import numpy as np
import pytest
import xraydb

from phantomgen.core.geometry import View
from phantomgen.xray import detector as det
from phantomgen.xray.materials import linear_attenuation_per_mm

E = np.arange(10.25, 28.0, 0.5)  # W/Rh-like range, 0.5 keV bins
W_KEV = 0.050


def toy_fluence(e=E):
    """A smooth positive spectrum, photons/mm² per bin (for 1 exposure)."""
    return 2e4 * np.exp(-0.5 * ((e - 19.0) / 3.0) ** 2)


def eta_reference(e_kev, t_um=200.0, rho=4.28):
    """Independent η: xraydb.material_mu for Se (1/cm) → 1 − exp(−μ t)."""
    return np.array(
        [
            1.0 - math.exp(-xraydb.material_mu("Se", ek * 1e3, density=rho) * t_um * 1e-4)
            for ek in e_kev
        ]
    )


# --------------------------------------------------------------------------- absorption


def test_eta_20kev_200um():
    model = det.DetectorModel()
    eta = det.absorption_efficiency(model, [20.0])[0]
    ref = eta_reference([20.0])[0]
    assert 0.97 < eta < 0.99
    assert eta == pytest.approx(ref, rel=1e-6)


def test_eta_matches_reference_and_k_edge():
    model = det.DetectorModel()
    eta = det.absorption_efficiency(model, E)
    np.testing.assert_allclose(eta, eta_reference(E), rtol=1e-6)
    below, above = det.absorption_efficiency(model, [12.5, 12.8])
    assert above > below  # Se K edge at 12.66 keV
    thin = det.absorption_efficiency(det.DetectorModel(se_thickness_um=50.0), E)
    assert np.all(thin < eta)


def q_escape_reference(e_kev, t_um=200.0, rho=4.28):
    """Independent q(E): the same model integrated by adaptive quadrature (scipy.quad) from
    xraydb's Se K edge (jump ratio, fluorescence yield), K lines and Elam cross-sections."""
    from scipy import integrate
    from scipy.special import expn

    edge = xraydb.xray_edge("Se", "K")
    lines = xraydb.xray_lines("Se", "K").values()
    e_k = sum(ln.intensity * ln.energy for ln in lines) / sum(ln.intensity for ln in lines) / 1e3
    t = t_um * 1e-3  # mm

    def mu(e, kind="total"):
        return float(xraydb.mu_elam("Se", e * 1e3, kind=kind)) * rho / 10.0

    mu_k = mu(e_k)
    out = []
    for e in e_kev:
        if e <= edge.energy / 1e3:
            out.append(0.0)
            continue
        m = mu(e)

        def f(z, m=m):
            return m * math.exp(-m * z) * 0.5 * (expn(2, mu_k * z) + expn(2, mu_k * (t - z)))

        p_esc = integrate.quad(f, 0.0, t, limit=200)[0] / -math.expm1(-m * t)
        out.append(mu(e, "photo") / m * (1 - 1 / edge.jump_ratio) * edge.fyield * p_esc)
    return np.array(out), e_k


def test_k_escape():
    model = det.DetectorModel()
    e = np.array([12.0, 12.6, 13.0, 20.0, 28.0])
    q, e_k = det.k_escape(model, e)
    q_ref, e_k_ref = q_escape_reference(e)
    # Se Kα2 11.18, Kα1 11.22, Kβ1 12.50 keV: the intensity-weighted mean is 11.39 keV
    assert e_k == pytest.approx(e_k_ref, rel=1e-12) and 11.18 < e_k < 12.50
    assert np.all(q[:2] == 0.0)  # below the K edge (12.66 keV)
    # 64-point Gauss-Legendre against adaptive quadrature: measured to agree to 3e-7
    np.testing.assert_allclose(q, q_ref, rtol=1e-5, atol=0)
    # escape lowers the mean signal by q · E_K / E above the edge: the exact sum
    m0, m1 = det.DetectorModel(), det.DetectorModel(escape=True)
    L = np.zeros((E.size, 2, 2))
    s0 = det.mean_signal_e(m0, E, toy_fluence(), L)
    s1 = det.mean_signal_e(m1, E, toy_fluence(), L)
    q_e, _ = det.k_escape(m1, E)
    w = toy_fluence() * det.absorption_efficiency(m1, E)  # absorbed photons per bin (∝)
    np.testing.assert_allclose(s1, s0 * np.sum(w * (E - q_e * e_k)) / np.sum(w * E), rtol=1e-12)


# --------------------------------------------------------------------------- mean signal


def slab_reference(model, e, phi, mu, t_mm, area):
    eta = eta_reference(e, model.se_thickness_um)
    total = 0.0
    for ei, pi, mi, et in zip(e, phi, mu, eta, strict=True):
        total += pi * area * et * (ei / W_KEV) * math.exp(-mi * t_mm)
    return total


def test_uniform_slab_mean_signal():
    model = det.DetectorModel()
    phi = toy_fluence()
    mu = linear_attenuation_per_mm("adipose", E)
    L = np.broadcast_to((mu * 40.0)[:, None, None], (E.size, 3, 5)).copy()
    L_before = L.copy()
    m = det.signal_moments(model, E, phi, L)
    ref = slab_reference(model, E, phi, mu, 40.0, 0.085**2)
    # η from material_mu vs mu_elam agree to ~1e-12; compare with the module's own η too
    eta = det.absorption_efficiency(model, E)
    exact = float(np.sum(phi * 0.085**2 * eta * (E / W_KEV) * np.exp(-mu * 40.0)))
    np.testing.assert_allclose(m.mean_e, exact, rtol=1e-10)
    np.testing.assert_allclose(m.mean_e, ref, rtol=1e-6)
    np.testing.assert_allclose(
        m.incident_photons, np.sum(phi * 0.085**2 * np.exp(-mu * 40.0)), rtol=1e-10
    )
    np.testing.assert_allclose(
        m.absorbed_photons, np.sum(phi * 0.085**2 * eta * np.exp(-mu * 40.0)), rtol=1e-10
    )
    np.testing.assert_allclose(
        m.var_e,
        np.sum(phi * 0.085**2 * eta * (E / W_KEV) ** 2 * np.exp(-mu * 40.0)) / 0.99,
        rtol=1e-10,
    )
    np.testing.assert_array_equal(L, L_before)


def test_mean_signal_varying_pixels_against_loop():
    rng = np.random.default_rng(3)
    model = det.DetectorModel(pixel_mm=0.1, fill_factor=0.9)
    phi = toy_fluence()
    mu = linear_attenuation_per_mm("glandular", E)
    t = rng.uniform(0, 60, size=(4, 6))
    L = (mu[:, None, None] * t[None]).astype(np.float32)
    scale = rng.uniform(0.5, 1.0, size=(4, 6))
    got = det.mean_signal_e(model, E, phi, L, fluence_scale=scale, chunk_energies=5)
    eta = eta_reference(E)
    ref = np.zeros((4, 6))
    for i in range(4):
        for j in range(6):
            for k in range(E.size):
                ref[i, j] += (
                    scale[i, j]
                    * phi[k]
                    * 0.01
                    * 0.9
                    * eta[k]
                    * E[k]
                    / W_KEV
                    * math.exp(-float(L[k, i, j]))
                )
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    # transmissions give the same answer
    got_t = det.mean_signal_e(
        model, E, phi, np.exp(-L.astype(np.float64)), fluence_scale=scale, transmission=True
    )
    np.testing.assert_allclose(got_t, got, rtol=1e-12)
    inc, ab = det.expected_photons(model, E, phi, L)
    assert np.all(ab < inc)


# --------------------------------------------------------------------------- noise


def uniform_moments(model, fluence_factor=1.0, shape=(400, 400)):
    mu = linear_attenuation_per_mm("adipose", E)
    L = np.broadcast_to((mu * 40.0)[:, None, None], (E.size, *shape))
    return det.signal_moments(model, E, toy_fluence() * fluence_factor, L)


@pytest.mark.parametrize(
    ("factor", "sigma_e"), [(1.0, 5200.0), (0.1, 300.0)]
)  # λ ≈ 220: Gaussian branch; λ ≈ 22: scaled-Poisson branch
def test_noise_matches_compound_poisson(factor, sigma_e):
    model = det.DetectorModel(electronic_noise_e=sigma_e)
    m = uniform_moments(model, factor)
    mean_before = m.mean_e.copy()
    lam = float(m.mean_e[0, 0] ** 2 / m.var_e[0, 0])
    assert (lam > 100) == (factor == 1.0)
    img = det.add_noise(m.mean_e, m.var_e, model, np.random.default_rng(11))
    expected_var = float(m.var_e[0, 0]) + sigma_e**2
    sem = math.sqrt(expected_var / img.size)
    assert abs(img.mean() - float(m.mean_e[0, 0])) < 5 * sem
    assert img.var() == pytest.approx(expected_var, rel=0.03)
    np.testing.assert_array_equal(m.mean_e, mean_before)


def test_poisson_branch_is_scaled_poisson():
    model = det.DetectorModel()
    m = uniform_moments(model, 0.1, (100, 100))
    img = det.add_noise(m.mean_e, m.var_e, model, np.random.default_rng(2), electronic=False)
    g = float(m.var_e[0, 0] / m.mean_e[0, 0])
    n = img / g
    np.testing.assert_allclose(n, np.rint(n), atol=1e-6)
    assert img.var() == pytest.approx(float(m.var_e[0, 0]), rel=0.05)


def test_noise_quantum_only_and_swank():
    m1 = uniform_moments(det.DetectorModel(swank=1.0))
    m2 = uniform_moments(det.DetectorModel(swank=0.5))
    np.testing.assert_allclose(m2.var_e, 2.0 * m1.var_e, rtol=1e-12)
    model = det.DetectorModel(swank=0.5)
    img = det.add_noise(m2.mean_e, m2.var_e, model, np.random.default_rng(1), electronic=False)
    assert img.var() == pytest.approx(float(m2.var_e[0, 0]), rel=0.03)


def test_noise_seeded():
    model = det.DetectorModel()
    m = uniform_moments(model, 1.0, (32, 32))
    a = det.add_noise(m.mean_e, m.var_e, model, np.random.default_rng(5))
    b = det.add_noise(m.mean_e, m.var_e, model, np.random.default_rng(5))
    c = det.add_noise(m.mean_e, m.var_e, model, np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    with pytest.raises(TypeError):
        det.add_noise(m.mean_e, m.var_e, model, 5)


def test_noise_zero_signal_is_electronic_only():
    model = det.DetectorModel(electronic_noise_e=10.0)
    z = np.zeros((200, 200))
    img = det.add_noise(z, z, model, np.random.default_rng(0))
    assert img.std() == pytest.approx(10.0, rel=0.03)


# --------------------------------------------------------------------------- blur and MTF


def test_mtf_at_zero_and_nyquist():
    model = det.DetectorModel()
    f = np.array([0.0, 1 / (2 * 0.085)])
    mtf = det.detector_mtf(model, f)
    assert mtf[0] == 1.0
    cs = math.exp(-2 * math.pi**2 * (5e-3) ** 2 * f[1] ** 2)
    assert mtf[1] == pytest.approx(2 / math.pi * cs, rel=1e-12)
    assert det.charge_spread_mtf(0.0, 7.0) == 1.0
    assert det.aperture_mtf(0.0, 0.1) == 1.0


def test_blur_preserves_sum_and_uniform():
    rng = np.random.default_rng(2)
    img = rng.uniform(0, 10, size=(64, 48))
    before = img.copy()
    out = det.gaussian_blur(img, 2.5, boundary="periodic")
    assert out.sum() == pytest.approx(img.sum(), rel=1e-12)
    np.testing.assert_array_equal(img, before)
    flat = np.full((30, 40), 7.0)
    np.testing.assert_allclose(det.gaussian_blur(flat, (3.0, 1.5)), 7.0, rtol=1e-12)
    np.testing.assert_allclose(det.gaussian_blur(img, 0.0), img, rtol=1e-12)


def test_blur_against_ndimage_reference():
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(4)
    img = rng.uniform(0, 1, size=(80, 70))
    ours = det.gaussian_blur(img, 3.0, boundary="reflect")
    ref = gaussian_filter(img, 3.0, mode="reflect", truncate=8.0)  # half-sample symmetric
    np.testing.assert_allclose(ours, ref, atol=2e-4)


def test_blur_white_noise_variance_factor():
    rng = np.random.default_rng(8)
    noise = rng.standard_normal((512, 512))
    for sigma in (1.0, 3.0):
        out = det.gaussian_blur(noise, sigma, boundary="periodic")
        factor = det.gaussian_noise_variance_factor(noise.shape, sigma)
        assert out.var() / noise.var() == pytest.approx(factor, rel=0.05)
    assert det.gaussian_noise_variance_factor((512, 512), 3.0) == pytest.approx(
        1 / (4 * math.pi * 9.0), rel=1e-3
    )


def test_blur_signal_combines_sigmas():
    model = det.DetectorModel(charge_spread_um=30.0, pixel_mm=0.1)
    rng = np.random.default_rng(9)
    img = rng.uniform(size=(40, 40))
    got = det.blur_signal(img, model, focal_spot_sigma_mm=0.04)
    ref = det.gaussian_blur(img, 0.05 / 0.1)  # hypot(0.03, 0.04) = 0.05 mm
    np.testing.assert_allclose(got, ref, rtol=1e-12)


def test_focal_spot_sigma():
    # SID 650, object 45 mm above the detector: m = 650/605, U = 0.3 (m − 1)
    s = det.focal_spot_sigma_mm(650.0, 45.0, focal_spot_mm=0.3)
    u = 0.3 * (650.0 / 605.0 - 1.0)
    assert s == pytest.approx(u / (2 * math.sqrt(2 * math.log(2))), rel=1e-12)
    assert det.focal_spot_sigma_mm(650.0, 0.0) == 0.0
    with pytest.raises(ValueError, match="below the source"):
        det.focal_spot_sigma_mm(650.0, 700.0)


# --------------------------------------------------------------------------- geometry factors


def test_heel_factor():
    h = det.heel_factor((3, 11), 0.1, strength=0.2)
    np.testing.assert_allclose(h[:, 0], 1.0)
    np.testing.assert_allclose(h[:, -1], 0.8)
    assert np.all(np.diff(h, axis=1) < 0)
    np.testing.assert_allclose(det.heel_factor((4, 4), 0.1, strength=0.0), 1.0)
    with pytest.raises(ValueError, match="strength"):
        det.heel_factor((4, 4), 0.1, strength=1.5)


def test_fluence_scale_for_view():
    view = View((0.0, 0.0, 650.0), (-1.0, -1.0, 0.0), (1, 0, 0), (0, 1, 0), (1.0, 1.0), (3, 3))
    s = det.fluence_scale_for_view(view, 1000.0)
    assert s[1, 1] == pytest.approx((1000.0 / 650.0) ** 2, rel=1e-12)  # on the central ray
    d = math.sqrt(650.0**2 + 2.0)
    assert s[0, 0] == pytest.approx((1000.0 / d) ** 2 * 650.0 / d, rel=1e-12)


# --------------------------------------------------------------------------- scatter and grid


def test_spr_boone2000():
    a, b, c = -2.35452817439093, 22.3960980055927, 8.85064260299289
    assert det.spr_boone2000(50.0, 150.0) == pytest.approx(
        1 / (a + b * 15.0**-1.5 + c * 5.0**-0.5), rel=1e-12
    )
    s = det.spr_boone2000(np.array([20.0, 40.0, 60.0, 80.0]))
    assert np.all(np.diff(s) > 0)
    assert 0.3 < det.spr_boone2000(40.0) < 0.5 < det.spr_boone2000(60.0) < 0.7
    with pytest.raises(ValueError, match="thickness"):
        det.spr_boone2000(10.0)
    d = det.breast_diameter_from_area(math.pi * 75.0**2 / 2)
    assert d == pytest.approx(150.0)


def test_scatter_signal_spr_and_grid():
    primary = np.full((60, 80), 1000.0)
    primary[:, 50:] = 5000.0  # brighter air region outside the breast
    mask = np.zeros(primary.shape, bool)
    mask[:, :50] = True
    s = det.scatter_signal(primary, 0.5, pixel_mm=0.5, kernel_sigma_mm=5.0, mask=mask)
    assert s[mask].sum() / primary[mask].sum() == pytest.approx(0.5, rel=1e-12)
    assert np.all(s >= 0)
    grid = det.Grid(5.0, 0.7, 0.2)
    p_g, s_g = det.apply_grid(primary, s, grid)
    np.testing.assert_allclose(p_g, 0.7 * primary)
    np.testing.assert_allclose(s_g, 0.2 * s)
    assert s_g[mask].sum() / p_g[mask].sum() == pytest.approx(0.5 * 0.2 / 0.7)
    assert grid.bucky_factor(0.5) == pytest.approx(1.5 / (0.7 + 0.1))
    p0, s0 = det.apply_grid(primary, s, None)
    np.testing.assert_array_equal(p0, primary)
    assert det.VICTRE_GRID.ratio == 5.0
    np.testing.assert_array_equal(det.scatter_signal(primary, 0.0, pixel_mm=0.5), 0.0)


def test_detect_chain():
    model = det.DetectorModel()
    m = uniform_moments(model, 1.0, (40, 40))
    mu = linear_attenuation_per_mm("adipose", E)
    L = np.broadcast_to((mu * 40.0)[:, None, None], (E.size, 40, 40))
    out = det.detect(model, E, toy_fluence(), L, noise=False)
    np.testing.assert_allclose(out.mean_e, m.mean_e, rtol=1e-10)
    np.testing.assert_array_equal(out.scatter_e, 0.0)
    grid = det.Grid(5.0, 0.73, 0.13)
    out = det.detect(model, E, toy_fluence(), L, spr=0.4, grid=grid, rng=np.random.default_rng(0))
    np.testing.assert_allclose(out.primary_e, 0.73 * m.mean_e, rtol=1e-10)
    np.testing.assert_allclose(out.scatter_e, 0.13 * 0.4 * m.mean_e, rtol=1e-9)
    np.testing.assert_allclose(out.var_e, (0.73 + 0.13 * 0.4) * m.var_e, rtol=1e-9)
    assert out.image_e.shape == (40, 40)
    with pytest.raises(ValueError, match="rng"):
        det.detect(model, E, toy_fluence(), L)


def test_to_adu():
    model = det.DetectorModel(gain_adu_per_e=0.5, offset_adu=10.0, bits=14)
    adu = det.to_adu(np.array([-100.0, 0.0, 3.0, 1e9]), model)
    assert adu.dtype == np.uint16
    np.testing.assert_array_equal(adu, [0, 10, 12, 2**14 - 1])


# --------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"se_thickness_um": -200.0}, "thickness"),
        ({"se_thickness_um": 0.0}, "thickness"),
        ({"swank": 0.0}, "swank"),
        ({"swank": 1.2}, "swank"),
        ({"swank": float("nan")}, "swank"),
        ({"ehp_energy_ev": -1.0}, "ehp_energy_ev"),
        ({"electronic_noise_e": -1.0}, "electronic_noise_e"),
        ({"fill_factor": 1.5}, "fill_factor"),
        ({"bits": 7}, "bits"),
    ],
)
def test_model_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        det.DetectorModel(**kwargs)


def test_bad_arrays():
    model = det.DetectorModel()
    L = np.zeros((E.size, 3, 3))
    L[4, 1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        det.signal_moments(model, E, toy_fluence(), L)
    with pytest.raises(ValueError, match=r"\(k, r, c\)"):
        det.signal_moments(model, E, toy_fluence(), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="fluence_per_mm2"):
        det.signal_moments(model, E, -toy_fluence(), np.zeros((E.size, 2, 2)))
    with pytest.raises(ValueError, match="transmission"):
        det.signal_moments(model, E, toy_fluence(), -np.ones((E.size, 2, 2)), transmission=True)
    with pytest.raises(ValueError, match="finite"):
        det.add_noise(np.full((2, 2), np.nan), np.ones((2, 2)), model, np.random.default_rng())
    with pytest.raises(ValueError, match="Grid"):
        det.Grid(5.0, 1.2, 0.1)
    with pytest.raises(ValueError, match="boundary"):
        det.gaussian_blur(np.ones((4, 4)), 1.0, boundary="wrap")


def test_wide_scatter_blur_on_blocks_matches_the_full_resolution_blur():
    from phantomgen.xray.detector import _wide_gaussian_blur, gaussian_blur

    rng = np.random.default_rng(4)
    img = np.zeros((900, 500))
    img[100:800, :350] = 1 + 0.3 * rng.random((700, 350))
    full = gaussian_blur(img, 60.0)
    fast = _wide_gaussian_blur(img, 60.0, "reflect")
    assert np.abs(fast - full).max() < 0.03 * full.max()
    inner = np.abs(fast - full)[150:750, 50:300].max()
    assert inner < 0.005 * full.max()


def test_spr_of_a_breast_wider_than_the_fit_is_taken_at_300_mm():
    import numpy as np
    import pytest

    from phantomgen.xray.detector import spr_boone2000
    from phantomgen.xray.imaging import ImagingError, spr_diameter_mm

    assert spr_diameter_mm(250.0) == 250.0
    assert spr_diameter_mm(320.0) == 300.0
    with pytest.raises(ImagingError, match="351 mm across"):
        spr_diameter_mm(351.0)
    # Boone et al.'s formula beyond its fit, evaluated directly: from 300 to 350 mm it moves
    # the SPR by at most 3.3 % over the fit's thicknesses (the bound the clamp relies on)
    a, b, c = -2.35452817439093, 22.3960980055927, 8.85064260299289
    t = np.linspace(20.0, 80.0, 61)[:, None]
    d = np.linspace(300.0, 350.0, 51)[None, :]
    extrapolated = 1.0 / (a + b * (d / 10.0) ** -1.5 + c * (t / 10.0) ** -0.5)
    at_300 = spr_boone2000(t[:, 0], 300.0)[:, None]
    change = np.abs(extrapolated / at_300 - 1.0)
    assert change.max() < 0.033
    assert change.max() > 0.03  # the bound is tight: at 80 mm and 350 mm
