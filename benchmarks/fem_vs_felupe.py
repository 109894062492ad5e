"""Benchmark: fem (ours) against felupe on the same 50 % rigid-plate compression.

Usage::

    python benchmarks/fem_vs_felupe.py [--sizes 10000 50000 100000 200000] [--quick]
                                       [--geometries cube,breast] [--out FILE.json]

Both codes solve the same boundary-value problems on the same tet meshes (built once
here with :mod:`fem.mesh`, saved, and handed as the same ``nodes`` / ``tets`` arrays to
both), with the same material, supports, load steps and tolerance.

Material (both codes): the uncoupled nearly incompressible neo-Hookean law
``W = μ/2 (J^(-2/3) I₁ − 3) + K/2 (J − 1)²`` with E = 5 kPa, ν = 0.499
(μ = E / 2(1+ν) = 1.668 kPa, K = E / 3(1−2ν) = 833.3 kPa, K/μ = 500).

* **fem**: ``NeoHookean.from_E_nu(5, 0.499, form="uncoupled", volumetric="quadratic")``,
  linear tets, volumetric energy on nodally averaged J (its default, locking-free
  ``volumetric="nodal"``), exact active-set contact with :class:`fem.RigidPlane`,
  ``solve(problem, steps=S, max_dload=1/S, tol=T)`` (``max_dload`` caps its adaptive
  step growth so it takes the same S equal steps; cut-backs would be recorded), linear
  solver ``"auto"`` (PARDISO through pypardiso when installed).
* **felupe** (the ``benchmark`` extra): ``--felupe-element mini`` (default) is the
  TetraMINI element on the same tets (``Mesh.add_midpoints_volumes``: a cubic bubble
  per tet; ``RegionTetraMINI`` + ``FieldsMixed(n=3)``: displacement P1+bubble,
  pressure p and volume ratio J̄ continuous P1 on the vertices) with
  ``NearlyIncompressible(NeoHooke(mu=μ), bulk=K)``, i.e. the three-field
  ``∫ μ/2 (Ī₁ − 3) + K/2 (J̄ − 1)² + p (J − J̄) dV`` — the same strain energy.
  ``--felupe-element quadratic`` uses quadratic tets on the same mesh
  (``add_midpoints_edges``, ``RegionQuadraticTetra``) with
  ``SolidBodyNearlyIncompressible(NeoHooke(mu=μ), field, bulk=K)`` (P2 / P0).
  Plates: ``ContactRigidPlane`` (frictionless, penalty) on every boundary point, with
  ``items=[solid]`` (stiffness-based multiplier) times ``--felupe-multiplier``
  (default 1e4; felupe's default 1 lets the plates sink ~10 % of the travel into a
  K/μ = 500 body, because its mean-stiffness multiplier sees only the μ part of the
  mixed tangent; 1e4 keeps the penetration below 1e-4 of the travel, recorded as
  ``max_penetration_mm``).  A plate is an extra centre point moved by a ramped
  ``Boundary`` (felupe's ``linsteps([0, d], num=S)`` idiom: a zero-load substep, then
  S equal ones); ``Job([step], plugins=[CutbackPlugin()]).evaluate(solver=
  pypardiso.spsolve, tol=T, parallel=True)`` — the cut-back (felupe's defaults: halve,
  regrow ×2) is felupe's counterpart of fem's adaptive step control, and without it
  the breast fails in its last step (an element inverts in the first Newton update).
  Quadratic tets are less suited to node-to-plane penalty contact (the consistent
  nodal forces of a P2 face put no load on its corners): on the 384-tet cube they
  fail to reach 50 %.

Problems (units mm, kPa; forces reported in N = 1000 kPa·mm²):

* ``cube``: ``box_mesh`` of a 50 mm cube [0, 50]³ (6 tets per cell); a frictionless
  support plane at z = 0 and a paddle from z = 50 moving down 25 mm (50 %); rollers
  (u_x = 0 on x = 0, u_y = 0 on y = 0: symmetry planes) stop the rigid sliding.  The
  exact solution is homogeneous, F = diag(t, t, 1/2), so both codes must reproduce the
  closed-form force ``closed_form_force_N`` (reported with each code's error).
* ``breast``: ``half_ellipsoid_mesh(axes=(60, 80, 50))``: 60 mm chest wall to nipple
  (x), 160 mm wide (y), 100 mm tall (z); flat chest-wall face on x = 0.  Support plane
  from z = −50 moving up 25 mm and paddle from z = +50 moving down 25 mm, so the
  breast is compressed to 50 % of its height (50 mm).  Chest wall: u_x = 0 (a
  frictionless wall: its nodes slide in y and z) — a fully clamped chest-wall face
  100 mm tall cannot be compressed to 50 mm (the plates would have to pass through
  held nodes; fem refuses such a problem on construction); mid-plane y = 0: u_y = 0
  (a symmetry plane, stops the rigid sliding along y).

Sizes: the grid resolution nearest each requested tet count (``box_mesh`` with n³
cells has 6 n³ tets, ``half_ellipsoid_mesh(n)`` 24 n³); ``n_tets`` is the real count.

Measurements: every run is a fresh subprocess (same thread settings, see below).
``wall_s`` is the time from the raw node / tet arrays to the plate force: problem set-up
(fem: ``TetMesh`` + ``Problem``; felupe: ``Mesh``, midpoints, region, fields, solid,
contacts, boundaries; reported apart as ``setup_s``) plus the solve (``solve_s``).
Building the mesh arrays (``fem.mesh``) and importing the libraries are excluded.
Times are the best of N runs (``times_s`` lists all; N from ``--repeats``, default 2
up to 20 k tets, 1 above).  ``peak_rss_mib`` is the high-water mark
(VmHWM) of the worker process, reset after the imports and the mesh load, and
``peak_rss_delta_mib`` that minus the RSS before the run (``ru_maxrss_mib`` from
``resource.getrusage`` is kept too; it can carry the parent's peak across fork + exec).
``newton_iterations`` counts linear solves (Newton updates) over the converged steps
(felupe: also ``newton_iterations_all_attempts``; fem: ``factorizations`` and
``cutbacks``).  ``max_penetration_mm``: deepest point behind a plate at the end.

A run past ``--timeout`` (default 3600 s) or above ``--mem-limit-gib`` resident memory
(default 70 % of the machine's MemAvailable at the start) is killed and recorded with
its reason; the benchmark goes on, skipping the larger sizes of that code and geometry.
With ``--out`` the JSON is rewritten after every case (``"partial": true`` until the end).
``"excluded"`` lists what the comparison lacks, with the reason: sizes and geometries not
run (``--quick``), and per case each code that was skipped, killed, failed or did not
converge.  The record starts with the command line, a UTC timestamp and the environment
(``benchmarks/_env.py``).

Threads: ``--cores`` (default 2) cores via ``os.sched_setaffinity``; ``OMP``, ``MKL``,
``OPENBLAS`` thread counts set to the same number before numpy is imported (PARDISO
runs on them in both codes).  felupe's threaded assembly (``parallel=True``) is on
unless ``--felupe-serial``.

Scaling: ``scaling_exponent`` fits log(wall_s) = a log(n_tets) + b (``np.polyfit``)
over the sizes, per geometry and code.

Targets: the ≈100 k-tet breast compressed to 50 % in ≤ 30 s on 2 cores; ≥ 3× faster
than felupe on every identical problem with the paddle force agreeing within 2 %; fem's
time growing no faster than n^1.3.  ``--quick`` runs the ≈10 k-tet cube only (a smoke
test; the timing targets are not judged).
"""

