"""The seed's simple compression model: volume, thickness, frame, bad input."""

import numpy as np
import pytest

from phantomgen.compress.simple import CompressionError, compress_simple, paddle_frame
from phantomgen.core.phantom import mesh_volume


@pytest.mark.parametrize("view", ["cc", "mlo"])
@pytest.mark.parametrize("thickness", [60.0, 45.0, 25.0])
def test_volume_preserved_and_thickness_reached(nested_phantom, view, thickness):
    compressed, record = compress_simple(nested_phantom, thickness, view)
    axis = np.asarray(paddle_frame(view).axis)
    za = compressed.outer.vertices @ axis
    assert za.max() - za.min() == pytest.approx(thickness, rel=1e-12)
    assert record["thickness_reached_mm"] == pytest.approx(thickness, rel=1e-12)
    for before, after in zip(nested_phantom.surfaces, compressed.surfaces, strict=True):
        v0 = mesh_volume(before.vertices, before.faces)
        v1 = mesh_volume(after.vertices, after.faces)
        assert abs(v1 - v0) / v0 < 1e-3  # the bound; the map is exact to rounding
        assert abs(v1 - v0) / v0 < 1e-12
    assert record["det_F"] == pytest.approx(1.0, abs=1e-12)


def test_cc_keeps_chest_wall_and_stretches_isotropically(nested_phantom):
    compressed, record = compress_simple(nested_phantom, 40.0, "cc")
    r = 40.0 / 80.0
    v0, v1 = nested_phantom.outer.vertices, compressed.outer.vertices
    np.testing.assert_allclose(v1[:, 0], v0[:, 0] / np.sqrt(r), rtol=1e-12)  # x = 0 fixed
    np.testing.assert_allclose(v1[:, 1], v0[:, 1] / np.sqrt(r), atol=1e-9)  # about y mid-line
    np.testing.assert_allclose(v1[:, 2], v0[:, 2] * r, atol=1e-9)  # about the mid-plane
    assert record["compression_ratio"] == pytest.approx(r)


def test_mlo_axis_is_rotated_about_x():
    frame = paddle_frame("mlo", 45.0)
    np.testing.assert_allclose(frame.axis, [0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)
    np.testing.assert_allclose(frame.nipple, [1, 0, 0])
    basis = np.array([frame.axis, frame.nipple, frame.transverse])
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(basis) == pytest.approx(1.0)


def test_unreachable_thickness_is_a_clear_error(nested_phantom):
    with pytest.raises(CompressionError, match="only 80.0 mm thick"):
        compress_simple(nested_phantom, 95.0)
    with pytest.raises(CompressionError, match="positive"):
        compress_simple(nested_phantom, -3.0)
    with pytest.raises(CompressionError, match="view"):
        compress_simple(nested_phantom, 40.0, "lateral")


def test_input_phantom_not_modified(nested_phantom):
    before = [s.vertices.copy() for s in nested_phantom.surfaces]
    compress_simple(nested_phantom, 30.0, "mlo")
    for s, b in zip(nested_phantom.surfaces, before, strict=True):
        np.testing.assert_array_equal(s.vertices, b)


def test_compressed_state_matches_the_surfaces(nested_phantom):
    import numpy as np

    for view, angle in (("cc", 0.0), ("mlo", 45.0)):
        out, rec = compress_simple(nested_phantom, 50.0, view)
        st = out.compression
        got = (st.model, st.view, st.angle_deg, st.force_n)
        assert got == ("simple", view.upper(), angle, None)
        za = out.outer.vertices @ np.asarray(st.axis)
        assert za.min() == pytest.approx(st.support_mm, abs=1e-9)
        assert za.max() == pytest.approx(st.paddle_mm, abs=1e-9)
        assert st.thickness_mm == 50.0
