"""Carrying fine surfaces with the smoothed FE displacement (compress_fe.carry_surfaces)."""

import numpy as np
import pytest
import trimesh

from phantomgen.compress.carry import carry_points
from phantomgen.compress.fe import (
    boundary_faces,
    carry_surfaces,
    extend_displacement,
    nodal_gradients,
)
from phantomgen.compress.tetmesh import tetrahedralize
from phantomgen.core.meshcheck import surfaces_intersect


@pytest.fixture(scope="module")
def ball():
    """A 20 mm ball of ~2 800 tets."""
    outer = trimesh.creation.icosphere(4, radius=20.0)
    tet = tetrahedralize(outer.vertices, outer.faces, target_tets=3000)
    return np.asarray(tet.nodes), np.asarray(tet.tets)


def _affine(x):
    a = np.array([[0.30, 0.05, -0.02], [0.01, 0.25, 0.04], [0.03, -0.06, -0.45]])
    return x @ a.T + [1.0, -2.0, 0.5]


def test_affine_field_is_reproduced_inside_and_outside(ball):
    nodes, tets = ball
    rng = np.random.default_rng(0)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = d * rng.uniform(0.0, 23.0, size=(3000, 1))  # up to 3 mm outside the ball
    u = _affine(nodes)
    disp, loc = extend_displacement(nodes, tets, u, pts)
    assert loc.n_outside > 300
    np.testing.assert_allclose(disp, _affine(pts), atol=1e-9)
    moved, info = carry_surfaces(nodes, tets, u, pts)
    np.testing.assert_allclose(moved, pts + _affine(pts), atol=1e-9)
    assert info["smoothing_max_mm"] < 1e-9
    assert info["outside_mesh"] == loc.n_outside


def test_extension_matches_a_brute_force_twin(ball):
    nodes, tets = ball
    rng = np.random.default_rng(1)
    u = 0.02 * nodes**2 + rng.normal(0.0, 0.1, nodes.shape)
    d = rng.normal(size=(12, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * 22.0
    disp, loc = extend_displacement(nodes, tets, u, pts)
    assert not loc.inside.any()

    # nodal gradients: per node, a loop over its tets
    grad = nodal_gradients(nodes, tets, u)
    for node in rng.choice(len(nodes), 10, replace=False):
        acc, w = np.zeros((3, 3)), 0.0
        for t in tets[(tets == node).any(axis=1)]:
            dm = (nodes[t[1:]] - nodes[t[0]]).T
            v = abs(np.linalg.det(dm)) / 6
            acc += v * ((u[t[1:]] - u[t[0]]).T @ np.linalg.inv(dm))
            w += v
        np.testing.assert_allclose(grad[node], acc / w, atol=1e-12)

    # the extension: closest point over every boundary face, one point at a time
    faces = boundary_faces(tets)
    tri = nodes[faces]
    for p, got in zip(pts, disp, strict=True):
        cp = trimesh.triangles.closest_point(tri, np.repeat(p[None], len(tri), axis=0))
        k = int(np.argmin(np.linalg.norm(cp - p, axis=1)))
        bary = trimesh.triangles.points_to_barycentric(tri[k : k + 1], cp[k : k + 1])[0]
        f = faces[k]
        g = sum(b * grad[i] for b, i in zip(bary, f, strict=True))
        want = sum(b * u[i] for b, i in zip(bary, f, strict=True)) + g @ (p - cp[k])
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_smoothing_removes_the_kinks_between_tets(ball):
    """Across a shared tet face the FE gradient jumps; the carried field's does not."""
    nodes, tets = ball
    rng = np.random.default_rng(2)
    # noise of 0.4 mm on ~4 mm tets: a gradient jump of order 0.1 at any face (0.2 mm gave
    # 0.043 at this face of the remeshed ball, under the 0.05 the test needs to see a kink)
    u = _affine(nodes) + rng.normal(0.0, 0.4, nodes.shape)
    # an interior face: the two tets with the most central shared face
    centre = np.argmin(np.linalg.norm(nodes[tets].mean(axis=1), axis=1))
    t0 = tets[centre]
    others = np.flatnonzero(np.isin(tets, t0).sum(axis=1) == 3)
    t1 = tets[others[0]]
    shared = np.intersect1d(t0, t1)
    x = nodes[shared].mean(axis=0)
    n = np.cross(nodes[shared[1]] - nodes[shared[0]], nodes[shared[2]] - nodes[shared[0]])
    n /= np.linalg.norm(n)
    eps = 0.02
    e = np.eye(3) * 1e-3

    def jac(carry, p):
        q = np.concatenate([p + e, p - e])
        m = carry(q)
        return ((m[:3] - m[3:]) / 2e-3).T

    def pl(q):
        return carry_points(nodes, tets, u, q)[0]

    def smooth(q):
        return carry_surfaces(nodes, tets, u, np.concatenate([q, nodes]))[0][: len(q)]

    jump_pl = np.abs(jac(pl, x + eps * n) - jac(pl, x - eps * n)).max()
    jump_smooth = np.abs(jac(smooth, x + eps * n) - jac(smooth, x - eps * n)).max()
    assert jump_pl > 0.05
    assert jump_smooth < 0.05 * jump_pl


def test_nested_sheets_0p04_mm_apart_do_not_cross(ball):
    """Two spheres 0.04 mm apart with different triangulations (a child hugging its parent):
    flat triangles of the piecewise-linear field cross; the smoothed field keeps them apart."""
    nodes, tets = ball
    rng = np.random.default_rng(0)
    u = np.array([0.3, 0.3, -0.4]) * nodes + rng.normal(0.0, 0.2, nodes.shape)
    a = trimesh.creation.icosphere(5, radius=15.0)
    b = trimesh.creation.icosphere(5, radius=14.96)
    b.apply_transform(trimesh.transformations.random_rotation_matrix(rng.random(3)))
    pts = np.concatenate([a.vertices, b.vertices])
    k = len(a.vertices)
    pl, _ = carry_points(nodes, tets, u, pts)
    assert len(surfaces_intersect(pl[:k], a.faces, pl[k:], b.faces)) > 10
    sm, info = carry_surfaces(nodes, tets, u, pts)
    assert len(surfaces_intersect(sm[:k], a.faces, sm[k:], b.faces)) == 0
    # the smoothing stays within the noise scale of the FE field
    assert info["smoothing_rms_mm"] < 0.1


def test_grid_spacing_is_checked():
    from phantomgen.compress.fe import FEOptions
    from phantomgen.compress.simple import CompressionError

    with pytest.raises(CompressionError, match="carry_grid_mm"):
        FEOptions(thickness_mm=30.0, carry_grid_mm=0.0)


def test_triangle_samples_cover_every_triangle():
    from scipy.spatial import cKDTree

    from phantomgen.compress.fe import triangle_samples

    rng = np.random.default_rng(5)
    v = rng.uniform(0.0, 6.0, (30, 3))
    f = np.array([rng.choice(30, 3, replace=False) for _ in range(40)])
    s = triangle_samples(v, f, 1.0)
    assert len(s) > len(v)
    # random points on the triangles: each within the spacing of a sample
    b = rng.dirichlet([1, 1, 1], (40, 200))
    q = np.einsum("tsk,tkd->tsd", b, v[f]).reshape(-1, 3)
    d, _ = cKDTree(s).query(q)
    assert d.max() <= 1.0
    np.testing.assert_array_equal(s[: len(v)], v)
