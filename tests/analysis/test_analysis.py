"""Tests for phantomgen.analysis.realism (power spectrum, β, fractal dimension, ROIs, files)."""

import json

import numpy as np
import pytest

from phantomgen.analysis.realism import (
    DEFAULT_BAND_CYC_PER_MM,
    AnalysisResult,
    analyze,
    analyze_file,
    breast_mask_from_image,
    fit_power_law,
    fractal_dimension,
    load_image,
    nipple_position,
    noise_limited_f_max,
    power_law_texture,
    radial_average,
    radial_hamming_window,
    radial_power_spectrum,
    select_rois,
)

PX = 0.25  # the seed's pitch, mm


@pytest.fixture(scope="module")
def textures():
    return {b: power_law_texture((1024, 1024), b, PX, seed=3) for b in (0.0, 2.0, 3.0, 3.5)}


def half_disc_mask(rows=600, cols=400, radius=None):
    """CC-like breast: a half disc on the chest wall (column 0)."""
    radius = radius or rows // 2 - 10
    y, x = np.mgrid[:rows, :cols]
    return np.hypot(y - rows // 2, x) <= radius


# --- window, spectrum, fit ----------------------------------------------------------------------


def test_radial_hamming_window_form():
    w = radial_hamming_window(150)
    assert w.shape == (150, 150)
    c = 74.5
    y, x = np.mgrid[:150, :150]
    r = np.hypot(y - c, x - c)
    inside = r <= 75
    np.testing.assert_allclose(w[inside], 0.54 + 0.46 * np.cos(np.pi * r[inside] / 75))
    assert np.all(w[~inside] == 0) and w[0, 0] == 0
    np.testing.assert_allclose(w, w.T)
    np.testing.assert_allclose(w, w[::-1, ::-1])
    assert w.max() == pytest.approx(0.54 + 0.46 * np.cos(np.pi * np.hypot(0.5, 0.5) / 75))
    with pytest.raises(ValueError, match="size"):
        radial_hamming_window(1)


def test_radial_average_of_separable_gaussian():
    # exp(-a kx²) exp(-a ky²) is separable and radial: the ring mean is exp(-a ρ²) at ρ̄ ± ring width
    m, df, a = 128, 0.05, 0.8
    k = np.fft.fftfreq(m) * m * df
    spec = np.exp(-a * k[:, None] ** 2) * np.exp(-a * k[None, :] ** 2)
    f, p = radial_average(spec, df)
    assert f.shape == p.shape == (m // 2,)
    assert np.all(np.diff(f) > 0)
    np.testing.assert_allclose(f, df * np.arange(1, m // 2 + 1), atol=0.5 * df)
    # ring-mean of a smooth radial function: exact to second order in the ring width
    np.testing.assert_allclose(p, np.exp(-a * f**2), rtol=0.02, atol=1e-6)


def test_radial_average_stack_matches_single():
    rng = np.random.default_rng(0)
    s = rng.random((3, 32, 32))
    f, p = radial_average(s, 1.0)
    for i in range(3):
        f1, p1 = radial_average(s[i], 1.0)
        np.testing.assert_array_equal(f, f1)
        np.testing.assert_allclose(p[i], p1)


def test_sinusoid_peaks_at_its_frequency():
    px, f0 = 0.1, 1.2  # cycles/mm
    x = np.arange(150) * px
    roi = np.cos(2 * np.pi * f0 * x)[None, :] * np.ones((150, 1))
    f, p = radial_power_spectrum(roi, px)
    assert f[np.argmax(p)] == pytest.approx(f0, abs=1.0 / (256 * px))


def test_white_noise_power_level_and_flatness():
    rng = np.random.default_rng(1)
    x = 2.0 * rng.standard_normal((200, 64, 64))
    for window in (True, False):
        f, p = radial_power_spectrum(x, 0.1, window=window)
        mean = p.mean(axis=0)
        assert f[0] > 0 and f[-1] == pytest.approx(0.5 / 0.1, rel=0.02)  # DC out, Nyquist in
        far = f > 3.0 / (64 * 0.1)
        np.testing.assert_allclose(mean[far], 4.0 * 0.1**2, rtol=0.1)  # σ² Δx², any window


def test_default_padding_is_next_power_of_two_of_twice_the_side():
    f, _ = radial_power_spectrum(np.random.default_rng(0).random((150, 150)), 1.0)
    assert f.size == 256  # pad to 512
    f, _ = radial_power_spectrum(np.random.default_rng(0).random((150, 150)), 1.0, pad_to=150)
    assert f.size == 75


def test_fit_power_law_exact():
    f = np.linspace(0.05, 2.0, 100)
    beta, k, r2 = fit_power_law(f, 7.0 * f**-3.2, 0.1, 1.0)
    assert beta == pytest.approx(3.2) and k == pytest.approx(7.0) and r2 == pytest.approx(1.0)
    assert DEFAULT_BAND_CYC_PER_MM == (0.1, 1.0)


@pytest.mark.parametrize("beta", [2.0, 3.0, 3.5])
def test_recovers_beta_of_power_law_texture(textures, beta):
    r = analyze(textures[beta], PX, breast_mask=np.ones((1024, 1024), bool))
    assert r.beta == pytest.approx(beta, abs=0.15)
    assert r.beta_mean_spectrum == pytest.approx(beta, abs=0.15)
    assert r.fd == pytest.approx(fractal_dimension(r.beta))
    assert len(r.roi_beta) == 10 and r.fit_band == (0.1, 1.0)


def test_white_noise_gives_beta_zero(textures):
    mask = np.ones((1024, 1024), bool)
    r = analyze(textures[0.0], PX, breast_mask=mask, noise_limited=False)
    assert r.beta == pytest.approx(0.0, abs=0.1)
    assert r.beta_mean_spectrum == pytest.approx(0.0, abs=0.1)
    with pytest.raises(ValueError, match="noise-dominated"):
        analyze(textures[0.0], PX, breast_mask=mask)


def test_noise_limited_band_edge_on_an_analytic_spectrum():
    # P = f^-3 + c: anatomy equals noise at f = c^(-1/3), where P = 2 c.
    f = np.linspace(0.01, 0.5 / 0.1, 2000)
    c = 0.5**-3  # crossing at 0.5 cycles/mm
    edge, floor = noise_limited_f_max(f, f**-3 + c, 0.1, f_min=0.1)
    assert floor == pytest.approx(c, rel=5e-3)  # the top band still holds a little f^-3
    assert edge == pytest.approx(0.5, rel=5e-3)
    # Without noise the "floor" is the f^-3 tail itself: the edge stays above half the Nyquist
    # frequency (5 cycles/mm), far above the 1 cycle/mm default f_max.
    free_edge, _ = noise_limited_f_max(f, f**-3, 0.1, f_min=0.1)
    assert free_edge > 2.5


def test_noise_limited_fit_recovers_beta_under_white_noise():
    img = power_law_texture((600, 600), 3.0, 0.17, seed=3)
    rng = np.random.default_rng(4)
    sigma = 0.35 * img.std()
    noisy = img + rng.normal(0.0, sigma, img.shape)
    mask = np.ones(img.shape, bool)
    clean = analyze(img, 0.17, breast_mask=mask, n_rois=6, noise_limited=False)
    cut = analyze(noisy, 0.17, breast_mask=mask, n_rois=6)
    full = analyze(noisy, 0.17, breast_mask=mask, n_rois=6, noise_limited=False)
    assert cut.fit_band[1] < 1.0
    # the floor is the added white noise's flat power σ² Δx² (any window, as above); measured
    # 6 % above it: the top band still holds a little of the f^-3 anatomy
    assert cut.noise_floor == pytest.approx(sigma**2 * 0.17**2, rel=0.1)
    # Noise flattens the fit; cutting the band at anatomy = noise removes part of the bias (the
    # rings just below the edge still hold up to as much noise as anatomy).
    bias_cut = clean.beta_mean_spectrum - cut.beta_mean_spectrum
    bias_full = clean.beta_mean_spectrum - full.beta_mean_spectrum
    assert 0.0 < bias_cut < bias_full - 0.1 and bias_full > 0.5


def test_fractal_dimension_formula():
    assert fractal_dimension(3.0) == 2.5
    assert fractal_dimension(8 - 2 * 2.36) == pytest.approx(2.36)  # Bakic 2002 real mammograms
    np.testing.assert_allclose(fractal_dimension(np.array([2.0, 4.0])), [3.0, 2.0])
    assert isinstance(fractal_dimension(3.17), float)


def test_fit_band_is_limited_by_roi_and_nyquist():
    img = power_law_texture((400, 400), 3.0, 0.085, seed=0)
    mask = np.ones(img.shape, bool)
    r = analyze(img, 0.085, breast_mask=mask, n_rois=2, f_max=50.0, noise_limited=False)
    assert r.fit_band[0] == pytest.approx(3.0 / (150 * 0.085))
    assert r.fit_band[1] == pytest.approx(0.5 / 0.085)


# --- ROIs -------------------------------------------------------------------------------------


def test_nipple_position_is_the_farthest_pixel_from_the_chest_wall():
    mask = half_disc_mask()
    assert nipple_position(mask) == (300, 290)
    assert nipple_position(mask[:, ::-1], chest_wall="right") == (300, 400 - 1 - 290)
    with pytest.raises(ValueError, match="chest_wall"):
        nipple_position(mask, chest_wall="top")


def test_rois_inside_mask_near_nipple_disjoint_and_deterministic():
    mask = half_disc_mask()
    img = np.zeros(mask.shape)
    nip = nipple_position(mask)
    boxes = select_rois(img, mask, nip, n=4, size=100, seed=5, margin_px=10)
    assert boxes.shape == (4, 4) and boxes.dtype == np.int64
    from scipy.ndimage import distance_transform_edt

    inner = distance_transform_edt(mask) > 10
    centres = []
    for r0, c0, r1, c1 in boxes:
        assert r1 - r0 == 100 and c1 - c0 == 100
        assert inner[r0:r1, c0:c1].all()  # fully inside, away from the skin line
        centres.append(((r0 + r1 - 1) / 2, (c0 + c1 - 1) / 2))
    d = np.hypot(*(np.array(centres) - nip).T)
    assert np.all(np.diff(d) >= 0)  # nearest first
    assert d[0] < 150  # just behind the nipple
    assert np.all(np.array(centres)[:, 1] < nip[1])  # behind it (towards the chest wall)
    for i in range(4):  # disjoint
        for j in range(i):
            a, b = boxes[i], boxes[j]
            assert abs(a[0] - b[0]) >= 100 or abs(a[1] - b[1]) >= 100
    np.testing.assert_array_equal(
        boxes, select_rois(img, mask, nip, n=4, size=100, seed=5, margin_px=10)
    )


def test_rois_overlap_only_when_they_must():
    mask = half_disc_mask(300, 200, radius=140)
    boxes = select_rois(np.zeros(mask.shape), mask, nipple_position(mask), n=6, size=100)
    assert len(boxes) == 6
    assert len({tuple(b) for b in boxes}) == 6  # distinct, though some overlap


def test_analyze_on_breast_shaped_image_and_otsu_mask():
    mask = half_disc_mask()
    tex = power_law_texture(mask.shape, 3.0, PX, seed=1)
    img = np.where(mask, 2.0 + 0.1 * tex, 0.0)
    auto = breast_mask_from_image(img)
    np.testing.assert_array_equal(auto, mask)
    r = analyze(img, PX, n_rois=3, roi_size=100)
    r2 = analyze(img, PX, breast_mask=mask, n_rois=3, roi_size=100)
    np.testing.assert_array_equal(r.roi_boxes, r2.roi_boxes)
    for r0, c0, r1, c1 in r.roi_boxes:
        assert mask[r0:r1, c0:c1].all()
    assert isinstance(r, AnalysisResult)
    with pytest.raises(AttributeError):
        r.beta = 0
    with pytest.raises(ValueError):
        r.roi_beta[0] = 0
    json.dumps(r.to_dict())


# --- bad inputs -------------------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    img = np.random.default_rng(0).random((100, 100))
    ones = np.ones(img.shape, bool)
    with pytest.raises(ValueError, match="larger than the image"):
        analyze(img, 0.1, breast_mask=ones)
    with pytest.raises(ValueError, match="larger than the image"):
        select_rois(img, ones, (50, 99), size=150)
    with pytest.raises(ValueError, match="empty"):
        analyze(img, 0.1, breast_mask=np.zeros(img.shape, bool), roi_size=50)
    bad = img.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        analyze(bad, 0.1, breast_mask=ones, roi_size=50)
    with pytest.raises(ValueError, match="non-finite"):
        radial_power_spectrum(bad[:50, :50], 0.1)
    with pytest.raises(ValueError, match="square"):
        radial_power_spectrum(img[:50, :40], 0.1)
    with pytest.raises(ValueError, match="pixel_mm"):
        analyze(img, 0.0, breast_mask=ones, roi_size=50)
    with pytest.raises(ValueError, match="shape"):
        analyze(img, 0.1, breast_mask=ones[:50], roi_size=50)
    small = np.zeros(img.shape, bool)
    small[40:60, 40:60] = True
    with pytest.raises(ValueError, match="no 50 × 50 ROI fits"):
        select_rois(img, small, (50, 59), size=50)
    with pytest.raises(ValueError, match="band"):
        fit_power_law(np.array([1.0, 2.0, 3.0]), np.ones(3), 10.0, 20.0)
    with pytest.raises(ValueError, match="f_min < f_max"):
        fit_power_law(np.array([1.0, 2.0, 3.0]), np.ones(3), 2.0, 1.0)


# --- files ------------------------------------------------------------------------------------


def test_load_image_formats(tmp_path):
    from PIL import Image

    a = (np.arange(60 * 40).reshape(60, 40) * 17 % 65535).astype(np.uint16)
    np.save(tmp_path / "a.npy", a)
    Image.fromarray(a).save(tmp_path / "a.png")
    Image.fromarray(a).save(tmp_path / "a.tif")
    Image.fromarray(a.astype(np.float32)).save(tmp_path / "f.tif")
    for name in ("a.npy", "a.png", "a.tif", "f.tif"):
        img, mm = load_image(tmp_path / name)
        assert mm is None and img.dtype == np.float64
        np.testing.assert_array_equal(img, a)
    with pytest.raises(ValueError, match="unsupported image type"):
        (tmp_path / "a.txt").write_text("x")
        load_image(tmp_path / "a.txt")
    with pytest.raises(ValueError, match="no such image"):
        load_image(tmp_path / "missing.npy")
    np.save(tmp_path / "v.npy", np.zeros(5))
    with pytest.raises(ValueError, match="2-D"):
        load_image(tmp_path / "v.npy")


def test_dicom_without_pydicom_fails_at_use(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_pydicom(name, *args, **kwargs):
        if name == "pydicom":
            raise ImportError("no pydicom")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pydicom)
    (tmp_path / "x.dcm").write_bytes(b"\0" * 200)
    with pytest.raises(ImportError, match="pip install pydicom"):
        load_image(tmp_path / "x.dcm")


def test_analyze_file_writes_json_and_png(tmp_path):
    mask = half_disc_mask()
    img = np.where(mask, 1000 + 50 * power_law_texture(mask.shape, 3.0, PX, seed=2), 0)
    np.save(tmp_path / "mammo.npy", img)
    with pytest.raises(ValueError, match="--pixel-mm"):
        analyze_file(tmp_path / "mammo.npy")
    doc = analyze_file(
        tmp_path / "mammo.npy", pixel_mm=PX, out_dir=tmp_path / "out", n_rois=3, roi_size=100
    )
    png = (tmp_path / "out" / "analysis.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    # the texture's β is 3 by construction: measured 2.91 from 3 ROIs of 100 px
    # (test_recovers_beta_of_power_law_texture: ±0.15 from 10 ROIs of 150 px)
    assert doc["beta"] == pytest.approx(3.0, abs=0.2)
    saved = json.loads((tmp_path / "out" / "analysis.json").read_text())
    assert saved["beta"] == pytest.approx(doc["beta"])
    assert saved["pixel_mm_source"] == "argument" and saved["n_rois"] == 3
    assert saved["fd"] == pytest.approx((8 - saved["beta"]) / 2)
