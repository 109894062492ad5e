"""The L-buffer projector against analytic chords and a brute-force ray tracer."""

import numpy as np
import pytest
import trimesh

from phantomgen.core.geometry import GeometryError, View
from phantomgen.xray.project import ProjectionError, path_lengths, project_vertices


def moller_trumbore_path_length(vertices, faces, source, targets):
    """Slow obviously-correct reference: Σ sign(n·d)·t over every triangle, one ray at a time."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    e1, e2 = b - a, c - a
    normal = np.cross(e1, e2)
    out = np.zeros(len(targets))
    for k, target in enumerate(targets):
        d = target - source
        length = np.linalg.norm(d)
        d = d / length
        pvec = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = source - a
        uu = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        vv = (qvec @ d) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        hit = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (t > 0)
        out[k] = np.sum(np.sign(normal[hit] @ d) * t[hit])
    return out


def chord(source, targets, centre, radius):
    d = targets - source
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    oc = source - centre
    b = d @ oc
    disc = b * b - (oc @ oc - radius**2)
    return np.where(disc > 0, 2 * np.sqrt(np.maximum(disc, 0)), 0.0)


def square_view(n=121, pitch=1.0, sid=700.0):
    half = (n - 1) / 2 * pitch
    return View((0, 0, sid), (-half, -half, 0), (1, 0, 0), (0, 1, 0), (pitch, pitch), (n, n))


def test_sphere_path_length_within_tessellation_bounds():
    radius, centre = 40.0, np.array([3.0, -2.0, 150.0])
    m = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    view = square_view(161, 0.75)
    length = path_lengths(m.vertices + centre, m.faces, view, dtype=np.float64)
    targets = view.pixel_centres()
    s = np.array(view.source_mm)
    # The polyhedron lies between its inscribed and circumscribed spheres.
    r_in = np.abs(np.einsum("ij,ij->i", m.face_normals, m.triangles_center)).min()
    outer = chord(s, targets, centre, radius)
    inner = chord(s, targets, centre, r_in)
    assert np.all(length <= outer + 1e-9)
    assert np.all(length >= inner - 1e-9)
    central = chord(s, targets, centre, 0.9 * radius) > 0
    assert np.max(np.abs(length - outer)[central] / outer[central]) < 2e-3
    assert length.max() == pytest.approx(2 * radius, rel=1e-3)


def test_ellipsoid_path_length_matches_analytic_chord():
    axes = np.array([30.0, 20.0, 12.0])
    centre = np.array([0.0, 5.0, 120.0])
    m = trimesh.creation.icosphere(subdivisions=6)
    v = m.vertices * axes + centre
    view = square_view(101, 0.8)
    length = path_lengths(v, m.faces, view, dtype=np.float64)
    # Analytic chord of the ellipsoid: scale space so it becomes the unit sphere.
    s = (np.array(view.source_mm) - centre) / axes
    targets = (view.pixel_centres() - centre) / axes
    d = targets - s
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    b = dn @ s
    disc = b * b - (s @ s - 1)
    t_unit = np.where(disc > 0, 2 * np.sqrt(np.maximum(disc, 0)), 0.0)
    exact = t_unit * np.linalg.norm(dn * axes, axis=-1)  # back to mm along the ray
    well_inside = disc > 0.1  # away from the silhouette, where facets dominate
    rel = np.abs(length - exact)[well_inside] / exact[well_inside]
    assert rel.max() < 2e-3
    assert np.abs(length - exact).max() < 1.0  # mm, at the silhouette


def test_crossing_signs_sum_to_zero_and_counts_are_even():
    m = trimesh.creation.torus(major_radius=30, minor_radius=10)
    view = square_view(131, 0.6)
    side_on = m.vertices[:, [0, 2, 1]] * [1, 1, -1]  # axis along y: rays cross the ring twice
    _, crossings = path_lengths(
        side_on + [0, 0, 200], m.faces, view, return_crossings=True, check_closed=True
    )
    assert set(np.unique(crossings)) <= {0, 2, 4}
    assert np.count_nonzero(crossings == 4) > 0  # rays through both sides of the ring


def test_matches_brute_force_moller_trumbore_on_random_rays():
    rng = np.random.default_rng(7)
    m = trimesh.creation.icosphere(subdivisions=3, radius=25.0)
    # An irregular closed mesh: a randomly stretched, displaced sphere plus a second component.
    v = m.vertices * [1.0, 0.7, 0.5] * (1 + 0.1 * rng.standard_normal((len(m.vertices), 1)))
    second = trimesh.creation.box(extents=(8, 9, 10))
    verts = np.vstack([v + [0, 0, 300], second.vertices + [40, 10, 280]])
    faces = np.vstack([m.faces, second.faces + len(v)])
    view = View(
        (5.0, -3.0, 640.0),
        (-70.3, -60.1, 0.0),
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.917, 0.733),
        (180, 170),
    )
    length = path_lengths(verts, faces, view, dtype=np.float64)
    idx = rng.choice(length.size, 400, replace=False)
    idx = np.concatenate([idx, np.flatnonzero(length.ravel() > 0)[:200]])
    targets = view.pixel_centres().reshape(-1, 3)[idx]
    ref = moller_trumbore_path_length(verts, faces, np.array(view.source_mm), targets)
    got = length.ravel()[idx]
    assert np.count_nonzero(ref) > 150
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def grid_box():
    """A subdivided box whose vertices and edges project exactly onto pixel centres."""
    box = trimesh.creation.box(extents=(20.0, 20.0, 250.0))
    for _ in range(3):
        box = box.subdivide()  # midpoints: vertex coordinates stay dyadic (exact)
    return box.vertices + [0.0, 0.0, 625.0], box.faces


def test_rays_through_shared_edges_and_vertices_count_once():
    v, f = grid_box()
    # Source at z = 1000, detector at z = 0: magnification exactly 4 at z = 750, 2 at z = 500.
    view = View((0, 0, 1000.0), (-60.0, -60.0, 0.0), (1, 0, 0), (0, 1, 0), (1.0, 1.0), (121, 121))
    caps = np.isin(v[:, 2], [500.0, 750.0])
    xy = project_vertices(v[caps], view)
    assert np.all(xy == np.round(xy))  # every cap vertex projects exactly onto a pixel centre
    length, crossings = path_lengths(v, f, view, dtype=np.float64, return_crossings=True)
    # Rays through the far face inside |x|, |y| <= 20 px of centre cross top and bottom faces only.
    targets = view.pixel_centres()
    exact = 250.0 * np.linalg.norm(targets - view.source_mm, axis=-1) / 1000.0
    core = (np.abs(targets[..., 0]) <= 20) & (np.abs(targets[..., 1]) <= 20)
    np.testing.assert_allclose(length[core], exact[core], rtol=1e-12)
    assert np.all(crossings[core] == 2)
    assert set(np.unique(crossings)) <= {0, 2}
    # Also through the sides: analytic path of the ray x(z) = px (1000 − z)/1000 in the box.
    px, py = targets[..., 0], targets[..., 1]
    m = np.maximum(np.abs(px), np.abs(py))
    z_lo = np.clip(1000.0 - 10.0 * 1000.0 / np.maximum(m, 1e-12), 500.0, 750.0)
    expected = np.where(m <= 20, 250.0, 750.0 - z_lo) * exact / 250.0
    expected = np.where(m >= 40, 0.0, expected)
    on_boundary = np.isin(m, [20.0, 40.0])  # grazing the box edges: either side is right
    np.testing.assert_allclose(length[~on_boundary], expected[~on_boundary], atol=1e-9)


def test_open_mesh_is_rejected():
    m = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    with pytest.raises(ProjectionError, match="not closed"):
        path_lengths(m.vertices + [0, 0, 200], m.faces[1:], square_view(81, 1.0))


def test_inverted_normals_are_rejected():
    m = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    with pytest.raises(ProjectionError, match="inward"):
        path_lengths(m.vertices + [0, 0, 200], m.faces[:, ::-1], square_view(81, 1.0))


def test_source_inside_mesh_is_rejected():
    m = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    with pytest.raises(ProjectionError, match="source"):
        path_lengths(m.vertices + [0, 0, 690], m.faces, square_view(81, 1.0))


def test_zero_pixel_size_is_rejected():
    with pytest.raises(GeometryError, match="pixel_mm"):
        View((0, 0, 700), (0, 0, 0), (1, 0, 0), (0, 1, 0), (0.0, 1.0), (10, 10))


def test_chunking_does_not_change_result_and_inputs_untouched():
    m = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    v = m.vertices + [0, 0, 200]
    v_before, f_before = v.copy(), m.faces.copy()
    view = square_view(101, 0.7)
    big = path_lengths(v, m.faces, view, dtype=np.float64)
    small = path_lengths(v, m.faces, view, dtype=np.float64, max_pairs=5000)
    np.testing.assert_allclose(small, big, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(v, v_before)
    np.testing.assert_array_equal(m.faces, f_before)
