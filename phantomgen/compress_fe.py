"""Finite-element breast compression: the adapter between a phantom and ``fem``.

The breast's outer surface is tetrahedralized (:mod:`phantomgen.tetmesh`), every tet gets
neo-Hookean moduli mixed from the tissues inside it (:mod:`phantomgen.tissue_mechanics`), and
``fem`` presses it between two rigid, frictionless plates that close symmetrically about the
breast's mid-plane (the same frame as the simple model, so the two models are compared on the
same geometry).  The chest wall (x = 0) either *slides* — held along x, free in its plane, the
default: a breast-CT chest-wall face is taller than any compressed thickness, and a clamped face
would put held nodes inside the plates — or is *fixed* (clamped; only possible when the face fits
between the plates).  The displacement is carried onto every fine surface by barycentric
interpolation in the undeformed tets (:mod:`phantomgen.carry`).

This is the only module of ``phantomgen`` that imports ``fem``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import fem

from .carry import carry_points
from .compress import CompressionError, paddle_frame, volume_changes
from .phantom import SurfacePhantom
from .tetmesh import TetMeshError, TetResult, tetrahedralize
from .tissue_mechanics import (
    BASE_TISSUES,
    MechanicsError,
    base_fractions,
    load_mechanics,
    material_fractions_from_labels,
    material_fractions_from_surfaces,
    material_ids,
    mixed_moduli,
)
from .version import __version__

G_MS2 = 9.81
# Smallest compressed/uncompressed ratio accepted: beyond 4:1 the lateral stretch exceeds 2
# and linear tets of breast size invert long before the plates meet.
MIN_RATIO = 0.25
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


@dataclass(frozen=True)
class FEOptions:
    """Set-up of one FE compression.

    Attributes
    ----------
    thickness_mm, force_n : float or None
        Exactly one: the target plate separation (mm) or the target plate force (N).
    view : {"cc", "mlo"}
    mlo_angle_deg : float
        Paddle angle about the nipple axis for MLO.
    chest_wall : {"sliding", "fixed"}
        Sliding: u_x = 0 on the x = 0 face, free in its plane (one node also held along the
        transverse axis to remove the rigid sliding mode).  Fixed: the face is clamped.
    gravity : bool
        Prone-to-upright pre-load, applied with the compression: the body force
        ρ (g_upright − g_prone) with g_prone = +x (the pendant breast of the CT) and
        g_upright = −z.
    mesher : {"tetgen", "ftetwild"}
    target_tets : int
        Approximate element count (:func:`phantomgen.tetmesh.tetrahedralize`).
    surface_edge_mm : float or None
        Edge of the coarsened outer surface, mm (default: the interior edge); a finer
        boundary follows the fine surface more closely at the price of more tets.
    material_source : {"surfaces", "labels"}
        Tissue fractions per tet from the nested surfaces (winding numbers) or the label volume.
    mechanics : str or None
        A mechanics TOML overriding ``phantomgen/data/mechanics.toml``.
    steps : int
        Initial load steps of the Newton solver (adaptive afterwards).
    max_steps : int
        Most load-step attempts (accepted + cut back) before the solve gives up.
    tol : float
        Force tolerance of the Newton solver (relative).
    linear : str
        Linear solver of ``fem`` ("auto" picks PARDISO when installed).
    force_tol : float
        Relative tolerance on the plate force in force mode.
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

    def __post_init__(self):
        if (self.thickness_mm is None) == (self.force_n is None):
            raise CompressionError("give exactly one of a target thickness (mm) or force (N)")
        for name in ("thickness_mm", "force_n"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise CompressionError(f"{name} must be a positive number, got {v!r}")
        if self.chest_wall not in ("sliding", "fixed"):
            raise CompressionError(
                f"chest_wall must be 'sliding' or 'fixed', got {self.chest_wall!r}"
            )
        if self.material_source not in ("surfaces", "labels"):
            raise CompressionError(
                f"material_source must be 'surfaces' or 'labels', got {self.material_source!r}"
            )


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
    """The breast's extent (mm) along ``axis``; raises for a thickness it cannot reach."""
    za = np.asarray(outer_vertices) @ axis
    height = float(za.max() - za.min())
    if thickness_mm >= height:
        raise CompressionError(
            f"the breast is only {height:.1f} mm thick along the compression axis; a compressed "
            f"thickness of {thickness_mm:.1f} mm cannot be reached by compression (choose a "
            f"thickness below {height:.1f} mm)"
        )
    if thickness_mm < MIN_RATIO * height:
        raise CompressionError(
            f"a thickness of {thickness_mm:.1f} mm is {thickness_mm / height:.0%} of the "
            f"breast's {height:.1f} mm: the FE model accepts compression to at least "
            f"{MIN_RATIO:.0%} ({MIN_RATIO * height:.1f} mm); choose a larger thickness"
        )
    return height


def chest_wall_nodes(nodes: np.ndarray, tol_mm: float) -> np.ndarray:
    """Indices of the nodes on the chest-wall plane x = 0 (within ``tol_mm``)."""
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


def element_materials(phantom: SurfacePhantom, tet: TetResult, options: FEOptions):
    """Per-tet tissue fractions and the ``fem`` material table.

    Returns
    -------
    ids : (m,) int64
    materials : dict of int to fem.NeoHookean
    base : (m, 3) float
        Adipose, glandular, skin fraction per tet.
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
        frac, names = material_fractions_from_surfaces(phantom, tet.nodes, tet.tets, mech.samples)
    base = base_fractions(frac, names, mech)
    mod = mixed_moduli(base, mech)
    ids, table = material_ids(mod)
    materials = {
        int(k): fem.NeoHookean(mu, kappa, form=mech.form, density_kg_m3=rho)
        for k, (mu, kappa, rho) in enumerate(table)
    }
    return ids, materials, base, mech


def _problem(mesh, materials, options, axis, transverse, travel_each, za):
    """The boundary-value problem: chest wall, plates closing by ``travel_each`` each."""
    h = float(np.median(mesh.edge_length))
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
    X = nodes[tets]
    x = X + u[tets]
    dm = (X[:, 1:] - X[:, :1]).transpose(0, 2, 1)
    ds = (x[:, 1:] - x[:, :1]).transpose(0, 2, 1)
    F = ds @ np.linalg.inv(dm)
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


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(f, 3) int64: the faces of a tet mesh that belong to one tet only."""
    t = np.asarray(tets, np.int64)
    f = np.concatenate([t[:, [1, 2, 3]], t[:, [0, 3, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 1]]])
    _, idx, cnt = np.unique(np.sort(f, axis=1), axis=0, return_index=True, return_counts=True)
    return f[np.sort(idx[cnt == 1])]


def carry_surfaces(nodes, tets, u, points, location=None):
    """Move points with the FE displacement; continuous outside the mesh.

    Inside the undeformed mesh a point moves by the barycentric interpolation of ``u`` in its
    tet.  Outside (the fine outer surface pokes out of the coarsened mesh by a fraction of a
    millimetre) it moves by ``u`` at its closest point on the mesh boundary: unlike the affine
    map of the nearest tet, that is continuous where the nearest tet changes, so neighbouring
    points do not separate and fold.

    Returns
    -------
    moved : (p, 3) float64 mm
    location : phantomgen.carry.PointLocation
    """
    import trimesh

    moved, loc = carry_points(nodes, tets, u, points, location=location)
    out = np.flatnonzero(~np.asarray(loc.inside))
    if out.size:
        faces = boundary_faces(tets)
        surf = trimesh.Trimesh(nodes, faces, process=False)
        closest, _, tri = trimesh.proximity.closest_point(surf, points[out])
        bary = trimesh.triangles.points_to_barycentric(nodes[faces[tri]], closest)
        moved[out] = points[out] + np.einsum("pk,pkd->pd", bary, u[faces[tri]])
    return moved, loc


def _vertex_adjacency(faces: np.ndarray, n: int):
    """(n, n) CSR 0/1 matrix of the mesh's edges."""
    from scipy.sparse import csr_matrix

    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    rows, cols = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])
    a = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    a.data[:] = 1.0
    return a