# ruff: noqa: E402  (the thread settings must be made before numpy is imported)
from __future__ import annotations

import os
import sys


def _cores_from_argv(argv) -> int:
    for i, a in enumerate(argv):
        if a == "--cores" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--cores="):
            return int(a.split("=", 1)[1])
    return 2


_CORES = _cores_from_argv(sys.argv)
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
for _var in _THREAD_VARS:
    os.environ[_var] = str(_CORES)
os.environ.setdefault("FELUPE_VERBOSE", "false")
try:
    _AFFINITY = sorted(os.sched_getaffinity(0))[:_CORES]
    os.sched_setaffinity(0, set(_AFFINITY))
except (AttributeError, OSError):  # not Linux: run unpinned, say so in the JSON
    _AFFINITY = None

import argparse
import gc
import hashlib
import json
import resource
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from _env import record_header, reset_peak_rss, rss_bytes

MIB = 1 << 20
MN_PER_N = 1000.0  # kPa·mm² = mN

E_KPA, NU = 5.0, 0.499
MU_KPA = E_KPA / (2 * (1 + NU))
K_KPA = E_KPA / (3 * (1 - 2 * NU))
CUBE_MM = 50.0
BREAST_AXES = (60.0, 80.0, 50.0)
STRETCH = 0.5  # final / initial thickness
GEOMETRIES = ("cube", "breast")

# --------------------------------------------------------------------------- problems


def grid_n(geometry: str, target_tets: int) -> int:
    """Grid parameter whose tet count (6 n³ cube, 24 n³ breast) is nearest the target."""
    per = 6 if geometry == "cube" else 24
    c = (target_tets / per) ** (1 / 3)
    cands = [max(1, int(np.floor(c))), int(np.ceil(c))]
    return min(cands, key=lambda n: abs(per * n**3 - target_tets))


