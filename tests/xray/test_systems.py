"""System presets: sweep geometry, projection of points, user TOML systems."""

import numpy as np
import pytest
import trimesh

from phantomgen.core.geometry import GeometryError, breast_views
from phantomgen.xray.project import path_lengths, project_vertices
from phantomgen.xray.systems import PRESETS, load_system

BOUNDS = np.array([[0.0, -60.0, -22.5], [110.0, 60.0, 22.5]])  # a 45 mm compressed breast


def solve_pixel(view, point):
    """Independent reference: solve s + t (p - s) = o + c du u + r dv v for (t, c, r)."""
    s, o = np.array(view.source_mm), np.array(view.detector_origin_mm)
    du, dv = view.pixel_mm
    a = np.column_stack([point - s, -du * np.array(view.u_axis), -dv * np.array(view.v_axis)])
    t, c, r = np.linalg.solve(a, o - s)
    return c, r


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_sweep_geometry_matches_the_preset(name):
    system = PRESETS[name]
    g = system.geometry
    views = breast_views(g, BOUNDS)
    assert len(views) == g.n_views
    z_det = BOUNDS[0, 2] - g.breast_support_gap_mm
    pivot = np.array([0.0, 0.0, z_det + g.source_to_detector_mm - g.source_to_pivot_mm])
    angles = []
    for v in views:
        src = np.array(v.source_mm)
        assert np.linalg.norm(src - pivot) == pytest.approx(g.source_to_pivot_mm)
        angles.append(np.degrees(np.arctan2(src[1] - pivot[1], src[2] - pivot[2])))
        normal = np.cross(v.u_axis, v.v_axis)
        if g.detector_rotates:  # the detector faces the source; the pivot lies in its plane
            np.testing.assert_allclose(normal, (src - pivot) / g.source_to_pivot_mm, atol=1e-12)
        else:
            np.testing.assert_allclose(normal, [0, 0, 1], atol=1e-12)
        assert (np.array(v.detector_origin_mm) - pivot) @ normal == pytest.approx(
            -(g.source_to_detector_mm - g.source_to_pivot_mm)
        )
        height = g.source_to_detector_mm - g.source_to_pivot_mm
        cos = (src - pivot)[2] / g.source_to_pivot_mm
        expected = (
            g.source_to_detector_mm if g.detector_rotates else height + g.source_to_pivot_mm * cos
        )
        assert v.source_to_detector_mm == pytest.approx(expected)
    np.testing.assert_allclose(angles, np.linspace(-g.arc_deg / 2, g.arc_deg / 2, g.n_views))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_points_land_where_the_projection_formula_predicts(name):
    rng = np.random.default_rng(3)
    g = PRESETS[name].geometry
    points = BOUNDS[0] + rng.random((20, 3)) * (BOUNDS[1] - BOUNDS[0])
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    for view in breast_views(g, BOUNDS):
        got = project_vertices(points, view)
        ref = np.array([solve_pixel(view, p) for p in points])
        np.testing.assert_allclose(got, ref, atol=1e-9)
        assert got.min() >= -0.5 and np.all(got.max(axis=0) <= np.array(view.shape[::-1]) - 0.5)
        # A small sphere at the first point: its thickest ray hits the predicted pixel.
        length = path_lengths(sphere.vertices + points[0], sphere.faces, view)
        r, c = np.unravel_index(np.argmax(length), length.shape)
        assert abs(c - ref[0, 0]) <= 1.0 and abs(r - ref[0, 1]) <= 1.0


def test_dm_geometry_is_one_view_at_dm_pitch():
    s = PRESETS["hologic-selenia-dimensions"]
    dm = s.dm_geometry()
    assert dm.n_views == 1 and dm.pixel_mm == 0.070
    (view,) = breast_views(dm, BOUNDS)
    assert view.pixel_mm == (0.07, 0.07)


def test_user_toml_system(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(
        'name = "lab-prototype"\nmanufacturer = "Lab"\nmodel = "P1"\ndm_pixel_mm = 0.1\n'
        "[geometry]\nsource_to_detector_mm = 640.0\nsource_to_pivot_mm = 620.0\n"
        "pixel_mm = 0.1\narc_deg = 30.0\nn_views = 11\n"
    )
    s = load_system(path)
    assert s.name == "lab-prototype" and s.geometry.n_views == 11
    assert len(breast_views(s.geometry, BOUNDS)) == 11
    path.write_text(
        'name = "x"\nmanufacturer = "L"\nmodel = "P"\ndm_pixel_mm = 0.1\nspeed = 3\n'
        "[geometry]\nsource_to_detector_mm = 640.0\nsource_to_pivot_mm = 620.0\n"
        "pixel_mm = 0.1\narc_deg = 30.0\nn_views = 11\n"
    )
    with pytest.raises(GeometryError, match="speed"):
        load_system(path)
    with pytest.raises(GeometryError, match="unknown system"):
        load_system("no-such-system")
    assert load_system("ge-senographe-essential") is PRESETS["ge-senographe-essential"]
