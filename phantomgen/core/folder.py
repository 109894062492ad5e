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
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import atomic_folder, json_dumps
from phantomgen.core.phantom import (
    FORMAT_NAME,
    FORMAT_VERSION,
    SEED_LABELS,
    CompressionState,
    LabelVolume,
    PhantomFormatError,
    Surface,
    SurfacePhantom,
    label_values,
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
    if path.is_dir():
        raise PhantomFormatError(f"{path}: is a folder, not a mesh file")
    if not path.is_file():
        raise PhantomFormatError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise PhantomFormatError(
            f"{path}: cannot read a {path.suffix or 'suffix-less'} mesh ({type(exc).__name__}: "
            f"{exc}); is the file complete and in the format its suffix says?"
        ) from exc
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        raise PhantomFormatError(
            f"{path}: no triangles read (an empty, truncated or non-mesh file?)"
        )
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise PhantomFormatError(
            f"{path}: expected (n, 3) vertices and (m, 3) triangles, got {v.shape} and {f.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if bad.size:
        raise PhantomFormatError(
            f"{path}: {bad.size} vertices are NaN or infinite (first: vertex {bad[0]})"
        )
    out_of_range = np.flatnonzero(((f < 0) | (f >= len(v))).any(axis=1))
    if out_of_range.size:
        k = out_of_range[0]
        raise PhantomFormatError(
            f"{path}: face {k} refers to vertex {f[k].tolist()} but the mesh has {len(v)} vertices"
        )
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


def phantom_files(phantom: SurfacePhantom) -> dict[str, bytes]:
    """The files of a phantom folder, name -> contents, ``phantom.json`` last.

    Pure: the same phantom gives the same bytes.
    """
    files: dict[str, bytes] = {}
    entries = []
    for s in phantom.surfaces:
        fname = f"{s.name}.ply"
        files[fname] = ply_bytes(s.vertices, s.faces, f"phantomgen {s.name}")
        entries.append({"name": s.name, "file": fname, "material": s.material, "parent": s.parent})
    label_entry = None
    if phantom.label_volume is not None:
        lv = phantom.label_volume
        files["labels.nrrd"] = nrrd_bytes(lv)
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
    files["phantom.json"] = json_dumps(doc).encode("utf-8")
    return files


def write_phantom(
    phantom: SurfacePhantom,
    folder: str | Path,
    extra: Mapping[str, bytes | dict] | None = None,
) -> Path:
    """Write a phantom folder atomically: built in a temporary sibling, then renamed.

    An interrupted or failed write leaves the old folder (or none), never a mix of old
    and new files. An existing ``folder`` is replaced as a whole, so it must be empty or
    phantomgen output (:func:`~phantomgen.core.atomic.check_output_folder`).

    Parameters
    ----------
    phantom : SurfacePhantom
    folder : path
    extra : mapping name -> bytes or JSON document, optional
        More files of the same folder (a stage record, a digest), written with it.

    Returns
    -------
    Path
        The path of ``phantom.json``.
    """
    folder = Path(folder)
    with atomic_folder(folder) as tmp:
        write_files(tmp, {**phantom_files(phantom), **(extra or {})})
    return folder / "phantom.json"


def write_files(folder: Path, files: Mapping[str, bytes | dict]) -> None:
    """Write ``files`` (name -> bytes or a JSON document) into an existing folder, in order."""
    for name, content in files.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        data = content if isinstance(content, bytes) else json_dumps(content).encode("utf-8")
        path.write_bytes(data)


def read_phantom(
    path: str | Path, validate: bool = True, require_surfaces: bool = True
) -> SurfacePhantom:
    """Read a phantom folder (or its ``phantom.json``).

    Parameters
    ----------
    path : str or Path
        The folder or the ``phantom.json`` inside it.
    validate : bool
        Check every surface (closed, manifold, outward, not self-intersecting)
        and the nesting (children inside parents).  A failure raises
        :class:`PhantomFormatError` naming the file, the surface and the problem.
    require_surfaces : bool
        A folder that lists no surface is an error unless this is False (a segmented
        subject may hold only its label volume).
    """
    path = Path(path)
    meta = path / "phantom.json" if path.is_dir() else path
    folder = meta.parent
    if not meta.is_file():
        raise PhantomFormatError(f"{meta}: not found (expected a phantom folder with phantom.json)")
    try:
        doc = json.loads(meta.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PhantomFormatError(f"{meta}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise PhantomFormatError(
            f"{meta}: must be a JSON object with 'format', 'surfaces', ...; got a "
            f"{type(doc).__name__}"
        )
    if doc.get("format") != FORMAT_NAME:
        raise PhantomFormatError(
            f"{meta}: 'format' is {doc.get('format')!r}, expected {FORMAT_NAME!r}"
        )
    version = doc.get("format_version", -1)
    if not isinstance(version, int) or isinstance(version, bool):
        raise PhantomFormatError(f"{meta}: 'format_version' must be an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise PhantomFormatError(
            f"{meta}: format_version {doc.get('format_version')} is newer than this phantomgen "
            f"understands ({FORMAT_VERSION}); upgrade phantomgen"
        )
    if doc.get("units", "mm") != "mm":
        raise PhantomFormatError(
            f"{meta}: units {doc.get('units')!r}; phantomgen phantoms are in mm"
        )
    listed = doc.get("surfaces", [])
    if not isinstance(listed, list):
        raise PhantomFormatError(
            f"{meta}: 'surfaces' must be a list of {{name, file, material, parent}} entries, "
            f"got {type(listed).__name__} {listed!r:.40}"
        )
    surfaces = []
    for k, e in enumerate(listed):
        if not isinstance(e, dict):
            raise PhantomFormatError(f"{meta}: surfaces[{k}] must be an object, got {e!r:.40}")
        try:
            name, fname, material = e["name"], e["file"], e["material"]
        except KeyError as exc:
            raise PhantomFormatError(f"{meta}: surfaces[{k}] lacks {exc}") from exc
        if not all(isinstance(x, str) and x for x in (name, fname, material)):
            raise PhantomFormatError(
                f"{meta}: surfaces[{k}] name, file and material must be non-empty strings"
            )
        mesh_path = (folder / fname).resolve()
        if folder.resolve() not in mesh_path.parents:
            raise PhantomFormatError(
                f"{meta}: surfaces[{k}] file {fname!r} is outside the phantom folder"
            )
        v, f = read_mesh(folder / fname)
        try:
            surfaces.append(Surface(name, v, f, material, e.get("parent")))
        except PhantomFormatError as exc:
            raise PhantomFormatError(f"{folder / fname}: {exc}") from exc
    label_volume = None
    le = doc.get("label_volume")
    if le:
        if not isinstance(le, dict) or not isinstance(le.get("file"), str):
            raise PhantomFormatError(
                f"{meta}: 'label_volume' must be an object with 'file', 'spacing_mm_zyx' and "
                "'origin_mm_zyx' (or null)"
            )
        label_volume = _read_labels(folder / le["file"], le)
    if not surfaces and require_surfaces:
        raise PhantomFormatError(f"{meta}: lists no surfaces")
    provenance = doc.get("provenance", {})
    if not isinstance(provenance, dict):
        raise PhantomFormatError(f"{meta}: 'provenance' must be an object")
    try:
        state = doc.get("compression")
        state = None if state is None else CompressionState.from_dict(state)
        phantom = SurfacePhantom(tuple(surfaces), label_volume, provenance, state)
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
    geometry = {}
    for key in ("spacing_mm_zyx", "origin_mm_zyx"):
        value = entry.get(key)
        try:
            value = tuple(float(x) for x in value)
        except (TypeError, ValueError):
            value = ()
        if len(value) != 3 or not np.all(np.isfinite(value)):
            raise PhantomFormatError(
                f"{path}: phantom.json's label_volume needs {key!r} as three numbers in mm "
                f"(z, y, x), got {entry.get(key)!r}"
            )
        geometry[key] = value
    if min(geometry["spacing_mm_zyx"]) <= 0:
        raise PhantomFormatError(
            f"{path}: label spacing {geometry['spacing_mm_zyx']} mm must be positive"
        )
    if not np.issubdtype(data.dtype, np.integer):
        raise PhantomFormatError(f"{path}: labels must be integers, got {data.dtype}")
    try:
        names = {int(k): str(v) for k, v in entry.get("labels", {}).items()}
    except (AttributeError, TypeError, ValueError) as exc:
        raise PhantomFormatError(
            f"{path}: label_volume 'labels' must map integer labels to names ({exc})"
        ) from exc
    names = names or dict(SEED_LABELS)
    unknown = [int(v) for v in label_values(data) if int(v) not in names]
    if unknown:
        raise PhantomFormatError(
            f"{path}: label values {unknown[:5]} are not in the label table "
            f"{dict(sorted(names.items()))}; fix the volume or the 'labels' entry of phantom.json"
        )
    try:
        return LabelVolume(
            np.ascontiguousarray(data.transpose(2, 1, 0)),
            geometry["spacing_mm_zyx"],
            geometry["origin_mm_zyx"],
            names,
        )
    except PhantomFormatError as exc:
        raise PhantomFormatError(f"{path}: {exc}") from exc
