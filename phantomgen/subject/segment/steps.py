"""The segmentation as a table of steps: :data:`STEPS`, in the order of the seed's Table 1.

Each step is a :class:`Step` record: its name (the key of its timing in
``segmentation.json`` and the name given to the progress callback), the rows of the
seed's Table 1 it implements, and a small pure function ``run(context, state) ->
StepOutput`` that reads the run's fixed :class:`Context` and the :class:`State` left by
the earlier steps and returns new state fields, entries of the record and, for
``keep_steps``, intermediate volumes.  :func:`phantomgen.subject.segment.pipeline.run_steps`
executes the table.

Order.  The steps follow Table 1 except that the breast mask comes before the scatter
correction (Table 1 lists the masking after it): the correction's ring centres are each
slice's breast-mask centroid, and the seed itself says that the order of the binary
masking "is not critical".  Table 1's "Image reconstruction with FBP" has no step (the
input is the reconstructed volume); the island removal and bridging belong to its
"Skin removal" row (the seed's text removes the islands there, then applies its
"predefined morphological functions", which Table 1 does not list); "Adipose
classification" and "FGT differentiation" are one step; the evaluation against known
labels is ours.

All volumes in the state have the slice axis last, (n0, n1, n_slices), with the chest
wall at slice 0 once the breast mask is found.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from phantomgen.core.phantom import LabelVolume, SurfacePhantom, glandular_fraction
from phantomgen.subject.segment.classify import (
    classify_slices,
    glandular_level,
    threshold_signal,
)
from phantomgen.subject.segment.denoise import denoise_pde, estimate_noise_sigma
from phantomgen.subject.segment.evaluation import evaluate, truth_on_grid
from phantomgen.subject.segment.fgt import fgt_levels
from phantomgen.subject.segment.kernels import _depth_3d
from phantomgen.subject.segment.levels import TissueLevels, estimate_levels
from phantomgen.subject.segment.masks import breast_mask
from phantomgen.subject.segment.mesh import mesh_labels
from phantomgen.subject.segment.morphology import bridge, remove_small_islands
from phantomgen.subject.segment.params import (
    SEED_SPACING_MM,
    SegmentationError,
    SegmentParams,
    _odd,
    _plane_factor,
    scale_area,
    scale_length,
)
from phantomgen.subject.segment.regions import ellipsoidal_connection, ladder_fill, volumetric_pass
from phantomgen.subject.segment.scatter import (
    adipose_cupping_fit,
    adipose_field_fit,
    scatter_correction,
)
from phantomgen.subject.segment.skin import (
    define_skin,
    depth_array_border_inside,
    fov_padding,
    skin_from_profile,
    skin_mask,
)

# --------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class Context:
    """What every step reads and none changes: the parameters and the oriented grid.

    Attributes
    ----------
    params : SegmentParams
    spacing_mm, origin_mm : (3,) float
        Voxel size and first voxel centre (mm), slice axis last.
    slice_axis : int
        The input's slice axis (moved last by the driver).
    truth : LabelVolume or None
        Known labels to compare with (the evaluation step).
    """

    params: SegmentParams
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float]
    slice_axis: int
    truth: LabelVolume | None = None

    @property
    def plane_factor(self) -> float:
        """The scale rule's ``f``: mean ratio of our in-plane pixel to the seed's."""
        return _plane_factor(self.spacing_mm[:2], SEED_SPACING_MM[:2])

    @property
    def slice_ratio(self) -> float:
        """Seed slice spacing over ours: the factor on counts of slices."""
        return SEED_SPACING_MM[2] / self.spacing_mm[2]

    @property
    def seed_pixel_mm(self) -> float:
        """The seed's mean in-plane pixel (mm): seed pixel counts -> mm."""
        return math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])


