"""The seed paper's simple compression model (the baseline for the FE model).

Li et al. 2009, "Simulated compression": *the breast is compressed in one
dimension and extended in the other dimensions simulating compression between
stiff plates; the breast is assumed to be incompressible (fixed volume) and
isotropic.*  The paper then describes scaling the compression-axis coordinate
of the vertices outside the paddles by the compression ratio and leaving those
between the paddles unchanged.  Read literally, that two-zone rule is not
one-to-one: a vertex just outside a paddle lands closer to the mid-plane than
a vertex just inside it, so surfaces fold through themselves, and the volume is
not preserved.  We therefore read the model as the uniform deformation it
describes in words (see ``docs/compression.md``):

* along the compression axis ``a``, every vertex is scaled about the mid-plane
  between the paddles by ``r = T / H`` (target thickness over the breast's
  extent along ``a``), so the breast exactly touches both paddles;
* in the paddle plane the breast extends isotropically by ``1/√r`` — along the
  nipple axis about the chest wall (x = 0 stays fixed) and along the third axis
  about the breast's mid-line — so ``det F = r · (1/√r)² = 1`` and every
  enclosed volume is preserved exactly (the map is affine).

CC compresses along z; MLO rotates the compression axis about x by the paddle
angle (default 45°), ``a = (0, sin θ, cos θ)``.  The same map moves every
surface, so nesting and watertightness are kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import CompressionState, SurfacePhantom, mesh_volume
from phantomgen.core.version import __version__


class CompressionError(PhantomgenError):
    """A compression request the breast cannot satisfy."""


#: Smallest compressed / uncompressed thickness the models accept (along the compression
#: axis).  The FE model's limit (:data:`phantomgen.compress.fe.MIN_RATIO`): beyond 4:1 the
#: lateral stretch exceeds 2 and linear tets of breast size invert before the plates meet;
#: the simple model (the FE model's baseline, compared on the same request) takes the same.
MIN_RATIO = 0.25
#: Absolute floor of the compressed thickness, mm.  Clinical compressed thicknesses are
#: ~20-90 mm (Yaffe et al., Med Phys 36:5437, 2009: mean 59 ± 16 mm; the DgN dose tables
#: of :mod:`phantomgen.xray.dosimetry` cover 20-110 mm): a thinner target is almost always a
#: unit slip (cm for mm).
MIN_THICKNESS_MM = 20.0
#: MLO paddle angles accepted (about the nipple axis): 0 is the CC view, 90 the ML view;
#: clinically 40-60°.
MLO_ANGLE_RANGE_DEG = (0.0, 90.0)


def _cm_hint(thickness_mm: float, height_mm: float) -> str:
    """' (did you mean 5 cm = 50 mm?)' when ten times the value would be accepted."""
    t10 = 10.0 * thickness_mm
    ok = max(MIN_THICKNESS_MM, MIN_RATIO * height_mm) <= t10 < height_mm
    return f" (did you mean {thickness_mm:g} cm = {t10:g} mm?)" if ok else ""


def check_compression_thickness(thickness_mm, height_mm: float) -> float:
    """Refuse a target thickness the compression models do not support; return the ratio.

    Parameters
    ----------
    thickness_mm : float
        Requested compressed thickness (plate separation), mm.
    height_mm : float
        The breast's uncompressed extent along the compression axis, mm.

    Returns
    -------
    float
        ``thickness_mm / height_mm``.

    Raises
    ------
    CompressionError
        NaN, inf, zero or negative; not below the uncompressed thickness; below
        :data:`MIN_RATIO` of it or below :data:`MIN_THICKNESS_MM` (the message suggests the
        value in cm when ten times it would be accepted).
    """
    try:
        t = float(thickness_mm)
    except (TypeError, ValueError):
        t = float("nan")
    if not (np.isfinite(t) and t > 0):
        raise CompressionError(
            f"thickness (--thickness) must be a positive number of mm, got {thickness_mm!r}"
        )
    h = float(height_mm)
    if t >= h:
        raise CompressionError(
            f"the breast is only {h:.1f} mm thick along the compression axis; a compressed "
            f"thickness of {t:.1f} mm cannot be reached by compression (choose a "
            f"thickness below {h:.1f} mm)"
        )
    r = t / h
    if r < MIN_RATIO:
        raise CompressionError(
            f"thickness (--thickness) {t:g} mm is {r:.0%} of the breast's {h:.1f} mm along "
            f"the compression axis: the models support compression to at least "
            f"{MIN_RATIO:.0%} of it (here {MIN_RATIO * h:.1f}-{h:.1f} mm){_cm_hint(t, h)}"
        )
    if t < MIN_THICKNESS_MM:
        raise CompressionError(
            f"thickness (--thickness) {t:g} mm is below the {MIN_THICKNESS_MM:g} mm the "
            f"models support (clinical compressed thicknesses are ~20-90 mm, mean 59 ± 16 mm, "
            f"Yaffe et al. 2009){_cm_hint(t, h)}"
        )
    return r


@dataclass(frozen=True)
class PaddleFrame:
    """Orthonormal compression frame.

    Attributes
    ----------
    axis : (3,) float
        Compression axis (paddle normal, pointing from support to paddle).
    nipple : (3,) float
        In-plane axis towards the nipple (+x).
    transverse : (3,) float
        Third axis, ``axis × nipple``.
    """

    axis: tuple[float, float, float]
    nipple: tuple[float, float, float]
    transverse: tuple[float, float, float]


def paddle_frame(view: str = "cc", mlo_angle_deg: float = 45.0) -> PaddleFrame:
    """Compression frame for a CC or MLO view (MLO: axis rotated about x)."""
    view = str(view).lower()
    if view == "cc":
        theta = 0.0
    elif view == "mlo":
        lo, hi = MLO_ANGLE_RANGE_DEG
        try:
            angle = float(mlo_angle_deg)
        except (TypeError, ValueError):
            angle = float("nan")
        if not lo < angle <= hi:
            raise CompressionError(
                f"mlo_angle_deg (--mlo-angle) {mlo_angle_deg!r}° is not an MLO paddle angle: "
                f"it must be above {lo:g}° and at most {hi:g}° about the nipple axis (0° is "
                "the CC view, 90° the ML view; clinically 40-60°, default 45°)"
            )
        theta = np.deg2rad(angle)
    else:
        raise CompressionError(f"view (--view) must be 'cc' or 'mlo', got {view!r}")
    a = np.array([0.0, np.sin(theta), np.cos(theta)])
    x = np.array([1.0, 0.0, 0.0])
    return PaddleFrame(tuple(a), tuple(x), tuple(np.cross(a, x)))


def simple_compression_map(
    outer_vertices: np.ndarray, thickness_mm: float, frame: PaddleFrame
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The affine map of the simple model for one breast.

    Parameters
    ----------
    outer_vertices : (n, 3) float
        Vertices of the outer breast surface, mm.
    thickness_mm : float
        Target compressed thickness along the frame's axis, mm.
    frame : PaddleFrame

    Returns
    -------
    matrix : (3, 3) float64
        Linear part ``F`` (``det F = 1``).
    offset : (3,) float64
        Translation: ``x' = F x + offset``.
    info : dict
        Uncompressed thickness, ratio, lateral stretch, paddle planes.
    """
    v = np.asarray(outer_vertices, dtype=np.float64)
    a, xn, b = (np.asarray(e) for e in (frame.axis, frame.nipple, frame.transverse))
    za, zb = v @ a, v @ b
    height = float(za.max() - za.min())
    r = check_compression_thickness(thickness_mm, height)
    thickness_mm = float(thickness_mm)
    stretch = 1.0 / np.sqrt(r)
    a_mid = 0.5 * (za.max() + za.min())
    b_mid = 0.5 * (zb.max() + zb.min())
    basis = np.stack([a, xn, b])  # rows: frame axes in world coordinates
    scale = np.diag([r, stretch, stretch])
    matrix = basis.T @ scale @ basis
    # Fixed points: the mid-plane along a, the chest wall (x = 0), the mid-line along b.
    offset = basis.T @ (np.array([a_mid, 0.0, b_mid]) * (1.0 - np.diag(scale)))
    info = {
        "uncompressed_thickness_mm": height,
        "compression_ratio": r,
        "lateral_stretch": stretch,
        "support_plane": {
            "point_mm": (a * (a_mid - thickness_mm / 2)).tolist(),
            "normal": a.tolist(),
        },
        "paddle_plane": {
            "point_mm": (a * (a_mid + thickness_mm / 2)).tolist(),
            "normal": (-a).tolist(),
        },
    }
    return matrix, offset, info


