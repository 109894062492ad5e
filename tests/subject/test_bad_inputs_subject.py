"""Bad inputs to synthesis and segmentation are refused up front, by name, in one line.

Every check here runs at the parameter level (no full synthesis): voxel sizes against the
skin and the memory, volumes and fractions against the supported ranges, NaN / inf, the
shape fit's convergence, surfaces that come out missing, and segmentation messages that
name what the CLI user can change.
"""

import numpy as np
import pytest

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import LabelVolume
from phantomgen.subject import synth
from phantomgen.subject.synth import SubjectParams, SynthesisError, check_voxel


@pytest.mark.parametrize("voxel", [50.0, 3.0])
def test_coarse_voxel_is_refused_before_synthesis(voxel):
    # measured: at >= 2 x skin (3 mm) no voxel centre lies inside the 1.5 mm skin
    with pytest.raises(SynthesisError, match=r"--voxel\) .* too coarse.*below 3 mm"):
        synth.synthesize_phantom(SubjectParams(), voxel_mm=voxel, seed=1)


def test_fine_voxel_is_refused_with_its_size_in_gib():
    with pytest.raises(SynthesisError, match=r"0\.01 mm needs about .* GiB.*limit is") as err:
        synth.synthesize_phantom(SubjectParams(), voxel_mm=0.01, seed=1)
    assert "\n" not in str(err.value) and issubclass(SynthesisError, PhantomgenError)


def test_memory_limit_scales_with_the_available_memory(monkeypatch):
    p = SubjectParams()
    est = check_voxel(p, 1.0, surfaces=True)
    assert est["grid_voxels"] == pytest.approx(1.1 * 152 * 161 * 86, rel=0.01)  # 600 mL, 1 mm
    monkeypatch.setattr(synth, "_available_memory_bytes", lambda: 0.5 * 2**30)
    with pytest.raises(SynthesisError, match=r"limit is 0\.4 GiB .* at least"):
        check_voxel(p, 1.0, surfaces=True)


@pytest.mark.parametrize("voxel", [float("nan"), float("inf"), 0.0, -1.0])
def test_nan_inf_and_non_positive_voxels(voxel):
    with pytest.raises(SynthesisError, match="voxel_mm"):
        synth.synthesize(SubjectParams(), voxel_mm=voxel)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("volume_ml", 1e6, r"1e\+06 mL is outside the 100-3000 mL"),
        ("volume_ml", 50.0, "outside the 100-3000 mL"),
        ("volume_ml", float("nan"), "volume_ml .*finite"),
        ("volume_ml", float("inf"), "volume_ml .*finite"),
        ("glandular_fraction", 25.0, r"did you mean 0\.25"),
        ("glandular_fraction", 0.9, "outside the 0-0.7"),
        ("glandular_fraction", float("nan"), "glandular_fraction .*finite"),
        ("ptosis", float("inf"), "ptosis must be a finite"),
        ("skin_mm", float("nan"), "skin_mm must be a finite"),
        ("harmonics", ((2.0, 0.1, float("nan"), 0.0),), "harmonics must be a finite"),
        ("gland_offset", (0.1, float("inf")), "gland_offset must be a finite"),
    ],
)
def test_subject_params_refuse_out_of_range_and_non_finite(field, value, match):
    with pytest.raises(SynthesisError, match=match):
        SubjectParams(**{field: value})
    with pytest.raises(SynthesisError, match=match):  # the CLI's path: draw with overrides
        SubjectParams.draw(1, **{field: value})


def test_supported_ranges_still_accepted():
    SubjectParams(volume_ml=100.0, glandular_fraction=0.0)
    SubjectParams(volume_ml=3000.0, glandular_fraction=0.7)
    check_voxel(SubjectParams(), 2.9)


def _fake_mask(fraction):
    """A _breast_mask that ignores the radius: its voxel volume never follows the fit."""

    def fake(shape, grid, fillet_mm=1.0, want_fields=False):
        target_vox = shape.params.volume_ml * 1e3 / grid.voxel_mm**3
        mask = np.zeros(grid.shape, bool)
        mask.reshape(-1)[: int(round(fraction * target_vox))] = True
        if not want_fields:
            return mask
        z = np.zeros(grid.shape, np.float32)
        return mask, z, z, z

    return fake


