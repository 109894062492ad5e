"""Breast CT volumes: the CTVolume record and reading / writing it (SimpleITK).

A :class:`CTVolume` is a scalar 3D image of CT numbers with its geometry.  It is
read from a single file (NRRD ``.nrrd``/``.nhdr``, NIfTI ``.nii``/``.nii.gz``,
MetaImage ``.mha``/``.mhd``) or from a folder holding one DICOM series, and
written to ``.nrrd``, ``.nii``, ``.nii.gz`` or ``.mha`` (single files, written
atomically; the same volume gives the same bytes: SimpleITK stamps no times in
these formats and gzips with mtime 0).

Array order.  ``values`` is NumPy C order ``(z, y, x)`` -- the order of
``SimpleITK.GetArrayFromImage`` and of :class:`phantomgen.core.phantom.LabelVolume`
-- and every per-axis quantity is in the same order: ``spacing_mm`` is
``(dz, dy, dx)`` and ``origin_mm`` is ``(z0, y0, x0)``.  SimpleITK reports
them fastest axis first, ``GetSpacing() == (dx, dy, dz)`` and
``GetOrigin() == (x0, y0, z0)``, so both are reversed here.  ITK's direction
matrix ``D`` (``GetDirection()``, row-major; column ``c`` is the world
direction of index axis ``c``) becomes ``direction = D[::-1, ::-1]``: row ``r``
and column ``c`` both in (z, y, x) order, so that the centre of voxel
``idx = (k, j, i)`` lies at

    p_zyx = origin_mm + direction @ (spacing_mm * idx)          (mm)

in the file's world frame, itself given in (z, y, x) order.  That world frame is
ITK's patient frame (LPS: +x left, +y posterior, +z superior); NRRD files declared
in RAS are converted to it by ITK on reading.  Simulated volumes
(:mod:`phantomgen.subject.ctsim`) use the phantom frame as their world frame with an
identity direction.

Slice axis.  ``metadata["slice_axis"]`` names the array axis along which the
scanner's reconstructed slices are stacked: 0 for a volume read from DICOM or a
file (ITK's z), 2 for a simulated volume in the phantom frame (coronal slices,
constant x).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import _json_default, _umask
from phantomgen.core.errors import PhantomgenError
from phantomgen.core.version import __version__

__all__ = [
    "CTFormatError",
    "CTVolume",
    "READ_SUFFIXES",
    "WRITE_SUFFIXES",
    "read_ct",
    "write_ct",
]

#: File suffixes :func:`read_ct` reads (a folder is read as a DICOM series).
READ_SUFFIXES: tuple[str, ...] = (".nrrd", ".nhdr", ".nii", ".nii.gz", ".mha", ".mhd")
#: File suffixes :func:`write_ct` writes (single-file formats only, so writes are atomic).
WRITE_SUFFIXES: tuple[str, ...] = (".nrrd", ".nii", ".nii.gz", ".mha")

#: Metadata key under which :func:`write_ct` stores ``CTVolume.metadata`` as JSON
#: (kept by NRRD and MetaImage; NIfTI has no room for it).
METADATA_KEY = "phantomgen"

#: Relative tolerance on DICOM slice gaps (fraction of the median gap).
SLICE_GAP_RTOL = 0.01


class CTFormatError(PhantomgenError):
    """A CT file or DICOM folder is missing, malformed or not a single 3D volume."""


@dataclass(frozen=True)
class CTVolume:
    """A 3D breast CT volume.

    Parameters
    ----------
    values : (nz, ny, nx) float32 ndarray
        CT numbers per voxel (the scanner's units; simulated volumes use the seed's
        scale, adipose ~9858).  Stored read-only; must be finite.
    spacing_mm : (3,) float
        Voxel size in mm, (dz, dy, dx).
    origin_mm : (3,) float
        World position of the centre of voxel [0, 0, 0] in mm, (z0, y0, x0).
    direction : (3, 3) float64
        Direction cosines in (z, y, x) order (module docstring); identity by default.
    metadata : dict
        Free-form JSON-serialisable record (source file, DICOM tags, simulation
        parameters, ``slice_axis``).
    """

    values: np.ndarray
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        v = np.array(self.values, dtype=np.float32, copy=True)
        if v.ndim != 3:
            raise CTFormatError(f"CT volume must be 3D (z, y, x), got shape {v.shape}")
        bad = int(v.size - np.count_nonzero(np.isfinite(v)))
        if bad:
            raise CTFormatError(f"CT volume has {bad} non-finite voxel(s) (NaN or inf)")
        sp = tuple(float(s) for s in self.spacing_mm)
        if len(sp) != 3 or not all(math.isfinite(s) and s > 0 for s in sp):
            raise CTFormatError(f"CT spacing must be 3 positive mm values, got {sp}")
        org = tuple(float(o) for o in self.origin_mm)
        if len(org) != 3 or not all(math.isfinite(o) for o in org):
            raise CTFormatError(f"CT origin must be 3 finite mm values, got {org}")
        d = np.array(self.direction, dtype=np.float64, copy=True)
        if d.shape != (3, 3) or not np.allclose(d.T @ d, np.eye(3), atol=1e-5):
            raise CTFormatError(f"CT direction must be an orthonormal 3x3 matrix, got {d}")
        v.flags.writeable = False
        d.flags.writeable = False
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "spacing_mm", sp)
        object.__setattr__(self, "origin_mm", org)
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "metadata", dict(self.metadata))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.values.shape)

    def world_points(self, index_zyx) -> np.ndarray:
        """World positions (mm, (z, y, x) order) of voxel indices; (..., 3) -> (..., 3)."""
        idx = np.asarray(index_zyx, dtype=np.float64)
        return np.asarray(self.origin_mm) + (idx * np.asarray(self.spacing_mm)) @ self.direction.T


# --------------------------------------------------------------------------- SimpleITK bridge


def _sitk():
    import SimpleITK as sitk

    # ITK prints its own warnings to stderr (an empty DICOM folder, a missing tag); every
    # problem that matters is raised here as a CTFormatError in one line instead
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    return sitk


def volume_suffix(path: Path) -> str:
    """The format suffix of a volume file, lower case (``.nii.gz`` counts as one)."""
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def _from_image(image, source: Path, extra: dict) -> CTVolume:
    """CTVolume from a SimpleITK image, with the checks every reader shares."""
    sitk = _sitk()
    if image.GetDimension() != 3:
        size = image.GetSize()
        raise CTFormatError(
            f"{source}: image is {image.GetDimension()}D with size {size}; a CT volume must be "
            f"3D (for a DICOM series, pass the folder holding all its slices)"
        )
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise CTFormatError(
            f"{source}: image has {image.GetNumberOfComponentsPerPixel()} components per "
            f"voxel; a CT volume must be scalar"
        )
    arr = sitk.GetArrayFromImage(image)
    if np.iscomplexobj(arr):
        raise CTFormatError(f"{source}: complex voxel values; a CT volume must be real")
    values = arr.astype(np.float32, copy=False)
    bad = int(values.size - np.count_nonzero(np.isfinite(values)))
    if bad:
        raise CTFormatError(
            f"{source}: {bad} of {values.size} voxels are NaN or infinite; replace them "
            f"(e.g. by the air value) before reading, phantomgen will not guess"
        )
    d = np.array(image.GetDirection(), dtype=np.float64).reshape(3, 3)[::-1, ::-1]
    meta = {"source": str(source), "slice_axis": 0, "source_dtype": str(arr.dtype)}
    if image.HasMetaDataKey(METADATA_KEY):
        try:
            stored = json.loads(image.GetMetaData(METADATA_KEY))
        except json.JSONDecodeError:
            stored = {"unparsed": image.GetMetaData(METADATA_KEY)}
        if isinstance(stored, dict):
            meta.update(stored)
        meta["source"] = str(source)
    meta.update(extra)
    return CTVolume(
        values,
        tuple(image.GetSpacing())[::-1],
        tuple(image.GetOrigin())[::-1],
        d,
        meta,
    )


def _to_image(volume: CTVolume):
    sitk = _sitk()
    image = sitk.GetImageFromArray(np.ascontiguousarray(volume.values, dtype=np.float32))
    image.SetSpacing(tuple(float(s) for s in volume.spacing_mm[::-1]))
    image.SetOrigin(tuple(float(o) for o in volume.origin_mm[::-1]))
    image.SetDirection(tuple(float(c) for c in volume.direction[::-1, ::-1].reshape(-1)))
    return image


# --------------------------------------------------------------------------- reading


def read_ct(path: str | Path, *, series_id: str | None = None) -> CTVolume:
    """Read a breast CT volume from a file or a DICOM series folder.

    Parameters
    ----------
    path : str or Path
        A ``.nrrd``/``.nhdr``/``.nii``/``.nii.gz``/``.mha``/``.mhd`` file, a folder
        holding one DICOM series, or one file of a DICOM series (its series is read
        from the file's folder).
    series_id : str, optional
        The SeriesInstanceUID to read when the folder holds several series.

    Returns
    -------
    CTVolume
        ``values`` float32 (z, y, x) as stored (DICOM rescale slope / intercept applied),
        spacing, origin and direction kept (module docstring for the axis order).

    Raises
    ------
    CTFormatError
        Missing path; unknown suffix; no DICOM series, several series and no
        ``series_id``, slices of different orientation or size, missing positions,
        non-uniform slice spacing (the gap is named); an image that is not 3D or
        not scalar; NaN or infinite voxels (the count is named).
    """
    path = Path(path)
    if not path.exists():
        raise CTFormatError(
            f"{path}: not found; give a CT file ({', '.join(READ_SUFFIXES)}) or a folder "
            f"holding one DICOM series"
        )
    if path.is_dir():
        return _read_dicom_series(path, series_id)
    suffix = volume_suffix(path)
    if suffix in READ_SUFFIXES:
        sitk = _sitk()
        try:
            image = sitk.ReadImage(str(path))
        except RuntimeError as exc:
            raise CTFormatError(f"{path}: cannot read as {suffix} ({_first_line(exc)})") from exc
        return _from_image(image, path, {"format": suffix.lstrip(".")})
    if _is_dicom_file(path):
        sid = series_id or _dicom_tag(path, "0020|000e")
        return _read_dicom_series(path.parent, sid)
    raise CTFormatError(
        f"{path}: unknown CT file type {suffix or '(no suffix)'!r}; readable are "
        f"{', '.join(READ_SUFFIXES)}, a DICOM file or a DICOM series folder"
    )


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    # ITK messages start with file/line noise; the description is usually last
    return lines[-1] if lines else type(exc).__name__


def _is_dicom_file(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def _dicom_reader(path: Path):
    sitk = _sitk()
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    reader.LoadPrivateTagsOff()
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        raise CTFormatError(f"{path}: cannot read DICOM header ({_first_line(exc)})") from exc
    return reader


def _dicom_tag(path: Path, tag: str) -> str | None:
    reader = _dicom_reader(path)
    return reader.GetMetaData(tag).strip() if reader.HasMetaDataKey(tag) else None


def _floats(text: str | None) -> np.ndarray | None:
    if text is None:
        return None
    try:
        return np.array([float(t) for t in text.replace(",", "\\").split("\\") if t.strip()])
    except ValueError:
        return None


def _read_dicom_series(folder: Path, series_id: str | None) -> CTVolume:
    sitk = _sitk()
    ids = list(sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder)))
    if not ids:
        raise CTFormatError(
            f"{folder}: no DICOM series found (no readable DICOM files in the folder; "
            f"for a NRRD/NIfTI/MHA volume pass the file itself)"
        )
    if series_id is None:
        if len(ids) > 1:
            counts = [
                len(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), s)) for s in ids
            ]
            listing = "; ".join(f"{s} ({n} files)" for s, n in zip(ids, counts, strict=True))
            raise CTFormatError(
                f"{folder}: holds {len(ids)} DICOM series: {listing}. Pick one with "
                f"read_ct(folder, series_id=...) (CLI: --series-id), or move each series "
                f"into its own folder"
            )
        series_id = ids[0]
    elif series_id not in ids:
        raise CTFormatError(
            f"{folder}: no DICOM series {series_id!r}; the folder holds {', '.join(ids)}"
        )
    files = list(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), series_id))
    if len(files) < 2:
        raise CTFormatError(
            f"{folder}: DICOM series {series_id} has {len(files)} slice(s); a CT volume "
            f"needs at least 2"
        )
    positions, orientations, sizes = [], [], []
    for f in files:
        reader = _dicom_reader(Path(f))
        ipp = (
            _floats(reader.GetMetaData("0020|0032")) if reader.HasMetaDataKey("0020|0032") else None
        )
        iop = (
            _floats(reader.GetMetaData("0020|0037")) if reader.HasMetaDataKey("0020|0037") else None
        )
        if ipp is None or len(ipp) != 3 or iop is None or len(iop) != 6:
            raise CTFormatError(
                f"{f}: lacks a valid ImagePositionPatient (0020,0032) or "
                f"ImageOrientationPatient (0020,0037); slice geometry cannot be checked"
            )
        positions.append(ipp)
        orientations.append(iop)
        sizes.append(tuple(reader.GetSize()[:2]))
    orientations = np.array(orientations)
    odd = np.flatnonzero(np.abs(orientations - orientations[0]).max(axis=1) > 1e-4)
    if len(odd):
        raise CTFormatError(
            f"{folder}: series {series_id} mixes slice orientations ({files[odd[0]]} differs "
            f"from {files[0]}); this is not one volume -- separate the stacks"
        )
    odd = [k for k, s in enumerate(sizes) if s != sizes[0]]
    if odd:
        raise CTFormatError(
            f"{folder}: series {series_id} mixes slice sizes ({files[odd[0]]} is {sizes[odd[0]]}, "
            f"{files[0]} is {sizes[0]}); this is not one volume -- separate the stacks"
        )
    normal = np.cross(orientations[0][:3], orientations[0][3:])
    s = np.array(positions) @ normal
    order = np.argsort(s, kind="stable")
    s = s[order]
    gaps = np.diff(s)
    med = float(np.median(gaps))
    if not med > 0:
        raise CTFormatError(
            f"{folder}: series {series_id} has slices at repeated positions (median gap "
            f"{med:g} mm); duplicates or several acquisitions in one series"
        )
    bad = np.flatnonzero(np.abs(gaps - med) > SLICE_GAP_RTOL * med)
    if len(bad):
        k = int(bad[0])
        raise CTFormatError(
            f"{folder}: series {series_id} has non-uniform slice spacing: gap {gaps[k]:.4g} mm "
            f"between {Path(files[order[k]]).name} and {Path(files[order[k + 1]]).name} "
            f"(slice positions {s[k]:.4g} and {s[k + 1]:.4g} mm) against a median of "
            f"{med:.4g} mm ({len(bad)} irregular gap(s): missing or extra slices); "
            f"phantomgen does not interpolate -- resample the series first"
        )
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([files[k] for k in order])
    try:
        image = reader.Execute()
    except RuntimeError as exc:
        raise CTFormatError(f"{folder}: cannot read DICOM series ({_first_line(exc)})") from exc
    # ITK's z spacing for a series is the distance of the first two slices; make it the median.
    sp = list(image.GetSpacing())
    sp[2] = med
    image.SetSpacing(sp)
    first = _dicom_reader(Path(files[order[0]]))
    tags = {
        "modality": "0008|0060",
        "series_description": "0008|103e",
        "manufacturer": "0008|0070",
        "kvp": "0018|0060",
        "slice_thickness_mm": "0018|0050",
    }
    extra = {"format": "dicom", "series_id": series_id, "n_files": len(files)}
    for name, tag in tags.items():
        if first.HasMetaDataKey(tag):
            extra[name] = first.GetMetaData(tag).strip()
    return _from_image(image, folder, extra)


# --------------------------------------------------------------------------- writing


def write_ct(volume: CTVolume, path: str | Path) -> Path:
    """Write a CT volume as ``.nrrd``, ``.nii``, ``.nii.gz`` or ``.mha`` (by suffix), atomically.

    Values are float32; NRRD and MHA are gzip-compressed and carry
    ``volume.metadata`` as JSON under the key ``"phantomgen"`` (NIfTI keeps
    geometry and values only).  The same volume gives the same bytes.

    Returns the path written.
    """
    sitk = _sitk()
    path = Path(path)
    suffix = volume_suffix(path)
    if suffix not in WRITE_SUFFIXES:
        raise CTFormatError(
            f"{path}: cannot write {suffix or '(no suffix)'!r}; write_ct writes "
            f"{', '.join(WRITE_SUFFIXES)}"
        )
    image = _to_image(volume)
    if suffix in (".nrrd", ".mha"):
        meta = dict(volume.metadata)
        meta.setdefault("written_by", f"phantomgen {__version__}")
        image.SetMetaData(METADATA_KEY, json.dumps(meta, default=_json_default))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        sitk.WriteImage(image, tmp, useCompression=suffix != ".nii")
        os.chmod(tmp, 0o666 & ~_umask())  # as a plain open() would, not mkstemp's 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