@dataclass(frozen=True, eq=False)
class State:
    """The volumes and findings passed from step to step; all (n0, n1, n_slices).

    A step returns new values for some fields and ``None`` for volumes no later step
    reads, so that their memory is freed as the run goes.

    Attributes
    ----------
    ct : float array
        The CT numbers (a view of the input, slice axis last).
    levels : TissueLevels or None
        The CT's air, adipose, glandular and skin levels and noise, from its histogram
        (:func:`~phantomgen.subject.segment.levels.estimate_levels`); the steps read
        their intensity scale (``levels.unit``) from it.
    prethreshold : float or None
        The breast pre-threshold applied (the parameter, or from ``levels``).
    fallbacks : tuple of dict
        Each simpler rule a step fell back to (``step``, ``failed``, ``used``), in order.
    denoised : float32 array or None
        After the noise reduction, until the scatter correction.
    breast : bool array or None
        The breast mask.
    flip : bool
        The slices were reversed to put the chest wall first.
    depth_mm : float32 array or None
        3D distance of each breast voxel to the air (mm), the chest-wall face not
        counting; exact up to :func:`_depth_limit_mm`.
    corrected : float32 array or None
        The scatter-corrected values.
    scatter_info : dict or None
        The correction's fit (and the adipose level and noise for the classifier).
    skin_mask : bool array or None
    signal : dict or None
        The per-slice threshold signal (:func:`threshold_signal`).
    dense : bool array or None
        The classifier's non-adipose voxels, until the skin definition.
    skin, fgt : bool array or None
    inside : bool array or None
        Where FGT may be: the breast less the skin (until the volumetric step).
    changes : dict or None
        Voxels each FGT step added and removed, in step order.
    label_volume : LabelVolume or None
        The seed's classes on the CT grid.
    phantom : SurfacePhantom or None
        The surfaces (without provenance).
    """

    ct: np.ndarray
    levels: TissueLevels | None = None
    prethreshold: float | None = None
    fallbacks: tuple = ()
    denoised: np.ndarray | None = None
    breast: np.ndarray | None = None
    flip: bool = False
    depth_mm: np.ndarray | None = None
    corrected: np.ndarray | None = None
    scatter_info: dict | None = None
    skin_mask: np.ndarray | None = None
    signal: dict | None = None
    dense: np.ndarray | None = None
    skin: np.ndarray | None = None
    fgt: np.ndarray | None = None
    inside: np.ndarray | None = None
    changes: dict | None = None
    label_volume: LabelVolume | None = None
    phantom: SurfacePhantom | None = None


@dataclass(frozen=True, eq=False)
class StepOutput:
    """What one step returns.

    Attributes
    ----------
    state : mapping
        New values of :class:`State` fields.
    record : mapping
        Entries of ``segmentation.json``, in order.
    kept : mapping
        Intermediate volumes by name (kept with ``keep_steps`` only).
    """

    state: Mapping[str, Any] = field(default_factory=dict)
    record: Mapping[str, Any] = field(default_factory=dict)
    kept: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Step:
    """One row of the step table.

    Attributes
    ----------
    name : str
        Progress and timing name.
    seed_rows : tuple of str
        The rows of the seed's Table 1 it implements (empty: ours).
    run : callable(Context, State) -> StepOutput
    """

    name: str
    seed_rows: tuple[str, ...]
    run: Callable[[Context, State], StepOutput]


# --------------------------------------------------------------------------- helpers


def _depth_limit_mm(p: SegmentParams) -> float:
    """The largest depth below the surface that any step compares with (mm): the skin
    band of :func:`skin_mask`, the scatter fits' margin, the partial-volume rim, and the
    skin profile's depth (``skin_method="profile"``)."""
    seed_pix = math.sqrt(SEED_SPACING_MM[0] * SEED_SPACING_MM[1])
    px = max(p.skin_std_radius_px + p.skin_dilation_px, p.scatter_margin_px, p.skin_rim_px)
    prof = p.skin_profile_max_mm if p.skin_method == "profile" else 0.0
    return float(max(px * seed_pix, prof))


def _changed(before: np.ndarray, after: np.ndarray) -> dict:
    """Voxels a step set (``added``) and cleared (``removed``) in a boolean mask."""
    return {
        "added": int(np.count_nonzero(after & ~before)),
        "removed": int(np.count_nonzero(before & ~after)),
    }


def _fallbacks(s: State, step: str, items) -> tuple[dict, dict]:
    """The state and record entries for the fallbacks ``items`` (``failed``, ``used``)
    that ``step`` took: the run's list so far plus these, under ``fallbacks``."""
    new = tuple({"step": step, **item} for item in items)
    if not new:
        return {}, {}
    allf = s.fallbacks + new
    return {"fallbacks": allf}, {"fallbacks": [dict(f) for f in allf]}


