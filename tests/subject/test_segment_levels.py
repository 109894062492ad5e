"""Tissue levels from the histogram (segment.levels.estimate_levels), the scale invariance of
the segmentation built on them, its recorded fallbacks and its named errors for invalid CTs."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from phantomgen.core.phantom import LabelVolume
from phantomgen.subject import segment as sg
from phantomgen.subject.ctsim import CTSimParams, simulate_ct
from phantomgen.subject.ctvolume import CTFormatError, CTVolume, write_ct
from phantomgen.subject.segment.levels import AIR_ADIPOSE_HU, estimate_levels
from phantomgen.subject.synth import SubjectParams, synthesize

#: Affine intensity scales ``a v + b`` of a CT in the simulator's HU + 10000: plain HU,
#: HU + 1000, linear attenuation in cm⁻¹ (water 0.2: air 0, adipose 0.172), a DICOM file's
#: stored values (RescaleSlope 0.5, RescaleIntercept -1024), an arbitrary slope and offset,
#: and two powers of two without offset.
SCALES = {
    "hu": (1.0, -10000.0),
    "hu+1000": (1.0, -9000.0),
    "cm-1": (2e-4, -1.8),
    "dicom_stored": (2.0, -17952.0),
    "arbitrary": (0.37, 123.4),
    "pow2_small": (2.0**-12, 0.0),
    "pow2_large": (8.0, 0.0),
}

#: The simulator's levels (HU + 10000).
AIR, ADIPOSE, GLAND, SKIN = 9000.0, 9858.0, 10015.0, 10068.0


def _histogram_volume(sigma, fractions=(0.45, 0.35, 0.12, 0.08), pad=0.0, seed=0):
    """A (60, 60, 56) volume whose histogram has known levels: air, adipose, gland and skin
    voxels (``fractions``) with Gaussian noise ``sigma``, 2 % partial-volume voxels spread
    evenly between air and adipose, optionally a fraction ``pad`` of constant padding at
    -3024 HU; shuffled (only the histogram matters)."""
    rng = np.random.default_rng(seed)
    n = 60 * 60 * 56
    n_pad = int(pad * n)
    n_pv = int(0.02 * n)
    counts = (np.asarray(fractions) * (n - n_pad - n_pv)).astype(int)
    counts[0] += n - n_pad - n_pv - counts.sum()
    parts = [
        rng.normal(lv, sigma, c) for lv, c in zip((AIR, ADIPOSE, GLAND, SKIN), counts, strict=True)
    ]
    parts += [rng.uniform(AIR, ADIPOSE, n_pv), np.full(n_pad, 10000.0 - 3024.0)]
    v = np.concatenate(parts)
    rng.shuffle(v)
    return v.reshape(60, 60, 56).astype(np.float32)


def test_levels_of_a_known_histogram_on_every_scale():
    v = _histogram_volume(10.0)
    base = estimate_levels(v)
    # measured: air 9000.0, adipose 9858.0, gland 10014.9, skin 10067.7, sigma 10.0
    assert base.air == pytest.approx(AIR, abs=1.0)  # 0.1 sigma
    assert base.adipose == pytest.approx(ADIPOSE, abs=1.0)
    assert base.glandular == pytest.approx(GLAND, abs=2.0)
    assert base.skin == pytest.approx(SKIN, abs=3.0)
    assert base.noise_sigma == pytest.approx(10.0, rel=0.05)
    assert base.unit == pytest.approx(1.0, abs=0.003)
    assert AIR + 5 * 10 < base.split < ADIPOSE - 5 * 10
    assert base.prethreshold == pytest.approx(AIR - 0.5 * (ADIPOSE - AIR), abs=2.0)
    assert base.fallbacks == ()
    assert base.methods["adipose"] == "lowest tissue mode"
    assert base.methods["glandular"] == "second tissue mode"
    for name, (a, b) in SCALES.items():
        lv = estimate_levels((v.astype(np.float64) * a + b).astype(np.float32))
        for key in ("air", "adipose", "glandular", "skin", "split", "prethreshold"):
            got = (getattr(lv, key) - b) / a
            assert got == pytest.approx(getattr(base, key), abs=0.02), (name, key)
        assert lv.noise_sigma / a == pytest.approx(base.noise_sigma, rel=1e-4), name
        assert lv.unit / a == pytest.approx(base.unit, rel=1e-4), name
        assert lv.fallbacks == ()


def test_levels_of_a_dense_noisy_padded_histogram():
    # gland outnumbers adipose; adipose is still the lowest mode, not the dominant one
    dense = estimate_levels(_histogram_volume(10.0, fractions=(0.45, 0.15, 0.35, 0.05)))
    assert dense.adipose == pytest.approx(ADIPOSE, abs=1.5)
    assert dense.glandular == pytest.approx(GLAND, abs=2.0)
    # noise 40: the gland (3.9 sigma above adipose) still a mode, the skin (1.3 sigma above
    # the gland) not -- flagged, its level a quantile
    noisy = estimate_levels(_histogram_volume(40.0))
    assert noisy.air == pytest.approx(AIR, abs=4.0)
    assert noisy.adipose == pytest.approx(ADIPOSE, abs=4.0)  # measured 9858.5
    # the gland's mode merges with the skin's 53 above it: measured 10033.1
    assert noisy.glandular == pytest.approx(GLAND, abs=25.0)
    assert noisy.noise_sigma == pytest.approx(40.0, rel=0.1)  # measured 37.7
    assert noisy.fallbacks == ("skin_fallback",)
    # 20 % constant padding at -3024 HU: dropped, the levels unchanged
    padded = estimate_levels(_histogram_volume(10.0, pad=0.2))
    assert padded.confidence["dropped_padding"] > 0.19 * padded.confidence["samples"]
    assert padded.air == pytest.approx(AIR, abs=1.0)
    assert padded.adipose == pytest.approx(ADIPOSE, abs=1.0)
    assert padded.prethreshold > 10000.0 - 3024.0
    # the same with 0.02 % of the voxels strewn between the padding and the air (noise
    # outliers of a reconstruction): still padding, not the air peak (before: the padding
    # was taken for air and the air for adipose)
    strewn = _histogram_volume(10.0, pad=0.2).ravel()
    k = int(2e-4 * strewn.size)
    strewn[:k] = np.random.default_rng(5).uniform(10000.0 - 3024.0 + 1.0, AIR - 50.0, k)
    lv = estimate_levels(strewn.reshape(60, 60, 56))
    assert lv.confidence["dropped_padding"] > 0.19 * lv.confidence["samples"]
    assert lv.air == pytest.approx(AIR, abs=1.0)
    assert lv.adipose == pytest.approx(ADIPOSE, abs=1.0)


def test_levels_are_deterministic_and_leave_the_input_alone():
    v = _histogram_volume(10.0)
    before = v.copy()
    assert estimate_levels(v) == estimate_levels(v)
    np.testing.assert_array_equal(v, before)


# --------------------------------------------------------------------------- invalid CTs


@pytest.mark.parametrize(
    ("values", "match"),
    [
        (np.full((10, 10, 4), 9858.0, np.float32), r"constant \(all 9858\).*breast CT"),
        (np.full((10, 10), 9858.0, np.float32), r"2-D .*3-D volume.*whole series"),
        (np.where(np.eye(10)[:, :, None] > 0, np.nan, 9000.0) * np.ones(4), r"40 non-finite"),
        (np.where(np.eye(10)[:, :, None] > 0, np.inf, 9000.0) * np.ones(4), r"non-finite.*NaN"),
        (np.linspace(0.0, 1.0, 400).reshape(10, 10, 4), r"no separate air and tissue peaks"),
    ],
)
def test_invalid_volumes_get_a_named_error(values, match):
    with pytest.raises(sg.SegmentationError, match=match):
        estimate_levels(values)


def _ct(values, spacing=(1.0, 1.0, 1.0)):
    """A CT-like object that skips CTVolume's own checks (as a reader of other files might)."""
    v = np.asarray(values)
    return SimpleNamespace(
        values=v, spacing_mm=spacing, origin_mm=(0.0, 0.0, 0.0), metadata={"slice_axis": 2},
        shape=v.shape,
    )  # fmt: skip


