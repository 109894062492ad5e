"""Shared fixtures: small analytic phantoms that need no synthesis."""

import numpy as np
import pytest
import trimesh

from phantomgen.core.phantom import Surface, SurfacePhantom


def ellipsoid(axes, centre, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return m.vertices * np.asarray(axes) + np.asarray(centre), m.faces


@pytest.fixture
def nested_phantom():
    """Three nested ellipsoids standing in for breast / interior / gland."""
    outer = ellipsoid((60.0, 50.0, 40.0), (60.0, 0.0, 0.0), 4)
    inner = ellipsoid((58.0, 48.0, 38.0), (60.0, 0.0, 0.0), 4)
    gland = ellipsoid((20.0, 15.0, 10.0), (70.0, 5.0, -3.0), 3)
    return SurfacePhantom(
        (
            Surface("breast", *outer, "skin", None),
            Surface("interior", *inner, "adipose", "breast"),
            Surface("fgt25", *gland, "fgt25", "interior"),
        ),
        provenance={"kind": "test"},
    )