def volume_changes(before, after) -> list[dict]:
    """Enclosed volume of each surface before and after a compression, and the relative change.

    Parameters
    ----------
    before, after : sequences of Surface
        The same surfaces (same order) before and after.

    Returns
    -------
    list of dict
        ``surface``, ``volume_before_mm3``, ``volume_after_mm3``, ``relative_change``.
    """
    rows = []
    for b, a in zip(before, after, strict=True):
        v0 = mesh_volume(b.vertices, b.faces)
        v1 = mesh_volume(a.vertices, a.faces)
        rows.append(
            {
                "surface": b.name,
                "volume_before_mm3": v0,
                "volume_after_mm3": v1,
                "relative_change": (v1 - v0) / v0 if v0 else 0.0,
            }
        )
    return rows


def compress_simple(
    phantom: SurfacePhantom,
    thickness_mm: float,
    view: str = "cc",
    mlo_angle_deg: float = 45.0,
) -> tuple[SurfacePhantom, dict]:
    """Compress every surface of a phantom with the seed's simple model.

    Parameters
    ----------
    phantom : SurfacePhantom
        Uncompressed phantom (not modified).
    thickness_mm : float
        Target thickness between the paddles, mm.
    view : {"cc", "mlo"}
    mlo_angle_deg : float
        Paddle angle for MLO about the x (nipple) axis.

    Returns
    -------
    compressed : SurfacePhantom
        Same surfaces, moved; the label volume is not carried (the compressed
        phantom is defined by its surfaces).
    record : dict
        Contents of ``compression.json``: thickness reached, volumes before and
        after per surface, the map, the paddle planes; the one time-dependent entry,
        ``timings`` (``{"wall_time_s": s}``), comes last, so the rest is the same for
        the same inputs.

    Raises
    ------
    CompressionError
        A view or MLO angle out of range, or a thickness :func:`check_compression_thickness`
        refuses.
    """
    t0 = time.perf_counter()
    frame = paddle_frame(view, mlo_angle_deg)
    matrix, offset, info = simple_compression_map(phantom.outer.vertices, thickness_mm, frame)
    moved = tuple(s.with_vertices(s.vertices @ matrix.T + offset) for s in phantom.surfaces)
    a = np.asarray(frame.axis)
    za = moved[0].vertices @ a
    volumes = volume_changes(phantom.surfaces, moved)
    record = {
        "model": "simple",
        "reference": "Li et al., Med Phys 36(7) 2009, 'Simulated compression'; docs/compression.md",
        "view": view.lower(),
        "mlo_angle_deg": mlo_angle_deg if view.lower() == "mlo" else None,
        "target_thickness_mm": float(thickness_mm),
        "thickness_reached_mm": float(za.max() - za.min()),
        **info,
        "frame": {
            "axis": list(frame.axis),
            "nipple": list(frame.nipple),
            "transverse": list(frame.transverse),
        },
        "affine_matrix": matrix.tolist(),
        "affine_offset_mm": offset.tolist(),
        "det_F": float(np.linalg.det(matrix)),
        "volumes": volumes,
        "max_abs_relative_volume_change": max(abs(x["relative_change"]) for x in volumes),
        "software": {"phantomgen": __version__},
        "timings": {"wall_time_s": time.perf_counter() - t0},
    }
    provenance = dict(phantom.provenance)
    provenance["compression"] = {k: record[k] for k in ("model", "view", "target_thickness_mm")}
    state = CompressionState(
        model="simple",
        view=view,
        axis=frame.axis,
        support_mm=float(np.dot(info["support_plane"]["point_mm"], a)),
        thickness_mm=float(thickness_mm),
        angle_deg=float(mlo_angle_deg) if view.lower() == "mlo" else 0.0,
    )
    return SurfacePhantom(moved, None, provenance, state), record
