"""The family of scanner-like breast CTs (phantomgen.subject.ctfamily): numbers, not smoke."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import ndimage
from scipy.optimize import curve_fit
from scipy.special import ndtr
from skimage.measure import marching_cubes, mesh_surface_area

from phantomgen.core.phantom import glandular_fraction
from phantomgen.subject.ctfamily import (
    ANATOMIES,
    CUPPING_MODELS,
    NOISE_PROFILES,
    SCALES,
    CTCase,
    CTFamilyError,
    cupping_profile,
    family,
    make_case,
    tissue_mu,
)

FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


def _case(**kw):
    """A small superquadric breast at 1 mm voxels, no artefacts (override with kw)."""
    base = dict(
        case_id="t",
        anatomy="superquadric",
        volume_ml=60.0,
        glandular_fraction=0.2,
        skin_mm=2.0,
        spacing_mm=(1.0, 1.0, 1.0),
        scale="mu_cm",
        margin_mm=4.0,
        fgt_scale_mm=6.0,
    )
    base.update(kw)
    return CTCase(**base)


def _mu(ct_values, case, mus):
    """Back from the case's scale to μ (cm⁻¹), the inverse of the closed form."""
    w, a = mus["water"], mus["air"]
    v = np.asarray(ct_values, dtype=np.float64)
    hu = {
        "hu": v,
        "hu1000": v - 1000.0,
        "hu10000": v - 10000.0,
        "dicom": case.rescale_slope * v + case.rescale_intercept,
    }
    if case.scale == "mu_cm":
        return v
    return w + hu[case.scale] * (w - a) / 1000.0


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("anatomy", ANATOMIES)
def test_same_seed_same_bytes(anatomy):
    kw = dict(
        anatomy=anatomy,
        volume_ml=100.0,
        label_voxel_mm=1.5,
        cupping="poly",
        cupping_strength=1.0,
        noise="correlated",
        noise_sigma=0.2,
        psf_fwhm_mm=(1.0, 1.0, 2.0),
        scale="hu10000",
    )
    c = _case(**kw)
    a = make_case(c, 3)
    b = make_case(c, 3)
    assert a[0].values.tobytes() == b[0].values.tobytes()
    assert a[1].labels.tobytes() == b[1].labels.tobytes()
    assert a[0].metadata == b[0].metadata
    other = make_case(c, 4)
    assert other[0].values.tobytes() != a[0].values.tobytes()
    assert a[1].labels.shape == a[0].shape
    assert a[1].spacing_mm == a[0].spacing_mm and a[1].origin_mm == a[0].origin_mm
    assert a[0].metadata["slice_axis"] == 2


# --------------------------------------------------------------------------- tissue values


def test_tissue_mu_water_matches_xraydb_material():
    import xraydb

    for e in (40.0, 50.0, 60.0):
        assert tissue_mu(e)["water"] == pytest.approx(
            xraydb.material_mu("water", 1000 * e), rel=1e-3
        )
    m = tissue_mu(50.0)
    # ICRU-44 / Hammerstein at 50 keV, in HU: adipose ~ -111, glandular ~ +16, skin ~ +69
    hu = {k: 1000 * (v - m["water"]) / (m["water"] - m["air"]) for k, v in m.items()}
    assert hu["adipose"] == pytest.approx(-111.4, abs=1.0)
    assert hu["glandular"] == pytest.approx(16.5, abs=1.0)
    assert hu["skin"] == pytest.approx(69.3, abs=1.0)
    assert tissue_mu(50.0, "icru44")["glandular"] < m["glandular"]


@pytest.mark.parametrize("scale", SCALES)
def test_scale_values_are_the_closed_form(scale):
    c = _case(scale=scale, rescale_slope=0.5, rescale_intercept=-1024.0, energy_kev=55.0)
    ct, truth, rec = make_case(c, 0)
    m = tissue_mu(55.0)
    w, a = m["water"], m["air"]

    def hu(mu):
        return 1000.0 * (mu - w) / (w - a)

    expect_mu = {0: a, 1: m["skin"], 2: m["adipose"]}
    for k, g in ((3, 0.25), (4, 0.75), (5, 1.0)):
        expect_mu[k] = m["adipose"] + g * (m["glandular"] - m["adipose"])
    forms = {
        "mu_cm": lambda mu: mu,
        "hu": hu,
        "hu1000": lambda mu: hu(mu) + 1000.0,
        "hu10000": lambda mu: hu(mu) + 10000.0,
        "dicom": lambda mu: np.rint((hu(mu) + 1024.0) / 0.5),
    }
    lab = truth.labels
    v = ct.values
    for k, mu in expect_mu.items():
        sel = v[lab == k]
        if sel.size == 0:
            continue
        want = forms[scale](mu)
        # μ is held in float32 before the conversion: 2^-23 relative on μ, 1e-4 HU
        tol = 0.0 if scale == "dicom" else 1e-4 * (scale != "mu_cm") + 2**-23 * abs(want)
        assert np.allclose(sel, want, rtol=0, atol=tol), (k, sel[:3], want)
    assert rec["tissue_values"]["adipose"] == pytest.approx(forms[scale](m["adipose"]), rel=1e-6)
    if scale == "dicom":
        assert ct.metadata["RescaleSlope"] == 0.5 and ct.metadata["RescaleIntercept"] == -1024.0
        # air: HU -1000 -> stored 48
        assert np.all(v[lab == 0] == 48.0)