def test_invalid_ct_stops_the_pipeline_with_a_named_error():
    rng = np.random.default_rng(1)
    air = rng.normal(-1000.0, 20.0, (40, 40, 12)).astype(np.float32)
    nan = air.copy()
    nan[3, 4, 5] = np.nan
    with pytest.raises(sg.SegmentationError, match="1 non-finite voxel"):
        sg.segment_volume(_ct(nan), sg.SegmentParams(surfaces=False))
    with pytest.raises(CTFormatError, match="non-finite"):
        CTVolume(nan, (1.0, 1.0, 1.0))  # the CT reader refuses it first
    with pytest.raises(CTFormatError, match="3D"):
        CTVolume(air[:, :, 0], (1.0, 1.0, 1.0))
    with pytest.raises(sg.SegmentationError, match="constant"):
        sg.segment_volume(_ct(np.full((20, 20, 5), -1000.0)), sg.SegmentParams(surfaces=False))
    # air only: no breast
    with pytest.raises(sg.SegmentationError, match="no separate air and tissue peaks"):
        sg.segment_volume(_ct(air), sg.SegmentParams(surfaces=False))
    # tissue, but only a 2 mm plate: nothing survives the breast mask's 5 mm opening
    plate = air.copy()
    plate[5:35, 19:21, :] = rng.normal(-100.0, 20.0, (30, 2, 12))
    with pytest.raises(sg.SegmentationError, match="no breast left after thresholding"):
        sg.segment_volume(_ct(plate), sg.SegmentParams(surfaces=False))


