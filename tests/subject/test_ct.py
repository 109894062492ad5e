"""Breast CT volumes: reading / writing (SimpleITK) and the breast CT simulator."""

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.optimize import curve_fit
from scipy.special import erf

from phantomgen.core.folder import write_phantom
from phantomgen.core.phantom import LabelVolume, SurfacePhantom
from phantomgen.subject.ctsim import (
    CTSimParams,
    _resample_box_reference,
    gaussian_kernel,
    noise_sigma,
    resample_box,
    simulate_ct,
    simulate_ct_file,
    tissue_values,
)
from phantomgen.subject.ctvolume import CTFormatError, CTVolume, read_ct, write_ct

ROT = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # a proper rotation, zyx


def _volume(direction=ROT):
    v = np.random.default_rng(0).normal(9900.0, 50.0, (6, 7, 8)).astype(np.float32)
    return CTVolume(v, (0.5, 0.25, 0.3), (-3.0, 12.5, 40.0), direction, {"note": "test", "n": 3})


# --------------------------------------------------------------------------- files


@pytest.mark.parametrize("suffix", [".nrrd", ".nii", ".nii.gz", ".mha"])
def test_file_round_trip(tmp_path, suffix):
    vol = _volume()
    path = write_ct(vol, tmp_path / f"ct{suffix}")
    back = read_ct(path)
    np.testing.assert_array_equal(back.values, vol.values)
    np.testing.assert_allclose(back.spacing_mm, vol.spacing_mm, rtol=1e-6)
    np.testing.assert_allclose(back.origin_mm, vol.origin_mm, atol=1e-5)
    np.testing.assert_allclose(back.direction, vol.direction, atol=1e-6)
    np.testing.assert_allclose(back.world_points([1, 2, 3]), vol.world_points([1, 2, 3]), atol=1e-5)
    if suffix in (".nrrd", ".mha"):
        assert back.metadata["note"] == "test" and back.metadata["n"] == 3
    # same volume, same bytes; no temporary files left behind
    again = write_ct(vol, tmp_path / "again" / f"ct{suffix}")
    assert again.read_bytes() == path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", f"ct{suffix}"]


def test_axis_order_matches_simpleitk(tmp_path):
    vol = _volume(np.eye(3))
    image = sitk.ReadImage(str(write_ct(vol, tmp_path / "ct.mha")))
    assert image.GetSize() == (8, 7, 6)
    assert image.GetSpacing() == pytest.approx((0.3, 0.25, 0.5))
    assert image.GetOrigin() == pytest.approx((40.0, 12.5, -3.0))
    # voxel (z, y, x) = (1, 2, 3) is ITK index (3, 2, 1)
    assert image.GetPixel(3, 2, 1) == vol.values[1, 2, 3]
    p = image.TransformIndexToPhysicalPoint((3, 2, 1))
    np.testing.assert_allclose(p[::-1], vol.world_points([1, 2, 3]), atol=1e-9)


def _write_series(folder, arr, spacing_zyx, origin_zyx, uid, z_positions=None):
    """A minimal axial CT DICOM series (int16) written slice by slice with SimpleITK."""
    folder.mkdir(parents=True, exist_ok=True)
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(arr.shape[0]):
        im = sitk.GetImageFromArray(arr[k])
        im.SetSpacing((spacing_zyx[2], spacing_zyx[1]))
        z = origin_zyx[0] + k * spacing_zyx[0] if z_positions is None else z_positions[k]
        tags = {
            "0008|0060": "CT",
            "0008|0016": "1.2.840.10008.5.1.4.1.1.2",
            "0008|0018": f"{uid}.{k + 1}",
            "0020|000d": "1.2.826.0.1.3680043.2.1125.1",
            "0020|000e": uid,
            "0020|0013": str(k + 1),
            "0020|0032": f"{origin_zyx[2]}\\{origin_zyx[1]}\\{z}",
            "0020|0037": "1\\0\\0\\0\\1\\0",
            "0018|0050": str(spacing_zyx[0]),
        }
        for tag, value in tags.items():
            im.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"{uid.rsplit('.', 1)[-1]}_{k:03d}.dcm"))
        writer.Execute(im)


UID_A = "1.2.826.0.1.3680043.2.1125.101"
UID_B = "1.2.826.0.1.3680043.2.1125.202"