def _confined(s: State, name: str, grown: np.ndarray, info: dict, kept: str) -> StepOutput:
    """An FGT step's output: ``grown`` kept inside the breast and out of the skin.

    ``grown & s.inside`` is a new array, so the previous mask (and any kept copy of it)
    stays as it was; its changes are counted against that previous mask.
    """
    fgt = grown & s.inside
    changes = {**s.changes, name: _changed(s.fgt, fgt)}
    return StepOutput(state={"fgt": fgt, "changes": changes}, record={name: info}, kept={kept: fgt})


# --------------------------------------------------------------------------- the steps


def reduce_noise(c: Context, s: State) -> StepOutput:
    """The CT's levels (histogram), then noise reduction: partial diffusion, iterations
    scaled to the same length in mm.

    The levels are estimated first, on the raw CT (invalid volumes -- constant,
    non-finite, no air and tissue peaks -- stop here with a named error); the breast
    pre-threshold is the parameter or, by default, the levels' ``air − 0.5 (adipose −
    air)``.  Of the levels' own fallback flags, the one the run uses is recorded under
    ``fallbacks``: no adipose mode (the unit and pre-threshold then rest on the tissue
    median).
    """
    p = c.params
    n_iter = int(round(p.denoise_iterations / c.plane_factor**2))
    if p.denoise_iterations > 0 and n_iter == 0:
        n_iter = 1  # asked for diffusion: at least one iteration on coarse data
    v0 = s.ct
    levels = estimate_levels(v0)
    pre = levels.prethreshold if p.breast_prethreshold is None else p.breast_prethreshold
    # the noise is measured inside the unopened mask: tissue only, not the air
    rough, _ = breast_mask(
        v0, prethreshold=pre, opening_px=0, spacing_mm=c.spacing_mm, slice_axis=2
    )
    sigma = estimate_noise_sigma(v0, rough, slice_axis=2)
    v = denoise_pde(
        v0, iterations=n_iter, kappa=p.denoise_kappa, noise_sigma=sigma, spacing_mm=c.spacing_mm
    )
    rec = {"iterations": n_iter, "noise_sigma_first_last": [float(sigma[0]), float(sigma[-1])]}
    kept = {"ct": v0, "denoised": v}  # as given: before the chest-wall-first flip
    items = []
    if "adipose_fallback" in levels.fallbacks:
        items.append(
            {
                "failed": "the tissue histogram has no adipose mode",
                "used": "the median of the tissue values as the adipose level of the "
                "intensity unit and the pre-threshold",
            }
        )
    fb_state, _ = _fallbacks(s, "levels", items)
    state = {"denoised": v, "levels": levels, "prethreshold": float(pre), **fb_state}
    record = {
        "levels": {**levels.to_dict(), "prethreshold_applied": float(pre)},
        "fallbacks": [dict(f) for f in state.get("fallbacks", ())],
        "denoise": rec,
    }
    return StepOutput(state=state, record=record, kept=kept)


def find_breast(c: Context, s: State) -> StepOutput:
    """Breast mask, chest wall first (the largest end slice), depth below the air."""
    p = c.params
    breast, otsu = breast_mask(
        s.denoised,
        prethreshold=s.prethreshold,
        opening_px=p.breast_opening_px,  # seed pixels, scaled inside
        spacing_mm=c.spacing_mm,
        slice_axis=2,
    )
    area = breast.sum(axis=(0, 1))
    flip = bool(area[-1] > area[0])
    ct, v = s.ct, s.denoised
    if flip:  # chest wall first (views: no copies)
        ct, v, breast = ct[:, :, ::-1], v[:, :, ::-1], breast[:, :, ::-1]
    depth = _depth_3d(breast, c.spacing_mm, max_mm=_depth_limit_mm(p))
    rec = {
        "orientation": {
            "slice_axis_moved_last": c.slice_axis != 2,
            "flipped_chest_wall_first": flip,
        },
        "breast_mask": {"otsu_threshold": otsu, "voxels": int(breast.sum())},
    }
    state = {"ct": ct, "denoised": v, "breast": breast, "flip": flip, "depth_mm": depth}
    return StepOutput(state=state, record=rec, kept={"breast": breast})


