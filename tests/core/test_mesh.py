"""Shared mesh helpers against closed forms and one-at-a-time twins."""

import numpy as np
import pytest
import trimesh

from phantomgen.core.mesh import (
    boundary_faces,
    deformation_gradients,
    face_signed_volumes,
    mesh_volume,
    signed_tet_volumes,
    vertex_normals,
)


def test_vertex_normals_match_a_per_face_loop_and_the_sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=7.0)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    slow = np.zeros_like(v)
    for tri in f:  # the obviously-correct twin: one face at a time, corner order
        n = np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]])
        for c in tri:
            slow[c] += n
    slow /= np.linalg.norm(slow, axis=1, keepdims=True)
    fast = vertex_normals(v, f)
    np.testing.assert_allclose(fast, slow, atol=1e-12)
    # radial on a sphere, to the facets' tilt (0.6° on a 3-times subdivided icosphere)
    np.testing.assert_allclose(fast, v / 7.0, atol=1.5e-2)


def test_volumes_closed_form():
    box = trimesh.creation.box(extents=(10.0, 20.0, 30.0))
    v, f = np.asarray(box.vertices) + [100.0, -50.0, 7.0], np.asarray(box.faces)
    assert mesh_volume(v, f) == pytest.approx(6000.0, rel=1e-12)
    assert face_signed_volumes(v, f).sum() == pytest.approx(6000.0, rel=1e-12)
    assert mesh_volume(v, f[:, ::-1]) == pytest.approx(-6000.0, rel=1e-12)
    nodes = np.array([[0.0, 0, 0], [2, 0, 0], [0, 3, 0], [0, 0, 4]])
    assert signed_tet_volumes(nodes, np.array([[0, 1, 2, 3]]))[0] == pytest.approx(4.0)
    assert signed_tet_volumes(nodes, np.array([[1, 0, 2, 3]]))[0] == pytest.approx(-4.0)


def test_boundary_faces_of_two_tets_sharing_a_face():
    nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    tets[1] = tets[1] if signed_tet_volumes(nodes, tets[1:])[0] > 0 else tets[1][[1, 0, 2, 3]]
    bf = boundary_faces(tets)
    assert len(bf) == 6  # 8 faces, the shared one dropped
    assert not any(set(face) == {1, 2, 3} for face in bf.tolist())
    # outward: the closed boundary encloses the two tets' volume
    assert mesh_volume(nodes, bf) == pytest.approx(signed_tet_volumes(nodes, tets).sum())


def test_deformation_gradient_is_exact_for_an_affine_field():
    rng = np.random.default_rng(0)
    nodes = rng.normal(size=(30, 3)) * 10
    from scipy.spatial import Delaunay

    tets = Delaunay(nodes).simplices
    A = np.array([[0.9, 0.1, 0.0], [0.0, 1.2, -0.2], [0.05, 0.0, 0.8]])
    u = nodes @ A.T - nodes + [1.0, 2.0, 3.0]
    F = deformation_gradients(nodes, tets, u)
    np.testing.assert_allclose(F, np.broadcast_to(A, F.shape), atol=1e-10)
