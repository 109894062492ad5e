"""The phantom folder on disk: PLY surfaces, the NRRD label volume and ``phantom.json``.

A phantom folder holds

``phantom.json``
    format name and version, units, the surfaces in nesting order (file,
    material, parent), the optional label volume, the compressed state (for a
    compressed phantom) and provenance;
``<surface>.ply``
    one binary little-endian PLY per surface, vertices as float64 mm;
``labels.nrrd`` (optional)
    the label volume, uint8, gzip-encoded NRRD (opens in 3D Slicer / ParaView).

The data types live in :mod:`phantomgen.core.phantom`; this module reads and
writes them (and validates on read with :mod:`phantomgen.core.meshcheck`, which
is why the two are apart: no import cycle).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import atomic_write_bytes, atomic_write_json
from phantomgen.core.phantom import (
    FORMAT_NAME,
    FORMAT_VERSION,
    SEED_LABELS,
    CompressionState,
    LabelVolume,
    PhantomFormatError,
    Surface,
    SurfacePhantom,
)
from phantomgen.core.version import __version__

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
        "compression": None if phantom.compression is None else phantom.compression.to_dict(),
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
        state = doc.get("compression")
        state = None if state is None else CompressionState.from_dict(state)
        phantom = SurfacePhantom(tuple(surfaces), label_volume, doc.get("provenance", {}), state)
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
