"""Cone-beam geometry: one flat-panel view, and mammography / tomosynthesis presets.

A :class:`View` is a point source and a flat detector.  Pixel ``[r, c]`` has
its centre at ``detector_origin_mm + c * pixel_mm[0] * u_axis + r * pixel_mm[1] * v_axis``;
``u_axis`` runs along columns and ``v_axis`` along rows.  The JSON form (see
``docs/projector.md``) has exactly these keys plus ``shape`` = (rows, cols).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phantomgen.core.errors import PhantomgenError


class GeometryError(PhantomgenError):
    """A view description is impossible (zero pixel size, non-unit axes ...)."""


_KEYS = ("source_mm", "detector_origin_mm", "u_axis", "v_axis", "pixel_mm", "shape")


@dataclass(frozen=True)
class View:
    """A single cone-beam view.

    Parameters
    ----------
    source_mm : (3,) float
        Focal spot position, mm.
    detector_origin_mm : (3,) float
        Centre of pixel [0, 0], mm.
    u_axis, v_axis : (3,) float
        Orthonormal detector axes along columns and along rows.
    pixel_mm : (2,) float
        Pixel pitch along u and along v, mm (> 0).
    shape : (2,) int
        (rows, cols).
    """

    source_mm: tuple[float, float, float]
    detector_origin_mm: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    pixel_mm: tuple[float, float]
    shape: tuple[int, int]

    def __post_init__(self):
        def vec(name, n):
            a = np.asarray(getattr(self, name), dtype=np.float64).ravel()
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise GeometryError(
                    f"{name} must be {n} finite numbers, got {getattr(self, name)!r}"
                )
            return tuple(float(x) for x in a)

        for name in ("source_mm", "detector_origin_mm", "u_axis", "v_axis"):
            object.__setattr__(self, name, vec(name, 3))
        object.__setattr__(self, "pixel_mm", vec("pixel_mm", 2))
        if min(self.pixel_mm) <= 0:
            raise GeometryError(f"pixel_mm must be positive (mm), got {self.pixel_mm}")
        shp = np.asarray(self.shape).ravel()
        if shp.shape != (2,) or np.any(shp != np.round(shp)) or np.any(shp < 1):
            raise GeometryError(
                f"shape must be two positive integers (rows, cols), got {self.shape!r}"
            )
        object.__setattr__(self, "shape", (int(shp[0]), int(shp[1])))
        u, v = np.array(self.u_axis), np.array(self.v_axis)
        for name, a in (("u_axis", u), ("v_axis", v)):
            if abs(np.linalg.norm(a) - 1) > 1e-6:
                raise GeometryError(
                    f"{name} must be a unit vector, has length {np.linalg.norm(a):.6g}"
                )
        if abs(u @ v) > 1e-6:
            raise GeometryError(f"u_axis and v_axis must be orthogonal, u·v = {u @ v:.3g}")
        if abs(self.source_to_detector_mm) < 1e-6:
            raise GeometryError("the source lies in the detector plane")

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit detector normal u × v."""
        return np.cross(self.u_axis, self.v_axis)

    @property
    def source_to_detector_mm(self) -> float:
        """Perpendicular source-to-detector-plane distance, mm."""
        w = np.cross(self.u_axis, self.v_axis)
        return float(abs((np.subtract(self.detector_origin_mm, self.source_mm)) @ w))

    def pixel_centres(self) -> np.ndarray:
        """(rows, cols, 3) float64 pixel centre positions, mm."""
        rows, cols = self.shape
        o, u, v = (np.asarray(a) for a in (self.detector_origin_mm, self.u_axis, self.v_axis))
        c = np.arange(cols)[None, :, None] * self.pixel_mm[0] * u
        r = np.arange(rows)[:, None, None] * self.pixel_mm[1] * v
        return o + c + r

    def to_dict(self) -> dict:
        return {k: list(getattr(self, k)) for k in _KEYS}

    @classmethod
    def from_dict(cls, doc: dict) -> View:
        missing = [k for k in _KEYS if k not in doc]
        if missing:
            raise GeometryError(f"view lacks {missing}; needs {list(_KEYS)}")
        return cls(**{k: doc[k] for k in _KEYS})


