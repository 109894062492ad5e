"""The segmentation's step table (phantomgen.subject.segment.steps) against the seed's Table 1,
and the driver's loop (pipeline.run_steps): one progress call, timing and record per step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import ndimage

from phantomgen.subject import segment as sg
from phantomgen.subject.ctvolume import CTVolume
from phantomgen.subject.segment.pipeline import run_steps
from phantomgen.subject.segment.steps import STEPS, Context, State, Step, StepOutput

#: The seed's Table 1 ("Methodology to create breast phantom"), verbatim and in order.
TABLE_1 = (
    "Noise reduction on raw projection images",
    "Image reconstruction with FBP",
    "Scatter correction",
    "Masking of breast volume and skin",
    "Iterative histogram classification",
    "Skin removal",
    "Ellipsoidal connection",
    "Targeted region growing",
    "Volumetric processing",
    "Adipose classification",
    "FGT differentiation",
    "Surface model generation",
)

#: The step names: progress names and (with ``_s``) ``timings`` keys of segmentation.json.
NAMES = (
    "denoise",
    "breast_mask",
    "scatter_correction",
    "skin_mask",
    "histogram_classification",
    "skin_definition",
    "islands_bridge",
    "ellipsoidal_connection",
    "region_growing",
    "volumetric",
    "adipose_fgt_levels",
    "surfaces",
    "evaluation",
)


def _collapse(rows):
    """Consecutive repeats merged: several steps may implement one Table 1 row."""
    out = []
    for r in rows:
        if not out or out[-1] != r:
            out.append(r)
    return out


def test_step_table_names_are_the_recorded_ones():
    assert tuple(s.name for s in STEPS) == NAMES
    assert all(isinstance(s, Step) and callable(s.run) for s in STEPS)


def test_step_table_follows_table_1():
    assert all(r in TABLE_1 for s in STEPS for r in s.seed_rows)
    # the one departure: the breast mask runs before the scatter correction, whose ring
    # centres are the mask's centroids (the seed: masking order "is not critical")
    names = [s.name for s in STEPS]
    i = names.index("breast_mask")
    assert STEPS[i].seed_rows == ("Masking of breast volume and skin",)
    assert names[i + 1] == "scatter_correction"
    rest = [s for s in STEPS if s.name != "breast_mask"]
    rows = _collapse([r for s in rest for r in s.seed_rows])
    # every row but the reconstruction (our input is the reconstructed volume), in order
    assert rows == [r for r in TABLE_1 if r != "Image reconstruction with FBP"]
    # steps of ours (no Table 1 row) come after all of the seed's
    ours = [k for k, s in enumerate(STEPS) if not s.seed_rows]
    assert ours == list(range(len(STEPS) - len(ours), len(STEPS)))


def _fake_steps():
    """Three pure steps: each reads the previous step's field and records one entry."""

    def first(c, s):
        return StepOutput(state={"flip": True}, record={"a": 1}, kept={"ka": 1})

    def second(c, s):
        assert s.flip  # the state the first step left
        return StepOutput(state={"changes": {"n": 2}}, record={"b": 2})

    def third(c, s):
        return StepOutput(record={"c": s.changes["n"] + 1}, kept={"kc": 3})

    return (Step("one", ("x",), first), Step("two", (), second), Step("three", (), third))


@pytest.mark.parametrize("keep", [False, True])
def test_run_steps_records_one_entry_per_step(keep):
    steps = _fake_steps()
    ctx = Context(sg.SegmentParams(), (0.25, 0.25, 0.5), (0.0, 0.0, 0.0), 2)
    start = State(ct=np.zeros((2, 2, 2)))
    calls = []
    run = run_steps(steps, ctx, start, progress=lambda *a: calls.append(a), keep=keep)
    assert calls == [("one", 0, 3), ("two", 1, 3), ("three", 2, 3), ("done", 3, 3)]
    assert list(run.timing_s) == ["one", "two", "three"]
    assert all(t >= 0 for t in run.timing_s.values())
    assert list(run.record.items()) == [("a", 1), ("b", 2), ("c", 3)]
    assert run.kept == ({"ka": 1, "kc": 3} if keep else None)
    assert run.state.flip and run.state.changes == {"n": 2}
    assert not start.flip and start.changes is None  # the states are values, never changed
    with pytest.raises(dataclasses.FrozenInstanceError):
        start.flip = True


