"""The imaging chain on analytic phantoms: slab transmission, exposure, determinism, files."""

import numpy as np
import pydicom
import pytest
import trimesh
from xray_fixtures import COARSE

from phantomgen.core.geometry import SystemGeometry
from phantomgen.core.phantom import CompressionState, Surface, SurfacePhantom
from phantomgen.xray.detector import DetectorModel, absorption_efficiency
from phantomgen.xray.dosimetry import spectral_dgn
from phantomgen.xray.imaging import (
    ExposureSettings,
    ImagingError,
    beam_spectrum,
    imaging_frame,
    simulate,
    stacked_path_lengths,
    write_images,
)
from phantomgen.xray.materials import linear_attenuation_per_mm
from phantomgen.xray.systems import ImagingSystem


def slab(thickness=40.0, force_n=None):
    """A CC-compressed adipose slab between plates at z = ±thickness/2."""
    box = trimesh.creation.box(extents=(80.0, 120.0, thickness))
    v = box.vertices + [40.0, 0.0, 0.0]  # chest wall at x = 0
    state = CompressionState("simple", "CC", (0.0, 0.0, 1.0), -thickness / 2, thickness)
    if force_n is not None:
        state = CompressionState(
            "fe", "CC", (0.0, 0.0, 1.0), -thickness / 2, thickness, 0.0, force_n, 9000.0
        )
    return SurfacePhantom((Surface("breast", v, box.faces, "adipose", None),), compression=state)


def mlo_slab(thickness=40.0, angle_deg=45.0, lift_mm=7.0):
    """The same slab as an MLO at ``angle_deg``: rotated about x, paddle normal rotated too."""
    cc = slab(thickness)
    th = np.deg2rad(angle_deg)
    rot = np.array([[1, 0, 0], [0, np.cos(th), np.sin(th)], [0, -np.sin(th), np.cos(th)]])
    axis = rot @ [0.0, 0.0, 1.0]
    v = cc.outer.vertices @ rot.T + lift_mm * axis  # also shifted along the normal
    state = CompressionState(
        "fe", "MLO", tuple(axis), lift_mm - thickness / 2, thickness, angle_deg, 80.0, 9000.0
    )
    surface = Surface("breast", v, cc.outer.faces, "adipose", None)
    return SurfacePhantom((surface,), compression=state)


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
    assert record["dosimetry"]["dgn_mgy_per_mgy"] == pytest.approx(dgn, rel=1e-12)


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


def test_uncompressed_phantom_is_refused_by_name():
    cc = slab(40.0)
    bare = SurfacePhantom(cc.surfaces)
    with pytest.raises(ImagingError, match="not compressed"):
        simulate(bare, COARSE, "dm")


def test_state_that_does_not_fit_the_surfaces_is_refused():
    cc = slab(40.0)
    wrong = SurfacePhantom(
        cc.surfaces, compression=CompressionState("simple", "CC", (0, 0, 1), -10.0, 20.0)
    )
    with pytest.raises(ImagingError, match="beyond the plates"):
        simulate(wrong, COARSE, "dm")


def test_mlo_is_imaged_along_its_paddle_normal(tmp_path):
    """An MLO slab gives the CC slab's image exactly: the detector follows the paddles."""
    settings = ExposureSettings(mas=40.0, scatter=False, noise=False)
    (cc,), rec_cc = simulate(slab(40.0), COARSE, "dm", settings)
    (mlo,), rec_mlo = simulate(mlo_slab(40.0), COARSE, "dm", settings)
    placed, bounds = imaging_frame(mlo_slab(40.0))
    np.testing.assert_allclose(bounds[:, 2], [7.0 - 20.0, 7.0 + 20.0], atol=1e-9)
    np.testing.assert_allclose(placed.compression.axis, (0.0, 0.0, 1.0))
    assert cc.raw_adu.shape == mlo.raw_adu.shape
    # the same path lengths through a 40 mm slab (to float32 rounding) and the same signal
    np.testing.assert_allclose(mlo.path_breast_mm, cc.path_breast_mm, atol=2e-4)
    np.testing.assert_allclose(mlo.mean_e, cc.mean_e, rtol=1e-4)
    assert rec_mlo["thickness_mm"] == rec_cc["thickness_mm"] == 40.0
    assert rec_mlo["compression"]["view"] == "MLO"
    write_images([mlo], rec_mlo, COARSE, tmp_path, subject_id="mlo")
    ds = pydicom.dcmread(tmp_path / "dm_for_processing.dcm")
    assert ds.ViewPosition == "MLO"
    assert ds.ViewCodeSequence[0].CodeValue == "399368009"
    assert float(ds.BodyPartThickness) == pytest.approx(40.0)
    assert float(ds.CompressionForce) == pytest.approx(80.0)
    assert float(ds.PositionerPrimaryAngle) == pytest.approx(45.0)


def test_thickness_comes_from_the_state_not_the_extent(tmp_path):
    """A breast that does not touch the paddle: the plates' separation is the thickness."""
    cc = slab(40.0, force_n=60.0)
    roomy = SurfacePhantom(
        cc.surfaces,
        compression=CompressionState("fe", "CC", (0, 0, 1), -20.0, 45.0, 0.0, 60.0, 9000.0),
    )
    views, record = simulate(roomy, COARSE, "dm", ExposureSettings(mas=10.0, noise=False))
    assert record["thickness_mm"] == 45.0
    write_images(views, record, COARSE, tmp_path, subject_id="roomy")
    ds = pydicom.dcmread(tmp_path / "dm_for_presentation.dcm")
    assert ds.ViewPosition == "CC"
    assert float(ds.BodyPartThickness) == pytest.approx(45.0)
    assert float(ds.CompressionForce) == pytest.approx(60.0)


def test_precomputed_path_lengths_give_the_same_images():
    phantom = slab(40.0)
    settings = ExposureSettings(mas=30.0, seed=3)
    views, _ = simulate(phantom, COARSE, "dbt", settings)
    placed, _ = imaging_frame(phantom)
    calls = []

    def given(k, view):
        calls.append(k)
        return stacked_path_lengths(placed, view)

    again, _ = simulate(phantom, COARSE, "dbt", settings, path_lengths_of=given)
    assert sorted(calls) == [0, 1, 2]
    for a, b in zip(views, again, strict=True):
        np.testing.assert_array_equal(a.raw_adu, b.raw_adu)
    with pytest.raises(ImagingError, match="shape"):
        simulate(phantom, COARSE, "dm", settings, path_lengths_of=lambda k, v: np.zeros((1, 2, 2)))


def test_dose_record_says_the_dgn_table_is_our_own_monte_carlo():
    settings = ExposureSettings(mas=10.0, noise=False)
    record = simulate(slab(40.0), COARSE, "dm", settings)[1]
    prov = record["dosimetry"]["dgn_table_provenance"]
    assert "own Monte Carlo" in prov["origin"]
    # the dose those words are about: DgN(spectrum, 40 mm, 0 %) × the entrance air kerma
    spectrum = beam_spectrum(COARSE, "dm", settings.bin_kev)
    g = COARSE.geometry
    top = g.source_to_detector_mm - g.breast_support_gap_mm - 40.0
    esak = spectrum.air_kerma_ugy_per_mas(top) * 10.0 / 1000.0
    dgn = spectral_dgn(spectrum.energies_kev, spectrum.fluence, 40.0, 0.0)
    assert record["mean_glandular_dose_mgy"] == pytest.approx(dgn * esak, rel=1e-12)
