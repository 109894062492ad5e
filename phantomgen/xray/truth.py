"""Lesion truth in every image: 3-D position before and after compression, 2-D boxes, SDNR.

Pixel convention (as :func:`~phantomgen.xray.project.project_vertices`): column ``c`` runs
along the detector's u axis (chest wall -> nipple), row ``r`` along v; pixel ``(c, r)`` is the
square ``[c - 1/2, c + 1/2] × [r - 1/2, r + 1/2]`` around its centre.  A lesion's box is the
inclusive pixel range ``[c0, r0, c1, r1]`` of every pixel that meets the bounding rectangle of
its surface's central projection: the projection of a closed polyhedron lies in the convex
hull of its projected vertices, so the box holds every pixel the lesion shadows.
"""

from __future__ import annotations

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.geometry import View
from phantomgen.core.mesh import mesh_volume
from phantomgen.core.phantom import SurfacePhantom
from phantomgen.xray.project import project_vertices

#: Side of the square around a lesion's core whose lesion-absent pixels give the SDNR's noise.
SDNR_BACKGROUND_MM = 5.0


class TruthError(PhantomgenError):
    """Lesion truth that cannot be computed (a lesion outside a view's field ...)."""


def volume_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3,) centroid of the solid a closed surface bounds, mm (divergence theorem)."""
    tri = np.asarray(vertices, float)[np.asarray(faces)]
    vol6 = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    total = vol6.sum()
    if total <= 0:
        raise TruthError("a lesion surface encloses no volume (inward or open)")
    return (vol6[:, None] * tri.sum(axis=1)).sum(axis=0) / (4.0 * total)


def solid_record(surfaces) -> dict:
    """Centre (volume-weighted), bounding box and volume of one lesion's surfaces, mm."""
    v = np.vstack([s.vertices for s in surfaces])
    vols = np.array([mesh_volume(s.vertices, s.faces) for s in surfaces])
    cents = np.array([volume_centroid(s.vertices, s.faces) for s in surfaces])
    return {
        "centre_mm": ((vols[:, None] * cents).sum(axis=0) / vols.sum()).tolist(),
        "bbox_mm": [v.min(axis=0).tolist(), v.max(axis=0).tolist()],
        "volume_mm3": float(vols.sum()),
    }


def lesion_box(vertices: np.ndarray, view: View) -> dict:
    """The pixel box of a set of surface vertices in one view (see the module notes).

    Returns
    -------
    dict
        ``box`` [c0, r0, c1, r1] (inclusive pixel indices), ``centre_px`` (c, r) of the
        projected vertices' mean, ``in_field`` (the box lies on the detector).
    """
    xy = project_vertices(vertices, view)
    lo = np.floor(xy.min(axis=0) + 0.5).astype(int)
    hi = np.floor(xy.max(axis=0) + 0.5).astype(int)
    rows, cols = view.shape
    in_field = bool(lo[0] >= 0 and lo[1] >= 0 and hi[0] < cols and hi[1] < rows)
    return {
        "box": [int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])],
        "centre_px": xy.mean(axis=0).tolist(),
        "in_field": in_field,
    }


def view_boxes(placed: SurfacePhantom, records: list[dict], views: list[View]) -> list[list[dict]]:
    """Per lesion, per view, its box (the phantom in the imaging frame).

    Raises
    ------
    TruthError
        A lesion not wholly inside a view's field (the views follow the breast, so this
        means a phantom whose lesion lies outside its breast).
    """
    out = []
    for rec in records:
        v = np.vstack([placed.surface(n).vertices for n in rec["surfaces"]])
        boxes = [lesion_box(v, view) | {"view": k} for k, view in enumerate(views)]
        bad = [b["view"] for b in boxes if not b["in_field"]]
        if bad:
            raise TruthError(
                f"lesion {rec['id']} falls outside the field of view {bad[0]} (box "
                f"{boxes[bad[0]]['box']}, detector {views[bad[0]].shape[1]} × "
                f"{views[bad[0]].shape[0]} pixels); the lesion must lie inside the breast"
            )
        out.append(boxes)
    return out


def _square(centre_rc, shape, side_px: float):
    """Slices of a square of ``side_px`` pixels centred on (row, col), clipped to ``shape``."""
    half = side_px / 2.0
    rs = slice(
        max(int(round(centre_rc[0] - half)), 0), min(int(round(centre_rc[0] + half)) + 1, shape[0])
    )
    cs = slice(
        max(int(round(centre_rc[1] - half)), 0), min(int(round(centre_rc[1] + half)) + 1, shape[1])
    )
    return rs, cs


def sdnr(
    present: np.ndarray,
    absent: np.ndarray,
    lesion_mm: np.ndarray,
    breast_mm: np.ndarray,
    pixel_mm: float,
    background_mm: float = SDNR_BACKGROUND_MM,
    offset_adu: float = 0.0,
) -> dict:
    """Signal-difference-to-noise ratio of one lesion in a lesion-present / -absent pair.

    Parameters
    ----------
    present, absent : (rows, cols) array
        The linear ("for processing") images of the same patient with and without the lesion,
        same exposure and noise seed, ADU.
    lesion_mm : (rows, cols) float
        The lesion's path length per pixel, mm.
    breast_mm : (rows, cols) float
        The breast's path length per pixel, mm (the background is taken in the breast).
    pixel_mm : float
    background_mm : float
    offset_adu : float
        The detector's dark offset (the contrast is taken above it).

    Returns
    -------
    dict
        ``sdnr`` = (mean absent − mean present over the lesion core) / (standard deviation of
        the lesion-absent image over the background region): the core is where the lesion's
        path length is ≥ half its maximum; the background region is the core together with
        a square of side ``background_mm`` centred on it, breast pixels only — the noise and
        the anatomy the lesion sits on, at its own place.  Also ``signal_adu``, ``noise_adu``,
        ``contrast`` (signal / (mean absent − offset) in the core), ``core_pixels``,
        ``background_pixels``, ``peak_path_mm``.
    """
    lesion_mm = np.asarray(lesion_mm)
    peak = float(lesion_mm.max())
    if peak <= 0:
        raise TruthError("the lesion casts no shadow in this view (zero path length)")
    core = lesion_mm >= 0.5 * peak
    region = core.copy()
    rc = np.argwhere(core).mean(axis=0)
    rs, cs = _square(rc, core.shape, background_mm / pixel_mm)
    region[rs, cs] = True
    region &= np.asarray(breast_mm) > 0
    absent = np.asarray(absent, float)
    bg = absent[region]
    if bg.size < 16:
        raise TruthError("fewer than 16 breast pixels around the lesion for the noise")
    a = float(absent[core].mean())
    p = float(np.asarray(present, float)[core].mean())
    noise = float(bg.std(ddof=1))
    return {
        "sdnr": (a - p) / noise if noise > 0 else float("inf"),
        "signal_adu": a - p,
        "noise_adu": noise,
        "contrast": (a - p) / (a - offset_adu) if a > offset_adu else 0.0,
        "core_pixels": int(core.sum()),
        "background_pixels": int(bg.size),
        "peak_path_mm": peak,
    }