def _small_ct(seed=0, truth=False):
    """A tapering cylinder of adipose with glandular blobs, in air; slice axis 2 (64 x 64 x 24,
    0.5 x 0.5 x 1 mm), chest wall (the widest slice) first; with ``truth`` also the breast
    and gland masks it was made from."""
    rng = np.random.default_rng(seed)
    n, ns = 64, 24
    i, j = np.mgrid[:n, :n]
    r2 = (i - n / 2 + 0.5) ** 2 + (j - n / 2 + 0.5) ** 2
    radius = np.linspace(28.0, 14.0, ns)
    breast = r2[:, :, None] <= radius[None, None, :] ** 2
    gland = ndimage.gaussian_filter(rng.random((n, n, ns)), (2, 2, 1)) > 0.52
    v = np.where(breast, np.where(gland, 10015.0, 9858.0), 9000.0)
    v = (v + rng.normal(0.0, 8.0, v.shape)).astype(np.float32)
    ct = CTVolume(v, (0.5, 0.5, 1.0), metadata={"slice_axis": 2})
    return (ct, breast, gland & breast) if truth else ct


def test_segment_volume_records_one_timing_and_progress_per_step():
    ct, breast, gland = _small_ct(truth=True)
    calls = []
    res = sg.segment_volume(
        ct,
        sg.SegmentParams(surfaces=False),
        progress=lambda *a: calls.append(a),
        keep_steps=True,
    )
    total = len(STEPS)
    assert calls == [(n, k, total) for k, n in enumerate(NAMES)] + [("done", total, total)]
    timing = res.record["timings"]
    assert list(timing) == [f"{n}_s" for n in NAMES] + ["total_s"]
    assert timing["total_s"] == pytest.approx(sum(timing[f"{n}_s"] for n in NAMES))
    # the record: the run's head, then each step's entries in step order, then the timing
    assert list(res.record) == [
        "source",
        "software",
        "params",
        "input",
        "scale",
        "levels",
        "fallbacks",
        "denoise",
        "orientation",
        "breast_mask",
        "scatter_correction",
        "threshold_signal",
        "skin",
        "ellipsoidal_connection",
        "region_growing",
        "volumetric",
        "fgt_changes",
        "fgt_levels",
        "result",
        "surfaces",
        "evaluation",
        "timings",
    ]
    assert list(res.record["fgt_changes"]) == [
        "initial",
        "islands",
        "bridge",
        "ellipsoidal_connection",
        "region_growing",
        "volumetric",
        "final",
    ]
    assert list(res.steps) == [
        "ct",
        "denoised",
        "breast",
        "corrected",
        "scatter_info",
        "skin_mask",
        "dense",
        "fgt_initial",
        "fgt_no_islands",
        "fgt_islands",
        "fgt_ellipse",
        "fgt_ladder",
        "fgt_volumetric",
    ]
    lab = res.labels.labels
    assert lab.shape == ct.shape and set(np.unique(lab)) <= set(range(6))
    assert (lab == 2).any()  # adipose between the blobs
    # against the masks the volume was made from (contrast 157 over noise 8): the breast
    # measured 0.998; the blobs, below the rim the skin step takes, 0.852 (0.807 and 0.835
    # for seeds 1 and 2: the region growing and volumetric steps widen them)
    assert sg.dice(lab >= 1, breast) > 0.99
    inner = lab >= 2
    assert sg.dice((lab >= 3) & inner, gland & inner) > 0.8
    assert res.record["evaluation"] is None and res.phantom is None
