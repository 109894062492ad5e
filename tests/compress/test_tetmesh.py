"""Tetrahedralization of closed surfaces (phantomgen.compress.tetmesh): quality kernel, surface
preparation, both meshers, and the errors.  Small analytic shapes only."""

import dataclasses
import json
import math

import numpy as np
import pytest
import trimesh

import fem
from fem.mesh import box_mesh, half_ellipsoid_mesh
from phantomgen.compress.tetmesh import (
    DEFAULT_TARGET_TETS,
    TET_VOLUME_FACTOR,
    TetMeshError,
    TetResult,
    dihedral_angles,
    edge_for_tets,
    edge_problems,
    faces_for_edge,
    mesh_quality,
    prepare_surface,
    signed_tet_volumes,
    tetrahedralize,
    triangle_quality,
)
from phantomgen.core.meshcheck import surface_problems
from phantomgen.core.phantom import mesh_volume

REGULAR = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
CORNER = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])


def ellipsoid(axes=(60.0, 70.0, 50.0), subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices) * np.asarray(axes), np.asarray(m.faces, np.int64)


def half_ellipsoid(axes=(60.0, 80.0, 50.0), n=8):
    """Closed half-ellipsoid x >= 0 (flat chest wall on x = 0): fem's structured boundary."""
    mesh = half_ellipsoid_mesh(axes, n)
    bf = np.asarray(mesh.boundary_faces)
    used, inv = np.unique(bf, return_inverse=True)
    return np.asarray(mesh.nodes)[used], inv.reshape(bf.shape)


@pytest.fixture(scope="module")
def tetgen_half():
    v, f = half_ellipsoid()
    return v, f, tetrahedralize(v, f, target_tets=4000)


# --------------------------------------------------------------------------- quality kernel


def _dihedral_loop(nodes, tets):
    """Brute-force twin: per tet and edge, the angle between the two other corners seen
    along the edge (projected onto the plane normal to it)."""
    out = np.empty((len(tets), 6))
    for t, tet in enumerate(tets):
        p = nodes[tet]
        for e, (i, j) in enumerate([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]):
            k, m = (c for c in range(4) if c not in (i, j))
            axis = (p[j] - p[i]) / np.linalg.norm(p[j] - p[i])
            a = p[k] - p[i] - np.dot(p[k] - p[i], axis) * axis
            b = p[m] - p[i] - np.dot(p[m] - p[i], axis) * axis
            c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
            out[t, e] = math.degrees(math.acos(min(1.0, max(-1.0, c))))
    return out


def _radius_ratio_loop(nodes, tets):
    """Brute-force twin: circumcentre from a 3x3 solve, inradius = 3V / area."""
    out = np.empty(len(tets))
    for t, tet in enumerate(tets):
        p = nodes[tet]
        a = 2.0 * (p[1:] - p[0])
        rhs = (p[1:] ** 2).sum(1) - (p[0] ** 2).sum()
        centre = np.linalg.solve(a, rhs)
        big_r = np.linalg.norm(centre - p[0])
        vol = abs(np.linalg.det(p[1:] - p[0])) / 6.0
        area = sum(
            0.5 * np.linalg.norm(np.cross(p[b] - p[a_], p[c] - p[a_]))
            for a_, b, c in [(1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)]
        )
        out[t] = 3.0 * (3.0 * vol / area) / big_r
    return out


def test_regular_tet():
    tets = fem.mesh.orient(REGULAR, np.array([[0, 1, 2, 3]]))
    q = mesh_quality(REGULAR, tets)
    theta = math.degrees(math.acos(1.0 / 3.0))  # 70.5288°
    assert q["min_dihedral_deg"] == pytest.approx(theta, abs=1e-9)
    assert q["max_dihedral_deg"] == pytest.approx(theta, abs=1e-9)
    assert theta == pytest.approx(70.5288, abs=1e-4)
    assert q["min_radius_ratio"] == pytest.approx(1.0, abs=1e-12)
    assert q["max_radius_edge_ratio"] == pytest.approx(math.sqrt(6) / 4, abs=1e-12)
    assert q["volume_mm3"] == pytest.approx(8.0 / 3.0)  # edge 2√2: a³ / (6√2)
    assert q["median_edge_mm"] == pytest.approx(2 * math.sqrt(2))
    assert q["inverted"] == 0 and q["n_tets"] == 1 and q["n_nodes"] == 4