def build_mesh(geometry: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(nodes (n, 3) mm, tets (m, 4)) from :mod:`fem.mesh`; positive volumes."""
    from fem.mesh import box_mesh, half_ellipsoid_mesh

    if geometry == "cube":
        m = box_mesh((n, n, n), size=(CUBE_MM,) * 3)
    else:
        m = half_ellipsoid_mesh(BREAST_AXES, n=n)
    return np.array(m.nodes), np.array(m.tets)


def problem_setup(geometry: str, X: np.ndarray) -> dict:
    """Plates (point, inward normal, travel) and rollers (node ids, normal) of a problem."""
    tol = 1e-9 * np.ptp(X)
    if geometry == "cube":
        H = CUBE_MM
        plates = [
            ("support", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),
            ("paddle", (0.0, 0.0, H), (0.0, 0.0, -1.0), (0.0, 0.0, -(1 - STRETCH) * H)),
        ]
        rollers = [
            ("x=0", np.flatnonzero(X[:, 0] < tol), (1.0, 0.0, 0.0)),
            ("y=0", np.flatnonzero(X[:, 1] < tol), (0.0, 1.0, 0.0)),
        ]
    else:
        h = BREAST_AXES[2]
        d = (1 - STRETCH) * h  # each plate travels half the thickness reduction
        plates = [
            ("support", (0.0, 0.0, -h), (0.0, 0.0, 1.0), (0.0, 0.0, d)),
            ("paddle", (0.0, 0.0, h), (0.0, 0.0, -1.0), (0.0, 0.0, -d)),
        ]
        rollers = [
            ("chest_wall x=0", np.flatnonzero(X[:, 0] < tol), (1.0, 0.0, 0.0)),
            ("mid-plane y=0", np.flatnonzero(np.abs(X[:, 1]) < tol), (0.0, 1.0, 0.0)),
        ]
    return {"plates": plates, "rollers": rollers}


def closed_form_cube(stretch: float = STRETCH) -> dict:
    """Homogeneous cube between frictionless plates, F = diag(t, t, s): t and force (N).

    ∂W/∂t = 0 (free lateral faces) for the uncoupled law; the paddle force is the nominal
    stress ∂W/∂s times the reference area.
    """
    from scipy.optimize import brentq

    mu, K, s = MU_KPA, K_KPA, stretch

    def dW(t):
        J = t * t * s
        a = J ** (-2.0 / 3.0)
        i1 = 2 * t * t + s * s
        dWdt = mu / 2 * a * (4 * t - (2.0 / 3.0) * i1 * 2 / t) + K * (J - 1) * 2 * t * s
        dWds = mu / 2 * a * (2 * s - (2.0 / 3.0) * i1 / s) + K * (J - 1) * t * t
        return dWdt, dWds

    t = brentq(lambda t: dW(t)[0], 0.9, 3.0)
    P = dW(t)[1]  # kPa, nominal (negative: compression)
    return {"lateral_stretch": t, "nominal_stress_kpa": P, "force_N": P * CUBE_MM**2 / MN_PER_N}


# --------------------------------------------------------------------------- memory


def _ru_maxrss() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak * (1 if sys.platform == "darwin" else 1024)


# --------------------------------------------------------------------------- solvers


def run_fem(geometry: str, X, T, steps: int, tol: float) -> dict:
    from fem import NeoHookean, Problem, RigidPlane, TetMesh, solve

    t0 = time.perf_counter()
    setup = problem_setup(geometry, X)
    mesh = TetMesh(X, T)
    mat = {0: NeoHookean.from_E_nu(E_KPA, NU, form="uncoupled", volumetric="quadratic")}
    planes = [RigidPlane(p, nrm, tr, name=name) for name, p, nrm, tr in setup["plates"]]
    problem = Problem(
        mesh, mat, rollers=[(ids, nrm) for _, ids, nrm in setup["rollers"]], planes=planes
    )
    t1 = time.perf_counter()
    res = solve(problem, steps=steps, max_dload=1.0 / steps, tol=tol)
    t2 = time.perf_counter()
    hist = res.history
    ok = [h for h in hist if h["status"] == "converged"]
    x = X + np.asarray(res.displacement)
    pen = max(-float(p.gap(x, 1.0).min()) for p in planes)
    return {
        "setup_s": t1 - t0,
        "solve_s": t2 - t1,
        "wall_s": t2 - t0,
        "converged": bool(res.converged),
        "paddle_force_N": np.asarray(res.plane_forces[1]).tolist(),
        "support_force_N": np.asarray(res.plane_forces[0]).tolist(),
        "steps": len(ok),
        "cutbacks": len(hist) - len(ok),
        "newton_iterations": int(sum(h["iterations"] for h in ok)),
        "iterations_per_step": [h["iterations"] for h in ok],
        "factorizations": ok[-1].get("factorizations") if ok else None,
        "linear_solver": res.linear_solver,
        "n_dofs": 3 * len(X),
        "contact_nodes": [int(c.sum()) for c in np.asarray(res.contact_nodes)],
        "max_penetration_mm": pen,
        "volume_change": float((np.asarray(res.J) * mesh.volumes).sum() / mesh.volumes.sum() - 1),
    }


def _boundary_points_quadratic(T: np.ndarray, faces: np.ndarray, cells10: np.ndarray):
    """Vertex and edge-midpoint ids on the boundary of a tetra10 mesh built from T."""
    # VTK tetra10: midpoints of edges (0,1), (1,2), (0,2), (0,3), (1,3), (2,3)
    edges = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))
    key = np.concatenate([np.sort(T[:, list(e)], axis=1) for e in edges])
    mid = np.concatenate([cells10[:, 4 + k] for k in range(6)])
    fe_ = np.concatenate([np.sort(faces[:, list(e)], axis=1) for e in ((0, 1), (1, 2), (0, 2))])
    nv = int(T.max()) + 1
    code = key[:, 0] * nv + key[:, 1]
    bcode = np.unique(fe_[:, 0] * nv + fe_[:, 1])
    return np.unique(np.concatenate([np.unique(faces), mid[np.isin(code, bcode)]]))


def run_felupe(
    geometry: str, X, T, steps: int, tol: float, element: str, multiplier: float, parallel: bool
) -> dict:
    import felupe as fe
    import pypardiso

    from fem.mesh import TetMesh

    t0 = time.perf_counter()
    setup = problem_setup(geometry, X)
    nv = len(X)
    faces = np.asarray(TetMesh(X, T).boundary_faces)  # same surface as fem's candidates
    mesh = fe.Mesh(X.copy(), T.copy(), "tetra")
    if element == "mini":
        mesh = mesh.add_midpoints_volumes(cell_type="tetra")
        candidates = np.unique(faces)
    else:
        mesh = mesh.add_midpoints_edges(cell_type="tetra10")
        candidates = _boundary_points_quadratic(T, faces, np.asarray(mesh.cells))
    npts = mesh.npoints
    plates = setup["plates"]
    mesh.add_points(np.array([p for _, p, _, _ in plates]))
    centres = [npts + i for i in range(len(plates))]
    if element == "mini":
        region = fe.RegionTetraMINI(mesh)
        field = fe.FieldsMixed(region, n=3)
        umat = fe.NearlyIncompressible(fe.NeoHooke(mu=MU_KPA, parallel=parallel), bulk=K_KPA)
        solid = fe.SolidBody(umat, field)
    else:
        region = fe.RegionQuadraticTetra(mesh)
        field = fe.FieldContainer([fe.Field(region, dim=3)])
        solid = fe.SolidBodyNearlyIncompressible(
            fe.NeoHooke(mu=MU_KPA, parallel=parallel), field, bulk=K_KPA
        )
    u = field[0]
    contacts = [
        fe.ContactRigidPlane(
            field,
            candidates,
            c,
            # felupe's normal is the plate's outward normal, i.e. towards the body
            normal=list(nrm),
            items=[solid],
            multiplier=multiplier,
        )
        for c, (_, _, nrm, _) in zip(centres, plates, strict=True)
    ]
    pts = mesh.points
    ids = np.arange(mesh.npoints)
    body = ids < npts
    bnd = {}
    for k, (_, rid, nrm) in enumerate(setup["rollers"]):
        axis = int(np.argmax(np.abs(nrm)))
        if element == "mini":
            mask = np.zeros(mesh.npoints, bool)
            mask[rid] = True
        else:  # every vertex and midpoint on the roller plane
            mask = body & (np.abs(pts[:, axis] - X[rid[0], axis]) < 1e-9 * np.ptp(X))
        skip = [1, 1, 1]
        skip[axis] = 0
        bnd[f"roller{k}"] = fe.Boundary(u, mask=mask, skip=tuple(skip))
    ramps = {}
    for k, (c, (_, _, _, travel)) in enumerate(zip(centres, plates, strict=True)):
        at = ids == c
        bnd[f"plate{k}_fixed"] = fe.Boundary(u, mask=at, skip=(0, 0, 1))
        bnd[f"plate{k}_z"] = fe.Boundary(u, mask=at, skip=(1, 1, 0))
        # felupe's idiom (linsteps([0, ..], num=steps)): a first substep at zero load,
        # which lets the cut-back plugin subdivide the first real step too
        ramps[bnd[f"plate{k}_z"]] = np.linspace(0.0, travel[2], steps + 1)
    step = fe.Step([solid, *contacts], ramp=ramps, boundaries=bnd)

    class Counter(fe.Plugin):
        """Newton iterations (linear solves) of every attempt; the last substep's result."""

        def __init__(self):
            self.iterations = 0
            self.per_increment = []
            self.last = None

        def after_iteration(self, context, state):
            self.iterations += 1

        def after_newton(self, context, state):
            self.per_increment.append(int(state.iteration) + 1)

        def after_substep(self, context, state):
            self.last = context.substep

    counter = Counter()
    cutback = fe.CutbackPlugin()  # felupe's defaults: halve, regrow x2, <= 10 cutbacks
    job = fe.Job([step], plugins=[cutback, counter])
    t1 = time.perf_counter()
    error = None
    try:
        job.evaluate(x0=field, solver=pypardiso.spsolve, tol=tol, verbose=0, parallel=parallel)
    except Exception as exc:  # noqa: BLE001  (report any failure of the library)
        error = f"{type(exc).__name__}: {exc}"
    t2 = time.perf_counter()
    res = counter.last
    its = counter.per_increment
    out = {
        "setup_s": t1 - t0,
        "solve_s": t2 - t1,
        "wall_s": t2 - t0,
        "converged": error is None and len(cutback.load_factors) == steps + 1,
        "steps": len(its),
        "cutbacks": int(sum(cutback.cutbacks)),
        "newton_iterations": int(sum(its)),
        "newton_iterations_all_attempts": int(counter.iterations),
        "iterations_per_step": its,
        "element": element,
        "contact_multiplier": multiplier,
        "effective_multipliers": [float(c.multipliers.normal) for c in contacts]
        if all(c.multipliers is not None for c in contacts)
        else None,
        "parallel_assembly": parallel,
        "n_dofs": int(sum(field.fieldsizes)),
        "n_points": int(mesh.npoints),
    }
    if error is not None:
        out["error"] = error
    if res is not None:
        f = np.asarray(res.fun).reshape(-1)
        dofs = [u.indices.dof[c] for c in centres]
        # residual at a plate's centre point (a held point): its reaction, −Σ of the
        # contact forces on the plate = the force of the plate on the body (fem's sign)
        out["paddle_force_N"] = (f[dofs[1]] / MN_PER_N).tolist()
        out["support_force_N"] = (f[dofs[0]] / MN_PER_N).tolist()
        x = pts + u.values
        pen = 0.0
        for c, (_, _, nrm, _) in zip(centres, plates, strict=True):
            g = (x[candidates] - x[c]) @ np.asarray(nrm)
            pen = max(pen, -float(g.min()))
        out["max_penetration_mm"] = pen
        out["contact_points"] = [
            int(np.count_nonzero(c.results.statevars["active"])) for c in contacts
        ]
        out["nodes_in_mesh"] = nv
    return out


# --------------------------------------------------------------------------- worker


def worker(spec_path: str) -> dict:
    """One measurement in this fresh process (see the module docstring)."""
    spec = json.loads(Path(spec_path).read_text())
    with np.load(spec["mesh_file"]) as z:
        X, T = np.ascontiguousarray(z["nodes"]), np.ascontiguousarray(z["tets"])
    if spec["code"] == "fem":
        import fem  # noqa: F401
        from fem.linear import have_pardiso

        have_pardiso()  # import pypardiso / MKL now, not inside the timed region
    else:
        import felupe  # noqa: F401
        import pypardiso  # noqa: F401
    gc.collect()
    reset_peak_rss()
    rss0 = rss_bytes()[0]
    c0 = resource.getrusage(resource.RUSAGE_SELF)
    if spec["code"] == "fem":
        out = run_fem(spec["geometry"], X, T, spec["steps"], spec["tol"])
    else:
        out = run_felupe(
            spec["geometry"],
            X,
            T,
            spec["steps"],
            spec["tol"],
            spec["element"],
            spec["multiplier"],
            spec["parallel"],
        )
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    rss1 = rss_bytes()[1]
    out.update(
        cpu_s=(c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime),
        peak_rss_mib=rss1 / MIB,
        peak_rss_delta_mib=max(rss1 - rss0, 0) / MIB,
        ru_maxrss_mib=_ru_maxrss() / MIB,
        affinity=sorted(os.sched_getaffinity(0)) if _AFFINITY is not None else None,
    )
    return out


def _child_rss(pid: int) -> int:
    """Resident set size (bytes) of process ``pid`` (0 if unknown)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def mem_available() -> int | None:
    """MemAvailable of the machine, bytes (None if unknown)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _run_worker(tmp: Path, tag: str, spec: dict, timeout: float, mem_limit: float | None) -> dict:
    """Run one measurement in a fresh process; kill it past ``timeout`` s or ``mem_limit`` B."""
    spec_file = tmp / f"{tag}.json"
    spec_file.write_text(json.dumps(spec))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(spec_file)]
    cmd += ["--cores", str(_CORES)]
    out_f, err_f = tmp / f"{tag}.out", tmp / f"{tag}.err"
    killed = None
    peak = 0
    with open(out_f, "w") as fo, open(err_f, "w") as fe_:
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe_, text=True)
        t0 = time.perf_counter()
        while proc.poll() is None:
            rss = _child_rss(proc.pid)
            peak = max(peak, rss)
            if time.perf_counter() - t0 > timeout:
                killed = f"timeout: no result within {timeout:.0f} s (killed)"
            elif mem_limit is not None and rss > mem_limit:
                killed = (
                    f"memory: RSS {rss / MIB:.0f} MiB above the limit {mem_limit / MIB:.0f} MiB"
                    f" after {time.perf_counter() - t0:.0f} s (killed)"
                )
            if killed:
                proc.kill()
                proc.wait()
                break
            time.sleep(0.25)
    if killed:
        return {"error": killed, "rss_seen_mib": peak / MIB}
    stdout, stderr = out_f.read_text(), err_f.read_text()
    if proc.returncode != 0:
        tail = stderr.strip().splitlines()[-12:]
        return {"error": f"worker exit code {proc.returncode}", "stderr_tail": tail}
    try:
        return json.loads(stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return {"error": "worker printed no JSON", "stdout_tail": stdout[-2000:]}


def measure(tmp, tag, spec, repeats, timeout, mem_limit) -> dict:
    """Best of ``repeats`` fresh-process runs; stops after a failed run."""
    runs = []
    for _ in range(repeats):
        r = _run_worker(tmp, tag, spec, timeout, mem_limit)
        runs.append(r)
        if "error" in r or not r.get("converged", False):
            break
    good = [r for r in runs if "error" not in r and r.get("converged")]
    if not good:
        bad = runs[-1]
        msg = bad.get("error", "not converged")
        print(f"  {tag:<40s} FAILED: {msg}", file=sys.stderr)
        return {**bad, "times_s": [r.get("wall_s") for r in runs], "repeats": len(runs)}
    best = min(good, key=lambda r: r["wall_s"])
    out = dict(best)
    out["times_s"] = [r.get("wall_s") for r in runs]
    out["repeats"] = len(runs)
    out["peak_rss_mib_max"] = max(r["peak_rss_mib"] for r in good)
    print(
        f"  {tag:<40s} best {best['wall_s']:8.2f} s  "
        f"force {abs(best['paddle_force_N'][2]):.6g} N  "
        f"iters {best['newton_iterations']}  rss {best['peak_rss_mib']:.0f} MiB",
        file=sys.stderr,
    )
    return out


def default_repeats(n_tets: int) -> int:
    return 2 if n_tets <= 20_000 else 1


def scaling_exponent(cases: list[dict], code: str) -> float | None:
    pts = [
        (c["n_tets"], c[code]["wall_s"])
        for c in cases
        if c.get(code) and c[code].get("converged") and c[code].get("wall_s")
    ]
    if len(pts) < 2 or len({n for n, _ in pts}) < 2:
        return None
    n, t = np.array(pts, float).T
    return float(np.polyfit(np.log(n), np.log(t), 1)[0])


def felupe_status() -> tuple[bool, str | None, str | None]:
    try:
        import felupe
        import pypardiso  # noqa: F401
    except Exception as exc:  # noqa: BLE001
        return False, None, f"felupe / pypardiso not importable: {type(exc).__name__}: {exc}"
    return True, felupe.__version__, None


def fem_sources_sha1() -> str | None:
    """SHA-1 (12 hex digits) of the imported ``fem`` package's *.py (the tree may be dirty)."""
    from importlib.util import find_spec

    spec = find_spec("fem")
    if spec is None or spec.origin is None:
        return None
    h = hashlib.sha1()
    for f in sorted(Path(spec.origin).parent.glob("*.py")):
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:12]


