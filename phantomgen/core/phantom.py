"""Core data: closed surfaces, label volumes, the compressed state and the surface phantom.

Everything here is plain data (frozen dataclasses over NumPy arrays); the folder on
disk (``phantom.json`` + one PLY per surface) is read and written by
:mod:`phantomgen.core.folder`.

Phantom frame (right-handed, mm): chest wall in the plane x = 0, nipple
towards +x, y medial -> lateral, z inferior -> superior.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.mesh import mesh_volume

FORMAT_NAME = "phantomgen-phantom"
FORMAT_VERSION = 1

#: Seed classes (Li et al. 2009): label value -> tissue name.
SEED_LABELS: dict[int, str] = {
    0: "air",
    1: "skin",
    2: "adipose",
    3: "fgt25",
    4: "fgt75",
    5: "fgt100",
}

#: Glandular weight of each label (label value -> fraction of glandular tissue).
GLANDULAR_WEIGHTS: dict[int, float] = {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.25, 4: 0.75, 5: 1.0}


def glandular_fraction(labels: np.ndarray) -> float:
    """Volumetric glandular fraction of a label volume (weights :data:`GLANDULAR_WEIGHTS`).

    Parameters
    ----------
    labels : (nz, ny, nx) uint8

    Returns
    -------
    float
        Sum of glandular weights over the breast voxels (labels >= 1) / their count.
    """
    counts = np.bincount(np.asarray(labels).reshape(-1), minlength=6)
    weights = np.array([GLANDULAR_WEIGHTS.get(k, 0.0) for k in range(len(counts))])
    n_breast = counts[1:].sum()
    return float((counts * weights).sum() / n_breast) if n_breast else 0.0


class PhantomFormatError(PhantomgenError):
    """A phantom folder, surface file or label volume is malformed."""


@dataclass(frozen=True)
class Surface:
    """A closed, outward-oriented, manifold triangle mesh bounding one tissue.

    Parameters
    ----------
    name : str
        Unique name within a phantom (also the PLY file stem).
    vertices : (n, 3) float64 ndarray
        Vertex positions in mm, phantom frame.
    faces : (m, 3) int64 ndarray
        Vertex indices, counter-clockwise seen from outside.
    material : str
        Tissue inside the surface (e.g. ``"adipose"``).
    parent : str or None
        Name of the surface this one lies inside; ``None`` means air.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    material: str
    parent: str | None = None

    def __post_init__(self):
        v = np.array(self.vertices, dtype=np.float64, copy=True)
        f = np.array(self.faces, dtype=np.int64, copy=True)
        if v.ndim != 2 or v.shape[1] != 3:
            raise PhantomFormatError(
                f"surface {self.name!r}: vertices must be (n, 3), got {v.shape}"
            )
        if f.ndim != 2 or f.shape[1] != 3:
            raise PhantomFormatError(f"surface {self.name!r}: faces must be (m, 3), got {f.shape}")
        if not np.all(np.isfinite(v)):
            raise PhantomFormatError(f"surface {self.name!r}: vertices contain NaN or inf")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise PhantomFormatError(f"surface {self.name!r}: face index out of range")
        v.flags.writeable = False
        f.flags.writeable = False
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    def with_vertices(self, vertices: np.ndarray) -> Surface:
        """Return a copy with new vertex positions (same topology)."""
        return Surface(self.name, vertices, self.faces, self.material, self.parent)

    @property
    def volume_mm3(self) -> float:
        """Enclosed volume in mm³ (divergence theorem; positive when outward)."""
        return mesh_volume(self.vertices, self.faces)


def label_values(labels: np.ndarray) -> np.ndarray:
    """The distinct values of an integer label array, ascending.

    A histogram for uint8 (a large volume in a fraction of a second), a sort otherwise.
    """
    labels = np.asarray(labels)
    if labels.dtype == np.uint8:
        return np.flatnonzero(np.bincount(labels.ravel(), minlength=256))
    return np.unique(labels)


@dataclass(frozen=True)
class LabelVolume:
    """A voxel label volume (the segmentation or synthetic truth).

    Parameters
    ----------
    labels : (nz, ny, nx) uint8 ndarray
        Tissue class per voxel, see ``label_names``.
    spacing_mm : (3,) float
        Voxel size in mm, in array-axis order (dz, dy, dx).
    origin_mm : (3,) float
        Position of the centre of voxel [0, 0, 0] in mm, array-axis order
        (z0, y0, x0).
    label_names : dict[int, str]
        Label value -> tissue name (default: the seed's classes).
    """

    labels: np.ndarray
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    label_names: dict[int, str] = field(default_factory=lambda: dict(SEED_LABELS))

    def __post_init__(self):
        lab = np.array(self.labels, dtype=np.uint8, copy=True)
        if lab.ndim != 3:
            raise PhantomFormatError(f"label volume must be 3D (z, y, x), got shape {lab.shape}")
        sp = tuple(float(s) for s in self.spacing_mm)
        if len(sp) != 3 or not all(np.isfinite(sp)) or min(sp) <= 0:
            raise PhantomFormatError(f"label volume spacing must be 3 positive mm values, got {sp}")
        org = tuple(float(o) for o in self.origin_mm)
        lab.flags.writeable = False
        object.__setattr__(self, "labels", lab)
        object.__setattr__(self, "spacing_mm", sp)
        object.__setattr__(self, "origin_mm", org)
        object.__setattr__(
            self, "label_names", {int(k): str(v) for k, v in self.label_names.items()}
        )

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.spacing_mm))

    def volume_mm3(self, label: int) -> float:
        """Volume of one class in mm³."""
        return float(np.count_nonzero(self.labels == label)) * self.voxel_volume_mm3