def _series_array(nz=5):
    return (9000 + 7 * np.arange(nz * 6 * 7).reshape(nz, 6, 7)).astype(np.int16)


def test_dicom_series_round_trip(tmp_path):
    arr = _series_array()
    _write_series(tmp_path / "s", arr, (0.5, 0.25, 0.3), (3.0, 2.0, 1.0), UID_A)
    ct = read_ct(tmp_path / "s")
    np.testing.assert_array_equal(ct.values, arr.astype(np.float32))
    np.testing.assert_allclose(ct.spacing_mm, (0.5, 0.25, 0.3), rtol=1e-6)
    np.testing.assert_allclose(ct.origin_mm, (3.0, 2.0, 1.0), atol=1e-6)
    np.testing.assert_allclose(ct.direction, np.eye(3), atol=1e-9)
    assert ct.metadata["format"] == "dicom" and ct.metadata["series_id"] == UID_A
    assert ct.metadata["modality"] == "CT" and ct.metadata["slice_axis"] == 0
    # one file of the series reads the whole series
    one = read_ct(sorted((tmp_path / "s").iterdir())[2])
    np.testing.assert_array_equal(one.values, ct.values)


def test_dicom_two_series_needs_series_id(tmp_path):
    arr = _series_array()
    _write_series(tmp_path, arr, (0.5, 0.25, 0.3), (3.0, 2.0, 1.0), UID_A)
    _write_series(tmp_path, arr[:4] + 1, (1.0, 0.25, 0.3), (3.0, 2.0, 1.0), UID_B)
    with pytest.raises(CTFormatError, match="2 DICOM series") as exc:
        read_ct(tmp_path)
    assert UID_A in str(exc.value) and UID_B in str(exc.value) and "series_id=" in str(exc.value)
    b = read_ct(tmp_path, series_id=UID_B)
    assert b.shape == (4, 6, 7) and b.spacing_mm[0] == pytest.approx(1.0)
    np.testing.assert_array_equal(b.values, arr[:4] + 1)
    with pytest.raises(CTFormatError, match="no DICOM series '1.2.3'"):
        read_ct(tmp_path, series_id="1.2.3")


def test_dicom_non_uniform_spacing_names_the_gap(tmp_path):
    arr = _series_array(6)
    z = [0.0, 0.5, 1.0, 2.0, 2.5, 3.0]  # a missing slice between 1.0 and 2.0
    _write_series(tmp_path, arr, (0.5, 0.25, 0.3), (0.0, 0.0, 0.0), UID_A, z_positions=z)
    with pytest.raises(CTFormatError, match="non-uniform slice spacing: gap 1 mm") as exc:
        read_ct(tmp_path)
    assert "101_002.dcm and 101_003.dcm" in str(exc.value)


def test_missing_and_empty(tmp_path):
    with pytest.raises(CTFormatError, match="not found"):
        read_ct(tmp_path / "nope.nrrd")
    with pytest.raises(CTFormatError, match="no DICOM series found"):
        read_ct(tmp_path)
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(CTFormatError, match="unknown CT file type '.txt'"):
        read_ct(tmp_path / "x.txt")
    with pytest.raises(CTFormatError, match="cannot write '.png'"):
        write_ct(_volume(), tmp_path / "ct.png")


def test_nan_and_2d_rejected(tmp_path):
    a = np.full((3, 4, 5), 9858.0, dtype=np.float32)
    a[1, 2, 3] = np.nan
    a[0, 0, 0] = np.inf
    sitk.WriteImage(sitk.GetImageFromArray(a), str(tmp_path / "nan.nrrd"))
    with pytest.raises(CTFormatError, match=r"nan.nrrd: 2 of 60 voxels are NaN or infinite"):
        read_ct(tmp_path / "nan.nrrd")
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((4, 5), np.float32)), str(tmp_path / "2d.mha"))
    with pytest.raises(CTFormatError, match="2d.mha: image is 2D"):
        read_ct(tmp_path / "2d.mha")
    with pytest.raises(CTFormatError, match="non-finite"):
        CTVolume(a, (1, 1, 1))
    with pytest.raises(CTFormatError, match="3D"):
        CTVolume(np.zeros((4, 5)), (1, 1, 1))


