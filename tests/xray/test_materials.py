"""Materials table, μ/ρ against NIST, mixtures, and the Δμ line-integral contraction."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from phantomgen.core.phantom import SEED_LABELS
from phantomgen.xray import materials as M

# NIST SRD 126 (Hubbell & Seltzer), Table 4, μ/ρ total with coherent scattering, cm²/g.
NIST_MU_RHO = {
    "water": {20.0: 0.8096, 30.0: 0.3756},
    "adipose_icru44": {20.0: 0.5677, 30.0: 0.3063},
    "muscle_icru44": {20.0: 0.8205, 30.0: 0.3783},
}


@pytest.fixture(scope="module")
def table():
    return M.load_materials()


def write(tmp_path, text, name="user.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- the shipped table


def test_shipped_table_covers_phantom_materials(table):
    for name in SEED_LABELS.values():
        assert name in table, name
    for m in table.values():
        assert m.source.strip()
        assert m.density_g_cm3 > 0
        assert sum(m.composition.values()) == pytest.approx(1.0, abs=1e-12)


def test_aliases_default_to_hammerstein(table):
    assert table["adipose"] is table["adipose_hammerstein"]
    assert table["glandular"] is table["glandular_hammerstein"]
    assert table["adipose"].density_g_cm3 == 0.93
    assert table["glandular"].density_g_cm3 == 1.04
    assert table["skin"].density_g_cm3 == 1.09


def test_icru44_entries_as_published(table):
    ad = table["adipose_icru44"]
    assert ad.density_g_cm3 == 0.95
    assert dict(ad.composition) == pytest.approx(
        {"H": 0.114, "C": 0.598, "N": 0.007, "O": 0.278, "Na": 0.001, "S": 0.001, "Cl": 0.001}
    )
    br = table["breast_icru44"]
    assert br.density_g_cm3 == 1.02
    assert br.composition["O"] == pytest.approx(0.527)


@pytest.mark.parametrize("name", sorted(NIST_MU_RHO))
def test_mass_attenuation_matches_nist(table, name):
    e = np.array(sorted(NIST_MU_RHO[name]))
    ref = np.array([NIST_MU_RHO[name][x] for x in e])
    got = M.mass_attenuation_cm2_g(table[name], e)
    assert got.shape == (2,)
    np.testing.assert_allclose(got, ref, rtol=0.01)
    np.testing.assert_allclose(got, ref, rtol=0.002)  # in fact much closer than 1 %


def test_linear_is_density_times_mass_per_mm(table):
    e = np.linspace(10, 50, 9)
    for name in ("water", "skin", "fgt25"):
        m = table[name]
        mu = M.linear_attenuation_per_mm(m, e)
        np.testing.assert_allclose(mu, M.mass_attenuation_cm2_g(m, e) * m.density_g_cm3 / 10)
    # water at 20 keV: 0.0810 /mm
    assert M.linear_attenuation_per_mm("water", 20.0)[0] == pytest.approx(0.08096, rel=0.005)


def test_vectorized_equals_scalar_calls(table):
    e = np.array([12.0, 17.5, 25.0, 33.2, 49.0])
    vec = M.mass_attenuation_cm2_g(table["fgt75"], e)
    one = np.array([M.mass_attenuation_cm2_g(table["fgt75"], x)[0] for x in e])
    np.testing.assert_array_equal(vec, one)


def test_energy_range_checked():
    with pytest.raises(ValueError, match="keV"):
        M.mass_attenuation_cm2_g("water", [0.5, 20])
    with pytest.raises(ValueError, match="keV"):
        M.mass_attenuation_cm2_g("water", [np.nan])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no xraydb warnings inside the accepted range
        M.mass_attenuation_cm2_g("water", [1.0, 800.0])


# --------------------------------------------------------------------------- mixtures


def test_mixture_density_rule(table):
    g, a = table["glandular"], table["adipose"]
    for name, w in (("fgt25", 0.25), ("fgt75", 0.75), ("fgt100", 1.0)):
        m = table[name]
        assert 1 / m.density_g_cm3 == pytest.approx(w / g.density_g_cm3 + (1 - w) / a.density_g_cm3)
        # mass rule: μ/ρ of the mixture is the weight average of the parts'
        e = np.array([15.0, 20.0, 30.0])
        np.testing.assert_allclose(
            M.mass_attenuation_cm2_g(m, e),
            w * M.mass_attenuation_cm2_g(g, e) + (1 - w) * M.mass_attenuation_cm2_g(a, e),
            rtol=1e-12,
        )
    # 50/50 by weight of densities 1 and 2 -> 4/3 (not 3/2, the by-volume mean)
    one = M.Material("one", 1.0, {"H": 1.0})
    two = M.Material("two", 2.0, {"O": 1.0})
    assert M.mixture_by_weight("mix", [(one, 0.5), (two, 0.5)]).density_g_cm3 == pytest.approx(
        4 / 3
    )


def test_fgt_levels_monotone(table):
    mu = [M.linear_attenuation_per_mm(table[n], 20.0)[0] for n in ("adipose", "fgt25", "fgt75")]
    mu.append(M.linear_attenuation_per_mm(table["fgt100"], 20.0)[0])
    assert mu[0] < mu[1] < mu[2] < mu[3]
    assert table["fgt100"].density_g_cm3 == table["glandular"].density_g_cm3


# --------------------------------------------------------------------------- line integrals


def nested_cubes():
    """Concentric cubes (full sides 60, 40, 20 mm) seen along an axis on a 1 mm grid.

    Returns the stacked chord lengths (3, r, c) of each cube and its (material, parent).
    """
    x = np.arange(-35, 35) + 0.5
    X, Y = np.meshgrid(x, x, indexing="ij")
    sides = (60.0, 40.0, 20.0)
    L = np.stack([np.where((abs(X) < h / 2) & (abs(Y) < h / 2), h, 0.0) for h in sides])
    pairs = {"skin": ("skin", "air"), "breast": ("adipose", "skin"), "dense": ("fgt75", "adipose")}
    return L, pairs, sides


def test_nested_cubes_equal_direct_sum(table):
    L, pairs, (a1, a2, a3) = nested_cubes()
    e = np.array([16.0, 20.0, 28.0])
    mu = {n: M.linear_attenuation_per_mm(n, e) for n in ("air", "skin", "adipose", "fgt75")}
    got = M.line_integrals(dict(zip(pairs, L, strict=True)), pairs, e)
    assert got.shape == (3, *L.shape[1:])
    x = np.arange(-35, 35) + 0.5
    X, Y = np.meshgrid(x, x, indexing="ij")
    r = np.maximum(abs(X), abs(Y))
    # thickness of each layer along the ray (analytic), minus the air it displaces
    t_skin = np.where(
        r < a3 / 2, a1 - a2, np.where(r < a2 / 2, a1 - a2, np.where(r < a1 / 2, a1, 0))
    )
    t_adip = np.where(r < a3 / 2, a2 - a3, np.where(r < a2 / 2, a2, 0))
    t_dense = np.where(r < a3 / 2, a3, 0)
    t_all = t_skin + t_adip + t_dense
    for k in range(e.size):
        direct = (
            mu["skin"][k] * t_skin
            + mu["adipose"][k] * t_adip
            + mu["fgt75"][k] * t_dense
            - mu["air"][k] * t_all
        )
        np.testing.assert_allclose(got[k], direct, rtol=1e-12, atol=1e-14)
    # centre ray at 20 keV: 20 mm skin + 20 mm adipose + 20 mm fgt75, relative to air
    centre = got[1, 35, 35]
    assert centre == pytest.approx(
        20 * (mu["skin"][1] + mu["adipose"][1] + mu["fgt75"][1]) - 60 * mu["air"][1]
    )


def test_contraction_matches_loop_reference_and_chunks():
    rng = np.random.default_rng(3)
    dmu = rng.normal(size=(4, 11))
    L = rng.uniform(0, 50, size=(4, 7, 9))
    ref = M._line_integrals_loop(dmu, L)
    for chunk in (1, 3, 11, 100):
        np.testing.assert_allclose(M.contract_path_lengths(dmu, L, chunk_energies=chunk), ref)
    # float32 path lengths: float32 result; out= of another dtype and non-contiguous out
    got32 = M.contract_path_lengths(dmu, L.astype(np.float32))
    assert got32.dtype == np.float32
    np.testing.assert_allclose(got32, ref, rtol=1e-4, atol=1e-3)
    out = np.empty((11, 9, 7)).transpose(0, 2, 1)
    assert M.contract_path_lengths(dmu, L.astype(np.float32), out=out, chunk_energies=4) is out
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-3)


def test_delta_mu_table_rows_and_phantom_pairs(table):
    class S:
        def __init__(self, name, material, parent):
            self.name, self.material, self.parent = name, material, parent

    class P:
        surfaces = (
            S("outer", "skin", None),
            S("inner", "adipose", "outer"),
            S("g", "fgt25", "inner"),
        )

        def parent_material(self, s):
            return "air" if s.parent is None else {"outer": "skin", "inner": "adipose"}[s.parent]

    pairs = M.phantom_material_pairs(P())
    assert pairs == {
        "outer": ("skin", "air"),
        "inner": ("adipose", "skin"),
        "g": ("fgt25", "adipose"),
    }
    e = np.array([20.0, 30.0])
    d = M.delta_mu_table(pairs, e, table=table)
    assert d.shape == (3, 2)
    lin = M.linear_attenuation_per_mm
    np.testing.assert_allclose(d[1], lin("adipose", e) - lin("skin", e))
    # the Δμ telescope: a ray inside all three sees μ_fgt25 − μ_air per mm of common chord
    np.testing.assert_allclose(d.sum(axis=0), lin("fgt25", e) - lin("air", e))


def test_inputs_unchanged():
    L, pairs, _ = nested_cubes()
    paths = dict(zip(pairs, L.copy(), strict=True))
    before = {k: v.copy() for k, v in paths.items()}
    pairs_before = dict(pairs)
    e = np.array([20.0, 25.0])
    e_before = e.copy()
    M.line_integrals(paths, pairs, e)
    dmu = M.delta_mu_table(pairs, e)
    dmu_before, L_before = dmu.copy(), L.copy()
    M.contract_path_lengths(dmu, L)
    for k in paths:
        np.testing.assert_array_equal(paths[k], before[k])
    np.testing.assert_array_equal(e, e_before)
    np.testing.assert_array_equal(dmu, dmu_before)
    np.testing.assert_array_equal(L, L_before)
    assert pairs == pairs_before


def test_line_integrals_shape_errors():
    L, pairs, _ = nested_cubes()
    with pytest.raises(KeyError, match="same surfaces"):
        M.line_integrals({"skin": L[0]}, pairs, [20.0])
    with pytest.raises(ValueError, match=r"\(s, r, c\)"):
        M.contract_path_lengths(np.zeros((2, 3)), L)


# --------------------------------------------------------------------------- user tables and errors


def test_user_table_overrides_and_extends(tmp_path, table):
    p = write(
        tmp_path,
        """