def correct_scatter(c: Context, s: State) -> StepOutput:
    """Scatter (cupping) correction; the adipose level and noise for the classifier.

    The classifier (``threshold_rule="adipose_fit"``) and the level split
    (``fgt_split="level"``) need an adipose level; without a fitted one (another
    method, or no correction) it is the degree-0 fit's: the adipose level of the values
    as they are.

    Fallbacks (recorded under ``fallbacks``): when the adipose fit (the default
    method) yields no adipose level -- too few voxels deep enough -- the profile is
    fitted again with degree 0 (no cupping correction); when that has no samples
    either, degree 0 on all breast voxels (the margin dropped, the skin band
    included); when even that yields none, the adipose level is the histogram's
    (:attr:`TissueLevels.adipose`) and the noise is measured below it per slice.  The
    fit's own fallbacks (lowered degree, a kept round, too few adipose voxels) are
    recorded as well; so is a seed correction without any fitted slice (nothing
    subtracted).
    """
    p, sp = c.params, c.spacing_mm
    v, breast, depth = s.denoised, s.breast, s.depth_mm
    unit = s.levels.unit if s.levels is not None else 1.0
    items: list[dict] = []
    # the two adipose fits: the function and its own parameters (the rest is shared)
    fits = {
        "adipose_field": (
            adipose_field_fit,
            {
                "plane_degree": p.scatter_plane_degree,
                "slice_degree": p.scatter_slice_degree,
                "rounds": p.scatter_field_rounds,
            },
        ),
        "adipose_fit": (adipose_cupping_fit, {"rounds": p.scatter_rounds}),
    }
    if p.scatter and p.scatter_method in fits:
        fit, own = fits[p.scatter_method]
        vc, sc_info = fit(
            v,
            breast,
            spacing_mm=sp,
            slice_axis=2,
            depth_mm=depth,
            margin_px=p.scatter_margin_px,
            unit=unit,
            **own,
        )
        items += [
            {"failed": f"{fit.__name__}: {f['failed']}", "used": f["used"]}
            for f in sc_info.get("fallbacks", ())
        ]
    elif p.scatter:
        vc, sc_info = scatter_correction(
            v,
            breast,
            spacing_mm=sp,
            slice_axis=2,
            margin_px=p.scatter_margin_px,
            quantile=p.scatter_quantile,
            depth_mm=depth,
        )
        if sc_info.get("coeffs_mm") is None:
            items.append(
                {
                    "failed": "scatter_correction: no slice has enough rings for its fit",
                    "used": "no correction",
                }
            )
    else:
        vc, sc_info = v, {"coeffs_mm": None}
    needs_level = p.threshold_rule == "adipose_fit" or p.fgt_split == "level"
    if needs_level and sc_info.get("adipose_level") is None:
        # no fitted profile: the adipose level and noise of the values as they are
        _, lv_info = adipose_cupping_fit(
            vc,
            breast,
            spacing_mm=sp,
            slice_axis=2,
            depth_mm=depth,
            margin_px=p.scatter_margin_px,
            degree=0,
            rounds=p.scatter_rounds,
            unit=unit,
        )
        main_failed = p.scatter and p.scatter_method in fits
        fit_name = fits[p.scatter_method][0].__name__ if main_failed else ""
        why = [f"{fit_name}: {sc_info.get('failed')}"] if main_failed else []
        if lv_info.get("adipose_level") is None:
            why.append(f"the degree-0 adipose fit: {lv_info.get('failed')}")
            _, lv_info = adipose_cupping_fit(
                vc, breast, spacing_mm=sp, slice_axis=2, depth_mm=depth, margin_px=0.0,
                degree=0, rounds=p.scatter_rounds, unit=unit,
            )  # fmt: skip
            used = (
                "a degree-0 profile (no cupping correction) fitted to all breast voxels, "
                "the skin band included"
            )
            if lv_info.get("adipose_level") is None:
                why.append(f"on all breast voxels: {lv_info.get('failed')}")
                used = (
                    "the histogram's adipose level (levels.adipose), noise measured below "
                    "it per slice; no cupping correction"
                )
                lv_info = {
                    "adipose_level": s.levels.adipose if s.levels is not None else None,
                    "adipose_sigma": None,
                }
            items.append({"failed": "; ".join(why), "used": used})
        elif main_failed:
            items.append(
                {
                    "failed": why[0],
                    "used": "a degree-0 profile (no cupping correction): the adipose level "
                    "of the values as they are",
                }
            )
        sc_info = {**sc_info, **{k: lv_info[k] for k in ("adipose_level", "adipose_sigma")}}
    rec = {
        "method": p.scatter_method if p.scatter else None,
        "coeffs_mm": sc_info.get("coeffs_mm"),
        "radius_mm": sc_info.get("radius_mm"),
        "profile": sc_info.get("profile"),
        "adipose_level": sc_info.get("adipose_level"),
        "rounds": sc_info.get("rounds"),
        "field": sc_info.get("field"),
    }
    fb_state, fb_rec = _fallbacks(s, "scatter_correction", items)
    # the denoised volume is not read again (``vc`` may be it)
    state = {"corrected": vc, "scatter_info": sc_info, "denoised": None, **fb_state}
    return StepOutput(
        state=state,
        record={"scatter_correction": rec, **fb_rec},
        kept={"corrected": vc, "scatter_info": sc_info},
    )


