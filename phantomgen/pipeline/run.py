"""Whole-pipeline orchestration: subject -> compression -> projections.

The subject source is an argument (a callable returning a
:class:`~phantomgen.core.phantom.SurfacePhantom`), so the CLI can hand in a
synthetic subject today and a morphed template later without this module
importing either.
"""

from __future__ import annotations

import hashlib
import json
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from phantomgen.compress.simple import compress_simple
from phantomgen.core.atomic import atomic_write_bytes, atomic_write_json, json_dumps, npz_bytes
from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.geometry import SIEMENS_LIKE, SystemGeometry, View, breast_views
from phantomgen.core.phantom import SurfacePhantom
from phantomgen.core.version import __version__
from phantomgen.xray.project import path_lengths
from phantomgen.xray.systems import PRESETS as SYSTEM_PRESETS
from phantomgen.xray.systems import ImagingSystem


@dataclass(frozen=True)
class RunConfig:
    """Parameters of ``phantomgen run``.

    Attributes
    ----------
    thickness_mm : float
        Compressed thickness (the seed compressed to 5 cm).
    system : SystemGeometry
        DBT / DM geometry (default: Siemens Mammomat Inspiration-like).
    cc_pixel_mm : float
        Detector pitch of the CC view (the system's native pitch by default).
    dbt_binning : int
        Pixel binning of the sweep's projections (keeps 25 views × 5 surfaces
        on disk to a few hundred MB; 1 = native pitch); the DBT images use it too.
    imaging : ImagingSystem or None
        System for the DM image and DBT sweep written as DICOM + PNG under
        ``images/``; ``None`` skips the images.
    image_seed : int
        Noise seed of the images.
    """

    thickness_mm: float = 50.0
    system: SystemGeometry = SIEMENS_LIKE
    cc_pixel_mm: float | None = None
    dbt_binning: int = 2
    imaging: ImagingSystem | None = field(
        default_factory=lambda: SYSTEM_PRESETS["siemens-mammomat-inspiration"]
    )
    image_seed: int = 0


def _digest(doc) -> str:
    return hashlib.sha256(json_dumps(doc).encode()).hexdigest()[:16]


def project_phantom(phantom: SurfacePhantom, view: View) -> dict[str, np.ndarray]:
    """Per-surface path lengths, (rows, cols) float32 mm each, keyed by surface name."""
    return {s.name: path_lengths(s.vertices, s.faces, view) for s in phantom.surfaces}


def save_projection(path: Path, lengths: dict[str, np.ndarray], view: View, meta: dict) -> None:
    """One view as a compressed ``.npz``: an array per surface plus ``meta`` (JSON text).

    ``meta`` holds the view, units, angle, surfaces, digest and software version; the
    same inputs give the same bytes.
    """
    doc = {"view": view.to_dict(), "units": "mm", **meta}
    atomic_write_bytes(path, npz_bytes({**lengths, "meta": np.array(json_dumps(doc))}))


def _projection_is_current(path: Path, digest: str) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path) as z:
            return json.loads(str(z["meta"])).get("digest") == digest
    except Exception:  # a damaged or foreign file is recomputed
        return False