def test_right_corner_tet():
    q = mesh_quality(CORNER, np.array([[0, 1, 2, 3]]))
    dih = dihedral_angles(CORNER, np.array([[0, 1, 2, 3]]))[0]
    # edges along the axes: 90°; edges of the slanted face: arccos(1/√3) = 54.7356°
    np.testing.assert_allclose(dih[:3], 90.0, atol=1e-10)
    np.testing.assert_allclose(dih[3:], math.degrees(math.acos(1 / math.sqrt(3))), atol=1e-10)
    assert q["volume_mm3"] == pytest.approx(1.0 / 6.0)
    assert q["min_radius_ratio"] == pytest.approx(math.sqrt(3) - 1.0)  # 3 r / R
    assert q["max_radius_edge_ratio"] == pytest.approx(math.sqrt(3) / 2)  # R / shortest edge
    assert q["frac_min_dihedral_below_10deg"] == 0.0


def test_cube_six_tets():
    cube = box_mesh((1, 1, 1), size=(2.0, 2.0, 2.0))
    nodes, tets = np.asarray(cube.nodes), np.asarray(cube.tets)
    q = mesh_quality(nodes, tets)
    assert q["n_tets"] == 6 and q["n_nodes"] == 8
    assert q["volume_mm3"] == pytest.approx(8.0)
    assert q["min_volume_mm3"] == pytest.approx(8.0 / 6.0)
    # Kuhn simplices: dihedral angles 45°, 60° and 90° only
    dih = dihedral_angles(nodes, tets)
    np.testing.assert_allclose(np.unique(np.round(dih, 9)), [45.0, 60.0, 90.0])
    assert q["min_dihedral_deg"] == pytest.approx(45.0)
    assert q["max_dihedral_deg"] == pytest.approx(90.0)


def test_kernel_matches_loop_twin():
    rng = np.random.default_rng(7)
    nodes = rng.normal(size=(120, 3)) * [30.0, 20.0, 10.0]
    tets = fem.mesh.orient(nodes, rng.choice(120, size=(300, 4), replace=True))
    tets = tets[(tets[:, :, None] != tets[:, None, :]).sum(axis=(1, 2)) == 12]  # 4 distinct
    np.testing.assert_allclose(dihedral_angles(nodes, tets), _dihedral_loop(nodes, tets), atol=1e-7)
    q = mesh_quality(nodes, tets)
    rr = _radius_ratio_loop(nodes, tets)
    assert q["min_radius_ratio"] == pytest.approx(rr.min(), rel=1e-6)
    assert q["mean_radius_ratio"] == pytest.approx(rr.mean(), rel=1e-9)
    loop_min = _dihedral_loop(nodes, tets).min(axis=1)
    assert q["mean_min_dihedral_deg"] == pytest.approx(loop_min.mean(), rel=1e-9)
    assert q["frac_min_dihedral_below_10deg"] == pytest.approx((loop_min < 10).mean())


def test_inverted_and_degenerate_counted():
    tets = np.array([[0, 1, 2, 3], [0, 2, 1, 3]])  # the second is inverted
    q = mesh_quality(CORNER, tets)
    assert q["inverted"] == 1
    assert q["volume_mm3"] == pytest.approx(0.0)
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    qf = mesh_quality(flat, np.array([[0, 1, 2, 3]]))
    assert qf["inverted"] == 1 and qf["min_radius_ratio"] == 0.0
    assert qf["max_radius_edge_ratio"] == math.inf
    with pytest.raises(TetMeshError, match="outside"):
        mesh_quality(CORNER, np.array([[0, 1, 2, 4]]))


# --------------------------------------------------------------------------- surfaces


