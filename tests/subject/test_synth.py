"""Synthetic subjects: determinism, size, skin, glandular fraction, nesting, texture."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from phantomgen.core.phantom import GLANDULAR_WEIGHTS, LabelVolume, glandular_fraction
from phantomgen.subject.synth import (
    SubjectParams,
    default_subject_params,
    power_law_noise,
    synthesize,
)

VOX = 1.5


@pytest.fixture(scope="module")
def small():
    p = SubjectParams.draw(7, volume_ml=300.0, glandular_fraction=0.25)
    return p, synthesize(p, VOX, seed=11)


def _depth(labels: np.ndarray, h: float) -> np.ndarray:
    """Distance (mm) below the outer surface, chest-wall face excluded (slab repeated)."""
    m = labels >= 1
    ext = np.concatenate([np.repeat(m[:, :, :1], 8, axis=2), m], axis=2)
    return ndimage.distance_transform_edt(np.pad(ext, 1), sampling=h)[1:-1, 1:-1, 9:-1] - h / 2


def _beta(img: np.ndarray, h: float, fmin=0.04, fmax=0.25) -> float:
    """Power-law exponent of the radially averaged power spectrum (Hamming window)."""
    n = min(img.shape)
    img = img[:n, :n] - img[:n, :n].mean()
    spec = np.abs(np.fft.fft2(img * np.outer(np.hamming(n), np.hamming(n)))) ** 2
    f = np.fft.fftfreq(n, h)
    fr = np.hypot(*np.meshgrid(f, f, indexing="ij")).ravel()
    idx = np.digitize(fr, np.linspace(0, fr.max(), n // 2))
    cnt = np.maximum(np.bincount(idx), 1)
    p = np.bincount(idx, spec.ravel()) / cnt
    fc = np.bincount(idx, fr) / cnt
    sel = (fc > fmin) & (fc < fmax)
    return float(-np.polyfit(np.log(fc[sel]), np.log(p[sel]), 1)[0])


def test_same_seed_identical_and_inputs_frozen(small):
    p, vol = small
    again = synthesize(p, VOX, seed=11)
    assert isinstance(vol, LabelVolume)
    assert vol.labels.dtype == np.uint8 and vol.labels.shape == again.labels.shape
    assert np.array_equal(vol.labels, again.labels)
    assert vol.origin_mm == again.origin_mm
    assert SubjectParams.draw(7, volume_ml=300.0, glandular_fraction=0.25) == p


def test_different_seeds_differ():
    a, b = SubjectParams.draw(1), SubjectParams.draw(2)
    assert a != b and a.volume_ml != b.volume_ml
    p = SubjectParams.draw(3, volume_ml=250.0)
    la, lb = synthesize(p, 2.0, seed=1).labels, synthesize(p, 2.0, seed=2).labels
    assert la.shape == lb.shape
    assert np.array_equal(la >= 1, lb >= 1)  # same shape parameters -> same outline
    assert np.mean((la >= 3) != (lb >= 3)) > 0.02  # different texture


def test_draw_ranges():
    ps = [SubjectParams.draw(s) for s in range(200)]
    vol = np.array([p.volume_ml for p in ps])
    g = np.array([p.glandular_fraction for p in ps])
    assert vol.min() >= 200 and vol.max() <= 2000 and 450 < np.median(vol) < 1000
    assert g.min() >= 0.04 and g.max() <= 0.6 and 0.12 < np.median(g) < 0.24
    assert np.corrcoef(np.log(vol), np.log(g))[0, 1] < -0.2  # denser breasts are smaller


def test_frame_and_volume(small):
    p, vol = small
    h = vol.spacing_mm[2]
    assert vol.spacing_mm == (VOX, VOX, VOX)
    assert vol.origin_mm[2] == pytest.approx(h / 2)  # chest wall at x = 0
    lab = vol.labels
    assert (lab[:, :, 0] >= 1).sum() > 100  # flat cut face on the chest wall
    assert not (lab[[0, -1]] > 0).any() and not (lab[:, [0, -1]] > 0).any()
    assert not (lab[:, :, -1] > 0).any()
    v = (lab >= 1).sum() * vol.voxel_volume_mm3 / 1e3
    assert v == pytest.approx(p.volume_ml, rel=0.03)


@pytest.mark.parametrize("ml", [200.0, 1500.0])
def test_volume_other_sizes(ml):
    p = SubjectParams.draw(5, volume_ml=ml)
    vol = synthesize(p, 2.0, seed=0)
    assert (vol.labels >= 1).sum() * 8.0 / 1e3 == pytest.approx(ml, rel=0.03)


def test_skin_thickness(small):
    p, vol = small
    d = _depth(vol.labels, VOX)
    skin = vol.labels == 1
    assert d[skin].max() < p.skin_mm + 1e-6
    # thickness along rays: voxels below the outer surface up to the first non-skin one
    inner = (vol.labels >= 2) & (d < 6.0)
    assert d[inner].min() >= p.skin_mm - 1e-6
    # skin sits on the curved surface only: no skin voxel on the chest-wall face interior
    face = vol.labels[:, :, 0]
    core = ndimage.binary_erosion(face >= 1, iterations=3)
    assert not (face[core] == 1).any()


@pytest.mark.slow
def test_skin_thickness_fine():
    p = SubjectParams.draw(2, volume_ml=150.0)
    vol = synthesize(p, 0.5, seed=0)
    d = _depth(vol.labels, 0.5)
    skin = vol.labels == 1
    # a uniform layer of thickness T has mean depth T / 2 (voxel centres at 0.25, 0.75, 1.25 mm)
    assert d[skin].max() < 1.5
    assert float(d[skin].mean()) == pytest.approx(0.75, abs=0.1)
    zz, yy, xx = np.nonzero(vol.labels >= 1)
    k = np.argmax(xx)
    x = vol.labels[zz[k], yy[k]]  # ray along +x through the nipple tip
    tip = np.flatnonzero(x >= 1)[-1]
    run = np.flatnonzero(x[: tip + 1][::-1] != 1)[0]
    assert run * 0.5 == pytest.approx(1.5, abs=0.5)


@pytest.mark.parametrize("g", [0.1, 0.25, 0.5])
def test_glandular_fraction(g):
    p = SubjectParams.draw(4, volume_ml=300.0, glandular_fraction=g)
    vol, info = synthesize(p, VOX, seed=3, return_info=True)
    measured = glandular_fraction(vol.labels)
    assert measured == pytest.approx(g, abs=0.01)
    counts = np.bincount(vol.labels.ravel(), minlength=6)
    w = sum(GLANDULAR_WEIGHTS[k] * counts[k] for k in range(6)) / counts[1:].sum()
    assert w == pytest.approx(measured)
    assert info["glandular_fraction"] == pytest.approx(measured)


def test_levels_nested_and_margins(small):
    p, vol = small
    lab = vol.labels
    assert set(np.unique(lab)) == {0, 1, 2, 3, 4, 5}
    # labels >= 3 ⊇ >= 4 ⊇ 5 holds by value; the levels are upper sets of one score,
    # so the densest cores sit inside gland: fgt100 voxels rarely touch fat
    f100 = lab == 5
    nb = ndimage.binary_dilation(f100) & ~f100
    assert np.mean(lab[nb] >= 3) > 0.8
    d = _depth(lab, VOX)
    fgt = lab >= 3
    assert d[fgt].min() >= p.skin_mm + p.fat_margin_mm - 1e-6 > 2.0
    x = vol.origin_mm[2] + VOX * np.arange(lab.shape[2])
    assert not fgt[:, :, x < p.chest_wall_margin_mm].any()


def test_texture_not_a_blob(small):
    _, vol = small
    fgt = vol.labels >= 3
    n_comp = ndimage.label(fgt)[1]
    assert n_comp > 20
    # surface-to-volume ratio (face count of the voxel boundary) vs an ellipsoid of equal volume
    faces = sum(np.count_nonzero(np.diff(fgt.astype(np.int8), axis=a)) for a in range(3))
    area = faces * VOX**2
    vol_mm3 = fgt.sum() * VOX**3
    sphere_area = (36 * np.pi * vol_mm3**2) ** (1 / 3) * 1.5  # cubic voxels overestimate by 1.5
    assert area / sphere_area > 4.0


@pytest.mark.slow
def test_power_spectrum_exponent():
    p = SubjectParams.draw(1, volume_ml=400.0, glandular_fraction=0.25)
    vol = synthesize(p, 1.0, seed=1)
    lab = vol.labels
    w = np.array([GLANDULAR_WEIGHTS[k] for k in range(6)])[lab]
    xs = lab.shape[2] // 3
    zz, yy = np.nonzero(lab[:, :, xs] >= 1)
    cz, cy = int(zz.mean()), int(yy.mean())
    r = int(0.35 * min(np.ptp(zz), np.ptp(yy)))
    sl = w[cz - r : cz + r, cy - r : cy + r, xs]
    proj = w.sum(axis=2)[cz - r : cz + r, cy - r : cy + r]
    # The Gaussian field's exponents are noise_beta - 1 = 1.85 in a slice and noise_beta =
    # 2.85 in a projection (projection-slice theorem); the thresholded, weighted labels of this
    # seeded subject measure 2.03 and 2.53. ±0.1 (5 %) is well below the seed-to-seed spread
    # (seeds 1-3: 2.03-2.36 and 2.15-2.63), so a changed texture model shows.
    assert p.noise_beta == pytest.approx(2.846, abs=1e-3)
    assert _beta(sl, 1.0) == pytest.approx(2.03, abs=0.1)
    assert _beta(proj, 1.0) == pytest.approx(2.53, abs=0.1)


def test_power_law_noise_spectrum():
    rng = np.random.default_rng(0)
    n = power_law_noise((64, 64, 64), 1.0, 3.0, rng, outer_mm=1e6, inner_mm=0.0)
    assert n.dtype == np.float32
    assert abs(float(n.mean())) < 1e-5 and float(n.std()) == pytest.approx(1.0, rel=1e-4)
    spec = np.abs(np.fft.fftn(n)) ** 2
    f = np.fft.fftfreq(64)
    k = np.sqrt(sum(np.meshgrid(f, f, f, indexing="ij")[i] ** 2 for i in range(3))).ravel()
    sel = (k > 0.05) & (k < 0.3)
    slope = np.polyfit(np.log(k[sel]), np.log(spec.ravel()[sel]), 1)[0]
    assert slope == pytest.approx(-3.0, abs=0.35)
    again = power_law_noise((64, 64, 64), 1.0, 3.0, np.random.default_rng(0), 1e6, 0.0)
    assert np.array_equal(n, again)


def test_default_params():
    p = default_subject_params()
    assert 500 <= p.volume_ml <= 700 and p.glandular_fraction == pytest.approx(0.2)
    assert p == default_subject_params()
    d = p.to_dict()
    assert d["volume_ml"] == p.volume_ml and isinstance(d["harmonics"], tuple | list)


def test_invalid_params():
    with pytest.raises(ValueError):
        SubjectParams(volume_ml=-1.0)
    with pytest.raises(ValueError):
        SubjectParams(fgt_level_fractions=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError):
        synthesize(SubjectParams(), voxel_mm=0.0)