# --------------------------------------------------------------------------- resampling


def test_resample_box_matches_reference_and_keeps_integral():
    a = np.random.default_rng(1).random((5, 4, 6))
    sp_in, sp_out = (1.0, 0.5, 0.3), (0.4, 0.7, 0.25)
    fast = resample_box(a, sp_in, sp_out, background=2.0)
    slow = _resample_box_reference(a, sp_in, sp_out, background=2.0)
    assert fast.shape == slow.shape == (13, 3, 8)
    np.testing.assert_allclose(fast, slow, atol=1e-5)
    # exact subdivision keeps the integral
    fine = resample_box(a, (1.0, 1.0, 1.0), (0.5, 0.25, 1.0))
    assert fine.sum() * 0.125 == pytest.approx(a.sum(), rel=1e-6)


# --------------------------------------------------------------------------- simulator

SP = (0.25, 0.25, 0.5)


def _cylinder(radius_mm=20.0, length_mm=20.0, margin_mm=3.0, label=2, cone=False):
    """Labels on the CT grid: a cylinder (or cone) of one tissue along x, axis at y = z = 0."""
    n = int(round(2 * (radius_mm + margin_mm) / SP[0]))
    c = (np.arange(n) - (n - 1) / 2) * SP[0]
    nx = int(round(length_mm / SP[2]))
    x = (np.arange(nx) + 0.5) * SP[2]
    r = np.hypot(c[:, None], c[None, :])
    rad = radius_mm * (1 - 0.5 * x / length_mm) if cone else np.full(nx, radius_mm)
    labels = np.where(r[:, :, None] <= rad[None, None, :], label, 0).astype(np.uint8)
    return LabelVolume(labels, SP, (c[0], c[0], x[0])), c, x, rad


def test_tissue_values_follow_seed_scale():
    v = tissue_values(CTSimParams())
    assert v[2] == 9858.0 and v[0] == 9000.0
    assert v[2] < v[3] < v[4] < v[5] < v[1]
    assert v[4] == pytest.approx(9858 + 0.75 * (10015 - 9858))


def test_adipose_level_within_noise():
    lv, c, _, _ = _cylinder()
    p = CTSimParams(cupping_coeffs=(0.0, 0.0))
    ct = simulate_ct(lv, seed=5, params=p)
    r = np.hypot(c[:, None], c[None, :])
    roi = ct.values[r < 10.0][:, 4:-4]
    sigma = noise_sigma(20.0 * 0.5, 20.0, p)  # mid-depth
    assert abs(roi.mean() - 9858.0) < 4 * sigma / math.sqrt(roi.size)
    assert ct.metadata["slice_axis"] == 2 and ct.metadata["seed"] == 5


def test_cupping_profile_recovered_by_radial_fit():
    lv, c, _, _ = _cylinder()
    p = CTSimParams(psf_fwhm_mm=(0, 0, 0), noise_sigma_chest_wall=0, noise_sigma_nipple=0)
    ct = simulate_ct(lv, seed=0, params=p)
    r = np.hypot(c[:, None], c[None, :])
    inside = r < 0.95 * 20.0
    x = 50.0 * r[inside] / 20.0  # the known geometry, not the simulator's estimate
    for k in (2, 20, 37):
        coeffs = np.polyfit(x, ct.values[:, :, k][inside].astype(np.float64), 2)
        np.testing.assert_allclose(coeffs[0], 0.13, rtol=0.01)
        np.testing.assert_allclose(coeffs[1], -0.64, atol=0.03)
        np.testing.assert_allclose(coeffs[2], 9858.0, atol=0.5)
    # with noise as well: the fit over all slices still returns the coefficients
    noisy = simulate_ct(lv, seed=1, params=dataclasses.replace(p, noise_sigma_nipple=25.0))
    vals = noisy.values[inside].astype(np.float64).mean(axis=1)
    coeffs = np.polyfit(x, vals, 2)
    assert abs(coeffs[0] - 0.13) < 0.004
    assert abs(coeffs[1] + 0.64) < 0.2
    assert abs(coeffs[2] - 9858.0) < 1.0


