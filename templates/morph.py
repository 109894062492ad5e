"""Morph templates into a breast of a requested size, shape and density.

1. The outer shape: a point of the shape space (:mod:`templates.shape`, coordinates in
   standard deviations; drawn from the seed when not given), scaled to the volume and
   chest-wall-to-nipple distance asked for.
2. The templates: the ``blend`` library templates nearest to the request (shape
   coordinates, log volume and log glandular fraction), weighted by inverse distance.
3. The warp: for each chosen template a thin-plate spline from the target surface to the
   template's corresponded surface (the same reference vertices on both), evaluated on a
   coarse grid and interpolated trilinearly; its Jacobian determinant is checked positive
   inside the breast.  Everything is sampled *backwards* (target voxel -> template point).
4. The breast is the level 0.5 of the (blended) template breast indicators; the target is
   rescaled until its voxel volume matches the request (the surface then matches it to the
   marching-cubes error, well under 1 %).
5. Density (:mod:`templates.density`): the glandular score — the template's glandular
   weights smoothed at 0.5, 2 and 6 mm, weighted 1, 0.5, 0.25, so that gland is added next
   to gland (or removed from its thinnest parts first) — is cut at the level giving a
   glandular fraction exactly; skin, subcutaneous and retromammary fat are set by depth.
   The labels are then conformed to what the surfaces will enclose (the surfaces' blur
   removes ~1-2 points of the thinnest gland) and the cut level is moved by secant steps
   until the *conformed* labels — hence the surfaces — hold the requested fraction.
6. Surfaces: :func:`phantomgen.subject.surfaces.surfaces_from_labels` (closed, manifold, nested,
   checked).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import (
    GLANDULAR_WEIGHTS,
    LabelVolume,
    SurfacePhantom,
    glandular_fraction,
    mesh_volume,
)
from phantomgen.core.version import __version__

from .density import assign_tissues, conform_to_surfaces, depth_below_skin
from .library import TemplateLibrary, load_library
from .shape import ShapeSpace, sized_shape

#: Smoothing scales of the glandular score (mm) and their weights.
SCORE_SCALES_MM = (0.5, 2.0, 6.0)
SCORE_WEIGHTS = (1.0, 0.5, 0.25)
#: Shape coordinates drawn from the seed are standard normal, truncated here.
SHAPE_DRAW_LIMIT = 2.0
#: The glandular fraction is reached to this (absolute), on the surfaces' labels.
GF_TOLERANCE = 5e-4
#: The rescaled breast's voxel volume matches the request to this (relative) in at most
#: VOLUME_ITERATIONS passes; one that ends within VOLUME_LIMIT is kept and recorded as
#: unconverged (``measured["volume_rescale"]``), farther off it is refused.
VOLUME_TOLERANCE = 2e-4
VOLUME_ITERATIONS = 6
VOLUME_LIMIT = 0.01


class MorphError(PhantomgenError):
    """A morph request cannot be met (bad parameters, a folding warp, an unreachable density)."""


def _is_real(x) -> bool:
    """A real number (numpy scalars included), not a bool or a string."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


