"""Label volume -> nested closed surfaces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

from phantomgen.core.folder import write_phantom
from phantomgen.core.meshcheck import (
    nesting_problems,
    points_inside,
    surface_problems,
    validate_phantom,
)
from phantomgen.core.phantom import LabelVolume, SurfacePhantom
from phantomgen.subject.surfaces import SEED_LEVELS, surfaces_from_labels
from phantomgen.subject.synth import SubjectParams, synthesize, synthesize_phantom


def _sphere(r_mm: float, h: float, label: int = 1) -> tuple[LabelVolume, np.ndarray]:
    n = int(np.ceil(r_mm / h)) + 4
    c = np.arange(-n, n + 1) * h
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    lab = np.where(x**2 + y**2 + z**2 <= r_mm**2, label, 0).astype(np.uint8)
    origin = (10.0 + c[0], -3.0 + c[0], 25.0 + c[0])
    return LabelVolume(lab, (h, h, h), origin), np.array([25.0, -3.0, 10.0])  # centre (x, y, z)


@pytest.mark.parametrize(("step", "r"), [(1, 12.0), (2, 25.0)])
def test_sphere_volume_and_radius(step, r):
    h = 0.5
    vol, centre = _sphere(r, h)
    surfs, info = surfaces_from_labels(vol, step_vox=step, return_info=True)
    assert [s.name for s in surfs] == ["breast"]
    s = surfs[0]
    assert s.volume_mm3 == pytest.approx(4 / 3 * np.pi * r**3, rel=0.01)
    dist = np.linalg.norm(s.vertices - centre, axis=1)
    assert np.abs(dist - r).max() < h / 2
    assert surface_problems(s.vertices, s.faces) == []
    assert info["outer_volume_mm3"] == pytest.approx(info["outer_voxel_volume_mm3"], rel=0.01)


def test_sphere_deterministic_and_input_untouched():
    vol, _ = _sphere(6.0, 0.5)
    before = vol.labels.copy()
    a = surfaces_from_labels(vol)
    b = surfaces_from_labels(vol)
    assert np.array_equal(vol.labels, before)
    assert all(
        np.array_equal(x.vertices, y.vertices) and np.array_equal(x.faces, y.faces)
        for x, y in zip(a, b, strict=True)
    )


def test_axis_order_to_phantom_frame():
    """An elongated box along array axis 2 (x) becomes long in the phantom's x."""
    lab = np.zeros((12, 14, 30), np.uint8)
    lab[3:9, 3:11, 2:28] = 1
    vol = LabelVolume(lab, (1.0, 1.0, 1.0), (100.0, 200.0, 300.0))
    s = surfaces_from_labels(vol, simplify_tolerance_vox=None)[0]
    lo, hi = s.vertices.min(axis=0), s.vertices.max(axis=0)
    # 26 x 8 x 6 voxels (x, y, z): the level-0.5 set of a blurred wide face stays on the face
    np.testing.assert_allclose(hi - lo, [26.0, 8.0, 6.0], atol=0.3)
    assert lo[0] == pytest.approx(301.5, abs=0.3) and lo[2] == pytest.approx(102.5, abs=0.3)
    # Closed form: the default blur (σ = 0.8 voxel) rounds each edge, taking D σ² per unit
    # length, D = ∫₀^∞ Φ⁻¹(1 / (2 Φ(u))) du = 0.865 (the level 0.5 of a blurred quarter
    # plane); 1248 - 88.6 = 1159 mm³, measured 1155 (the corners take the rest).
    d = integrate.quad(lambda u: norm.ppf(0.5 / norm.cdf(u)), 0.0, 10.0)[0]
    edges = 4 * (26.0 + 8.0 + 6.0)
    assert s.volume_mm3 == pytest.approx(26 * 8 * 6 - d * 0.8**2 * edges, rel=0.01)


@pytest.fixture(scope="module")
def subject():
    p = SubjectParams.draw(3, volume_ml=250.0, glandular_fraction=0.3)
    vol = synthesize(p, 1.5, seed=5)
    surfs, info = surfaces_from_labels(vol, return_info=True)
    return vol, surfs, info


