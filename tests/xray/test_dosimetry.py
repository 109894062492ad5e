"""Tests of phantomgen.xray.dosimetry: closed forms, a slow scalar twin, samplers, trends, the
table."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from phantomgen.xray import dosimetry as dos
from phantomgen.xray.materials import linear_attenuation_per_mm, load_materials, mixture_by_weight
from phantomgen.xray.spectra import MUEN_AIR_NIST, muen_rho_air

MEC2 = 510.99895
HC = 12.398419843320026


def _mix(g):
    t = load_materials()
    return mixture_by_weight("mix", [(t["glandular"], g), (t["adipose"], 1 - g)])


def _kn(e, c):
    r = 1.0 / (1.0 + e / MEC2 * (1.0 - c))
    return 0.5 * r * r * (r + 1.0 / r - (1.0 - c * c))


def _kn_transfer_quad(e):
    num = integrate.quad(lambda c: _kn(e, c) * (1 - 1 / (1 + e / MEC2 * (1 - c))), -1, 1)[0]
    return num / integrate.quad(lambda c: _kn(e, c), -1, 1)[0]


# --------------------------------------------------------------------------- cross-sections


def test_kn_transfer_fraction_matches_quadrature():
    e = np.array([5.0, 20.0, 50.0])
    got = dos.klein_nishina_transfer_fraction(e)
    want = np.array([_kn_transfer_quad(x) for x in e])
    np.testing.assert_allclose(got, want, rtol=1e-10)
    assert 0.035 < got[1] < 0.04 and 0.08 < got[2] < 0.09


def test_muen_air_matches_nist_within_about_one_percent():
    table = np.asarray(MUEN_AIR_NIST)
    sel = (table[:, 0] >= 10) & (table[:, 0] <= 50)
    ours = dos.mass_energy_absorption_cm2_g("air", table[sel, 0])
    np.testing.assert_allclose(ours, table[sel, 1], rtol=0.012)


# --------------------------------------------------------------------------- samplers


@pytest.mark.parametrize("energy", [20.0, 50.0])
def test_klein_nishina_sampler_matches_analytic(energy):
    rng = np.random.default_rng(1)
    n = 400_000
    cos_t, e_out = dos.sample_klein_nishina(np.full(n, energy), rng)
    # E' and cos θ are consistent
    np.testing.assert_allclose(e_out, energy / (1 + energy / MEC2 * (1 - cos_t)), rtol=1e-12)
    norm = integrate.quad(lambda c: _kn(energy, c), -1, 1)[0]
    mean_cos = integrate.quad(lambda c: c * _kn(energy, c), -1, 1)[0] / norm
    assert abs(cos_t.mean() - mean_cos) < 4 * cos_t.std() / math.sqrt(n)
    # energy-loss fraction: mean and histogram
    loss = 1 - e_out / energy
    assert loss.mean() == pytest.approx(_kn_transfer_quad(energy), rel=0.01)
    edges_c = np.linspace(-1, 1, 11)
    p = np.array([integrate.quad(lambda c: _kn(energy, c), a, b)[0] for a, b in pairwise(edges_c)])
    p /= norm
    counts = np.histogram(cos_t, edges_c)[0]
    np.testing.assert_allclose(counts / n, p, rtol=0.02)
    assert np.all(np.abs(counts - n * p) < 4.5 * np.sqrt(n * p))


def pairwise(a):
    return list(zip(a[:-1], a[1:], strict=True))


def test_coherent_sampler_matches_thomson_times_form_factor():
    energy = 20.0
    mat = _mix(0.5)
    rng = np.random.default_rng(2)
    n = 200_000
    c = dos.sample_coherent_cos(mat, np.full(n, energy), rng)
    # bins in θ (the distribution is forward-peaked)
    theta_edges = np.radians([0, 5, 10, 15, 20, 30, 45, 60, 90, 120, 180])
    c_edges = np.cos(theta_edges)[::-1]
    fine = np.linspace(-1, 1, 200_001)
    dcs = dos.coherent_dcs(mat, energy, fine)
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (dcs[1:] + dcs[:-1]) * np.diff(fine))))
    p = np.diff(np.interp(c_edges, fine, cum)) / cum[-1]
    counts = np.histogram(c, c_edges)[0]
    big = p > 0.01
    np.testing.assert_allclose(counts[big] / n, p[big], rtol=0.03)
    assert np.all(np.abs(counts - n * p) < 4.5 * np.sqrt(n * p) + 5)
    mean_cos = np.sum(0.5 * (dcs[1:] * fine[1:] + dcs[:-1] * fine[:-1]) * np.diff(fine)) / cum[-1]
    assert c.mean() == pytest.approx(mean_cos, rel=0.01)


# --------------------------------------------------------------------------- closed form


@pytest.mark.parametrize("energy", [15.0, 30.0])
def test_primary_deposit_matches_closed_form(energy):
    t_mm, g = 50.0, 0.5
    r = dos.dgn_monoenergetic(
        [energy],
        t_mm,
        g,
        skin_mm=0.0,
        radius_mm=math.inf,
        n_photons=200_000,
        seed=3,
        scatter=False,
    )
    mat = _mix(g)
    mu = linear_attenuation_per_mm(mat, [energy])[0]  # phantomgen.xray.materials (coherent incl.)
    import xraydb

    photo = sum(
        w * xraydb.mu_elam(el, energy * 1e3, kind="photo") for el, w in mat.composition.items()
    )
    incoh = sum(
        w * xraydb.mu_elam(el, energy * 1e3, kind="incoh") for el, w in mat.composition.items()
    )
    mu_tr = (float(photo) + float(incoh) * _kn_transfer_quad(energy)) * mat.density_g_cm3 / 10
    want = energy * mu_tr / mu * (1 - math.exp(-mu * t_mm))
    got = r.deposited_interior_kev[0]
    # per-photon deposit is E, E - E' or 0: bound its spread by E
    sigma = energy * math.sqrt((1 - math.exp(-mu * t_mm)) / r.n_photons)
    assert abs(got - want) < 3 * sigma
    assert got == pytest.approx(want, rel=0.01)
    assert r.deposited_skin_kev[0] == 0.0


# --------------------------------------------------------------------------- slow twin


class _Ref:
    """Scalar, per-photon transport with explicit surface crossing (no Woodcock)."""

    def __init__(self, t_mm, s_mm, r_mm, g):
        self.t, self.s, self.r = t_mm, s_mm, r_mm
        tab = load_materials()
        self.mats = {1: tab["skin"], 2: _mix(g)}
        self.grid = np.geomspace(1.0, 60.0, 3000)
        import xraydb

        self.xs = {}
        self.f2 = {}
        q = np.linspace(0, 60 / HC, 4001)
        for k, m in self.mats.items():
            parts = {
                kind: sum(
                    w * np.asarray(xraydb.mu_elam(el, self.grid * 1e3, kind=kind))
                    for el, w in m.composition.items()
                )
                * m.density_g_cm3
                / 10
                for kind in ("photo", "incoh", "coh")
            }
            self.xs[k] = parts
            self.f2[k] = (
                q,
                sum(
                    w / xraydb.atomic_mass(el) * np.asarray(xraydb.f0(el, q)) ** 2
                    for el, w in m.composition.items()
                ),
            )
        gl, ad = tab["glandular"], tab["adipose"]
        en_g = dos.mass_energy_absorption_cm2_g(gl, self.grid)
        en_a = dos.mass_energy_absorption_cm2_g(ad, self.grid)
        self.ratio = en_g / (g * en_g + (1 - g) * en_a)

    def region(self, p):
        x, y, z = p
        rr = math.hypot(x, y)
        if not (0 <= z <= self.t and x >= 0 and rr <= self.r):
            return 0
        if self.s <= z <= self.t - self.s and rr <= self.r - self.s:
            return 2
        return 1

    def boundary(self, p, d):
        """Smallest positive distance to any of the model's surfaces."""
        ts = []
        for zp in (0.0, self.s, self.t - self.s, self.t):
            if d[2] != 0:
                ts.append((zp - p[2]) / d[2])
        if d[0] != 0:
            ts.append(-p[0] / d[0])
        a = d[0] ** 2 + d[1] ** 2
        if a > 0:
            b = 2 * (p[0] * d[0] + p[1] * d[1])
            for rad in (self.r, self.r - self.s):
                c = p[0] ** 2 + p[1] ** 2 - rad * rad
                disc = b * b - 4 * a * c
                if disc >= 0:
                    ts += [(-b - math.sqrt(disc)) / (2 * a), (-b + math.sqrt(disc)) / (2 * a)]
        return min(t for t in ts if t > 1e-9)

    def run(self, energy, n, seed):
        rng = np.random.default_rng(seed)
        scores = np.zeros(n)
        for k in range(n):
            rad, phi = self.r * math.sqrt(rng.random()), math.pi * (rng.random() - 0.5)
            p = [rad * math.cos(phi), rad * math.sin(phi), 0.0]
            d = [0.0, 0.0, 1.0]
            e = energy
            p = [p[0], p[1], 1e-12]
            while True:
                reg = self.region(p)
                if reg == 0:
                    break
                xs = {kk: float(np.interp(e, self.grid, v)) for kk, v in self.xs[reg].items()}
                mu = sum(xs.values())
                dist = -math.log(1 - rng.random()) / mu
                db = self.boundary(p, d)
                if dist > db:
                    p = [p[i] + (db + 1e-9) * d[i] for i in range(3)]
                    continue
                p = [p[i] + dist * d[i] for i in range(3)]
                u = rng.random() * mu
                ratio = float(np.interp(e, self.grid, self.ratio)) if reg == 2 else 0.0
                if u < xs["photo"]:
                    scores[k] += e * ratio
                    break
                if u < xs["photo"] + xs["incoh"]:
                    while True:  # KN by plain rejection in cos θ
                        c = 2 * rng.random() - 1
                        if rng.random() * _kn(e, 1.0) <= _kn(e, c):
                            break
                    e_new = e / (1 + e / MEC2 * (1 - c))
                    scores[k] += (e - e_new) * ratio
                    e = e_new
                else:
                    q, f2 = self.f2[reg]
                    fmax = f2[0]
                    while True:  # Thomson × F² by plain rejection in cos θ
                        c = 2 * rng.random() - 1
                        qq = math.sqrt((1 - c) / 2) * e / HC
                        w = 0.5 * (1 + c * c) * float(np.interp(qq, q, f2)) / fmax
                        if rng.random() <= w:
                            break
                d = _rotate_scalar(d, c, 2 * math.pi * rng.random())
        return scores


