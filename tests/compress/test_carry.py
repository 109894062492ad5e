"""Tests of phantomgen.compress.carry: point location in a tet mesh and carrying by a
displacement."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from fem.mesh import box_mesh, half_ellipsoid_mesh, orient
from phantomgen.compress import carry
from phantomgen.compress.carry import PointLocation, carry_points, locate_points, tet_barycentric

# --------------------------------------------------------------------------- fixtures


def cube_mesh():
    """[0, 30]^3 mm in 3 x 3 x 3 cells, 162 tets."""
    m = box_mesh((3, 3, 3), size=(30.0, 30.0, 30.0))
    return np.asarray(m.nodes), np.asarray(m.tets)


def delaunay_mesh(n=80, seed=4):
    """Irregular tets: Delaunay of random points in [0, 10]^3 mm plus the cube's corners."""
    rng = np.random.default_rng(seed)
    corners = np.array(np.meshgrid([0, 10], [0, 10], [0, 10], indexing="ij")).reshape(3, -1).T
    pts = np.vstack([corners, rng.uniform(0.0, 10.0, (n, 3))])
    return pts, orient(pts, Delaunay(pts).simplices)


def brute_bary(nodes, tets, p):
    """(m, 4) barycentric coordinates of one point in EVERY tet (4 x 4 solve per tet)."""
    x = nodes[tets]  # (m, 4, 3)
    a = np.concatenate([x.transpose(0, 2, 1), np.ones((len(tets), 1, 4))], axis=1)
    rhs = np.broadcast_to(np.append(p, 1.0), (len(tets), 4))[..., None]
    return np.linalg.solve(a, rhs)[..., 0]


def boundary_triangles(nodes, tets):
    faces, owner = carry._boundary_faces_with_owner(np.asarray(tets, np.int64))
    return faces, owner


def brute_distance(nodes, faces, p):
    """(f,) exact distances from one point to every face (trimesh's closest point)."""
    tri = nodes[faces]
    q = trimesh.triangles.closest_point(tri, np.broadcast_to(p, (len(faces), 3)))
    return np.linalg.norm(q - p, axis=1)


def interior_points(nodes, tets, n, rng, margin=1e-3):
    """Random points strictly inside random tets: (points, tet, bary)."""
    tet = rng.integers(0, len(tets), n)
    b = rng.dirichlet(np.ones(4), n)
    b = margin + (1.0 - 4 * margin) * b  # keep off the faces: a unique containing tet
    return np.einsum("pi,pij->pj", b, nodes[tets[tet]]), tet, b


# --------------------------------------------------------------------------- brute-force twin


