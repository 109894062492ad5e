"""phantomgen: computational breast phantoms and x-ray imaging of them.

Stages (each a plain function on plain data): synthetic subjects
(:mod:`phantomgen.subject.synth`), label volume -> surfaces (:mod:`phantomgen.subject.surfaces`),
the seed paper's simple compression (:mod:`phantomgen.compress.simple`), cone-beam
geometry (:mod:`phantomgen.core.geometry`) and the L-buffer projector
(:mod:`phantomgen.xray.project`).
"""

from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.phantom import (
    SEED_LABELS,
    LabelVolume,
    PhantomFormatError,
    Surface,
    SurfacePhantom,
)
from phantomgen.core.version import __version__

__all__ = [
    "SEED_LABELS",
    "LabelVolume",
    "PhantomFormatError",
    "Surface",
    "SurfacePhantom",
    "__version__",
    "read_phantom",
    "write_phantom",
]