def untangle(vertices, faces, reference, others=(), max_rounds: int = 12):
    """Remove self-intersections (and crossings of ``others``) by smoothing the displacement.

    The carried surface is the flat-triangle interpolation of its moved vertices; where the
    piecewise-affine FE field kinks between tets, two sheets closer than a few tenths of a mm
    can cross.  Around every intersecting face (a 2-ring), the displacement
    ``vertices − reference`` is replaced by its neighbour average, a few Jacobi sweeps per
    round, until no pair intersects.

    Parameters
    ----------
    vertices, reference : (n, 3) float mm
        Moved and undeformed positions of the same vertices.
    faces : (m, 3) int
    others : sequence of (vertices, faces)
        Surfaces this one must not cross (its parent, its children).
    max_rounds : int

    Returns
    -------
    vertices : (n, 3) float mm
    report : dict
        Rounds, vertices smoothed, largest change (mm), pairs left (0 on success).
    """
    from .meshcheck import self_intersecting_pairs, surfaces_intersect

    v = np.array(vertices, float)
    ref = np.asarray(reference, float)
    adj = _vertex_adjacency(faces, len(v))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    touched = np.zeros(len(v), bool)
    rounds = 0

    def bad_faces():
        pairs = self_intersecting_pairs(v, faces)
        bad = [pairs.ravel()]
        for ov, of in others:
            bad.append(surfaces_intersect(v, faces, ov, of)[:, 0])
        return np.unique(np.concatenate(bad))

    bad = bad_faces()
    while len(bad) and rounds < max_rounds:
        rounds += 1
        sel = np.zeros(len(v), bool)
        sel[faces[bad].ravel()] = True
        for _ in range(1 + rounds // 3):  # grow the region as rounds go by
            sel |= (adj @ sel.astype(float)) > 0
        touched |= sel
        d = v - ref
        for _ in range(5):
            avg = (adj @ d) / deg[:, None]
            d[sel] = avg[sel]
        v = ref + d
        bad = bad_faces()
    change = np.linalg.norm(v - np.asarray(vertices), axis=1)
    return v, {
        "rounds": rounds,
        "vertices_smoothed": int(touched.sum()),
        "max_change_mm": float(change.max()) if len(change) else 0.0,
        "intersecting_faces_left": int(len(bad)),
    }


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

    Raises
    ------
    CompressionError
        A thickness the breast cannot reach, a mesh or set-up problem, or an unconverged
        solve (the message names the saved state).
    """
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
            mesh, materials, options, axis, transverse, 0.5 * (height - target_t), za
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
        )
    times["solve_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("carry", {})
    u = np.asarray(res.displacement)
    pts = np.concatenate([s.vertices for s in phantom.surfaces])
    moved, loc = carry_surfaces(mesh.nodes, mesh.tets, u, pts)
    mid = 0.5 * (za[0] + za[1])
    planes_final = [
        (axis * (mid - 0.5 * target_t), axis),
        (axis * (mid + 0.5 * target_t), -axis),
    ]
    moved, squeeze = squeeze_to_plates(moved, planes_final, target_t)
    splits = np.cumsum([len(s.vertices) for s in phantom.surfaces])[:-1]
    moved_by_surface = np.split(moved, splits)
    times["carry_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report("untangle", {})
    untangled, repairs = [], {}
    for i, s in enumerate(phantom.surfaces):
        # surfaces in nesting order: each is checked against its already final parent
        others = [
            (untangled[j], phantom.surfaces[j].faces)
            for j, q in enumerate(phantom.surfaces[:i])
            if q.name == s.parent
        ]
        v, rep = untangle(moved_by_surface[i], s.faces, s.vertices, others)
        untangled.append(v)
        repairs[s.name] = rep
        if rep["intersecting_faces_left"]:
            raise CompressionError(
                f"the carried surface {s.name!r} still intersects itself or its parent at "
                f"{rep['intersecting_faces_left']} faces after {rep['rounds']} smoothing rounds; "
                "use a finer tet mesh (--target-tets) so the displacement varies less per tet"
            )
    # the smoothing moves a few vertices a little: a last monotone squeeze keeps them all
    # between the plates (it moves nothing when nothing pokes out)
    final, _ = squeeze_to_plates(np.concatenate(untangled), planes_final, target_t)
    untangled = np.split(final, splits)
    surfaces = tuple(s.with_vertices(v) for s, v in zip(phantom.surfaces, untangled, strict=True))
    times["untangle_s"] = time.perf_counter() - t0

    record = _record(
        phantom,
        surfaces,
        mesh,
        res,
        tet,
        base,
        mech,
        options,
        axis,
        nipple,
        transverse,
        target_t,
        height,
        height_fine,
        za,
        chest,
        loc,
        squeeze,
        solves,
    )
    times["total_s"] = time.perf_counter() - t_all
    record["timing_s"] = times
    record["wall_time_s"] = times["total_s"]
    provenance = dict(phantom.provenance)
    provenance["compression"] = {
        "model": "fe",
        "view": options.view.lower(),
        "target_thickness_mm": options.thickness_mm,
        "target_force_N": options.force_n,
    }
    return FECompressionResult(SurfacePhantom(surfaces, None, provenance), record, mesh, res, base)


def _force_control(
    mesh, materials, options, axis, transverse, za, height, report, checkpoint, solves
):
    """Plate separation at which the paddle force reaches ``options.force_n``.

    One solve closes the plates towards the smallest accepted thickness and stops at the first
    load step past the force; the thickness is then interpolated on the force–thickness curve
    and solved for exactly, with secant corrections until the force is within ``force_tol``.
    """
    target_f = float(options.force_n)
    t_min = MIN_RATIO * height
    problem, chest = _problem(
        mesh, materials, options, axis, transverse, 0.5 * (height - t_min), za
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
            mesh, materials, options, axis, transverse, 0.5 * (height - t_guess), za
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


def _record(
    phantom,
    surfaces,
    mesh,
    res,
    tet,
    base,
    mech,
    options,
    axis,
    nipple,
    transverse,
    target_t,
    height,
    height_fine,
    za,
    chest,
    loc,
    squeeze,
    solves,
) -> dict:
    u = np.asarray(res.displacement)
    x = mesh.nodes + u
    vol0 = fem.mesh.signed_volumes(mesh.nodes, mesh.tets)
    vol1 = fem.mesh.signed_volumes(x, mesh.tets)
    J = vol1 / vol0
    lam = principal_stretches(mesh.nodes, mesh.tets, u)
    paddle_f = float(np.asarray(res.plane_forces[1]) @ -axis)
    support_f = float(np.asarray(res.plane_forces[0]) @ axis)
    area = [float(a) for a in res.contact_area_mm2]
    press = np.asarray(res.contact_pressure_kpa)
    za_fine = surfaces[0].vertices @ axis
    volumes = volume_changes(phantom.surfaces, surfaces)
    dominant = np.argmax(base, axis=1)
    newton = [
        {
            k: h.get(k)
            for k in ("load", "dload", "iterations", "status", "time_s", "plane_forces")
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
        "peak_contact_pressure_kpa": float(press.max()) if press.size else 0.0,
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
            "quality": tet.quality,
            "parameters": tet.parameters,
            "wall_time_s": tet.wall_time_s,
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
        "carry": {
            "points": int(len(loc.tet)),
            "outside_mesh": int((~loc.inside).sum()),
            "max_outside_distance_mm": float(loc.distance_mm.max()) if len(loc.tet) else 0.0,
            "squeezed_to_plates": squeeze,
        },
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


def write_fe_compression(result: FECompressionResult, folder: str | Path) -> Path:
    """Write a compressed phantom folder with the FE artefacts beside it.

    ``phantom.json`` + PLYs (the compressed surfaces), ``compression.json`` (the record),
    ``fe_mesh.vtu`` (the deformed tet mesh with material id, tissue fractions, J, pressure
    and stress), ``force_thickness.png``.
    """
    from ._io import atomic_write_json
    from .phantom import write_phantom

    out = Path(folder)
    write_phantom(result.phantom, out)
    frac = {f"fraction_{t}": result.tissue_fractions[:, i] for i, t in enumerate(BASE_TISSUES)}
    fem.write_vtu(
        out / "fe_mesh.vtu", result.mesh, result.result, deformed=True, extra_cell_data=frac
    )
    plot_force_thickness(result.record, out / "force_thickness.png")
    atomic_write_json(out / "compression.json", result.record)
    return out