def _rotate_scalar(d, c, phi):
    u, v, w = d
    s = math.sqrt(max(0.0, 1 - c * c))
    if abs(w) > 0.99999:
        return [s * math.cos(phi), s * math.sin(phi), c if w > 0 else -c]
    k = math.sqrt(1 - w * w)
    return [
        s * (u * w * math.cos(phi) - v * math.sin(phi)) / k + u * c,
        s * (v * w * math.cos(phi) + u * math.sin(phi)) / k + v * c,
        -s * math.cos(phi) * k + w * c,
    ]


@pytest.mark.parametrize("energy", [18.0, 30.0])
def test_vectorized_kernel_matches_scalar_reference(energy):
    t_mm, s_mm, r_mm, g = 40.0, 1.45, 40.0, 0.5
    ref = _Ref(t_mm, s_mm, r_mm, g)
    n_ref = 5000
    scores = ref.run(energy, n_ref, seed=7)
    fast = dos.dgn_monoenergetic(
        [energy], t_mm, g, skin_mm=s_mm, radius_mm=r_mm, n_photons=100_000, seed=8
    )
    m_area = fast.interior_mass_per_area_g_cm2
    k = energy * float(muen_rho_air(energy))
    ref_dgn = scores.mean() / m_area / k
    ref_sig = scores.std(ddof=1) / math.sqrt(n_ref) / m_area / k
    combined = math.hypot(ref_sig, fast.dgn_sigma[0])
    assert abs(ref_dgn - fast.dgn[0]) < 3.5 * combined
    assert ref_sig / ref_dgn < 0.04  # the comparison is meaningful to a few per cent