def read_view(path: str | Path) -> View:
    """Read a VIEW.json (keys: source_mm, detector_origin_mm, u_axis, v_axis, pixel_mm, shape)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise GeometryError(f"{path}: geometry file not found") from exc
    except json.JSONDecodeError as exc:
        raise GeometryError(f"{path}: not valid JSON ({exc})") from exc
    try:
        return View.from_dict(doc)
    except GeometryError as exc:
        raise GeometryError(f"{path}: {exc}") from exc


@dataclass(frozen=True)
class SystemGeometry:
    """A mammography / tomosynthesis system for the phantom frame's CC view.

    The detector lies in a plane z = const below the breast (rows along y,
    columns along x from the chest wall at x = 0); the source sweeps in the
    y–z plane (parallel to the chest wall) about a pivot on the axis
    through the chest-wall edge.

    Parameters
    ----------
    source_to_detector_mm : float
        Source to detector plane at 0°.
    source_to_pivot_mm : float
        Source to the sweep's rotation axis.
    pixel_mm : float
        Detector pitch.
    arc_deg : float
        Total sweep angle (±arc/2).
    n_views : int
        Projections in the sweep.
    detector_rotates : bool
        The detector turns with the source about the pivot (Hologic) instead of
        staying fixed (Siemens, GE).
    breast_support_gap_mm : float
        Distance from the detector plane up to the breast support (the lowest
        point of the compressed breast).
    """

    name: str
    source_to_detector_mm: float
    source_to_pivot_mm: float
    pixel_mm: float
    arc_deg: float
    n_views: int
    detector_rotates: bool = False
    breast_support_gap_mm: float = 20.0

    def angles_deg(self) -> np.ndarray:
        """(n_views,) source angles, degrees, symmetric about 0."""
        if self.n_views == 1:
            return np.zeros(1)
        return np.linspace(-self.arc_deg / 2, self.arc_deg / 2, self.n_views)


#: Siemens Mammomat Inspiration-like DBT: ±25°, 25 views, 650 mm SID, pivot 600 mm, 85 µm.
SIEMENS_LIKE = SystemGeometry("siemens-mammomat-inspiration", 650.0, 600.0, 0.085, 50.0, 25)


def breast_views(
    system: SystemGeometry,
    bounds_mm: np.ndarray,
    *,
    angles_deg: np.ndarray | None = None,
    shape: tuple[int, int] | None = None,
    margin_mm: float = 5.0,
) -> list[View]:
    """Views of a compressed breast (CC frame: compression along z) for a system.

    Parameters
    ----------
    system : SystemGeometry
    bounds_mm : (2, 3) float
        Axis-aligned bounds [[xmin, ymin, zmin], [xmax, ymax, zmax]] of the breast.
    angles_deg : (k,) float, optional
        Source angles; default: the system's sweep.
    shape : (rows, cols), optional
        Detector pixels.  Default: just enough, over all views, to hold the
        breast's shadow plus ``margin_mm`` (the field of view follows the breast).
    margin_mm : float
        Air margin around the shadow when the shape is chosen automatically.

    Returns
    -------
    list of View
    """
    b = np.asarray(bounds_mm, dtype=np.float64)
    if b.shape != (2, 3) or np.any(b[1] <= b[0]):
        raise GeometryError(f"bounds_mm must be [[min xyz], [max xyz]], got {b.tolist()}")
    angles = system.angles_deg() if angles_deg is None else np.atleast_1d(angles_deg)
    z_det = b[0, 2] - system.breast_support_gap_mm
    y_c = 0.5 * (b[0, 1] + b[1, 1])
    pivot_height = system.source_to_detector_mm - system.source_to_pivot_mm
    pivot = np.array([0.0, y_c, z_det + pivot_height])
    if z_det + system.source_to_detector_mm <= b[1, 2]:
        raise GeometryError("the breast reaches the source; the system is too short")

    frames = []
    for a in np.deg2rad(angles):
        direction = np.array([0.0, np.sin(a), np.cos(a)])
        src = pivot + system.source_to_pivot_mm * direction
        if system.detector_rotates:
            n = direction  # detector normal follows the central ray
            centre = pivot - pivot_height * direction
            v_ax = np.array([0.0, np.cos(a), -np.sin(a)])
        else:
            n = np.array([0.0, 0.0, 1.0])
            centre = np.array([0.0, y_c, z_det])
            v_ax = np.array([0.0, 1.0, 0.0])
        u_ax = np.array([1.0, 0.0, 0.0])
        frames.append((src, centre, u_ax, v_ax, n))

    # Detector extent (u from the chest-wall edge, v centred) that holds every shadow.
    corners = np.array(np.meshgrid(*b.T, indexing="ij")).reshape(3, -1).T
    umax, vabs = 0.0, 0.0
    for src, centre, u_ax, v_ax, n in frames:
        t = ((centre - src) @ n) / ((corners - src) @ n)
        hit = src + t[:, None] * (corners - src)
        umax = max(umax, float(((hit - centre) @ u_ax).max()))
        vabs = max(vabs, float(np.abs((hit - centre) @ v_ax).max()))
    p = system.pixel_mm
    if shape is None:
        cols = int(np.ceil((umax + margin_mm) / p))
        rows = 2 * int(np.ceil((vabs + margin_mm) / p))
    else:
        rows, cols = shape
    views = []
    for src, centre, u_ax, v_ax, _ in frames:
        origin = centre + 0.5 * p * u_ax - (rows / 2 - 0.5) * p * v_ax
        views.append(
            View(tuple(src), tuple(origin), tuple(u_ax), tuple(v_ax), (p, p), (rows, cols))
        )
    return views
