"""Finite-element breast compression: the adapter between a phantom and ``fem``.

The breast's outer surface is tetrahedralized (:mod:`phantomgen.compress.tetmesh`), every tet gets
neo-Hookean moduli mixed from the tissues inside it (:mod:`.tissue_mechanics`), and
``fem`` presses it between two rigid, frictionless plates that close symmetrically about the
breast's mid-plane (the same frame as the simple model, so the two models are compared on the
same geometry).  The chest wall (x = 0) either *slides* — held along x, free in its plane, the
default: a breast-CT chest-wall face is taller than any compressed thickness, and a clamped face
would put held nodes inside the plates — or is *fixed* (clamped; only possible when the face fits
between the plates).  The displacement is carried onto every fine surface: sampled by barycentric
interpolation in the undeformed tets (:mod:`.carry`) on a 1 mm grid and applied as a
cubic B-spline, so that nested surfaces 0.04 mm apart do not cross at the kinks of the
piecewise-linear field (:func:`smooth_displacement`); each surface is refined where that field
bends over a triangle (:mod:`.refine`), and the few crossings left (near-pinches) get
local affine patches (:func:`untangle`).

This is the only module of ``phantomgen`` that imports ``fem``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import fem
from phantomgen.compress.carry import carry_points
from phantomgen.compress.refine import refine_to_map
from phantomgen.compress.simple import (  # MIN_RATIO: re-exported, shared by both models
    MIN_RATIO,
    MLO_ANGLE_RANGE_DEG,
    CompressionError,
    check_compression_thickness,
    paddle_frame,
    volume_changes,
)
from phantomgen.compress.tetmesh import (
    METHODS,
    TetMeshError,
    TetResult,
    mesh_quality,
    tetrahedralize,
)
from phantomgen.compress.tissue_mechanics import (
    BASE_TISSUES,
    MechanicsError,
    base_fractions,
    load_mechanics,
    material_fractions_from_labels,
    material_fractions_from_surfaces,
    material_ids,
    mixed_moduli,
    without_inclusions,
)
from phantomgen.core.mesh import (
    boundary_faces,
    deformation_gradients,
    displacement_gradients,
    signed_tet_volumes,
)
from phantomgen.core.phantom import CompressionState, Surface, SurfacePhantom
from phantomgen.core.version import __version__

G_MS2 = 9.81
# MIN_RATIO (from .simple, 0.25), the smallest compressed/uncompressed ratio accepted: beyond
# 4:1 the lateral stretch exceeds 2 and linear tets of breast size invert long before the
# plates meet (:func:`phantomgen.compress.simple.check_compression_thickness`).
#: Largest plate force accepted, N: clinical compression forces are ~50-200 N (UK screening
#: mean ~100 N); 300 N is well past any clinical setting.
MAX_FORCE_N = 300.0
#: Accepted ``target_tets``.  The solver holds ~16 KiB per tet at its peak (measured:
#: 110-160 MiB at 10 k tets, 670-710 MiB at 50 k, 1.3-1.6 GiB at 100 k; benchmarks/results/
#: fem*.json) and takes ~5 min for 100 k on two cores, so 500 k tets need ~8 GiB and far
#: longer; below 1 000 tets a breast is a handful of elements across.
TARGET_TETS_RANGE = (1_000, 500_000)
FE_BYTES_PER_TET = 16 * 1024
#: Smallest ``surface_edge_mm``: the phantoms' surfaces have ~1 mm edges (marching cubes at
#: ~1 mm), so a finer boundary cannot follow them closer and only multiplies the tets.
MIN_SURFACE_EDGE_MM = 1.0
#: Largest: the interior tets are ~4-6 mm, and a boundary of 10 mm edges already cuts the
#: skin's curvature at the nipple; beyond it the mesher works for minutes on a meaningless mesh.
MAX_SURFACE_EDGE_MM = 10.0
#: Linear solvers of ``fem`` (:func:`fem.linear.make_linear_solver`).
LINEAR_SOLVERS = ("auto", "direct", "pardiso", "scipy", "cg")
# B-spline knot spacing of the carried displacement (mm): the kinks of the piecewise-linear FE
# field are smoothed over ~±2 mm, well below the tet size (~4–6 mm) and the plate contact scale.
CARRY_GRID_MM = 1.0
# Largest gap (mm) between a carried flat triangle and the field's image of it: well under the
# 0.04 mm between a nested surface and the parent it shares a boundary with.
CARRY_TOL_MM = 0.01

#: Band along the chest wall (mm) over which the wall condition u_x = 0 is blended onto the
#: breast's own wall ring (:func:`extend_displacement`); valid while the pull is below half of
#: it (:data:`FEOptions.max_wall_pull_mm` defaults to that).
WALL_BAND_MM = 10.0
# Clinical reference values printed beside the results (DESIGN.md "Reference numbers").
CLINICAL = {
    "mean_force_N": 100.0,
    "force_source": "UK screening mean compression force ~100 N",
    "pressure_quintiles_kpa": [7.7, 9.3, 10.8, 13.0],
    "pressure_source": "Dutch screening contact-pressure quintiles (de Groot et al.)",
    "caveat": (
        "the model's plates meet the breast only; clinically part of the force goes into the "
        "chest wall and axilla under the paddle edge, and clinical contact areas include tissue "
        "pulled from the chest, so model forces and pressures are lower bounds"
    ),
}


class FECheckError(CompressionError):
    """An FE compression whose carried surfaces fail a check of :func:`carrying_checks`."""


@dataclass(frozen=True)
class FEOptions:
    """Set-up of one FE compression.

    Attributes
    ----------
    thickness_mm, force_n : float or None
        Exactly one: the target plate separation (mm; :func:`compress_fe` refuses one below
        25 % of the breast's thickness or below 20 mm,
        :func:`phantomgen.compress.simple.check_compression_thickness`) or the target plate
        force (N, at most :data:`MAX_FORCE_N` = 300).
    view : {"cc", "mlo"}
    mlo_angle_deg : float
        Paddle angle about the nipple axis for MLO, in (0, 90]°.
    chest_wall : {"sliding", "fixed"}
        Sliding: u_x = 0 on the x = 0 face, free in its plane (one node also held along the
        transverse axis to remove the rigid sliding mode).  Fixed: the face is clamped.
    gravity : bool
        Prone-to-upright pre-load, applied with the compression: the body force
        ρ (g_upright − g_prone) with g_prone = +x (the pendant breast of the CT) and
        g_upright = −z.
    mesher : {"tetgen", "ftetwild"}
    target_tets : int
        Approximate element count (:func:`phantomgen.compress.tetmesh.tetrahedralize`),
        :data:`TARGET_TETS_RANGE` (1 000-500 000: ~16 KiB per tet in the solver).
    surface_edge_mm : float or None
        Edge of the coarsened outer surface, mm, at least 1 (default: the interior edge); a
        finer boundary follows the fine surface more closely at the price of more tets.
    material_source : {"surfaces", "labels"}
        Tissue fractions per tet from the nested surfaces (winding numbers) or the label volume.
    mechanics : str or None
        A mechanics TOML overriding ``phantomgen/compress/data/mechanics.toml``.
    steps : int
        Initial load steps of the Newton solver (adaptive afterwards), >= 1.
    max_steps : int
        Most load-step attempts (accepted + cut back) before the solve gives up, >= steps.
    tol : float
        Force tolerance of the Newton solver (relative).
    linear : str
        Linear solver of ``fem`` ("auto" picks PARDISO when installed).
    force_tol : float
        Relative tolerance on the plate force in force mode.
    carry_grid_mm : float
        Knot spacing of the smoothed displacement that carries the fine surfaces, mm
        (:func:`carry_surfaces`).
    max_push_mm, max_squeezed_fraction, max_smoothing_mm, max_chest_wall_drift_mm : float
        Limits of :func:`carrying_checks`; a compression past any of them raises
        :class:`FECheckError`.  Defaults: a push of at most 3 mm (about twice the 1.45 mm
        breast-CT skin of Huang et al. 2008: deeper, the squeeze moves tissue under the skin
        band, not just the skin); at most 30 % of the carried vertices squeezed; the smoothed
        carrying field within 1 mm of the FE field at every vertex; chest-wall vertices within
        2.5 mm of the wall plane (the sliding wall holds u_x = 0 in the FE solution exactly).
    max_wall_pull_mm : float
        Largest pull of the breast's wall ring back onto the wall (:func:`wall_pull`); the
        blend over :data:`WALL_BAND_MM` stays one-to-one below half the band (the default).

    Every field is checked on construction; a bad one raises :class:`CompressionError`
    naming the field and its CLI option.
    """

    thickness_mm: float | None = None
    force_n: float | None = None
    view: str = "cc"
    mlo_angle_deg: float = 45.0
    chest_wall: str = "sliding"
    gravity: bool = False
    mesher: str = "tetgen"
    target_tets: int = 20000
    surface_edge_mm: float | None = None
    material_source: str = "surfaces"
    mechanics: str | None = None
    steps: int = 10
    max_steps: int = 200
    tol: float = 1e-8
    linear: str = "auto"
    force_tol: float = 0.01
    carry_grid_mm: float = CARRY_GRID_MM
    max_push_mm: float = 3.0
    max_squeezed_fraction: float = 0.30
    max_smoothing_mm: float = 1.0
    max_chest_wall_drift_mm: float = 2.5
    max_wall_pull_mm: float = 0.5 * WALL_BAND_MM

    def __post_init__(self):
        for name in (
            "max_push_mm",
            "max_squeezed_fraction",
            "max_smoothing_mm",
            "max_chest_wall_drift_mm",
            "max_wall_pull_mm",
        ):
            v = getattr(self, name)
            if not (_is_number(v) and np.isfinite(v) and v > 0):
                raise CompressionError(f"{name} must be a positive number, got {v!r}")
        if (self.thickness_mm is None) == (self.force_n is None):
            raise CompressionError(
                "give exactly one of a target thickness (--thickness, mm) or force (--force, N)"
            )
        for name, flag, unit in (
            ("thickness_mm", "--thickness", "mm"),
            ("force_n", "--force", "N"),
        ):
            v = getattr(self, name)
            if v is not None and not (_is_number(v) and np.isfinite(v) and v > 0):
                raise CompressionError(
                    f"{name} ({flag}) must be a positive number of {unit}, got {v!r}"
                )
        if self.force_n is not None and self.force_n > MAX_FORCE_N:
            raise CompressionError(
                f"force_n (--force) {self.force_n:g} N is above the {MAX_FORCE_N:g} N the FE "
                "model accepts (clinical compression forces are ~50-200 N, mean ~100 N)"
            )
        if str(self.view).lower() not in ("cc", "mlo"):
            raise CompressionError(f"view (--view) must be 'cc' or 'mlo', got {self.view!r}")
        lo, hi = MLO_ANGLE_RANGE_DEG
        a = self.mlo_angle_deg
        if str(self.view).lower() == "mlo" and not (_is_number(a) and lo < a <= hi):
            raise CompressionError(
                f"mlo_angle_deg (--mlo-angle) {a!r}° is not an MLO paddle angle: it "
                f"must be above {lo:g}° and at most {hi:g}° about the nipple axis (0° is the CC "
                "view, 90° the ML view; clinically 40-60°, default 45°)"
            )
        if self.chest_wall not in ("sliding", "fixed"):
            raise CompressionError(
                f"chest_wall (--chest-wall) must be 'sliding' or 'fixed', got {self.chest_wall!r}"
            )
        if not isinstance(self.gravity, bool | np.bool_):
            raise CompressionError(f"gravity must be True or False, got {self.gravity!r}")
        if self.mesher not in METHODS:
            raise CompressionError(
                f"mesher (--mesher) must be one of {', '.join(METHODS)}, got {self.mesher!r}"
            )
        lo, hi = TARGET_TETS_RANGE
        n = self.target_tets
        if not (_is_int(n) and lo <= n <= hi):
            big = _is_number(n) and np.isfinite(n) and n > hi
            need = f" (about {n * FE_BYTES_PER_TET / 2**30:.3g} GiB in the solver)" if big else ""
            raise CompressionError(
                f"target_tets (--target-tets) must be a whole number of tets in {lo}-{hi}, got "
                f"{n!r}{need}: the solver holds ~{FE_BYTES_PER_TET // 1024} KiB per tet "
                f"(1.3-1.6 GiB at 100 k) and a breast needs at least {lo} tets"
            )
        e = self.surface_edge_mm
        if e is not None and not (
            _is_number(e) and np.isfinite(e) and MIN_SURFACE_EDGE_MM <= e <= MAX_SURFACE_EDGE_MM
        ):
            raise CompressionError(
                f"surface_edge_mm (--surface-edge) must be {MIN_SURFACE_EDGE_MM:g}-"
                f"{MAX_SURFACE_EDGE_MM:g} mm (the phantom's surfaces have ~1 mm edges, the "
                f"interior tets ~4-6 mm) or left out, got {e!r}"
            )
        if self.material_source not in ("surfaces", "labels"):
            raise CompressionError(
                f"material_source (--material-source) must be 'surfaces' or 'labels', got "
                f"{self.material_source!r}"
            )
        if self.mechanics is not None and not Path(self.mechanics).is_file():
            raise CompressionError(
                f"mechanics (--materials) {str(self.mechanics)!r} is not a file; give a "
                "mechanics TOML (see phantomgen/compress/data/mechanics.toml) or leave it out"
            )
        if not (_is_int(self.steps) and self.steps >= 1):
            raise CompressionError(
                f"steps (--steps) must be a whole number of load steps >= 1, got {self.steps!r}"
                " (10 is the default; more, smaller steps help a solve that does not converge)"
            )
        if not (_is_int(self.max_steps) and self.max_steps >= self.steps):
            raise CompressionError(
                f"max_steps must be a whole number >= steps ({self.steps}), got "
                f"{self.max_steps!r}: the solve needs at least its initial steps"
            )
        if not (_is_number(self.tol) and 0 < self.tol < 1):
            raise CompressionError(
                f"tol must be a relative force tolerance in (0, 1), got {self.tol!r} (default 1e-8)"
            )
        if not (_is_number(self.force_tol) and 0 < self.force_tol <= 0.5):
            raise CompressionError(
                f"force_tol must be a relative tolerance in (0, 0.5], got {self.force_tol!r} "
                "(default 0.01)"
            )
        if self.linear not in LINEAR_SOLVERS:
            raise CompressionError(
                f"linear must be one of {', '.join(LINEAR_SOLVERS)}, got {self.linear!r}"
            )
        if not (_is_number(self.carry_grid_mm) and 0.1 <= self.carry_grid_mm <= 5.0):
            raise CompressionError(
                f"carry_grid_mm must be between 0.1 and 5 mm, got {self.carry_grid_mm!r}"
            )


def _readonly_copy(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.flags.writeable = False
    return a


def _is_number(x) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)


def _is_int(x) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


@dataclass(frozen=True)
class FECompressionResult:
    """Everything one FE compression produced.

    Attributes
    ----------
    phantom : SurfacePhantom
        Every surface moved by the FE displacement.
    record : dict
        Contents of ``compression.json``.
    mesh : fem.TetMesh
        The tet mesh (reference configuration; ``material`` is the mixed-material id).
    result : fem.Result
        The converged FE solution.
    tissue_fractions : (m, 3) float
        Adipose, glandular and skin volume fraction per tet.
    """

    phantom: SurfacePhantom
    record: dict
    mesh: object
    result: object
    tissue_fractions: np.ndarray


def _frame_vectors(view: str, angle: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fr = paddle_frame(view, angle)
    return np.asarray(fr.axis), np.asarray(fr.nipple), np.asarray(fr.transverse)


def check_thickness(outer_vertices: np.ndarray, thickness_mm: float, axis: np.ndarray) -> float:
    """The breast's extent (mm) along ``axis``; raises for a thickness the models do not
    support (:func:`phantomgen.compress.simple.check_compression_thickness`)."""
    za = np.asarray(outer_vertices) @ axis
    height = float(za.max() - za.min())
    check_compression_thickness(thickness_mm, height)
    return height


def chest_wall_nodes(nodes: np.ndarray, tol_mm: float) -> np.ndarray:
    """Indices of the nodes on the chest-wall plane x = 0 (within ``tol_mm``).

    A fixed tolerance rejects meshes whose mesher left a wall node a little behind the plane
    (TetGen: 0.18 mm on the default synthetic breast at 20 k tets); :func:`compress_fe` uses
    :func:`snap_chest_wall`, which snaps such nodes onto the plane."""
    x = nodes[:, 0]
    if x.min() < -tol_mm or x.min() > tol_mm:
        raise CompressionError(
            f"the breast mesh has no chest-wall face at x = 0 (its smallest x is {x.min():.2f} "
            "mm): phantoms must have their chest wall in the plane x = 0"
        )
    ids = np.flatnonzero(x <= tol_mm)
    if len(ids) < 3:
        raise CompressionError("the chest-wall face x = 0 has fewer than 3 mesh nodes")
    return ids


#: Chest-wall snap (:func:`snap_chest_wall`): a boundary node within this fraction of the mean
#: edge of its boundary triangles from x = 0 may be moved onto the wall (mesher noise: the
#: surface coarsening before TetGen leaves nodes up to ~0.2 mm, ~3 % of a 7 mm edge, off it).
WALL_SNAP_FRACTION = 0.25
#: Nodes within this fraction of their local edge of x = 0 are on the wall as they are (the
#: former fixed tolerance was 2 % of the median edge).
WALL_ON_FRACTION = 0.02
#: Largest angle (deg) between a wall triangle's outward normal and -x.
WALL_FACE_MAX_ANGLE_DEG = 20.0


def snap_chest_wall(nodes: np.ndarray, tets: np.ndarray, fraction: float = WALL_SNAP_FRACTION):
    """Find the chest-wall face x = 0 of a tet mesh and snap its nodes onto the plane.

    A boundary node within ``fraction`` x its local edge (the mean edge length of the
    boundary triangles touching it) of x = 0 is a wall node when it lies behind the plane
    (x < 0: nothing of the breast can), when it is on it already (within
    :data:`WALL_ON_FRACTION` of its edge), or when every boundary triangle touching it faces
    the wall (outward normal within :data:`WALL_FACE_MAX_ANGLE_DEG` of -x: a node inside
    the wall face; the skin leaving the wall at its ring is not pulled onto it).  Wall nodes
    get x = 0 exactly; the wall face is the boundary triangles facing the wall with three
    wall nodes.

    Parameters
    ----------
    nodes : (n, 3) float, mm
    tets : (m, 4) int, positively oriented
    fraction : float
        Snap tolerance as a fraction of the local boundary edge.

    Returns
    -------
    snapped : (n, 3) float
        A copy of ``nodes`` with the wall nodes on x = 0.
    wall : (k,) int64
        The wall nodes (sorted).
    info : dict
        ``wall_nodes``, ``wall_faces``, ``wall_area_mm2``, ``snapped_nodes`` (moved by more
        than 1e-9 mm), ``max_snap_mm``, ``fraction``.

    Raises
    ------
    CompressionError
        When there is no wall face (no boundary triangle within the tolerance of x = 0, e.g.
        a phantom shifted off the plane by a few mm), when nodes lie behind the wall by more
        than the tolerance, or when snapping would invert a tet.
    """
    x = np.asarray(nodes, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    bf = boundary_faces(t)
    tri = x[bf]
    mean_edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).mean(axis=1)
    count = np.bincount(bf.ravel(), minlength=len(x))
    local = np.bincount(bf.ravel(), np.repeat(mean_edge, 3), len(x)) / np.maximum(count, 1)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(nrm, axis=1)
    facing = nrm[:, 0] <= -np.cos(np.radians(WALL_FACE_MAX_ANGLE_DEG)) * area2
    # nodes all of whose boundary triangles face the wall
    not_facing = np.bincount(bf.ravel(), np.repeat(~facing, 3).astype(float), len(x))
    inside_face = (count > 0) & (not_facing == 0)
    px = x[:, 0]
    near = (count > 0) & (np.abs(px) <= fraction * local)
    wall_node = near & ((px < 0) | (px <= WALL_ON_FRACTION * local) | inside_face)
    on = wall_node[bf].all(axis=1) & facing
    xmin = float(px.min())
    if not on.any():
        raise CompressionError(
            "the breast mesh has no chest-wall face at x = 0: no boundary triangle facing -x "
            f"lies within {fraction:g} x its edge of the plane (the mesh's smallest x is "
            f"{xmin:.2f} mm); phantoms must have their chest wall in the plane x = 0"
        )
    wall = np.flatnonzero(wall_node)
    snapped = x.copy()
    snapped[wall, 0] = 0.0
    behind = snapped[:, 0] < -fraction * float(mean_edge.mean())
    if behind.any():
        raise CompressionError(
            f"{int(behind.sum())} mesh nodes lie behind the chest wall x = 0 (down to "
            f"{float(snapped[:, 0].min()):.2f} mm), beyond the snap tolerance: phantoms must "
            "have their chest wall in the plane x = 0"
        )
    if len(wall) < 3:
        raise CompressionError("the chest-wall face x = 0 has fewer than 3 mesh nodes")
    if (signed_tet_volumes(snapped, t) <= 0).any():
        raise CompressionError(
            "snapping the chest-wall nodes onto x = 0 would invert tets: the mesh's wall face "
            "is too far off the plane"
        )
    moved = np.abs(x[wall, 0])
    return (
        snapped,
        wall,
        {
            "wall_nodes": int(len(wall)),
            "wall_faces": int(on.sum()),
            "wall_area_mm2": float(0.5 * area2[on].sum()),
            "snapped_nodes": int((moved > 1e-9).sum()),
            "max_snap_mm": float(moved.max()),
            "fraction": float(fraction),
        },
    )


def element_materials(phantom: SurfacePhantom, tet: TetResult, options: FEOptions):
    """Per-tet tissue fractions and the ``fem`` material table.

    Returns
    -------
    ids : (m,) int64
    materials : dict of int to fem.NeoHookean
    base : (m, 4) float
        Adipose, glandular, skin, mass fraction per tet (BASE_TISSUES order).
    mech : Mechanics
    """
    mech = load_mechanics(options.mechanics)
    if options.material_source == "labels":
        if phantom.label_volume is None:
            raise CompressionError(
                "material_source='labels' needs a phantom with a label volume; this one has "
                "none (use material_source='surfaces')"
            )
        frac, names = material_fractions_from_labels(
            phantom.label_volume, tet.nodes, tet.tets, mech.samples
        )
    else:
        frac, names = material_fractions_from_surfaces(
            without_inclusions(phantom, mech.inclusions), tet.nodes, tet.tets, mech.samples
        )
    base = base_fractions(frac, names, mech)
    mod = mixed_moduli(base, mech)
    ids, table = material_ids(mod)
    materials = {
        int(k): fem.NeoHookean(mu, kappa, form=mech.form, density_kg_m3=rho)
        for k, (mu, kappa, rho) in enumerate(table)
    }
    return ids, materials, base, mech


def _problem(mesh, materials, options, axis, transverse, travel_each, za, chest=None):
    """The boundary-value problem: chest wall, plates closing by ``travel_each`` each.

    ``chest``: the chest-wall nodes (:func:`snap_chest_wall`); by default the nodes within
    2 % of the median edge of x = 0 (:func:`chest_wall_nodes`)."""
    h = float(np.median(mesh.edge_length))
    if chest is None:
        chest = chest_wall_nodes(mesh.nodes, 0.02 * h)
    planes = [
        fem.RigidPlane(axis * za[0], axis, travel=axis * travel_each, name="support"),
        fem.RigidPlane(axis * za[1], -axis, travel=-axis * travel_each, name="paddle"),
    ]
    kw = {}
    if options.chest_wall == "fixed":
        kw["fixed"] = chest
    else:
        # the wall's mid-line (the nodes within half an edge of the face's centre along the
        # transverse axis) also holds its transverse position: frictionless plates and a
        # sliding wall leave the transverse translation and the rotation about the nipple
        # axis free, and by symmetry the mid-line barely moves sideways anyway
        bt = mesh.nodes[chest] @ transverse
        mid = chest[np.abs(bt - 0.5 * (bt.min() + bt.max())) <= 0.5 * h]
        if len(mid) < 2:
            mid = chest[np.argsort(np.abs(bt - 0.5 * (bt.min() + bt.max())))[:2]]
        kw["rollers"] = [(chest, (1.0, 0.0, 0.0)), (mid, tuple(transverse))]
    if options.gravity:
        kw["gravity"] = (-G_MS2, 0.0, -G_MS2)
    try:
        return fem.Problem(mesh, materials, planes=planes, **kw), chest
    except fem.FEMError as exc:
        raise CompressionError(
            f"FE set-up: {exc}"
            + (
                " (with chest_wall='fixed' the whole chest-wall face must fit between the "
                "plates; use the default chest_wall='sliding')"
                if options.chest_wall == "fixed"
                else ""
            )
        ) from exc


def _solve(problem, options, progress, checkpoint, stop=None):
    try:
        return fem.solve(
            problem,
            steps=options.steps,
            max_steps=options.max_steps,
            tol=options.tol,
            linear=options.linear,
            progress=progress,
            checkpoint=checkpoint,
            stop=stop,
        )
    except fem.FEMError as exc:
        if getattr(exc, "state_path", None) is None:  # refused before any load step
            raise CompressionError(f"the FE solver refused its settings: {exc}") from exc
        raise CompressionError(
            f"the FE compression did not converge: {exc}. Try more initial steps "
            "(--steps), a coarser or better mesh (--target-tets, --mesher ftetwild) or a "
            "smaller compression"
        ) from exc


def _curve(history, height) -> dict:
    """Force–thickness points of the converged steps (paddle force, plate separation)."""
    ok = [h for h in history if h.get("status") == "converged"]
    th = [height - sum(h["plane_offsets"]) for h in ok]
    return {
        "thickness_mm": [float(t) for t in th],
        "paddle_force_N": [float(h["plane_forces"][1]) for h in ok],
        "support_force_N": [float(h["plane_forces"][0]) for h in ok],
    }


def principal_stretches(nodes: np.ndarray, tets: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(m, 3) principal stretches (ascending) of every tet's deformation gradient."""
    F = deformation_gradients(nodes, tets, u)
    return np.sqrt(np.clip(np.linalg.eigvalsh(np.einsum("mki,mkj->mij", F, F)), 0, None))