# --------------------------------------------------------------------------- kernel properties


def test_energy_conservation_determinism_and_trends():
    e = [10.0, 20.0, 30.0, 40.0]
    a = dos.dgn_monoenergetic(e, 50.0, 0.25, n_photons=20_000, seed=11)
    total = a.deposited_interior_kev + a.deposited_skin_kev + a.escaped_kev
    np.testing.assert_allclose(total, e, rtol=1e-12)
    b = dos.dgn_monoenergetic(e, 50.0, 0.25, n_photons=20_000, seed=11)
    np.testing.assert_array_equal(a.dgn, b.dgn)
    c = dos.dgn_monoenergetic(e, 50.0, 0.25, n_photons=20_000, seed=12)
    assert not np.array_equal(a.dgn, c.dgn)
    assert np.all(np.diff(a.dgn) > 0)  # rises with energy over 10-40 keV
    thick = dos.dgn_monoenergetic(e, 80.0, 0.25, n_photons=20_000, seed=11)
    assert np.all(thick.dgn < a.dgn)  # falls with thickness
    dense = dos.dgn_monoenergetic(e, 50.0, 0.75, n_photons=20_000, seed=11)
    assert np.all(dense.dgn[1:] < a.dgn[1:])  # falls with glandular fraction


def test_input_not_modified_and_errors():
    e = np.array([20.0, 25.0])
    e0 = e.copy()
    dos.dgn_monoenergetic(e, 50.0, 0.5, n_photons=100, seed=0)
    np.testing.assert_array_equal(e, e0)
    with pytest.raises(ValueError, match="thickness_mm"):
        dos.dgn_monoenergetic(e, -5.0, 0.5)
    with pytest.raises(ValueError, match="thickness_mm"):
        dos.dgn_monoenergetic(e, 2.0, 0.5)  # thinner than two skins
    with pytest.raises(ValueError, match="glandular_fraction"):
        dos.dgn_monoenergetic(e, 50.0, 1.5)
    with pytest.raises(ValueError, match="finite"):
        dos.dgn_monoenergetic(e, 50.0, float("nan"))
    with pytest.raises(ValueError, match="energies_kev"):
        dos.dgn_monoenergetic([np.nan], 50.0, 0.5)
    with pytest.raises(ValueError, match="2-70 keV"):
        dos.dgn_monoenergetic([100.0], 50.0, 0.5)
    with pytest.raises(ValueError, match="n_photons"):
        dos.dgn_monoenergetic(e, 50.0, 0.5, n_photons=1)
    with pytest.raises(ValueError, match="radius_mm"):
        dos.dgn_monoenergetic(e, 50.0, 0.5, radius_mm=1.0)