def test_prepare_coarsens_and_keeps_volume():
    v, f = ellipsoid((50.0, 50.0, 50.0), subdivisions=5)  # 20 480 faces, ~2.2 mm edges
    area = trimesh.Trimesh(v, f).area
    vc, fc, rep = prepare_surface(v, f, edge_mm=8.0)
    assert rep["target_faces"] == faces_for_edge(area, 8.0)
    # isotropic remeshing keeps edges in Botsch & Kobbelt's [4/5, 4/3] band around the target
    # (measured 5th-95th percentile 0.79-1.28 h), slightly long on average: 7.5 % fewer faces
    # than equilateral triangles of the target edge
    tri = vc[fc]
    edges = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).ravel() / 8.0
    assert 0.75 < np.percentile(edges, 5) and np.percentile(edges, 95) < 1.35
    assert 0.9 < len(fc) / rep["target_faces"] < 1.0
    assert surface_problems(vc, fc) == []
    assert mesh_volume(vc, fc) > 0
    assert abs(rep["volume_relative_change"]) < 1e-6  # the normal offset restores it
    assert rep["volume_after_mm3"] == pytest.approx(mesh_volume(v, f), rel=1e-6)
    # Closed-form bracket on the sphere (R = 50; the fine vertices lie on it, its facets at most
    # e = ρ²/(2R) = 0.015 mm inside, ρ <= 1.2 mm their circumradius): a coarse vertex at radius
    # r is within e of |r - R| from the fine surface; a fine vertex is <= max(R - h, r_max - R)
    # from the coarse surface, h the least distance of a coarse face's plane from the centre
    # (the radial ray meets the star-shaped coarse surface there). Measured
    # 0.263 <= 0.401 <= 0.626.
    r, e = np.linalg.norm(vc, axis=1), 0.015
    tri = vc[fc]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    h = np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=1, keepdims=True), tri[:, 0])
    lower, upper = np.abs(r - 50.0).max() - e, max(50.0 - h.min(), r.max() - 50.0)
    assert lower <= rep["hausdorff_mm"] <= max(upper, lower + 2 * e)
    assert 0.8 * 8.0 < rep["median_edge_mm"] < 1.25 * 8.0
    assert rep["min_triangle_quality"] > 0.2
    assert rep["chest_wall_x_mm"] is None and rep["repaired"] is None
    assert json.loads(json.dumps(rep)) == rep


def test_prepare_keeps_chest_wall_flat():
    v, f = half_ellipsoid(n=12)
    vc, fc, rep = prepare_surface(v, f, edge_mm=9.0)
    assert rep["chest_wall_x_mm"] == 0.0 and rep["chest_wall_snapped"] >= 10
    assert vc[:, 0].min() == 0.0
    on_wall = vc[:, 0] == 0.0
    assert on_wall.sum() == rep["chest_wall_snapped"]
    assert (vc[~on_wall, 0] > 0.1).all()  # nothing left just off the plane


@pytest.mark.parametrize("edge_mm", [6.0, 12.0])
def test_prepare_keeps_chest_wall_outline(edge_mm):
    """The coarse wall face keeps the breast's outline (the rim is a feature line): its area
    is the fine wall's to 1 % and every fine rim vertex lies within 0.1 edge of it.  The
    shortest-edge collapse used before cut the crease (8-21 % of the default breast's wall
    lost at 5-11 mm edges, benchmarks/chest_wall_meshes.py)."""
    import trimesh

    from phantomgen.compress.tetmesh import _area, _wall_faces, _wall_rim

    v, f = half_ellipsoid(n=16)
    wall, _ = _wall_faces(v, f)
    vc, fc, rep = prepare_surface(v, f, edge_mm=edge_mm)
    wall_c, _ = _wall_faces(vc, fc)
    assert _area(vc, fc[wall_c]) == pytest.approx(_area(v, f[wall]), rel=0.01)
    coarse_wall = trimesh.Trimesh(vc, fc[wall_c], process=False)
    rim = np.unique(_wall_rim(f, wall))
    assert len(rim) >= 32
    _, dist, _ = trimesh.proximity.closest_point(coarse_wall, v[rim])
    assert dist.max() < 0.1 * edge_mm


def test_prepare_leaves_coarse_input_and_input_untouched():
    v, f = ellipsoid(subdivisions=2)  # 320 faces: already coarser than 5 mm
    v0, f0 = v.copy(), f.copy()
    vc, fc, rep = prepare_surface(v, f, edge_mm=5.0)
    assert rep["faces_after"] == rep["faces_before"] == 320
    np.testing.assert_array_equal(v, v0)
    np.testing.assert_array_equal(f, f0)