def _penetration_field(uv: np.ndarray, pen: np.ndarray, cell_mm: float, reach_mm: float):
    """Smooth in-plane field δ(u, v) >= the penetration of nearby points (mm).

    Per ``cell_mm`` cell the largest penetration, spread by a maximum filter over
    ``reach_mm`` and smoothed by a Gaussian of a third of that, then bilinear interpolation.
    """
    from scipy import ndimage

    lo = uv.min(axis=0) - 2 * reach_mm
    ij = np.floor((uv - lo) / cell_mm).astype(np.int64)
    shape = tuple(ij.max(axis=0) + int(np.ceil(2 * reach_mm / cell_mm)) + 2)
    grid = np.zeros(shape)
    np.maximum.at(grid, (ij[:, 0], ij[:, 1]), pen)
    size = 2 * int(np.ceil(reach_mm / cell_mm)) + 1
    grid = ndimage.maximum_filter(grid, size=size)
    grid = ndimage.gaussian_filter(grid, sigma=reach_mm / (3 * cell_mm))

    def field(q: np.ndarray) -> np.ndarray:
        c = ((q - lo) / cell_mm - 0.5).T
        return ndimage.map_coordinates(grid, c, order=1, mode="nearest")

    return field


def squeeze_to_plates(pts, planes_final, thickness_mm: float, band_mm: float = 3.0):
    """Bring points beyond a rigid plate back between the plates, monotonically.

    The fine outer surface pokes out of the coarsened tet mesh (by up to a few mm where a
    coarse chord cuts the chest-wall rim), so after carrying some of it lies beyond a plate.
    Along each plate's normal, in every column, the signed distance g (inwards) in
    [−δ, b] is mapped linearly onto [0, b], where δ(u, v) is a smooth in-plane field at
    least the local penetration and b = max(``band_mm``, 4 δ) (at most a quarter of the
    thickness); beyond b nothing moves.  The map is continuous and monotone along the
    normal, so surfaces keep their order and nesting — a projection onto the plate would
    make the skin and the tissue under it coincide — and tissue is moved only where it
    actually pokes out.

    Returns
    -------
    points : (p, 3) float mm
    info : dict
        Points moved, largest penetration per plate (mm).
    """
    pts = np.array(pts, float)
    info = {"points_moved": 0, "max_penetration_mm": []}
    for point, normal in planes_final:
        normal = np.asarray(normal, float)
        g = (pts - point) @ normal
        pen = np.maximum(-g, 0.0)
        info["max_penetration_mm"].append(float(pen.max()))
        if not (pen > 0).any():
            continue
        e1 = np.cross(normal, [1.0, 0.0, 0.0])
        if np.linalg.norm(e1) < 1e-6:
            e1 = np.cross(normal, [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        uv = np.stack([pts @ e1, pts @ e2], axis=1)
        out = pen > 0
        field = _penetration_field(uv[out], pen[out], cell_mm=0.5, reach_mm=2.0)
        near = g < 0.25 * thickness_mm
        delta = np.zeros(len(pts))
        delta[near] = np.maximum(field(uv[near]), pen[near])
        b = np.minimum(np.maximum(band_mm, 4.0 * delta), 0.25 * thickness_mm)
        sel = near & (delta > 0) & (g < b)
        g_new = b[sel] * (g[sel] + delta[sel]) / (b[sel] + delta[sel])
        pts[sel] += (g_new - g[sel])[:, None] * normal
        info["points_moved"] += int(sel.sum())
    return pts, info


def nodal_gradients(nodes: np.ndarray, tets: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(n, 3, 3) displacement gradient ∂u_i/∂X_j per node: the volume-weighted mean of its tets'.

    Continuous across tets where the piecewise-constant tet gradient jumps, and exact for an
    affine field (every tet has the same gradient).
    """
    grad = displacement_gradients(nodes, tets, u)
    vol = np.abs(signed_tet_volumes(nodes, tets))
    acc = np.zeros((len(nodes), 9))
    wsum = np.zeros(len(nodes))
    for k in range(4):  # the four corners of every tet at once
        np.add.at(acc, tets[:, k], vol[:, None] * grad.reshape(-1, 9))
        np.add.at(wsum, tets[:, k], vol)
    return (acc / np.maximum(wsum, np.finfo(float).tiny)[:, None]).reshape(-1, 3, 3)


def extend_displacement(nodes, tets, u, points, location=None, wall_band_mm: float = 0.0):
    """The FE displacement at points inside the mesh, continued smoothly outside it.

    Inside the undeformed mesh: barycentric interpolation of ``u`` in the containing tet (the
    FE field itself).  Outside: first order from the closest point p on the mesh boundary,
    ``u(p) + G(p) (x − p)``, with G the nodal-mean gradient (:func:`nodal_gradients`)
    interpolated on the boundary face.  Both p and G(p) vary continuously, so the extension
    does not tear where the nearest tet changes (the affine map of the nearest tet does), and
    an affine field is reproduced exactly inside and out.

    With ``wall_band_mm`` > 0 the chest-wall condition of the FE model, u_x = 0 on the plane
    x = 0 (both chest-wall conditions hold it), is applied to the breast's own wall, not only
    to the mesh's: the coarse mesh cuts the crease between the wall and the side of the breast,
    so the fine surface's wall ring beyond it lies outside the mesh or in tets with no wall
    node, and the field alone carried it 3–4.5 mm off the wall at the lateral rim of the
    default breast.  Points within the band get ``u_x − φ(x) c(y, z)``, with ``c`` the field's
    u_x at the point's projection onto the wall (zero wherever the mesh's wall face is) and
    ``φ = 1 − x / band`` clipped to [0, 1]: continuous, unchanged where the mesh holds the
    wall, and monotone along x while ``|c| < band / 2``, so nested surfaces cannot cross
    (:func:`wall_pull` measures ``c``).

    Returns
    -------
    u_points : (p, 3) float64 mm
    location : phantomgen.compress.carry.PointLocation
    """
    import trimesh

    moved, loc = carry_points(nodes, tets, u, points, location=location)
    disp = moved - points
    out = np.flatnonzero(~np.asarray(loc.inside))
    if out.size:
        faces = boundary_faces(tets)
        surf = trimesh.Trimesh(nodes, faces, process=False)
        closest, _, tri = trimesh.proximity.closest_point(surf, points[out])
        bary = trimesh.triangles.points_to_barycentric(nodes[faces[tri]], closest)
        grad = nodal_gradients(nodes, tets, u)
        g = np.einsum("pk,pkij->pij", bary, grad[faces[tri]])
        disp[out] = np.einsum("pk,pkd->pd", bary, u[faces[tri]]) + np.einsum(
            "pij,pj->pi", g, points[out] - closest
        )
    if wall_band_mm > 0:
        near = np.flatnonzero(points[:, 0] < wall_band_mm)
        if near.size:
            phi = np.clip(1.0 - points[near, 0] / wall_band_mm, 0.0, 1.0)
            disp[near, 0] -= phi * wall_pull(nodes, tets, u, points[near])
    return disp, loc


def wall_pull(nodes, tets, u, points) -> np.ndarray:
    """(p,) the FE field's u_x at the points' projections onto the chest wall x = 0, mm.

    Zero where the mesh's wall face is (its nodes hold u_x = 0); elsewhere, at the rim the
    coarse mesh cuts, how far the field alone would carry the breast's wall off the wall
    (:func:`extend_displacement` subtracts it).
    """
    q = np.array(points, dtype=np.float64)
    q[:, 0] = 0.0
    return extend_displacement(nodes, tets, u, q)[0][:, 0]


@dataclass(frozen=True)
class SmoothDisplacement:
    """A cubic B-spline displacement field on a regular grid (callable: points → (p, 3) mm).

    Attributes
    ----------
    origin : (3,) float mm
        Position of coefficient (0, 0, 0).
    grid_mm : float
        Knot spacing, mm.
    coefficients : (nx, ny, nz, 3) float mm
        B-spline coefficients: samples of the displacement at the knots near the points the
        field was built for, 0 elsewhere.
    filled : (nx, ny, nz) bool
        Which coefficients are samples; a point whose spline uses another is refused.
    """

    origin: np.ndarray
    grid_mm: float
    coefficients: np.ndarray
    filled: np.ndarray

    def __call__(self, points: np.ndarray) -> np.ndarray:
        from scipy import ndimage

        coords = ((np.asarray(points, float) - self.origin) / self.grid_mm).T
        missing = ndimage.map_coordinates(
            (~self.filled).astype(float), coords, order=3, prefilter=False
        )
        if (missing > 1e-12).any():
            raise ValueError(
                f"{int((missing > 1e-12).sum())} points lie outside the band the displacement "
                "field was sampled on; build it for points that include them"
            )
        return np.stack(
            [
                ndimage.map_coordinates(self.coefficients[..., k], coords, order=3, prefilter=False)
                for k in range(3)  # the three displacement components
            ],
            axis=1,
        )


def triangle_samples(vertices: np.ndarray, faces: np.ndarray, spacing_mm: float) -> np.ndarray:
    """(s, 3) points on every triangle no farther than ``spacing_mm`` apart (a barycentric
    lattice of order ⌈longest edge / spacing⌉ per triangle; vertices included)."""
    v = np.asarray(vertices, float)
    tri = v[np.asarray(faces, np.int64)]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    order = np.maximum(np.ceil(longest / spacing_mm).astype(np.int64), 1)
    out = [v]
    for k in np.unique(order[order > 1]):  # one lattice per distinct order (a handful)
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = i + j <= k
        bary = np.stack([i[keep], j[keep], k - i[keep] - j[keep]], axis=1) / k
        out.append(np.einsum("sk,tkd->tsd", bary, tri[order == k]).reshape(-1, 3))
    return np.concatenate(out)


def smooth_displacement(
    nodes, tets, u, points, grid_mm: float = CARRY_GRID_MM, cover=None, wall_band_mm: float = 0.0
):
    """The FE displacement as a C² field around the given points.

    The FE field is piecewise linear: its gradient jumps across every tet face.  A fine
    triangle spanning such a kink is straightened when only its vertices move, by about
    (gradient jump) × (edge) / 4 — a few hundredths of a millimetre, as much as the
    0.04 mm by which the surface builder separates a nested surface from the parent it
    shares a boundary with, so those sheets crossed.  Here the displacement is sampled
    (:func:`extend_displacement`) on a regular grid of ``grid_mm`` spacing around the points
    and used as the coefficients of a cubic B-spline (no prefilter): a C² field that spreads
    each kink over about ±2 cells and reproduces an affine displacement exactly.

    Parameters
    ----------
    nodes : (n, 3) float mm
    tets : (m, 4) int
    u : (n, 3) float mm
        Nodal displacement.
    points : (p, 3) float mm
        Undeformed points the field is for (all surfaces stacked); it also holds at points
        between them (edge midpoints), and refuses points outside its band.
    grid_mm : float
        B-spline knot spacing, mm.
    cover : (q, 3) float mm, optional
        More points where the field must hold (e.g. :func:`triangle_samples` of the surfaces,
        so that it holds on every triangle, not only at the vertices).
    wall_band_mm : float
        Keep the chest-wall condition in the continuation (:func:`extend_displacement`).

    Returns
    -------
    field : SmoothDisplacement
    info : dict
        Grid samples, points outside the mesh and their largest distance to it (mm), and the
        largest and RMS difference between the smoothed and the FE displacement at the
        points (mm).
    """
    from scipy import ndimage

    points = np.asarray(points, float)
    seeds = points if cover is None else np.concatenate([points, np.asarray(cover, float)])
    lo = seeds.min(axis=0) - 4 * grid_mm
    cell = np.floor((seeds - lo) / grid_mm).astype(np.int64)
    shape = tuple(cell.max(axis=0) + 5)
    # the cubic spline at a point uses coefficients cell−1 … cell+2 along each axis; a point
    # within one cell of a seed (any point of a triangle, with ``cover``) may sit in the next
    # cell: three layers around the seeds' cells
    filled = np.zeros(shape, bool)
    filled[cell[:, 0], cell[:, 1], cell[:, 2]] = True
    filled = ndimage.binary_dilation(filled, np.ones((3, 3, 3), bool), iterations=3)
    knots = np.argwhere(filled)
    samples, _ = extend_displacement(
        nodes, tets, u, lo + knots * grid_mm, wall_band_mm=wall_band_mm
    )
    coef = np.zeros(shape + (3,))
    coef[tuple(knots.T)] = samples
    field = SmoothDisplacement(lo, float(grid_mm), coef, filled)
    fe_disp, loc = extend_displacement(nodes, tets, u, points, wall_band_mm=wall_band_mm)
    dev = np.linalg.norm(field(points) - fe_disp, axis=1) if len(points) else np.zeros(1)
    info = {
        "points": int(len(points)),
        "grid_mm": float(grid_mm),
        "grid_samples": int(len(knots)),
        "outside_mesh": int(loc.n_outside),
        "max_outside_distance_mm": float(loc.distance_mm.max()) if len(points) else 0.0,
        "smoothing_max_mm": float(dev.max()),
        "smoothing_rms_mm": float(np.sqrt(np.mean(dev**2))),
    }
    return field, info


def carry_surfaces(nodes, tets, u, points, grid_mm: float = CARRY_GRID_MM):
    """Move points by the smoothed FE displacement (:func:`smooth_displacement`).

    Returns
    -------
    moved : (p, 3) float64 mm
    info : dict
        As :func:`smooth_displacement`.
    """
    field, info = smooth_displacement(nodes, tets, u, points, grid_mm)
    return np.asarray(points, float) + field(points), info


def _smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _crossing_points(vertices, faces, references, parents) -> np.ndarray:
    """(k, 3) reference centroids of the faces that cross their own surface or its parent."""
    from phantomgen.core.meshcheck import self_intersecting_pairs, surfaces_intersect

    out = []
    for i, (v, f, ref) in enumerate(zip(vertices, faces, references, strict=True)):
        bad = [self_intersecting_pairs(v, f).ravel()]
        p = parents[i]
        if p is not None:
            cross = surfaces_intersect(v, f, vertices[p], faces[p])
            bad.append(cross[:, 0])
            out.append(references[p][faces[p][np.unique(cross[:, 1])]].mean(axis=1))
        out.append(ref[f[np.unique(np.concatenate(bad))]].mean(axis=1))
    return np.concatenate(out)


def untangle(
    vertices,
    faces,
    references,
    parents,
    core_mm: float = 1.0,
    taper_mm: float = 3.0,
    max_rounds: int = 6,
    constrain=None,
):
    """Make carried surfaces that cross themselves or their parent valid again.

    Two sheets a few thousandths of a millimetre apart (a near-pinch of a marching-cubes
    surface, a child hugging its parent) can cross after carrying although the smoothed field
    keeps them apart: only the vertices follow it exactly.  An *affine* map cannot make
    disjoint surfaces cross, so around every cluster of crossing faces the carried positions
    of every surface are replaced by the least-squares affine map of that neighbourhood
    (reference → carried): fully within ``core_mm`` of a crossing (reference frame), blended
    back with a smoothstep to the carried positions at ``taper_mm``.  Rounds repeat with the
    radii grown 1.5× where crossings are left.

    Parameters
    ----------
    vertices, references : sequence of (n_i, 3) float mm
        Carried and undeformed vertices of each surface.
    faces : sequence of (m_i, 3) int
    parents : sequence of int or None
        Index of each surface's parent in the same sequences.
    core_mm, taper_mm : float
        Radii of the affine core and of the blend.
    max_rounds : int
    constrain : callable, optional
        ``constrain((p, 3) all vertices) -> (p, 3)``, applied after each round's patches and
        before the check (the squeeze back between the plates).

    Returns
    -------
    vertices : list of (n_i, 3) float64 mm
    report : dict
        Rounds, clusters patched, vertices moved, largest change (mm), crossing faces left
        (0 on success).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = [np.array(x, float) for x in vertices]
    refs = [np.asarray(r, float) for r in references]
    sizes = np.cumsum([0] + [len(r) for r in refs])
    ref_all = np.concatenate(refs)
    rounds, clusters = 0, 0
    bad = _crossing_points(v, faces, refs, parents)
    while len(bad) and rounds < max_rounds:
        grow = 1.5**rounds
        core, taper = core_mm * grow, taper_mm * grow
        rounds += 1
        pairs = cKDTree(bad).query_pairs(2.0 * core, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), (len(bad),) * 2)
        n_lab, label = connected_components(graph, directed=False)
        dist, nearest = cKDTree(bad).query(ref_all, distance_upper_bound=taper)
        near = np.flatnonzero(np.isfinite(dist))
        v_all = np.concatenate(v)
        group = label[nearest[near]]
        order = np.argsort(group, kind="stable")
        starts = np.searchsorted(group[order], np.arange(n_lab + 1))
        for c in range(n_lab):  # one affine fit per cluster (a handful)
            idx = near[order[starts[c] : starts[c + 1]]]
            if len(idx) < 4:
                continue
            x = np.c_[ref_all[idx], np.ones(len(idx))]
            coef, *_ = np.linalg.lstsq(x, v_all[idx], rcond=None)
            w = _smoothstep((taper - dist[idx]) / (taper - core))
            v_all[idx] += w[:, None] * (x @ coef - v_all[idx])
            clusters += 1
        if constrain is not None:
            v_all = constrain(v_all)
        v = [v_all[sizes[i] : sizes[i + 1]] for i in range(len(refs))]
        bad = _crossing_points(v, faces, refs, parents)
    change = np.linalg.norm(np.concatenate(v) - np.concatenate(vertices), axis=1)
    return v, {
        "rounds": rounds,
        "clusters_patched": clusters,
        "vertices_moved": int((change > 0).sum()),
        "max_change_mm": float(change.max()) if len(change) else 0.0,
        "crossing_faces_left": int(len(bad)),
    }


def carrying_checks(
    references: list[np.ndarray],
    carried: list[np.ndarray],
    squeezed: list[np.ndarray],
    final: list[np.ndarray],
    axis: np.ndarray,
    target_mm: float,
    carry_info: dict,
    options: FEOptions,
    wall_pull_mm: float = 0.0,
) -> dict:
    """Figures that say how far the carried surfaces are from the FE solution, with limits.

    The FE mesh meets the plates exactly, but the fine surfaces are carried by a smoothed
    field and the coarse mesh does not follow them to the rim, so they poke beyond a plate
    and are squeezed back (:func:`squeeze_to_plates`).  A thickness measured after the
    squeeze is the target by construction; these figures are measured before it or
    against the FE field, and can fail.

    Parameters
    ----------
    references : list of (n_i, 3) float
        Reference (uncompressed, refined) vertices per surface, mm.
    carried : list of (n_i, 3) float
        The same vertices carried by the smoothed field, before the squeeze, mm.
    squeezed : list of (n_i, 3) float
        After the squeeze, mm.
    final : list of (n_i, 3) float
        The vertices written out (squeezed and patched), mm.
    axis : (3,) float
        Unit paddle normal.
    target_mm : float
        Plate separation, mm.
    carry_info : dict
        The record of :func:`smooth_displacement`.
    options : FEOptions
        The limits.
    wall_pull_mm : float
        Largest |:func:`wall_pull`| over the vertices on the wall, mm.

    Returns
    -------
    dict
        ``thickness_before_squeeze_mm``, ``thickness_excess_before_squeeze_mm``,
        ``squeezed_vertices`` (moved by the squeeze by more than ``CARRY_TOL_MM``; a vertex
        that only touches a plate is not counted), ``squeezed_fraction``, ``max_push_mm``,
        ``smoothing_max_mm``, ``smoothing_rms_mm``, ``chest_wall_drift_mm`` (largest |x| of the
        vertices that start on the wall plane x = 0, after everything), ``wall_pull_mm``, the
        ``limits`` and the list of ``failed`` checks.
    """
    za = carried[0] @ axis
    before = float(za.max() - za.min())
    n_total = int(sum(len(r) for r in references))
    ref = np.concatenate(references)
    fin = np.concatenate(final)
    on_wall = np.abs(ref[:, 0]) <= 0.05
    drift = float(np.abs(fin[on_wall, 0]).max()) if on_wall.any() else 0.0
    push = np.linalg.norm(np.concatenate(squeezed) - np.concatenate(carried), axis=1)
    n_pushed = int((push > CARRY_TOL_MM).sum())
    checks = {
        "thickness_before_squeeze_mm": before,
        "thickness_excess_before_squeeze_mm": before - float(target_mm),
        "squeezed_vertices": n_pushed,
        "squeezed_fraction": n_pushed / max(n_total, 1),
        "max_push_mm": float(push.max()) if len(push) else 0.0,
        "smoothing_max_mm": float(carry_info.get("smoothing_max_mm", 0.0)),
        "smoothing_rms_mm": float(carry_info.get("smoothing_rms_mm", 0.0)),
        "chest_wall_vertices": int(on_wall.sum()),
        "chest_wall_drift_mm": drift,
        "wall_pull_mm": float(wall_pull_mm),
    }
    limits = {
        "max_push_mm": options.max_push_mm,
        "squeezed_fraction": options.max_squeezed_fraction,
        "smoothing_max_mm": options.max_smoothing_mm,
        "chest_wall_drift_mm": options.max_chest_wall_drift_mm,
        "wall_pull_mm": options.max_wall_pull_mm,
        # both plates pushing their most: the excess is the sum of the two pushes
        "thickness_excess_before_squeeze_mm": 2.0 * options.max_push_mm,
    }
    checks["limits"] = limits
    checks["failed"] = [k for k, lim in limits.items() if checks[k] > lim]
    return checks


def _raise_failed_checks(checks: dict) -> None:
    if not checks["failed"]:
        return
    what = "; ".join(
        f"{k} = {checks[k]:.4g} (limit {checks['limits'][k]:.4g})" for k in checks["failed"]
    )
    raise FECheckError(
        f"the carried surfaces are too far from the FE solution: {what}. A finer boundary "
        "of the tet mesh follows the fine surfaces more closely (--surface-edge 3, or more "
        "--target-tets); the limits are FEOptions.max_* (docs/compression.md, 'Checks that "
        "can fail')"
    )


def compress_fe(
    phantom: SurfacePhantom,
    options: FEOptions,
    progress=None,
    checkpoint: str | Path | None = None,
) -> FECompressionResult:
    """Compress a phantom between rigid paddles with the tissue-specific FE model.

    Parameters
    ----------
    phantom : SurfacePhantom
        Uncompressed phantom (not modified); chest wall on x = 0.
    options : FEOptions
    progress : callable(stage: str, info: dict), optional
        Called at each stage and after each FE load step.
    checkpoint : path, optional
        Where the last converged FE state is saved if the solve fails.

    Returns
    -------
    FECompressionResult
        Its record ends with ``timings``: every time measurement (``mesh_s``,
        ``materials_s``, ``solve_s``, ``carry_s``, ``untangle_s``, ``total_s`` =
        ``wall_time_s``, the mesher's ``tetmesh_*_s`` and ``newton_steps_s`` per load step);
        the rest of the record holds none.

    Raises
    ------
    CompressionError
        A thickness the models do not support or the breast cannot reach, a mesh or set-up
        problem, an unconverged solve (the message names the saved state); any other
        ``fem.FEMError`` (fem imports nothing of ours, so its error is a RuntimeError) is
        turned into one too.
    """
    if not isinstance(options, FEOptions):
        raise CompressionError(
            f"options must be a phantomgen.compress.fe.FEOptions, got {type(options).__name__}"
        )
    try:
        return _compress_fe(phantom, options, progress, checkpoint)
    except fem.FEMError as exc:  # any solver error not named on the way: one named error
        raise CompressionError(
            f"the FE model could not run: {exc} (fem.FEMError; check the phantom's outer "
            "surface and the FE options)"
        ) from exc


def _compress_fe(phantom, options, progress, checkpoint) -> FECompressionResult:
    """:func:`compress_fe` without the final conversion of solver errors."""
    report = progress or (lambda stage, info: None)
    times: dict[str, float] = {}
    t_all = time.perf_counter()
    axis, nipple, transverse = _frame_vectors(options.view, options.mlo_angle_deg)
    outer = phantom.outer
    height_fine = float(np.ptp(outer.vertices @ axis))
    if options.thickness_mm is not None:
        check_thickness(outer.vertices, options.thickness_mm, axis)

    t0 = time.perf_counter()
    report("mesh", {})
    try:
        tet = tetrahedralize(
            outer.vertices,
            outer.faces,
            method=options.mesher,
            target_tets=options.target_tets,
            surface_edge_mm=options.surface_edge_mm,
        )
    except TetMeshError as exc:
        raise CompressionError(f"cannot mesh the outer surface {outer.name!r}: {exc}") from exc
    # the mesher leaves wall nodes a little off x = 0: they are snapped onto it
    snapped, chest, wall_snap = snap_chest_wall(tet.nodes, tet.tets)
    if wall_snap["snapped_nodes"]:
        tet = replace(tet, nodes=_readonly_copy(snapped), quality=mesh_quality(snapped, tet.tets))
    times["mesh_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("materials", {})
    try:
        ids, materials, base, mech = element_materials(phantom, tet, options)
    except MechanicsError as exc:
        raise CompressionError(str(exc)) from exc
    mesh = fem.TetMesh(tet.nodes, tet.tets, ids)
    times["materials_s"] = time.perf_counter() - t0

    za_nodes = mesh.nodes @ axis
    za = (float(za_nodes.min()), float(za_nodes.max()))
    height = za[1] - za[0]  # of the tet mesh (the plates start touching it)

    t0 = time.perf_counter()

    def step_report(entry):
        report("solve", entry)

    solves = []
    if options.thickness_mm is not None:
        target_t = float(options.thickness_mm)
        problem, chest = _problem(
            mesh, materials, options, axis, transverse, 0.5 * (height - target_t), za, chest
        )
        res = _solve(problem, options, step_report, checkpoint)
        solves.append({"target_thickness_mm": target_t, "load_reached": res.load})
    else:
        res, target_t, chest = _force_control(
            mesh,
            materials,
            options,
            axis,
            transverse,
            za,
            height,
            step_report,
            checkpoint,
            solves,
            chest,
        )
    times["solve_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("carry", {})
    u = np.asarray(res.displacement)
    pts = np.concatenate([s.vertices for s in phantom.surfaces])
    cover = np.concatenate(
        [triangle_samples(s.vertices, s.faces, options.carry_grid_mm) for s in phantom.surfaces]
    )
    field, carry_info = smooth_displacement(
        mesh.nodes, mesh.tets, u, pts, options.carry_grid_mm, cover, wall_band_mm=WALL_BAND_MM
    )
    # each surface is refined where the field bends over a triangle, so that its flat image
    # stays within CARRY_TOL_MM of the field's: the first vertices are the original ones
    refined = [
        refine_to_map(s.vertices, s.faces, lambda p: p + field(p), CARRY_TOL_MM)
        for s in phantom.surfaces
    ]
    carry_info["refined"] = {s.name: r[3] for s, r in zip(phantom.surfaces, refined, strict=True)}
    references = [r[0] for r in refined]
    faces = [r[1] for r in refined]
    mid = 0.5 * (za[0] + za[1])
    planes_final = [
        (axis * (mid - 0.5 * target_t), axis),
        (axis * (mid + 0.5 * target_t), -axis),
    ]
    moved, squeeze = squeeze_to_plates(
        np.concatenate([r[2] for r in refined]), planes_final, target_t
    )
    splits = np.cumsum([len(r) for r in references])[:-1]
    moved_by_surface = np.split(moved, splits)
    times["carry_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report("untangle", {})
    names = [s.name for s in phantom.surfaces]
    parents = [names.index(s.parent) if s.parent in names else None for s in phantom.surfaces]
    # each round's patches move a few vertices a little: the monotone squeeze keeps them
    # between the plates (it moves nothing when nothing pokes out)
    untangled, repairs = untangle(
        moved_by_surface,
        faces,
        references,
        parents,
        constrain=lambda v: squeeze_to_plates(v, planes_final, target_t)[0],
    )
    if repairs["crossing_faces_left"]:
        bad = repairs["crossing_faces_left"]
        raise CompressionError(
            f"{bad} faces of the carried surfaces still cross their own surface or its parent "
            f"after {repairs['rounds']} rounds of local affine patches; use a finer tet mesh "
            "(--target-tets) so the displacement varies less per tet"
        )
    surfaces = tuple(
        Surface(s.name, v, f, s.material, s.parent)
        for s, v, f in zip(phantom.surfaces, untangled, faces, strict=True)
    )
    times["untangle_s"] = time.perf_counter() - t0
    ref_all = np.concatenate(references)
    on_wall = ref_all[np.abs(ref_all[:, 0]) <= 0.05]
    pull = wall_pull(mesh.nodes, mesh.tets, u, on_wall) if len(on_wall) else np.zeros(1)
    checks = carrying_checks(
        references,
        [r[2] for r in refined],
        moved_by_surface,
        list(untangled),
        axis,
        target_t,
        carry_info,
        options,
        wall_pull_mm=float(np.abs(pull).max()),
    )

    record = _record(
        FEOutcome(
            phantom=phantom,
            surfaces=surfaces,
            mesh=mesh,
            result=res,
            tet=tet,
            tissue_fractions=base,
            mechanics=mech,
            options=options,
            frame=(axis, nipple, transverse),
            plate_separation_mm=target_t,
            mesh_height_mm=height,
            surface_height_mm=height_fine,
            mesh_extent_mm=za,
            chest_nodes=chest,
            carry_info=carry_info,
            squeeze=squeeze,
            repairs=repairs,
            solves=solves,
            wall_snap=wall_snap,
        )
    )
    times["total_s"] = time.perf_counter() - t_all
    record["checks"] = checks
    # every time measurement in one block, last: the rest is the same for the same inputs
    record["timings"] = {
        **times,
        "wall_time_s": times["total_s"],
        **{f"tetmesh_{k}": v for k, v in tet.timings.items()},
        "newton_steps_s": [h.get("time_s") for h in res.history],
    }
    provenance = dict(phantom.provenance)
    provenance["compression"] = {
        "model": "fe",
        "view": options.view.lower(),
        "target_thickness_mm": options.thickness_mm,
        "target_force_N": options.force_n,
    }
    _raise_failed_checks(checks)
    state = CompressionState(
        model="fe",
        view=options.view,
        axis=tuple(axis),
        support_mm=0.5 * (za[0] + za[1]) - 0.5 * target_t,
        thickness_mm=target_t,
        angle_deg=options.mlo_angle_deg if options.view.lower() == "mlo" else 0.0,
        force_n=max(record["plate_force_N"], 0.0),
        contact_area_mm2=record["contact_area_mm2"]["paddle"],
    )
    return FECompressionResult(
        SurfacePhantom(surfaces, None, provenance, state), record, mesh, res, base
    )


def _force_control(
    mesh, materials, options, axis, transverse, za, height, report, checkpoint, solves, chest=None
):
    """Plate separation at which the paddle force reaches ``options.force_n``.

    One solve closes the plates towards the smallest accepted thickness and stops at the first
    load step past the force; the thickness is then interpolated on the force–thickness curve
    and solved for exactly, with secant corrections until the force is within ``force_tol``.
    """
    target_f = float(options.force_n)
    t_min = MIN_RATIO * height
    problem, chest = _problem(
        mesh, materials, options, axis, transverse, 0.5 * (height - t_min), za, chest
    )
    res = _solve(
        problem, options, report, checkpoint, stop=lambda e: e["plane_forces"][1] >= target_f
    )
    curve = _curve(res.history, height)
    solves.append({"bracket": True, "load_reached": res.load, "curve": curve})
    f_end = curve["paddle_force_N"][-1] if curve["paddle_force_N"] else 0.0
    if f_end < target_f:
        raise CompressionError(
            f"a plate force of {target_f:.1f} N is not reached before the breast is compressed "
            f"to {MIN_RATIO:.0%} of its thickness ({t_min:.1f} mm, force {f_end:.1f} N); "
            "choose a smaller force or stiffer tissues"
        )
    th = np.array([height] + curve["thickness_mm"])
    fo = np.array([0.0] + curve["paddle_force_N"])
    order = np.argsort(fo)
    t_guess = float(np.interp(target_f, fo[order], th[order]))
    pts = [(th[-1], fo[-1])]
    for _ in range(4):
        problem, chest = _problem(
            mesh, materials, options, axis, transverse, 0.5 * (height - t_guess), za, chest
        )
        res = _solve(problem, options, report, checkpoint)
        f = float(res.plane_forces[1] @ -axis)
        solves.append({"target_thickness_mm": t_guess, "paddle_force_N": f})
        if abs(f - target_f) <= options.force_tol * target_f:
            break
        # secant on the two closest points of the force–thickness relation
        (t1, f1) = min(pts, key=lambda p: abs(p[1] - target_f))
        t_new = t_guess + (target_f - f) * (t1 - t_guess) / (f1 - f) if f1 != f else t_guess
        pts.append((t_guess, f))
        t_guess = float(np.clip(t_new, t_min, height * 0.999))
    else:
        raise CompressionError(
            f"force control did not reach {target_f:.1f} N within {options.force_tol:.0%} "
            f"(last {f:.1f} N at {t_guess:.2f} mm)"
        )
    return res, t_guess, chest


@dataclass(frozen=True)
class FEOutcome:
    """Everything one FE compression produced, for its record (:func:`_record`).

    Attributes
    ----------
    phantom : SurfacePhantom
        The uncompressed input.
    surfaces : tuple of Surface
        The carried (compressed) surfaces.
    mesh : fem.TetMesh
    result : fem.Result
    tet : TetResult
        The tetrahedralization (mesher, quality, parameters).
    tissue_fractions : (m, 3) float
        Per-tet fractions of the base tissues.
    mechanics : MechanicsTable
    options : FEOptions
    frame : tuple of three (3,) float
        Paddle normal, nipple axis, transverse axis.
    plate_separation_mm, mesh_height_mm, surface_height_mm : float
        Final plate separation; uncompressed extent of the mesh and of the fine outer
        surface along the paddle normal.
    mesh_extent_mm : (float, float)
        Lowest and highest node of the mesh along the normal, before compression.
    chest_nodes : (k,) int
        Nodes on the chest wall.
    carry_info, squeeze, repairs : dict
        Records of the carrying, the plate squeeze and the affine patches.
    solves : list of dict
        The FE solves run (one, or the force-control bracket and secant steps).
    """

    phantom: SurfacePhantom
    surfaces: tuple
    mesh: object
    result: object
    tet: object
    tissue_fractions: np.ndarray
    mechanics: object
    options: FEOptions
    frame: tuple
    plate_separation_mm: float
    mesh_height_mm: float
    surface_height_mm: float
    mesh_extent_mm: tuple
    chest_nodes: np.ndarray
    carry_info: dict
    squeeze: dict
    repairs: dict
    solves: list
    wall_snap: dict | None = None


#: Quantiles of the nodal contact pressure in the record (area weighted): the quintile bounds
#: of the clinical reference (:data:`CLINICAL`) and the robust peak.
PRESSURE_QUINTILES = (0.2, 0.4, 0.6, 0.8)
ROBUST_PEAK_QUANTILE = 0.99


def _weighted_quantiles(values: np.ndarray, weights: np.ndarray, qs) -> list[float]:
    """Quantiles of ``values`` under ``weights`` (each value holds the middle of its weight)."""
    order = np.argsort(values)
    v, w = values[order], weights[order]
    cw = (np.cumsum(w) - 0.5 * w) / w.sum()
    return [float(np.interp(q, cw, v)) for q in qs]


def nodal_contact_pressures(x, faces, reactions, contact, normal):
    """Contact pressure (kPa) and tributary area (mm²) of each node in contact with a plate.

    Each boundary triangle (deformed positions ``x``) gives a third of its area, projected on
    the plate, to each of its nodes; a node in contact gets the whole of it, from every
    boundary triangle it belongs to (not only the triangles with all three nodes in contact:
    dividing a rim node's force by those alone overstates the rim's pressure).  The
    projection (|n_face · n_plate|) counts faces on the plate fully and a wall that leaves it
    steeply (a box's side) not at all.  The pressure is the plate reaction's normal component
    / the tributary area.

    Parameters
    ----------
    x : (n, 3) float, mm
    faces : (f, 3) int
        Boundary triangles.
    reactions : (n, 3) float, N
        Support reactions (``fem.Result.reactions``).
    contact : (n,) bool
        The plate's contact set (``fem.Result.contact_nodes[i]``).
    normal : (3,) float
        The plate's normal, into the body.

    Returns
    -------
    pressure_kpa, area_mm2 : (k,) float
        Per node in contact (the order of ``np.flatnonzero(contact)``); nodes of zero
        tributary area are left out.
    """
    x = np.asarray(x, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    nrm = np.asarray(normal, dtype=np.float64)
    nrm = nrm / np.linalg.norm(nrm)
    c = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    a = 0.5 * np.abs(c @ nrm)
    trib = np.bincount(f.ravel(), np.repeat(a / 3.0, 3), len(x))
    ids = np.flatnonzero(np.asarray(contact, bool))
    area = trib[ids]
    force = np.asarray(reactions, dtype=np.float64)[ids] @ nrm  # N, compressive > 0
    keep = area > 0
    return 1000.0 * force[keep] / area[keep], area[keep]


def contact_pressure_summary(pressure_kpa: np.ndarray, area_mm2: np.ndarray) -> dict:
    """Area-weighted quintiles, robust peak (99th percentile) and max of nodal pressures."""
    p, a = np.asarray(pressure_kpa, float), np.asarray(area_mm2, float)
    if p.size == 0 or a.sum() <= 0:
        return {
            "quintiles_kpa": [0.0] * len(PRESSURE_QUINTILES),
            "robust_peak_kpa": 0.0,
            "max_kpa": 0.0,
            "nodes": 0,
            "tributary_area_mm2": 0.0,
        }
    q = _weighted_quantiles(p, a, (*PRESSURE_QUINTILES, ROBUST_PEAK_QUANTILE))
    return {
        "quintiles_kpa": q[:-1],
        "robust_peak_kpa": q[-1],
        "max_kpa": float(p.max()),
        "nodes": int(p.size),
        "tributary_area_mm2": float(a.sum()),
    }


def contact_pressures(mesh, res, normals) -> list[dict]:
    """:func:`contact_pressure_summary` per plate of an FE result (one dict per plane).

    The nodal forces are ``fem.Result.contact_forces`` (the reactions with the recovered
    pressure: free of the contact-edge spike of the raw pressure's checkerboard at ν ≥
    0.499, see docs/fem.md), or the reactions for a result without them.
    """
    reactions = getattr(res, "reactions", None)
    contact = getattr(res, "contact_nodes", None)
    normal_forces = getattr(res, "contact_forces", None)
    out = []
    for i, nrm in enumerate(normals):
        if reactions is None or contact is None:
            out.append(contact_pressure_summary(np.zeros(0), np.zeros(0)))
            continue
        x = np.asarray(mesh.nodes) + np.asarray(res.displacement)
        forces = reactions
        if normal_forces is not None:
            unit = np.asarray(nrm, dtype=np.float64) / np.linalg.norm(nrm)
            forces = np.asarray(normal_forces)[i][:, None] * unit
        p, a = nodal_contact_pressures(
            x, np.asarray(mesh.boundary_faces), forces, np.asarray(contact)[i], nrm
        )
        out.append(contact_pressure_summary(p, a))
    return out


def _record(o: FEOutcome) -> dict:
    phantom, surfaces, mesh, res, tet = o.phantom, o.surfaces, o.mesh, o.result, o.tet
    base, mech, options = o.tissue_fractions, o.mechanics, o.options
    axis, nipple, transverse = o.frame
    target_t, height, height_fine = o.plate_separation_mm, o.mesh_height_mm, o.surface_height_mm
    za, chest, carry_info = o.mesh_extent_mm, o.chest_nodes, o.carry_info
    squeeze, repairs, solves = o.squeeze, o.repairs, o.solves
    u = np.asarray(res.displacement)
    x = mesh.nodes + u
    vol0 = fem.mesh.signed_volumes(mesh.nodes, mesh.tets)
    vol1 = fem.mesh.signed_volumes(x, mesh.tets)
    J = vol1 / vol0
    lam = principal_stretches(mesh.nodes, mesh.tets, u)
    paddle_f = float(np.asarray(res.plane_forces[1]) @ -axis)
    support_f = float(np.asarray(res.plane_forces[0]) @ axis)
    area = [float(a) for a in res.contact_area_mm2]
    # per plate (support, paddle): nodal pressures from tributary areas
    pressures = contact_pressures(mesh, res, (axis, -axis))
    za_fine = surfaces[0].vertices @ axis
    volumes = volume_changes(phantom.surfaces, surfaces)
    dominant = np.argmax(base, axis=1)
    newton = [
        {
            k: h.get(k)
            for k in ("load", "dload", "iterations", "status", "plane_forces")  # time: timings
            if k in h
        }
        for h in res.history
    ]
    return {
        "model": "fe",
        "reference": "docs/compression.md (FE model); fem/ (solver); docs/fem.md",
        "view": options.view.lower(),
        "mlo_angle_deg": options.mlo_angle_deg if options.view.lower() == "mlo" else None,
        "options": asdict(options),
        "target_thickness_mm": options.thickness_mm,
        "target_force_N": options.force_n,
        "thickness_reached_mm": float(np.ptp(za_fine)),
        "plate_separation_mm": float(target_t),
        "uncompressed_thickness_mm": height_fine,
        "mesh_uncompressed_thickness_mm": height,
        "compression_ratio": float(target_t / height),
        "plate_force_N": paddle_f,
        "support_force_N": support_f,
        "contact_area_mm2": {"support": area[0], "paddle": area[1]},
        "mean_contact_pressure_kpa": 1000.0 * paddle_f / area[1] if area[1] > 0 else 0.0,
        # the paddle's robust peak (99th percentile by area) and max of the nodal pressures
        "peak_contact_pressure_kpa": pressures[1]["robust_peak_kpa"],
        "max_contact_pressure_kpa": pressures[1]["max_kpa"],
        "contact_pressure_kpa": {
            "definition": (
                "per contact node: plate reaction (normal) / tributary area (a third of each "
                "boundary triangle's area projected on the plate); quintiles and robust peak "
                "(99th percentile) weighted by tributary area; mean = force / contact area"
            ),
            "support": {"mean": 1000.0 * support_f / area[0] if area[0] > 0 else 0.0}
            | pressures[0],
            "paddle": {"mean": 1000.0 * paddle_f / area[1] if area[1] > 0 else 0.0} | pressures[1],
        },
        "clinical_reference": CLINICAL,
        "mesh_volume_change": float(vol1.sum() / vol0.sum() - 1.0),
        "volumes": volumes,
        "max_abs_relative_volume_change": max(abs(v["relative_change"]) for v in volumes),
        "min_J": float(J.min()),
        "max_J": float(J.max()),
        "inverted_elements": int((J <= 0).sum()),
        "max_principal_stretch": float(lam[:, 2].max()),
        "min_principal_stretch": float(lam[:, 0].min()),
        "mesh": {
            "mesher": tet.method,
            "n_nodes": int(mesh.n_nodes),
            "n_tets": int(len(mesh.tets)),
            "chest_wall_nodes": int(len(chest)),
            "chest_wall_snap": o.wall_snap,
            "quality": tet.quality,
            "parameters": tet.parameters,
        },
        "materials": {
            "table": mech.to_dict(),
            "source": options.material_source,
            "n_material_ids": int(len(set(np.asarray(mesh.material).tolist()))),
            "mean_fractions": dict(zip(BASE_TISSUES, base.mean(axis=0).tolist(), strict=True)),
            "dominant_tissue_tets": {
                t: int((dominant == i).sum()) for i, t in enumerate(BASE_TISSUES)
            },
        },
        "carry": {**carry_info, "squeezed_to_plates": squeeze, "untangled": repairs},
        "frame": {
            "axis": axis.tolist(),
            "nipple": nipple.tolist(),
            "transverse": transverse.tolist(),
        },
        "support_plane": {
            "point_mm": (axis * (0.5 * (za[0] + za[1]) - 0.5 * target_t)).tolist(),
            "normal": axis.tolist(),
        },
        "paddle_plane": {
            "point_mm": (axis * (0.5 * (za[0] + za[1]) + 0.5 * target_t)).tolist(),
            "normal": (-axis).tolist(),
        },
        "force_thickness_curve": _curve(res.history, height),
        "solves": solves,
        "newton_history": newton,
        "newton_iterations": int(sum(h.get("iterations") or 0 for h in res.history)),
        "linear_solver": res.linear_solver,
        "software": {"phantomgen": __version__, "fem": "bundled"},
    }


def plot_force_thickness(record: dict, path: str | Path) -> None:
    """Write the force–thickness curve of a compression record as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = record["force_thickness_curve"]
    h = record["mesh_uncompressed_thickness_mm"]
    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    ax.plot([h] + c["thickness_mm"], [0.0] + c["paddle_force_N"], "o-", ms=3, label="FE model")
    ax.axhline(CLINICAL["mean_force_N"], color="0.5", ls="--", lw=1, label="clinical mean ~100 N")
    ax.invert_xaxis()
    ax.set_xlabel("plate separation (mm)")
    ax.set_ylabel("paddle force (N)")
    ax.set_title(f"{record['view'].upper()} compression, {record['mesh']['n_tets']} tets")
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    tmp = Path(path).with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def write_fe_compression(
    result: FECompressionResult, folder: str | Path, extra: dict[str, bytes] | None = None
) -> Path:
    """Write a compressed phantom folder with the FE artefacts beside it, atomically.

    ``phantom.json`` + PLYs (the compressed surfaces), ``compression.json`` (the record),
    ``fe_mesh.vtu`` (the deformed tet mesh with material id, tissue fractions, J, pressure
    and stress), ``force_thickness.png``, and ``extra`` files; built in a temporary
    sibling folder and renamed into place, so a failed write leaves the old folder.
    """
    from phantomgen.core.atomic import atomic_folder
    from phantomgen.core.folder import phantom_files, write_files

    out = Path(folder)
    with atomic_folder(out) as tmp:
        write_files(tmp, phantom_files(result.phantom))
        frac = {f"fraction_{t}": result.tissue_fractions[:, i] for i, t in enumerate(BASE_TISSUES)}
        fem.write_vtu(
            tmp / "fe_mesh.vtu", result.mesh, result.result, deformed=True, extra_cell_data=frac
        )
        plot_force_thickness(result.record, tmp / "force_thickness.png")
        write_files(tmp, {"compression.json": result.record, **(extra or {})})
    return out
