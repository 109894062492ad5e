"""The driver: :func:`run_steps` executes the step table, :func:`segment_volume` and
:func:`segment_file` wrap it for a CT volume and a CT file.

The per-step bookkeeping (progress callback, timing, record, kept volumes) is written
once, in :func:`run_steps`; the steps themselves are in
:mod:`phantomgen.subject.segment.steps`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phantomgen.core.phantom import LabelVolume, SurfacePhantom
from phantomgen.core.version import __version__
from phantomgen.subject.segment.params import SegmentationError, SegmentParams
from phantomgen.subject.segment.steps import STEPS, Context, State, Step

#: ``progress(step_name, done, total)``: called before each step and once at the end.
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True, eq=False)
class Run:
    """The outcome of :func:`run_steps`.

    Attributes
    ----------
    state : State
        The state after the last step.
    record : dict
        The steps' record entries, in step order.
    timing_s : dict
        Wall time of each step (s), by step name, in step order.
    kept : dict or None
        With ``keep``: the steps' intermediate volumes by name.
    """

    state: State
    record: dict
    timing_s: dict[str, float]
    kept: dict | None


def run_steps(
    steps: tuple[Step, ...],
    context: Context,
    state: State,
    *,
    progress: Progress | None = None,
    keep: bool = False,
) -> Run:
    """Run ``steps`` in order, each on the state the previous one left.

    Parameters
    ----------
    steps : tuple of Step
    context : Context
    state : State
        The initial state.
    progress : callable(step_name, done, total), optional
        Called before each step (``done`` steps finished of ``total``) and with
        ``("done", total, total)`` at the end.
    keep : bool
        Collect each step's intermediate volumes (memory: several volumes).

    Returns
    -------
    Run
        One record merge, one timing entry and, with ``keep``, one set of kept volumes
        per step.
    """
    total = len(steps)
    record: dict = {}
    timing: dict[str, float] = {}
    kept: dict | None = {} if keep else None
    for done, step in enumerate(steps):
        if progress is not None:
            progress(step.name, done, total)
        t0 = time.perf_counter()
        out = step.run(context, state)
        state = dataclasses.replace(state, **out.state)
        timing[step.name] = time.perf_counter() - t0
        record.update(out.record)
        if kept is not None:
            kept.update(out.kept)
        del out  # its volumes live on in the state only as long as a later step reads them
    if progress is not None:
        progress("done", total, total)
    return Run(state, record, timing, kept)


@dataclass(frozen=True)
class SegmentResult:
    """Output of :func:`segment_volume`.

    labels : LabelVolume
        The seed classes on the CT grid (slice axis last, chest wall first).
    phantom : SurfacePhantom or None
        Surfaces + labels + provenance (None when ``params.surfaces`` is False).
    record : dict
        The ``segmentation.json`` content.
    steps : dict or None
        With ``keep_steps``: intermediate volumes by step name.
    """

    labels: LabelVolume
    phantom: SurfacePhantom | None
    record: dict
    steps: dict | None = None


def _orient(ct, slice_axis: int):
    """Move the slice axis last: (values view, spacing, origin) in that order."""
    v = np.moveaxis(np.asarray(ct.values), slice_axis, 2)
    sp = list(np.asarray(ct.spacing_mm)[[a for a in range(3) if a != slice_axis] + [slice_axis]])
    org = list(np.asarray(ct.origin_mm)[[a for a in range(3) if a != slice_axis] + [slice_axis]])
    return v, tuple(float(s) for s in sp), tuple(float(o) for o in org)


def segment_volume(
    ct,
    params: SegmentParams | None = None,
    *,
    truth: LabelVolume | None = None,
    progress: Progress | None = None,
    slice_axis: int | None = None,
    keep_steps: bool = False,
    source: str | None = None,
) -> SegmentResult:
    """Segment a breast CT volume into the seed's classes (Table 1, in order).

    Runs :data:`~phantomgen.subject.segment.steps.STEPS` with :func:`run_steps`.

    Parameters
    ----------
    ct : CTVolume
        Any affine intensity scale (HU, HU + 1000, HU + 10000, attenuation in cm⁻¹, stored
        DICOM values): the levels are estimated from its histogram
        (:func:`~phantomgen.subject.segment.levels.estimate_levels`).  Not modified.
    params : SegmentParams, optional
    truth : LabelVolume, optional
        Known labels (a synthetic subject); resampled to the CT grid by nearest
        neighbour and compared (:func:`evaluate`).
    progress : callable(step_name, done, total), optional
        Called before each step (``done`` steps finished of ``total``) and once at
        the end.
    slice_axis : int, optional
        Overrides ``ct.metadata["slice_axis"]``.
    keep_steps : bool
        Keep intermediate volumes in ``SegmentResult.steps`` (memory: several
        copies of the volume).
    source : str, optional
        Recorded in the provenance (the CT file).

    Returns
    -------
    SegmentResult
        Its record ends with ``timings``: ``{step}_s`` per step and ``total_s``.

    Raises
    ------
    ValueError
        No slice axis, no breast above the pre-threshold, a constant volume, no
        breast voxel left.
    """
    p = SegmentParams() if params is None else params
    if slice_axis is None:
        slice_axis = ct.metadata.get("slice_axis") if isinstance(ct.metadata, dict) else None
    if slice_axis is None or int(slice_axis) not in (0, 1, 2):
        raise SegmentationError(
            f"the CT volume names no slice axis (metadata['slice_axis'] = {slice_axis!r}); "
            "pass --slice-axis 0, 1 or 2 (slice_axis= in the Python API): the array axis "
            "along which the scanner's slices are stacked (0 for DICOM / ITK files, 2 for "
            "phantomgen ct volumes)"
        )
    slice_axis = int(slice_axis)
    shape = np.shape(ct.values)
    if len(shape) != 3:
        raise SegmentationError(
            f"the CT volume has shape {shape}, not three axes: segmentation needs the whole "
            "reconstructed volume (a stack of slices), not one slice or a projection"
        )
    v0, sp, org = _orient(ct, slice_axis)
    context = Context(p, sp, org, slice_axis, truth)
    head = {
        "source": source,
        "software": {"phantomgen": __version__},
        "params": p.to_dict(),
        "input": {
            "shape": list(ct.shape),
            "spacing_mm": list(ct.spacing_mm),
            "origin_mm": list(ct.origin_mm),
            "slice_axis": slice_axis,
        },
        "scale": {"plane_factor": context.plane_factor, "slice_ratio": context.slice_ratio},
    }
    run = run_steps(STEPS, context, State(ct=v0), progress=progress, keep=keep_steps)
    # every time measurement in one block, last (seconds, keys ending _s): the rest of the
    # record is the same for the same inputs
    timings = {f"{name}_s": t for name, t in run.timing_s.items()}
    timings["total_s"] = float(sum(run.timing_s.values()))
    rec = {**head, **run.record, "timings": timings}
    label_vol = run.state.label_volume
    phantom = run.state.phantom
    if phantom is not None:
        phantom = SurfacePhantom(phantom.surfaces, label_vol, _provenance(rec))
    return SegmentResult(label_vol, phantom, rec, run.kept)


def _provenance(rec: dict) -> dict:
    """The phantom's provenance: the record's entries that describe the input and result."""
    keep = ("source", "software", "params", "input", "scale", "result")
    return {"source_kind": "phantomgen.subject.segment", **{k: rec.get(k) for k in keep}}


def _read_truth(truth) -> LabelVolume | None:
    """The label volume of ``truth``: a LabelVolume as is, or a phantom folder's."""
    if truth is None or isinstance(truth, LabelVolume):
        return truth
    from phantomgen.core.folder import read_phantom
    from phantomgen.core.phantom import PhantomFormatError

    ph = read_phantom(truth, validate=False)
    if ph.label_volume is None:
        raise PhantomFormatError(f"{truth}: the truth phantom has no label volume")
    return ph.label_volume


