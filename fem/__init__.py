"""fem: fast, locking-free, nearly incompressible neo-Hookean FE with rigid-plate contact.

Linear tetrahedra, total Lagrangian, vectorized assembly.  Imports nothing of phantomgen.
Units: mm, kPa, s; input forces and reported forces in N (internally kPa·mm² = mN).

Example
-------
::

    import numpy as np
    from fem import NeoHookean, Problem, RigidPlane, solve, write_vtu
    from fem.mesh import half_ellipsoid_mesh

    mesh = half_ellipsoid_mesh((60.0, 80.0, 50.0), n=8)    # chest wall on x = 0, 12 288 tets
    mats = {0: NeoHookean.from_E_nu(E_kpa=5.0, nu=0.499)}
    chest = np.flatnonzero(mesh.nodes[:, 0] < 1e-9)
    planes = [RigidPlane((0, 0, -50), (0, 0, 1), travel=(0, 0, 25), name="support"),
              RigidPlane((0, 0, 50), (0, 0, -1), travel=(0, 0, -25), name="paddle")]
    problem = Problem(mesh, mats, rollers=[(chest, (1, 0, 0))], planes=planes)
    result = solve(problem)              # 100 mm -> 50 mm; raises FEMError on failure
    result.plane_forces[1]               # (3,) N: about (0, 0, -17.1)
    write_vtu("compressed.vtu", mesh, result)

API
---
TetMesh(nodes (n, 3) mm, tets (m, 4) int, material (m,) int)
    Validated, read-only mesh (inverted/degenerate tets and bad ids are errors).
    Helpers: fem.mesh.box_mesh, fem.mesh.half_ellipsoid_mesh, fem.mesh.orient.
NeoHookean(mu_kpa, kappa_kpa, form="uncoupled"|"coupled", volumetric="quadratic"|"log",
           density_kg_m3=1000) or NeoHookean.from_E_nu(E_kpa, nu, ...)
    uncoupled: W = μ/2 (Ī₁ − 3) + κ/2 (J − 1)²  (or κ/2 (ln J)²);
    coupled (FEBio): W = μ/2 (I₁ − 3) − μ ln J + λ/2 (ln J)².
RigidPlane(point (3,) mm, normal (3,) into the body, travel (3,) mm at load 1, name)
Problem(mesh, materials {id: NeoHookean}, fixed=ids, rollers=[(ids, normal)],
        prescribed=(ids, (k, 3) mm), planes=[...], gravity=(3,) m/s², forces=(ids, (k, 3) N),
        volumetric="nodal"|"element")
    Setup errors (e.g. a fixed node a plate would cross) are raised on construction.
NewtonOptions(steps=10, max_steps=200, min_dload=1e-4, max_dload=None, max_iter=25,
              easy_iterations=5, tol=1e-8, energy_tol=1e-12, cut_factor=0.5, grow_factor=1.5,
              line_search=True, predictor=True, mixed=True)
    Frozen Newton and load-stepping settings (load steps in load-factor units, relative
    tolerances); a bad value is a FEMError naming the option.
solve(problem, options=NewtonOptions(...) or any of its fields as keywords (steps=10, tol=1e-8,
      ...), linear="auto"|"direct"|"pardiso"|"scipy"|"cg", progress=callback,
      checkpoint=path, stop=callback) -> Result
    Result: displacement (n, 3) mm, plane_forces (p, 3) N, contact_area_mm2 (p,),
    contact_pressure_kpa (p, n), contact_nodes (p, n), reactions (n, 3) N,
    boundary_forces {name: (3,) N}, J (m,), J_nodal (n,), pressure_kpa (m,) and
    pressure_nodal_kpa (n,) (recovered: patch recovery inside, L2 projection onto P1 on the
    boundary, fem.recovery),
    pressure_raw_kpa (m,) / pressure_nodal_raw_kpa (n,) (the raw nodal-J̄ field, which
    oscillates at ν ≥ 0.499), cauchy_stress (m, 3, 3) kPa (with the recovered pressure),
    energy µJ, history [per-step dict], converged, state_path.
    A failed solve raises FEMError with .result (last converged state) and .state_path.
write_vtu(path, mesh, result, deformed=False); save_state / load_state (.npz).

Formulation: the volumetric energy is evaluated on nodal volume ratios (average nodal
pressure, a nodal F-bar) — locking-free on linear tets; contact is an exact active set on
nodal frames.  See docs/fem.md.
"""

from .contact import RigidPlane
from .errors import FEMError
from .io import load_state, save_state, write_vtu
from .material import NeoHookean
from .mesh import TetMesh
from .solver import NewtonOptions, Problem, Result, solve

__all__ = [
    "FEMError",
    "NeoHookean",
    "NewtonOptions",
    "Problem",
    "Result",
    "RigidPlane",
    "TetMesh",
    "load_state",
    "save_state",
    "solve",
    "write_vtu",
]