def test_zero_glandular_limit_is_continuous():
    e = [15.0, 25.0]
    zero = dos.dgn_monoenergetic(e, 50.0, 0.0, n_photons=40_000, seed=5)
    tiny = dos.dgn_monoenergetic(e, 50.0, 1e-4, n_photons=40_000, seed=5)
    # correlated streams (same seed), so the difference is well inside one standard error
    assert np.all(np.abs(zero.dgn - tiny.dgn) < 2 * zero.dgn_sigma)
    assert np.all(zero.dgn > 0)


# --------------------------------------------------------------------------- the shipped table


@pytest.fixture(scope="module")
def table():
    return dos.load_dgn_table()


def test_table_provenance_and_uncertainty(table):
    assert table.dgn.shape == (
        table.energies_kev.size,
        table.thickness_mm.size,
        table.glandular_fraction.size,
    )
    assert table.skin_mm == 1.45 and table.radius_mm == 100.0
    assert table.n_photons.min() >= 100_000
    assert np.all(table.rel_sigma[table.energies_kev >= 8] < 0.01)
    assert dos.DEFAULT_TABLE.stat().st_size < 1_000_000
    # trends where they exceed the noise (above ~35 keV DgN flattens in T and w_g for thin breasts)
    mammo = (table.energies_kev >= 10) & (table.energies_kev <= 30)
    assert np.all(np.diff(table.dgn, axis=1)[mammo] < 0)  # falls with thickness
    assert np.all(np.diff(table.dgn, axis=2)[mammo] < 0)  # falls with glandular fraction
    rise = (table.energies_kev >= 10) & (table.energies_kev <= 40)
    thick = table.thickness_mm >= 40
    assert np.all(np.diff(table.dgn[rise][:, thick], axis=0) > 0)  # rises with energy


def test_table_reproduces_fresh_run_at_grid_point(table):
    e = np.array([15.0, 20.0, 30.0])
    fresh = dos.dgn_monoenergetic(e, 50.0, 0.25, n_photons=60_000, seed=99)
    it = int(np.flatnonzero(table.thickness_mm == 50.0)[0])
    ig = int(np.flatnonzero(table.glandular_fraction == 0.25)[0])
    ie = np.searchsorted(table.energies_kev, e)
    want, sig = table.dgn[ie, it, ig], table.dgn_sigma[ie, it, ig]
    assert np.all(np.abs(fresh.dgn - want) < 4 * np.hypot(sig, fresh.dgn_sigma))
    np.testing.assert_allclose(table.dgn_at(e, 50.0, 0.25), want, rtol=1e-12)


