"""Lesion truth: boxes against the projector's footprint, centroids, SDNR."""

import numpy as np
import pytest
import trimesh

from phantomgen.core.geometry import SystemGeometry, breast_views
from phantomgen.subject.lesion_shapes import circumscribed_mass, spiculated_mass
from phantomgen.xray.project import path_lengths
from phantomgen.xray.truth import TruthError, lesion_box, sdnr, volume_centroid

#: A Siemens-like sweep at a coarse pitch (and a rotating-detector one): small detectors.
SWEEP = SystemGeometry("truth-test", 650.0, 600.0, 0.25, 50.0, 7)
ROTATING = SystemGeometry("truth-rot", 650.0, 600.0, 0.25, 15.0, 5, detector_rotates=True)


@pytest.fixture(scope="module")
def masses():
    rng = np.random.default_rng(4)
    spiculated = spiculated_mass(2.5, rng, n_segments=300, step_mm=0.1)  # 300 of 1,360: fast
    return {"spiculated": spiculated, "circumscribed": circumscribed_mass(2.5, rng)}


@pytest.mark.parametrize("geometry", [SWEEP, ROTATING], ids=["stationary", "rotating"])
@pytest.mark.parametrize("kind", ["spiculated", "circumscribed"])
def test_every_box_holds_the_lesion_footprint_and_is_tight(geometry, kind, masses):
    m = masses[kind]
    v = m.vertices + [30.0, 12.0, 20.0]  # in a 40 mm thick breast on the support at z = 0
    bounds = np.array([[0.0, -40.0, 0.0], [70.0, 40.0, 40.0]])
    for view in breast_views(geometry, bounds):
        b = lesion_box(v, view)
        assert b["in_field"]
        c0, r0, c1, r1 = b["box"]
        foot = path_lengths(v, m.faces, view) > 0  # the projector on the lesion alone
        rows, cols = np.nonzero(foot)
        assert rows.size > 20
        assert cols.min() >= c0 and cols.max() <= c1 and rows.min() >= r0 and rows.max() <= r1
        # tight: the footprint reaches each side of the box to within one pixel (a smooth
        # mass) or three (a spicule tip thinner than a pixel can fall between pixel centres)
        slack = 1 if kind == "circumscribed" else 3
        assert cols.min() - c0 <= slack and c1 - cols.max() <= slack
        assert rows.min() - r0 <= slack and r1 - rows.max() <= slack


def test_a_box_off_the_detector_is_flagged():
    view = breast_views(SWEEP, np.array([[0.0, -10.0, 0.0], [20.0, 10.0, 20.0]]))[0]
    sphere = trimesh.creation.icosphere(2, radius=2.0)
    assert not lesion_box(sphere.vertices + [60.0, 0.0, 10.0], view)["in_field"]
    assert lesion_box(sphere.vertices + [10.0, 0.0, 10.0], view)["in_field"]


def test_volume_centroid_matches_trimesh(masses):
    m = masses["spiculated"]
    want = trimesh.Trimesh(m.vertices, m.faces, process=False).center_mass
    np.testing.assert_allclose(volume_centroid(m.vertices, m.faces), want, atol=1e-9)
    with pytest.raises(TruthError, match="no volume"):
        volume_centroid(m.vertices, m.faces[:, ::-1])


def test_sdnr_closed_form():
    rng = np.random.default_rng(0)
    shape = (200, 200)
    absent = 1000.0 + 10.0 * rng.standard_normal(shape)
    yy, xx = np.mgrid[:200, :200]
    lesion = np.clip(9.0 - np.hypot(xx - 100, yy - 100), 0, None)  # a cone, peak 9 mm
    core = lesion >= 4.5
    present = absent - 50.0 * core
    breast = np.full(shape, 40.0)
    got = sdnr(present, absent, lesion, breast, 0.1, offset_adu=0.0)
    assert got["core_pixels"] == int(core.sum())
    assert got["signal_adu"] == pytest.approx(50.0)
    # noise from the lesion-absent image in the core and a 5 mm (50-pixel) square around it
    assert got["noise_adu"] == pytest.approx(10.0, rel=0.05)
    assert got["sdnr"] == pytest.approx(5.0, rel=0.05)
    assert got["contrast"] == pytest.approx(0.05, rel=0.01)
    with pytest.raises(TruthError, match="no shadow"):
        sdnr(present, absent, 0 * lesion, breast, 0.1)
