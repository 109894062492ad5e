"""Core data: closed surfaces, label volumes and the surface phantom.

Everything here is plain data (frozen dataclasses over NumPy arrays) plus the
on-disk format.  A phantom folder holds

``phantom.json``
    format name and version, units, the surfaces in nesting order (file,
    material, parent), the optional label volume and provenance;
``<surface>.ply``
    one binary little-endian PLY per surface, vertices as float64 mm;
``labels.nrrd`` (optional)
    the label volume, uint8, gzip-encoded NRRD (opens in 3D Slicer / ParaView).

Phantom frame (right-handed, mm): chest wall in the plane x = 0, nipple
towards +x, y medial -> lateral, z inferior -> superior.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import atomic_write_bytes, atomic_write_json
from phantomgen.core.errors import PhantomgenError
from phantomgen.core.version import __version__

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


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a closed triangle mesh, mm³.

    Positive for outward-oriented faces; garbage if the mesh is not closed.
    Computed relative to the centroid to limit cancellation.
    """
    v = np.asarray(vertices, dtype=np.float64)
    v = v - v.mean(axis=0)
    a, b, c = (v[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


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
    """

    surfaces: tuple[Surface, ...]
    label_volume: LabelVolume | None = None
    provenance: dict = field(default_factory=dict)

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


# --------------------------------------------------------------------------- PLY


def ply_bytes(vertices: np.ndarray, faces: np.ndarray, comment: str = "") -> bytes:
    """Binary little-endian PLY with float64 vertices and int32 faces (deterministic)."""
    v = np.ascontiguousarray(vertices, dtype="<f8")
    f = np.asarray(faces)
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header.append(f"comment {comment}")
    header += [
        f"element vertex {len(v)}",
        "property double x",
        "property double y",
        "property double z",
        f"element face {len(f)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    return ("\n".join(header) + "\n").encode("ascii") + v.tobytes() + rec.tobytes()


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read any triangle mesh trimesh understands (PLY, STL, OBJ, OFF ...) without repair.

    Returns
    -------
    vertices : (n, 3) float64 ndarray
    faces : (m, 3) int64 ndarray
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise PhantomFormatError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise PhantomFormatError(f"{path}: cannot read mesh ({exc})") from exc
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        raise PhantomFormatError(f"{path}: mesh has no triangles")
    return v, f


def nrrd_bytes(volume: LabelVolume) -> bytes:
    """The label volume as an attached-header, gzip-encoded NRRD (deterministic bytes).

    NRRD axes run fastest first, so the axes are (x, y, z) with the array's C order
    (z, y, x) as data order.  pynrrd's writer stamps the current time into the
    header, hence this small writer; files read back with pynrrd, 3D Slicer, ITK.
    The phantom frame is written as the NRRD/ITK "left-posterior-superior" space with
    identity directions, as :func:`phantomgen.subject.ctvolume.write_ct` writes a simulated CT, so
    the labels and the CT overlay in any viewer.
    """
    import gzip

    dz, dy, dx = volume.spacing_mm
    z0, y0, x0 = volume.origin_mm
    nz, ny, nx = volume.labels.shape
    header = (
        "NRRD0004\n"
        "# phantomgen label volume\n"
        "type: uint8\n"
        "dimension: 3\n"
        "space: left-posterior-superior\n"
        f"sizes: {nx} {ny} {nz}\n"
        f"space directions: ({dx!r},0,0) (0,{dy!r},0) (0,0,{dz!r})\n"
        "kinds: domain domain domain\n"
        "encoding: gzip\n"
        f"space origin: ({x0!r},{y0!r},{z0!r})\n"
        "\n"
    )
    data = gzip.compress(np.ascontiguousarray(volume.labels).tobytes(), 6, mtime=0)
    return header.encode("ascii") + data


# --------------------------------------------------------------------------- folder I/O


def write_phantom(phantom: SurfacePhantom, folder: str | Path) -> Path:
    """Write a phantom folder; each file is written atomically, ``phantom.json`` last.

    Returns the path of ``phantom.json``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for s in phantom.surfaces:
        fname = f"{s.name}.ply"
        atomic_write_bytes(folder / fname, ply_bytes(s.vertices, s.faces, f"phantomgen {s.name}"))
        entries.append({"name": s.name, "file": fname, "material": s.material, "parent": s.parent})
    label_entry = None
    if phantom.label_volume is not None:
        lv = phantom.label_volume
        atomic_write_bytes(folder / "labels.nrrd", nrrd_bytes(lv))
        label_entry = {
            "file": "labels.nrrd",
            "labels": {str(k): v for k, v in sorted(lv.label_names.items())},
            "spacing_mm_zyx": list(lv.spacing_mm),
            "origin_mm_zyx": list(lv.origin_mm),
        }
    doc = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "units": "mm",
        "frame": "chest wall at x=0, nipple +x, y medial->lateral, z inferior->superior",
        "software": {"phantomgen": __version__},
        "surfaces": entries,
        "label_volume": label_entry,
        "provenance": phantom.provenance,
    }
    atomic_write_json(folder / "phantom.json", doc)
    return folder / "phantom.json"


def read_phantom(path: str | Path, validate: bool = True) -> SurfacePhantom:
    """Read a phantom folder (or its ``phantom.json``).

    Parameters
    ----------
    path : str or Path
        The folder or the ``phantom.json`` inside it.
    validate : bool
        Check every surface (closed, manifold, outward, not self-intersecting)
        and the nesting (children inside parents).  A failure raises
        :class:`PhantomFormatError` naming the file, the surface and the problem.
    """
    path = Path(path)
    meta = path / "phantom.json" if path.is_dir() else path
    folder = meta.parent
    if not meta.is_file():
        raise PhantomFormatError(f"{meta}: not found (expected a phantom folder with phantom.json)")
    try:
        doc = json.loads(meta.read_text())
    except json.JSONDecodeError as exc:
        raise PhantomFormatError(f"{meta}: not valid JSON ({exc})") from exc
    if doc.get("format") != FORMAT_NAME:
        raise PhantomFormatError(
            f"{meta}: 'format' is {doc.get('format')!r}, expected {FORMAT_NAME!r}"
        )
    if int(doc.get("format_version", -1)) > FORMAT_VERSION:
        raise PhantomFormatError(
            f"{meta}: format_version {doc.get('format_version')} is newer than this phantomgen "
            f"understands ({FORMAT_VERSION}); upgrade phantomgen"
        )
    if doc.get("units", "mm") != "mm":
        raise PhantomFormatError(
            f"{meta}: units {doc.get('units')!r}; phantomgen phantoms are in mm"
        )
    surfaces = []
    for k, e in enumerate(doc.get("surfaces", [])):
        try:
            name, fname, material = e["name"], e["file"], e["material"]
        except (KeyError, TypeError) as exc:
            raise PhantomFormatError(f"{meta}: surfaces[{k}] lacks {exc}") from exc
        v, f = read_mesh(folder / fname)
        try:
            surfaces.append(Surface(name, v, f, material, e.get("parent")))
        except PhantomFormatError as exc:
            raise PhantomFormatError(f"{folder / fname}: {exc}") from exc
    if not surfaces:
        raise PhantomFormatError(f"{meta}: lists no surfaces")
    label_volume = None
    le = doc.get("label_volume")
    if le:
        label_volume = _read_labels(folder / le["file"], le)
    try:
        phantom = SurfacePhantom(tuple(surfaces), label_volume, doc.get("provenance", {}))
    except PhantomFormatError as exc:
        raise PhantomFormatError(f"{meta}: {exc}") from exc
    if validate:
        from phantomgen.core.meshcheck import validate_phantom

        validate_phantom(phantom, source=folder)
    return phantom


def _read_labels(path: Path, entry: dict) -> LabelVolume:
    import nrrd

    if not path.is_file():
        raise PhantomFormatError(f"{path}: label volume listed in phantom.json but missing")
    try:
        data, header = nrrd.read(str(path), index_order="F")
    except Exception as exc:
        raise PhantomFormatError(f"{path}: cannot read label volume ({exc})") from exc
    if data.ndim != 3:
        raise PhantomFormatError(f"{path}: label volume must be 3D, got {data.ndim}D")
    names = {int(k): v for k, v in entry.get("labels", {}).items()} or dict(SEED_LABELS)
    return LabelVolume(
        np.ascontiguousarray(data.transpose(2, 1, 0)),
        tuple(entry["spacing_mm_zyx"]),
        tuple(entry["origin_mm_zyx"]),
        names,
    )