@dataclass(frozen=True)
class MorphRequest:
    """What to morph.

    Parameters
    ----------
    volume_ml : float
        Breast volume (skin included), mL; 50-5000.
    glandular_fraction : float
        Volumetric glandular fraction, 0-0.7 (fgt25 counts 0.25, fgt75 0.75, fgt100 1).
    seed : int
        Seeds the shape coordinates when ``shape`` is None; recorded.
    shape : tuple of float or None
        Shape-space coordinates in standard deviations (leading modes; the rest 0).
        None draws them from ``seed`` (standard normal, truncated at ±2).
    nipple_distance_mm : float or None
        Chest wall to nipple, mm; None keeps the shape's own proportion.
    voxel_mm : float
        Voxel size of the morphed label volume, mm.
    blend : int
        Number of nearest templates whose glandular structure is blended.
    templates : tuple of str or None
        Restrict the choice to these template names.
    skin_mm, fat_margin_mm, chest_wall_margin_mm : float
        Skin thickness and the gland-free subcutaneous and retromammary fat, mm.
    """

    volume_ml: float
    glandular_fraction: float
    seed: int = 0
    shape: tuple[float, ...] | None = None
    nipple_distance_mm: float | None = None
    voxel_mm: float = 1.0
    blend: int = 1
    templates: tuple[str, ...] | None = None
    skin_mm: float = 1.5
    fat_margin_mm: float = 2.0
    chest_wall_margin_mm: float = 4.0

    def __post_init__(self):
        if not (_is_real(self.volume_ml) and 50.0 <= self.volume_ml <= 5000.0):
            raise MorphError(f"volume_ml (--volume) must be 50-5000 mL, got {self.volume_ml!r}")
        if not (_is_real(self.glandular_fraction) and 0.0 <= self.glandular_fraction <= 0.7):
            raise MorphError(
                f"glandular_fraction (--density) must be a fraction in [0, 0.7], got "
                f"{self.glandular_fraction!r} (give 0.25 for 25 %)"
            )
        if not (_is_real(self.voxel_mm) and 0.2 <= self.voxel_mm <= 3.0):
            raise MorphError(f"voxel_mm (--voxel) must be 0.2-3 mm, got {self.voxel_mm!r}")
        if self.nipple_distance_mm is not None and not (
            _is_real(self.nipple_distance_mm) and 20.0 <= self.nipple_distance_mm <= 300.0
        ):
            raise MorphError(
                f"nipple_distance_mm (--nipple-distance) must be 20-300 mm, got "
                f"{self.nipple_distance_mm!r}"
            )
        if not (_is_real(self.blend) and int(self.blend) == self.blend and self.blend >= 1):
            raise MorphError(f"blend (--blend) must be a whole number >= 1, got {self.blend!r}")
        for name in ("skin_mm", "fat_margin_mm", "chest_wall_margin_mm"):
            if not getattr(self, name) >= 0:
                raise MorphError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.shape is not None:
            object.__setattr__(self, "shape", tuple(float(c) for c in self.shape))
        if self.templates is not None:
            object.__setattr__(self, "templates", tuple(self.templates))

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- the warp


