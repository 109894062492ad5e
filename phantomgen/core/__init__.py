"""Core data and helpers shared by every stage.

Data types (:mod:`.phantom`: Surface, SurfacePhantom, LabelVolume, the compressed state), the
phantom-folder I/O, view geometry (:mod:`.geometry`), validation (:mod:`.meshcheck`), shared
mesh helpers (:mod:`.mesh`), atomic writes (:mod:`.atomic`) and the error base
(:mod:`.errors`). Nothing here imports a stage.
"""
