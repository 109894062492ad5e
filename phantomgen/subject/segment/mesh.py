"""Table 1, surface model generation: nested surfaces of the segmented labels.

The labels are resampled (nearest, by integer strides) to about
``SegmentParams.surface_voxel_mm`` and meshed by
:func:`phantomgen.subject.surfaces.surfaces_from_labels`; an optional Loop subdivision is
kept only where every surface stays valid and nested.
"""

from __future__ import annotations

import numpy as np

from phantomgen.core.phantom import LabelVolume, SurfacePhantom
from phantomgen.subject.segment.params import SegmentParams


def mesh_labels(label_vol: LabelVolume, p: SegmentParams) -> tuple[SurfacePhantom, dict]:
    """Nested surfaces of the segmented labels, resampled for meshing.

    Parameters
    ----------
    label_vol : LabelVolume
        The segmentation, (n0, n1, n2) uint8 with spacing and origin in mm.
    p : SegmentParams
        ``surface_voxel_mm`` (the meshing grid's voxel, mm) and ``subdivision_iterations``.

    Returns
    -------
    phantom : SurfacePhantom
        The surfaces and ``label_vol``, empty provenance (the driver adds it).
    info : dict
        ``mesh_grid_spacing_mm``, ``stride`` (per axis) and
        :func:`~phantomgen.subject.surfaces.surfaces_from_labels`' information, plus
        ``subdivided`` when a subdivision was asked for.
    """
    from phantomgen.subject.surfaces import surfaces_from_labels

    sp = np.asarray(label_vol.spacing_mm)
    stride = [max(1, int(round(p.surface_voxel_mm / h))) for h in sp]
    lab = label_vol.labels[:: stride[0], :: stride[1], :: stride[2]]
    sp2 = tuple(float(h * s) for h, s in zip(sp, stride, strict=True))
    org2 = tuple(
        float(o + 0.5 * (s - 1) * h)
        for o, h, s in zip(label_vol.origin_mm, sp, stride, strict=True)
    )
    mesh_vol = LabelVolume(np.ascontiguousarray(lab), sp2, org2)
    surfaces, info = surfaces_from_labels(mesh_vol, return_info=True)
    info = {"mesh_grid_spacing_mm": list(sp2), "stride": stride, **info}
    if p.subdivision_iterations > 0:
        surfaces, sub_ok = loop_subdivide(surfaces, p.subdivision_iterations)
        info["subdivided"] = sub_ok
    return SurfacePhantom(tuple(surfaces), label_vol, {}), info


def loop_subdivide(surfaces, iterations: int) -> tuple[list, bool]:
    """Loop subdivision of every surface; kept only if all stay valid and nested.

    Returns
    -------
    surfaces : list of Surface
        The subdivided surfaces, or the given ones where a check fails.
    subdivided : bool
    """
    import trimesh

    from phantomgen.core.phantom import Surface
    from phantomgen.subject.surfaces import _check_all

    new = []
    for s in surfaces:
        v, f = np.asarray(s.vertices), np.asarray(s.faces)
        for _ in range(iterations):
            v, f = trimesh.remesh.subdivide_loop(v, f)
        new.append(Surface(s.name, v, f, s.material, s.parent))
    if _check_all(new):
        return list(surfaces), False
    return new, True
