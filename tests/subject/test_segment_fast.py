"""The chunked / cropped kernels of phantomgen.subject.segment against the whole-volume computations
they replace (bit-for-bit: the benchmark's labels must not change)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from phantomgen.subject import segment as sg


def _blobs(shape, smooth, level, seed):
    rng = np.random.default_rng(seed)
    return ndimage.gaussian_filter(rng.random(shape), smooth) > level


@pytest.mark.parametrize("slice_axis", [0, 1, 2])
def test_denoise_chunks_give_the_same_bits(slice_axis):
    rng = np.random.default_rng(0)
    shape = [23, 19, 17]
    v = (rng.normal(9900, 50, shape) + 200 * (rng.random(shape) > 0.7)).astype(np.float32)
    sig = rng.uniform(20, 50, shape[slice_axis])
    sp = [0.25, 0.25, 0.25]
    sp[slice_axis] = 0.5
    kw = dict(iterations=3, noise_sigma=sig, spacing_mm=sp, slice_axis=slice_axis)
    one = sg.denoise_pde(v, chunk=1000, **kw)  # a single chunk: the whole-volume update
    for chunk in (1, 2, 5, 16):
        np.testing.assert_array_equal(sg.denoise_pde(v, chunk=chunk, **kw), one)
    ref = sg._denoise_reference(v.astype(np.float64), kappa=2.0, **kw)
    np.testing.assert_allclose(one, ref, rtol=0, atol=0.05)  # float32 vs float64 loops


def test_fill_holes_inplane_matches_scipy():
    for seed in range(6):
        m = _blobs((31, 27, 5), (1.5, 1.5, 0), 0.5, seed)
        want = ndimage.binary_fill_holes(m, structure=sg._inplane_structure(1))
        np.testing.assert_array_equal(sg._fill_holes_inplane(m), want)
    ring = np.zeros((9, 9, 2), bool)
    ring[2:7, 2:7] = True
    ring[4, 4, 0] = False  # a hole in slice 0 only
    assert sg._fill_holes_inplane(ring)[4, 4, 0]
    assert not sg._fill_holes_inplane(np.zeros((4, 4, 1), bool)).any()


def test_inplane_edt_and_within_match_the_padded_whole_slice_transform():
    for seed, sp in ((0, (0.25, 0.25)), (1, (0.25, 0.3)), (2, (0.5, 0.5))):
        m = _blobs((40, 33, 4), (2, 2, 0), 0.5, seed)
        m[:, :, 0] = False  # an empty slice
        m[:, :, 1] = True  # a full slice (the image border is the nearest background)
        full = np.stack(
            [
                ndimage.distance_transform_edt(np.pad(m[:, :, k], 1), sampling=sp)[1:-1, 1:-1]
                for k in range(m.shape[2])
            ],
            axis=2,
        ).astype(np.float32)
        np.testing.assert_array_equal(sg._inplane_edt(m, sp), full)
        for r in (0.3, 1.0, 2.6):
            want = np.stack(
                [
                    ndimage.distance_transform_edt(np.pad(~m[:, :, k], 1), sampling=sp)[
                        1:-1, 1:-1
                    ].astype(np.float32)
                    <= r
                    for k in range(m.shape[2])
                ],
                axis=2,
            )
            np.testing.assert_array_equal(sg._inplane_within(m, r, sp), want)


def test_windowed_depth_is_exact_up_to_its_limit():
    sp = (0.25, 0.25, 0.5)
    for seed in range(4):
        m = _blobs((37, 41, 19), (3, 3, 1.5), 0.45, seed)
        full = sg._depth_3d(m, sp)
        for max_mm, chunk in ((0.5, 7), (1.5, 3), (3.0, 48)):
            d = sg._depth_3d(m, sp, max_mm=max_mm, chunk=chunk)
            near = full <= max_mm
            np.testing.assert_array_equal(d[near], full[near])
            assert (d[~near] > max_mm).all()
    assert not sg._depth_3d(np.zeros((5, 5, 3), bool), sp, max_mm=1.0).any()


def test_local_std_and_skin_mask_chunks():
    rng = np.random.default_rng(3)
    v = (rng.normal(9900, 30, (29, 31, 11)) + 150 * _blobs((29, 31, 11), (2, 2, 0), 0.5, 4)).astype(
        np.float32
    )
    c = float(np.median(v[::7, ::7, ::3]))
    whole = sg._local_std_block(v, 3.0, c)
    for chunk in (1, 4, 16):
        np.testing.assert_array_equal(sg.local_std(v, 3.0, chunk=chunk), whole)
    # against the definition (population std over the disk, edge replicated)
    n = sg._disk_count(3.0)
    x = v.astype(np.float64) - c
    s1 = sg._disk_sum_reference(x, 3.0)
    s2 = sg._disk_sum_reference(x * x, 3.0)
    np.testing.assert_allclose(whole, np.sqrt(np.maximum(s2 / n - (s1 / n) ** 2, 0)), rtol=1e-5)
    e = rng.random((17, 19, 3)) > 0.93
    np.testing.assert_array_equal(sg._disk_any(e, 2.5), sg._disk_sum_reference(e, 2.5) > 0.5)
    b = _blobs((29, 31, 11), (4, 4, 0), 0.45, 5)
    ref = sg.skin_mask(v, b, chunk=1000)
    for chunk in (1, 3):
        np.testing.assert_array_equal(sg.skin_mask(v, b, chunk=chunk), ref)


@pytest.mark.parametrize("max_px", [1, 3, 5])
def test_ladder_fill_candidates_and_chunks_match_the_reference(max_px):
    m = _blobs((36, 33, 4), (1.2, 1.2, 0), 0.56, max_px)
    fast, info = sg.ladder_fill(m, max_ladder_px=max_px, chunk=3, return_info=True)
    slow = np.stack(
        [sg._ladder_reference(m[:, :, k], max_px, sg.LADDER_ANGLES_DEG) for k in range(m.shape[2])],
        axis=2,
    )
    np.testing.assert_array_equal(fast, slow)
    assert info["filled"] == int((slow & ~m).sum())
    for sa in (0, 1):
        mm = np.moveaxis(m, 2, sa)
        np.testing.assert_array_equal(
            sg.ladder_fill(mm, max_ladder_px=max_px, slice_axis=sa, chunk=2),
            np.moveaxis(fast, 2, sa),
        )


def test_island_shapes_of_a_subset_equal_the_full_measurement():
    m = _blobs((40, 40, 3), (1, 1, 0), 0.55, 7)
    lab, n = ndimage.label(m, structure=sg._inplane_structure(2))
    full = sg.island_shapes(lab, n)
    only = np.zeros(n + 1, bool)
    only[1::3] = True
    part = sg.island_shapes(lab, n, only=only)
    for key in ("area", "eccentricity", "major", "centroid", "direction", "slice"):
        np.testing.assert_array_equal(part[key][only], full[key][only])


def test_volumetric_pass_equals_the_planes_as_strided_views():
    m = _blobs((30, 34, 22), (1, 1, 1), 0.56, 8)
    got, info = sg.volumetric_pass(m, return_info=True)
    # the same steps on the moved-axis views, no contiguous copies
    want = sg.fill_isolated(m)
    ref_info: dict = {}
    for ax in (0, 1):
        want = sg._plane_pass(
            want,
            island_px=0,
            do_bridge=True,
            ecc=0.85,
            area=30.0,
            line=20.0,
            ladder=3,
            slice_axis=ax,
            info=ref_info,
            tag=f"axis{ax}",
        )
    np.testing.assert_array_equal(got, want)
    assert info == ref_info
    assert got.flags["C_CONTIGUOUS"]


def test_subtract_profile_and_radius_map_rows():
    rng = np.random.default_rng(9)
    b = _blobs((70, 45, 3), (5, 5, 0), 0.45, 9)
    v = rng.normal(9900, 20, b.shape).astype(np.float32)
    r, cu, cv = sg._radius_map(b, (0.25, 0.25))
    u = 0.25 * np.arange(70)
    w = 0.25 * np.arange(45)
    want_r = np.sqrt((u[:, None, None] - cu) ** 2 + (w[None, :, None] - cv) ** 2).astype(np.float32)
    np.testing.assert_array_equal(r, want_r)
    coef = np.array([0.13, -0.64, 9858.0])
    corr = (np.polyval(coef, r) - coef[-1]).astype(np.float32)
    np.testing.assert_array_equal(
        sg._subtract_profile(v, b, r, coef), np.where(b, v - corr, v).astype(np.float32)
    )