def test_shape_fit_that_does_not_converge_is_refused(monkeypatch):
    monkeypatch.setattr(synth, "_breast_mask", _fake_mask(0.5))
    with pytest.raises(SynthesisError, match=r"after 3 passes .* off by -50\.0%"):
        synth._fit_shape(SubjectParams(volume_ml=150.0), 2.0)


def test_shape_fit_slightly_off_is_kept_and_recorded(monkeypatch):
    monkeypatch.setattr(synth, "_breast_mask", _fake_mask(1.01))
    fit = synth._fit_shape(SubjectParams(volume_ml=150.0), 2.0)[-1]
    assert fit["passes"] == 3 and not fit["converged"]
    assert fit["relative_volume_error"] == pytest.approx(0.01, abs=1e-3)
    assert fit["tolerance"] == synth.VOLUME_FIT_TOLERANCE


def test_unreachable_glandular_fraction_is_refused():
    p = SubjectParams(glandular_fraction=0.7)
    score = np.arange(100, dtype=np.float32)
    candidate = np.zeros(100, bool)
    candidate[:50] = True  # half the breast may hold gland: at most ~0.5 even as fgt100
    septa = np.zeros(100, bool)
    with pytest.raises(SynthesisError, match=r"0\.7 cannot be reached .* at most 0\.48"):
        synth._assign_fgt(score, candidate, septa, 100, p)


def test_missing_required_surface_is_refused(monkeypatch):
    """A label volume whose gland is single voxels (the surfaces drop components under 8
    voxels) gets no fgt25 surface: a named error, not a phantom without gland."""
    z, y, x = np.mgrid[:24, :24, :24]
    r = np.sqrt((z - 12.0) ** 2 + (y - 12.0) ** 2 + (x - 12.0) ** 2)
    labels = np.where(r < 10, 2, 0).astype(np.uint8)
    labels[(r >= 9) & (r < 10)] = 1
    labels[12, 12, 12] = labels[8, 12, 12] = 3
    vol = LabelVolume(labels, (2.0, 2.0, 2.0), (0.0, 0.0, 1.0))
    monkeypatch.setattr(synth, "synthesize", lambda *a, **k: (vol, {}))
    with pytest.raises(SynthesisError, match=r"no surface for 'fgt25' \(2 voxels\)"):
        synth.synthesize_phantom(SubjectParams(volume_ml=150.0), voxel_mm=2.0, seed=1)


# --------------------------------------------------------------------------- segmentation


def test_segmentation_messages_name_what_the_cli_user_can_do():
    from phantomgen.subject.ctvolume import CTVolume
    from phantomgen.subject.segment import breast_mask, segment_volume

    hu = np.full((8, 8, 4), -1000.0, np.float32)
    hu[2:6, 2:6] = -100.0  # fat in plain HU
    # by default the pre-threshold comes from the histogram's levels, on any scale
    mask, _ = breast_mask(hu, opening_px=0, spacing_mm=(0.5, 0.5, 1.0), slice_axis=2)
    assert mask.sum() == 64 and mask[2:6, 2:6].all()
    # a number is a CT number on the CT's own scale: 8000 is above all of plain HU
    with pytest.raises(PhantomgenError, match="pre-threshold") as err:
        breast_mask(hu, prethreshold=8000.0, spacing_mm=(0.5, 0.5, 1.0), slice_axis=2)
    msg = str(err.value)
    assert "-1000..-100" in msg and "leave it unset" in msg
    assert "(SegmentParams.breast_prethreshold in the Python API)" in msg
    with pytest.raises(PhantomgenError, match=r"--slice-axis 0, 1 or 2"):
        segment_volume(CTVolume(hu + 10000.0, (0.5, 0.5, 1.0)))


def test_isodata_iteration_reports_convergence():
    from phantomgen.subject.segment import threshold_signal

    rng = np.random.default_rng(0)
    v = np.where(rng.random((20, 20, 6)) < 0.3, 10040.0, 9900.0) + rng.normal(0, 5, (20, 20, 6))
    region = np.ones(v.shape, bool)
    full = threshold_signal(v, region, rule="isodata", min_voxels=10)["isodata"]
    assert full["converged"] and full["iterations"] < 200
    cut = threshold_signal(v, region, rule="isodata", min_voxels=10, max_iter=1)["isodata"]
    assert not cut["converged"] and cut["iterations"] == 1 and cut["last_change"] > 0.01