# --------------------------------------------------------------------------- truth


@pytest.mark.parametrize("gf", [0.05, 0.3, 0.45])
def test_superquadric_glandular_fraction_and_volume(gf):
    c = _case(glandular_fraction=gf, fgt_level_fractions=(0.2, 0.3, 0.5), fat_margin_mm=1.0)
    _, truth, rec = make_case(c, 1)
    assert glandular_fraction(truth.labels) == pytest.approx(gf, abs=0.002)
    assert rec["truth"]["glandular_fraction"] == pytest.approx(gf, abs=0.002)
    assert rec["truth"]["breast_ml"] == pytest.approx(60.0, rel=0.05)
    counts = np.bincount(truth.labels.ravel(), minlength=6)
    fgt = counts[3:].sum()
    sh = rec["generator"]["fgt_level_shift"]  # 0 unless the region is too small
    assert counts[5] / fgt == pytest.approx((1 - sh) * 0.5 + sh, abs=0.01)
    assert counts[3] / fgt == pytest.approx((1 - sh) * 0.2, abs=0.01)


def test_dense_request_shifts_levels_then_refuses():
    # 60 % needs 77 % of the breast as FGT with this level mix: more than the region holds,
    # so the mix shifts towards fgt100 (recorded) and the fraction is still met
    c = _case(glandular_fraction=0.6, fgt_level_fractions=(0.2, 0.3, 0.5), fat_margin_mm=0.5)
    _, truth, rec = make_case(c, 1)
    assert glandular_fraction(truth.labels) == pytest.approx(0.6, abs=0.002)
    assert rec["generator"]["fgt_level_shift"] > 0
    with pytest.raises(CTFamilyError, match="glandular_fraction"):
        make_case(_case(glandular_fraction=0.7, skin_mm=4.0, fat_margin_mm=5.0), 1)


def test_synth_glandular_fraction_on_ct_grid():
    c = _case(anatomy="synth", volume_ml=100.0, glandular_fraction=0.25, label_voxel_mm=1.5)
    _, truth, rec = make_case(c, 2)
    # nearest-neighbour resampling of synth's exact count: within 1 pp
    assert glandular_fraction(truth.labels) == pytest.approx(0.25, abs=0.01)
    assert rec["generator"]["glandular_fraction_label_grid"] == pytest.approx(0.25, abs=0.002)


def _skin_thickness_by_area(labels, spacing):
    """Skin volume / outer surface area (chest-wall face left out), mm."""
    breast = labels >= 1
    pad = np.pad(breast, 1).astype(np.float32)
    verts, faces, _, _ = marching_cubes(pad, 0.5, spacing=spacing)
    x_face = verts[faces][:, :, 2].max(axis=1)
    outer = faces[x_face > 1.0 * spacing[2] + 0.5 * spacing[2]]  # not on the x = 0 face
    area = mesh_surface_area(verts, outer)
    return np.count_nonzero(labels == 1) * float(np.prod(spacing)) / area


@pytest.mark.parametrize("skin", [1.5, 2.5])
def test_superquadric_skin_thickness(skin):
    c = _case(skin_mm=skin, spacing_mm=(0.5, 0.5, 0.5), volume_ml=50.0, nipple_mm=0.0)
    _, truth, _ = make_case(c, 0)
    lab = truth.labels
    # (a) volume / area of the shell: within 10 %
    assert _skin_thickness_by_area(lab, c.spacing_mm) == pytest.approx(skin, rel=0.10)
    # (b) a fresh distance transform from the outside (surface half a voxel out): the
    # deepest skin voxel and the shallowest non-skin voxel (off the chest wall) bracket it
    breast = lab >= 1
    pad = 12
    d = (
        ndimage.distance_transform_edt(
            np.concatenate([np.repeat(breast[:, :, :1], pad, axis=2), breast], axis=2),
            sampling=c.spacing_mm,
        )[:, :, pad:]
        - 0.25
    )
    assert d[lab == 1].max() == pytest.approx(skin, abs=0.5)
    assert d[(lab >= 2)].min() >= skin - 1e-6


