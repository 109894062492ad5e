"""A general cupping / bias field (adipose_field_fit) and the glandular level from the
histogram's glandular mode (glandular_level): known fields and known levels recovered."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from phantomgen.subject import segment as sg
from phantomgen.subject.segment.classify import glandular_level
from phantomgen.subject.segment.scatter import adipose_cupping_fit, adipose_field_fit

SP = (1.0, 1.0, 1.0)
GLAND = 100.0  # adipose 0, gland 100: the glandular-adipose contrast is 100


def _two_tissue(seed=0, n=120, ns=24, gland_share=0.25):
    """Slices of shrinking radius (50 -> 30 mm) about a drifting centre, adipose 0 with
    blobs of gland (100) inside; breast mask, noise-free values and the gland mask."""
    rng = np.random.default_rng(seed)
    i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(ns), indexing="ij")
    rad = 50.0 - 20.0 * k / (ns - 1)
    ci, cj = 60.0 + 0.2 * k, 58.0 - 0.1 * k
    d = np.hypot(i - ci, j - cj)
    breast = d < rad
    tex = ndimage.gaussian_filter(rng.standard_normal((n, n, ns)), (4, 4, 2))
    inner = d < rad - 6.0
    thr = np.quantile(tex[inner], 1.0 - gland_share)
    gland = inner & (tex > thr)
    clean = np.where(gland, GLAND, 0.0)
    clean = ndimage.gaussian_filter(clean, (0.7, 0.7, 0.7)) * breast
    return breast, clean, gland, (i, j, k)


def _field(kind, grid, centre=(75.0, 45.0), scale=60.0):
    """A known additive field about an off-centre point (mm): ``"poly"`` 60 (r/scale)²,
    ``"exp"`` 80 (exp(r/λ) − 1)/(exp(1/λ) − 1) of r/scale, λ = 0.35."""
    i, j, _ = grid
    u = np.hypot(i - centre[0], j - centre[1]) / scale
    if kind == "poly":
        return 60.0 * u**2
    return 80.0 * np.expm1(u / 0.35) / np.expm1(1.0 / 0.35)


def _residual(corrected, clean, breast, gland, level):
    """rms and 99th percentile of |corrected − clean − level| over adipose voxels deeper
    than 3 mm (in plane), the noise removed by the caller's noise-free comparison."""
    depth = ndimage.distance_transform_edt(breast, sampling=(1.0, 1.0, 1e6))
    deep_fat = breast & ~ndimage.binary_dilation(gland, iterations=2) & (depth > 3.0)
    r = corrected[deep_fat] - clean[deep_fat] - level
    return float(np.sqrt(np.mean(r**2))), float(np.percentile(np.abs(r), 99))


@pytest.mark.parametrize("kind", ["poly", "exp"])
def test_off_centre_field_is_removed(kind):
    breast, clean, gland, grid = _two_tissue()
    field = _field(kind, grid) * breast
    noise = 3.0 * np.random.default_rng(1).standard_normal(breast.shape)
    v = (clean + field + noise).astype(np.float32)
    v0 = v.copy()
    out, info = adipose_field_fit(v, breast, spacing_mm=SP, margin_px=8, stride=1)
    assert np.array_equal(v, v0)  # input not modified
    # the same volume without noise, corrected by the same field: the field's residual
    corr_clean = (clean + field).astype(np.float32) - (v - out)
    rms, p99 = _residual(corr_clean, clean, breast, gland, 0.0)
    off = float(np.median((corr_clean - clean)[breast & ~gland]))
    rms, p99 = _residual(corr_clean, clean, breast, gland, off)
    # the field spans 0 .. 60 (poly) / 0 .. 80+ (exp) over the breast (contrast 100,
    # noise 3); measured rms 0.15 / 0.30, p99 0.44 / 1.14
    assert rms < {"poly": 0.5, "exp": 1.0}[kind]
    assert p99 < {"poly": 1.5, "exp": 3.0}[kind]
    # the adipose level: the corrected adipose at the breast's centre (0 + the field there)
    assert abs(info["adipose_level"] - off) < 1.5
    assert 2.0 < np.median(info["adipose_sigma"]) < 4.5
    assert info["fallbacks"] == []
    # the radial profile about each slice's centroid cannot follow it (why the field):
    # measured rms 15.2 / 19.7
    out_r, _ = adipose_cupping_fit(v, breast, spacing_mm=SP, margin_px=8, stride=1)
    corr_r = (clean + field).astype(np.float32) - (v - out_r)
    off_r = float(np.median((corr_r - clean)[breast & ~gland]))
    rms_r, _ = _residual(corr_r, clean, breast, gland, off_r)
    assert rms_r > 10.0 * rms


