"""The template library: segmented subjects in correspondence with one reference surface.

On disk a library is a folder::

    library.json            # format, reference, template names
    reference.ply           # the reference outer surface (a few thousand faces)
    T01/                    # one template = a phantom folder (read_phantom reads it) ...
        phantom.json, labels.nrrd, breast.ply
        template.json       # ... + metadata: volume, glandular fraction, nipple distance,
                            #   FGT level mix, landmarks, registration quality, source
        correspondence.npy  # (n_ref, 3) float64: the reference vertices on this subject, mm

A template keeps the segmented label volume (resampled to about ``TEMPLATE_VOXEL_MM`` by
nearest neighbour) and its outer surface; the inner surfaces are rebuilt from the labels when
needed (``phantomgen.subject.surfaces.surfaces_from_labels``),
which keeps the shipped library small.
The default library (``templates/data/library``) is built by ``tools/build_templates.py``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import atomic_write_bytes, atomic_write_json
from phantomgen.core.errors import PhantomgenError
from phantomgen.core.folder import ply_bytes, read_mesh, read_phantom, write_phantom
from phantomgen.core.phantom import (
    GLANDULAR_WEIGHTS,
    LabelVolume,
    PhantomFormatError,
    Surface,
    SurfacePhantom,
    glandular_fraction,
    mesh_volume,
)
from phantomgen.core.version import __version__

from .correspond import LANDMARKS, chest_wall_vertices, landmarks, register

LIBRARY_FORMAT = "phantomgen-template-library"
LIBRARY_VERSION = 1
#: Templates keep their labels at about this voxel size, mm.
TEMPLATE_VOXEL_MM = 0.5
#: Faces of the reference surface.
REFERENCE_FACES = 4000
#: The library shipped with the package.
DEFAULT_LIBRARY = Path(__file__).parent / "data" / "library"


class TemplateError(PhantomgenError):
    """A template or library folder is missing, corrupt or inconsistent."""


@dataclass(frozen=True)
class Template:
    """One segmented subject of a library.

    Attributes
    ----------
    name : str
    folder : Path
    metadata : dict
        ``volume_ml``, ``glandular_fraction``, ``nipple_distance_mm`` (chest wall to
        nipple), ``fgt_level_fractions`` (fgt25, fgt75, fgt100 shares of the FGT
        voxels), ``landmarks_mm`` (5, 3), ``registration`` (quality figures), ``source``.
    correspondence : (n_ref, 3) float
        The library's reference vertices placed on this subject's outer surface, mm.
    """

    name: str
    folder: Path
    metadata: dict = field(repr=False)
    correspondence: np.ndarray = field(repr=False)

    @cached_property
    def phantom(self) -> SurfacePhantom:
        """The template's phantom (label volume + outer surface), read on first use."""
        return read_phantom(self.folder, validate=False)

    @property
    def labels(self) -> LabelVolume:
        return self.phantom.label_volume


@dataclass(frozen=True)
class TemplateLibrary:
    """Templates in correspondence.

    Attributes
    ----------
    folder : Path
    reference_vertices : (n_ref, 3) float
        The reference outer surface, mm (in the frame of the subject it was cut from).
    reference_faces : (f, 3) int
    templates : tuple of Template
    """

    folder: Path
    reference_vertices: np.ndarray = field(repr=False)
    reference_faces: np.ndarray = field(repr=False)
    templates: tuple[Template, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.templates)

    @cached_property
    def shape_space(self):
        """The PCA shape space of the templates' corresponded outer surfaces."""
        from .shape import shape_space

        return shape_space(
            self.reference_vertices,
            self.reference_faces,
            [t.correspondence for t in self.templates],
            self.names,
        )

    def template(self, name: str) -> Template:
        for t in self.templates:
            if t.name == name:
                return t
        raise TemplateError(f"no template {name!r} in {self.folder}; it has {list(self.names)}")


def _resample_nearest(labels: LabelVolume, voxel_mm: float) -> LabelVolume:
    """Labels on a grid of about ``voxel_mm`` by taking every k-th voxel (nearest neighbour)."""
    sp = np.asarray(labels.spacing_mm, dtype=np.float64)
    stride = [max(1, int(round(voxel_mm / h))) for h in sp]
    if stride == [1, 1, 1]:
        return labels
    lab = np.ascontiguousarray(labels.labels[:: stride[0], :: stride[1], :: stride[2]])
    spacing = tuple(float(h * s) for h, s in zip(sp, stride, strict=True))
    # The kept voxel is the first of each block: its centre stays where it was.
    return LabelVolume(lab, spacing, tuple(float(o) for o in labels.origin_mm), labels.label_names)


def fgt_level_fractions(labels: np.ndarray) -> tuple[float, float, float]:
    """Shares of the fgt25 / fgt75 / fgt100 voxels in all FGT voxels (labels 3, 4, 5)."""
    counts = np.bincount(np.asarray(labels).reshape(-1), minlength=6)[3:6].astype(float)
    total = counts.sum()
    return tuple(float(c / total) for c in counts) if total else (1.0, 0.0, 0.0)


