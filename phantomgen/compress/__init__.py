"""Compression: the seed's simple volume-preserving model (:mod:`.simple`), tetrahedral meshing
(:mod:`.tetmesh`), tissue mechanics (:mod:`.tissue_mechanics`), the FE adapter (:mod:`.fe`, the only
importer of :mod:`fem`), surface carrying (:mod:`.carry`) and refinement (:mod:`.refine`)."""
