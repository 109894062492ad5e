"""Small imaging systems the xray tests share (imported by the test modules beside it)."""

from phantomgen.core.geometry import SystemGeometry
from phantomgen.xray.systems import ImagingSystem

#: 1 mm pixels and a 3-view ±15° sweep: each simulation of a test phantom takes well under 1 s.
COARSE = ImagingSystem(
    "coarse",
    "phantomgen",
    "test",
    SystemGeometry("coarse", 650.0, 600.0, 1.0, 30.0, 3),
    dm_pixel_mm=1.0,
)