[aliases]
adipose = "adipose_icru44"

[materials.glandular_hammerstein]
density_g_cm3 = 1.06
composition = { H = 0.102, C = 0.184, N = 0.032, O = 0.677, S = 0.005 }
source = "test: ash as sulphur"

[materials.pmma]
density_g_cm3 = 1.19
composition = { H = 0.080541, C = 0.599846, O = 0.319613 }
source = "NIST SRD 126, Polymethyl Methacrylate"
""",
    )
    t = M.load_materials(p)
    assert "pmma" in t and "water" in t
    assert t["adipose"] is t["adipose_icru44"]
    assert t["glandular"].density_g_cm3 == 1.06
    # mixtures resolve after merging: fgt25 now mixes the overridden entries
    w = 0.25
    assert 1 / t["fgt25"].density_g_cm3 == pytest.approx(w / 1.06 + (1 - w) / 0.95)
    assert t["fgt25"].composition["S"] == pytest.approx(w * 0.005 + (1 - w) * 0.001)
    # the shipped table is not affected
    assert M.load_materials()["glandular"].density_g_cm3 == 1.04
    # a user file alone: its aliases must then name its own entries
    with pytest.raises(M.MaterialTableError, match="alias 'adipose'"):
        M.load_materials(p, include_default=False)
    q = write(tmp_path, p.read_text().replace('"adipose_icru44"', '"pmma"'), "alone.toml")
    alone = M.load_materials(q, include_default=False)
    assert "water" not in alone and alone["adipose"] is alone["pmma"]


@pytest.mark.parametrize(
    "entry, match",
    [
        (
            'density_g_cm3 = 1.0\ncomposition = { H = 0.5, O = 0.4 }\nsource = "x"',
            r"'bad': weight fractions sum to 0\.9",
        ),
        (
            'density_g_cm3 = 1.0\ncomposition = { H = 0.5, Xx = 0.5 }\nsource = "x"',
            r"'bad': unknown element 'Xx'",
        ),
        (
            'density_g_cm3 = 1.0\ncomposition = { h = 0.5, O = 0.5 }\nsource = "x"',
            r"unknown element 'h' \(did you mean 'H'\?\)",
        ),
        ('density_g_cm3 = -1.0\ncomposition = { H = 1.0 }\nsource = "x"', r"'bad': density"),
        ('density_g_cm3 = 0\ncomposition = { H = 1.0 }\nsource = "x"', r"'bad': density"),
        ("density_g_cm3 = 1.0\ncomposition = { H = 1.0 }", r"'bad': missing 'source'"),
        ('composition = { H = 1.0 }\nsource = "x"', r"'bad': missing 'density_g_cm3'"),
        ('density_g_cm3 = 1.0\ncomposition = { H = -0.1, O = 1.1 }\nsource = "x"', r">= 0"),
        ('mixture = { water = 0.5, nothing = 0.5 }\nsource = "x"', r"'bad'.*'nothing'"),
        ('mixture = { water = 0.5, air = 0.4 }\nsource = "x"', r"'bad'.*sum to 1"),
        ('mixture = { water = 1.0 }\ndensity_g_cm3 = 1.0\nsource = "x"', r"'bad'.*density"),
        ('density_g_cm3 = 1.0\nsource = "x"', r"'bad': give exactly one"),
        ('density_g_cm3 = 1.0\ncomposition = { H = 1.0 }\nsource = "x"\ncolour = 1', "colour"),
    ],
)
def test_bad_entries_name_file_material_problem(tmp_path, entry, match):
    p = write(tmp_path, f"[materials.bad]\n{entry}\n")
    with pytest.raises(M.MaterialTableError, match=match) as info:
        M.load_materials(p)
    assert str(p) in str(info.value)


def test_other_table_errors(tmp_path):
    with pytest.raises(M.MaterialTableError, match="not valid TOML"):
        M.load_materials(write(tmp_path, "[materials.x\n"))
    with pytest.raises(M.MaterialTableError, match="not found"):
        M.load_materials(tmp_path / "missing.toml")
    with pytest.raises(M.MaterialTableError, match="alias 'adipose' -> 'nope'"):
        M.load_materials(write(tmp_path, '[aliases]\nadipose = "nope"\n', "a.toml"))
    cyc = (
        '[materials.a]\nmixture = { b = 1.0 }\nsource = "x"\n'
        '[materials.b]\nmixture = { a = 1.0 }\nsource = "x"\n'
    )
    with pytest.raises(M.MaterialTableError, match="mixture cycle"):
        M.load_materials(write(tmp_path, cyc, "c.toml"))
    with pytest.raises(M.MaterialTableError, match="top-level"):
        M.load_materials(write(tmp_path, "density = 1\n", "d.toml"))


def test_material_is_immutable(table):
    m = table["water"]
    with pytest.raises(TypeError):
        m.composition["H"] = 0.5
    with pytest.raises(AttributeError):
        m.density_g_cm3 = 2.0
    src = {"H": 0.2, "O": 0.8}
    M.Material("x", 1.0, src)
    assert src == {"H": 0.2, "O": 0.8}