@pytest.mark.parametrize("mesh", [cube_mesh, delaunay_mesh], ids=["cube", "delaunay"])
def test_locate_matches_brute_force_inside(mesh):
    nodes, tets = mesh()
    rng = np.random.default_rng(1)
    lo, hi = nodes.min(0), nodes.max(0)
    pts = lo + rng.random((300, 3)) * (hi - lo)  # the meshes are boxes: all inside
    loc = locate_points(nodes, tets, pts)
    assert loc.inside.all() and (loc.distance_mm == 0).all()
    assert loc.tet.dtype == np.int64 and loc.bary.shape == (300, 4)
    for i, p in enumerate(pts):  # slow reference: every tet for every point
        lam = brute_bary(nodes, tets, p)
        containing = np.flatnonzero(lam.min(axis=1) >= -1e-12)
        assert containing.size >= 1
        assert loc.tet[i] in containing
        np.testing.assert_allclose(loc.bary[i], lam[loc.tet[i]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(loc.bary.sum(axis=1), 1.0, rtol=0, atol=1e-13)
    recon = np.einsum("pi,pij->pj", loc.bary, nodes[tets[loc.tet]])
    np.testing.assert_allclose(recon, pts, rtol=0, atol=1e-12)
    # Zero displacement: every point stays where it is.
    moved, _ = carry_points(nodes, tets, np.zeros_like(nodes), pts, location=loc)
    np.testing.assert_allclose(moved, pts, rtol=0, atol=1e-12)


def test_locate_matches_brute_force_outside():
    nodes, tets = delaunay_mesh()
    faces, owner = boundary_triangles(nodes, tets)
    rng = np.random.default_rng(2)
    # Points in a 3 mm shell around the [0, 10]^3 hull (outside it on at least one axis).
    pts = rng.uniform(-3.0, 13.0, (400, 3))
    pts = pts[((pts < 0) | (pts > 10)).any(axis=1)][:150]
    loc = locate_points(nodes, tets, pts)
    assert not loc.inside.any()
    for i, p in enumerate(pts):
        assert brute_bary(nodes, tets, p).min(axis=1).max() < 0  # in no tet
        d = brute_distance(nodes, faces, p)
        assert loc.distance_mm[i] == pytest.approx(d.min(), abs=1e-12)
        # The chosen tet owns a boundary face at that distance.
        mine = owner == loc.tet[i]
        assert d[mine].min() == pytest.approx(d.min(), abs=1e-12)
    recon = np.einsum("pi,pij->pj", loc.bary, nodes[tets[loc.tet]])
    np.testing.assert_allclose(recon, pts, rtol=0, atol=1e-11)
    np.testing.assert_allclose(loc.bary.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    assert (loc.bary.min(axis=1) < 0).all()  # extrapolation


def test_tet_barycentric_matches_solve():
    nodes, tets = delaunay_mesh()
    rng = np.random.default_rng(3)
    ids = rng.integers(0, len(tets), 50)
    pts = rng.uniform(-2, 12, (50, 3))
    b = tet_barycentric(nodes, tets, ids, pts)
    ref = np.array([brute_bary(nodes, tets[[t]], p)[0] for t, p in zip(ids, pts, strict=True)])
    np.testing.assert_allclose(b, ref, rtol=0, atol=1e-11)


def test_triangle_distance_matches_trimesh():
    rng = np.random.default_rng(5)
    tri = rng.normal(size=(20_000, 3, 3))
    p = 2.0 * rng.normal(size=(20_000, 3))
    a, ab, ac = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    dot = carry._dot
    d = carry._triangle_distance(p, a, ab, ac, dot(ab, ab), dot(ab, ac), dot(ac, ac))
    ref = np.linalg.norm(p - trimesh.triangles.closest_point(tri, p), axis=1)
    np.testing.assert_allclose(d, ref, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- carrying


def test_affine_field_reproduced_inside_and_outside():
    m = half_ellipsoid_mesh(axes=(60.0, 80.0, 50.0), n=4)
    nodes, tets = np.asarray(m.nodes), np.asarray(m.tets)
    rng = np.random.default_rng(6)
    a = np.array([[-0.3, 0.05, 0.1], [0.02, 0.15, -0.07], [0.1, -0.04, 0.12]])
    b = np.array([3.0, -2.0, 5.0])
    u = nodes @ a.T + b
    lo, hi = nodes.min(0) - 5.0, nodes.max(0) + 5.0
    pts = lo + rng.random((3000, 3)) * (hi - lo)
    moved, loc = carry_points(nodes, tets, u, pts)
    assert 0 < loc.n_outside < len(pts) and loc.inside.any()
    expected = pts + pts @ a.T + b
    scale = np.abs(expected).max()
    np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-10 * scale)
    out = ~loc.inside
    assert (loc.distance_mm[out] > 0).all() and (loc.distance_mm[~out] == 0).all()


def test_nodes_map_to_node_plus_displacement():
    m = half_ellipsoid_mesh(n=3)
    nodes, tets = np.asarray(m.nodes), np.asarray(m.tets)
    u = np.random.default_rng(7).normal(scale=3.0, size=nodes.shape)
    moved, loc = carry_points(nodes, tets, u, nodes)
    assert loc.inside.all()
    # Exact up to rounding: one coordinate is 1, the others 0 (to ~1e-16).
    np.testing.assert_allclose(moved, nodes + u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(loc.bary.max(axis=1), 1.0, rtol=0, atol=1e-13)


def test_outside_flat_face_edge_and_corner_distances():
    nodes, tets = cube_mesh()  # [0, 30]^3
    pts = np.array(
        [
            [15.0, 12.0, 31.7],  # 1.7 mm above the face z = 30
            [4.0, -0.25, 22.0],  # 0.25 mm in front of y = 0
            [-1.0, -2.0, 15.0],  # beyond the edge x = y = 0
            [33.0, 34.0, 35.0],  # beyond the corner (30, 30, 30)
            [15.0, 12.0, 30.0],  # on the face: inside, distance 0
            [10.0, 10.0, 10.0],  # an interior node
        ]
    )
    loc = locate_points(nodes, tets, pts)
    np.testing.assert_array_equal(loc.inside, [False, False, False, False, True, True])
    np.testing.assert_allclose(
        loc.distance_mm, [1.7, 0.25, np.sqrt(5.0), np.sqrt(50.0), 0.0, 0.0], rtol=0, atol=1e-12
    )
    # The face point's tet touches z = 30; the point above it is extrapolated from such a tet.
    for i in (0, 4):
        assert nodes[tets[loc.tet[i]], 2].max() == 30.0
    assert (loc.bary[0] < 0).any()
    recon = np.einsum("pi,pij->pj", loc.bary, nodes[tets[loc.tet]])
    np.testing.assert_allclose(recon, pts, rtol=0, atol=1e-12)


def test_location_reuse_and_mismatch():
    nodes, tets = cube_mesh()
    rng = np.random.default_rng(8)
    pts = rng.uniform(-1.0, 31.0, (500, 3))
    u1, u2 = rng.normal(size=nodes.shape), rng.normal(size=nodes.shape)
    m1, loc = carry_points(nodes, tets, u1, pts)
    m2, loc2 = carry_points(nodes, tets, u2, pts, location=loc)
    assert loc2 is loc
    m1_again, _ = carry_points(nodes, tets, u1, pts, location=loc)
    np.testing.assert_array_equal(m1_again, m1)
    assert not np.allclose(m1, m2)
    with pytest.raises(ValueError, match="does not match"):
        carry_points(nodes, tets, u1, pts + 1.0, location=loc)
    with pytest.raises(ValueError, match="location has 500 points"):
        carry_points(nodes, tets, u1, pts[:10], location=loc)


def test_chunking_does_not_change_the_result():
    nodes, tets = delaunay_mesh()
    pts = np.random.default_rng(9).uniform(-2.0, 12.0, (700, 3))
    a = locate_points(nodes, tets, pts)
    b = locate_points(nodes, tets, pts, chunk=7)
    np.testing.assert_array_equal(a.tet, b.tet)
    np.testing.assert_array_equal(a.inside, b.inside)
    np.testing.assert_allclose(a.bary, b.bary, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.distance_mm, b.distance_mm, rtol=0, atol=1e-15)


def test_point_location_is_frozen_and_read_only():
    nodes, tets = cube_mesh()
    loc = locate_points(nodes, tets, np.array([[1.0, 2.0, 3.0], [-1.0, 2.0, 3.0]]))
    assert len(loc) == 2 and loc.n_outside == 1
    with pytest.raises(AttributeError):
        loc.tet = np.zeros(2, np.int64)
    with pytest.raises(ValueError):
        loc.bary[0, 0] = 2.0
    with pytest.raises(ValueError, match="PointLocation needs"):
        PointLocation(np.zeros(2, np.int64), np.zeros((3, 4)), np.ones(2, bool), np.zeros(2))


def test_no_points():
    nodes, tets = cube_mesh()
    loc = locate_points(nodes, tets, np.zeros((0, 3)))
    assert len(loc) == 0 and loc.bary.shape == (0, 4)
    moved, _ = carry_points(nodes, tets, np.zeros_like(nodes), np.zeros((0, 3)))
    assert moved.shape == (0, 3)


def notched_box():
    """[0, 40]^3 mm without the quarter x > 20, y > 20 (a notch along z): not convex."""
    m = box_mesh((4, 4, 4), size=(40.0, 40.0, 40.0))
    nodes, tets = np.asarray(m.nodes), np.asarray(m.tets)
    c = nodes[tets].mean(axis=1)
    return nodes, tets[~((c[:, 0] > 20) & (c[:, 1] > 20))]


@pytest.mark.parametrize(("k_nearest", "walk_steps"), [(4, 6), (1, 0), (1, 1), (2, 50)], ids=str)
def test_non_convex_mesh_every_round(monkeypatch, k_nearest, walk_steps):
    # Few candidates / no walk push points into the exhaustive bin round: same answer.
    monkeypatch.setattr(carry, "_K_NEAREST", k_nearest)
    monkeypatch.setattr(carry, "_WALK_STEPS", walk_steps)
    nodes, tets = notched_box()
    rng = np.random.default_rng(12)
    pts = rng.uniform(-2.0, 42.0, (400, 3))
    known = np.array([[30.0, 30.0, 20.0], [21.0, 35.0, 5.0], [19.0, 35.0, 5.0], [35, 19.5, 39]])
    pts = np.vstack([known, pts])
    loc = locate_points(nodes, tets, pts)
    np.testing.assert_array_equal(loc.inside[:4], [False, False, True, True])
    np.testing.assert_allclose(loc.distance_mm[:4], [10.0, 1.0, 0.0, 0.0], rtol=0, atol=1e-12)
    truth = (
        (pts >= 0).all(axis=1) & (pts <= 40).all(axis=1) & ~((pts[:, 0] > 20) & (pts[:, 1] > 20))
    )
    np.testing.assert_array_equal(loc.inside, truth)
    assert (loc.bary[loc.inside].min(axis=1) >= -1e-9).all()
    recon = np.einsum("pi,pij->pj", loc.bary, nodes[tets[loc.tet]])
    np.testing.assert_allclose(recon, pts, rtol=0, atol=1e-11)


def test_matches_scipy_find_simplex():
    # An independent twin: scipy's Delaunay point location on the same tets.
    rng = np.random.default_rng(13)
    d = Delaunay(rng.random((2000, 3)) * 100.0)
    pts = rng.uniform(-5.0, 105.0, (20_000, 3))
    loc = locate_points(d.points, d.simplices, pts)
    ref = d.find_simplex(pts)
    np.testing.assert_array_equal(loc.inside, ref >= 0)
    np.testing.assert_array_equal(loc.tet[loc.inside], ref[ref >= 0])
    t = d.transform[ref[ref >= 0]]
    b = np.einsum("pij,pj->pi", t[:, :3], pts[ref >= 0] - t[:, 3])
    b = np.column_stack([b, 1.0 - b.sum(axis=1)])
    np.testing.assert_allclose(loc.bary[loc.inside], b, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- larger case


def test_large_case_all_located_correctly():
    m = half_ellipsoid_mesh(n=13)  # 52 728 tets
    nodes, tets = np.asarray(m.nodes), np.asarray(m.tets)
    rng = np.random.default_rng(10)
    pin, tin, bin_ = interior_points(nodes, tets, 90_000, rng)
    # 10 k points 0.05-2 mm outside, off boundary faces along their outward normals.
    faces, _ = boundary_triangles(nodes, tets)
    surf = trimesh.Trimesh(nodes, faces, process=False)
    s, fi = trimesh.sample.sample_surface(surf, 10_000, seed=11)
    off = rng.uniform(0.05, 2.0, len(s))
    pout = s + surf.face_normals[fi] * off[:, None]
    pts = np.vstack([pin, pout])

    t0 = time.perf_counter()
    loc = locate_points(nodes, tets, pts)
    dt = time.perf_counter() - t0
    print(f"\nlocate_points: {len(pts)} points in {len(tets)} tets: {dt:.2f} s")

    n = len(pin)
    assert loc.inside[:n].all()
    np.testing.assert_array_equal(loc.tet[:n], tin)
    np.testing.assert_allclose(loc.bary[:n], bin_, rtol=0, atol=1e-10)
    assert not loc.inside[n:].any()
    assert (loc.distance_mm[n:] <= off + 1e-9).all() and (loc.distance_mm[n:] > 0).all()
    recon = np.einsum("pi,pij->pj", loc.bary, nodes[tets[loc.tet]])
    np.testing.assert_allclose(recon, pts, rtol=0, atol=1e-9)
    # Exact distance to the mesh for a subset, against trimesh's closest point.
    sub = rng.choice(np.arange(n, len(pts)), 500, replace=False)
    _, ref, _ = trimesh.proximity.closest_point(surf, pts[sub])
    np.testing.assert_allclose(loc.distance_mm[sub], ref, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- bad input


def test_bad_input_errors():
    nodes, tets = cube_mesh()
    pts = np.array([[1.0, 1.0, 1.0]])
    u = np.zeros_like(nodes)
    bad_nodes = nodes.copy()
    bad_nodes[5, 1] = np.nan
    with pytest.raises(ValueError, match="nodes: NaN or inf in 1 rows"):
        locate_points(bad_nodes, tets, pts)
    with pytest.raises(ValueError, match="points: NaN or inf"):
        locate_points(nodes, tets, np.array([[1.0, np.inf, 0.0]]))
    with pytest.raises(ValueError, match=r"points must be \(p, 3\)"):
        locate_points(nodes, tets, np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"nodes must be \(n, 3\)"):
        locate_points(nodes[:, :2], tets, pts)
    with pytest.raises(ValueError, match=r"tets must be \(m, 4\)"):
        locate_points(nodes, tets[:, :3], pts)
    with pytest.raises(ValueError, match="integer node ids"):
        locate_points(nodes, tets.astype(float), pts)
    with pytest.raises(ValueError, match="outside 0..63"):
        locate_points(nodes, np.vstack([tets, [[0, 1, 2, 64]]]), pts)
    with pytest.raises(ValueError, match="outside 0..63"):
        locate_points(nodes, np.vstack([tets, [[0, 1, 2, -1]]]), pts)
    with pytest.raises(ValueError, match="degenerate"):
        locate_points(nodes, np.vstack([tets, [[0, 1, 2, 3]]]), pts)  # collinear nodes
    with pytest.raises(ValueError, match="chunk"):
        locate_points(nodes, tets, pts, chunk=0)
    with pytest.raises(ValueError, match="tol"):
        locate_points(nodes, tets, pts, tol=-1.0)
    with pytest.raises(ValueError, match=r"displacement must be \(64, 3\)"):
        carry_points(nodes, tets, u[:-1], pts)
    u_bad = u.copy()
    u_bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="displacement: NaN or inf"):
        carry_points(nodes, tets, u_bad, pts)
    with pytest.raises(ValueError, match="tet_ids"):
        tet_barycentric(nodes, tets, np.array([len(tets)]), pts)