VIEWS = ("CC", "MLO")
MODELS = ("fe", "simple")


@dataclass(frozen=True)
class CompressionState:
    """How a compressed phantom sits between its paddles; imaging reads only this.

    The support plate is the plane ``{x : axis · x = support_mm}``, the paddle the plane
    ``{x : axis · x = support_mm + thickness_mm}``; the breast lies between them.

    Parameters
    ----------
    model : {"fe", "simple"}
        The compression model that produced the surfaces.
    view : {"CC", "MLO"}
        The mammographic view (the DICOM ViewPosition).
    axis : (3,) float
        Unit paddle normal in the phantom frame, pointing from the support to the paddle
        (CC: +z; MLO: +z rotated about the nipple axis x by ``angle_deg``).
    support_mm : float
        Offset of the support plate along ``axis``, mm.
    thickness_mm : float
        Plate separation (the compressed breast thickness), mm.
    angle_deg : float
        Paddle rotation about x (0 for CC; the MLO angle, e.g. 45).
    force_n : float or None
        Paddle force, N (``None`` when the model has none: the simple model).
    contact_area_mm2 : float or None
        Breast–paddle contact area, mm² (``None`` when the model has none).
    """

    model: str
    view: str
    axis: tuple[float, float, float]
    support_mm: float
    thickness_mm: float
    angle_deg: float = 0.0
    force_n: float | None = None
    contact_area_mm2: float | None = None

    def __post_init__(self):
        if self.model not in MODELS:
            raise PhantomFormatError(
                f"compression model must be one of {MODELS}, got {self.model!r}"
            )
        view = str(self.view).upper()
        if view not in VIEWS:
            raise PhantomFormatError(f"compression view must be one of {VIEWS}, got {self.view!r}")
        try:
            axis = np.asarray(self.axis, dtype=np.float64).reshape(3)
        except (TypeError, ValueError) as exc:
            raise PhantomFormatError(
                f"compression axis must be 3 numbers, got {self.axis!r}"
            ) from exc
        norm = float(np.linalg.norm(axis))
        if not np.isfinite(norm) or abs(norm - 1.0) > 1e-6:
            raise PhantomFormatError(f"compression axis must be a unit vector, got {self.axis!r}")
        for name in ("support_mm", "thickness_mm", "angle_deg"):
            if not math.isfinite(float(getattr(self, name))):
                raise PhantomFormatError(f"compression {name} must be finite")
        if float(self.thickness_mm) <= 0:
            raise PhantomFormatError(
                f"compression thickness_mm must be positive, got {self.thickness_mm!r}"
            )
        for name in ("force_n", "contact_area_mm2"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(float(v)) and float(v) >= 0):
                raise PhantomFormatError(
                    f"compression {name} must be a non-negative number or null"
                )
        object.__setattr__(self, "view", view)
        object.__setattr__(self, "axis", tuple(float(a) for a in axis))
        for name in ("support_mm", "thickness_mm", "angle_deg"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("force_n", "contact_area_mm2"):
            v = getattr(self, name)
            object.__setattr__(self, name, None if v is None else float(v))

    @property
    def paddle_mm(self) -> float:
        """Offset of the paddle along ``axis``, mm."""
        return self.support_mm + self.thickness_mm

    def to_dict(self) -> dict:
        """JSON-ready dict (the ``compression`` entry of ``phantom.json``)."""
        return {**asdict(self), "axis": list(self.axis)}

    @classmethod
    def from_dict(cls, doc) -> CompressionState:
        """Inverse of :meth:`to_dict`; a malformed entry raises :class:`PhantomFormatError`."""
        if not isinstance(doc, dict):
            raise PhantomFormatError(f"'compression' must be an object, got {type(doc).__name__}")
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(doc) - known
        if unknown:
            raise PhantomFormatError(f"'compression' has unknown keys {sorted(unknown)}")
        try:
            return cls(**doc)
        except TypeError as exc:
            raise PhantomFormatError(f"'compression' entry: {exc}") from exc


@dataclass(frozen=True)
class SurfacePhantom:
    """Surfaces in nesting order (parents before children) plus provenance.

    Parameters
    ----------
    surfaces : tuple of Surface
        The outermost surface first; every ``parent`` names an earlier surface.
    label_volume : LabelVolume or None
        The voxel truth the surfaces came from, when there is one.
    provenance : dict
        JSON-serialisable record of how the phantom was made (seeds,
        parameters, software version).
    compression : CompressionState or None
        The paddles it is compressed between; ``None`` for an uncompressed phantom.
    """

    surfaces: tuple[Surface, ...]
    label_volume: LabelVolume | None = None
    provenance: dict = field(default_factory=dict)
    compression: CompressionState | None = None

    def __post_init__(self):
        object.__setattr__(self, "surfaces", tuple(self.surfaces))
        seen: set[str] = set()
        for s in self.surfaces:
            if s.name in seen:
                raise PhantomFormatError(f"duplicate surface name {s.name!r}")
            if s.parent is not None and s.parent not in seen:
                raise PhantomFormatError(
                    f"surface {s.name!r}: parent {s.parent!r} must be listed before it"
                )
            seen.add(s.name)

    def surface(self, name: str) -> Surface:
        for s in self.surfaces:
            if s.name == name:
                return s
        raise KeyError(f"no surface named {name!r}; have {[s.name for s in self.surfaces]}")

    @property
    def outer(self) -> Surface:
        """The outermost surface (the skin's outer boundary)."""
        return self.surfaces[0]

    def parent_material(self, s: Surface) -> str:
        return "air" if s.parent is None else self.surface(s.parent).material
