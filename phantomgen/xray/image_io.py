"""Image outputs: DICOM (DM and DBT projections), 16-bit TIFF and PNG previews.

DICOM follows the Digital Mammography X-Ray Image IOD (DM, "for processing" or
"for presentation") and the Breast Projection X-Ray Image IOD for the DBT
projections, which share a series.  Files are deterministic: UIDs derive from
the inputs (``pydicom.uid.generate_uid(entropy_srcs=...)``) and synthetic images
carry a fixed date, so the same image and metadata give the same bytes.
pydicom and Pillow are imported when a file is written, not at import.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import atomic_write_bytes
from phantomgen.core.errors import PhantomgenError
from phantomgen.core.version import __version__


class ImageWriteError(PhantomgenError):
    """An image that cannot be written as asked."""

DM_FOR_PROCESSING = "1.2.840.10008.5.1.4.1.1.1.2.1"
DM_FOR_PRESENTATION = "1.2.840.10008.5.1.4.1.1.1.2"
BREAST_PROJECTION_FOR_PROCESSING = "1.2.840.10008.5.1.4.1.1.13.1.5"
BREAST_PROJECTION_FOR_PRESENTATION = "1.2.840.10008.5.1.4.1.1.13.1.4"

#: Synthetic acquisitions carry this fixed date (the seed paper's issue) and time.
SYNTHETIC_DATE, SYNTHETIC_TIME = "20090701", "120000"

_TARGET_NAMES = {"W": "TUNGSTEN", "Mo": "MOLYBDENUM", "Rh": "RHODIUM"}
_FILTER_NAMES = {"Rh": "RHODIUM", "Ag": "SILVER", "Mo": "MOLYBDENUM", "Al": "ALUMINUM"}
# SNOMED CT view codes (DICOM CID 4014) and the breast (CID 4031).
_VIEW_CODES = {"CC": ("399162004", "cranio-caudal"), "MLO": ("399368009", "medio-lateral oblique")}
_BREAST_CODE = ("76752008", "Breast")


@dataclass(frozen=True)
class AcquisitionInfo:
    """What a DICOM header records about one exposure.

    Attributes
    ----------
    view : {"CC", "MLO"}
    laterality : {"L", "R"}
    kvp : float
    target, filter_material : str
        Element symbols (``"W"``, ``"Rh"``).
    filter_mm : float
    exposure_mas : float
    body_part_thickness_mm : float
        Compressed breast thickness.
    source_to_detector_mm, source_to_patient_mm : float
        The latter to the breast support (entrance surface).
    pixel_spacing_mm : (float, float)
        (row spacing, column spacing) at the detector.
    manufacturer, model : str
    compression_force_n : float or None
    organ_dose_mgy : float or None
        Mean glandular dose.
    entrance_dose_mgy : float or None
        Entrance surface air kerma.
    angle_deg : float
        Source angle (DBT); 0 for DM.
    subject_id : str
        Patient ID of the virtual subject (e.g. its seed).
    provenance : dict
        Recorded in the ImageComments as JSON-like text (seed, software).
    """

    view: str
    laterality: str
    kvp: float
    target: str
    filter_material: str
    filter_mm: float
    exposure_mas: float
    body_part_thickness_mm: float
    source_to_detector_mm: float
    source_to_patient_mm: float
    pixel_spacing_mm: tuple[float, float]
    manufacturer: str = "phantomgen"
    model: str = "virtual"
    compression_force_n: float | None = None
    organ_dose_mgy: float | None = None
    entrance_dose_mgy: float | None = None
    angle_deg: float = 0.0
    subject_id: str = "phantomgen"
    provenance: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.view not in _VIEW_CODES:
            raise ImageWriteError(f"view must be one of {sorted(_VIEW_CODES)}, got {self.view!r}")
        if self.laterality not in ("L", "R"):
            raise ImageWriteError(f"laterality must be 'L' or 'R', got {self.laterality!r}")


def _uid(*parts) -> str:
    from pydicom.uid import generate_uid

    return generate_uid(entropy_srcs=[str(p) for p in parts])


def _code(value: str, meaning: str):
    from pydicom.dataset import Dataset

    item = Dataset()
    item.CodeValue, item.CodingSchemeDesignator, item.CodeMeaning = value, "SCT", meaning
    return item


def dicom_dataset(
    image: np.ndarray,
    info: AcquisitionInfo,
    *,
    for_processing: bool,
    projection: bool = False,
    series_key: str = "",
    instance_number: int = 1,
):
    """A pydicom ``FileDataset`` for one DM image or DBT projection.

    Parameters
    ----------
    image : (rows, cols) uint16
        Stored pixel values.  "For processing": linear in detector signal
        (PixelIntensityRelationship LIN, MONOCHROME2, higher = more x-rays);
        "for presentation": log-processed and inverted for display
        (LOG, MONOCHROME2, higher = brighter = more attenuation).
    info : AcquisitionInfo
    for_processing : bool
    projection : bool
        A DBT projection (Breast Projection X-Ray Image IOD) instead of DM.
    series_key : str
        Distinguishes series; UIDs derive from it, the subject and the view.
    instance_number : int
    """
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian

    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise ImageWriteError(f"image must be a 2D uint16 array, got {img.dtype} {img.shape}")
    if projection:
        sop_class = (
            BREAST_PROJECTION_FOR_PROCESSING
            if for_processing
            else BREAST_PROJECTION_FOR_PRESENTATION
        )
    else:
        sop_class = DM_FOR_PROCESSING if for_processing else DM_FOR_PRESENTATION
    study = _uid("study", info.subject_id)
    series = _uid("series", info.subject_id, series_key, info.view, info.laterality, sop_class)
    instance = _uid("instance", series, instance_number, info.angle_deg)

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = instance
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationVersionName = f"phantomgen {__version__}"[:16]
    ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)

    ds.SOPClassUID, ds.SOPInstanceUID = sop_class, instance
    ds.StudyInstanceUID, ds.SeriesInstanceUID = study, series
    ds.FrameOfReferenceUID = _uid("frame", study, info.laterality)
    ds.PositionReferenceIndicator = ""
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = ds.AcquisitionDate = SYNTHETIC_DATE
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = ds.AcquisitionTime = SYNTHETIC_TIME
    ds.PatientName = f"PHANTOM^{info.subject_id}"
    ds.PatientID = info.subject_id
    ds.PatientBirthDate, ds.PatientSex = "", "F"
    ds.ReferringPhysicianName, ds.StudyID, ds.AccessionNumber = "", "1", ""
    ds.Modality = "MG"
    ds.SeriesNumber = 2 if projection else 1
    ds.InstanceNumber = int(instance_number)
    ds.Manufacturer, ds.ManufacturerModelName = info.manufacturer, info.model
    ds.SoftwareVersions = f"phantomgen {__version__}"
    ds.PresentationIntentType = "FOR PROCESSING" if for_processing else "FOR PRESENTATION"
    ds.ImageType = ["ORIGINAL", "PRIMARY", "TOMOSYNTHESIS" if projection else ""]
    ds.BurnedInAnnotation, ds.LossyImageCompression = "NO", "00"
    ds.PatientOrientation = ["P", "L" if info.laterality == "R" else "R"]

    ds.ImageLaterality = ds.Laterality = info.laterality
    ds.ViewPosition = info.view
    ds.ViewCodeSequence = [_code(*_VIEW_CODES[info.view])]
    ds.AnatomicRegionSequence = [_code(*_BREAST_CODE)]
    ds.BodyPartExamined = "BREAST"
    ds.PositionerType = "MAMMOGRAPHIC"
    ds.PositionerPrimaryAngle = float(info.angle_deg)
    ds.DetectorType = "DIRECT"

    ds.KVP = float(info.kvp)
    ds.AnodeTargetMaterial = _TARGET_NAMES.get(info.target, info.target.upper())
    ds.FilterMaterial = _FILTER_NAMES.get(info.filter_material, info.filter_material.upper())
    ds.FilterThicknessMinimum = ds.FilterThicknessMaximum = float(info.filter_mm)
    ds.ExposureInuAs = int(round(info.exposure_mas * 1000))
    ds.Exposure = int(round(info.exposure_mas))
    ds.BodyPartThickness = float(info.body_part_thickness_mm)
    ds.DistanceSourceToDetector = float(info.source_to_detector_mm)
    ds.DistanceSourceToPatient = float(info.source_to_patient_mm)
    ds.ImagerPixelSpacing = [float(x) for x in info.pixel_spacing_mm]
    ds.PixelSpacing = [float(x) for x in info.pixel_spacing_mm]
    if info.compression_force_n is not None:
        ds.CompressionForce = float(info.compression_force_n)
    if info.organ_dose_mgy is not None:
        ds.OrganDose = float(info.organ_dose_mgy) / 100.0  # DICOM: dGy
    if info.entrance_dose_mgy is not None:
        ds.EntranceDoseInmGy = float(info.entrance_dose_mgy)
    ds.ImageComments = (
        f"phantomgen {__version__}; "
        + "; ".join(f"{k}={v}" for k, v in info.provenance.items())[:10000]
    )

    bits = 16 if img.max(initial=0) > 16383 else 14
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.Rows, ds.Columns = img.shape
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, bits, bits - 1, 0
    ds.PixelIntensityRelationship = "LIN" if for_processing else "LOG"
    ds.PixelIntensityRelationshipSign = 1 if for_processing else -1
    ds.RescaleIntercept, ds.RescaleSlope, ds.RescaleType = 0, 1, "US"
    ds.PresentationLUTShape = "IDENTITY"
    ds.PixelData = np.ascontiguousarray(img, dtype="<u2").tobytes()
    return ds


def write_dicom(path: str | Path, dataset) -> Path:
    """Write a dataset from :func:`dicom_dataset` atomically."""
    from pydicom import dcmwrite

    buf = io.BytesIO()
    dcmwrite(buf, dataset, enforce_file_format=True)
    return atomic_write_bytes(path, buf.getvalue())


def write_tiff16(path: str | Path, image: np.ndarray) -> Path:
    """16-bit grayscale TIFF (uncompressed), written atomically."""
    from PIL import Image

    img = np.asarray(image)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ImageWriteError(f"write_tiff16 needs a 2D uint16 array, got {img.dtype} {img.shape}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="TIFF")
    return atomic_write_bytes(path, buf.getvalue())


def write_png_preview(path: str | Path, image: np.ndarray, *, max_side: int = 1200) -> Path:
    """8-bit PNG preview: 0.5–99.5 percentile window, block-averaged to at most ``max_side``."""
    from PIL import Image

    img = np.asarray(image, dtype=np.float64)
    step = max(1, int(np.ceil(max(img.shape) / max_side)))
    r, c = (img.shape[0] // step) * step, (img.shape[1] // step) * step
    small = img[:r, :c].reshape(r // step, step, c // step, step).mean(axis=(1, 3))
    lo, hi = np.percentile(small, [0.5, 99.5])
    scaled = np.clip((small - lo) / max(hi - lo, 1e-12), 0, 1)
    buf = io.BytesIO()
    Image.fromarray((scaled * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
    return atomic_write_bytes(path, buf.getvalue())
