"""DICOM, TIFF and PNG outputs read back with pydicom / Pillow."""

import numpy as np
import pydicom
import pytest
from PIL import Image

from phantomgen.xray.image_io import (
    BREAST_PROJECTION_FOR_PROCESSING,
    DM_FOR_PRESENTATION,
    DM_FOR_PROCESSING,
    AcquisitionInfo,
    dicom_dataset,
    write_dicom,
    write_png_preview,
    write_tiff16,
)


@pytest.fixture
def info():
    return AcquisitionInfo(
        view="CC",
        laterality="L",
        kvp=28.0,
        target="W",
        filter_material="Rh",
        filter_mm=0.05,
        exposure_mas=95.5,
        body_part_thickness_mm=50.0,
        source_to_detector_mm=650.0,
        source_to_patient_mm=630.0,
        pixel_spacing_mm=(0.085, 0.085),
        manufacturer="Siemens Healthineers",
        model="MAMMOMAT Inspiration",
        compression_force_n=100.0,
        organ_dose_mgy=1.23,
        entrance_dose_mgy=5.6,
        subject_id="seed-20090701",
        provenance={"seed": 20090701},
    )


def test_dm_round_trip_with_tags(tmp_path, info):
    img = (np.arange(30 * 40, dtype=np.uint16).reshape(30, 40) * 13) % 16000
    for processing, sop in ((True, DM_FOR_PROCESSING), (False, DM_FOR_PRESENTATION)):
        path = write_dicom(
            tmp_path / f"dm_{processing}.dcm", dicom_dataset(img, info, for_processing=processing)
        )
        ds = pydicom.dcmread(path)
        assert ds.SOPClassUID == sop
        np.testing.assert_array_equal(ds.pixel_array, img)
        assert (ds.Modality, ds.ImageLaterality, ds.ViewPosition) == ("MG", "L", "CC")
        assert float(ds.KVP) == 28.0 and ds.AnodeTargetMaterial == "TUNGSTEN"
        assert ds.FilterMaterial == "RHODIUM" and ds.ExposureInuAs == 95500
        assert float(ds.BodyPartThickness) == 50.0 and float(ds.CompressionForce) == 100.0
        assert float(ds.OrganDose) == pytest.approx(0.0123)  # dGy
        assert [float(x) for x in ds.ImagerPixelSpacing] == [0.085, 0.085]
        assert float(ds.DistanceSourceToDetector) == 650.0
        assert ds.ViewCodeSequence[0].CodeMeaning == "cranio-caudal"
        assert ds.PresentationIntentType == ("FOR PROCESSING" if processing else "FOR PRESENTATION")


def test_dbt_series_shares_study_and_series(tmp_path, info):
    img = np.full((8, 9), 1000, dtype=np.uint16)
    uids = []
    for k, angle in enumerate((-25.0, 0.0, 25.0)):
        a = AcquisitionInfo(**{**info.__dict__, "angle_deg": angle})
        ds = dicom_dataset(
            img, a, for_processing=True, projection=True, series_key="dbt", instance_number=k + 1
        )
        back = pydicom.dcmread(write_dicom(tmp_path / f"p{k}.dcm", ds))
        assert back.SOPClassUID == BREAST_PROJECTION_FOR_PROCESSING
        assert float(back.PositionerPrimaryAngle) == angle
        uids.append((back.StudyInstanceUID, back.SeriesInstanceUID, back.SOPInstanceUID))
    assert len({u[0] for u in uids}) == 1 and len({u[1] for u in uids}) == 1
    assert len({u[2] for u in uids}) == 3


def test_deterministic_bytes_and_bad_input(tmp_path, info):
    img = np.ones((5, 6), dtype=np.uint16)
    a = write_dicom(tmp_path / "a.dcm", dicom_dataset(img, info, for_processing=True))
    b = write_dicom(tmp_path / "b.dcm", dicom_dataset(img, info, for_processing=True))
    assert a.read_bytes() == b.read_bytes()
    with pytest.raises(ValueError, match="uint16"):
        dicom_dataset(img.astype(np.float32), info, for_processing=True)
    with pytest.raises(ValueError, match="view"):
        AcquisitionInfo(**{**info.__dict__, "view": "LAT"})


def test_tiff16_and_png_preview(tmp_path):
    img = (np.random.default_rng(0).random((50, 70)) * 65535).astype(np.uint16)
    back = np.array(Image.open(write_tiff16(tmp_path / "x.tif", img)))
    np.testing.assert_array_equal(back, img)
    png = np.array(Image.open(write_png_preview(tmp_path / "x.png", img, max_side=35)))
    assert png.dtype == np.uint8 and png.shape == (25, 35)
    assert png.min() == 0 and png.max() == 255
