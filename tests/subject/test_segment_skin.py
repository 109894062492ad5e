"""The skin from the CT's own depth profile (phantomgen.subject.segment.skin): the blurred
slab's closed form, the per-depth medians, the thickness on synthetic CTs with a known skin
and blur, invariance under affine intensity scales, and the pipeline's fallback."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.special import ndtr

from phantomgen.subject import segment as sg
from phantomgen.subject.ctvolume import CTVolume
from phantomgen.subject.segment.evaluation import dice
from phantomgen.subject.segment.kernels import _depth_3d
from phantomgen.subject.segment.skin import (
    depth_array_border_inside,
    depth_profile,
    fit_skin_profile,
    fov_padding,
    skin_from_profile,
    slab_profile,
)

H, HS = 0.25, 0.5  # in-plane and slice spacing (mm)


def _capped_cylinder(skin_mm, sigma_mm, *, noise=0.01, seed=0, radius=15.0, length=12.0):
    """A breast-like capped cylinder (slice axis 2, chest wall at slice 0) with a skin of
    ``skin_mm`` over adipose: levels air 0, skin 1.2, adipose 1; each voxel the mean of
    4³ sub-samples of the sharp labels (partial volume), then a Gaussian blur of
    ``sigma_mm`` and white noise.  Returns (values, breast, depth, true skin)."""
    n, ns, sub = int(2 * (radius + 3) / H), int((length + 3) / HS), 4
    off = (np.arange(sub) + 0.5) / sub - 0.5
    c = (np.arange(n) - n / 2 + 0.5) * H
    x = (np.arange(ns) + 0.5) * HS

    def depth_at(a, b, e):
        yy, zz = c[:, None, None] + a * H, c[None, :, None] + b * H
        return np.minimum(radius - np.sqrt(yy**2 + zz**2), length - (x[None, None, :] + e * HS))

    v = np.zeros((n, n, ns))
    for a in off:
        for b in off:
            for e in off:
                d = depth_at(a, b, e)
                v += np.where(d < 0, 0.0, np.where(d < skin_mm, 1.2, 1.0))
    v /= sub**3
    v = ndimage.gaussian_filter(v, (sigma_mm / H, sigma_mm / H, sigma_mm / HS), mode="nearest")
    v += np.random.default_rng(seed).normal(0.0, noise, v.shape)
    breast = v > 0.5
    depth = _depth_3d(breast, (H, H, HS), max_mm=5.0)
    d_c = depth_at(0.0, 0.0, 0.0)
    return v, breast, depth, (d_c >= 0) & (d_c < skin_mm)


def test_slab_profile_is_the_blurred_step_profile():
    # slow reference: the sharp profile on a fine grid convolved with a sampled Gaussian
    dx = 0.001
    x = np.arange(-4.0, 8.0, dx)
    sharp = np.where(x < 0.3, 0.1, np.where(x < 0.3 + 1.4, 1.3, 1.0))
    sig = 0.35
    k = np.arange(-6 * sig, 6 * sig + dx, dx)
    g = np.exp(-0.5 * (k / sig) ** 2)
    ref = np.convolve(sharp, g / g.sum(), mode="same")
    keep = (x > -1.5) & (x < 5.0)
    got = slab_profile(x[keep], 0.1, 1.3, 1.0, 0.3, 1.4, sig)
    assert np.max(np.abs(got - ref[keep])) < 2e-3
    # a thick slab: half-way between the levels at both edges
    assert slab_profile(0.3, 0.1, 1.3, 1.0, 0.3, 5.0, 0.2) == pytest.approx(0.7, abs=1e-9)
    assert slab_profile(5.3, 0.1, 1.3, 1.0, 0.3, 5.0, 0.2) == pytest.approx(1.15, abs=1e-9)
    # closed form at one point
    d, s0 = 0.9, 0.4
    want = 0.1 + 1.2 * ndtr((d - 0.3) / s0) - 0.3 * ndtr((d - 1.7) / s0)
    assert slab_profile(d, 0.1, 1.3, 1.0, 0.3, 1.4, s0) == pytest.approx(want, rel=1e-12)


def test_depth_profile_equals_a_plain_per_bin_median():
    rng = np.random.default_rng(3)
    shape = (20, 18, 16)
    breast = rng.random(shape) < 0.8
    depth = (rng.random(shape) * 3.0).astype(np.float32)
    v = rng.normal(0.0, 1.0, shape)
    b0, d0, v0 = breast.copy(), depth.copy(), v.copy()
    pr = depth_profile(v, breast, depth, bin_mm=0.25, max_mm=2.5, min_count=40)
    assert np.array_equal(breast, b0) and np.array_equal(depth, d0) and np.array_equal(v, v0)
    sel = breast & (depth <= 2.5)
    bins = np.floor(depth[sel] / 0.25).astype(int)
    want_d, want_m, want_n = [], [], []
    for k in range(int(bins.max()) + 1):
        m = bins == k
        if m.sum() >= 40:
            want_d.append(depth[sel][m].astype(np.float64).mean())
            want_m.append(np.median(v[sel][m]))
            want_n.append(int(m.sum()))
    assert np.array_equal(pr["count"], want_n)
    np.testing.assert_allclose(pr["median"], want_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pr["depth_mm"], want_d, rtol=1e-9)


@pytest.mark.parametrize(
    ("skin_mm", "sigma_mm", "tol_t"),
    [(1.5, 0.25, 0.06), (2.5, 0.4, 0.06), (1.0, 0.2, 0.06), (0.8, 0.35, 0.15)],
)
def test_thickness_of_a_blurred_skin_is_the_true_one(skin_mm, sigma_mm, tol_t):
    v, breast, depth, truth = _capped_cylinder(skin_mm, sigma_mm)
    skin, info = skin_from_profile(v, breast, depth, air=0.0, adipose=1.0)
    assert info["ok"] and info["failed"] is None
    # measured: 1.449, 2.452, 0.965, 0.685 mm (the thin skin under a blur of almost half
    # its thickness trades thickness for contrast: its boundary, below, stays right)
    assert info["thickness_mm"] == pytest.approx(skin_mm, abs=tol_t)
    # the boundary on the depth map's scale: the true thickness plus the surface's depth
    # (between 0 and one voxel for a mask cut half-way between air and tissue)
    assert info["surface_mm"] == pytest.approx(0.5 * H, abs=0.5 * H)
    assert info["boundary_mm"] == pytest.approx(skin_mm + 0.5 * H, abs=0.1)
    # contrast 0.2 of the air-adipose difference, as made (measured 0.196, 0.201, 0.181;
    # the thin skin 0.26)
    assert info["contrast"] == pytest.approx(0.2, abs=0.07 if skin_mm < 1 else 0.025)
    if skin_mm / sigma_mm >= 6:  # the blur where the skin resolves it (box voxel added;
        # measured 0.233, 0.400; the 1 mm skin gives 0.144 for 0.213: sigma is loose)
        assert info["sigma_mm"] == pytest.approx(np.hypot(sigma_mm, H / np.sqrt(12)), rel=0.15)
    # against the skin at the voxel centres: measured 0.982, 0.985, 0.971; 0.843 for the
    # 0.8 mm skin, three voxels thick, whose blurred outer edge moves the mask by a voxel
    assert dice(skin, truth) >= (0.82 if skin_mm < 1 else 0.96)
    # the midpoint crossing alone (no blur model) is biased for the thin, blurred skin
    if skin_mm < 1 and sigma_mm > 0.3:
        assert info["half_depth_mm"] - info["boundary_mm"] > 0.2


@pytest.mark.parametrize(("a", "b"), [(1000.0, -1000.0), (0.02, 0.19), (4.0, 9000.0)])
def test_estimate_does_not_depend_on_the_intensity_scale(a, b):
    v, breast, depth, _ = _capped_cylinder(1.5, 0.3)
    _, ref = skin_from_profile(v, breast, depth, air=0.0, adipose=1.0)
    _, got = skin_from_profile(a * v + b, breast, depth, air=b, adipose=a + b)
    for key in ("thickness_mm", "boundary_mm", "surface_mm", "sigma_mm", "contrast"):
        assert got[key] == pytest.approx(ref[key], abs=1e-6)
    assert got["skin"] == pytest.approx(a * ref["skin"] + b, rel=1e-6)
    assert got["tissue"] == pytest.approx(a * ref["tissue"] + b, rel=1e-6)


def test_no_skin_layer_is_a_failure_that_says_why():
    v, breast, depth, _ = _capped_cylinder(1.5, 0.3)
    flat = np.where(v > 1.0, 1.0, v)  # the skin as dark as the adipose
    skin, info = skin_from_profile(flat, breast, depth, air=0.0, adipose=1.0)
    assert skin is None and not info["ok"]
    assert "contrast" in info["failed"]
    few = fit_skin_profile(np.arange(5.0), np.ones(5), air=0.0, adipose=1.0)
    assert not few["ok"] and "bins" in few["failed"]
    flat_levels = fit_skin_profile(np.arange(20.0), np.ones(20), air=1.0, adipose=1.0)
    assert not flat_levels["ok"] and "air-adipose" in flat_levels["failed"]


def test_pipeline_records_the_profile_or_the_texture_fallback():
    rng = np.random.default_rng(0)
    n, ns = 64, 24
    i, j = np.mgrid[:n, :n]
    r = np.sqrt((i - n / 2 + 0.5) ** 2 + (j - n / 2 + 0.5) ** 2) * 0.5  # mm
    radius = np.linspace(14.0, 7.0, ns)[None, None, :]
    depth = radius - r[:, :, None]
    base = np.where(depth < 0, 9000.0, np.where(depth < 1.5, 10068.0, 9858.0))
    v = ndimage.gaussian_filter(base, (0.6, 0.6, 0.3)) + rng.normal(0.0, 8.0, base.shape)
    ct = CTVolume(v.astype(np.float32), (0.5, 0.5, 1.0), metadata={"slice_axis": 2})
    res = sg.segment_volume(ct, sg.SegmentParams(surfaces=False))
    rec = res.record["skin"]
    assert rec["requested"] == "profile" and rec["method"] == "profile"
    assert rec["estimate"]["thickness_mm"] == pytest.approx(1.5, abs=0.25)
    assert rec["voxels"] == int(np.count_nonzero(res.labels.labels == 1))
    assert not any(f["step"] == "skin_definition" for f in res.record.get("fallbacks", []))
    # no skin brighter than the adipose: the seed's texture rule, recorded as a fallback
    flat = np.where(base == 10068.0, 9858.0, base)
    v2 = ndimage.gaussian_filter(flat, (0.6, 0.6, 0.3)) + rng.normal(0.0, 8.0, base.shape)
    ct2 = CTVolume(v2.astype(np.float32), (0.5, 0.5, 1.0), metadata={"slice_axis": 2})
    res2 = sg.segment_volume(ct2, sg.SegmentParams(surfaces=False))
    assert res2.record["skin"]["method"] == "texture"
    fb = [f for f in res2.record["fallbacks"] if f["step"] == "skin_definition"]
    assert len(fb) == 1 and "skin_from_profile" in fb[0]["failed"]
    assert "texture" in fb[0]["used"]
    # asked for the texture rule: no fallback, no estimate
    res3 = sg.segment_volume(ct, sg.SegmentParams(surfaces=False, skin_method="texture"))
    assert res3.record["skin"]["method"] == "texture"
    assert res3.record["skin"]["estimate"] is None


def test_unknown_skin_method_is_refused():
    with pytest.raises(sg.SegmentationError, match="skin_method"):
        sg.SegmentParams(skin_method="thick")


def test_a_breast_cut_by_the_array_border_has_no_skin_on_the_cut():
    v, breast, depth, truth = _capped_cylinder(1.5, 0.25)
    cut = slice(40, None)  # the array now starts 7 mm inside the cylinder's side (axis 0)
    b, vc, t = breast[cut], v[cut], truth[cut]
    assert b[0].any()
    d_air = _depth_3d(b, (H, H, HS), max_mm=5.0)  # the border counted as air
    d_in = depth_array_border_inside(b, (H, H, HS), max_mm=5.0)
    assert depth_array_border_inside(breast, (H, H, HS), max_mm=5.0) is None  # not cut
    # away from the cut the two depths agree; on the cut face only the border one is 0-ish
    far = np.zeros(b.shape, bool)
    far[int(6.0 / H) :] = True
    assert np.array_equal(d_in[far & b & (d_in <= 5.0)], d_air[far & b & (d_in <= 5.0)])
    assert d_air[0][b[0]].max() <= H + 1e-6 and np.median(d_in[0][b[0]]) > 3.0
    skin, info = skin_from_profile(vc, b, d_in, air=0.0, adipose=1.0)
    assert info["thickness_mm"] == pytest.approx(1.5, abs=0.06)
    deep_on_cut = b[0] & (np.asarray(d_in[0]) > 3.0)
    assert deep_on_cut.any() and not skin[0][deep_on_cut].any()
    assert dice(skin, t) >= 0.96


def test_a_padded_field_of_view_is_no_air():
    v, breast, _, truth = _capped_cylinder(1.5, 0.25)
    k = 24  # crop: each slice's inscribed circle (radius 12 mm) now cuts the 15 mm cylinder
    v, truth = v[k:-k, k:-k].copy(), truth[k:-k, k:-k]
    n = v.shape[0]
    c = (np.arange(n) - n / 2 + 0.5) * H
    outside = (c[:, None] ** 2 + c[None, :] ** 2 > (n * H / 2) ** 2)[:, :, None]
    v = np.where(outside, -3.0, v)  # a scanner's constant outside its reconstruction circle
    pad = fov_padding(v, (H, H, HS))
    assert pad is not None and np.array_equal(pad, np.broadcast_to(outside, v.shape))
    assert fov_padding(v + np.where(outside, np.arange(v.shape[2]) * 1e-3, 0), (H, H, HS)) is None
    b = v > 0.5
    d = depth_array_border_inside(b, (H, H, HS), max_mm=5.0, not_air=pad)
    assert d is not None
    skin, info = skin_from_profile(v, b, d, air=0.0, adipose=1.0)
    assert info["thickness_mm"] == pytest.approx(1.5, abs=0.06)
    # no skin along the circle where the cylinder is cut (its true skin lies outside)
    on_cut = b & ndimage.binary_dilation(np.broadcast_to(outside, v.shape)) & ~truth
    assert on_cut.sum() > 1000 and not (skin & on_cut).any()
    assert dice(skin, truth & b) >= 0.96