def find_skin_mask(c: Context, s: State) -> StepOutput:
    """The skin mask: the band of high local std near the air."""
    p = c.params
    skin_m = skin_mask(
        s.corrected,
        s.breast,
        radius_px=p.skin_std_radius_px,
        threshold=p.skin_std_threshold,
        dilation_px=p.skin_dilation_px,
        depth_mm=s.depth_mm,
        spacing_mm=c.spacing_mm,
        slice_axis=2,
    )
    return StepOutput(state={"skin_mask": skin_m}, kept={"skin_mask": skin_m})


def classify_histogram(c: Context, s: State) -> StepOutput:
    """Iterative histogram classification: a threshold per slice, the voxels above it."""
    p, sp, org = c.params, c.spacing_mm, c.origin_mm
    vc, sc_info = s.corrected, s.scatter_info
    g_lev, g_info, items = None, None, []
    a_lev = sc_info.get("adipose_level")
    needs_g = p.threshold_rule == "adipose_fit" or p.fgt_split == "level"
    if p.glandular_method not in ("mode", "quantile"):
        raise SegmentationError(
            f"SegmentParams.glandular_method must be 'mode' or 'quantile', got "
            f"{p.glandular_method!r}"
        )
    if needs_g and p.glandular_method == "mode" and a_lev is not None:
        # the interior: out of the skin mask and deeper than its band (the skin lies there)
        region = s.breast & ~s.skin_mask
        deep = region & (s.depth_mm >= _depth_limit_mm(p))
        vals = vc[deep] if np.count_nonzero(deep) >= 1000 else vc[region]
        a_sig = sc_info.get("adipose_sigma")
        noise = float(np.median(a_sig)) if a_sig is not None else float("nan")
        if not noise > 0:
            dev = vals[vals < a_lev] - a_lev
            noise = float(np.sqrt(np.mean(dev**2))) if dev.size else 1.0
        g_lev, g_info = glandular_level(
            vals, adipose_level=a_lev, sigma=noise, quantile=p.glandular_quantile
        )
        if g_info["fallback"] is not None and g_info["quantile_level"] > a_lev:
            # (with Q <= A there is no contrast at all: the level split says so)
            items.append({"failed": g_info["fallback"], "used": g_info["method"]})
    sig = threshold_signal(
        vc,
        s.breast & ~s.skin_mask,
        slice_axis=2,
        rule=p.threshold_rule,
        k_sigma=p.threshold_k,
        moving_average=_odd(p.moving_average * c.slice_ratio),
        degree=p.poly_degree,
        keep_first=int(round(p.keep_first * c.slice_ratio)),
        adipose_level=sc_info.get("adipose_level"),
        adipose_sigma=sc_info.get("adipose_sigma"),
        fraction=p.threshold_fraction,
        glandular_quantile=p.glandular_quantile,
        unit=s.levels.unit if s.levels is not None else 1.0,
        glandular_level=g_lev,
    )
    if g_lev is not None:
        sig["glandular_level"] = g_lev
        sig["glandular_method"] = g_info
    x_mm = org[2] + sp[2] * np.arange(vc.shape[2])
    # positions of the input's slices: the signal is in chest-wall-first order
    sig["slice_position_mm"] = [float(a) for a in (x_mm[::-1] if s.flip else x_mm)]
    dense = classify_slices(vc, s.breast, np.asarray(sig["applied"]), slice_axis=2)
    fb_state, fb_rec = _fallbacks(s, "histogram_classification", items)
    return StepOutput(
        state={"signal": sig, "dense": dense, **fb_state},
        record={"threshold_signal": sig, **fb_rec},
        kept={"dense": dense},
    )