def outer_surface(labels: LabelVolume) -> Surface:
    """The outer (skin) surface of a label volume, closed and checked."""
    from phantomgen.subject.surfaces import SEED_LEVELS, surfaces_from_labels

    return surfaces_from_labels(labels, levels=SEED_LEVELS[:1])[0]


def build_reference(subject: SurfacePhantom, library: str | Path, faces: int = REFERENCE_FACES):
    """Write ``reference.ply``: the subject's outer surface decimated to ``faces`` faces.

    Parameters
    ----------
    subject : SurfacePhantom
        A segmented subject with a label volume (its outer surface is rebuilt).
    library : path
        The library folder (created if needed).
    faces : int
        Target face count of the reference.

    Returns
    -------
    (vertices (n, 3) float mm, faces (f, 3) int)
    """
    import fast_simplification

    from phantomgen.core.meshcheck import surface_problems

    if subject.label_volume is None:
        raise TemplateError("the reference subject has no label volume")
    outer = outer_surface(_resample_nearest(subject.label_volume, TEMPLATE_VOXEL_MM))
    v, f = fast_simplification.simplify(
        np.array(outer.vertices, dtype=np.float64),
        np.array(outer.faces, dtype=np.int64),
        target_count=int(faces),
    )
    problems = surface_problems(v, f)
    if problems:
        raise TemplateError(f"decimated reference surface is not valid: {problems[0]}")
    folder = Path(library)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(folder / "reference.ply", ply_bytes(v, f, "phantomgen template reference"))
    _write_index(folder)
    return v, f


def _write_index(folder: Path) -> None:
    # hidden folders are a writer's temporary copies (core.atomic.atomic_folder)
    names = sorted(
        p.parent.name for p in folder.glob("*/template.json") if not p.parent.name.startswith(".")
    )
    atomic_write_json(
        folder / "library.json",
        {
            "format": LIBRARY_FORMAT,
            "format_version": LIBRARY_VERSION,
            "reference": "reference.ply",
            "templates": names,
            "software": {"phantomgen": __version__},
        },
    )


def add_template(
    subject: str | Path | SurfacePhantom,
    library: str | Path,
    *,
    name: str | None = None,
    replace: bool = False,
    voxel_mm: float = TEMPLATE_VOXEL_MM,
) -> Template:
    """Add a segmented subject to a library (``phantomgen templates add``).

    Parameters
    ----------
    subject : path or SurfacePhantom
        A phantom folder with a label volume in the seed classes (what ``phantomgen
        segment`` or ``phantomgen synth`` writes).
    library : path
        Library folder with a ``reference.ply`` (:func:`build_reference`).
    name : str, optional
        Template name (default: the subject folder's name).
    replace : bool
        Overwrite an existing template of that name.
    voxel_mm : float
        Labels are kept at about this voxel size (nearest neighbour).

    Returns
    -------
    Template

    Raises
    ------
    TemplateError
        No label volume, no breast or no FGT in it, no reference in the library, an
        existing name without ``replace``, or a registration that does not fit.
    """
    folder = Path(library)
    if not (folder / "reference.ply").is_file():
        raise TemplateError(
            f"{folder}: no reference.ply; create the library first "
            "(templates.library.build_reference or tools/build_templates.py)"
        )
    if isinstance(subject, SurfacePhantom):
        phantom, src = subject, "in-memory phantom"
        if name is None:
            raise TemplateError("name= is required for an in-memory subject")
    else:
        src = str(subject)
        phantom = read_subject(Path(subject))
        name = name or Path(subject).name
    if not name or "/" in name or name.startswith("."):
        raise TemplateError(f"invalid template name {name!r}")
    out = folder / name
    if (out / "template.json").is_file() and not replace:
        raise TemplateError(f"{out}: template {name!r} exists; pass replace=True to overwrite")
    if phantom.label_volume is None:
        raise TemplateError(f"{src}: the subject has no label volume (segment it first)")
    labels = _resample_nearest(phantom.label_volume, voxel_mm)
    lab = labels.labels
    if not np.any(lab >= 1):
        raise TemplateError(f"{src}: the label volume has no breast voxel")
    if not np.any(lab >= 3):
        raise TemplateError(f"{src}: the label volume has no fibroglandular voxel")
    outer = outer_surface(labels)
    ref_v, ref_f = read_mesh(folder / "reference.ply")
    corr, reg = register(ref_v, ref_f, outer.vertices, outer.faces)
    scale = float(np.cbrt(mesh_volume(outer.vertices, outer.faces)))
    if reg["mean_distance_mm"] > 0.02 * scale:
        raise TemplateError(
            f"{src}: the reference does not fit this subject (mean distance "
            f"{reg['mean_distance_mm']:.2f} mm); is the chest wall at x = 0 and the nipple "
            "towards +x?"
        )
    lm = landmarks(outer.vertices)
    x_cw = float(outer.vertices[chest_wall_vertices(outer.vertices), 0].mean())
    metadata = {
        "name": name,
        "volume_ml": outer.volume_mm3 / 1e3,
        "voxel_volume_ml": float(np.count_nonzero(lab >= 1)) * labels.voxel_volume_mm3 / 1e3,
        "glandular_fraction": glandular_fraction(lab),
        "nipple_distance_mm": float(lm[0, 0] - x_cw),
        "chest_wall_x_mm": x_cw,
        "fgt_level_fractions": fgt_level_fractions(lab),
        "glandular_weights": {str(k): v for k, v in GLANDULAR_WEIGHTS.items()},
        "landmarks": list(LANDMARKS),
        "landmarks_mm": lm.tolist(),
        "registration": reg,
        "source": {"subject": src, "provenance": phantom.provenance},
        "software": {"phantomgen": __version__},
    }
    # one folder, written atomically: a failed add leaves the library as it was
    corr_npy = io.BytesIO()
    np.save(corr_npy, np.asarray(corr, dtype=np.float64), allow_pickle=False)
    write_phantom(
        SurfacePhantom((outer,), labels, {"template": name, **phantom.provenance}),
        out,
        extra={"correspondence.npy": corr_npy.getvalue(), "template.json": metadata},
    )
    _write_index(folder)
    return Template(name, out, metadata, corr)


