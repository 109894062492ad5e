"""Chest-wall detection of the FE model: mesher noise is snapped onto x = 0, a missing wall
raises (:func:`phantomgen.compress.fe.snap_chest_wall`)."""

import numpy as np
import pytest

from phantomgen.compress.fe import WALL_SNAP_FRACTION, chest_wall_nodes, snap_chest_wall
from phantomgen.compress.simple import CompressionError
from phantomgen.core.mesh import boundary_faces, signed_tet_volumes

EDGE = 4.0


def _block(n=(5, 6, 6), h=EDGE):
    """A structured tet block [0, n h] (x) x ... with its x = 0 face on the chest wall."""
    nx, ny, nz = n
    g = np.stack(np.meshgrid(*(np.arange(k + 1) * h for k in n), indexing="ij"), axis=-1).reshape(
        -1, 3
    )
    ids = np.arange(len(g)).reshape(nx + 1, ny + 1, nz + 1)
    kuhn = [(0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7)]
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [ids[i + a, j + b, k + d] for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                tets += [[c[q] for q in t] for t in kuhn]
    tets = np.array(tets, np.int64)
    neg = signed_tet_volumes(g, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return g.astype(float), tets


def _wall_ids(nodes):
    return np.flatnonzero(nodes[:, 0] == 0.0)


def test_jittered_wall_nodes_are_snapped_onto_the_plane():
    nodes, tets = _block()
    wall = _wall_ids(nodes)
    rng = np.random.default_rng(0)
    jit = nodes.copy()
    # mesher noise on both sides of the plane, the largest 0.18 mm behind it (issue 16); on
    # the wall's ring (where the skin leaves it) up to 2 % of the edge in front of it
    ring = (nodes[wall, 1] % (6 * EDGE) == 0) | (nodes[wall, 2] % (6 * EDGE) == 0)
    dx = np.where(
        ring, rng.uniform(-0.15, 0.02 * EDGE, len(wall)), rng.uniform(-0.1, 0.1, len(wall))
    )
    dx[0] = -0.18
    jit[wall, 0] += dx
    # the former check (2 % of the edge) rejects this mesh
    with pytest.raises(CompressionError, match="no chest-wall face"):
        chest_wall_nodes(jit, 0.02 * EDGE)
    snapped, ids, info = snap_chest_wall(jit, tets)
    np.testing.assert_array_equal(ids, wall)
    assert np.all(snapped[wall, 0] == 0.0)
    rest = np.setdiff1d(np.arange(len(nodes)), wall)
    np.testing.assert_array_equal(snapped[rest], jit[rest])  # nothing else moves
    np.testing.assert_array_equal(snapped[:, 1:], jit[:, 1:])  # and only along x
    assert info["snapped_nodes"] == int((dx != 0).sum())
    assert info["max_snap_mm"] == pytest.approx(0.18)
    assert info["wall_nodes"] == len(wall)
    assert info["wall_area_mm2"] == pytest.approx(6 * 6 * EDGE**2, rel=1e-3)
    assert info["fraction"] == WALL_SNAP_FRACTION


def test_clean_wall_moves_nothing():
    nodes, tets = _block()
    snapped, ids, info = snap_chest_wall(nodes, tets)
    np.testing.assert_array_equal(snapped, nodes)
    np.testing.assert_array_equal(ids, _wall_ids(nodes))
    assert info["snapped_nodes"] == 0 and info["max_snap_mm"] == 0.0


def test_skin_leaving_the_wall_is_not_pulled_onto_it():
    """A side-face node 0.5 mm from the wall (within the snap tolerance, but its triangles do
    not face -x) stays where it is; only x < 0 or wall-facing nodes are snapped."""
    nodes, tets = _block()
    wall = _wall_ids(nodes)
    side = np.flatnonzero((nodes[:, 0] == EDGE) & (nodes[:, 1] == 0.0) & (nodes[:, 2] == 8.0))
    moved = nodes.copy()
    moved[side, 0] = 0.5  # the skin's first ring, pulled towards the wall
    snapped, ids, _ = snap_chest_wall(moved, tets)
    assert snapped[side, 0] == pytest.approx(0.5)
    np.testing.assert_array_equal(ids, wall)


@pytest.mark.parametrize("shift", [5.0, -5.0])
def test_a_shifted_phantom_has_no_wall(shift):
    nodes, tets = _block()
    nodes[:, 0] += shift
    with pytest.raises(CompressionError, match="no chest-wall face at x = 0"):
        snap_chest_wall(nodes, tets)


def test_no_boundary_face_near_the_wall_raises():
    """Only an edge of the block touches x = 0: nodes are there, but no wall face."""
    nodes, tets = _block()
    c = np.cos(np.radians(45)), np.sin(np.radians(45))
    rot = np.array([[c[0], -c[1], 0], [c[1], c[0], 0], [0, 0, 1]])
    x = nodes @ rot.T
    x[:, 0] -= x[:, 0].min()
    assert np.isclose(x[:, 0], 0).sum() >= 2
    with pytest.raises(CompressionError, match="no chest-wall face"):
        snap_chest_wall(x, tets)


def test_nodes_far_behind_the_wall_raise():
    nodes, tets = _block()
    far = np.flatnonzero((nodes[:, 0] == EDGE) & (nodes[:, 1] == 0.0))[:1]
    nodes[far, 0] = -2.0  # behind the wall, and not part of it
    with pytest.raises(CompressionError, match="(behind the chest wall|invert)"):
        snap_chest_wall(nodes, tets)


def test_boundary_faces_of_the_block_face_outward():
    """The wall test relies on outward boundary triangles (-x on the wall)."""
    nodes, tets = _block()
    bf = boundary_faces(tets)
    t = nodes[bf]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    on_wall = (t[:, :, 0] == 0).all(axis=1)
    assert np.all(n[on_wall, 0] < 0)


@pytest.fixture(scope="module")
def voxel_breast():
    """A 300 mL synthetic breast from 2 mm voxels: its wall rim is a voxel staircase."""
    from phantomgen.subject.synth import SubjectParams, synthesize_phantom

    p = SubjectParams.draw(3, volume_ml=300, glandular_fraction=0.2)
    return synthesize_phantom(p, voxel_mm=2.0, seed=3)


@pytest.mark.parametrize(
    ("method", "n_tets"), [("tetgen", 2000), ("tetgen", 5000), ("ftetwild", 5000)]
)
def test_real_meshes_keep_the_wall_outline(voxel_breast, method, n_tets):
    """TetGen and fTetWild meshes of a voxel breast: the wall is found and snapped, and its
    face reaches the breast's own rim to within 1.5 voxels (the staircase there), so the
    fine surface's wall ring lies on the mesh's wall.  Measured 2.2-2.5 mm; the coarsening
    used before cut the crease: 5.7-10.1 mm at these sizes."""
    import trimesh

    from phantomgen.compress.tetmesh import _wall_faces, _wall_rim, tetrahedralize

    v, f = np.asarray(voxel_breast.outer.vertices), np.asarray(voxel_breast.outer.faces)
    wall, _ = _wall_faces(v, f)
    rim = v[np.unique(_wall_rim(f, wall))]
    rim[:, 0] = 0.0
    tet = tetrahedralize(v, f, method=method, target_tets=n_tets)
    nodes, wall_nodes, info = snap_chest_wall(tet.nodes, tet.tets)
    assert info["wall_faces"] > 20 and info["max_snap_mm"] < WALL_SNAP_FRACTION * 12.0
    bf = boundary_faces(np.asarray(tet.tets))
    on = (nodes[bf][:, :, 0] == 0.0).all(axis=1)
    _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(nodes, bf[on], process=False), rim)
    assert dist.max() < 1.5 * 2.0