def remove_skin(c: Context, s: State) -> StepOutput:
    """Skin definition: the skin from the CT's depth profile, or the seed's texture rule.

    ``skin_method="profile"`` (default): the breast voxels shallower than the
    skin/tissue boundary fitted to the median value against the depth below the air
    (:func:`~phantomgen.subject.segment.skin.skin_from_profile`) of the CT as read --
    neither denoised nor cupping-corrected: the medians over thousands of voxels per
    bin average the noise, and the denoising and the cupping fit near the air would
    reshape the very edge being measured -- on the scale of the CT's air and adipose
    levels (:attr:`State.levels`).  A breast cut by the in-plane array border or by a
    padded circular field of view gets no skin on the cut (neither is air:
    :func:`~phantomgen.subject.segment.skin.depth_array_border_inside`).
    ``"texture"``, and the fallback when the profile fit fails (recorded under
    ``fallbacks``): the seed's rule, non-adipose voxels in the skin mask and the
    ``skin_rim_px`` rim (:func:`define_skin`).  Either way FGT is the classifier's
    non-adipose voxels outside the skin and outside the skin mask (the seed's: the
    bright band at the air is no gland).  Recorded under ``skin``: the method
    requested and used, the estimate (thickness, boundary and surface depth, edge
    sigma, levels, the profile), ``array_border_cut`` and the skin voxels.
    """
    p = c.params
    rec: dict = {"requested": p.skin_method, "method": "texture", "estimate": None}
    items: list[dict] = []
    skin = None
    if p.skin_method == "profile":
        lv = s.levels
        a_lev = lv.adipose if lv is not None else None
        # a breast cut by the array's edge or a padded field of view: no skin on the cut
        cut = depth_array_border_inside(
            s.breast, c.spacing_mm, max_mm=p.skin_profile_max_mm,
            not_air=fov_padding(s.ct, c.spacing_mm),
        )  # fmt: skip
        rec["array_border_cut"] = cut is not None
        depth = s.depth_mm if cut is None else cut
        if lv is None or a_lev is None:
            info = {"failed": "no air / adipose level for the profile's scale"}
        else:
            skin, info = skin_from_profile(
                s.ct, s.breast, depth, air=lv.air, adipose=float(a_lev),
                bin_mm=p.skin_profile_bin_mm, max_mm=p.skin_profile_max_mm,
                min_contrast=p.skin_profile_min_contrast,
            )  # fmt: skip
        rec["estimate"] = info
        if skin is None:
            items.append(
                {
                    "failed": f"skin_from_profile: {info.get('failed')}",
                    "used": "the seed's texture rule (non-adipose voxels in the local-std "
                    "skin mask, plus the rim)",
                }
            )
        else:
            rec["method"] = "profile"
    if skin is None:
        skin, fgt = define_skin(
            s.dense, s.skin_mask, s.breast, s.depth_mm, rim_mm=p.skin_rim_px * c.seed_pixel_mm
        )
    else:
        fgt = s.dense & ~skin & ~s.skin_mask
    rec["voxels"] = int(np.count_nonzero(skin))
    inside = s.breast & ~skin  # FGT stays in the breast, out of the skin
    state = {"skin": skin, "fgt": fgt, "inside": inside, "dense": None}
    fb_state, fb_rec = _fallbacks(s, "skin_definition", items)
    return StepOutput(
        state={**state, **fb_state}, record={"skin": rec, **fb_rec}, kept={"fgt_initial": fgt}
    )