# --------------------------------------------------------------------------- artefacts


def _residual(case, seed=0, **off):
    """CT of ``case`` minus the same case with ``off`` fields changed (μ, float64)."""
    m = tissue_mu(case.energy_kev, case.tissues)
    ct, truth, rec = make_case(case, seed)
    ref, _, _ = make_case(dataclasses.replace(case, **off), seed)
    return (
        _mu(ct.values, case, m) - _mu(ref.values, case, m),
        truth,
        rec,
        ct,
    )


def test_noise_uniform_std_in_adipose():
    c = _case(noise="uniform", noise_sigma=0.3, scale="hu")
    ct, truth, rec = make_case(c, 5)
    m = tissue_mu(c.energy_kev)
    dhu = 1000 * (m["glandular"] - m["adipose"]) / (m["water"] - m["air"])
    sd = float(np.std(ct.values[truth.labels == 2], dtype=np.float64))
    assert sd == pytest.approx(0.3 * dhu, rel=0.02)


def test_noise_rises_towards_chest_wall():
    c = _case(noise="chest_wall", noise_sigma=0.2, noise_chest_wall_ratio=2.5)
    res, truth, rec, ct = _residual(c, noise_sigma=0.0)
    dmu = rec["contrast_mu_cm"]
    x = ct.origin_mm[2] + ct.spacing_mm[2] * np.arange(ct.shape[2])
    length = rec["truth"]["breast_length_mm"]
    sd = res.std(axis=(0, 1)) / dmu
    model = 0.2 * (1 + 1.5 * (1 - np.clip(x / length, 0, 1)))
    assert np.allclose(sd, model, rtol=0.03)
    assert sd[0] / sd[int(0.9 * length)] > 2.0