def read_subject(folder: str | Path) -> SurfacePhantom:
    """A segmented subject: a phantom folder, with or without surfaces (labels required).

    ``phantomgen segment`` with surfaces off, and ``tools/build_templates.py``'s stage,
    write phantom folders whose ``phantom.json`` lists no surface; they read here.
    """
    folder = Path(folder)
    try:
        return read_phantom(folder, validate=False, require_surfaces=False)
    except PhantomFormatError as exc:
        raise TemplateError(f"{folder}: not a readable subject ({exc})") from exc


def load_library(folder: str | Path | None = None) -> TemplateLibrary:
    """Read a template library (default: the one shipped with phantomgen).

    Raises
    ------
    TemplateError
        A missing folder, reference or template file, or correspondence arrays that do
        not match the reference.
    """
    folder = Path(folder) if folder is not None else DEFAULT_LIBRARY
    index = folder / "library.json"
    if not index.is_file():
        raise TemplateError(
            f"{folder}: not a template library (no library.json); build one with "
            "tools/build_templates.py or point --templates at one"
        )
    try:
        doc = json.loads(index.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TemplateError(f"{index}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise TemplateError(f"{index}: must be a JSON object, got a {type(doc).__name__}")
    if not isinstance(doc.get("templates", []), list) or not all(
        isinstance(n, str) and n and "/" not in n and not n.startswith(".")
        for n in doc.get("templates", [])
    ):
        raise TemplateError(f"{index}: 'templates' must be a list of template folder names")
    if doc.get("format") != LIBRARY_FORMAT:
        raise TemplateError(f"{index}: format {doc.get('format')!r}, expected {LIBRARY_FORMAT!r}")
    ref_v, ref_f = read_mesh(folder / doc.get("reference", "reference.ply"))
    templates = []
    for name in doc.get("templates", []):
        tdir = folder / name
        try:
            metadata = json.loads((tdir / "template.json").read_text(encoding="utf-8"))
            corr = np.load(tdir / "correspondence.npy", allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise TemplateError(f"{tdir}: cannot read the template ({exc})") from exc
        if not isinstance(metadata, dict):
            raise TemplateError(f"{tdir / 'template.json'}: must be a JSON object")
        if corr.shape != ref_v.shape or not np.all(np.isfinite(corr)):
            raise TemplateError(
                f"{tdir / 'correspondence.npy'}: shape {corr.shape} does not match the "
                f"reference {ref_v.shape} (or holds NaN); re-add the template"
            )
        corr.setflags(write=False)
        templates.append(Template(name, tdir, metadata, corr))
    if not templates:
        raise TemplateError(f"{folder}: the library has no templates")
    ref_v.setflags(write=False)
    ref_f.setflags(write=False)
    return TemplateLibrary(folder, ref_v, ref_f, tuple(templates))


def init_library(folder: str | Path, source: str | Path | None = None) -> Path:
    """Make ``folder`` a library, as a copy of ``source`` (default: the shipped library).

    Nothing is done if ``folder`` already holds a library; templates added to the copy
    share the source's reference, so they are in correspondence with the shipped ones.
    """
    import shutil

    folder = Path(folder)
    if (folder / "library.json").is_file():
        return folder
    src = Path(source) if source is not None else DEFAULT_LIBRARY
    if not (src / "library.json").is_file():
        raise TemplateError(f"{src}: not a template library (no library.json)")
    if folder.exists() and any(folder.iterdir()):
        raise TemplateError(f"{folder}: exists and is not a template library; pick a new folder")
    shutil.copytree(src, folder, dirs_exist_ok=True)
    return folder