@dataclass(frozen=True)
class Warp:
    """A smooth map from the target to a template, tabulated on a coarse grid.

    Attributes
    ----------
    origin : (3,) float
        (x, y, z) of node (0, 0, 0), mm.
    spacing : float
        Node spacing, mm.
    values : (nx, ny, nz, 3) float
        Template point (x, y, z) of each node, mm.
    """

    origin: np.ndarray
    spacing: float
    values: np.ndarray = field(repr=False)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Template points of target points (k, 3) -> (k, 3), mm (trilinear; clamped at the box)."""
        idx = ((np.asarray(points, dtype=np.float64) - self.origin) / self.spacing).T
        return np.stack(
            [
                ndimage.map_coordinates(self.values[..., c], idx, order=1, mode="nearest")
                for c in range(3)
            ],
            axis=-1,
        )

    def jacobian(self) -> np.ndarray:
        """det of the map's gradient at the nodes (central differences), (nx, ny, nz)."""
        g = [np.gradient(self.values[..., c], self.spacing, axis=(0, 1, 2)) for c in range(3)]
        jac = np.stack([np.stack(gc, axis=-1) for gc in g], axis=-2)  # (..., 3 out, 3 in)
        return np.linalg.det(jac)

    def nodes(self) -> np.ndarray:
        n = self.values.shape[:3]
        axes = [self.origin[c] + self.spacing * np.arange(n[c]) for c in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def fit_warp(
    target_points: np.ndarray,
    template_points: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    spacing: float,
    smoothing: float = 0.0,
) -> Warp:
    """Thin-plate spline ``target_points -> template_points`` tabulated on a grid over [lo, hi].

    Parameters
    ----------
    target_points, template_points : (n, 3) float
        Corresponding points, mm.
    lo, hi : (3,) float
        Box (x, y, z) to tabulate, mm.
    spacing : float
        Grid spacing, mm.
    smoothing : float
        ``scipy.interpolate.RBFInterpolator`` smoothing (0: interpolating).
    """
    from scipy.interpolate import RBFInterpolator

    rbf = RBFInterpolator(
        np.asarray(target_points, dtype=np.float64),
        np.asarray(template_points, dtype=np.float64) - target_points,
        kernel="thin_plate_spline",
        smoothing=smoothing,
        degree=1,
    )
    n = np.maximum(np.ceil((np.asarray(hi) - lo) / spacing).astype(int) + 1, 2)
    axes = [lo[c] + spacing * np.arange(n[c]) for c in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    disp = np.concatenate(
        [rbf(chunk) for chunk in np.array_split(nodes, max(1, len(nodes) // 20000))]
    )
    values = (nodes + disp).reshape(*n, 3)
    return Warp(np.asarray(lo, dtype=np.float64), float(spacing), values)


# --------------------------------------------------------------------------- template fields


@dataclass(frozen=True)
class _Field:
    """A scalar field on a voxel grid, sampled at (x, y, z) points."""

    values: np.ndarray  # (nz, ny, nx) float32
    origin: np.ndarray  # (z, y, x) of voxel (0, 0, 0)
    spacing: np.ndarray  # (dz, dy, dx)

    def __call__(self, points_xyz: np.ndarray) -> np.ndarray:
        idx = ((points_xyz[:, ::-1] - self.origin) / self.spacing).T
        return ndimage.map_coordinates(self.values, idx, order=1, mode="nearest")


def _block_mean(a: np.ndarray, k: int) -> np.ndarray:
    pad = [(0, (-s) % k) for s in a.shape]
    a = np.pad(a, pad)
    s = a.shape
    return a.reshape(s[0] // k, k, s[1] // k, k, s[2] // k, k).mean(axis=(1, 3, 5))


def template_fields(labels: LabelVolume) -> dict[str, _Field | list[_Field]]:
    """Breast indicator and the smoothed glandular weights of a template, as samplable fields.

    Returns
    -------
    dict
        ``breast`` (indicator of labels >= 1), ``gland`` (list of the glandular weight
        smoothed at each of :data:`SCORE_SCALES_MM`; the coarse ones on a coarser grid).
    """
    lab = np.asarray(labels.labels)
    sp = np.asarray(labels.spacing_mm, dtype=np.float64)
    org = np.asarray(labels.origin_mm, dtype=np.float64)
    lut = np.zeros(256, dtype=np.float32)
    for k, w in GLANDULAR_WEIGHTS.items():
        lut[k] = w
    w = lut[lab]
    breast = _Field((lab >= 1).astype(np.float32), org, sp)
    gland = []
    for scale in SCORE_SCALES_MM:
        k = max(1, int(scale / (2.0 * sp.min())))  # keep >= 2 voxels per sigma
        if k == 1:
            g = ndimage.gaussian_filter(w, scale / sp, mode="nearest")
            gland.append(_Field(g, org, sp))
        else:
            wc = _block_mean(w, k).astype(np.float32)
            spc = sp * k
            g = ndimage.gaussian_filter(wc, scale / spc, mode="nearest")
            # A block's mean sits at the centre of its k voxels.
            gland.append(_Field(g, org + 0.5 * (k - 1) * sp, spc))
    return {"breast": breast, "gland": gland}


# --------------------------------------------------------------------------- morph


def draw_shape(seed: int, n_modes: int) -> tuple[float, ...]:
    """Standard-normal shape coordinates truncated at ±SHAPE_DRAW_LIMIT (redrawn, not clipped)."""
    rng = np.random.default_rng([seed, 7])
    out = []
    while len(out) < n_modes:
        c = rng.standard_normal()
        if abs(c) <= SHAPE_DRAW_LIMIT:
            out.append(float(c))
    return tuple(out)


def choose_templates(space: ShapeSpace, library: TemplateLibrary, coords, request: MorphRequest):
    """The ``blend`` nearest templates and their weights.

    Distance² = mean squared shape-coordinate difference + (ln volume ratio / ln 2)² +
    (ln glandular-fraction ratio / ln 2)²: a template twice the size or density counts
    as far as one standard deviation away in every shape mode.
    """
    names = request.templates or library.names
    unknown = sorted(set(names) - set(library.names))
    if unknown:
        raise MorphError(f"unknown template(s) {unknown}; the library has {list(library.names)}")
    if int(request.blend) > len(names):
        raise MorphError(
            f"blend (--blend) {request.blend} is more than the {len(names)} templates to choose "
            f"from; use at most {len(names)}"
        )
    c = np.zeros(space.n_modes)
    c[: len(coords)] = coords
    d2 = []
    for name in names:
        md = library.template(name).metadata
        ck = space.coords[space.names.index(name)]
        gf = max(request.glandular_fraction, 1e-3)
        d2.append(
            np.mean((c - ck) ** 2)
            + (math.log(request.volume_ml / md["volume_ml"]) / math.log(2)) ** 2
            + (math.log(gf / max(md["glandular_fraction"], 1e-3)) / math.log(2)) ** 2
        )
    d = np.sqrt(np.asarray(d2))
    order = np.argsort(d, kind="stable")[: int(request.blend)]
    w = 1.0 / (d[order] + 1e-6)
    return [names[i] for i in order], w / w.sum(), d[order]


def morph(
    request: MorphRequest,
    library: TemplateLibrary | None = None,
    *,
    surfaces: bool = True,
    progress=None,
) -> SurfacePhantom:
    """Morph library templates into the requested breast.

    Parameters
    ----------
    request : MorphRequest
    library : TemplateLibrary, optional
        Default: the shipped library (:func:`templates.library.load_library`).
    surfaces : bool
        Build the nested surfaces (False: label volume only, for quick studies).
    progress : callable(stage, done, total), optional

    Returns
    -------
    SurfacePhantom
        Label volume (seed classes, ``request.voxel_mm`` voxels, chest wall at x = 0), the
        nested surfaces and a provenance record: the request, shape coordinates, templates
        and weights, the warp's minimum Jacobian, and the measured volume and glandular
        fraction.

    Raises
    ------
    MorphError
        Unknown templates, a warp that folds, a glandular fraction the breast cannot hold.
    """
    from .density import DensityError

    report = progress or (lambda *a: None)
    lib = library if library is not None else load_library()
    space = lib.shape_space
    coords = request.shape if request.shape is not None else draw_shape(request.seed, space.n_modes)
    report("morph", 0, 5)
    try:
        canon = space.shape(coords)
    except ValueError as exc:
        raise MorphError(str(exc)) from exc
    target = sized_shape(
        canon, space.faces, space.landmark_idx, request.volume_ml, request.nipple_distance_mm
    )
    names, weights, dists = choose_templates(space, lib, coords, request)
    h = float(request.voxel_mm)
    lo, hi = target.min(axis=0), target.max(axis=0)
    pad = 0.08 * (hi - lo) + 3 * h
    lo_w, hi_w = np.array([-pad[0], lo[1] - pad[1], lo[2] - pad[2]]), hi + pad
    # ~20 k nodes: the spline varies over centimetres, the grid only has to follow it.
    warp_spacing = max(3.0, float(np.cbrt(np.prod(hi_w - lo_w) / 20000.0)))
    report("morph", 1, 5)
    # Regularised spline: interpolating exactly makes it fold at the nipple; this smoothing
    # (kernel ~ r² log r, so it scales with size²) costs < 0.1 mm of surface fit.
    smoothing = 0.01 * float(np.cbrt(request.volume_ml * 1e3)) ** 2
    warps, fields, jac_min = [], [], []
    for name in names:
        tpl = lib.template(name)
        warp = fit_warp(target, tpl.correspondence, lo_w, hi_w, warp_spacing, smoothing)
        fld = template_fields(tpl.labels)
        # Jacobian at the nodes inside the target breast (where the warp is used).
        nodes = warp.nodes().reshape(-1, 3)
        inside = fld["breast"](warp(nodes)) >= 0.5
        jac = warp.jacobian().reshape(-1)[inside]
        jmin = float(jac.min()) if jac.size else float("nan")
        if not jmin > 0:
            raise MorphError(
                f"the warp onto template {name} folds (min Jacobian {jmin:.3g}); choose "
                "shape coordinates closer to the library's range or another template"
            )
        warps.append(warp)
        fields.append(fld)
        jac_min.append(jmin)

    report("morph", 2, 5)
    target_ml = float(request.volume_ml)

    def indicator(q):
        ind = np.zeros(len(q), dtype=np.float32)
        for warp, fld, wk in zip(warps, fields, weights, strict=True):
            ind += np.float32(wk) * fld["breast"](warp(q))
        return ind

    f, grid_lo, (xs, ys, zs), pts, breast, got_ml, rescale = rescale_to_volume(
        indicator, lo, hi, h, target_ml
    )

    report("morph", 3, 5)
    bidx = np.flatnonzero(breast.reshape(-1))
    bpts = pts[bidx] / f
    del pts
    score = np.zeros(breast.size, dtype=np.float32)
    level = np.zeros(breast.size, dtype=np.float32)
    for warp, fld, wk in zip(warps, fields, weights, strict=True):
        q = warp(bpts)
        for g, sw in zip(fld["gland"], SCORE_WEIGHTS, strict=True):
            score[bidx] += np.float32(wk * sw) * g(q)
        level[bidx] += np.float32(wk) * fld["gland"][0](q)
    mix = np.zeros(3)
    for name, wk in zip(names, weights, strict=True):
        mix += wk * np.asarray(lib.template(name).metadata["fgt_level_fractions"])

    # The depth below the skin does not change with the fraction: once for all secant steps.
    margin = request.skin_mm + request.fat_margin_mm + 2 * h
    depth = depth_below_skin(breast, (h, h, h), margin)

    def tissues(gf):
        try:
            return assign_tissues(
                breast,
                score.reshape(breast.shape),
                level.reshape(breast.shape),
                gf,
                mix,
                (h, h, h),
                skin_mm=request.skin_mm,
                fat_margin_mm=request.fat_margin_mm,
                chest_wall_margin_mm=request.chest_wall_margin_mm,
                x0_mm=float(grid_lo[0]),
                depth=depth,
            )
        except DensityError as exc:
            raise MorphError(str(exc)) from exc

    from phantomgen.subject.surfaces import SurfaceExtractionError, default_sampling

    base = {
        "source": "templates.morph",
        "software": {"phantomgen": __version__},
        "request": request.to_dict(),
        "shape_coords": [float(c) for c in coords],
        "templates": [
            {"name": nm, "weight": float(wk), "distance": float(dk), "min_jacobian": jm}
            for nm, wk, dk, jm in zip(names, weights, dists, jac_min, strict=True)
        ],
        "library": {"folder": lib.folder.name, "templates": list(lib.names)},
        "warp_spacing_mm": warp_spacing,
        "warp_smoothing": smoothing,
        "volume_scale": f,
    }
    sigma0 = default_sampling((h, h, h))[1]
    failures = []
    for sigma in (sigma0, 1.25 * sigma0, 1.5 * sigma0):
        # Thin sheets of one level between two others (dense requests) can defeat the
        # surfaces' repair; a wider blur (same on labels and surfaces) removes them.
        raw, labels, got, dinfo, tries = _density(tissues, request.glandular_fraction, h, sigma)
        volume = LabelVolume(labels, (h, h, h), (float(zs[0]), float(ys[0]), float(xs[0])))
        measured = {
            "voxel_volume_ml": float(got_ml),
            "conformed_voxel_volume_ml": float(np.count_nonzero(labels) * h**3 / 1e3),
            "glandular_fraction": float(got),
            "glandular_fraction_before_blur": dinfo["glandular_fraction"],
            "glandular_fraction_iterations": [[float(a), float(g)] for a, g in tries],
            "fgt_voxels": [int(np.count_nonzero(labels == k)) for k in (3, 4, 5)],
            "level_fractions": [float(m) for m in mix],
            "target_surface_volume_ml": float(mesh_volume(target * f, space.faces) / 1e3),
            "surface_sigma_vox": float(sigma),
            "volume_rescale": rescale,
        }
        provenance = {**base, "measured": measured}
        if not surfaces:
            report("morph", 5, 5)
            return SurfacePhantom((), volume, provenance)
        report("morph", 4, 5)
        from phantomgen.subject.surfaces import surfaces_from_labels

        # No simplification of the skin: checking a simplified skin against the 1 mm
        # interior costs minutes (large triangles next to many small ones).  Surfaces come
        # from the unconformed labels: their blurred level sets *are* the conformed labels,
        # so surfaces and stored labels agree (blurring twice would thin the gland).
        try:
            surf, sinfo = surfaces_from_labels(
                LabelVolume(raw, (h, h, h), volume.origin_mm),
                smoothing_sigma_vox=sigma,
                simplify_tolerance_vox=None,
                return_info=True,
            )
        except SurfaceExtractionError as exc:
            failures.append(f"sigma {sigma:.2f} voxel: {exc}"[:300])
            continue
        measured["volume_ml"] = sinfo["outer_volume_mm3"] / 1e3
        measured["faces"] = sinfo["faces"]
        measured["surface_attempts"] = failures
        report("morph", 5, 5)
        return SurfacePhantom(tuple(surf), volume, provenance)
    raise MorphError(
        "the morphed labels could not be given valid nested surfaces: "
        + " | ".join(failures)
        + "; try another seed, shape or template, or a finer voxel"
    )


def rescale_to_volume(indicator, lo, hi, h: float, target_ml: float):
    """Scale the target about the chest wall until the breast's voxel volume is ``target_ml``.

    The grid (spacing ``h``, chest wall at x = 0, covering the target box ``[lo, hi]``
    scaled by ``f``) is sampled backwards: a voxel at ``p`` is breast where
    ``indicator(p / f) >= 0.5``; ``f`` is corrected by the cube root of the volume ratio,
    at most :data:`VOLUME_ITERATIONS` times, until within :data:`VOLUME_TOLERANCE`.

    Parameters
    ----------
    indicator : callable((k, 3) target points, mm) -> (k,) float
    lo, hi : (3,) float
        The unscaled target's box (x, y, z), mm.
    h : float
        Voxel size, mm.
    target_ml : float

    Returns
    -------
    f, grid_lo, (xs, ys, zs), pts, breast, got_ml, rescale
        ``rescale``: passes, the relative volume error reached, the tolerance, converged.
        An unconverged result within :data:`VOLUME_LIMIT` is returned (and recorded by
        :func:`morph` as ``measured["volume_rescale"]``).

    Raises
    ------
    MorphError
        The volume is still off by more than :data:`VOLUME_LIMIT`.
    """
    f = 1.0
    passes, rel = 0, float("inf")
    while passes < VOLUME_ITERATIONS:  # rescale until the volume matches
        passes += 1
        grid_lo = np.array([0.5 * h, f * lo[1] - 3 * h, f * lo[2] - 3 * h])
        grid_hi = f * np.asarray(hi) + 3 * h
        n = np.ceil((grid_hi - grid_lo) / h).astype(int) + 1
        xs, ys, zs = (grid_lo[c] + h * np.arange(n[c]) for c in range(3))
        pts = np.stack(np.meshgrid(zs, ys, xs, indexing="ij")[::-1], axis=-1).reshape(-1, 3)
        breast = (np.asarray(indicator(pts / f)) >= 0.5).reshape(n[2], n[1], n[0])
        got_ml = np.count_nonzero(breast) * h**3 / 1e3
        rel = got_ml / target_ml - 1.0
        if abs(rel) < VOLUME_TOLERANCE or got_ml == 0:
            break
        f *= (target_ml / got_ml) ** (1.0 / 3.0)
    rescale = {
        "passes": passes,
        "relative_volume_error": float(rel),
        "tolerance": VOLUME_TOLERANCE,
        "converged": bool(abs(rel) < VOLUME_TOLERANCE),
    }
    if not abs(rel) <= VOLUME_LIMIT:
        raise MorphError(
            f"the morphed breast could not be rescaled to volume_ml {target_ml:g} mL: after "
            f"{passes} passes its voxel volume is off by {rel:+.2%} (tolerance "
            f"{VOLUME_TOLERANCE:.2%}, limit {VOLUME_LIMIT:.0%}); try a finer --voxel, another "
            "seed or template"
        )
    return f, grid_lo, (xs, ys, zs), pts, breast, got_ml, rescale


def _density(tissues, target_gf: float, h: float, sigma: float):
    """Labels whose surfaces (blur ``sigma`` voxels) hold ``target_gf``: secant steps.

    Returns (raw labels, conformed labels, reached fraction, assign info, tries).
    """
    target_gf = float(target_gf)
    asked, tries = target_gf, []
    for _ in range(8):
        raw, dinfo = tissues(min(asked, 0.999))
        labels = conform_to_surfaces(raw, (h, h, h), sigma)
        got = glandular_fraction(labels)
        tries.append((asked, got))
        if abs(got - target_gf) < GF_TOLERANCE or target_gf == 0.0:
            return raw, labels, got, dinfo, tries
        if len(tries) == 1 or tries[-1][1] == tries[-2][1]:
            asked = asked + (target_gf - got)
        else:
            (a0, g0), (a1, g1) = tries[-2], tries[-1]
            asked = a1 + (target_gf - g1) * (a1 - a0) / (g1 - g0)
        asked = max(asked, 0.0)
    raise MorphError(
        f"the glandular fraction {target_gf:.3f} was not reached on the surfaces "
        f"(best {got:.4f}); try another template or a finer voxel"
    )