def test_noise_streaks_std_and_lines():
    c = _case(noise="streaks", noise_sigma=0.1, streak_sigma=0.2, streak_count=1)
    total, _, rec, ct = _residual(c, noise_sigma=0.0, streak_sigma=0.0)
    dmu = rec["contrast_mu_cm"]
    assert total.std() / dmu == pytest.approx(math.hypot(0.1, 0.2), rel=0.03)
    # the same white noise without streaks: the difference is the streak field alone
    streak, _, _, _ = _residual(c, streak_sigma=0.0)
    assert streak.std() / dmu == pytest.approx(0.2, rel=0.03)
    # one direction: constant along its lines (1-voxel bands of z cos a + y sin a)
    a = rec["noise"]["streak_angles_rad"][0]
    z = ct.spacing_mm[0] * np.arange(ct.shape[0])
    y = ct.spacing_mm[1] * np.arange(ct.shape[1])
    p = z[:, None] * math.cos(a) + y[None, :] * math.sin(a)
    band = np.floor((p - p.min()) / 1.0).astype(int).ravel()
    for k in (0, ct.shape[2] // 2):
        v = streak[:, :, k].ravel()
        lo = np.full(band.max() + 1, np.inf)
        hi = np.full(band.max() + 1, -np.inf)
        np.minimum.at(lo, band, v)
        np.maximum.at(hi, band, v)
        assert np.nanmax(hi - lo) < 1e-5 * dmu
        assert np.std(hi) > 0.1 * dmu  # and different from band to band


def test_noise_correlated_std_and_ramp_spectrum():
    ell = 1.5
    c = _case(noise="correlated", noise_sigma=0.25, noise_correlation_mm=ell)
    res, truth, rec, ct = _residual(c, noise_sigma=0.0)
    dmu = rec["contrast_mu_cm"]
    assert res.std() / dmu == pytest.approx(0.25, rel=0.03)
    # in-plane power spectrum, averaged over slices: ramp x Gaussian
    f = np.fft.fft2(res / dmu, axes=(0, 1), norm="ortho")
    p = (np.abs(f) ** 2).mean(axis=2)
    kz = np.fft.fftfreq(res.shape[0], d=1.0)
    ky = np.fft.fftfreq(res.shape[1], d=1.0)
    k = np.hypot(kz[:, None], ky[None, :])
    model = k * np.exp(-((np.pi * ell * k) ** 2))
    model *= 0.25**2 / model.mean()
    for lo, hi in ((0.05, 0.1), (0.1, 0.2), (0.2, 0.3)):
        ring = (k >= lo) & (k < hi)
        assert p[ring].mean() == pytest.approx(model[ring].mean(), rel=0.1)
    assert p[k == 0].item() < 1e-3 * p.max()  # no power at zero frequency


@pytest.mark.parametrize("centre", ["breast", "volume"])
@pytest.mark.parametrize("model", ["poly", "exp"])
def test_cupping_as_specified(centre, model):
    c = _case(
        cupping=model,
        cupping_centre=centre,
        cupping_strength=2.0,
        cupping_linear=-0.4,
        cupping_length=0.4,
        offset_mm=(5.0, -7.0),
    )
    res, truth, rec, ct = _residual(c, cupping="none")
    dmu = rec["contrast_mu_cm"]
    cup = rec["cupping"]
    r_norm = cup["normalising_radius_mm"]
    z = ct.origin_mm[0] + ct.spacing_mm[0] * np.arange(ct.shape[0])
    y = ct.origin_mm[1] + ct.spacing_mm[1] * np.arange(ct.shape[1])
    if centre == "volume":
        zc, yc = z.mean(), y.mean()
    else:
        zc, yc = cup["centre_zy_mm_chest_wall"]
    u = np.hypot(z[:, None] - zc, y[None, :] - yc) / r_norm
    want = cupping_profile(u, model, 2.0 * dmu, -0.4, 0.4)
    inside = truth.labels[:, :, 0] >= 1  # the chest-wall slice: breast fraction 1 inside
    assert np.allclose(res[:, :, 0][inside], want[inside], atol=1e-5 * dmu + 2e-7)
    assert np.all(res[truth.labels == 0] == 0)  # air stays air
    assert cupping_profile(1.0, model, 3.0, -0.4, 0.4) == pytest.approx(3.0)
    assert cupping_profile(0.0, model, 3.0, -0.4, 0.4) == pytest.approx(0.0)
    if centre == "breast":
        # the centroid of the chest-wall slice's breast
        zz, yy = np.nonzero(inside)
        assert zc == pytest.approx(z[zz].mean(), abs=1e-6)
        assert yc == pytest.approx(y[yy].mean(), abs=1e-6)


def test_blur_edge_is_the_gaussian_esf():
    """A nearly flat face (superellipse exponent 8, cylinder-like profile): erf fit."""
    fwhm = 1.2
    c = _case(
        spacing_mm=(0.25, 0.25, 1.0),
        volume_ml=50.0,
        sq_exponent=8.0,
        sq_profile=8.0,
        sq_lateral=0.0,
        sq_ptosis=0.0,
        sq_bulge=0.0,
        nipple_mm=0.0,
        skin_mm=4.0,
        psf_fwhm_mm=(fwhm, fwhm, 0.0),
    )
    ct, truth, rec = make_case(c, 0)
    m = tissue_mu(c.energy_kev)
    v = ct.values
    ix = 3
    lab = truth.labels[:, :, ix]
    width = (lab >= 1).sum(axis=1)
    rows = np.flatnonzero(width == width.max())
    iz = int(rows[len(rows) // 2])  # the middle of the rows through the widest part
    y = ct.spacing_mm[1] * np.arange(v.shape[1])
    row = v[iz, :, ix].astype(np.float64)
    jy = int(np.flatnonzero(lab[iz] >= 1)[-1])  # last breast voxel on +y
    sel = slice(jy - 10, jy + 12)  # skin (4 mm = 16 px) to air

    def esf(t, t0, s):
        return m["air"] + (m["skin"] - m["air"]) * (1 - ndtr((t - t0) / s))

    (t0, s), _ = curve_fit(esf, y[sel], row[sel], p0=(y[jy], 0.5))
    assert s * FWHM_PER_SIGMA == pytest.approx(fwhm, rel=0.03)
    assert t0 == pytest.approx(y[jy] + 0.125, abs=0.05)  # the step between the voxels
    # the blur moves signal, it does not add any (air at the in-plane borders)
    unb, _, _ = make_case(dataclasses.replace(c, psf_fwhm_mm=(0.0, 0.0, 0.0)), 0)
    assert v.sum(dtype=np.float64) == pytest.approx(unb.values.sum(dtype=np.float64), rel=1e-5)


def test_fov_circle_and_cut():
    c = _case(fov_pad_hu=-3024.0, scale="hu", fov_cut_mm=6.0, offset_mm=(0.0, 4.0))
    ct, truth, rec = make_case(c, 0)
    v, lab = ct.values, truth.labels
    nz, ny = v.shape[:2]
    corner = (0, 0)
    assert np.all(v[corner[0], corner[1], :] == pytest.approx(-3024.0, abs=1e-3))
    assert np.all(lab[0, 0, :] == 0)
    r = rec["fov_circle"]["radius_mm"]
    assert r == pytest.approx(min(nz, ny) * 1.0 / 2)
    # cut: breast reaches the last +y column of the array in some slice
    assert np.any(lab[:, -1, :] >= 1) or rec["fov_circle"]["outside_voxels_per_slice"] > 0


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "field, value",
    [
        ("scale", "HU"),
        ("anatomy", "xcat"),
        ("cupping", "cubic"),
        ("cupping_centre", "nipple"),
        ("noise", "pink"),
        ("tissues", "water"),
        ("spacing_mm", (0.3, 0.3)),
        ("spacing_mm", (0.3, -0.3, 0.5)),
        ("glandular_fraction", 0.9),
        ("glandular_fraction", float("nan")),
        ("skin_mm", 0.0),
        ("volume_ml", 5000.0),
        ("rescale_slope", 0.0),
        ("cupping_linear", -1.0),
        ("noise_sigma", -0.1),
        ("noise_chest_wall_ratio", 0.5),
        ("streak_count", 2.5),
        ("fgt_level_fractions", (0.5, 0.5, 0.5)),
        ("psf_fwhm_mm", (0.5, "a", 1.0)),
        ("offset_mm", (1.0,)),
        ("fov_cut_mm", -1.0),
    ],
)
def test_invalid_case_named_error(field, value):
    with pytest.raises(CTFamilyError, match=field):
        _case(**{field: value})


def test_invalid_seed_and_family_size():
    with pytest.raises(CTFamilyError, match="seed"):
        make_case(_case(), 1.5)
    with pytest.raises(CTFamilyError, match="n >= 24"):
        family(10)
    with pytest.raises(CTFamilyError, match="label_voxel_mm"):
        _case(anatomy="synth", skin_mm=0.8, label_voxel_mm=1.7)


# --------------------------------------------------------------------------- the family


def test_family_covers_the_scanner_properties():
    cases = family(24, 0)
    assert len(cases) == 24 and len({c.case_id for c in cases}) == 24
    assert family(24, 0) == cases  # seeded
    assert family(30, 0)[:24] == cases
    assert {c.anatomy for c in cases} == set(ANATOMIES)
    assert {c.scale for c in cases} == set(SCALES)
    assert {c.cupping for c in cases} == set(CUPPING_MODELS)
    assert {c.cupping_centre for c in cases if c.cupping != "none"} == {"breast", "volume"}
    assert {c.noise for c in cases} == set(NOISE_PROFILES)
    assert any(c.fov_cut_mm > 0 for c in cases) and any(c.fov_pad_hu is not None for c in cases)
    assert any(max(abs(o) for o in c.offset_mm) >= 10 for c in cases)
    assert any(c.psf_fwhm_mm[2] > 1.5 * c.psf_fwhm_mm[1] for c in cases)  # between slices
    assert any(c.psf_fwhm_mm[1] > 1.5 * c.psf_fwhm_mm[2] for c in cases)  # in plane
    sp = np.array([c.spacing_mm for c in cases])
    assert sp.min() == pytest.approx(0.2) and sp.max() == pytest.approx(0.5)
    assert any(s[0] != s[2] for s in sp)
    skins = [c.skin_mm for c in cases]
    assert min(skins) == pytest.approx(0.8) and max(skins) == pytest.approx(2.5)
    # the skins not set by the design are drawn (Huang et al. 1.45 ± 0.30 mm), so a fixed
    # 1.45 mm (the plain baseline's) is the truth of at most two cases
    assert sum(abs(s - 1.45) < 1e-9 for s in skins) <= 2
    assert len(set(skins)) >= 15
    drawn = [s for s in skins if s not in (0.8, 1.2, 1.5, 2.0, 2.5)]
    assert np.mean(drawn) == pytest.approx(1.45, abs=0.15)
    assert 0.15 < np.std(drawn) < 0.45
    gfs = [c.glandular_fraction for c in cases]
    assert min(gfs) == pytest.approx(0.05) and max(gfs) == pytest.approx(0.6)
    assert all(150 <= c.volume_ml <= 500 for c in cases)
    # grid estimate: at most ~2.6 x the breast volume in voxels, below 40 M
    assert max(2.6 * c.volume_ml * 1e3 / c.voxel_volume_mm3 for c in cases) <= 40e6
