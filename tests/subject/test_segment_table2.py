"""The seed's Table 2 (ROI noise vs denoising iterations) on a constructed noisy volume."""

from __future__ import annotations

import numpy as np
import pytest

from phantomgen.subject import segment as sg


def _noisy_cylinder(n=64, ns=14, radius=29.0, sigma=30.0, seed=0):
    i, j = np.mgrid[:n, :n]
    disk = (i - n / 2 + 0.5) ** 2 + (j - n / 2 + 0.5) ** 2 <= radius**2
    breast = np.repeat(disk[:, :, None], ns, axis=2)
    rng = np.random.default_rng(seed)
    clean = np.where(breast, 9858.0, 9000.0)
    clean = clean + np.where(breast, 20.0 * np.sin(i / 5.0)[:, :, None], 0.0)  # "texture"
    v = (clean + rng.normal(0.0, sigma, clean.shape)).astype(np.float32)
    return v, breast, clean.astype(np.float32)


def test_roi_positions_inside_the_mask_one_per_slice_and_seeded():
    _, breast, _ = _noisy_cylinder()
    sp = (0.25, 0.25, 0.5)
    rois = sg.roi_positions(breast, n_rois=10, roi_px=20, margin_mm=1.0, spacing_mm=sp, seed=3)
    assert len(rois) == 10 and len({q["slice"] for q in rois}) == 10
    # spread: first and last qualifying slices (all qualify here) are used
    assert rois[0]["slice"] == 0 and rois[-1]["slice"] == breast.shape[2] - 1
    inner = sg._inplane_edt(breast, sp[:2]) > 1.0
    for q in rois:
        assert inner[q["i0"] : q["i0"] + 20, q["j0"] : q["j0"] + 20, q["slice"]].all()
    assert rois == sg.roi_positions(
        breast, n_rois=10, roi_px=20, margin_mm=1.0, spacing_mm=sp, seed=3
    )
    with pytest.raises(ValueError, match="ROI"):
        sg.roi_positions(breast, n_rois=10, roi_px=60, margin_mm=1.0, spacing_mm=sp)


def test_roi_noise_table_falls_with_iterations_and_matches_numpy_at_zero():
    v, breast, clean = _noisy_cylinder()
    before = v.copy()
    sp = (0.25, 0.25, 0.5)
    kw = dict(n_rois=10, roi_px=20, margin_mm=1.0, spacing_mm=sp, seed=5)
    sigma = np.full(v.shape[2], 30.0)
    t = sg.roi_noise_table(v, breast, noise_sigma=sigma, reference=clean, **kw)
    np.testing.assert_array_equal(v, before)
    assert t["iterations"] == [0, 10, 40]
    # 0 iterations: a direct numpy std of the chosen ROIs
    rois = sg.roi_positions(breast, **kw)
    assert t["rois"] == rois
    direct = [
        np.std(v[q["i0"] : q["i0"] + 20, q["j0"] : q["j0"] + 20, q["slice"]].astype(np.float64))
        for q in rois
    ]
    np.testing.assert_allclose(t["roi_std"][0], direct, rtol=1e-12)
    assert t["mean"][0] == pytest.approx(np.mean(direct), rel=1e-12)
    assert t["sd"][0] == pytest.approx(np.std(direct, ddof=1), rel=1e-12)
    # noise 30 on a texture of std 20 / sqrt(2) = 14.1: sqrt(30^2 + 14.1^2) = 33.2
    assert 31.0 < t["mean"][0] < 35.5
    # monotone 0 -> 10 -> 40; the diffusion damps the (smooth) texture too, so the
    # 40-iteration value ends below the noise-free ROI std
    m = t["mean"]
    assert m[0] > m[1] > m[2] > 0.5 * t["reference_mean"]
    assert t["relative"][0] == 1.0
    assert t["relative"][1] < 0.75 and t["relative"][2] < t["relative"][1]
    assert 10.0 < t["reference_mean"] < 15.0
    # denoised minus the noise-free volume: the added 30 at 0 iterations, then the noise
    # left plus the texture the diffusion took (measured 30.3, 3.15, 3.29: not monotone)
    r = t["residual_mean"]
    assert 27.0 < r[0] < 33.0 and max(r[1], r[2]) < 0.2 * r[0]
    # the incremental run (10, then 30 more) equals 40 iterations from the start
    u40 = sg.denoise_pde(v, iterations=40, noise_sigma=sigma, spacing_mm=sp)
    np.testing.assert_array_equal(sg.roi_std(u40, rois, 20), t["roi_std"][2])