# --------------------------------------------------------------------------- the pipeline


@pytest.fixture(scope="module")
def subject():
    """A 200 mL, 25 % subject at 1 mm (labels) and its simulated CT at 1 mm (116 x 112 x 65,
    the simulator's cupping, blur and chest-wall noise)."""
    p = SubjectParams.draw(3, volume_ml=200.0, glandular_fraction=0.25)
    labels = synthesize(p, 1.0, seed=3)
    ct = simulate_ct(labels, seed=4, params=CTSimParams(spacing_mm=(1.0, 1.0, 1.0)))
    return labels, ct


def _segment(ct, values=None, **params):
    v = ct.values if values is None else values
    c = CTVolume(v, ct.spacing_mm, ct.origin_mm, metadata={"slice_axis": 2})
    return sg.segment_volume(c, sg.SegmentParams(surfaces=False, **params))


def test_segmentation_is_invariant_to_the_intensity_scale(subject):
    _, ct = subject
    base = _segment(ct)
    lab0 = base.labels.labels
    # the 1 mm CT's interior histogram has no glandular mode: G falls back to the quantile,
    # on every scale alike
    steps0 = [f["step"] for f in base.record["fallbacks"]]
    assert steps0 == ["histogram_classification"]
    assert base.record["levels"]["air"] == pytest.approx(AIR, abs=2.0)  # measured 8999.7
    for name, (a, b) in SCALES.items():
        w = (ct.values.astype(np.float64) * a + b).astype(np.float32)
        res = _segment(ct, w)
        n_diff = int(np.count_nonzero(res.labels.labels != lab0))
        if b == 0 and np.log2(a) % 1 == 0:
            # a power of two: every float operation scales exactly -- the same labels
            assert n_diff == 0, name
        else:
            # float32 rounds the diffusion's updates differently at other magnitudes (about
            # 1e-3 HU): a handful of the 844 480 voxels that lie on a threshold flip; measured
            # 0 to 6
            assert n_diff <= 20, (name, n_diff)
        lv = res.record["levels"]
        # the same to 0.1 HU-equivalent (float32 rounding of a v + b moves a few voxels
        # between the histogram's bins)
        assert (lv["adipose"] - b) / a == pytest.approx(base.record["levels"]["adipose"], abs=0.1)
        sc = res.record["scatter_correction"]["adipose_level"]
        assert (sc - b) / a == pytest.approx(
            base.record["scatter_correction"]["adipose_level"], abs=0.1
        )
        assert [f["step"] for f in res.record["fallbacks"]] == steps0


def test_levels_and_fallbacks_are_recorded_in_segmentation_json(subject, tmp_path):
    _, ct = subject
    path = write_ct(ct, tmp_path / "ct.nrrd")
    sg.segment_file(path, tmp_path / "out", surfaces=False)
    doc = json.loads((tmp_path / "out" / "segmentation.json").read_text())
    lv = doc["levels"]
    # the raw CT's histogram: air and noise as simulated (sigma 50 at the chest wall to 25 at
    # the tip); its adipose mode lies above 9858 because the cupping (up to +293 at the
    # edge) spreads the adipose voxels upwards -- measured 10010
    assert lv["air"] == pytest.approx(AIR, abs=2.0)
    assert 25.0 < lv["noise_sigma"] < 50.0
    assert ADIPOSE - 10 < lv["adipose"] < ADIPOSE + 200
    assert lv["unit"] == pytest.approx((lv["adipose"] - lv["air"]) / AIR_ADIPOSE_HU)
    assert lv["prethreshold_applied"] == lv["prethreshold"]
    assert "glandular_fallback" in lv["fallbacks"]  # recorded, not used
    # the one fallback of this CT: no glandular mode, G is the quantile
    assert [f["step"] for f in doc["fallbacks"]] == ["histogram_classification"]
    assert doc["fallbacks"][0]["used"].startswith("0.995 quantile")
    assert doc["params"]["breast_prethreshold"] is None
    # a pre-threshold given as a number is applied as is
    res = _segment(ct, breast_prethreshold=8000.0)
    assert res.record["levels"]["prethreshold_applied"] == 8000.0