def excluded_cases(result: dict, requested: dict) -> list[dict]:
    """Cases left out of the comparison: not run (``--quick``), skipped or failed per code."""
    out = [
        {"case": f"{g}_~{n}", "reason": "--quick: the ~10 k-tet cube only"}
        for g in requested["geometries"]
        for n in requested["sizes"]
        if (g, n) not in requested["run"]
    ]
    for c in result["cases"]:
        for code in ("fem", "felupe"):
            r = c.get(code)
            why = c.get(f"{code}_skipped")
            if r is None or why:
                out.append({"case": c["name"], "code": code, "reason": why or "not run"})
            elif "error" in r:
                out.append({"case": c["name"], "code": code, "reason": f"failed: {r['error']}"})
            elif not r.get("converged"):
                out.append({"case": c["name"], "code": code, "reason": "failed: not converged"})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 50_000, 100_000, 200_000])
    ap.add_argument("--quick", action="store_true", help="the ~10 k-tet cube only (smoke test)")
    ap.add_argument("--geometries", default="cube,breast", help="comma-separated: cube, breast")
    ap.add_argument("--steps", type=int, default=10, help="load steps (both codes)")
    ap.add_argument("--tol", type=float, default=1e-8, help="relative force tolerance (both)")
    ap.add_argument("--repeats", type=int, help="runs per measurement (default: by size)")
    ap.add_argument("--felupe-element", choices=("mini", "quadratic"), default="mini")
    ap.add_argument("--felupe-multiplier", type=float, default=1e4)
    ap.add_argument("--felupe-serial", action="store_true", help="felupe parallel=False")
    ap.add_argument("--felupe-max-tets", type=int, default=None, help="skip felupe above this")
    ap.add_argument("--no-felupe", action="store_true")
    ap.add_argument("--timeout", type=float, default=3600.0, help="per run, seconds")
    ap.add_argument(
        "--mem-limit-gib",
        type=float,
        help="kill a run above this RSS (default: 70 %% of MemAvailable at the start)",
    )
    ap.add_argument("--cores", type=int, default=2, help="cores (and threads) per run")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker)))
        return 0

    quick = args.quick
    asked = [g.strip() for g in args.geometries.split(",") if g.strip()]
    sizes = [10_000] if quick else args.sizes
    geoms = ["cube"] if quick else asked
    if not set(geoms) <= set(GEOMETRIES):
        ap.error(f"--geometries: unknown {sorted(set(geoms) - set(GEOMETRIES))}")
    header = record_header(argv, script=__file__, packages=("felupe", "pypardiso", "mkl"))
    header["environment"].update(
        fem_sources_sha1=fem_sources_sha1(),  # fem/*.py as run (the tree may be dirty)
        cores_used=_AFFINITY,
        threads_per_run=_CORES,
    )
    requested = {
        "geometries": asked,
        "sizes": args.sizes,
        "run": {(g, n) for g in geoms for n in sizes},
    }
    have_fe, fe_version, fe_reason = (
        (False, None, "--no-felupe") if args.no_felupe else felupe_status()
    )
    t_start = time.perf_counter()
    avail = mem_available()
    if args.mem_limit_gib is not None:
        mem_limit = args.mem_limit_gib * (1 << 30)
    else:
        mem_limit = 0.7 * avail if avail else None
    cf = closed_form_cube()
    result: dict = {
        "benchmark": "fem",
        **header,
        "quick": quick,
        "problem": {
            "units": "mm, kPa; forces in N (1 N = 1000 kPa mm^2)",
            "material": {
                "law": "uncoupled neo-Hookean W = mu/2 (J^(-2/3) I1 - 3) + K/2 (J - 1)^2",
                "E_kpa": E_KPA,
                "nu": NU,
                "mu_kpa": MU_KPA,
                "K_kpa": K_KPA,
                "fem": "NeoHookean.from_E_nu(5, 0.499, form='uncoupled', volumetric='quadratic'),"
                " volumetric='nodal' (nodal-averaged J on linear tets)",
                "felupe": (
                    "TetraMINI + FieldsMixed(n=3): NearlyIncompressible(NeoHooke(mu), bulk=K),"
                    " u P1+bubble, p and J-bar P1"
                    if args.felupe_element == "mini"
                    else "QuadraticTetra: SolidBodyNearlyIncompressible(NeoHooke(mu), bulk=K),"
                    " u P2, p and J-bar P0"
                ),
            },
            "cube": {
                "mesh": f"fem.mesh.box_mesh((n, n, n), size=({CUBE_MM:g},)*3), 6 n^3 tets",
                "support": "frictionless plane z = 0, fixed",
                "paddle": f"frictionless plane from z = {CUBE_MM:g} moving -{CUBE_MM / 2:g} mm",
                "rollers": "u_x = 0 on x = 0, u_y = 0 on y = 0 (symmetry planes)",
                "closed_form": cf,
            },
            "breast": {
                "mesh": f"fem.mesh.half_ellipsoid_mesh(axes={BREAST_AXES}, n), 24 n^3 tets",
                "support": "frictionless plane from z = -50 moving +25 mm",
                "paddle": "frictionless plane from z = +50 moving -25 mm (50 % of 100 mm)",
                "rollers": "chest wall x = 0: u_x = 0 (slides in y, z); mid-plane y = 0: u_y = 0",
                "why_not_clamped": "a clamped 100 mm chest-wall face cannot be compressed to"
                " 50 mm: the plates would pass through held nodes (fem.Problem raises)",
            },
            "steps": args.steps,
            "tol": args.tol,
            "tol_definitions": {
                "fem": "||r_free||_2 <= tol ||f_int||_2 (f_int incl. reactions), and the energy"
                " criterion |du.r| <= 1e-12 |du0.r0|",
                "felupe": "sum|r_free| / (1e-3 + sum|r_prescribed|) < tol (check() in"
                " felupe.tools._newton)",
            },
            "felupe_contact": "ContactRigidPlane(items=[solid], multiplier="
            f"{args.felupe_multiplier:g}) (penalty, frictionless) on every boundary point;"
            " CutbackPlugin() (felupe defaults) on a failed substep",
            "timed": "raw node/tet arrays -> plate force: set-up + solve; mesh generation and"
            " imports excluded",
        },
        "limits": {
            "timeout_s": args.timeout,
            "mem_limit_mib": mem_limit / MIB if mem_limit else None,
            "mem_available_mib_at_start": avail / MIB if avail else None,
        },
        "felupe_available": have_fe,
        "felupe_version": fe_version,
    }
    if fe_reason:
        result["felupe_skipped"] = fe_reason
    cases: list[dict] = []
    result["cases"] = cases
    result["excluded"] = []  # filled in after every case (excluded_cases)
    killed: dict[tuple[str, str], str] = {}  # (geometry, code) -> why larger sizes are skipped

    def run_code(code, tmp, name, geom, n_tets, spec, reps):
        why = killed.get((geom, code))
        if why:
            return None, f"skipped: {why}"
        r = measure(tmp, f"{name}_{code}", spec, reps, args.timeout, mem_limit)
        err = r.get("error", "")
        if err.startswith(("timeout", "memory")):
            killed[(geom, code)] = f"{err.split(':')[0]} at {n_tets} tets ({name})"
        return r, None

    with tempfile.TemporaryDirectory(prefix="bench_fem_") as tmpdir:
        tmp = Path(tmpdir)
        for geom in geoms:
            for size in sizes:
                n = grid_n(geom, size)
                X, T = build_mesh(geom, n)
                mesh_file = tmp / f"{geom}_{n}.npz"
                np.savez(mesh_file, nodes=X, tets=T)
                digest = hashlib.sha1(X.tobytes() + T.astype(np.int64).tobytes()).hexdigest()[:12]
                name = f"{geom}_{len(T)}"
                print(f"{name}: {len(X)} nodes, {len(T)} tets", file=sys.stderr)
                reps = args.repeats or default_repeats(len(T))
                base = {"geometry": geom, "mesh_file": str(mesh_file), "steps": args.steps}
                base["tol"] = args.tol
                case = {
                    "name": name,
                    "geometry": geom,
                    "target_tets": size,
                    "grid_n": n,
                    "n_tets": int(len(T)),
                    "n_nodes": int(len(X)),
                    "mesh_sha1": digest,
                }
                case["fem"], why = run_code(
                    "fem", tmp, name, geom, len(T), {**base, "code": "fem"}, reps
                )
                if why:
                    case["fem_skipped"] = why
                if not have_fe:
                    case["felupe"] = None
                    case["felupe_skipped"] = fe_reason
                elif args.felupe_max_tets is not None and len(T) > args.felupe_max_tets:
                    case["felupe"] = None
                    case["felupe_skipped"] = f"above --felupe-max-tets {args.felupe_max_tets}"
                else:
                    spec = {
                        **base,
                        "code": "felupe",
                        "element": args.felupe_element,
                        "multiplier": args.felupe_multiplier,
                        "parallel": not args.felupe_serial,
                    }
                    case["felupe"], why = run_code("felupe", tmp, name, geom, len(T), spec, reps)
                    if why:
                        case["felupe_skipped"] = why
                fm, fl = case.get("fem"), case.get("felupe")
                ok_fem = bool(fm) and fm.get("converged", False)
                ok_fl = bool(fl) and fl.get("converged", False)
                if ok_fem:
                    case["fem_force_N"] = abs(fm["paddle_force_N"][2])
                if ok_fl:
                    case["felupe_force_N"] = abs(fl["paddle_force_N"][2])
                if ok_fem and ok_fl:
                    case["speedup"] = fl["wall_s"] / fm["wall_s"]
                    case["force_rel_diff"] = (
                        abs(case["fem_force_N"] - case["felupe_force_N"]) / case["felupe_force_N"]
                    )
                if geom == "cube":
                    ref = abs(cf["force_N"])
                    for code in ("fem", "felupe"):
                        if f"{code}_force_N" in case:
                            case[f"{code}_force_rel_err_closed_form"] = (
                                abs(case[f"{code}_force_N"] - ref) / ref
                            )
                cases.append(case)
                summarize(result, geoms, quick, t_start, partial=True)
                result["excluded"] = excluded_cases(result, requested)
                if args.out:  # partial results survive an interrupted run
                    args.out.parent.mkdir(parents=True, exist_ok=True)
                    args.out.write_text(json.dumps(result, indent=2) + "\n")

    summarize(result, geoms, quick, t_start, partial=False)
    result["excluded"] = excluded_cases(result, requested)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


