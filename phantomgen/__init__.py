"""phantomgen: computational breast phantoms and x-ray imaging of them.

One subpackage per stage of CT → subject → surfaces → compressed → path lengths → images:
:mod:`phantomgen.core` (data types, the compressed state, folder I/O, geometry, validation),
:mod:`phantomgen.subject` (synthetic subjects, breast CT, segmentation, surfaces),
:mod:`phantomgen.compress` (the seed's simple model and the FE model),
:mod:`phantomgen.xray` (projector, imaging chain, dosimetry), :mod:`phantomgen.analysis`
(realism) and :mod:`phantomgen.pipeline` (``phantomgen run``).  docs/moved.md lists where the
modules of the flat layout went.
"""

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.phantom import (
    SEED_LABELS,
    CompressionState,
    LabelVolume,
    PhantomFormatError,
    Surface,
    SurfacePhantom,
)
from phantomgen.core.version import __version__

__all__ = [
    "SEED_LABELS",
    "CompressionState",
    "LabelVolume",
    "PhantomFormatError",
    "PhantomgenError",
    "Surface",
    "SurfacePhantom",
    "__version__",
    "read_phantom",
    "write_phantom",
]