def clean_islands(c: Context, s: State) -> StepOutput:
    """The seed's morphology: islands under 5 pixels removed, one-pixel gaps bridged."""
    p = c.params
    changes: dict = {"initial": int(np.count_nonzero(s.fgt))}
    fgt = remove_small_islands(s.fgt, scale_area(p.island_min_px, c.spacing_mm[:2]), slice_axis=2)
    changes["islands"] = _changed(s.fgt, fgt)
    kept = {"fgt_no_islands": fgt}
    if p.bridge:
        bridged = bridge(fgt, slice_axis=2)
        changes["bridge"] = _changed(fgt, bridged)
        fgt = bridged
    kept["fgt_islands"] = fgt
    return StepOutput(state={"fgt": fgt, "changes": changes}, kept=kept)


def connect_ellipses(c: Context, s: State) -> StepOutput:
    """Ellipsoidal connection: small elongated islands joined along their major axis."""
    p, sp = c.params, c.spacing_mm
    grown, info = s.fgt, {"candidates": 0, "joined": 0}
    if p.ellipse_connection:
        grown, info = ellipsoidal_connection(
            s.fgt,
            eccentricity=p.ellipse_eccentricity,
            max_area_px=scale_area(p.ellipse_max_area_px, sp[:2]),
            line_px=scale_length(p.ellipse_line_px, sp[:2]),
            slice_axis=2,
            return_info=True,
        )
    return _confined(s, "ellipsoidal_connection", grown, info, "fgt_ellipse")


def grow_regions(c: Context, s: State) -> StepOutput:
    """Targeted region growing: short ladders between islands filled."""
    p = c.params
    grown, info = s.fgt, {"filled": 0}
    if p.region_growing:
        grown, info = ladder_fill(
            s.fgt,
            max_ladder_px=int(round(scale_length(p.ladder_max_px, c.spacing_mm[:2]))),
            slice_axis=2,
            return_info=True,
        )
    return _confined(s, "region_growing", grown, info, "fgt_ladder")


def process_volumetric(c: Context, s: State) -> StepOutput:
    """Volumetric processing: the 2D steps again on the two other planes."""
    p = c.params
    grown, info = s.fgt, {}
    if p.volumetric:
        grown, info = volumetric_pass(
            s.fgt,
            spacing_mm=c.spacing_mm,
            slice_axis=2,
            max_area_px=p.volumetric_max_area_px,
            eccentricity=p.volumetric_eccentricity,
            line_px=p.ellipse_line_px,
            ladder_px=p.volumetric_ladder_px,
            island_px=p.island_min_px if p.volumetric_islands else 0.0,
            do_bridge=p.bridge,
            return_info=True,
        )
    out = _confined(s, "volumetric", grown, info, "fgt_volumetric")
    fgt = out.state["fgt"]
    changes = {**out.state["changes"], "final": int(np.count_nonzero(fgt))}
    return StepOutput(
        state={"fgt": fgt, "changes": changes, "inside": None},
        record={**out.record, "fgt_changes": changes},
        kept=out.kept,
    )


