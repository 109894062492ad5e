"""Red-green edge refinement and refinement that follows a map (phantomgen.compress.refine)."""

import numpy as np
import pytest
import trimesh

from phantomgen.compress.refine import refine_to_map, split_edges, unique_edges
from phantomgen.core.phantom import mesh_volume


def _canonical(faces):
    """Faces as a set of vertex cycles, each rotated to start at its smallest id."""
    out = set()
    for f in np.asarray(faces).tolist():
        k = f.index(min(f))
        out.add(tuple(f[k:] + f[:k]))
    return out


def _split_slow(vertices, faces, marked):
    """Brute-force twin: one face at a time, with the closure done edge by edge."""
    edges, _ = unique_edges(faces)
    index = {tuple(e): i for i, e in enumerate(edges.tolist())}
    mark = set(np.flatnonzero(marked).tolist())

    def eid(a, b):
        return index[(min(a, b), max(a, b))]

    changed = True
    while changed:
        changed = False
        for a, b, c in faces.tolist():
            ids = [eid(a, b), eid(b, c), eid(c, a)]
            if sum(i in mark for i in ids) == 2:
                mark.update(ids)
                changed = True
    order = sorted(mark)
    mid = {e: len(vertices) + k for k, e in enumerate(order)}
    new_faces = []
    for a, b, c in faces.tolist():
        corners = [a, b, c]
        split = [eid(corners[k], corners[(k + 1) % 3]) in mark for k in range(3)]
        if not any(split):
            new_faces.append((a, b, c))
        elif all(split):
            ab, bc, ca = mid[eid(a, b)], mid[eid(b, c)], mid[eid(c, a)]
            new_faces += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
        else:
            k = split.index(True)
            p, q, r = corners[k], corners[(k + 1) % 3], corners[(k + 2) % 3]
            m = mid[eid(p, q)]
            new_faces += [(p, m, r), (m, q, r)]
    new_v = np.concatenate([vertices, vertices[edges[order]].mean(axis=1)])
    return new_v, np.array(new_faces)


@pytest.mark.parametrize("fraction", [0.0, 0.03, 0.3, 1.0])
def test_split_edges_matches_the_slow_twin_and_keeps_the_surface_closed(fraction):
    m = trimesh.creation.icosphere(2, radius=10.0)
    edges, _ = unique_edges(m.faces)
    marked = np.random.default_rng(4).random(len(edges)) < fraction
    v, f, split = split_edges(m.vertices, m.faces, marked)
    v_slow, f_slow = _split_slow(m.vertices, m.faces, marked)
    np.testing.assert_allclose(v, v_slow, atol=0)
    assert _canonical(f) == _canonical(f_slow) and len(f) == len(f_slow)
    assert marked[split].sum() == marked.sum()  # every marked edge is split
    out = trimesh.Trimesh(v, f, process=False)
    assert out.is_watertight and out.is_winding_consistent
    assert out.euler_number == 2
    # midpoints of flat triangles: the same surface, exactly
    assert mesh_volume(v, f) == pytest.approx(mesh_volume(m.vertices, m.faces), rel=1e-12)
    assert out.area == pytest.approx(m.area, rel=1e-12)


def test_split_edges_checks_the_marks():
    m = trimesh.creation.icosphere(1)
    with pytest.raises(ValueError, match="one flag per edge"):
        split_edges(m.vertices, m.faces, np.ones(3, bool))


def test_refine_to_map_follows_a_bending_map_to_tolerance():
    m = trimesh.creation.icosphere(3, radius=20.0)

    def bend(p):  # a parabolic bend: curvature 2k, flat-triangle error ~ k e² / 4
        return p + np.stack([0 * p[:, 0], 0 * p[:, 0], 0.02 * p[:, 0] ** 2], axis=1)

    ref, f, mapped, rep = refine_to_map(m.vertices, m.faces, bend, tol_mm=0.005, max_rounds=6)
    np.testing.assert_array_equal(ref[: len(m.vertices)], m.vertices)
    np.testing.assert_allclose(mapped, bend(ref), atol=0)
    assert rep["max_deviation_mm"] <= 0.005 and rep["rounds"] >= 1
    assert rep["vertices_added"] == len(ref) - len(m.vertices) > 0
    # the check the refinement stops on, recomputed independently
    edges, _ = unique_edges(f)
    dev = np.linalg.norm(bend(ref[edges].mean(axis=1)) - mapped[edges].mean(axis=1), axis=1)
    assert dev.max() <= 0.005
    # the deviation of a parabola at an edge midpoint is k (Δx)² / 4 exactly
    dx = ref[edges[:, 0], 0] - ref[edges[:, 1], 0]
    np.testing.assert_allclose(dev, 0.02 * dx**2 / 4, atol=1e-12)
    assert trimesh.Trimesh(mapped, f, process=False).is_watertight


def test_refine_to_map_leaves_an_affine_map_alone():
    m = trimesh.creation.icosphere(2, radius=5.0)
    a = np.array([[1.3, 0.1, 0.0], [0.0, 0.9, 0.2], [0.0, 0.0, 0.5]])
    ref, f, mapped, rep = refine_to_map(m.vertices, m.faces, lambda p: p @ a.T, tol_mm=1e-9)
    assert rep["rounds"] == 0 and rep["vertices_added"] == 0
    np.testing.assert_array_equal(f, m.faces)
