"""The imaging chain on analytic phantoms: slab transmission, exposure, determinism, files."""

import numpy as np
import pytest
import trimesh

from phantomgen.core.geometry import SystemGeometry
from phantomgen.core.phantom import Surface, SurfacePhantom
from phantomgen.xray.detector import DetectorModel, absorption_efficiency
from phantomgen.xray.dosimetry import spectral_dgn
from phantomgen.xray.imaging import ExposureSettings, beam_spectrum, simulate, write_images
from phantomgen.xray.materials import linear_attenuation_per_mm
from phantomgen.xray.systems import ImagingSystem

pydicom = pytest.importorskip("pydicom")

COARSE = ImagingSystem(
    "coarse",
    "phantomgen",
    "test",
    SystemGeometry("coarse", 650.0, 600.0, 1.0, 30.0, 3),
    dm_pixel_mm=1.0,
)


def slab(thickness=40.0):
    box = trimesh.creation.box(extents=(80.0, 120.0, thickness))
    v = box.vertices + [40.0, 0.0, 0.0]  # chest wall at x = 0
    return SurfacePhantom((Surface("breast", v, box.faces, "adipose", None),))


def test_uniform_slab_matches_analytic_polyenergetic_signal():
    phantom = slab(40.0)
    settings = ExposureSettings(mas=50.0, scatter=False, noise=False)
    (view,), record = simulate(phantom, COARSE, "dm", settings)
    spectrum = beam_spectrum(COARSE, "dm", settings.bin_kev)
    model = DetectorModel(pixel_mm=1.0)
    e, phi = spectrum.energies_kev, spectrum.fluence * 50.0
    # Slow reference at one pixel well inside the slab: fluence at that pixel's distance,
    # obliquity, adipose over the pixel's own chord, a-Se absorption, 50 eV per pair.
    r, c = 60, 30
    centre = view.view.pixel_centres()[r, c]
    d = np.linalg.norm(centre - np.array(view.view.source_mm))
    cos = view.view.source_to_detector_mm / d
    chord = float(view.path_breast_mm[r, c])
    assert chord == pytest.approx(40.0 / cos, rel=1e-6)
    mu = linear_attenuation_per_mm("adipose", e) - linear_attenuation_per_mm("air", e)
    eta = absorption_efficiency(model, e)
    expected = (
        sum(
            phi[i]
            * (spectrum.distance_mm / d) ** 2
            * cos
            * 1.0
            * eta[i]
            * e[i]
            * 1000.0
            / 50.0
            * np.exp(-mu[i] * chord)
            for i in range(len(e))
            if phi[i] > phi.max() * 1e-6
        )
        * COARSE_GRID_TRANSMISSION()
    )
    assert view.mean_e[r, c] == pytest.approx(expected, rel=1e-6)  # blur: a flat region
    assert record["total_mas"] == 50.0 and not record["aec"]
    # Entrance air kerma at the top surface and MGD = DgN(spectrum, 40 mm, 0 %) × kerma.
    g = COARSE.geometry
    top = g.source_to_detector_mm - g.breast_support_gap_mm - 40.0
    esak = spectrum.air_kerma_ugy_per_mas(top) * 50.0 / 1000.0
    assert record["entrance_air_kerma_mgy"] == pytest.approx(esak, rel=1e-12)
    dgn = spectral_dgn(e, spectrum.fluence, 40.0, 0.0)
    assert record["dosimetry"]["glandular_fraction_by_weight"] == 0.0
    assert record["mean_glandular_dose_mgy"] == pytest.approx(dgn * esak, rel=1e-12)
    assert 0.2 < record["dosimetry"]["dgn_mgy_per_mgy"] < 0.6


def COARSE_GRID_TRANSMISSION():
    from phantomgen.xray.detector import VICTRE_GRID

    return VICTRE_GRID.primary_transmission


def test_noise_is_seeded_and_aec_scales_with_the_target():
    phantom = slab(45.0)
    a = simulate(phantom, COARSE, "dm", ExposureSettings(seed=5))[0][0].raw_adu
    b = simulate(phantom, COARSE, "dm", ExposureSettings(seed=5))[0][0].raw_adu
    c = simulate(phantom, COARSE, "dm", ExposureSettings(seed=6))[0][0].raw_adu
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    low = simulate(phantom, COARSE, "dm", ExposureSettings(aec_detector_kerma_ugy=50.0))[1]
    high = simulate(phantom, COARSE, "dm", ExposureSettings(aec_detector_kerma_ugy=100.0))[1]
    assert high["total_mas"] == pytest.approx(2 * low["total_mas"], rel=1e-9)
    assert high["entrance_air_kerma_mgy"] == pytest.approx(2 * low["entrance_air_kerma_mgy"])
    thick = simulate(slab(60.0), COARSE, "dm", ExposureSettings(aec_detector_kerma_ugy=100.0))[1]
    assert thick["total_mas"] > high["total_mas"]  # more tissue, more mAs


def test_dbt_sweep_writes_a_dicom_series(tmp_path):
    phantom = slab(40.0)
    views, record = simulate(phantom, COARSE, "dbt", ExposureSettings(mas=30.0, seed=1))
    assert len(views) == 3 and record["mas_per_view"] == pytest.approx(10.0)
    assert record["grid"] is None  # no grid in DBT
    files = write_images(views, record, COARSE, tmp_path, subject_id="slab")
    series = {
        pydicom.dcmread(tmp_path / f).SeriesInstanceUID
        for f in files
        if f.endswith("for_processing.dcm")
    }
    assert len(series) == 1
    ds = pydicom.dcmread(tmp_path / "dbt/proj_02_for_processing.dcm")
    assert float(ds.PositionerPrimaryAngle) == pytest.approx(15.0)
    assert float(ds.BodyPartThickness) == pytest.approx(40.0)
    per_view = record["mean_glandular_dose_mgy"] / 3
    assert float(ds.OrganDose) == pytest.approx(per_view / 100.0, rel=1e-6)  # DICOM: dGy
    assert float(ds.EntranceDoseInmGy) == pytest.approx(record["entrance_air_kerma_mgy"] / 3)
    np.testing.assert_array_equal(ds.pixel_array, views[2].raw_adu)
    with pytest.raises(ValueError, match="mode"):
        simulate(phantom, COARSE, "ct")


def test_mgd_outside_the_dgn_table_is_none_with_a_reason():
    record = simulate(
        slab(15.0), COARSE, "dm", ExposureSettings(mas=10.0, noise=False, scatter=False)
    )[1]
    assert record["mean_glandular_dose_mgy"] is None
    assert "thickness" in record["dosimetry"]["note"]


def test_aec_image_does_not_saturate_at_any_pitch():
    for pitch in (1.0, 0.5):
        system = ImagingSystem(
            "p",
            "phantomgen",
            "test",
            SystemGeometry("p", 650.0, 600.0, pitch, 30.0, 3),
            dm_pixel_mm=pitch,
        )
        views, record = simulate(slab(40.0), system, "dm", ExposureSettings(seed=2))
        assert record["saturated_breast_fraction"] == 0.0
        breast = views[0].path_breast_mm > 0
        assert 100 < np.median(views[0].raw_adu[breast]) < 16383