def test_flat_valence3_vertex_removed():
    from phantomgen.compress.tetmesh import _drop_flat_valence3

    v, f = ellipsoid(subdivisions=2)
    centre = v[f[0]].mean(axis=0)  # split face 0 at its centroid: a flat valence-3 vertex
    a, b, c = f[0]
    n = len(v)
    f3 = np.concatenate([f[1:], [[a, b, n], [b, c, n], [c, a, n]]])
    v3 = np.concatenate([v, [centre]])
    v2, f2, removed = _drop_flat_valence3(v3, f3)
    assert removed == 1 and len(f2) == len(f) and len(v2) == len(v)
    assert edge_problems(f2) == {
        "boundary_edges": 0,
        "nonmanifold_edges": 0,
        "misoriented_edges": 0,
    }
    assert mesh_volume(v2, f2) == pytest.approx(mesh_volume(v, f), rel=1e-12)


def test_hole_repaired_or_reported():
    v, f = ellipsoid(subdivisions=3)
    holed = f[1:]
    assert edge_problems(holed)["boundary_edges"] == 3
    with pytest.raises(TetMeshError, match=r"not watertight.*3 boundary edges.*repair=True"):
        prepare_surface(v, holed, edge_mm=10.0, repair=False)
    vc, fc, rep = prepare_surface(v, holed, edge_mm=10.0)
    assert rep["repaired"] == {"boundary_edges": 3}
    assert surface_problems(vc, fc) == []
    # a big hole is beyond the automatic repair
    centre = v[f].mean(axis=1)
    big = f[centre[:, 2] < 40.0]
    with pytest.raises(TetMeshError, match="automatic repair left"):
        prepare_surface(v, big, edge_mm=10.0)


def test_inward_winding():
    v, f = ellipsoid(subdivisions=3)
    with pytest.raises(TetMeshError, match="wound inward"):
        prepare_surface(v, f[:, ::-1], edge_mm=10.0, repair=False)
    vc, fc, rep = prepare_surface(v, f[:, ::-1], edge_mm=10.0)
    assert mesh_volume(vc, fc) > 0 and rep["repaired"] == {"inward_winding": 1}


def test_bad_inputs():
    v, f = ellipsoid(subdivisions=2)
    bad = v.copy()
    bad[5] = np.nan
    with pytest.raises(TetMeshError, match="NaN"):
        prepare_surface(bad, f, edge_mm=5.0)
    with pytest.raises(TetMeshError, match="NaN"):
        tetrahedralize(bad, f)
    unused_nan = np.concatenate([v, [[np.nan, 0.0, 0.0]]])  # not referenced: fine
    assert prepare_surface(unused_nan, f, edge_mm=5.0)[2]["faces_after"] == len(f)
    with pytest.raises(TetMeshError, match="outside"):
        prepare_surface(v, f + len(v), edge_mm=5.0)
    with pytest.raises(TetMeshError, match=r"\(n, 3\)"):
        prepare_surface(v[:, :2], f, edge_mm=5.0)
    with pytest.raises(TetMeshError, match="edge_mm"):
        prepare_surface(v, f, edge_mm=-1.0)


# --------------------------------------------------------------------------- meshing


def test_edge_relation():
    assert edge_for_tets(600e3, 30_000) == pytest.approx(
        (600e3 / (TET_VOLUME_FACTOR["tetgen"] * 30_000)) ** (1 / 3)
    )
    assert 5.0 < edge_for_tets(600e3, DEFAULT_TARGET_TETS) < 7.0  # a 600 mL breast