def classify_levels(c: Context, s: State) -> StepOutput:
    """Adipose classification and FGT differentiation: the label volume.

    The breast is adipose (2) where it is neither skin (1) nor FGT; FGT voxels take the
    class of their value (3, 4, 5: 25, 75, 100 % glandular).
    """
    p, sp, sig = c.params, c.spacing_mm, s.signal
    labels = np.zeros(s.corrected.shape, dtype=np.uint8)
    labels[s.breast] = 2
    labels[s.skin] = 1
    method, a_lev, g_lev, items = p.fgt_split, None, None, []
    if method == "level":
        a_lev, g_lev = sig.get("adipose_level"), sig.get("glandular_level")
        if a_lev is None:  # a rule other than adipose_fit: the scatter step's level
            a_lev = (s.scatter_info or {}).get("adipose_level")
        if g_lev is None and a_lev is not None:
            region = s.corrected[s.breast & ~s.skin_mask]
            if region.size:
                g_lev = float(
                    np.quantile(region[:: max(1, region.size // 4_000_000)], p.glandular_quantile)
                )
        if a_lev is None or g_lev is None or not g_lev > a_lev:
            items.append(
                {
                    "failed": f"the level split needs G > A (A = {a_lev}, G = {g_lev}): "
                    "no glandular contrast",
                    "used": "the seed's quartile split (fgt_split='quantile')",
                }
            )
            method = "quantile"
    lv, edges = fgt_levels(
        s.corrected[s.fgt],
        method=method,
        segment_levels=p.fgt_segment_levels,
        adipose_level=a_lev,
        glandular_level=g_lev,
    )
    labels[s.fgt] = lv
    counts = np.bincount(labels.reshape(-1), minlength=6)
    vox = float(np.prod(sp))
    fb_state, fb_rec = _fallbacks(s, "adipose_fgt_levels", items)
    rec = {
        **fb_rec,
        "fgt_levels": {"method": method, "edges": edges},
        "result": {
            "label_counts": {str(k): int(cnt) for k, cnt in enumerate(counts)},
            "breast_volume_ml": float(counts[1:].sum() * vox / 1e3),
            "glandular_fraction": glandular_fraction(labels),
        },
    }
    # the volumes below are not read again: the labels hold what the last steps need
    state = {
        "label_volume": LabelVolume(labels, sp, c.origin_mm),
        "corrected": None,
        "breast": None,
        "depth_mm": None,
        "skin_mask": None,
        "skin": None,
        "fgt": None,
        **fb_state,
    }
    return StepOutput(state=state, record=rec)


def build_surfaces(c: Context, s: State) -> StepOutput:
    """Surface model generation (``params.surfaces``): nested surfaces of the labels."""
    phantom, info = mesh_labels(s.label_volume, c.params) if c.params.surfaces else (None, None)
    return StepOutput(state={"phantom": phantom}, record={"surfaces": info})


def compare_truth(c: Context, s: State) -> StepOutput:
    """Comparison with the known labels, when given (ours)."""
    if c.truth is None:
        return StepOutput(record={"evaluation": None})
    if c.slice_axis != 2 or s.flip:
        raise SegmentationError(
            "--truth needs a CT in the phantom frame (--slice-axis 2, chest wall at the "
            "first slice), as phantomgen ct writes it; leave --truth out for other CTs"
        )
    labels = s.label_volume.labels
    t_grid = truth_on_grid(c.truth, labels.shape, c.spacing_mm, c.origin_mm)
    ev = evaluate(labels, t_grid)
    ev["glandular_fraction"]["true_on_truth_grid"] = glandular_fraction(c.truth.labels)
    ev["truth_resampling"] = "nearest neighbour onto the CT grid"
    return StepOutput(record={"evaluation": ev})


#: The seed's Table 1 rows (verbatim) that the steps implement.
_NOISE = "Noise reduction on raw projection images"
_SCATTER = "Scatter correction"
_MASKING = "Masking of breast volume and skin"
_HISTOGRAM = "Iterative histogram classification"
_SKIN = "Skin removal"

#: The pipeline, in order (see the module docstring for the one departure from Table 1).
STEPS: tuple[Step, ...] = (
    Step("denoise", (_NOISE,), reduce_noise),
    Step("breast_mask", (_MASKING,), find_breast),
    Step("scatter_correction", (_SCATTER,), correct_scatter),
    Step("skin_mask", (_MASKING,), find_skin_mask),
    Step("histogram_classification", (_HISTOGRAM,), classify_histogram),
    Step("skin_definition", (_SKIN,), remove_skin),
    Step("islands_bridge", (_SKIN,), clean_islands),
    Step("ellipsoidal_connection", ("Ellipsoidal connection",), connect_ellipses),
    Step("region_growing", ("Targeted region growing",), grow_regions),
    Step("volumetric", ("Volumetric processing",), process_volumetric),
    Step(
        "adipose_fgt_levels",
        ("Adipose classification", "FGT differentiation"),
        classify_levels,
    ),
    Step("surfaces", ("Surface model generation",), build_surfaces),
    Step("evaluation", (), compare_truth),
)