@pytest.fixture(scope="module")
def thin_ct(subject):
    """The subject cut to its first 2 mm from the chest wall: no breast voxel lies deeper
    than the scatter fits' 2 mm margin."""
    labels, _ = subject
    lab = labels.labels.copy()
    lab[:, :, 2:] = 0
    thin = LabelVolume(lab, labels.spacing_mm, labels.origin_mm)
    return simulate_ct(thin, seed=4, params=CTSimParams(spacing_mm=(1.0, 1.0, 1.0)))


def test_no_adipose_level_from_the_fit_falls_back_and_finishes(thin_ct):
    # the former crash: "threshold_signal(rule='adipose_fit') needs adipose_level"
    res = _segment(thin_ct, scatter_method="adipose_fit")  # the radial fit's path
    (fb,) = [f for f in res.record["fallbacks"] if f["step"] == "scatter_correction"]
    assert fb["failed"].startswith("adipose_cupping_fit: 0 breast voxels sampled deeper than 2 mm")
    assert "all breast voxels" in fb["used"]
    counts = np.bincount(res.labels.labels.ravel(), minlength=6)
    assert counts[1] + counts[2] > 10_000  # measured 541 skin + 10 192 adipose voxels
    # every voxel of a 2 mm slab is blurred with the air beyond it: the level of all its
    # breast voxels lies between air and adipose -- measured 9725
    a = res.record["scatter_correction"]["adipose_level"]
    assert AIR + 0.5 * (ADIPOSE - AIR) < a < GLAND


def test_seed_scatter_without_rings_falls_back(thin_ct):
    res = _segment(thin_ct, scatter_method="seed")
    failed = [f["failed"] for f in res.record["fallbacks"]]
    assert failed[0] == "scatter_correction: no slice has enough rings for its fit"
    assert res.record["fallbacks"][0]["used"] == "no correction"
    assert failed[1].startswith("the degree-0 adipose fit: 0 breast voxels")


def test_no_glandular_contrast_falls_back_to_the_quartile_split(subject):
    _, ct = subject
    # G as the 0 % quantile lies below A: the level split cannot be made
    res = _segment(ct, glandular_quantile=0.0)
    (fb,) = res.record["fallbacks"]
    assert fb["step"] == "adipose_fgt_levels" and "G > A" in fb["failed"]
    assert res.record["fgt_levels"]["method"] == "quantile"
    lab = res.labels.labels
    assert (lab == 3).sum() > 0 and (lab == 5).sum() > 0


def test_a_refit_without_enough_adipose_rings_keeps_the_previous_profile(subject):
    labels, _ = subject
    n0, n1, n2 = labels.labels.shape
    z, y, x = np.mgrid[:n0, :n1, :n2]
    r = np.hypot(z - n0 / 2, y - n1 / 2)
    lab = np.zeros(labels.labels.shape, np.uint8)
    lab[(r < 9) & (x < 10)] = 1
    lab[(r < 7.5) & (x < 9)] = 2
    lab[(r < 5) & (x > 2) & (x < 8)] = 5
    ct = simulate_ct(
        LabelVolume(lab, labels.spacing_mm, labels.origin_mm),
        seed=4,
        params=CTSimParams(spacing_mm=(1.0, 1.0, 1.0)),
    )
    res = _segment(ct, scatter_method="adipose_fit")  # the radial fit's rings
    (fb,) = [f for f in res.record["fallbacks"] if f["step"] == "scatter_correction"]
    assert "round 1: 0 rings with at least 100 adipose voxels" in fb["failed"]
    assert fb["used"] == "the previous round's profile"
    assert len(res.record["scatter_correction"]["rounds"]) == 1