def test_tetgen_half_ellipsoid(tetgen_half):
    v, f, res = tetgen_half
    assert isinstance(res, TetResult) and res.method == "tetgen"
    q = res.quality
    # count near the target (a factor 1.5 is the promise; TetGen lands within ~10 %)
    assert 4000 / 1.5 < q["n_tets"] < 4000 * 1.5
    assert res.nodes.dtype == np.float64 and res.tets.dtype == np.int64
    assert res.tets.shape == (q["n_tets"], 4)
    assert q["inverted"] == 0 and (signed_tet_volumes(res.nodes, res.tets) > 0).all()
    assert len(np.unique(res.tets)) == len(res.nodes)  # no unused node
    # boundary = the prepared surface, whose volume is the input's
    sv, sf = res.surface
    assert q["volume_mm3"] == pytest.approx(mesh_volume(sv, sf), rel=1e-9)
    assert q["volume_mm3"] == pytest.approx(mesh_volume(v, f), rel=1e-6)
    analytic = 2.0 / 3.0 * math.pi * 60 * 80 * 50
    assert abs(q["volume_mm3"] / analytic - 1) < 0.02
    assert q["min_dihedral_deg"] > 1.0 and q["min_radius_ratio"] > 1e-3
    assert q["mean_radius_ratio"] > 0.8
    # chest wall: nodes exactly on x = 0
    assert res.nodes[:, 0].min() == 0.0 and (res.nodes[:, 0] == 0.0).sum() > 20
    mesh = fem.TetMesh(res.nodes, res.tets, np.zeros(len(res.tets), int))
    assert mesh.n_tets == q["n_tets"]
    np.testing.assert_array_equal(np.sort(np.unique(mesh.boundary_faces)), np.arange(len(sv)))
    p = res.parameters
    assert p["mesher_options"]["nobisect"] and p["mesher_options"]["fixedvolume"]
    assert p["target_tets"] == 4000 and p["prepare"]["faces_before"] == len(f)
    json.dumps(p)
    assert res.wall_time_s > 0


def test_tetgen_deterministic(tetgen_half):
    v, f, res = tetgen_half
    again = tetrahedralize(v, f, target_tets=4000)
    np.testing.assert_array_equal(again.nodes, res.nodes)
    np.testing.assert_array_equal(again.tets, res.tets)


def test_result_is_frozen(tetgen_half):
    res = tetgen_half[2]
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.method = "x"
    with pytest.raises(ValueError):
        res.nodes[0, 0] = 1.0


@pytest.mark.parametrize("target", [2000, 8000])
def test_tetgen_count_and_volume_on_ellipsoid(target):
    v, f = ellipsoid()
    res = tetrahedralize(v, f, target_tets=target)
    assert target / 1.5 < res.quality["n_tets"] < target * 1.5
    analytic = 4.0 / 3.0 * math.pi * 60 * 70 * 50
    assert abs(res.quality["volume_mm3"] / analytic - 1) < 0.02
    assert abs(res.parameters["mesh_volume_error_vs_input"]) < 1e-6
    assert res.quality["inverted"] == 0


def test_edge_mm_instead_of_target():
    v, f = ellipsoid()
    res = tetrahedralize(v, f, edge_mm=12.0)
    assert res.parameters["target_tets"] is None and res.parameters["edge_mm"] == 12.0
    expect = mesh_volume(v, f) / (TET_VOLUME_FACTOR["tetgen"] * 12.0**3)
    assert expect / 1.5 < res.quality["n_tets"] < expect * 1.5
    assert 0.75 * 12 < res.quality["median_edge_mm"] < 1.25 * 12