@pytest.mark.slow
def test_subject_surfaces_valid_and_nested(subject):
    vol, surfs, info = subject
    assert [s.name for s in surfs] == [lev.name for lev in SEED_LEVELS]
    assert [s.material for s in surfs] == ["skin", "adipose", "fgt25", "fgt75", "fgt100"]
    assert [s.parent for s in surfs] == [None, "breast", "interior", "fgt25", "fgt75"]
    by = {s.name: s for s in surfs}
    for s in surfs:
        assert surface_problems(s.vertices, s.faces) == [], s.name
        assert s.volume_mm3 > 0
        if s.parent:
            assert nesting_problems(s, by[s.parent]) == []
            assert points_inside(by[s.parent].vertices, by[s.parent].faces, s.vertices).all()
    vols = [s.volume_mm3 for s in surfs]
    assert vols == sorted(vols, reverse=True)
    assert info["outer_volume_mm3"] == pytest.approx(info["outer_voxel_volume_mm3"], rel=0.01)
    validate_phantom(SurfacePhantom(surfs, vol))


def test_subject_volumes_match_voxels(subject):
    vol, surfs, _ = subject
    h3 = vol.voxel_volume_mm3
    for s, lev in zip(surfs[:2], SEED_LEVELS[:2], strict=True):
        n = np.count_nonzero(vol.labels >= lev.lo)
        assert s.volume_mm3 == pytest.approx(n * h3, rel=0.03), s.name


def test_target_faces_coarsens(subject):
    vol, surfs, info = subject
    total = sum(info["marching_cubes_faces"].values())
    coarse, info2 = surfaces_from_labels(
        vol, target_faces=total // 2, simplify_tolerance_vox=None, return_info=True
    )
    assert info2["step_vox"] > info["step_vox"]
    assert sum(len(s.faces) for s in coarse) <= total // 2
    by = {s.name: s for s in coarse}
    for s in coarse:
        if s.parent:
            assert nesting_problems(s, by[s.parent]) == []


@pytest.mark.slow
def test_synthesize_phantom_provenance_and_write(tmp_path):
    p = SubjectParams.draw(9, volume_ml=200.0)
    ph = synthesize_phantom(p, 2.0, seed=4)
    assert ph.label_volume is not None and len(ph.surfaces) == 5
    prov = ph.provenance
    assert prov["seed"] == 4 and prov["voxel_mm"] == 2.0
    assert prov["params"]["volume_ml"] == p.volume_ml and "phantomgen" in prov["software"]
    path = write_phantom(ph, tmp_path / "ph")
    assert path.is_file() and (tmp_path / "ph" / "fgt100.ply").is_file()
    ph2 = synthesize_phantom(p, 2.0, seed=4)
    for a, b in zip(ph.surfaces, ph2.surfaces, strict=True):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_empty_levels_left_out():
    vol, _ = _sphere(5.0, 1.0, label=2)  # no skin label, no gland
    surfs = surfaces_from_labels(vol)
    assert [s.name for s in surfs] == ["breast", "interior"]


def test_push_inside_clears_crossings_and_drops_what_cannot_fit():
    import trimesh

    from phantomgen.core.meshcheck import self_intersecting_pairs, surfaces_intersect
    from phantomgen.subject.surfaces import push_inside

    parent = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    child = trimesh.creation.icosphere(subdivisions=4, radius=9.9)
    bump = child.vertices.copy()
    bump[bump[:, 0] > 9.5] *= 1.03  # a cap pokes ~0.2 mm through the parent
    stray = trimesh.creation.icosphere(subdivisions=2, radius=1.0).vertices + [30.0, 0, 0]
    v = np.vstack([bump, stray])
    f = np.vstack([child.faces, trimesh.creation.icosphere(subdivisions=2).faces + len(bump)])
    v_in = v.copy()
    assert len(surfaces_intersect(v, f, parent.vertices, parent.faces)) > 0
    v2, f2, dropped = push_inside(v, f, parent.vertices, parent.faces, 0.05)
    np.testing.assert_array_equal(v, v_in)  # input untouched
    assert len(f2) == len(child.faces)  # the stray sphere outside the parent is dropped
    assert dropped == pytest.approx(4 / 3 * np.pi, rel=0.05)
    assert len(surfaces_intersect(v2, f2, parent.vertices, parent.faces)) == 0
    assert len(self_intersecting_pairs(v2, f2)) == 0
    assert points_inside(parent.vertices, parent.faces, v2[np.unique(f2)]).all()