def _ok(r) -> bool:
    return bool(r) and bool(r.get("converged"))


def summarize(result: dict, geoms, quick: bool, t_start: float, partial: bool) -> None:
    """Table, scaling exponents and target booleans from ``result["cases"]`` (in place)."""
    cases = result["cases"]
    result["table"] = [
        {
            "case": c["name"],
            "n_tets": c["n_tets"],
            "fem_s": c["fem"]["wall_s"] if _ok(c.get("fem")) else None,
            "felupe_s": c["felupe"]["wall_s"] if _ok(c.get("felupe")) else None,
            "speedup": c.get("speedup"),
            "fem_force_N": c.get("fem_force_N"),
            "felupe_force_N": c.get("felupe_force_N"),
            "force_rel_diff": c.get("force_rel_diff"),
            "fem_peak_rss_mib": c["fem"].get("peak_rss_mib") if c.get("fem") else None,
            "felupe_peak_rss_mib": c["felupe"].get("peak_rss_mib") if c.get("felupe") else None,
            "fem_newton_iterations": c["fem"].get("newton_iterations") if c.get("fem") else None,
            "felupe_newton_iterations": (
                c["felupe"].get("newton_iterations") if c.get("felupe") else None
            ),
            "fem_error": (c.get("fem") or {}).get("error") or c.get("fem_skipped"),
            "felupe_error": (c.get("felupe") or {}).get("error") or c.get("felupe_skipped"),
        }
        for c in cases
    ]
    scaling = {}
    for geom in geoms:
        sub = [c for c in cases if c["geometry"] == geom]
        scaling[geom] = {code: scaling_exponent(sub, code) for code in ("fem", "felupe")}
    result["scaling_exponent"] = scaling

    both = [c for c in cases if "speedup" in c]
    breast = [c for c in cases if c["geometry"] == "breast" and _ok(c.get("fem"))]
    b100 = min(breast, key=lambda c: abs(c["n_tets"] - 100_000)) if breast else None
    near = b100 is not None and abs(b100["n_tets"] - 1e5) < 2.5e4
    b100_ran = [c for c in cases if c["geometry"] == "breast" and abs(c["n_tets"] - 1e5) < 2.5e4]
    fem_exps = [s["fem"] for s in scaling.values() if s["fem"] is not None]
    targets = {
        # a ~100 k breast that fem did not solve (timeout, failure) fails the target
        "breast_100k_le_30s": (
            b100["fem"]["wall_s"] <= 30.0 if near else (False if b100_ran else None)
        ),
        "breast_100k_case": b100["name"] if near else None,
        "breast_100k_fem_s": b100["fem"]["wall_s"] if near else None,
        "speedup_ge_3x_all": all(c["speedup"] >= 3.0 for c in both) if both else None,
        "speedup_min": min((c["speedup"] for c in both), default=None),
        "force_within_2pct_all": all(c["force_rel_diff"] <= 0.02 for c in both) if both else None,
        "force_rel_diff_max": max((c["force_rel_diff"] for c in both), default=None),
        "scaling_le_1.3": all(e <= 1.3 for e in fem_exps) if fem_exps else None,
        "scaling_exponent_fem_max": max(fem_exps, default=None),
        "all_fem_converged": all(_ok(c.get("fem")) for c in cases) if cases else None,
        "per_case": {
            c["name"]: {
                "speedup_ge_3x": c["speedup"] >= 3.0 if "speedup" in c else None,
                "force_within_2pct": c["force_rel_diff"] <= 0.02 if "force_rel_diff" in c else None,
            }
            for c in cases
        },
    }
    if quick:
        targets["note"] = "quick run: the 10 k cube only; the timing targets are not judged"
        targets["breast_100k_le_30s"] = None
        targets["scaling_le_1.3"] = None
    result["targets"] = targets
    result["partial"] = partial
    result["total_wall_s"] = time.perf_counter() - t_start


if __name__ == "__main__":
    sys.exit(main())
