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


@pytest.fixture
def gland_phantom():
    """Breast / interior plus three nested FGT levels (a lesion in gland crosses them)."""
    parts = (
        ("breast", (60.0, 50.0, 40.0), (60.0, 0.0, 0.0), 4, "skin", None),
        ("interior", (58.0, 48.0, 38.0), (60.0, 0.0, 0.0), 4, "adipose", "breast"),
        ("fgt25", (30.0, 24.0, 18.0), (60.0, 0.0, 0.0), 4, "fgt25", "interior"),
        ("fgt75", (14.0, 11.0, 9.0), (62.0, 3.0, 0.0), 3, "fgt75", "fgt25"),
        ("fgt100", (5.0, 4.0, 4.0), (63.0, 4.0, 1.0), 3, "fgt100", "fgt75"),
    )
    return SurfacePhantom(
        tuple(Surface(n, *ellipsoid(a, c, k), m, p) for n, a, c, k, m, p in parts),
        provenance={"kind": "test"},
    )