def segment_file(
    ct_path,
    out_folder,
    *,
    truth=None,
    progress: Progress | None = None,
    **params,
) -> dict:
    """Segment a CT file and write the subject folder (for ``phantomgen segment``).

    Parameters
    ----------
    ct_path : str or Path
        Anything :func:`phantomgen.subject.ctvolume.read_ct` reads.
    out_folder : str or Path
        Written with :func:`phantomgen.core.folder.write_phantom` (labels, surfaces,
        provenance) plus ``segmentation.json`` (atomic).
    truth : str, Path or LabelVolume, optional
        A phantom folder with a label volume (e.g. the ``phantomgen synth`` subject
        the CT was simulated from), for Dice and glandular fractions.
    progress : callable(step_name, done, total), optional
    **params
        :class:`SegmentParams` fields, plus ``slice_axis``.

    Returns
    -------
    dict
        The ``segmentation.json`` record.
    """
    from phantomgen.core.folder import write_phantom
    from phantomgen.subject.ctvolume import read_ct

    slice_axis = params.pop("slice_axis", None)
    unknown = set(params) - {f.name for f in dataclasses.fields(SegmentParams)}
    if unknown:
        raise SegmentationError(
            f"unknown segmentation parameter(s) {sorted(unknown)}; known: "
            f"{[f.name for f in dataclasses.fields(SegmentParams)]}"
        )
    p = SegmentParams(**params)
    ct = read_ct(ct_path)
    res = segment_volume(
        ct,
        p,
        truth=_read_truth(truth),
        progress=progress,
        slice_axis=slice_axis,
        source=str(ct_path),
    )
    out = Path(out_folder)
    rec = dict(res.record)
    rec["ct_metadata"] = {k: ct.metadata[k] for k in ("source", "seed") if k in ct.metadata}
    if truth is not None and not isinstance(truth, LabelVolume):
        rec["truth"] = str(truth)
    rec["timings"] = rec.pop("timings")  # the time-dependent block stays last
    phantom = res.phantom or SurfacePhantom((), res.labels, _provenance(rec))
    write_phantom(phantom, out, extra={"segmentation.json": rec})
    return rec