def test_dense_breast_field_is_removed():
    # 60 % of the interior gland: adipose lies mostly near the edge
    breast, clean, gland, grid = _two_tissue(seed=2, gland_share=0.6)
    field = _field("poly", grid) * breast
    noise = 3.0 * np.random.default_rng(3).standard_normal(breast.shape)
    v = (clean + field + noise).astype(np.float32)
    out, info = adipose_field_fit(v, breast, spacing_mm=SP, margin_px=8, stride=1)
    corr_clean = (clean + field).astype(np.float32) - (v - out)
    off = float(np.median((corr_clean - clean)[breast & ~gland]))
    rms, p99 = _residual(corr_clean, clean, breast, gland, off)
    assert rms < 1.0 and p99 < 3.0  # measured 0.32 / 0.92 (the radial fit: 14.8 / 44.3)
    assert abs(info["adipose_level"] - off) < 2.0


def test_field_fit_on_a_tiny_breast_lowers_the_degree():
    breast, clean, _, _ = _two_tissue(n=120, ns=24)
    small = np.zeros_like(breast)
    small[50:66, 50:66, :2] = True
    v = (clean + 2.0 * np.random.default_rng(0).standard_normal(clean.shape)).astype(np.float32)
    out, info = adipose_field_fit(v, small, spacing_mm=SP, margin_px=0, stride=1)
    assert (
        info["fallbacks"] and "too few for plane / slice degree" in info["fallbacks"][0]["failed"]
    )
    assert info["field"]["plane_degree"] < 4
    assert info["adipose_level"] is not None
    assert np.array_equal(out[~small], v[~small])  # only breast voxels change


def test_field_fit_without_samples_reports_failure():
    b = np.zeros((20, 20, 3), bool)
    b[8:12, 8:12, 0] = True
    v = np.zeros(b.shape, np.float32)
    out, info = adipose_field_fit(v, b, spacing_mm=SP)  # nothing deeper than 2 mm
    assert info["adipose_level"] is None and "breast voxels sampled" in info["failed"]
    assert np.array_equal(out, v)


def _histogram_sample(seed=0, skin_share=0.006):
    """Interior values with known levels: adipose 0 (70 %), FGT-25 25, FGT-75 75,
    glandular 100, σ 3, and a skin remnant at 170 that moves the 0.995 quantile."""
    rng = np.random.default_rng(seed)
    n = 400_000
    parts = [
        (0.0, 0.70),
        (25.0, 0.12),
        (75.0, 0.07),
        (100.0, 0.11 - skin_share),
        (170.0, skin_share),
    ]
    x = np.concatenate([m + 3.0 * rng.standard_normal(int(n * f)) for m, f in parts])
    return rng.permutation(x)


def test_glandular_level_is_the_glandular_mode_not_the_skin():
    x = _histogram_sample()
    q = float(np.quantile(x, 0.995))
    assert q > 160  # the quantile rule would take the skin
    g, info = glandular_level(x, adipose_level=0.0, sigma=3.0)
    assert abs(g - 100.0) < 0.5  # measured 99.997
    assert info["fallback"] is None and info["method"].startswith("glandular mode")
    assert info["quantile_level"] == pytest.approx(q)
    # any affine scale: the same level in the new units
    a, b = 0.37, -1234.5
    g2, _ = glandular_level(a * x + b, adipose_level=b, sigma=3.0 * a)
    assert abs(g2 - (a * g + b)) < 0.05


def test_glandular_level_prefers_the_fully_glandular_mode_over_fgt75():
    x = _histogram_sample(skin_share=0.0)
    g, _ = glandular_level(x, adipose_level=0.0, sigma=3.0)
    assert abs(g - 100.0) < 0.5  # measured 99.986


def test_glandular_level_without_a_mode_falls_back_to_the_quantile():
    rng = np.random.default_rng(4)
    # adipose and a flat partial-volume ramp up to 100: no glandular peak
    x = np.concatenate([3.0 * rng.standard_normal(300_000), rng.uniform(0, 100, 30_000)])
    g, info = glandular_level(x, adipose_level=0.0, sigma=3.0)
    assert g == pytest.approx(float(np.quantile(x, 0.995)))
    assert info["fallback"] is not None and "no glandular mode" in info["fallback"]


def test_params_accept_the_new_methods():
    p = sg.SegmentParams(scatter_method="adipose_field", glandular_method="quantile")
    assert p.scatter_method == "adipose_field"
    with pytest.raises(ValueError, match="scatter_method"):
        sg.SegmentParams(scatter_method="field")