def test_ftetwild_closed_and_dirty(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # fTetWild's debug file must not land in the working dir
    v, f = ellipsoid((50.0, 50.0, 50.0), subdivisions=3)
    res = tetrahedralize(v, f, method="ftetwild", target_tets=2500)
    q = res.quality
    assert res.method == "ftetwild" and q["inverted"] == 0
    assert 2500 / 1.5 < q["n_tets"] < 2500 * 1.5
    assert abs(res.parameters["mesh_volume_error_vs_input"]) < 0.02
    assert q["min_dihedral_deg"] > 5.0
    fem.TetMesh(res.nodes, res.tets, np.zeros(len(res.tets), int))
    # a surface with a hole goes to fTetWild as it is
    holed = tetrahedralize(v, f[1:], method="ftetwild", target_tets=2500, repair=False)
    assert (
        holed.parameters["prepare_error"] and "not watertight" in holed.parameters["prepare_error"]
    )
    assert holed.quality["inverted"] == 0
    assert holed.quality["volume_mm3"] == pytest.approx(mesh_volume(v, f), rel=0.02)
    assert list(tmp_path.iterdir()) == []


def test_tetgen_falls_back_when_surface_cannot_be_kept(monkeypatch):
    import tetgen

    original = tetgen.TetGen.tetrahedralize

    def strict(self, **kw):
        if kw["nobisect"]:
            raise RuntimeError("Internal TetGen error (simulated -Y failure)")
        return original(self, **kw)

    monkeypatch.setattr(tetgen.TetGen, "tetrahedralize", strict)
    v, f = ellipsoid()
    res = tetrahedralize(v, f, target_tets=3000)
    assert res.parameters["mesher_options"]["nobisect"] is False
    assert res.quality["inverted"] == 0
    assert res.quality["volume_mm3"] == pytest.approx(mesh_volume(v, f), rel=1e-6)


def test_tetrahedralize_errors():
    v, f = ellipsoid(subdivisions=2)
    with pytest.raises(TetMeshError, match="unknown method 'gmsh'"):
        tetrahedralize(v, f, method="gmsh")
    with pytest.raises(TetMeshError, match="not both"):
        tetrahedralize(v, f, target_tets=5000, edge_mm=5.0)
    with pytest.raises(TetMeshError, match=r"accepts 1000 to 2000000 tets"):
        tetrahedralize(v, f, target_tets=10)
    with pytest.raises(TetMeshError, match=r"accepts 1000 to 2000000 tets"):
        tetrahedralize(v, f, target_tets=10**9)
    with pytest.raises(TetMeshError, match=r"accepts 1000 to 2000000"):
        tetrahedralize(v, f, edge_mm=0.05)
    with pytest.raises(TetMeshError, match="target_tets must be a positive"):
        tetrahedralize(v, f, target_tets=float("nan"))
    with pytest.raises(TetMeshError, match="not watertight"):
        tetrahedralize(v, f[1:], repair=False)


def test_triangle_quality():
    v = np.array([[0.0, 0, 0], [2, 0, 0], [1, math.sqrt(3), 0], [4, 0, 0]])
    q = triangle_quality(v, np.array([[0, 1, 2], [0, 1, 3]]))
    np.testing.assert_allclose(q, [1.0, 0.0], atol=1e-12)


def test_tetgen_bounds_checked():
    v, f = ellipsoid(subdivisions=2)
    with pytest.raises(TetMeshError, match="min_dihedral_deg must be within 0.0-20.0"):
        tetrahedralize(v, f, min_dihedral_deg=30.0)
    with pytest.raises(TetMeshError, match="max_radius_edge must be >= 1.1"):
        tetrahedralize(v, f, max_radius_edge=1.0)


def test_finer_boundary_follows_the_surface_closer():
    import trimesh as _tm

    from phantomgen.compress.tetmesh import tetrahedralize as _tet

    m = _tm.creation.icosphere(subdivisions=5, radius=40.0)
    coarse = _tet(m.vertices, m.faces, target_tets=3000)
    fine = _tet(m.vertices, m.faces, target_tets=3000, surface_edge_mm=4.0)
    assert fine.parameters["surface_edge_mm"] == 4.0
    assert fine.parameters["edge_mm"] == coarse.parameters["edge_mm"]
    h_c = coarse.parameters["prepare"]["hausdorff_mm"]
    h_f = fine.parameters["prepare"]["hausdorff_mm"]
    assert h_f < 0.5 * h_c and len(fine.tets) > len(coarse.tets)


def test_ftetwild_sliver_is_rerun_at_its_default_energy(tmp_path, monkeypatch):
    """A kept fTetWild mesh with a dihedral angle under the retry bound is meshed again at
    fTetWild's default stop energy (10) and the rerun recorded first in the attempts."""
    from phantomgen.compress import tetmesh

    monkeypatch.chdir(tmp_path)
    v, f = ellipsoid((50.0, 50.0, 50.0), subdivisions=3)
    monkeypatch.setattr(tetmesh, "_FTETWILD_RETRY_DIHEDRAL_DEG", 90.0)  # every mesh retried
    res = tetrahedralize(v, f, method="ftetwild", target_tets=2500)
    assert res.parameters["mesher_options"]["stop_energy"] == 10.0
    assert len(res.parameters["ftetwild_attempts"]) >= 2
    assert res.parameters["ftetwild_attempts"][0]["n_tets"] == res.quality["n_tets"]