def run(
    out_dir: str | Path,
    subject: Callable[[], SurfacePhantom],
    subject_record: dict,
    config: RunConfig = RunConfig(),
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Synthesize (or morph) a subject, compress it, and project CC + a DBT sweep.

    Parameters
    ----------
    out_dir : path
        Output folder: ``subject/`` (phantom), ``compressed/`` (phantom +
        ``compression.json``), ``projections/cc.npz``, ``projections/dbt_XX.npz``
        and ``run.json``.
    subject : callable
        Returns the uncompressed subject phantom.
    subject_record : dict
        JSON description of the subject source (kind, parameters, seed); it
        decides whether an existing ``subject/`` can be reused.
    config : RunConfig
    progress : callable(stage, done, total), optional

    Returns
    -------
    dict
        The contents of ``run.json``.

    Notes
    -----
    Resumable: a stage whose output exists and was made from the same
    parameters (a digest recorded in it) is not redone.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = progress or (lambda stage, done, total: None)
    timings: dict[str, float] = {}
    params = {
        "subject": subject_record,
        "thickness_mm": config.thickness_mm,
        "system": asdict(config.system),
        "cc_pixel_mm": config.cc_pixel_mm,
        "dbt_binning": config.dbt_binning,
        "imaging": None if config.imaging is None else config.imaging.name,
        "image_seed": config.image_seed,
    }

    # 1. Subject.
    t0 = time.perf_counter()
    subject_dir = out / "subject"
    subject_digest = _digest(subject_record)
    stamp = subject_dir / ".digest"
    if (
        stamp.is_file()
        and stamp.read_text() == subject_digest
        and (subject_dir / "phantom.json").is_file()
    ):
        phantom = read_phantom(subject_dir)
        report("subject (reused)", 1, 1)
    else:
        report("subject", 0, 1)
        phantom = subject()
        write_phantom(phantom, subject_dir)
        atomic_write_bytes(stamp, subject_digest.encode())
        report("subject", 1, 1)
    timings["subject_s"] = time.perf_counter() - t0

    # 2. Compression (simple model; cheap, always redone so it matches the subject).
    t0 = time.perf_counter()
    compressed, comp_record = compress_simple(phantom, config.thickness_mm, "cc")
    write_phantom(compressed, out / "compressed")
    atomic_write_json(out / "compressed" / "compression.json", comp_record)
    timings["compression_s"] = time.perf_counter() - t0
    report("compression", 1, 1)

    # 3. Projections.
    verts = compressed.outer.vertices
    bounds = np.stack([verts.min(axis=0), verts.max(axis=0)])
    system = config.system
    cc_system = (
        system
        if config.cc_pixel_mm is None
        else replace(system, pixel_mm=float(config.cc_pixel_mm))
    )
    dbt_system = replace(system, pixel_mm=system.pixel_mm * config.dbt_binning)
    views = [("cc", breast_views(cc_system, bounds, angles_deg=np.zeros(1))[0])]
    sweep = breast_views(dbt_system, bounds)
    views += [(f"dbt_{k:02d}", v) for k, v in enumerate(sweep)]
    angles = [0.0, *system.angles_deg().tolist()]
    proj_dir = out / "projections"
    comp_digest = _digest({"params": params, "compression": comp_record["affine_matrix"]})
    t0 = time.perf_counter()
    outputs = []
    for k, ((name, view), angle) in enumerate(zip(views, angles, strict=True)):
        path = proj_dir / f"{name}.npz"
        digest = _digest({"c": comp_digest, "view": view.to_dict()})
        if not _projection_is_current(path, digest):
            lengths = project_phantom(compressed, view)
            meta = {
                "digest": digest,
                "angle_deg": angle,
                "surfaces": list(lengths),
                "software": {"phantomgen": __version__},
            }
            save_projection(path, lengths, view, meta)
        outputs.append(
            {
                "file": str(path.relative_to(out)),
                "angle_deg": angle,
                "shape": list(view.shape),
                "pixel_mm": list(view.pixel_mm),
            }
        )
        report("projections", k + 1, len(views))
    timings["projections_s"] = time.perf_counter() - t0

    # 4. Images: DM at the native pitch, the DBT sweep at the binned pitch (DICOM + PNG).
    images = {}
    if config.imaging is not None:
        t0 = time.perf_counter()
        images = _images(out / "images", compressed, config, comp_digest, report)
        timings["images_s"] = time.perf_counter() - t0

    doc = {
        "software": {
            "phantomgen": __version__,
            "python": platform.python_version(),
            "numpy": np.__version__,
        },
        "parameters": params,
        "subject": {
            "provenance": phantom.provenance,
            "surfaces": {s.name: len(s.faces) for s in phantom.surfaces},
        },
        "compression": {
            k: comp_record[k]
            for k in ("thickness_reached_mm", "compression_ratio", "max_abs_relative_volume_change")
        },
        "projections": outputs,
        "images": images,
        "timings": timings,
    }
    atomic_write_json(out / "run.json", doc)
    return doc


def _images(folder: Path, compressed: SurfacePhantom, config: RunConfig, digest: str, report):
    """DM (``dm_*``) + DBT (``dbt/``) of the compressed phantom, records ``dm.json`` and
    ``dbt.json``; a mode is reused when its record has the same digest."""
    from phantomgen.xray.imaging import ExposureSettings, simulate, write_images

    system = config.imaging
    dbt_geometry = replace(system.geometry, pixel_mm=system.geometry.pixel_mm * config.dbt_binning)
    system = replace(system, geometry=dbt_geometry)
    records = {}
    for mode in ("dm", "dbt"):
        stamp = _digest(
            {"c": digest, "system": asdict(system), "mode": mode, "seed": config.image_seed}
        )
        meta_path = folder / f"{mode}.json"
        if meta_path.is_file():
            try:
                old = json.loads(meta_path.read_text())
            except json.JSONDecodeError:
                old = {}
            if old.get("digest") == stamp:
                records[mode] = old
                report(f"{mode} images (reused)", 1, 1)
                continue
        views, record = simulate(
            compressed, system, mode, ExposureSettings(seed=config.image_seed), progress=report
        )
        files = write_images(
            views,
            record,
            system,
            folder,
            subject_id=str(compressed.provenance.get("seed", "phantomgen")),
        )
        record = {
            **record,
            "digest": stamp,
            "files": files,
            "software": {"phantomgen": __version__},
        }
        atomic_write_json(meta_path, record)
        records[mode] = record
    return {
        mode: {k: r[k] for k in ("views", "total_mas", "entrance_air_kerma_mgy", "kvp", "spectrum")}
        | {"record": f"images/{mode}.json"}
        for mode, r in records.items()
    }
