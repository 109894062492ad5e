"""The plain baseline segmentation (phantomgen.subject.segment.baseline)."""

import numpy as np
import pytest

from phantomgen.subject.ctfamily import CTCase, make_case
from phantomgen.subject.segment.baseline import baseline_segment, otsu
from phantomgen.subject.segment.evaluation import evaluate


def _two_level(lo=0.0, hi=1.0):
    """An ellipsoidal breast (value ``hi``) touching the x = 0 face, in air (``lo``)."""
    z, y, x = np.ogrid[-20:21, -25:26, 0:30]
    inside = (z / 18.0) ** 2 + (y / 23.0) ** 2 + (x / 27.0) ** 2 <= 1.0
    return np.where(inside, hi, lo).astype(np.float32), inside


def test_otsu_two_levels():
    v = np.r_[np.zeros(1000), np.ones(300)]
    t = otsu(v)
    assert 0.0 < t <= 1.0
    assert otsu(np.full(10, 3.0)) == 3.0


@pytest.mark.parametrize("scale", [(1.0, 0.0), (1000.0, -1000.0), (0.2, 0.0003), (4.0, 800.0)])
def test_noiseless_two_level_breast_dice_one(scale):
    a, b = scale
    v, inside = _two_level(b, a + b)
    before = v.copy()
    lab = baseline_segment(v, (1.0, 1.0, 1.0))
    assert np.array_equal(v, before)  # input not modified
    truth = np.where(inside, 2, 0).astype(np.uint8)
    ev = evaluate(lab, truth)
    assert ev["dice"]["breast"] == 1.0
    # skin: the voxels within 1.45 mm of the surface (half a voxel out), never the x = 0 face
    assert set(np.unique(lab)) <= {0, 1, 2, 5}
    assert lab[20, 25, 0] == 2  # the centre of the chest-wall face is not skin
    # the tip voxel (x = 27, surface at 27.5) is skin, one 3 mm deeper is not
    assert lab[20, 25, 27] == 1 and lab[20, 25, 24] == 2


def test_same_labels_on_every_scale():
    c = CTCase(
        volume_ml=60.0,
        spacing_mm=(1.0, 1.0, 1.0),
        skin_mm=1.45,
        noise="uniform",
        noise_sigma=0.1,
        psf_fwhm_mm=(1.0, 1.0, 1.0),
        scale="mu_cm",
        margin_mm=4.0,
    )
    ct, truth, _ = make_case(c, 0)
    ref = baseline_segment(ct.values, ct.spacing_mm)
    for a, b in ((1000.0, -2.0), (4.0, 10000.0)):
        lab = baseline_segment(a * ct.values.astype(np.float64) + b, ct.spacing_mm)
        assert np.count_nonzero(lab != ref) <= 1e-4 * ref.size


def test_superquadric_noiseless_scores():
    """Two tissues, the baseline's skin thickness: breast, skin and FGT Dice 1."""
    c = CTCase(
        volume_ml=60.0,
        spacing_mm=(1.0, 1.0, 1.0),
        skin_mm=1.45,
        scale="hu",
        margin_mm=4.0,
        fgt_level_fractions=(0.0, 0.0, 1.0),
        tissues="hammerstein",
    )
    ct, truth, _ = make_case(c, 0)
    # skin and glandular are both above adipose; make the skin adipose-like so the inner
    # Otsu sees two levels only: replace the skin's value by the adipose one
    v = ct.values.copy()
    v[truth.labels == 1] = ct.metadata["tissue_values"]["adipose"]
    lab = baseline_segment(v, ct.spacing_mm)
    ev = evaluate(lab, truth.labels)
    assert ev["dice"]["breast"] == 1.0
    assert ev["dice"]["skin"] == 1.0
    assert ev["dice"]["fgt"] == 1.0
    assert ev["glandular_fraction"]["difference_pp"] == pytest.approx(0.0, abs=1e-9)


def test_fov_padding_does_not_become_the_air_threshold():
    c = CTCase(
        volume_ml=60.0,
        spacing_mm=(1.0, 1.0, 1.0),
        scale="hu",
        margin_mm=4.0,
        fov_pad_hu=-3024.0,
        noise="uniform",
        noise_sigma=0.1,
    )
    ct, truth, _ = make_case(c, 0)
    lab = baseline_segment(ct.values, ct.spacing_mm)
    assert evaluate(lab, truth.labels)["dice"]["breast"] > 0.99
