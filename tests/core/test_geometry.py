"""Views, their JSON form and the DBT presets."""

import json

import numpy as np
import pytest

from phantomgen.core.geometry import SIEMENS_LIKE, GeometryError, View, breast_views, read_view
from phantomgen.xray.project import project_vertices


def test_view_json_round_trip(tmp_path):
    view = View((1, 2, 650), (-10, -20, 0), (1, 0, 0), (0, 1, 0), (0.085, 0.1), (30, 40))
    path = tmp_path / "view.json"
    path.write_text(json.dumps(view.to_dict()))
    assert read_view(path) == view
    centres = view.pixel_centres()
    assert centres.shape == (30, 40, 3)
    np.testing.assert_allclose(centres[0, 0], (-10, -20, 0))
    np.testing.assert_allclose(centres[2, 3], (-10 + 3 * 0.085, -20 + 2 * 0.1, 0))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"pixel_mm": [0, 0.1]}, "pixel_mm"),
        ({"u_axis": [2, 0, 0]}, "unit"),
        ({"v_axis": [1, 0, 0]}, "orthogonal"),
        ({"shape": [10.5, 3]}, "shape"),
        ({"source_mm": [0, 0, 0]}, "detector plane"),
        ({"source_mm": [0, float("nan"), 3]}, "finite"),
    ],
)
def test_bad_views_name_the_problem(tmp_path, change, message):
    doc = View((0, 0, 650), (0, 0, 0), (1, 0, 0), (0, 1, 0), (0.1, 0.1), (10, 10)).to_dict()
    doc.update(change)
    path = tmp_path / "view.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(GeometryError, match=message):
        read_view(path)


def test_missing_key_and_missing_file(tmp_path):
    path = tmp_path / "view.json"
    path.write_text(json.dumps({"source_mm": [0, 0, 1]}))
    with pytest.raises(GeometryError, match="lacks"):
        read_view(path)
    with pytest.raises(GeometryError, match="not found"):
        read_view(tmp_path / "nope.json")


def test_siemens_sweep_geometry_and_field_of_view():
    bounds = np.array([[0.0, -70.0, -25.0], [120.0, 70.0, 25.0]])
    views = breast_views(SIEMENS_LIKE, bounds)
    assert len(views) == 25
    z_det = bounds[0, 2] - SIEMENS_LIKE.breast_support_gap_mm
    pivot = np.array([0.0, 0.0, z_det + 50.0])
    angles = []
    for v in views:
        src = np.array(v.source_mm)
        assert np.linalg.norm(src - pivot) == pytest.approx(600.0)
        angles.append(np.degrees(np.arctan2(src[1] - pivot[1], src[2] - pivot[2])))
        assert v.detector_origin_mm[2] == pytest.approx(z_det)  # fixed detector
        # Every corner of the breast's box falls on the detector's pixel area.
        corners = np.array(np.meshgrid(*bounds.T, indexing="ij")).reshape(3, -1).T
        xy = project_vertices(corners, v)
        assert xy.min() >= -0.5
        assert xy[:, 0].max() <= v.shape[1] - 0.5 and xy[:, 1].max() <= v.shape[0] - 0.5
    np.testing.assert_allclose(angles, np.linspace(-25, 25, 25), atol=1e-9)
    assert views[12].source_to_detector_mm == pytest.approx(650.0)
