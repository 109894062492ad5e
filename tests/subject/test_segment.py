"""Tests of phantomgen.subject.segment: each step on constructed arrays with known answers, fast
kernels against slow references, and one small simulate_ct -> segment run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage
from skimage.filters import threshold_isodata

from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.phantom import glandular_fraction
from phantomgen.subject import segment as sg
from phantomgen.subject.ctsim import CTSimParams, simulate_ct
from phantomgen.subject.ctvolume import CTVolume, write_ct
from phantomgen.subject.synth import SubjectParams, synthesize_phantom

# the end-to-end segmentation of a simulated CT (about a minute): the slow tier
pytestmark = pytest.mark.slow


def _disk(n, r, c=None):
    c = (n / 2 - 0.5, n / 2 - 0.5) if c is None else c
    i, j = np.mgrid[:n, :n]
    return (i - c[0]) ** 2 + (j - c[1]) ** 2 <= r * r


# --------------------------------------------------------------------------- kernels


def test_disk_sum_matches_loop_reference():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(13, 11, 3))
    for r in (1.0, 2.5, 4.0):
        fast = sg.disk_sum(a, r, chunk=2)
        slow = sg._disk_sum_reference(a, r)
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-10)
    assert sg._disk_count(6) == 113  # MATLAB strel('disk', 6, 0) / the ball's footprint


def test_denoise_vectorised_matches_loop_reference_and_keeps_input():
    rng = np.random.default_rng(1)
    v = rng.normal(9900.0, 50.0, size=(5, 6, 4))
    v[:, :3] += 150.0  # an edge
    before = v.copy()
    sigma = np.array([50.0, 45.0, 40.0, 35.0])
    kw = dict(iterations=3, kappa=2.0, noise_sigma=sigma, spacing_mm=(0.25, 0.25, 0.5))
    fast = sg.denoise_pde(v, **kw)
    slow = sg._denoise_reference(v, **kw)
    assert fast.dtype == np.float64
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(v, before)
    # also with the slice axis first
    fast0 = sg.denoise_pde(
        np.moveaxis(v, 2, 0), slice_axis=0, **{**kw, "spacing_mm": (0.5, 0.25, 0.25)}
    )
    np.testing.assert_allclose(np.moveaxis(fast0, 0, 2), slow, atol=1e-9)


def test_denoise_reduces_noise_and_conserves_mean():
    rng = np.random.default_rng(2)
    v = rng.normal(9858.0, 50.0, size=(40, 40, 20)).astype(np.float32)
    out = sg.denoise_pde(v, iterations=10, kappa=2.0, noise_sigma=50.0, spacing_mm=(1, 1, 1))
    assert out.dtype == np.float32
    assert float(out.std()) < 0.3 * float(v.std())
    assert abs(float(out.mean()) - float(v.mean())) < 0.05  # insulated: flux conserves the sum


def test_estimate_noise_sigma():
    rng = np.random.default_rng(3)
    sig = np.linspace(50, 25, 8)
    v = 9858.0 + rng.standard_normal((80, 80, 8)) * sig
    est = sg.estimate_noise_sigma(v, np.ones(v.shape, bool))
    np.testing.assert_allclose(est, sig, rtol=0.06)


def test_bridge_matches_reference_and_joins_one_pixel_gap():
    rng = np.random.default_rng(4)
    m = rng.random((20, 20)) < 0.3
    fast = sg.bridge(m[:, :, None])[:, :, 0]
    np.testing.assert_array_equal(fast, sg._bridge_reference(m))
    two = np.zeros((5, 7), bool)
    two[2, 1:3] = True
    two[2, 4:6] = True
    out = sg.bridge(two[:, :, None])[:, :, 0]
    assert out[2, 3] and out.sum() == 5 + 2  # the gap, and the diagonal-free ends above/below
    # a single island gets nothing
    one = np.zeros((5, 5), bool)
    one[1:4, 1:4] = True
    one[2, 2] = False
    np.testing.assert_array_equal(sg.bridge(one[:, :, None])[:, :, 0], one)


def test_fill_isolated():
    m = np.ones((5, 5, 1), bool)
    m[2, 2, 0] = False
    m[0, 0, 0] = False
    out = sg.fill_isolated(m)
    assert out[2, 2, 0] and not out[0, 0, 0]


def test_remove_small_islands_under_five_pixels():
    m = np.zeros((20, 20, 2), bool)
    m[1:3, 1:3, 0] = True  # 4 px: removed
    m[10, 10:15, 0] = True  # 5 px: kept
    m[5:7, 5:7, 1] = True  # 4 px in another slice: removed
    m[15, 2, 1] = m[16, 3, 1] = m[17, 4, 1] = m[18, 5, 1] = m[19, 6, 1] = True  # 8-connected 5
    out = sg.remove_small_islands(m, 5)
    assert out[:, :, 0].sum() == 5 and out[10, 12, 0]
    assert out[:, :, 1].sum() == 5 and out[17, 4, 1]
    # islands are per slice: a column through slices is not one island
    col = np.zeros((5, 5, 6), bool)
    col[2, 2, :] = True
    assert not sg.remove_small_islands(col, 5).any()


# --------------------------------------------------------------------------- connection


def test_ellipsoidal_connection_closes_gap_of_elongated_island_only():
    m = np.zeros((60, 60, 2), bool)
    # slice 0: a thin line (area 10, eccentric) pointing at a big block 12 px away
    m[30, 10:20, 0] = True
    m[20:40, 32:45, 0] = True
    # slice 1: a round island (area 9) at the same gap
    m[29:32, 17:20, 1] = True
    m[20:40, 32:45, 1] = True
    out, info = sg.ellipsoidal_connection(
        m, eccentricity=0.85, max_area_px=50, line_px=20, return_info=True
    )
    assert out[30, 20:32, 0].all()  # the gap along the line's axis is filled
    assert out[:, :, 0].sum() == m[:, :, 0].sum() + 12
    np.testing.assert_array_equal(out[:, :, 1], m[:, :, 1])  # round: untouched
    assert info == {"candidates": 1, "joined": 1}
    # too far: a gap beyond line_px is not closed
    far = np.zeros((60, 80, 1), bool)
    far[30, 5:15, 0] = True
    far[20:40, 40:50, 0] = True
    np.testing.assert_array_equal(sg.ellipsoidal_connection(far, line_px=20), far)


def test_island_shapes_match_skimage_regionprops():
    from skimage.measure import label, regionprops

    rng = np.random.default_rng(5)
    m = rng.random((30, 30)) < 0.45
    lab = label(m, connectivity=2)
    sh = sg.island_shapes(lab[:, :, None], int(lab.max()))
    for rp in regionprops(lab):
        if rp.area < 3:
            continue
        k = rp.label
        assert sh["area"][k] == rp.area
        # skimage has no +1/12 pixel term; compare the moments-based quantities loosely
        assert abs(sh["major"][k] - rp.axis_major_length) < 0.5


def test_ladder_fill_known_gap_and_reference():
    m = np.zeros((20, 20, 1), bool)
    m[5:15, 2:8, 0] = True
    m[5:15, 11:17, 0] = True  # gap of 3 columns (8, 9, 10)
    out = sg.ladder_fill(m, max_ladder_px=5)
    assert out[5:15, 8:11, 0].all()
    assert not out[:5, 8:11, 0].any() and not out[15:, 8:11, 0].any()
    # a gap longer than the ladder is not filled
    assert not sg.ladder_fill(m, max_ladder_px=2)[5:15, 8:11, 0].any()
    # a concavity of one island is not (distinct islands only)
    u = np.zeros((12, 12, 1), bool)
    u[2:10, 2:4, 0] = u[2:10, 7:9, 0] = u[8:10, 2:9, 0] = True
    np.testing.assert_array_equal(sg.ladder_fill(u, max_ladder_px=5), u)
    rng = np.random.default_rng(6)
    r = rng.random((18, 18)) < 0.15
    np.testing.assert_array_equal(
        sg.ladder_fill(r[:, :, None], max_ladder_px=4)[:, :, 0],
        sg._ladder_reference(r, 4, sg.LADDER_ANGLES_DEG),
    )


# --------------------------------------------------------------------------- masks, scatter


def _cylinder_ct(n=120, ns=6, radius_px=50, noise=0.0, cupping=(0.0, 0.0), seed=0):
    """Uniform adipose cylinder along the slice axis, optional cupping a r² + b r (r in mm)."""
    h = 0.25
    disk = _disk(n, radius_px)
    i, j = np.mgrid[:n, :n]
    r_mm = np.hypot(i - (n / 2 - 0.5), j - (n / 2 - 0.5)) * h
    cup = cupping[0] * r_mm**2 + cupping[1] * r_mm
    v = np.where(disk, 9858.0 + cup, 9000.0)[:, :, None].repeat(ns, axis=2)
    v = v + np.random.default_rng(seed).normal(0, noise, v.shape) if noise else v
    return v.astype(np.float32), disk[:, :, None].repeat(ns, axis=2), (h, h, 0.5)


def test_scatter_correction_removes_injected_quadratic_cupping():
    a, b = 0.13, -0.64  # per mm (the seed's numbers read with r in mm)
    v, mask, sp = _cylinder_ct(cupping=(a, b), noise=3.0)
    out, info = sg.scatter_correction(v, mask, spacing_mm=sp, margin_px=2, quantile=0.02)
    c2, c1, _ = info["coeffs_mm"]
    assert abs(c2 - a) < 0.015 and abs(c1 - b) < 0.25
    inner = mask & (sg._inplane_edt(mask, sp[:2]) > 1.0)
    resid = out[inner] - np.median(out[inner])
    assert float(np.abs(resid).max()) < 20.0  # cupping at the edge was 0.13*156 - 8 = 195
    assert float(np.std(out[inner])) < 4.0
    np.testing.assert_array_equal(out[~mask], v[~mask])  # air untouched
    # the seed's minimum works as well without noise
    v0, _, _ = _cylinder_ct(cupping=(a, b))
    _, info0 = sg.scatter_correction(v0, mask, spacing_mm=sp, margin_px=2, quantile=0.0)
    np.testing.assert_allclose(info0["coeffs_mm"][:2], [a, b], atol=0.02)


def _cone_ct(dense, n=120, ns=10, noise=3.0, cupping=(0.5, -1.0), level=9858.0, seed=0):
    """Slices of shrinking radius (a breast from chest wall to nipple), fat shell, gland core.

    Gland (+60 and +157) fills the core of radius R - 12 px; in the dense case 85 % of the
    core, in the fatty case 15 %, with the rest adipose; a known cupping a r² + b r (mm)."""
    rng = np.random.default_rng(seed)
    h = 0.25
    i, j = np.mgrid[:n, :n]
    c = n / 2 - 0.5
    r_mm = np.hypot(i - c, j - c) * h
    v = np.full((n, n, ns), 9000.0)
    breast = np.zeros((n, n, ns), bool)
    gland = np.zeros((n, n, ns), bool)
    frac = 0.85 if dense else 0.15
    for k in range(ns):
        rad = 55 - 4 * k  # px
        disk = r_mm <= rad * h
        core = r_mm <= (rad - 12) * h
        # gland patches: smoothed random field thresholded to the wanted fraction
        f = rng.normal(size=(n, n))
        f = ndimage.gaussian_filter(f, 2.0)
        g = core & (f > np.quantile(f[core], 1 - frac))
        val = np.where(g, level + np.where(f > np.quantile(f[core], 1 - frac / 3), 157, 60), level)
        v[:, :, k] = np.where(disk, val + cupping[0] * r_mm**2 + cupping[1] * r_mm, 9000.0)
        breast[:, :, k] = disk
        gland[:, :, k] = g
    v += rng.normal(0, noise, v.shape)
    return v.astype(np.float32), breast, gland, r_mm, (h, h, 0.5)


def test_adipose_cupping_fit_recovers_cupping_and_level_dense_and_fatty():
    a, b, level = 0.5, -1.0, 9858.0
    for dense in (True, False):
        v, breast, gland, r_mm, sp = _cone_ct(dense, cupping=(a, b), level=level)
        out, info = sg.adipose_cupping_fit(v, breast, spacing_mm=sp, margin_px=2, stride=1)
        rr = r_mm[breast[:, :, 0]]
        true = a * rr**2 + b * rr
        found = np.polyval(info["coeffs_mm"], rr) - info["coeffs_mm"][-1]
        assert np.max(np.abs(found - true)) < 4.0, dense  # the cupping reaches 70 at the edge
        assert abs(info["adipose_level"] - level) < 2.0, dense
        sig = np.asarray(info["adipose_sigma"])
        assert np.all((sig > 1.5) & (sig < 4.5)), dense  # the noise below the level: 3
        fat = breast & ~gland & (sg._inplane_edt(breast, sp[:2]) > 0.5)
        assert abs(float(np.median(out[fat])) - level) < 2.0
        np.testing.assert_array_equal(out[~breast], v[~breast])  # air untouched


def test_threshold_signal_adipose_fit_rule():
    rng = np.random.default_rng(9)
    # 70 % adipose (9858, sigma 3), 30 % fully glandular (10015): G - A = 157
    x = np.r_[rng.normal(9858, 3, 7000), rng.normal(10015, 3, 3000)].astype(np.float32)
    v = x.reshape(100, 100, 1).repeat(3, axis=2)
    region = np.ones(v.shape, bool)
    sig = sg.threshold_signal(
        v, region, rule="adipose_fit", adipose_level=9858.0, k_sigma=3, moving_average=1
    )
    # the glandular term (0.125 * ~157 = 19.6) exceeds 3 sigma (9)
    np.testing.assert_allclose(sig["raw"], 9858 + 0.125 * (sig["glandular_level"] - 9858))
    assert abs(sig["glandular_level"] - 10015) < 10
    np.testing.assert_allclose(sig["sigma"], 3.0, rtol=0.1)
    # a large noise sigma takes over
    sig2 = sg.threshold_signal(
        v, region, rule="adipose_fit", adipose_level=9858.0, adipose_sigma=10.0, k_sigma=3
    )
    np.testing.assert_allclose(sig2["raw"], 9888.0)
    with pytest.raises(ValueError, match="adipose_level"):
        sg.threshold_signal(v, region, rule="adipose_fit")


def test_group_quantile():
    keys = np.array([3, 1, 3, 1, 1, 7])
    x = np.array([5.0, 2.0, 1.0, 9.0, 4.0, 0.5])
    u, q0, c = sg.group_quantile(keys, x, 0.0)
    np.testing.assert_array_equal(u, [1, 3, 7])
    np.testing.assert_array_equal(q0, [2.0, 1.0, 0.5])
    np.testing.assert_array_equal(c, [3, 2, 1])
    _, q5, _ = sg.group_quantile(keys, x, 0.5)
    np.testing.assert_array_equal(q5, [4.0, 1.0, 0.5])


def test_breast_mask_of_a_disk_and_errors():
    v, mask, sp = _cylinder_ct(noise=20.0)
    m, t = sg.breast_mask(v, spacing_mm=sp, opening_px=20)
    assert 9300 < t < 9600
    assert sg.dice(m, mask) > 0.995
    # a small blob (radius 5 px < opening 20) far from the breast is removed
    v2 = v.copy()
    v2[5:10, 5:10, :] = 9858.0
    m2, _ = sg.breast_mask(v2, spacing_mm=sp)
    assert not m2[5:10, 5:10].any()
    # the default pre-threshold follows the CT's levels: the same mask 5000 lower; a number
    # is a CT number of the CT's own scale
    m3, t3 = sg.breast_mask(v - 5000.0, spacing_mm=sp, opening_px=20)
    np.testing.assert_array_equal(m3, m)
    assert t3 == pytest.approx(t - 5000.0, abs=0.01)
    with pytest.raises(ValueError, match="pre-threshold"):
        sg.breast_mask(v - 5000.0, prethreshold=8000.0, spacing_mm=sp)
    with pytest.raises(ValueError, match="constant"):
        sg.breast_mask(np.full((10, 10, 3), 9858.0), spacing_mm=sp)


def test_skin_mask_of_disk_with_shell():
    n, R, t = 120, 50, 6  # skin shell 6 px thick
    disk = _disk(n, R)
    inner = _disk(n, R - t)
    v = np.where(disk, np.where(inner, 9858.0, 10068.0), 9000.0)
    v = v[:, :, None].repeat(4, axis=2).astype(np.float32)
    mask = disk[:, :, None].repeat(4, axis=2)
    sp = (0.25, 0.25, 0.5)
    depth = np.repeat(sg._inplane_edt(mask, sp[:2]), 1, axis=2)  # in-plane depth, no chest wall
    sm = sg.skin_mask(v, mask, depth_mm=depth, spacing_mm=sp)
    shell = disk & ~inner
    assert sm[:, :, 0][shell].all()  # the whole shell is inside the mask
    assert not sm[:, :, 0][~disk].any()  # and no air
    # the mask reaches about radius + dilation (12 px) inside the breast, not the centre
    assert not sm[:, :, 0][_disk(n, R - 14)].any()
    assert sm[:, :, 0][disk & ~_disk(n, R - 10)].all()


def test_define_skin_and_rim():
    dense = np.zeros((10, 10, 1), bool)
    dense[1:3, :, 0] = True  # bright band near the top edge
    dense[6, 6, 0] = True  # gland inside
    skin_m = np.zeros_like(dense)
    skin_m[:4] = True
    breast = np.ones_like(dense)
    breast[0] = False
    depth = np.broadcast_to(np.arange(10, dtype=np.float32)[:, None, None] * 0.25, dense.shape)
    skin, fgt = sg.define_skin(dense, skin_m, breast, depth, rim_mm=0.0)
    assert skin[1:3].all() and skin.sum() == 20
    assert fgt[6, 6, 0] and fgt.sum() == 1
    skin2, _ = sg.define_skin(dense, skin_m, breast, depth, rim_mm=0.3)  # depth 0.25 row too
    assert skin2.sum() == 20  # row 1 is already skin


# --------------------------------------------------------------------------- histogram


def test_threshold_signal_isodata_matches_skimage_and_smoothing():
    rng = np.random.default_rng(7)
    ns = 30
    v = np.empty((40, 40, ns), np.float32)
    truth = []
    for k in range(ns):
        frac = 0.2 + 0.01 * k
        n_g = int(frac * 1600)
        x = np.r_[rng.normal(9858, 10, 1600 - n_g), rng.normal(10015, 10, n_g)]
        v[:, :, k] = x.reshape(40, 40)
        truth.append(threshold_isodata(x.astype(np.float64), nbins=4096))
    region = np.ones(v.shape, bool)
    sig = sg.threshold_signal(v, region, rule="isodata", moving_average=1, keep_first=ns)
    np.testing.assert_allclose(sig["raw"], truth, atol=1.0)
    assert np.allclose(sig["applied"], sig["smoothed"])  # all slices kept from the average
    sig2 = sg.threshold_signal(v, region, rule="isodata", moving_average=7, keep_first=10)
    x = np.arange(ns)
    fit = np.polyval(np.polyfit(x, sig2["smoothed"], 2), x)
    np.testing.assert_allclose(sig2["applied"][10:], fit[10:], atol=1e-6)
    np.testing.assert_allclose(sig2["applied"][:10], sig2["smoothed"][:10])
    # adipose_mode: the adipose peak + k sigma (sigma 10)
    sig3 = sg.threshold_signal(v, region, rule="adipose_mode", k_sigma=3, moving_average=1)
    np.testing.assert_allclose(sig3["raw"], 9858 + 30, atol=8)
    assert abs(np.mean(sig3["raw"]) - 9888) < 2
    # dense slices (FGT outnumbers adipose): still the adipose peak
    dense = np.r_[rng.normal(9858, 6, 4000), rng.normal(9900, 6, 6000)].astype(np.float32)
    vd = dense.reshape(100, 100, 1).repeat(2, axis=2)
    sig4 = sg.threshold_signal(vd, np.ones(vd.shape, bool), rule="adipose_mode", k_sigma=3)
    np.testing.assert_allclose(sig4["raw"], 9858 + 18, atol=4)


def test_classify_slices_uses_each_slices_threshold():
    v = np.zeros((2, 2, 3), np.float32)
    v[:] = np.array([1.0, 2.0, 3.0])
    out = sg.classify_slices(v, np.ones(v.shape, bool), [0.5, 2.5, 2.5])
    assert out[:, :, 0].all() and not out[:, :, 1].any() and out[:, :, 2].all()


# --------------------------------------------------------------------------- FGT levels


def test_fgt_levels_quantile_reproduces_known_fractions():
    rng = np.random.default_rng(8)
    x = rng.normal(9950, 40, 100_000)
    lab, edges = sg.fgt_levels(x, method="quantile")
    frac = np.bincount(lab, minlength=6)[3:] / x.size
    np.testing.assert_allclose(frac, [0.5, 0.25, 0.25], atol=1e-3)
    assert edges == sorted(edges)


def test_fgt_levels_value_split_of_a_known_histogram():
    # uniform 0..100 plus nothing else: equal-width segments = equal counts (25 % each)
    x = np.linspace(0, 100, 40_001)
    lab, edges = sg.fgt_levels(x, method="value")
    np.testing.assert_allclose(edges, [25.0, 50.0, 75.0], atol=0.5)
    frac = np.bincount(lab, minlength=6)[3:] / x.size
    np.testing.assert_allclose(frac, [0.5, 0.25, 0.25], atol=0.01)
    # three tissue levels 9897 / 9976 / 10015 with weights 50/25/25 %: the value split
    # puts 9897 in the first two segments, 9976 in the third, 10015 in the fourth
    y = np.r_[np.full(500, 9897.0), np.full(250, 9976.0), np.full(250, 10015.0)]
    lab2, _ = sg.fgt_levels(y + np.linspace(-3, 3, 1000), method="value")
    assert (lab2[:500] == 3).all() and (lab2[500:750] == 4).all() and (lab2[750:] == 5).all()


def test_fgt_levels_level_split_follows_the_data_mix():
    # the simulator's classes (A = 9858, G = 10015: fgt25 9897, fgt75 9976, fgt100 10015) in
    # a dense mix 13/7/80 %: the level split recovers it, the equal-count split cannot
    a, g = 9858.0, 10015.0
    y = np.r_[np.full(130, 9897.0), np.full(70, 9976.0), np.full(800, 10015.0)]
    y = y + np.linspace(-15, 15, y.size) % 30 - 15  # spread each class by ±15
    lab, edges = sg.fgt_levels(y, method="level", adipose_level=a, glandular_level=g)
    np.testing.assert_allclose(edges, [a + 0.5 * (g - a)] * 2 + [a + 0.875 * (g - a)])
    np.testing.assert_array_equal(np.bincount(lab, minlength=6)[3:], [130, 70, 800])
    quart, _ = sg.fgt_levels(y, method="quantile")
    assert np.bincount(quart, minlength=6)[5] == 250
    with pytest.raises(ValueError, match="adipose and glandular levels"):
        sg.fgt_levels(y, method="level")


def test_evaluate_and_truth_on_grid():
    from phantomgen.core.phantom import LabelVolume

    t = np.zeros((4, 4, 4), np.uint8)
    t[1:3, 1:3, 1:3] = 5
    tv = LabelVolume(t, (1.0, 1.0, 1.0), (0.5, 0.5, 0.5))
    fine = sg.truth_on_grid(tv, (8, 8, 8), (0.5, 0.5, 0.5), (0.25, 0.25, 0.25))
    assert fine.sum() == 5 * 64 and fine[2:6, 2:6, 2:6].all()
    ev = sg.evaluate(fine, fine)
    assert ev["dice"]["fgt"] == 1.0 and ev["glandular_fraction"]["difference_pp"] == 0.0


def test_scale_rule():
    assert sg.scale_length(20, (0.25, 0.25)) == 20
    assert sg.scale_length(20, (0.5, 0.5)) == 10
    assert sg.scale_area(50, (0.5, 0.5)) == 12.5
    assert sg.scale_length(20, (0.25, 0.5), (0.25, 0.5)) == 20


def test_params_validation():
    with pytest.raises(ValueError, match="threshold_rule"):
        sg.SegmentParams(threshold_rule="otsu")
    with pytest.raises(ValueError, match="fgt_split"):
        sg.SegmentParams(fgt_split="x")
    with pytest.raises(ValueError, match="scatter_method"):
        sg.SegmentParams(scatter_method="x")


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def small_subject():
    p = SubjectParams.draw(3, volume_ml=200.0, glandular_fraction=0.25)
    phantom = synthesize_phantom(p, 1.0, seed=3)
    ct = simulate_ct(phantom.label_volume, seed=4, params=CTSimParams(spacing_mm=(0.5, 0.5, 1.0)))
    return phantom, ct


def test_end_to_end_small_subject(small_subject, tmp_path):
    phantom, ct = small_subject
    before = ct.values.copy()
    steps = []
    # 40 iterations: scaled by the rule (0.25/0.5)^2 to 10 on this grid; the simulator's
    # noise per voxel does not fall with the coarser voxel, so the default's 2 are too few
    res = sg.segment_volume(
        ct,
        sg.SegmentParams(surfaces=False, denoise_iterations=40),
        truth=phantom.label_volume,
        progress=lambda name, done, total: steps.append((name, done, total)),
    )
    np.testing.assert_array_equal(ct.values, before)
    ev = res.record["evaluation"]
    d = ev["dice"]
    assert d["breast"] > 0.97
    assert d["fgt"] > 0.90  # measured 0.922 (0.908 with the earlier adipose_mode default)
    assert d["skin"] > 0.70  # measured 0.772; 1.5 mm skin is 3 voxels on this grid
    # measured -0.55 with the level FGT split (+2.96 with the quartile split: FGT volume +11 %
    # on this coarse grid, all of it counted at the split's fixed mix)
    assert abs(ev["glandular_fraction"]["difference_pp"]) < 2.0
    sc = res.record["scatter_correction"]
    # the default since the family of test CTs: the smooth adipose field (measured 9861.1)
    assert sc["method"] == "adipose_field" and abs(sc["adipose_level"] - 9858) < 6
    assert steps[0] == ("denoise", 0, 13) and steps[-1] == ("done", 13, 13)
    assert set(res.record["timings"]) >= {"denoise_s", "volumetric_s", "total_s"}
    assert len(res.record["threshold_signal"]["applied"]) == ct.shape[2]
    assert res.labels.labels.shape == ct.shape
    assert glandular_fraction(res.labels.labels) == res.record["result"]["glandular_fraction"]


def test_segment_file_writes_subject_folder(small_subject, tmp_path):
    phantom, ct = small_subject
    ct_path = write_ct(ct, tmp_path / "ct.nrrd")
    truth_dir = tmp_path / "truth"
    write_phantom(phantom, truth_dir)
    out = tmp_path / "subject"
    rec = sg.segment_file(
        ct_path, out, truth=truth_dir, surface_voxel_mm=1.0, denoise_iterations=40
    )
    doc = json.loads((out / "segmentation.json").read_text())
    assert doc["evaluation"]["dice"]["breast"] == rec["evaluation"]["dice"]["breast"]
    assert doc["truth"] == str(truth_dir)
    ph = read_phantom(out)  # validates the surfaces
    assert [s.name for s in ph.surfaces][:2] == ["breast", "interior"]
    assert ph.label_volume.labels.shape == ct.shape
    assert ph.provenance["source"] == str(ct_path)
    assert ph.provenance["software"]["phantomgen"]
    with pytest.raises(ValueError, match="unknown segmentation parameter"):
        sg.segment_file(ct_path, out, denoise_iters=3)


def test_bad_inputs():
    v = np.full((20, 20, 5), 9858.0, np.float32)
    with pytest.raises(ValueError, match="slice axis"):
        sg.segment_volume(CTVolume(v, (0.25, 0.25, 0.5)))
    with pytest.raises(ValueError, match="constant"):
        sg.segment_volume(CTVolume(v, (0.25, 0.25, 0.5), metadata={"slice_axis": 2}))
    with pytest.raises(ValueError, match="no separate air and tissue peaks"):
        sg.segment_volume(
            CTVolume(np.linspace(0, 100, v.size).reshape(v.shape), (0.25, 0.25, 0.5)),
            slice_axis=2,
        )
