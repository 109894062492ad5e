"""Morph requests: the volume rescaling reports (or refuses) a fit that does not converge."""

from dataclasses import replace

import numpy as np
import pytest

from templates.morph import VOLUME_TOLERANCE, MorphError, MorphRequest, rescale_to_volume


def _ball(radius_mm):
    """Indicator of a half ball on the chest wall (x >= 0), target frame, mm."""
    return lambda q: (np.linalg.norm(q, axis=1) <= radius_mm).astype(np.float32)


def test_rescale_converges_on_a_half_ball():
    r = 60.0
    target_ml = 0.5 * 4.0 / 3.0 * np.pi * 80.0**3 / 1e3  # a larger half ball: f ~ 4/3
    lo, hi = np.array([0.0, -r, -r]), np.array([r, r, r])
    f, *_, got_ml, rescale = rescale_to_volume(_ball(r), lo, hi, 2.0, target_ml)
    assert rescale["converged"] and abs(got_ml / target_ml - 1) < VOLUME_TOLERANCE
    assert f == pytest.approx(80.0 / 60.0, rel=0.02)


def _fixed_count(n_vox):
    """An indicator that ignores the scale: always the same number of breast voxels."""

    def fixed(q):
        out = np.zeros(len(q), np.float32)
        out[:n_vox] = 1.0
        return out

    return fixed


def test_rescale_that_cannot_converge_is_refused():
    lo, hi = np.array([0.0, -20.0, -20.0]), np.array([20.0, 20.0, 20.0])
    with pytest.raises(MorphError, match=r"after 6 passes its voxel volume is off by -50"):
        rescale_to_volume(_fixed_count(6250), lo, hi, 2.0, 100.0)  # 6250 x 8 mm³ = 50 mL


def test_rescale_slightly_off_is_kept_and_recorded():
    # a breast of fixed voxel count 0.5 % above the request: kept, flagged unconverged
    lo, hi = np.array([0.0, -30.0, -30.0]), np.array([30.0, 30.0, 30.0])
    *_, rescale = rescale_to_volume(_fixed_count(12563), lo, hi, 2.0, 100.0)
    assert not rescale["converged"] and rescale["passes"] == 6
    assert rescale["relative_volume_error"] == pytest.approx(0.005, abs=1e-4)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"volume_ml": float("nan")}, r"volume_ml \(--volume\) must be 50-5000 mL"),
        ({"volume_ml": 1e6}, r"volume_ml \(--volume\) must be 50-5000 mL"),
        ({"glandular_fraction": float("nan")}, "glandular_fraction"),
        ({"glandular_fraction": 25}, r"give 0\.25 for 25 %"),
        ({"voxel_mm": float("inf")}, r"voxel_mm \(--voxel\) must be 0.2-3 mm"),
        ({"skin_mm": float("nan")}, "skin_mm must be >= 0"),
        ({"volume_ml": np.float32(600.0), "blend": 0}, r"blend \(--blend\)"),
    ],
)
def test_morph_request_refuses_out_of_range_and_non_finite(fields, match):
    with pytest.raises(MorphError, match=match):
        MorphRequest(**{"volume_ml": 600.0, "glandular_fraction": 0.2, **fields})


def test_blend_beyond_the_library_is_refused():
    """--blend 100 with 8 templates ran for minutes (blending every template); now refused."""
    from templates import DEFAULT_REQUEST, load_library
    from templates.morph import choose_templates

    library = load_library()
    space = library.shape_space
    request = replace(DEFAULT_REQUEST, blend=len(library.names) + 1)
    with pytest.raises(MorphError, match=rf"is more than the {len(library.names)} templates"):
        choose_templates(space, library, np.zeros(2), request)
