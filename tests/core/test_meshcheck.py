"""Tests of phantomgen.core.meshcheck: surface validity, intersections, nesting."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh

from phantomgen.core import meshcheck as mc
from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.meshcheck import (
    points_inside,
    self_intersecting_pairs,
    surface_problems,
    surfaces_intersect,
    validate_phantom,
    validate_surface,
)
from phantomgen.core.phantom import PhantomFormatError, Surface, SurfacePhantom

# --------------------------------------------------------------------------- fixtures


def sphere(subdivisions=2, radius=1.0, center=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + np.asarray(center), np.asarray(s.faces, dtype=np.int64)


def concat(*meshes):
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def tetra(idx, pts):
    """Outward faces of the tetrahedron on vertex indices ``idx`` (positions ``pts``)."""
    faces = []
    for k in range(4):
        tri = [idx[j] for j in range(4) if j != k]
        a, b, c = (pts[t] for t in tri)
        if np.dot(np.cross(b - a, c - a), pts[idx[k]] - a) > 0:
            tri = tri[::-1]
        faces.append(tri)
    return faces


def soup(rng, n, size=0.25):
    """n random triangles (no shared vertices) in the unit cube."""
    centres = rng.random((n, 1, 3))
    v = (centres + size * rng.standard_normal((n, 3, 3))).reshape(-1, 3)
    return v, np.arange(3 * n).reshape(n, 3)


# --------------------------------------------------------------------------- brute-force twin


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _crs(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _segment_hits_triangle(p, q, a, b, c):
    """Möller-Trumbore for the closed segment pq and the closed triangle abc."""
    d, e1, e2 = _sub(q, p), _sub(b, a), _sub(c, a)
    h = _crs(d, e2)
    det = _dot(e1, h)
    if det == 0.0:  # parallel to the plane (coplanar pairs are handled separately)
        return False
    s = _sub(p, a)
    u = _dot(s, h) / det
    if u < 0.0 or u > 1.0:
        return False
    qv = _crs(s, e1)
    w = _dot(d, qv) / det
    if w < 0.0 or u + w > 1.0:
        return False
    t = _dot(e2, qv) / det
    return 0.0 <= t <= 1.0


def _orient2(a, b, c):
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _segments_cross_2d(p, q, r, s):
    d1, d2 = _orient2(r, s, p), _orient2(r, s, q)
    d3, d4 = _orient2(p, q, r), _orient2(p, q, s)
    if ((d1 > 0 and d2 < 0) or (d1 < 0 and d2 > 0)) and (
        (d3 > 0 and d4 < 0) or (d3 < 0 and d4 > 0)
    ):
        return True

    def on(a, b, c):  # c on segment ab, given collinear
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(
            a[1], b[1]
        )

    return (
        (d1 == 0 and on(r, s, p))
        or (d2 == 0 and on(r, s, q))
        or (d3 == 0 and on(p, q, r))
        or (d4 == 0 and on(p, q, s))
    )


def _point_in_triangle_2d(p, a, b, c):
    o1, o2, o3 = _orient2(a, b, p), _orient2(b, c, p), _orient2(c, a, p)
    return (o1 >= 0 and o2 >= 0 and o3 >= 0) or (o1 <= 0 and o2 <= 0 and o3 <= 0)


def brute_tri_tri(ta, tb):
    """Obviously-correct test of two closed triangles (3 tuples of 3 floats each)."""
    n = _crs(_sub(ta[1], ta[0]), _sub(ta[2], ta[0]))
    scale = max(abs(x) for t in (ta, tb) for p in t for x in p) or 1.0
    dist = [_dot(n, _sub(p, ta[0])) for p in tb]
    if all(abs(d) <= 1e-12 * scale * max(abs(x) for x in n) for d in dist):
        # coplanar: drop the dominant axis of the normal, then 2D tests
        k = max(range(3), key=lambda i: abs(n[i]))
        a2 = [tuple(p[i] for i in range(3) if i != k) for p in ta]
        b2 = [tuple(p[i] for i in range(3) if i != k) for p in tb]
        for i, j in itertools.product(range(3), range(3)):
            if _segments_cross_2d(a2[i], a2[(i + 1) % 3], b2[j], b2[(j + 1) % 3]):
                return True
        return _point_in_triangle_2d(a2[0], *b2) or _point_in_triangle_2d(b2[0], *a2)
    for t, o in ((ta, tb), (tb, ta)):
        for i in range(3):
            if _segment_hits_triangle(t[i], t[(i + 1) % 3], *o):
                return True
    return False


def brute_self_pairs(v, f):
    tri = [tuple(tuple(float(x) for x in v[i]) for i in face) for face in f]
    out = set()
    for i, j in itertools.combinations(range(len(f)), 2):
        if set(f[i].tolist()) & set(f[j].tolist()):
            continue
        if brute_tri_tri(tri[i], tri[j]):
            out.add((i, j))
    return out


def brute_cross_pairs(v1, f1, v2, f2):
    t1 = [tuple(tuple(float(x) for x in v1[i]) for i in face) for face in f1]
    t2 = [tuple(tuple(float(x) for x in v2[i]) for i in face) for face in f2]
    return {
        (i, j)
        for i, j in itertools.product(range(len(f1)), range(len(f2)))
        if brute_tri_tri(t1[i], t2[j])
    }


def as_set(pairs):
    assert pairs.ndim == 2 and pairs.shape[1] == 2
    assert pairs.dtype.kind == "i"
    return {tuple(p) for p in pairs.tolist()}


def test_brute_force_reference_sanity():
    a = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    piercing = ((0.2, 0.2, -1.0), (0.2, 0.2, 1.0), (3.0, 3.0, 0.5))
    above = ((0.2, 0.2, 0.1), (0.3, 0.2, 1.0), (0.2, 0.3, 1.0))
    coplanar_in = ((0.1, 0.1, 0.0), (0.2, 0.1, 0.0), (0.1, 0.2, 0.0))
    coplanar_out = ((1.1, 1.1, 0.0), (2.0, 1.1, 0.0), (1.1, 2.0, 0.0))
    assert brute_tri_tri(a, piercing)
    assert not brute_tri_tri(a, above)
    assert brute_tri_tri(a, coplanar_in) and brute_tri_tri(coplanar_in, a)
    assert not brute_tri_tri(a, coplanar_out)


# --------------------------------------------------------------------------- vectorized vs brute


@pytest.mark.parametrize("seed", range(6))
def test_self_pairs_match_brute_force_on_soups(seed):
    rng = np.random.default_rng(seed)
    v, f = soup(rng, 70)
    got = as_set(self_intersecting_pairs(v, f))
    want = brute_self_pairs(v, f)
    assert len(want) > 20  # the soup really intersects
    assert got == want


@pytest.mark.parametrize("seed", range(4))
def test_self_pairs_match_brute_force_on_coplanar_soups(seed):
    rng = np.random.default_rng(100 + seed)
    v, f = soup(rng, 50, size=0.15)
    v[: 3 * 35, 2] = 0.5  # 35 triangles in the plane z = 0.5, 15 crossing it
    got = as_set(self_intersecting_pairs(v, f))
    want = brute_self_pairs(v, f)
    coplanar = {(i, j) for i, j in want if j < 35}
    assert len(coplanar) > 10
    assert got == want


@pytest.mark.parametrize("seed", range(4))
def test_self_pairs_match_brute_force_on_noisy_meshes(seed):
    """Shared vertices: pairs sharing one are excluded by both."""
    rng = np.random.default_rng(200 + seed)
    v, f = sphere(1)
    v = v + 0.35 * rng.standard_normal(v.shape)
    got = as_set(self_intersecting_pairs(v, f))
    want = brute_self_pairs(v, f)
    assert len(want) > 0
    assert got == want


def test_self_pairs_match_brute_force_with_mixed_sizes(monkeypatch):
    """Tiny and huge triangles land in different size classes; every query path agrees."""
    rng = np.random.default_rng(7)
    parts = [soup(rng, 30, size=s) for s in (0.002, 0.02, 0.2, 2.0)]
    v, f = concat(*parts)
    want = brute_self_pairs(v, f)
    assert len(want) > 10
    assert as_set(self_intersecting_pairs(v, f)) == want
    monkeypatch.setattr(mc, "_MERGE_FRACTION", 0.0)  # one tree per size class
    assert as_set(self_intersecting_pairs(v, f)) == want
    monkeypatch.setattr(mc, "_SMALL_CLASS", 0)  # cross-class pairs via sparse_distance_matrix
    assert as_set(self_intersecting_pairs(v, f)) == want
    monkeypatch.setattr(mc, "_CHUNK", 7)  # many chunks
    assert as_set(self_intersecting_pairs(v, f)) == want


@pytest.mark.parametrize("seed", range(3))
def test_surfaces_intersect_matches_brute_force(seed):
    rng = np.random.default_rng(300 + seed)
    v1, f1 = soup(rng, 40)
    v2, f2 = soup(rng, 35)
    f2 = f2[::-1].copy()  # a different face order
    got = surfaces_intersect(v1, f1, v2, f2)
    want = brute_cross_pairs(v1, f1, v2, f2)
    assert len(want) > 10
    assert as_set(got) == want
    assert np.array_equal(got, np.array(sorted(want)))


def test_pair_output_is_sorted_and_ordered():
    rng = np.random.default_rng(11)
    v, f = soup(rng, 60)
    p = self_intersecting_pairs(v, f)
    assert p.dtype == np.int64 and p.shape[1] == 2
    assert np.all(p[:, 0] < p[:, 1])
    assert np.array_equal(p, np.array(sorted(map(tuple, p.tolist()))))


def test_no_pairs_for_tiny_inputs():
    v, f = soup(np.random.default_rng(0), 1)
    assert self_intersecting_pairs(v, f).shape == (0, 2)
    assert surfaces_intersect(v, f, v, f[:0]).shape == (0, 2)
    assert surfaces_intersect(v, f, v, f).shape == (1, 2)  # a triangle meets itself


# --------------------------------------------------------------------------- surface problems


def test_icosphere_is_valid():
    v, f = sphere(3)
    assert surface_problems(v, f) == []


def test_torus_is_valid():
    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    assert surface_problems(t.vertices, t.faces) == []


def test_open_mesh_reports_three_boundary_edges():
    v, f = sphere(2)
    probs = surface_problems(v, f[1:])
    assert len(probs) == 1
    assert probs[0].startswith("not closed: 3 boundary edges (e.g. between vertices ")
    assert "fill the holes" in probs[0]


def test_inverted_mesh_is_inward():
    v, f = sphere(2)
    probs = surface_problems(v, f[:, ::-1])
    assert len(probs) == 1
    assert probs[0].startswith("inward-oriented (negative volume): 1 of 1 connected components")
    assert "flip the face winding" in probs[0]


def test_one_flipped_face_is_inconsistent():
    v, f = sphere(2)
    f = f.copy()
    f[10] = f[10, ::-1]
    probs = surface_problems(v, f)
    assert len(probs) == 1
    assert probs[0].startswith("inconsistently oriented: 3 edges")


def test_two_tetrahedra_sharing_an_edge_are_non_manifold():
    pts = np.array(
        [[0, 0, -1], [0, 0, 1], [1, -0.5, 0], [1, 0.5, 0], [-1, -0.5, 0], [-1, 0.5, 0]], float
    )
    f = np.array(tetra([0, 1, 2, 3], pts) + tetra([0, 1, 4, 5], pts))
    assert surface_problems(pts, f[:4]) == []  # one tetrahedron alone is fine
    probs = surface_problems(pts, f)
    assert len(probs) == 1
    assert probs[0].startswith("non-manifold: 1 edges shared by more than 2 faces")
    assert "used by 4 faces" in probs[0]


def test_two_tetrahedra_sharing_a_vertex_are_non_manifold():
    pts = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 0, 1], [-1, 0, 0], [-1, 1, 0], [-1, 0, 1]], float
    )
    f = np.array(tetra([0, 1, 2, 3], pts) + tetra([0, 4, 5, 6], pts))
    probs = surface_problems(pts, f)
    assert len(probs) == 1
    assert probs[0].startswith("non-manifold: 1 vertices where separate fans of faces touch")
    assert "e.g. vertex 0, 2 fans" in probs[0]


def test_degenerate_faces():
    v, f = sphere(1)
    v2 = np.vstack([v, [[5.0, 0, 0], [6.0, 0, 0], [7.0, 0, 0]]])
    n = len(v)
    bad = np.vstack([f, [[n, n + 1, n + 2], [0, 0, 1]]])  # collinear, repeated index
    probs = surface_problems(v2, bad)
    assert probs[0].startswith("2 degenerate faces")
    assert any(p.startswith("not closed") for p in probs)


def test_pushed_through_vertex_self_intersects():
    v, f = sphere(2)
    v = v.copy()
    k = 0
    v[k] = -1.2 * v[k]  # through the sphere to the far side
    pairs = self_intersecting_pairs(v, f)
    assert len(pairs) > 0
    around_k = np.flatnonzero((f == k).any(axis=1))
    assert np.all(np.isin(pairs, around_k).any(axis=1))  # each pair involves a moved face
    probs = surface_problems(v, f)
    assert any(p.startswith(f"self-intersecting: {len(pairs)} pairs") for p in probs)


def test_overlapping_spheres_self_intersect_disjoint_are_valid():
    a = sphere(2)
    v, f = concat(a, sphere(2, center=(1.0, 0, 0)))
    pairs = self_intersecting_pairs(v, f)
    assert len(pairs) > 0
    assert np.all(pairs[:, 0] < len(a[1])) and np.all(pairs[:, 1] >= len(a[1]))
    probs = surface_problems(v, f)
    assert len(probs) == 1 and probs[0].startswith("self-intersecting:")
    v, f = concat(a, sphere(2, center=(2.5, 0, 0)))
    assert len(self_intersecting_pairs(v, f)) == 0
    assert surface_problems(v, f) == []


def test_cavity_is_valid_nested_shell_is_not():
    outer = sphere(2)
    inner_v, inner_f = sphere(2, radius=0.5)
    cavity = concat(outer, (inner_v, inner_f[:, ::-1]))
    assert surface_problems(*cavity) == []
    nested = concat(outer, (inner_v, inner_f))
    probs = surface_problems(*nested)
    assert len(probs) == 1 and probs[0].startswith("nested shells: 1 of 2")


def test_bad_indices_and_empty():
    v, f = sphere(1)
    assert surface_problems(v, f[:0]) == ["no faces; the surface is empty"]
    assert surface_problems(v[:5], f)[0].startswith("face index out of range")
    v2 = v.copy()
    v2[3] = np.nan
    assert surface_problems(v2, f)[0].startswith("vertices contain NaN")
    with pytest.raises(ValueError, match="faces must be"):
        surface_problems(v, f[:, :2])


# --------------------------------------------------------------------------- points inside


def test_points_inside_matches_analytic_sphere():
    r = 2.0
    v, f = sphere(4, radius=r)
    rng = np.random.default_rng(5)
    p = rng.uniform(-1.6 * r, 1.6 * r, size=(4000, 3))
    d = np.linalg.norm(p, axis=1)
    p = p[np.abs(d - r) > 0.02 * r]  # the polyhedron lies within 0.2 % of the sphere
    inside = points_inside(v, f, p)
    assert inside.dtype == bool and inside.shape == (len(p),)
    assert np.array_equal(inside, np.linalg.norm(p, axis=1) < r)
    assert 200 < inside.sum() < len(p) - 200
    assert points_inside(v, f, np.empty((0, 3))).shape == (0,)


def test_points_inside_inverted_is_empty():
    v, f = sphere(2)
    assert not points_inside(v, f[:, ::-1], np.zeros((1, 3))).any()


# --------------------------------------------------------------------------- surfaces and phantoms


def surf(name, radius, parent=None, center=(0.0, 0.0, 0.0), material="adipose", sub=2):
    v, f = sphere(sub, radius=radius, center=center)
    return Surface(name, v, f, material, parent)


def test_validate_phantom_nested_spheres_pass():
    ph = SurfacePhantom((surf("skin", 10.0), surf("fgt", 5.0, parent="skin", material="fgt25")))
    validate_phantom(ph)
    validate_phantom(ph, source="somewhere")


def test_validate_phantom_child_outside_parent_fails(tmp_path):
    ph = SurfacePhantom((surf("skin", 10.0), surf("fgt", 12.0, parent="skin")))
    with pytest.raises(PhantomFormatError) as err:
        validate_phantom(ph, source=tmp_path)
    msg = str(err.value)
    assert msg.startswith(f"phantom {tmp_path}: surface 'fgt' is not inside its parent 'skin': ")
    n = len(ph.surface("fgt").vertices)
    assert f"{n} of {n} vertices outside" in msg


def test_validate_phantom_child_crossing_parent_fails():
    ph = SurfacePhantom((surf("skin", 10.0), surf("fgt", 5.0, parent="skin", center=(7, 0, 0))))
    with pytest.raises(PhantomFormatError) as err:
        validate_phantom(ph)
    msg = str(err.value)
    assert "surface 'fgt' is not inside its parent 'skin'" in msg
    assert "vertices outside" in msg
    assert "triangle pairs intersect the parent" in msg


def test_validate_surface_names_file_and_surface(tmp_path):
    good = surf("skin", 10.0)
    validate_surface(good)
    bad = Surface("skin", good.vertices, good.faces[1:], "adipose")
    with pytest.raises(PhantomFormatError) as err:
        validate_surface(bad, source=tmp_path)
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path / 'skin.ply'}: surface 'skin': not closed: 3 boundary")
    with pytest.raises(PhantomFormatError, match=r"^surface 'skin': not closed"):
        validate_surface(bad)


def test_validate_phantom_lists_every_bad_surface(tmp_path):
    a = surf("skin", 10.0)
    b = surf("fgt", 5.0, parent="skin")
    inv = Surface("fgt", b.vertices, b.faces[:, ::-1], "fgt25", "skin")
    opened = Surface("skin", a.vertices, a.faces[2:], "adipose")
    with pytest.raises(PhantomFormatError) as err:
        validate_phantom(SurfacePhantom((opened, inv)), source=tmp_path)
    msg = str(err.value)
    assert str(tmp_path / "skin.ply") in msg and "not closed" in msg
    assert str(tmp_path / "fgt.ply") in msg and "inward-oriented" in msg


def test_read_phantom_validates(tmp_path):
    good = SurfacePhantom((surf("skin", 10.0), surf("fgt", 5.0, parent="skin")))
    write_phantom(good, tmp_path / "good")
    assert [s.name for s in read_phantom(tmp_path / "good").surfaces] == ["skin", "fgt"]
    bad = SurfacePhantom((surf("skin", 10.0), surf("fgt", 12.0, parent="skin")))
    write_phantom(bad, tmp_path / "bad")
    with pytest.raises(PhantomFormatError, match="'fgt' is not inside its parent 'skin'"):
        read_phantom(tmp_path / "bad")
    assert len(read_phantom(tmp_path / "bad", validate=False).surfaces) == 2


# --------------------------------------------------------------------------- purity


def test_inputs_are_not_modified():
    rng = np.random.default_rng(3)
    v, f = sphere(2)
    v = v + 0.05 * rng.standard_normal(v.shape)
    f = f.astype(np.int32)  # also a dtype that needs converting
    v2, f2 = soup(rng, 20)
    pts = rng.random((50, 3))
    copies = [a.copy() for a in (v, f, v2, f2, pts)]
    surface_problems(v, f)
    self_intersecting_pairs(v, f)
    surfaces_intersect(v, f, v2, f2)
    points_inside(v, f, pts)
    surface_problems(v[:, :], f[:, ::-1])
    for a, c in zip((v, f, v2, f2, pts), copies, strict=True):
        assert a.dtype == c.dtype and np.array_equal(a, c)


def test_read_only_and_non_contiguous_inputs():
    v, f = sphere(2)
    big = np.zeros((len(v), 6))
    big[:, ::2] = v
    vv = big[:, ::2]
    vv.flags.writeable = False
    ff = np.asfortranarray(f)
    ff.flags.writeable = False
    assert surface_problems(vv, ff) == []
    assert points_inside(vv, ff, np.zeros((1, 3)))[0]


# --------------------------------------------------------------------------- before use


def _nan_vertex_17(v, f):
    v = v.copy()
    v[17] = np.nan
    return v, f


def _face_3_out_of_range(v, f):
    f = f.copy()
    f[3, 1] = 1000
    return v, f


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_nan_vertex_17, "vertex 17 is NaN"),
        (_face_3_out_of_range, "face 3 refers to vertex 1000 but the mesh has 42 vertices"),
        (lambda v, f: (v, f + 0.25), "integer vertex indices"),
        (lambda v, f: (v, f.astype(bool)), "numbers"),
        (lambda v, f: (v[:, :2], f), r"\(n, 3\)"),
        (lambda v, f: (v, f[:, :2]), r"\(m, 3\)"),
        (lambda v, f: (v[:0], f[:0]), "empty"),
        (lambda v, f: (v, None), "numbers"),
    ],
)
def test_mesh_arrays_name_the_problem(change, message):
    v, f = change(*sphere(1))
    with pytest.raises(mc.MeshCheckError, match=message) as exc:
        mc.mesh_arrays(v, f, "surface 'x'")
    assert str(exc.value).startswith("surface 'x': ") and "\n" not in str(exc.value)


def test_mesh_arrays_converts_and_does_not_copy_needlessly():
    v, f = sphere(1)
    v2, f2 = mc.mesh_arrays(v, f.astype(np.uint32))
    assert v2 is v and f2.dtype == np.int64 and np.array_equal(f2, f)
    _, f3 = mc.mesh_arrays(v, f.astype(float))
    assert f3.dtype == np.int64 and np.array_equal(f3, f)


def test_check_surface_runs_the_validate_checks_once_per_mesh(monkeypatch):
    v, f = sphere(2, center=(0.123, 0.0, 0.0))  # content not checked by another test
    calls = []
    real = mc.surface_problems
    monkeypatch.setattr(mc, "surface_problems", lambda *a: calls.append(1) or real(*a))
    mc.check_surface(v, f)
    mc.check_surface(v.copy(), f.copy())  # same content: remembered
    assert len(calls) == 1
    with pytest.raises(mc.MeshCheckError, match="inward"):
        mc.check_surface(v, f[:, ::-1])
    with pytest.raises(mc.MeshCheckError, match="inward"):
        mc.check_surface(v, f[:, ::-1])  # a remembered failure fails again
    assert len(calls) == 2
    with pytest.raises(mc.MeshCheckError, match="not closed"):
        mc.check_surface(v, f[1:])


def test_check_surface_welds_a_triangle_soup_only_when_open():
    v, f = sphere(2)
    soup_v = v[f].reshape(-1, 3)  # STL: three vertices per triangle
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    mc.check_surface(soup_v, soup_f)
    with pytest.raises(mc.MeshCheckError, match="coincident vertices merged.*not closed"):
        mc.check_surface(soup_v[3:], soup_f[1:] - 3)