@pytest.mark.parametrize(("t_mm", "g"), [(45.0, 0.2), (25.0, 0.6)])
def test_table_interpolation_off_grid(table, t_mm, g):
    e = np.array([17.5, 24.0])
    fresh = dos.dgn_monoenergetic(e, t_mm, g, n_photons=60_000, seed=98)
    interp = table.dgn_at(e, t_mm, g)
    # interpolation error (measured <= 0.8 %) plus 4 standard errors of the fresh run
    assert np.all(np.abs(interp / fresh.dgn - 1) < 0.008 + 4 * fresh.rel_sigma)


def test_spectral_dgn_and_mgd(table):
    from phantomgen.xray.spectra import PRESETS, make_spectrum

    s = make_spectrum(PRESETS["W/Rh"])
    d = dos.spectral_dgn(s.energies_kev, s.fluence, 50.0, 0.2, table)
    sel = (table.energies_kev >= 5) & (table.energies_kev <= s.energies_kev.max())
    mono = table.dgn_at(table.energies_kev[sel], 50.0, 0.2)
    assert mono.min() < d < mono.max()
    # measured 0.3050 from the shipped table; ±1.5 %: test_dgn_published's allowance for a
    # pinned point (0.8 % interpolation + 3 × 0.2 % statistics), the 50 % value of this
    # spectrum being pinned there against Dance's g × s
    assert d == pytest.approx(0.3050, rel=0.015)
    d50 = dos.spectral_dgn(s.energies_kev, s.fluence, 50.0, 0.5, table)
    assert d50 < d
    assert dos.mean_glandular_dose_mgy(s, 50.0, 0.2, 7.0, table) == pytest.approx(7.0 * d)
    # scale-free in the fluence
    assert dos.spectral_dgn(s.energies_kev, 3 * s.fluence, 50.0, 0.2, table) == pytest.approx(d)


def test_spectral_dgn_errors(table):
    e = np.array([15.0, 20.0])
    f = np.array([1.0, 1.0])
    with pytest.raises(ValueError, match="20-110 mm"):
        dos.spectral_dgn(e, f, 10.0, 0.2, table)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        dos.spectral_dgn(e, f, 50.0, -0.1, table)
    with pytest.raises(ValueError, match="5-50 keV"):
        dos.spectral_dgn(np.array([15.0, 60.0]), f, 50.0, 0.2, table)
    with pytest.raises(ValueError, match="finite"):
        dos.spectral_dgn(e, np.array([1.0, np.nan]), 50.0, 0.2, table)
    with pytest.raises(ValueError, match="finite"):
        dos.spectral_dgn(e, f, float("nan"), 0.2, table)
    with pytest.raises(ValueError, match="entrance_air_kerma_mgy"):
        from phantomgen.xray.spectra import PRESETS, make_spectrum

        dos.mean_glandular_dose_mgy(make_spectrum(PRESETS["W/Rh"]), 50.0, 0.2, -1.0, table)


def test_glandular_fraction_by_weight_of_nested_boxes():
    import trimesh

    from phantomgen.core.phantom import Surface, SurfacePhantom
    from phantomgen.xray.dosimetry import breast_glandular_fraction_by_weight
    from phantomgen.xray.materials import load_materials

    def box(ext):
        b = trimesh.creation.box(extents=ext)
        return b.vertices + [60.0, 0.0, 0.0], b.faces

    outer, inner, gland = box((100, 100, 50)), box((96, 96, 46)), box((40, 40, 20))
    phantom = SurfacePhantom(
        (
            Surface("breast", *outer, "skin", None),
            Surface("interior", *inner, "adipose", "breast"),
            Surface("fgt75", *gland, "fgt75", "interior"),
        )
    )
    t = load_materials()
    v_in, v_g = 96 * 96 * 46.0, 40 * 40 * 20.0
    m_a = (v_in - v_g) * t["adipose"].density_g_cm3
    m_g = v_g * t["fgt75"].density_g_cm3
    expected = 0.75 * m_g / (m_a + m_g)  # skin excluded
    assert breast_glandular_fraction_by_weight(phantom) == pytest.approx(expected, rel=1e-12)
    only_skin = SurfacePhantom((Surface("breast", *outer, "skin", None),))
    with pytest.raises(ValueError, match="no breast tissue"):
        breast_glandular_fraction_by_weight(only_skin)