def test_cupping_scale_breast_vs_slice():
    lv, c, x, rad = _cylinder(cone=True)
    quiet = dict(psf_fwhm_mm=(0, 0, 0), noise_sigma_chest_wall=0, noise_sigma_nipple=0)
    edge = {}
    for mode in ("breast", "slice"):
        ct = simulate_ct(lv, seed=0, params=CTSimParams(cupping_scale=mode, **quiet))
        v = ct.values[:, len(c) // 2, :]  # the line y = 0 of every slice, along z
        edge[mode] = [v[np.abs(c) <= 0.9 * rad[k], k].max() - 9858.0 for k in (2, 36)]
    # slice mode: the same profile in every slice (0.9 of the radius: x = 45)
    x45 = 0.13 * 45**2 - 0.64 * 45
    np.testing.assert_allclose(edge["slice"], [x45, x45], rtol=0.05)
    # breast mode: one profile scaled by the chest-wall radius; the thin slice cups less
    for j, k in enumerate((2, 36)):
        xk = 45.0 * rad[k] / rad[0]
        assert edge["breast"][j] == pytest.approx(0.13 * xk**2 - 0.64 * xk, rel=0.05)
    assert edge["breast"][1] < 0.5 * edge["breast"][0]


def test_noise_rises_towards_chest_wall():
    lv, c, x, _ = _cylinder(length_mm=40.0)
    p = CTSimParams(cupping_coeffs=(0.0, 0.0), psf_fwhm_mm=(0, 0, 0))
    ct = simulate_ct(lv, seed=2, params=p)
    r = np.hypot(c[:, None], c[None, :])
    v = ct.values[r < 15.0]
    near, far = v[:, 2:6], v[:, -6:-2]
    s_near, s_far = near.std(), far.std()
    assert s_near > 1.5 * s_far
    assert s_near == pytest.approx(noise_sigma(x[2:6], 40.0, p).mean(), rel=0.03)
    assert s_far == pytest.approx(noise_sigma(x[-6:-2], 40.0, p).mean(), rel=0.03)
    assert noise_sigma(0.0, 40.0, p) == 50.0 and noise_sigma(40.0, 40.0, p) == 25.0


def _esf_sigma(profile, pos):
    def model(t, lo, hi, t0, s):
        return lo + (hi - lo) * 0.5 * (1 + erf((t - t0) / (math.sqrt(2) * s)))

    popt, _ = curve_fit(model, pos, profile, p0=(profile[0], profile[-1], pos.mean(), 0.3))
    return abs(popt[3])


@pytest.mark.parametrize("sigma", [0.5, 0.85, 2.0])
def test_gaussian_kernel_is_pixel_integrated(sigma):
    w = gaussian_kernel(sigma)
    k = np.arange(len(w)) - len(w) // 2
    assert w.sum() == pytest.approx(1.0) and np.allclose(w, w[::-1])
    # a Gaussian convolved with the pixel box: variance sigma^2 + 1/12 (up to aliasing,
    # ~exp(-2 pi^2 sigma^2): 0.7 % at sigma = 0.5 px)
    assert (w * k * k).sum() == pytest.approx(sigma**2 + 1 / 12, rel=1e-3 if sigma > 0.8 else 0.03)
    # slow reference: numerical integral of the Gaussian over each pixel
    t = np.linspace(-0.5, 0.5, 2001)
    ref = [np.trapezoid(np.exp(-0.5 * ((kk + t) / sigma) ** 2), t) for kk in k]
    np.testing.assert_allclose(w, np.array(ref) / np.sum(ref), atol=1e-6)


def test_blur_matches_gaussian_psf():
    # a block of adipose with planar faces on CT voxel boundaries: no partial volume
    labels = np.zeros((40, 40, 40), np.uint8)
    labels[:, :20, :20] = 2
    lv = LabelVolume(labels, SP, (0.0, 0.0, 0.25))
    p = CTSimParams(cupping_coeffs=(0, 0), noise_sigma_chest_wall=0, noise_sigma_nipple=0)
    ct = simulate_ct(lv, seed=0, params=p)
    y = np.arange(40) * SP[1]
    x = np.arange(40) * SP[2]
    s_y = _esf_sigma(ct.values[20, 8:32, 5].astype(float), y[8:32])
    s_x = _esf_sigma(ct.values[20, 5, 8:32].astype(float), x[8:32])
    fwhm = 2 * math.sqrt(2 * math.log(2))
    assert s_y * fwhm == pytest.approx(0.5, rel=0.005)
    assert s_x * fwhm == pytest.approx(1.0, rel=0.005)
    assert ct.values[20, 5, 5] == pytest.approx(9858.0, abs=1e-2)
    assert ct.values[20, 35, 35] == pytest.approx(9000.0, abs=1e-2)


def test_deterministic_and_inputs_untouched(tmp_path):
    lv, _, _, _ = _cylinder(radius_mm=8.0, length_mm=6.0)
    before = lv.labels.copy()
    p = CTSimParams()
    a = simulate_ct(lv, seed=11, params=p)
    b = simulate_ct(lv, seed=11, params=p)
    c = simulate_ct(lv, seed=12, params=p)
    assert (
        hashlib.sha256(a.values.tobytes()).digest() == hashlib.sha256(b.values.tobytes()).digest()
    )
    assert not np.array_equal(a.values, c.values)
    np.testing.assert_array_equal(lv.labels, before)
    assert p == CTSimParams()
    assert (
        write_ct(a, tmp_path / "a.nrrd").read_bytes()
        == write_ct(b, tmp_path / "b.nrrd").read_bytes()
    )
    with pytest.raises(ValueError, match=r"label values \[9\]"):
        simulate_ct(LabelVolume(np.full((2, 2, 2), 9, np.uint8), SP), seed=0)


@pytest.mark.slow
def test_synthetic_subject_tissue_order():
    from phantomgen.subject.synth import SubjectParams, synthesize

    lv = synthesize(SubjectParams.draw(3, volume_ml=150, glandular_fraction=0.3), 1.0, seed=3)
    ct = simulate_ct(lv, seed=0)
    assert ct.shape == (lv.labels.shape[0] * 4, lv.labels.shape[1] * 4, lv.labels.shape[2] * 2)
    # nearest label per CT voxel (each label voxel covers 4 x 4 x 2 CT voxels)
    near = np.repeat(np.repeat(np.repeat(lv.labels, 4, 0), 4, 1), 2, 2)
    med = {k: float(np.median(ct.values[near == k])) for k in (0, 1, 2, 5)}
    assert abs(med[0] - 9000.0) < 5.0
    assert med[2] < med[5] < med[1]
    # adipose (9858) plus the median cupping of its voxels: measured 10010.7 (10010.6-10010.8
    # for noise seeds 0-2); ±2 is 1.3 % of the 153 the cupping adds
    assert med[2] == pytest.approx(10010.7, abs=2.0)


def test_simulate_ct_file(tmp_path, nested_phantom):
    lv, _, _, _ = _cylinder(radius_mm=6.0, length_mm=5.0, label=1)
    subject = SurfacePhantom(nested_phantom.surfaces, lv, {"kind": "test", "seed": 7})
    write_phantom(subject, tmp_path / "subject")
    out = simulate_ct_file(tmp_path / "subject", tmp_path / "ct" / "CT.nrrd", seed=4)
    assert out == tmp_path / "ct" / "CT.nrrd"
    ct = read_ct(out)
    assert ct.shape == lv.labels.shape
    assert ct.metadata["seed"] == 4 and ct.metadata["subject"]["provenance"]["seed"] == 7
    assert ct.metadata["params"]["adipose"] == 9858.0 and ct.metadata["slice_axis"] == 2
    direct = simulate_ct(lv, seed=4)
    np.testing.assert_array_equal(ct.values, direct.values)
    assert Path(out).stat().st_size > 0


def test_dicom_mixed_slices_rejected(tmp_path):
    arr = _series_array(4)
    _write_series(tmp_path / "a", arr, (0.5, 0.25, 0.3), (0.0, 0.0, 0.0), UID_A)
    # replace one slice by a slice of another size, same series and position
    small = _series_array(4)[:, :5, :6]
    _write_series(tmp_path / "b", small, (0.5, 0.25, 0.3), (0.0, 0.0, 0.0), UID_A)
    (tmp_path / "b" / "101_002.dcm").replace(tmp_path / "a" / "101_002.dcm")
    with pytest.raises(CTFormatError, match="mixes slice sizes"):
        read_ct(tmp_path / "a")
