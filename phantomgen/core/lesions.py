"""How a phantom holds lesions: named surfaces, the tissue they replace, the lesion-free twin.

A lesion is one or more closed surfaces named ``lesion_NN`` (a mass) or ``lesion_NN_calc_KK``
(the specks of a calcification cluster), children of the tissue surface that holds them.  A
lesion *replaces* the tissue it occupies: every tissue surface it would cross is stored with
the lesion carved out of it (a gap of :data:`CARVE_GAP_MM` keeps the two from touching), so
the surfaces still nest and the projector's per-surface superposition holds.  The tissue as
it was is kept beside it as ``absent_NAME``, moved by the same compression, so one compressed
phantom gives the lesion-present image and its lesion-absent twin (:func:`lesion_pair`).

``phantom.provenance["lesions"]`` lists one record per lesion (kind, size, seed, parent,
surfaces, the carved tissue surfaces).
"""

from __future__ import annotations

from phantomgen.core.phantom import Surface, SurfacePhantom

LESION_PREFIX = "lesion_"
ABSENT_PREFIX = "absent_"
#: Gap between a lesion and the tissue surface carved around it, mm, per nesting level (a
#: surface k levels below the lesion's parent is carved by the lesion grown by k gaps).  It
#: keeps the surfaces from sharing triangles; the parent tissue left in it is 1 µm thick, a
#: path of ~0.2 mm at grazing incidence on a 7 mm mass, far below a detector pixel's effect.
CARVE_GAP_MM = 0.001


def is_lesion(surface: Surface) -> bool:
    """Whether a surface is (part of) a lesion."""
    return surface.name.startswith(LESION_PREFIX)


def is_absent_overlay(surface: Surface) -> bool:
    """Whether a surface is the lesion-free original of a carved tissue surface."""
    return surface.name.startswith(ABSENT_PREFIX)


def has_lesions(phantom: SurfacePhantom) -> bool:
    return any(is_lesion(s) for s in phantom.surfaces)


def lesion_pair(phantom: SurfacePhantom) -> tuple[SurfacePhantom, SurfacePhantom, list[str]]:
    """The lesion-present and lesion-absent phantoms of a phantom with lesions.

    Parameters
    ----------
    phantom : SurfacePhantom
        Surfaces as :mod:`phantomgen.subject.lesions` inserts them (a phantom without lesions
        gives itself twice).

    Returns
    -------
    present : SurfacePhantom
        Every surface but the ``absent_`` overlays.
    absent : SurfacePhantom
        No lesion; each carved tissue surface replaced by its original, under its own name.
    absent_sources : list of str
        For each surface of ``absent``, the name of the surface of ``phantom`` whose geometry
        it is (path lengths saved per surface name are read by these).
    """
    overlays = {s.name[len(ABSENT_PREFIX) :]: s for s in phantom.surfaces if is_absent_overlay(s)}
    present = tuple(s for s in phantom.surfaces if not is_absent_overlay(s))
    kept = {s.name for s in present}

    def restored(o: Surface) -> Surface:
        parent = o.parent
        if parent is not None and parent.startswith(ABSENT_PREFIX):
            parent = parent[len(ABSENT_PREFIX) :]
        return Surface(o.name[len(ABSENT_PREFIX) :], o.vertices, o.faces, o.material, parent)

    absent, sources = [], []
    for s in present:
        if is_lesion(s):
            continue
        o = overlays.get(s.name)
        absent.append(s if o is None else restored(o))
        sources.append(s.name if o is None else o.name)
    # tissue the lesion replaced whole: overlays in the original order, parents first
    for name, o in overlays.items():
        if name not in kept:
            absent.append(restored(o))
            sources.append(o.name)
    provenance = {k: v for k, v in phantom.provenance.items() if k != "lesions"}
    return (
        SurfacePhantom(present, None, phantom.provenance, phantom.compression),
        SurfacePhantom(tuple(absent), None, provenance, phantom.compression),
        sources,
    )
