"""Lesion surfaces: Gaussian random sphere, circumscribed / spiculated masses, calcifications."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.special import sph_harm_y

from phantomgen.core.meshcheck import surface_problems
from phantomgen.core.phantom import mesh_volume
from phantomgen.subject.lesion_shapes import (
    LesionShapeError,
    calcification_cluster,
    circumscribed_mass,
    gaussian_random_sphere,
    spiculated_mass,
)

SIGMA_REL = np.sqrt(0.31) / 2.5  # VICTRE's 0.31 mm² at 2.5 mm, as a relative std


def _directions(n: int, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _grs_slow(directions, seed, sigma_rel, power_law, l_min, l_max):
    """The definition, term by term: a double loop over (l, m) with complex sph_harm_y."""
    degrees = range(l_min, l_max + 1)
    c = sigma_rel**2 / sum((2 * n + 1) / (4 * np.pi) * n ** (-power_law) for n in degrees)
    a = np.random.default_rng(seed).standard_normal(sum(2 * n + 1 for n in degrees))
    out = []
    for x, y, z in directions:
        theta = np.arccos(z / np.sqrt(x * x + y * y + z * z))
        phi = np.arctan2(y, x) % (2 * np.pi)
        s, k = 0.0, 0
        for n in degrees:
            for m in range(-n, n + 1):
                ylm = sph_harm_y(n, abs(m), theta, phi)
                real = ylm.real if m == 0 else np.sqrt(2) * (ylm.real if m > 0 else ylm.imag)
                s += a[k] * np.sqrt(c * n ** (-power_law)) * real
                k += 1
        out.append(np.exp(s - sigma_rel**2 / 2))
    return np.array(out)


def _n_components(faces: np.ndarray, n_vertices: int) -> int:
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    return connected_components(g, directed=False)[0]


# --------------------------------------------------------------------------- random sphere


@pytest.mark.parametrize(("power_law", "l_min", "l_max"), [(4.0, 2, 16), (3.0, 1, 6)])
def test_grs_matches_term_by_term_definition(power_law, l_min, l_max):
    d = _directions(7) * np.array([[1.0], [2.0], [0.5], [1.0], [3.0], [1.0], [1.0]])
    d[0] = [0.0, 0.0, 1.0]  # the pole
    d[1] = [-1.0, -1e-9, 0.0]  # azimuth just below 2 pi
    d_in = d.copy()
    fast = gaussian_random_sphere(
        d,
        np.random.default_rng(11),
        sigma_rel=0.3,
        power_law=power_law,
        l_min=l_min,
        l_max=l_max,
    )
    slow = _grs_slow(d, 11, 0.3, power_law, l_min, l_max)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(d, d_in)  # input untouched


def test_grs_statistics():
    d = _directions(3000)
    draws = np.stack(
        [
            gaussian_random_sphere(d, np.random.default_rng(s), sigma_rel=SIGMA_REL)
            for s in range(24)
        ]
    )
    std_log = np.log(draws).std(axis=1).mean()
    # Each draw's spatial std scatters (l = 2 carries most power in 5 modes); the mean is close.
    assert abs(std_log / SIGMA_REL - 1) < 0.25
    assert abs(draws.mean() - 1) < 0.03  # E r = 1 by the -sigma²/2 offset


def test_grs_deterministic():
    d = _directions(50)
    a = gaussian_random_sphere(d, np.random.default_rng(3), sigma_rel=0.2)
    b = gaussian_random_sphere(d, np.random.default_rng(3), sigma_rel=0.2)
    c = gaussian_random_sphere(d, np.random.default_rng(4), sigma_rel=0.2)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


# --------------------------------------------------------------------------- circumscribed


@pytest.fixture(scope="module")
def circ():
    return {
        (r, lobes): circumscribed_mass(r, np.random.default_rng(5), lobes=lobes)
        for r, lobes in ((2.5, 0), (7.0, 0), (2.5, 4))
    }


@pytest.mark.parametrize("key", [(2.5, 0), (7.0, 0), (2.5, 4)])
def test_circumscribed_valid_and_sized(circ, key):
    m = circ[key]
    r = key[0]
    assert surface_problems(m.vertices, m.faces) == []
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    # E[r³] = exp(3 sigma_rel²) = 1.16 for a log-normal radius with E r = 1, and one draw's
    # low-degree modes move it by ~±15 %; the icosphere loses < 0.1 %.
    vol = mesh_volume(m.vertices, m.faces)
    assert 0.75 < vol / (4 / 3 * np.pi * r**3) < 1.35
    rho = np.linalg.norm(m.vertices, axis=1)
    assert 0.4 * r < rho.min() and rho.max() < 2.0 * r
    assert m.thinnest_mm == pytest.approx(2 * rho.min())
    assert m.step_mm <= r / 20 * 1.1  # the longest edge (subdivision 6 at most)
    assert m.kind == "circumscribed"
    assert m.parameters["sigma_rel"] == pytest.approx(SIGMA_REL)
    assert json.loads(json.dumps(m.parameters)) == m.parameters


def test_circumscribed_relative_roughness_is_size_free(circ):
    a, b = circ[(2.5, 0)], circ[(7.0, 0)]
    np.testing.assert_allclose(a.vertices / 2.5, b.vertices / 7.0, rtol=1e-12)


def test_lobulated_is_lumpier(circ):
    # Lobes add broad bumps: more low-degree spread in the vertex radius.
    plain = np.linalg.norm(circ[(2.5, 0)].vertices, axis=1)
    lobed = np.linalg.norm(circ[(2.5, 4)].vertices, axis=1)
    assert np.log(lobed).std() > np.log(plain).std()


def test_circumscribed_deterministic():
    a = circumscribed_mass(3.0, np.random.default_rng(1), step_mm=0.6)
    b = circumscribed_mass(3.0, np.random.default_rng(1), step_mm=0.6)
    c = circumscribed_mass(3.0, np.random.default_rng(2), step_mm=0.6)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    # A rougher draw may need one more subdivision: compare the radius along the base directions.
    n = min(len(a.vertices), len(c.vertices))  # icosphere levels share their first vertices
    ra, rc = (np.linalg.norm(m.vertices[:n], axis=1) for m in (a, c))
    assert np.abs(ra - rc).max() > 1e-3


# --------------------------------------------------------------------------- spiculated


def _check_spiculated(m, r, seed):
    assert surface_problems(m.vertices, m.faces) == []
    assert _n_components(m.faces, len(m.vertices)) == 1
    p = m.parameters
    assert p["segments_used"] == p["n_segments"]
    assert m.thinnest_mm >= 1.5 * m.step_mm
    vol = mesh_volume(m.vertices, m.faces)
    # Same seed -> same body as the circumscribed mass (the body is drawn first).
    body = mesh_volume(*_verts_faces(circumscribed_mass(r, np.random.default_rng(seed))))
    assert vol > 1.02 * body
    assert vol > p["body_volume_mm3"]
    assert np.linalg.norm(m.vertices, axis=1).max() > 1.3 * r  # spicules reach out


def _verts_faces(m):
    return m.vertices, m.faces


@pytest.mark.slow
def test_spiculated_small_valid():
    r = 2.5
    m = spiculated_mass(r, np.random.default_rng(8))
    _check_spiculated(m, r, 8)
    assert m.parameters["n_segments"] == 1360
    assert m.parameters["simplify_tolerance_mm"] == pytest.approx(r / 40 / 4)
    assert len(m.faces) < 150_000
    assert json.loads(json.dumps(m.parameters)) == m.parameters
    assert m.step_mm == pytest.approx(r / 40)


def test_marching_tetrahedra_is_the_exact_level_set_and_levels_nest():
    from phantomgen.core.meshcheck import points_inside, surfaces_intersect
    from phantomgen.subject.lesion_shapes import marching_tetrahedra

    g = np.arange(-30, 31) * 0.1
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    lo = np.array([-3.0, -3.0, -3.0])
    # a linear field: its level set is the plane itself, but for the 1e-4 nudge of grid values
    # within 1e-4 of the level (1e-5 mm here: a field of ~10 per mm)
    plane = (0.3 * x - 0.5 * y + 0.8 * z + 0.2) / 0.1
    cube = np.where(np.maximum(np.abs(x), np.maximum(np.abs(y), np.abs(z))) < 2.5, plane, -50.0)
    v, f = marching_tetrahedra(cube, 0.0, 0.1, lo)
    inner = np.max(np.abs(v), axis=1) < 2.4
    np.testing.assert_allclose(
        (0.3 * v[inner, 0] - 0.5 * v[inner, 1] + 0.8 * v[inner, 2] + 0.2), 0.0, atol=2e-5
    )
    # a bumpy sphere: closed, valid, the right volume; two levels 1 um apart never meet
    field = (2.0 - np.sqrt(x**2 + y**2 + z**2) + 0.3 * np.sin(3 * x) * np.cos(2 * y)) / 0.1
    a = marching_tetrahedra(field, 0.0, 0.1, lo)
    b = marching_tetrahedra(field, -0.01, 0.1, lo)
    for m in (a, b):
        assert surface_problems(*m) == []
    assert len(surfaces_intersect(*a, *b)) == 0
    assert points_inside(*b, a[0]).all()


@pytest.mark.slow
def test_spiculated_shells_nest_strictly():
    from phantomgen.core.meshcheck import points_inside, surfaces_intersect

    kw = {"n_segments": 150, "step_mm": 0.1, "shell_gaps_mm": [0.001, 0.002]}
    m = spiculated_mass(2.0, np.random.default_rng(1), **kw)
    assert m.parameters["shell_gaps_mm"] == [0.001, 0.002] and len(m.shells) == 2
    prev = (m.vertices, m.faces)
    assert surface_problems(*prev) == []
    for shell in m.shells:
        assert surface_problems(*shell) == []
        assert len(surfaces_intersect(*prev, *shell)) == 0
        assert points_inside(*shell, prev[0]).all()
        prev = shell
    with pytest.raises(LesionShapeError, match="shell_gaps_mm"):
        spiculated_mass(2.0, np.random.default_rng(1), n_segments=10, shell_gaps_mm=[0.5])


def test_spiculated_deterministic_and_budget():
    kw = {"n_segments": 150, "step_mm": 0.1}
    a = spiculated_mass(2.0, np.random.default_rng(1), **kw)
    b = spiculated_mass(2.0, np.random.default_rng(1), **kw)
    c = spiculated_mass(2.0, np.random.default_rng(2), **kw)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.faces.shape != c.faces.shape or np.abs(a.vertices - c.vertices).max() > 1e-3
    assert a.parameters["segments_used"] == 150
    assert surface_problems(a.vertices, a.faces) == []
    assert _n_components(a.faces, len(a.vertices)) == 1


def test_spiculated_simplified_stays_close():
    kw = {"n_segments": 150, "step_mm": 0.1}
    a = spiculated_mass(2.0, np.random.default_rng(1), **kw)
    raw = spiculated_mass(2.0, np.random.default_rng(1), simplify=False, **kw)
    assert a.parameters["simplify_tolerance_mm"] == pytest.approx(0.025)
    assert raw.parameters["simplify_tolerance_mm"] == 0.0
    assert len(a.faces) < 0.6 * len(raw.faces)
    assert mesh_volume(a.vertices, a.faces) == pytest.approx(
        mesh_volume(raw.vertices, raw.faces), rel=0.01
    )
    # Every kept vertex is a marching-cubes vertex moved by at most the 5-step untangle bound.
    d, _ = cKDTree(raw.vertices).query(a.vertices)
    assert d.max() <= 5 * 0.1 + 1e-9
    assert a.parameters["untangle_max_shift_mm"] <= 5 * 0.1


# --------------------------------------------------------------------------- calcifications


@pytest.mark.parametrize(("n", "irregular"), [(8, True), (10, False), (1, True)])
def test_calcification_cluster(n, irregular):
    region, lo, hi, gap = 5.0, 0.05, 0.15, 0.1
    c = calcification_cluster(n, np.random.default_rng(n), irregular=irregular)
    assert c.centres_mm.shape == (n, 3) and c.radii_mm.shape == (n,) and len(c.meshes) == n
    assert np.all((c.radii_mm >= lo) & (c.radii_mm <= hi))
    for i in range(n):
        v, f = c.meshes[i]
        assert surface_problems(v, f) == []
        # Irregular: E r³ = exp(3 * 0.15²) = 1.07; the 320-face icosphere loses 3.4 %.
        assert mesh_volume(v, f) == pytest.approx(4 / 3 * np.pi * c.radii_mm[i] ** 3, rel=0.25)
        # The whole speck inside the region sphere (shape bumps aside: nominal radius).
        assert np.linalg.norm(c.centres_mm[i]) + c.radii_mm[i] <= region / 2 + 1e-12
        np.testing.assert_allclose(v.mean(axis=0), c.centres_mm[i], atol=0.5 * c.radii_mm[i])
        for j in range(i):
            d = np.linalg.norm(c.centres_mm[i] - c.centres_mm[j])
            assert d - c.radii_mm[i] - c.radii_mm[j] >= gap - 1e-12


def test_calcification_deterministic():
    a = calcification_cluster(6, np.random.default_rng(4))
    b = calcification_cluster(6, np.random.default_rng(4))
    c = calcification_cluster(6, np.random.default_rng(5))
    np.testing.assert_array_equal(a.centres_mm, b.centres_mm)
    for (va, fa), (vb, fb) in zip(a.meshes, b.meshes, strict=True):
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(fa, fb)
    assert np.abs(a.centres_mm - c.centres_mm).max() > 1e-3
    assert json.loads(json.dumps(a.parameters)) == a.parameters


def test_calcification_does_not_fit():
    with pytest.raises(LesionShapeError, match="n_specks"):
        calcification_cluster(50, np.random.default_rng(0), region_mm=1.0, min_gap_mm=0.5)


# --------------------------------------------------------------------------- bad inputs


def _rng():
    return np.random.default_rng(0)


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: circumscribed_mass(0.0, _rng()), "radius_mm"),
        (lambda: circumscribed_mass(-1.0, _rng()), "radius_mm"),
        (lambda: circumscribed_mass(float("nan"), _rng()), "radius_mm"),
        (lambda: circumscribed_mass(31.0, _rng()), "radius_mm"),
        (lambda: circumscribed_mass(5.0, _rng(), lobes=-1), "lobes"),
        (lambda: circumscribed_mass(5.0, _rng(), sigma2_mm2=-0.1), "sigma2_mm2"),
        (lambda: circumscribed_mass(5.0, 42), "rng"),
        (lambda: spiculated_mass(40.0, _rng()), "radius_mm"),
        (lambda: spiculated_mass(5.0, _rng(), p_continue=1.2), "p_continue"),
        (lambda: spiculated_mass(5.0, _rng(), p_branch=-0.1), "p_branch"),
        (lambda: spiculated_mass(5.0, _rng(), n_segments=-3), "n_segments"),
        (lambda: spiculated_mass(5.0, _rng(), step_mm=0.0), "step_mm"),
        (lambda: spiculated_mass(5.0, _rng(), taper=0.0), "taper"),
        (lambda: calcification_cluster(0, _rng()), "n_specks"),
        (lambda: calcification_cluster("many", _rng()), "n_specks"),
        (lambda: calcification_cluster(2.5, _rng()), "n_specks"),
        (lambda: calcification_cluster(51, _rng()), "n_specks"),
        (lambda: calcification_cluster(5, _rng(), radius_range_mm=(0.2, 0.1)), "radius_range"),
        (lambda: calcification_cluster(5, _rng(), min_gap_mm=-1.0), "min_gap_mm"),
        (lambda: calcification_cluster(5, _rng(), region_mm=0.0), "region_mm"),
        (lambda: gaussian_random_sphere(_directions(3), _rng(), sigma_rel=-1.0), "sigma_rel"),
        (lambda: gaussian_random_sphere(np.zeros((2, 3)), _rng(), sigma_rel=0.1), "directions"),
    ],
)
def test_bad_inputs_name_the_parameter(call, name):
    with pytest.raises(LesionShapeError, match=name):
        call()
