"""Problem definition, Newton–Raphson with line search and adaptive load stepping.

Units inside the solver: mm, kPa, so forces come out in kPa·mm² = mN; every force in a
:class:`Result` is converted to N.
"""

from __future__ import annotations

import math
import numbers
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import partial

import numpy as np

from .assembly import Pattern
from .contact import RigidPlane, tributary_areas
from .element import deformation_gradient, element_kernels, pressure_kernels, reference_gradients
from .errors import FEMError
from .io import save_state
from .linear import make_linear_solver
from .material import NeoHookean, volumetric_part
from .mesh import TetMesh
from .recovery import nodal_projection, recover_pressure

__all__ = ["NewtonOptions", "Problem", "Result", "solve"]

MN_PER_N = 1000.0  # internal force unit kPa·mm² = 1e-3 N


def _ro(a, dtype=None):
    a = np.array(a, dtype=dtype, copy=True)
    a.flags.writeable = False
    return a


def _ids(ids, n, what):
    a = np.asarray(ids if ids is not None else [], dtype=np.int64).reshape(-1)
    if len(a) and (a.min() < 0 or a.max() >= n):
        bad = a[(a < 0) | (a >= n)]
        raise FEMError(f"{what}: node ids {bad[:5].tolist()} outside 0..{n - 1}; check the indices")
    return a


@dataclass(frozen=True)
class Problem:
    """A boundary-value problem; every load scales with the load factor 0 → 1.

    Parameters
    ----------
    mesh : TetMesh
    materials : {int: NeoHookean}
        One law per material id used in ``mesh.material``.
    fixed : (k,) int
        Nodes held in place (all three components).
    rollers : sequence of (ids (k,) int, normal (3,))
        Nodes that may only slide within the plane normal to ``normal`` (n·u = 0).
    prescribed : (ids (k,) int, displacement (k, 3) mm) or None
        Nodes moved to ``load * displacement``; a NaN component is left free (so a face can
        be pushed along z while sliding in x and y).
    planes : sequence of RigidPlane
        Frictionless rigid planes (paddles, support plates).
    gravity : (3,) m/s² or None
        Body acceleration; force density ρ g with ρ from each material.
    forces : (ids (k,) int, force (k, 3) N) or None
        Dead nodal loads.
    volumetric : {"nodal", "element"}
        "nodal" (default): volumetric energy on nodally averaged J — locking-free.
        "element": plain displacement tets, which lock when nearly incompressible (kept for
        comparison).

    Setup errors are raised here, before any solve: unknown material ids, ids out of range,
    a node both fixed and prescribed, a body that starts inside a plane, and a fixed or
    prescribed node that a plane would have to cross (e.g. a chest-wall face taller than the
    final compressed thickness).
    """

    mesh: TetMesh
    materials: Mapping[int, NeoHookean]
    fixed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rollers: Sequence = ()
    prescribed: tuple | None = None
    planes: Sequence[RigidPlane] = ()
    gravity: tuple | None = None
    forces: tuple | None = None
    volumetric: str = "nodal"

    def __post_init__(self):
        mesh = self.mesh
        if not isinstance(mesh, TetMesh):
            raise FEMError("mesh must be a fem.TetMesh")
        n = mesh.n_nodes
        mats = dict(self.materials)
        missing = sorted(set(np.unique(mesh.material).tolist()) - set(mats))
        if missing:
            raise FEMError(f"no material given for ids {missing}; add them to materials")
        for k, m in mats.items():
            if not isinstance(m, NeoHookean):
                raise FEMError(f"materials[{k}] must be a fem.NeoHookean, got {type(m).__name__}")
        object.__setattr__(self, "materials", dict(mats))
        fixed = _ids(self.fixed, n, "fixed")
        object.__setattr__(self, "fixed", _ro(np.unique(fixed)))
        rollers = []
        for i, r in enumerate(self.rollers):
            ids, nrm = r
            nrm = np.asarray(nrm, float).reshape(3)
            if not np.linalg.norm(nrm) > 0:
                raise FEMError(f"rollers[{i}]: normal must be non-zero")
            rollers.append((_ro(_ids(ids, n, f"rollers[{i}]")), _ro(nrm / np.linalg.norm(nrm))))
        object.__setattr__(self, "rollers", tuple(rollers))
        if self.prescribed is not None:
            ids, d = self.prescribed
            ids = _ids(ids, n, "prescribed")
            d = np.asarray(d, float)
            if d.shape != (len(ids), 3) or np.isinf(d).any() or np.isnan(d).all(axis=1).any():
                raise FEMError(
                    f"prescribed displacement must be ({len(ids)}, 3) mm, finite or NaN (free), "
                    f"with at least one number per node; got shape {d.shape}"
                )
            if len(np.unique(ids)) != len(ids):
                raise FEMError("prescribed node ids repeat; give each node once")
            both = np.intersect1d(ids, self.fixed)
            if len(both):
                raise FEMError(f"nodes {both[:5].tolist()} are both fixed and prescribed; pick one")
            object.__setattr__(self, "prescribed", (_ro(ids), _ro(d)))
        if self.forces is not None:
            ids, f = self.forces
            ids = _ids(ids, n, "forces")
            f = np.asarray(f, float)
            if f.shape != (len(ids), 3) or not np.isfinite(f).all():
                raise FEMError(f"forces must be finite ({len(ids)}, 3) N, got {f.shape}")
            object.__setattr__(self, "forces", (_ro(ids), _ro(f)))
        if self.gravity is not None:
            g = np.asarray(self.gravity, float).reshape(-1)
            if g.shape != (3,) or not np.isfinite(g).all():
                raise FEMError("gravity must be a finite 3-vector in m/s²")
            object.__setattr__(self, "gravity", tuple(g))
        planes = tuple(self.planes)
        for p in planes:
            if not isinstance(p, RigidPlane):
                raise FEMError("planes must be fem.RigidPlane objects")
        object.__setattr__(self, "planes", planes)
        if self.volumetric not in ("nodal", "element"):
            raise FEMError(f"volumetric must be 'nodal' or 'element', got {self.volumetric!r}")
        self._check_planes()

    def _check_planes(self):
        X = self.mesh.nodes
        h = float(np.median(self.mesh.edge_length))
        tol = 1e-6 * h
        held = [(self.fixed, np.zeros((len(self.fixed), 3)))]
        if self.prescribed is not None:
            full = ~np.isnan(self.prescribed[1]).any(axis=1)
            held.append((self.prescribed[0][full], self.prescribed[1][full]))
        ids = np.concatenate([a for a, _ in held])
        disp = np.concatenate([d for _, d in held])
        for p in self.planes:
            g0 = p.gap(X, 0.0)
            if (g0 < -tol).any():
                k = int(np.argmin(g0))
                raise FEMError(
                    f"plane {p.name!r}: {int((g0 < -tol).sum())} nodes start inside it (node {k} "
                    f"by {-g0[k]:.3g} mm); move the plane's point to the body's surface or beyond"
                )
            if len(ids):
                g1 = p.gap(X[ids] + disp, 1.0)
                if (g1 < -tol).any():
                    k = int(np.argmin(g1))
                    raise FEMError(
                        f"plane {p.name!r} would cross {int((g1 < -tol).sum())} fixed/prescribed "
                        f"nodes (node {ids[k]} by {-g1[k]:.3g} mm at full travel): held nodes "
                        "cannot move out of its way and the elements between would invert. "
                        "Reduce the plane's travel, or fix only nodes the plates never reach "
                        "(e.g. a chest-wall face no taller than the final thickness)"
                    )


@dataclass(frozen=True)
class Result:
    """Solution of a :class:`Problem` (all arrays read-only).

    Attributes
    ----------
    displacement : (n, 3) float, mm
    load : float
        Load factor reached (1.0 when converged).
    converged : bool
    reactions : (n, 3) float, N
        Force the supports (fixed, prescribed, rollers, planes) exert on each node.
    boundary_forces : dict name -> (3,) float, N
        Sums of ``reactions`` over "fixed", "prescribed" and "rollers[i]".
    plane_forces : (p, 3) float, N
        Force each plane exerts on the body (along its normal; the paddle force is its norm).
    contact_nodes : (p, n) bool
        Active contact set per plane.
    contact_area_mm2 : (p,) float
        Deformed area of the boundary faces whose three nodes are all in contact.
    contact_pressure_kpa : (p, n) float
        ``contact_forces`` / the node's tributary area (0 off contact), kPa: a third of
        the area of each of its boundary triangles, projected on the plane, so a rim
        node's force is not divided by the fully-in-contact faces alone.
    contact_forces : (p, n) float, N
        Normal force each plane exerts on each node (compressive > 0, 0 off contact):
        the reactions with the recovered pressure in place of the raw one, scaled to the
        plane force (see :func:`_contact_forces`).  Summed, the plane force.
    J : (m,) float
        det F per tet.
    J_nodal : (n,) float
        Nodally averaged volume ratio (the one the volumetric energy uses).
    pressure_kpa : (m,) float
        Volumetric pressure per tet (positive in tension), kPa: the recovered (smoothed)
        pressure, the element mean of ``pressure_nodal_kpa`` (see :mod:`fem.recovery`).
    cauchy_stress : (m, 3, 3) float, kPa
        Deviatoric part from each tet's F plus ``pressure_kpa`` times the identity.
    pressure_nodal_kpa : (n,) float
        Recovered nodal pressure, kPa, from the raw element pressure
        (:func:`fem.recovery.recover_pressure`): Zienkiewicz–Zhu patch recovery at interior
        nodes, the L2 projection (consistent mass) onto continuous P1 fields at boundary
        nodes; free of the checkerboard of the raw field at ν → 0.5.
    pressure_nodal_raw_kpa : (n,) float
        Raw nodal pressure U'(J̄_a)/V_a that the nodal formulation solves with (element
        formulation: the volume-weighted nodal mean of the element pressures).  It
        oscillates between neighbouring nodes at ν ≥ 0.499 (checkerboard); kept for
        diagnostics.
    pressure_raw_kpa : (m,) float
        Raw element pressure: the element mean of ``pressure_nodal_raw_kpa`` (element
        formulation: U'(J)/V of the tet), i.e. the ``pressure_kpa`` of fem before the
        recovery.
    energy : float
        Stored energy, µJ (kPa·mm³).
    history : list of dict
        Per accepted or rejected step: ``load``, ``dload``, ``iterations``, ``residuals``
        (relative force norms per iteration), ``energies`` (relative energy norms),
        ``active`` (contact nodes per plane), ``time_s``, ``status``.
    state_path : str or None
        Where the last converged state was saved after a failure.
    wall_time_s : float
    linear_solver : str
    """

    displacement: np.ndarray
    load: float
    converged: bool
    reactions: np.ndarray
    boundary_forces: dict
    plane_forces: np.ndarray
    contact_nodes: np.ndarray
    contact_area_mm2: np.ndarray
    contact_pressure_kpa: np.ndarray
    J: np.ndarray
    J_nodal: np.ndarray
    pressure_kpa: np.ndarray
    cauchy_stress: np.ndarray
    energy: float
    history: list
    state_path: str | None
    wall_time_s: float
    linear_solver: str
    pressure_nodal_kpa: np.ndarray | None = None
    pressure_nodal_raw_kpa: np.ndarray | None = None
    pressure_raw_kpa: np.ndarray | None = None
    contact_forces: np.ndarray | None = None


class _System:
    """Precomputed element data and the evaluation of energy, residual and tangent."""

    def __init__(self, problem: Problem):
        self.problem = problem
        mesh = problem.mesh
        self.X = np.asarray(mesh.nodes)
        self.tets = np.asarray(mesh.tets)
        self.n, self.m = mesh.n_nodes, mesh.n_tets
        self.nodal = problem.volumetric == "nodal"
        self.dN, self.V = reference_gradients(self.X, self.tets)
        ids = np.asarray(mesh.material)
        keys = sorted(problem.materials)
        coef = np.array([problem.materials[k].coefficients() for k in keys], float)
        rho = np.array([problem.materials[k].density_kg_m3 for k in keys], float)
        lut = np.searchsorted(keys, ids)
        self.mu, self.coupled = coef[lut, 0], coef[lut, 1].astype(bool)
        self.kq, self.kl = coef[lut, 2], coef[lut, 3]
        self.pattern = Pattern(self.tets, self.n, augmented=self.nodal)
        if self.nodal:
            self.Va = self.pattern.nodal(self.V)
            self.wq = self.pattern.nodal(self.V * self.kq)
            self.wl = self.pattern.nodal(self.V * self.kl)
        fext = np.zeros((self.n, 3))
        if problem.gravity is not None:
            # ρ [kg/m³] g [m/s²] = N/m³ = 1e-9 N/mm³ = 1e-6 mN/mm³
            b = (rho[lut] * self.V * 1e-6)[:, None] * np.asarray(problem.gravity)[None, :]
            fext += self.pattern.vector(np.repeat(b[:, None, :] / 4.0, 4, axis=1))
        if problem.forces is not None:
            np.add.at(fext, problem.forces[0], problem.forces[1] * MN_PER_N)
        self.fext = fext
        self.L = float(np.ptp(self.X, axis=0).max())
        self.h = np.asarray(mesh.edge_length)
        self.force_scale = float(self.mu.max() * self.L**2)

    def evaluate(self, u, load, tangent=True, Jbar=None):
        """Energy, residual (n, 3) mN, matrix parts, and per-element/nodal state.

        With ``Jbar`` (n,) (nodal formulation only) the volumetric pressure and stiffness are
        taken from these independent nodal volume ratios (mixed Newton): ``rm`` is then the
        mixed residual and ``rc`` = v_a(u) − V_a·Jbar the volume mismatch, while ``r``,
        ``energy``, ``pe`` stay those of the displacement formulation."""
        x = self.X + u
        F = deformation_gradient(x, self.tets, self.dN)
        J = np.linalg.det(F)
        out = {"F": F, "J": J, "valid": bool((J > 0).all())}
        if not out["valid"]:
            return out
        v = self.V * J
        kv = None
        if self.nodal:
            Ja = self.pattern.nodal(v) / self.Va
            if not (Ja > 0).all():
                out["valid"] = False
                return out
            U, dU, d2U = volumetric_part(Ja, self.wq, self.wl)
            pa = dU / self.Va
            pe = pa[self.tets].mean(axis=1)
            out["Ja"], out["pa"] = Ja, pa
            pk = pe  # the pressure the tangent and the Newton residual use
            if Jbar is not None:
                if not (Jbar > 0).all():
                    out["valid"] = False
                    return out
                _, dUm, d2U = volumetric_part(Jbar, self.wq, self.wl)
                pk = (dUm / self.Va)[self.tets].mean(axis=1)
                out["rc"] = self.Va * (Ja - Jbar)
        else:
            U, dU, d2U = volumetric_part(J, self.V * self.kq, self.V * self.kl)
            pe = pk = dU / self.V
            out["Ja"] = self.pattern.nodal(v) / self.pattern.nodal(self.V)
            kv = d2U * J**2  # U''/V² · v²: the element's own volumetric stiffness
        W, f, K, h, J = element_kernels(
            F, self.dN, self.V, self.mu, self.coupled, tangent, pv=pk * v, kv=kv
        )
        fp, g = pressure_kernels(pe, v, h)
        if Jbar is not None and self.nodal:
            out["rm"] = self.pattern.vector(f + pressure_kernels(pk, v, h)[0]) - load * self.fext
            out["d2U"] = d2U
        fint = self.pattern.vector(f + fp)
        r = fint - load * self.fext
        energy = W.sum() + U.sum() - load * np.sum(self.fext * u)
        out.update(energy=float(energy), r=r, fint=fint, pe=pe, Pcoef=None)
        if tangent:
            if self.nodal:
                out["Bb"] = self.pattern.bblocks(g, 0.25)
                out["Dinv"] = self.Va**2 / d2U
            out["Kb"] = self.pattern.blocks(K)
        return out


def _basis(nrm: np.ndarray) -> np.ndarray:
    """(k, 3, 3) orthonormal frames whose first row is the unit normal (k, 3)."""
    a = np.eye(3)[np.argmin(np.abs(nrm), axis=1)]
    t1 = np.cross(nrm, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(nrm, t1)
    return np.stack([nrm, t1, t2], axis=1)


class _Constraints:
    """Static supports + the contact active set -> nodal frames, masks and targets."""

    def __init__(self, system: _System):
        self.s = system
        pb = system.problem
        n = system.n
        self.held = np.zeros(n, bool)
        self.held[pb.fixed] = True
        self.pres_ids = np.zeros(0, np.int64)
        self.pres_d = np.zeros((0, 3))
        if pb.prescribed is not None:
            self.pres_ids, self.pres_d = np.asarray(pb.prescribed[0]), np.asarray(pb.prescribed[1])
            self.held[self.pres_ids[~np.isnan(self.pres_d).any(axis=1)]] = True
        self.planes = pb.planes
        cand = np.zeros(n, bool)
        cand[np.asarray(pb.mesh.boundary_nodes)] = True
        cand[self.pres_ids] = False
        self.candidates = np.flatnonzero(cand & ~self.held)
        self.roller_rows = []  # (ids, normal)
        for ids, nrm in pb.rollers:
            ids = np.asarray(ids)
            self.roller_rows.append((ids[~self.held[ids]], np.asarray(nrm)))

    def build(self, active, load, u):
        """Nodal frames R (n, 3, 3), constrained local dofs (n, 3) and their targets (n, 3)."""
        s = self.s
        n = s.n
        R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        cons = np.zeros((n, 3), bool)
        target = np.zeros((n, 3))
        fixed = np.asarray(s.problem.fixed)
        cons[fixed] = True
        pm = ~np.isnan(self.pres_d)
        cons[self.pres_ids] |= pm
        target[self.pres_ids] = np.where(pm, load * np.nan_to_num(self.pres_d), 0.0)
        rows_n, rows_d, rows_t = [], [], []
        for ids, nrm in self.roller_rows:
            rows_n.append(ids)
            rows_d.append(np.broadcast_to(nrm, (len(ids), 3)))
            rows_t.append(np.zeros(len(ids)))
        for p, act in zip(self.planes, active, strict=True):
            ids = np.flatnonzero(act)
            rows_n.append(ids)
            rows_d.append(np.broadcast_to(np.asarray(p.normal), (len(ids), 3)))
            rows_t.append(p.offset(s.X[ids], load))
        if rows_n:
            nid = np.concatenate(rows_n)
            dirs = np.concatenate(rows_d)
            tv = np.concatenate(rows_t)
        else:
            nid = np.zeros(0, np.int64)
        rotated = np.zeros(n, bool)
        if len(nid):
            cnt = np.bincount(nid, minlength=n)
            single = cnt[nid] == 1
            # one constraint direction
            ni, di, ti = nid[single], dirs[single], tv[single]
            ax = np.abs(di).max(axis=1) > 1 - 1e-12
            k = np.argmax(np.abs(di), axis=1)
            a_n, a_k = ni[ax], k[ax]
            cons[a_n, a_k] = True
            target[a_n, a_k] = ti[ax] / di[ax, a_k]
            o = ~ax
            if o.any():
                R[ni[o]] = _basis(di[o])
                cons[ni[o], 0] = True
                target[ni[o], 0] = ti[o]
                rotated[ni[o]] = True
            # several directions at one node (e.g. roller + plate): Gram-Schmidt, small loop
            for node in np.unique(nid[~single]):
                sel = nid == node
                basis, tt = [], []
                for d, t in zip(dirs[sel], tv[sel], strict=True):
                    # constraint d·u = t; project out earlier directions
                    w, c = d.copy(), t
                    for b_, tb in zip(basis, tt, strict=True):
                        w, c = w - (w @ b_) * b_, c - (d @ b_) * tb
                    ln = np.linalg.norm(w)
                    if ln > 1e-8:
                        basis.append(w / ln)
                        tt.append(c / ln)
                if len(basis) == 3:
                    Rn = np.array(basis)
                else:
                    Rn = _basis(basis[0][None])[0] if len(basis) == 1 else None
                    if Rn is None:
                        Rn = np.array([basis[0], basis[1], np.cross(basis[0], basis[1])])
                R[node] = Rn
                cons[node, : len(basis)] = True
                target[node, : len(basis)] = tt
                rotated[node] = True
        return R, rotated, cons, target


def _rotate(ev, R, rotated, pattern):
    """Express residual and matrix blocks in the nodal frames (in place on copies)."""
    r = np.einsum("nij,nj->ni", R, ev["r"]) if rotated.any() else ev["r"]
    out = {"r": r}
    if "Kb" in ev:
        Kb, Bb = ev["Kb"], ev.get("Bb")
        if rotated.any():
            blk = np.flatnonzero(rotated[pattern.brow] | rotated[pattern.bcol])
            Kb = Kb.copy()
            Kb[blk] = np.einsum(
                "bij,bjk,blk->bil", R[pattern.brow[blk]], Kb[blk], R[pattern.bcol[blk]]
            )
            if Bb is not None:
                Bb = Bb.copy()
                Bb[blk] = np.einsum("bij,bj->bi", R[pattern.bcol[blk]], Bb[blk])
        out["Kb"], out["Bb"] = Kb, Bb
    return out


def _contact_forces(system, x, react_mn, active, ps, pe, faces):
    """Per plane: normal contact forces (N) from the recovered stress, pressures, areas, sets.

    The equilibrium reactions of the contact nodes carry the volumetric pressure the
    solution was found with, p̄ (the element mean of the raw nodal-J̄ pressure); at ν ≥
    0.499 its checkerboard mode is reacted by the plates and puts a mesh-dependent spike on
    the contact edge, growing with refinement (benchmarks/fem_contact_convergence.py).  The
    contact forces here are the reactions with the recovered element pressure ``ps`` in
    place of ``pe``: f_a + Σ_e (ps − pe)_e v_e ∇N_a (current volumes and gradients), scaled
    per plane so that their normal sum is the equilibrium plate force.  The solution and
    ``reactions`` are not touched.
    """
    n = system.n
    grad, vol = reference_gradients(x, system.tets)
    df = ((ps - pe) * vol)[:, None, None] * grad  # (m, 4, 3) mN
    t = system.tets.ravel()
    dfn = np.stack([np.bincount(t, df[:, :, k].ravel(), n) for k in range(3)], axis=1)
    P = len(system.problem.planes)
    cforce = np.zeros((P, n))
    cpress = np.zeros((P, n))
    carea = np.zeros(P)
    cn = np.zeros((P, n), bool)
    for i, (p, act) in enumerate(zip(system.problem.planes, active, strict=True)):
        nrm = np.asarray(p.normal)
        lam = react_mn[act] @ nrm  # mN, compressive > 0
        lam_r = (react_mn[act] + dfn[act]) @ nrm
        if lam_r.sum() > 0:
            lam_r *= lam.sum() / lam_r.sum()
        else:  # no net compression to share out: keep the equilibrium reactions
            lam_r = lam
        # contact area: boundary faces with all three nodes in contact (exact on a flat plane)
        carea[i] = tributary_areas(x, faces[act[faces].all(axis=1)]).sum()
        # a node's tributary area: a third of each of its boundary triangles, projected on
        # the plane (rim nodes keep the triangles that leave the plate, so their force is
        # not divided by too little area; a steep wall adds nothing)
        a_face = 0.5 * np.abs(
            np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]) @ nrm
        )
        a_node = np.bincount(faces.ravel(), np.repeat(a_face / 3.0, 3), n)[act]
        cpress[i, act] = np.where(a_node > 0, lam_r / np.maximum(a_node, 1e-300), 0.0)  # kPa
        cforce[i, act] = lam_r / MN_PER_N
        cn[i] = act
    return cforce, cpress, carea, cn


def _result(system, cons_obj, u, load, active, ev, history, converged, state_path, t0, lin):
    pb = system.problem
    x = system.X + u
    n = system.n
    react_mn = ev["r"] if ev is not None and "r" in ev else np.zeros((n, 3))
    # external loads balance internal forces on free dofs; reactions live on supports only
    sup = np.zeros(n, bool)
    sup[np.asarray(pb.fixed)] = True
    sup[cons_obj.pres_ids] = True
    for ids, _ in cons_obj.roller_rows:
        sup[ids] = True
    for act in active:
        sup |= act
    react = np.where(sup[:, None], react_mn, 0.0) / MN_PER_N
    bforces = {"fixed": react[np.asarray(pb.fixed)].sum(axis=0)}
    if pb.prescribed is not None:
        bforces["prescribed"] = react[cons_obj.pres_ids].sum(axis=0)
    for i, (ids, _) in enumerate(pb.rollers):
        bforces[f"rollers[{i}]"] = react[np.asarray(ids)].sum(axis=0)
    faces = np.asarray(pb.mesh.boundary_faces)
    P = len(pb.planes)
    pf = np.zeros((P, 3))
    for i, (p, act) in enumerate(zip(pb.planes, active, strict=True)):
        nrm = np.asarray(p.normal)
        pf[i] = (react_mn[act] @ nrm).sum() * nrm / MN_PER_N
    F = deformation_gradient(x, system.tets, system.dN)
    J = np.linalg.det(F)
    from .material import element_part

    _, al, be, *_ = element_part(F, system.mu, system.coupled)
    pe = ev["pe"] if ev is not None and "pe" in ev else np.zeros(system.m)
    # stable pressure by post-processing (fem.recovery): the solution is not touched
    where = {"nodes": system.X, "boundary": pb.mesh.boundary_nodes}
    if ev is not None and "pa" in ev:
        pn_raw = ev["pa"]
        pn, ps = recover_pressure(system.tets, system.V, n, p_nodal=pn_raw, **where)
    else:
        pn_raw = nodal_projection(pe, system.tets, system.V, n)
        pn, ps = recover_pressure(system.tets, system.V, n, p_elem=pe, **where)
    cforce, cpress, carea, cn = _contact_forces(system, x, react_mn, active, ps, pe, faces)
    FFt = np.einsum("mij,mkj->mik", F, F)
    sig = (system.mu / J)[:, None, None] * (
        al[:, None, None] * FFt + be[:, None, None] * np.eye(3)
    ) + ps[:, None, None] * np.eye(3)
    Ja = ev["Ja"] if ev is not None and "Ja" in ev else np.ones(n)
    return Result(
        displacement=_ro(u),
        load=float(load),
        converged=bool(converged),
        reactions=_ro(react),
        boundary_forces={k: _ro(v) for k, v in bforces.items()},
        plane_forces=_ro(pf),
        contact_nodes=_ro(cn),
        contact_area_mm2=_ro(carea),
        contact_pressure_kpa=_ro(cpress),
        contact_forces=_ro(cforce),
        J=_ro(J),
        J_nodal=_ro(Ja),
        pressure_kpa=_ro(ps),
        cauchy_stress=_ro(sig),
        energy=float(ev["energy"]) if ev is not None and "energy" in ev else 0.0,
        history=list(history),
        state_path=state_path,
        wall_time_s=time.perf_counter() - t0,
        linear_solver=lin.name,
        pressure_nodal_kpa=_ro(pn),
        pressure_nodal_raw_kpa=_ro(pn_raw),
        pressure_raw_kpa=_ro(pe),
    )


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


_SWITCHES = ("line_search", "predictor", "mixed")  # the bool fields of NewtonOptions


@dataclass(frozen=True)
class NewtonOptions:
    """Settings of the Newton iteration and the adaptive load stepping of :func:`solve`.

    The load factor runs 0 → 1 and is dimensionless, so are all step sizes and tolerances
    here (tolerances are relative to the force and energy scales of the step).

    Parameters
    ----------
    steps : int
        Initial number of equal load steps: the first step is 1/steps (≥ 1).
    max_steps : int
        Most step attempts, accepted and cut back, before the solve gives up (≥ 1).
    min_dload : float
        Smallest load step, in load-factor units; a cut below it ends the solve (> 0).
    max_dload : float or None
        Largest load step the growth may reach (> 0); None: 2/steps.
    max_iter : int
        Newton iterations per step before the step is cut back (≥ 1).
    easy_iterations : int
        A step that converges in at most this many iterations grows the next by
        ``grow_factor`` (≥ 0).
    tol : float
        Force tolerance (> 0): ‖r_free‖ ≤ tol · ‖f_int‖, f_int including the support
        reactions.
    energy_tol : float
        Energy tolerance (> 0): |Δu·r| ≤ energy_tol · its largest value in the step.
    cut_factor : float
        A failed step is retried with its load step times this, in (0, 1).
    grow_factor : float
        Growth of the load step after an easy step (≥ 1).
    line_search : bool
        Backtrack when the residual grows a thousandfold (an element about to invert is
        always backtracked).
    predictor : bool
        Start each step from the last increment extrapolated to the new load.
    mixed : bool
        Nodal formulation only: Newton on displacements *and* independent nodal volume
        ratios J̄ (pressure p = U'(J̄)/V), i.e. the augmented system with its second block
        row's residual v(u) − V·J̄ kept instead of p recomputed from u each iterate.  Same
        solution (the step converges only when the displacement formulation's residual is
        below ``tol`` too) but far fewer iterations at ν ≥ 0.499: the linearized volume
        error of a large step no longer becomes a κ-sized pressure.  With it, tensile contact
        nodes are released after every iteration (semi-smooth active set) until a released
        node re-enters, then only near equilibrium.  ``False``: displacement-only Newton and
        the conservative release (the earlier behaviour, kept for comparison).

    Raises
    ------
    FEMError
        For a value out of range or of the wrong type; the message names the option.
    """

    steps: int = 10
    max_steps: int = 200
    min_dload: float = 1e-4
    max_dload: float | None = None
    max_iter: int = 25
    easy_iterations: int = 5
    tol: float = 1e-8
    energy_tol: float = 1e-12
    cut_factor: float = 0.5
    grow_factor: float = 1.5
    line_search: bool = True
    predictor: bool = True
    mixed: bool = True

    def __post_init__(self):
        checks = [
            ("steps", _is_int(self.steps) and self.steps >= 1, "an integer ≥ 1"),
            ("max_steps", _is_int(self.max_steps) and self.max_steps >= 1, "an integer ≥ 1"),
            ("max_iter", _is_int(self.max_iter) and self.max_iter >= 1, "an integer ≥ 1"),
            (
                "easy_iterations",
                _is_int(self.easy_iterations) and self.easy_iterations >= 0,
                "an integer ≥ 0",
            ),
            ("min_dload", _is_real(self.min_dload) and self.min_dload > 0, "a number > 0"),
            (
                "max_dload",
                self.max_dload is None or (_is_real(self.max_dload) and self.max_dload > 0),
                "None or a number > 0",
            ),
            ("tol", _is_real(self.tol) and self.tol > 0, "a number > 0"),
            ("energy_tol", _is_real(self.energy_tol) and self.energy_tol > 0, "a number > 0"),
            (
                "cut_factor",
                _is_real(self.cut_factor) and 0 < self.cut_factor < 1,
                "a number in (0, 1)",
            ),
            ("grow_factor", _is_real(self.grow_factor) and self.grow_factor >= 1, "a number ≥ 1"),
        ]
        checks += [
            (k, isinstance(getattr(self, k), bool | np.bool_), "True or False") for k in _SWITCHES
        ]
        for name, ok, need in checks:
            if not ok:
                raise FEMError(f"NewtonOptions.{name} must be {need}, got {getattr(self, name)!r}")

    @property
    def dload_limit(self) -> float:
        """Largest load step: ``max_dload``, or 2/steps when it is None."""
        return 2.0 / self.steps if self.max_dload is None else self.max_dload


class _StepFailed(Exception):
    """A load step that did not converge; ``residuals`` are its relative force norms."""

    def __init__(self, message: str, residuals=()):
        super().__init__(message)
        self.residuals = list(residuals)


@dataclass(frozen=True)
class _State:
    """A converged state: load factor, displacement (n, 3) mm, contact sets p × (n,) bool,
    the evaluation there (see :meth:`_System.evaluate`) and the nodal J̄ (n,) or None."""

    load: float
    u: np.ndarray
    active: list
    ev: dict
    Jb: np.ndarray | None = None


def _update_active(
    planes, candidates, gap_tol, x, load, active, r=None, ref=1.0, *, touch=False, release=True
):
    """Contact sets after adding penetrating candidates and releasing tensile contact nodes.

    Parameters
    ----------
    planes : sequence of RigidPlane
        The p planes.
    candidates : (k,) int
        Nodes that may come into contact.
    gap_tol : (n,) float, mm
        Penetration tolerated at an inactive node; with ``touch`` a node within it of the
        plane (from either side) is added too.
    x : (n, 3) float, mm
        Deformed positions.
    load : float
        Load factor (where the planes are).
    active : sequence of p (n,) bool
        Current sets; not modified.
    r : (n, 3) float, mN, or None
        Residual in global axes: r·normal is a contact node's normal force, compressive
        > 0.  None: add only.
    ref : float, mN
        Force scale: a node is released when r·normal < −1e-10 · ref.
    release : bool
        Whether tensile nodes are released.

    Returns
    -------
    active : list of p (n,) bool
    changed : bool
        Whether any node was added or released.
    """
    changed = False
    new = []
    for p, a in zip(planes, active, strict=True):
        a = a.copy()
        c = candidates
        g = p.gap(x[c], load)
        add = c[(g < (gap_tol[c] if touch else -gap_tol[c])) & ~a[c]]
        if r is not None and release:
            ids = np.flatnonzero(a)
            lam = r[ids] @ np.asarray(p.normal)
            rel = ids[lam < -1e-10 * ref]
        else:
            rel = np.zeros(0, np.int64)
        if len(add) or len(rel):
            changed = True
        a[add] = True
        a[rel] = False
        new.append(a)
    return new, changed


def _track_released(active, previous, released):
    """Accumulate the nodes released from contact, per plane.

    ``active``, ``previous`` and ``released`` are p (n,) bool each.  Returns the updated
    released sets and whether a node released earlier came back (the set cycles, so the
    step should fall back to releasing only near equilibrium).
    """
    cycled = False
    out = []
    for a, b, rl in zip(active, previous, released, strict=True):
        cycled = cycled or bool((a & ~b & rl).any())
        out.append(rl | (b & ~a))
    return out, cycled


def _linearized(ev):
    """The evaluation with the residual Newton linearizes: the mixed one when J̄ is
    independent (``ev["rm"]``), else the displacement formulation's."""
    return {**ev, "r": ev["rm"]} if "rm" in ev else ev


def _in_frames(v, R, rotated):
    """(n, 3) vectors expressed in the nodal frames R (n, 3, 3); unchanged if none rotates."""
    return np.einsum("nij,nj->ni", R, v) if rotated.any() else v


def _free_norm(r, free):
    """2-norm of r (n, 3) over the free local dofs ``free`` (n, 3) bool."""
    return np.linalg.norm(np.where(free, r, 0.0))


def _free_residual(ev, R, rotated, free):
    """Norm mN of the Newton residual on the free dofs in the nodal frames."""
    return _free_norm(_in_frames(_linearized(ev)["r"], R, rotated), free)


def _reference_force(system, ev, load):
    """Force scale mN of the relative residual: ‖f_int‖ (reactions included), the external
    load, or a floor (so an unloaded step does not divide by zero)."""
    return max(
        np.linalg.norm(ev["fint"]),
        np.linalg.norm(load * system.fext),
        1e-12 * system.force_scale,
    )


def _along(Jb, dJb, t):
    """J̄ + t ΔJ̄ (n,), or None in the displacement-only Newton."""
    return None if Jb is None else Jb + t * dJb


def _trial(system, u, du, Jb, dJb, load, t):
    """Evaluation without tangent at u + t Δu (and J̄ + t ΔJ̄)."""
    return system.evaluate(u + t * du, load, tangent=False, Jbar=_along(Jb, dJb, t))


def _extrapolate(u, u_prev, dload, dload_prev):
    """Predictor (n, 3) mm: the last converged increment u − u_prev (over ``dload_prev``)
    scaled to the new load step ``dload``."""
    return u + (dload / dload_prev) * (u - u_prev)


def _start_point(system, cons, load, start, u_pred, gap_tol):
    """First iterate of a load step and its contact sets.

    Starts from ``u_pred`` (n, 3) mm (or the converged ``start.u``); a predictor that
    inverts an element is halved, then dropped.  Nodes touching or penetrating a plane
    there join the contact sets.  Returns (u, active, changed, evaluation with tangent).
    """
    s = system
    planes = s.problem.planes
    u0 = start.u
    u = u0.copy() if u_pred is None else u_pred.copy()
    ev = s.evaluate(u, load, tangent=True, Jbar=start.Jb)
    if not ev["valid"] and u_pred is not None:  # extrapolation went too far: shorten it
        for w in (0.5, 0.0):
            u = u0 + w * (u_pred - u0)
            ev = s.evaluate(u, load, tangent=True, Jbar=start.Jb)
            if ev["valid"]:
                break
    if not ev["valid"]:
        raise _StepFailed("inverted element at the start of the step")
    act, changed = _update_active(
        planes, cons.candidates, gap_tol, s.X + u, load, start.active, touch=True
    )
    return u, act, changed, ev


def _constrained_system(pattern, loc, ev, cons, delta, cons_max, mixed):
    """Newton matrix and right-hand side with the constrained local dofs eliminated.

    Parameters
    ----------
    pattern : Pattern
    loc : dict
        Residual ``r`` (n, 3) mN and blocks ``Kb``, ``Bb`` in the nodal frames.
    ev : dict
        The evaluation (``Dinv``, and ``rc`` (n,) mm³ when ``mixed``).
    cons : (n, 3) bool
        Constrained local dofs.
    delta : (n, 3) float, mm
        Their required increments (0 elsewhere); ``cons_max`` = max |delta|.
    mixed : bool
        Whether J̄ is independent (second block row's residual −r_c).

    Returns
    -------
    data : (nnz,) float
        Upper-triangle CSR data with constrained rows/columns replaced by a scaled identity.
    rhs : (size,) float
    constrained : (size,) bool
    """
    n = len(cons)
    data = pattern.csr_data(loc["Kb"], loc.get("Bb"), ev.get("Dinv"))
    cu = np.zeros(pattern.size, bool)
    cu[: 3 * n] = cons.ravel()
    dvec = np.zeros(pattern.size)
    dvec[: 3 * n] = delta.ravel()
    rhs = np.zeros(pattern.size)
    rhs[: 3 * n] = -loc["r"].ravel()
    if mixed:
        rhs[3 * n :] = -ev["rc"]
    if cons_max > 0:  # move the known increments to the right-hand side
        rhs -= pattern.sym_matvec(data, dvec)
    # the identity rows get the matrix's own scale so that the pivots stay balanced
    scale = float(np.mean(np.abs(data[pattern.diag[: 3 * n]])))
    rhs[cu] = scale * dvec[cu]
    return pattern.constrain(data, cu, scale), rhs, cu


def _pressure_increment(pattern, data, xsol, rhs, Dinv, Va, rc):
    """Nodal ΔJ̄ (n,) and the pressure's share Δp·r_c of the step's work.

    From the second block row B Δu − D⁻¹ Δp = −r_c, independent of the linear solver (CG
    back-ends return Δu only): Δp from Δu, then ΔJ̄ = D⁻¹ Δp / V_a.  ``Dinv``, ``Va`` (mm³)
    and ``rc`` (mm³) are (n,); ``data`` and ``rhs`` those of :func:`_constrained_system`.
    """
    n3 = 3 * len(Dinv)
    z = np.zeros(pattern.size)
    z[:n3] = xsol[:n3]
    dp = (pattern.sym_matvec(data, z)[n3:] - rhs[n3:]) / Dinv
    return Dinv * dp / Va, float(dp @ rc)


def _newton_direction(system, lin, loc, ev, R, rotated, cons, delta, cons_max, fr, u, mixed):
    """Solve one Newton system.

    Parameters: the evaluation ``ev`` and its rotated parts ``loc`` (see
    :func:`_constrained_system`), nodal frames R (n, 3, 3) with ``rotated`` (n,) bool,
    constrained local dofs ``cons`` (n, 3) and their increments ``delta`` (n, 3) mm, the
    relative residual ``fr`` (sets the inexact solver's forcing term), the iterate u (n, 3)
    mm.

    Returns
    -------
    du : (n, 3) float, mm
        Increment in global axes.
    dJb : (n,) float or None
        Increment of the independent nodal volume ratios (``mixed`` only).
    work : float, µJ
        Δu·r over the free dofs (+ Δp·r_c): the energy norm of the step.
    """
    s, pat, n = system, system.pattern, system.n
    datac, rhs, cu = _constrained_system(pat, loc, ev, cons, delta, cons_max, mixed)
    try:
        # inexact Newton: a solver that can (PARDISO reusing a factorization) stops at a
        # forcing term proportional to the residual, which keeps the convergence quadratic
        # (Eisenstat & Walker 1996, choice η ~ ‖r‖)
        rtol = float(np.clip(1e-2 * fr, 1e-12, 1e-4))
        xsol = lin.solve(datac, rhs, {"x": s.X + u, "R": R, "cons": cu, "rtol": rtol})
    except (np.linalg.LinAlgError, RuntimeError) as e:
        raise _StepFailed(f"linear solve failed: {e}") from e
    if not np.isfinite(xsol).all():
        raise _StepFailed("linear solve returned NaN")
    dloc = xsol[: 3 * n].reshape(n, 3)
    du = np.einsum("nji,nj->ni", R, dloc) if rotated.any() else dloc
    work = float(np.sum(np.where(~cons, dloc * loc["r"], 0.0)))
    dJb = None
    if mixed:
        dJb, dwork = _pressure_increment(pat, datac, xsol, rhs, ev["Dinv"], s.Va, ev["rc"])
        work += dwork
    return du, dJb, work


def _contact_step_limit(planes, active, candidates, x, du, h, load, depth=0.2, eta_min=0.05):
    """Step length that lets no free candidate enter a plane deeper than ``depth`` · h.

    Nodes then join the contact set with small corrections instead of being pushed back
    through their neighbours.

    Parameters
    ----------
    planes : sequence of RigidPlane
    active : sequence of (n,) bool
        Contact sets (their nodes are constrained, so not limited).
    candidates : (k,) int
        Nodes that may come into contact.
    x, du : (k, 3) float, mm
        The candidates' positions and Newton increments.
    h : (k,) float, mm
        Their edge lengths.
    load : float
        Load factor.
    depth, eta_min : float
        Allowed depth per iteration (edge lengths) and the smallest step length returned.

    Returns
    -------
    eta : float in [eta_min, 1]
    """
    eta = 1.0
    lim = -depth * h
    for p, a in zip(planes, active, strict=True):
        free_c = ~a[candidates]
        g0 = p.gap(x, load)
        dg = du @ np.asarray(p.normal)
        hit = free_c & (g0 + dg < lim) & (dg < 0) & (g0 > lim)
        if hit.any():
            eta = min(eta, float(np.min((lim[hit] - g0[hit]) / dg[hit])))
    return max(eta, eta_min)


def _accept_step(
    evaluate, rnorm, eta, r_now, search=True, max_halvings=8, growth=1e3, max_backtracks=4
):
    """Step length along the Newton direction and the evaluation there.

    The step is halved while an element inverts (more than ``max_halvings`` halvings: the
    step fails).  Then, with ``search``, it is halved (at most ``max_backtracks`` times)
    while the residual exceeds ``growth`` times the current one: a safeguard only —
    nearly incompressible Newton steps often raise the potential at first (second-order
    volume error times κ) yet converge quadratically, so the full step is usually kept.

    Parameters
    ----------
    evaluate : callable(float) -> dict
        Evaluation at step length t (``"valid"``: no inverted element).
    rnorm : callable(dict) -> float
        Residual norm of an evaluation, mN.
    eta : float
        Initial step length.
    r_now : float
        Residual norm at the current iterate, mN.

    Returns
    -------
    eta : float
    ev : dict
        ``evaluate(eta)``.
    """
    tries = 0
    while True:
        ev = evaluate(eta)
        if ev["valid"]:
            break
        eta *= 0.5
        tries += 1
        if tries > max_halvings:
            raise _StepFailed("an element inverts along the Newton direction")
    if search:
        for _ in range(max_backtracks):
            if rnorm(ev) <= growth * r_now:
                break
            evn = evaluate(0.5 * eta)
            if not evn["valid"]:
                break
            eta, ev = 0.5 * eta, evn
    return eta, ev


def _stagnates(residuals) -> bool:
    """After 9 iterations: the last four residuals are not below half the four before."""
    return len(residuals) >= 9 and min(residuals[-4:]) > 0.5 * max(residuals[-8:-4])


def _newton(system, cons, lin, load, start, u_pred, *, opts, semismooth):
    """Newton iteration of one load step, from the converged ``start`` to ``load``.

    Parameters
    ----------
    system : _System
    cons : _Constraints
    lin : linear solver (see :func:`fem.linear.make_linear_solver`)
    load : float
        Target load factor.
    start : _State
        Last converged state (its ``Jb`` is None for the displacement-only Newton).
    u_pred : (n, 3) float, mm, or None
        Predicted displacement at ``load``.
    opts : NewtonOptions
    semismooth : bool
        Release tensile contact nodes after every iteration until a released node comes
        back (meaningful with the mixed Newton's early reactions); else only near
        equilibrium.

    Returns
    -------
    state : _State
        The converged state at ``load``.
    iterations : int
        Newton iterations (linear solves).
    residuals, energies : list of float
        Relative force norm per iteration and relative energy norm per linear solve.

    Raises
    ------
    _StepFailed
        Divergence, stagnation, an inverted element, a failed linear solve, or no
        convergence in ``opts.max_iter`` iterations.
    """
    s, pat, n = system, system.pattern, system.n
    planes, cand = s.problem.planes, cons.candidates
    gap_tol = 1e-6 * s.h  # (n,) mm: penetration allowed at inactive nodes
    u, act, changed0, ev = _start_point(s, cons, load, start, u_pred, gap_tol)
    Jb = None if start.Jb is None else start.Jb.copy()
    cautious = not semismooth
    released = [np.zeros(n, bool) for _ in act]
    residuals, energies = [], []
    e0 = None
    for it in range(opts.max_iter):
        R, rot, c, tgt = cons.build(act, load, u)
        free = ~c
        delta = np.where(c, tgt - _in_frames(u, R, rot), 0.0)
        cons_max = np.abs(delta).max() if delta.size else 0.0
        ref = _reference_force(s, ev, load)
        r_now = _free_residual(ev, R, rot, free)
        fr = fr_newton = r_now / ref
        if Jb is not None:  # the displacement formulation's residual must converge too
            fr = max(fr, _free_norm(_in_frames(ev["r"], R, rot), free) / ref)
        residuals.append(float(fr))
        if not np.isfinite(fr) or fr > 1e8:
            raise _StepFailed(f"residual diverged ({fr:.3g})")
        e_ok = not energies or energies[-1] <= opts.energy_tol
        if fr <= opts.tol and cons_max <= 1e-10 * s.L and e_ok and (it > 0 or not changed0):
            return _State(load, u, act, ev, Jb), it, residuals, energies
        if "Kb" not in ev:
            ev = s.evaluate(u, load, tangent=True, Jbar=Jb)
        loc = _rotate(_linearized(ev), R, rot, pat)
        du, dJb, work = _newton_direction(
            s, lin, loc, ev, R, rot, c, delta, cons_max, fr_newton, u, Jb is not None
        )
        # energy norm relative to the largest so far in the step, at least the work of a
        # residual at tolerance over the body size (so a step that starts converged stays so)
        en = abs(work)
        e0 = max(en, opts.tol * ref * s.L) if e0 is None else max(e0, en)
        energies.append(en / e0)
        eta = _contact_step_limit(planes, act, cand, s.X[cand] + u[cand], du[cand], s.h[cand], load)
        # (no residual safeguard while a constraint increment is applied: the free-dof
        # residual alone does not measure that step)
        eta, ev = _accept_step(
            partial(_trial, s, u, du, Jb, dJb, load),
            partial(_free_residual, R=R, rotated=rot, free=free),
            eta,
            r_now,
            search=opts.line_search and cons_max <= 1e-10 * s.L,
        )
        u = u + eta * du
        Jb = _along(Jb, dJb, eta)
        # tensile contact nodes are released near equilibrium only, where reactions mean
        # something, unless semi-smooth (releasing on early iterates makes the set flip-flop)
        r_new = _free_residual(ev, R, rot, free) / ref
        act_old = act
        act, changed = _update_active(
            planes,
            cand,
            gap_tol,
            s.X + u,
            load,
            act,
            _linearized(ev)["r"],
            ref,
            release=not cautious or r_new < 1e-3,
        )
        released, cycled = _track_released(act, act_old, released)
        cautious = cautious or cycled
        if _stagnates(residuals):
            raise _StepFailed("Newton stagnates", residuals)
        if changed:
            energies[-1] = max(energies[-1], 1.0)  # force another iteration
    raise _StepFailed(f"no convergence in {opts.max_iter} iterations", residuals)


def _step_entry(state, dload, iterations, residuals, energies, time_s, factorizations, planes):
    """History entry of a converged step (forces in N, compressive > 0; offsets in mm)."""
    return dict(
        load=state.load,
        dload=dload,
        iterations=iterations,
        residuals=residuals,
        energies=energies,
        active=[int(a.sum()) for a in state.active],
        time_s=time_s,
        factorizations=factorizations,
        status="converged",
        plane_forces=[
            float((state.ev["r"][a] @ np.asarray(p.normal)).sum()) / MN_PER_N
            for p, a in zip(planes, state.active, strict=True)
        ],
        plane_offsets=[float(state.load * np.dot(p.travel, p.normal)) for p in planes],
    )


def _drive(step, start, opts, planes=(), factorizations=lambda: 0, progress=None, stop=None):
    """Adaptive load stepping from ``start.load`` to 1, cutting failed steps.

    A failed step is retried with its load step times ``opts.cut_factor``; an easy one
    (≤ ``opts.easy_iterations``) grows the next by ``opts.grow_factor``, up to
    ``opts.dload_limit``.

    Parameters
    ----------
    step : callable(load, state, u_pred) -> (state, iterations, residuals, energies)
        One load step's Newton iteration (:func:`_newton`); raises ``_StepFailed``.
    start : _State
    opts : NewtonOptions
    planes : sequence of RigidPlane
        For the plane forces and offsets of the history entries.
    factorizations : callable() -> int
        The linear solver's factorization count so far.
    progress, stop : callable(dict) or None
        As in :func:`solve`.

    Returns
    -------
    state : _State
        The last converged state.
    history : list of dict
    failure : str or None
        Why the load could not be reached.
    """
    state, history = start, []
    dload = 1.0 / opts.steps
    attempts = 0
    u_prev, dload_prev = None, 0.0
    while state.load < 1.0 - 1e-12:
        dload = min(dload, 1.0 - state.load)
        attempts += 1
        if attempts > opts.max_steps:
            return state, history, f"gave up after {opts.max_steps} step attempts"
        ts = time.perf_counter()
        pred = None
        if opts.predictor and u_prev is not None and dload_prev > 0:
            pred = _extrapolate(state.u, u_prev, dload, dload_prev)
        try:
            new, its, res, ens = step(state.load + dload, state, pred)
        except _StepFailed as e:
            entry = dict(
                load=state.load + dload,
                dload=dload,
                iterations=None,
                status=f"cut: {e}",
                residuals=list(e.residuals),
                time_s=time.perf_counter() - ts,
            )
            history.append(entry)
            if progress:
                progress(entry)
            dload *= opts.cut_factor
            if dload < opts.min_dload:
                return state, history, f"step size fell below min_dload={opts.min_dload} ({e})"
            continue
        u_prev, dload_prev = state.u, dload
        state = new
        entry = _step_entry(
            state, dload, its, res, ens, time.perf_counter() - ts, factorizations(), planes
        )
        history.append(entry)
        if progress:
            progress(entry)
        if stop is not None and stop(entry):
            break
        if its <= opts.easy_iterations:
            dload = min(dload * opts.grow_factor, opts.dload_limit)
    return state, history, None


def _fail(message, system, cons, state, history, checkpoint, t0, lin):
    """Save the last converged state and raise :class:`FEMError` naming the file."""
    path = checkpoint
    if path is None:
        fd, path = tempfile.mkstemp(prefix="fem_state_", suffix=".npz")
        os.close(fd)
    res = _result(
        system,
        cons,
        state.u,
        state.load,
        state.active,
        state.ev,
        history,
        False,
        str(path),
        t0,
        lin,
    )
    save_state(path, res)
    raise FEMError(
        f"{message} at load {state.load:.4g}; last converged state saved to {path}",
        result=res,
        state_path=str(path),
    )


def _newton_options(options, settings):
    """``options`` (NewtonOptions or None) with the keyword ``settings`` applied."""
    names = [f.name for f in fields(NewtonOptions)]
    unknown = sorted(set(settings) - set(names))
    if unknown:
        raise TypeError(
            f"solve() got unexpected keyword arguments {unknown}; "
            f"the Newton settings are {', '.join(names)}"
        )
    if options is None:
        return NewtonOptions(**settings)
    if not isinstance(options, NewtonOptions):
        raise TypeError(f"options must be a fem.NewtonOptions, got {type(options).__name__}")
    return replace(options, **settings)


def solve(
    problem: Problem,
    *,
    options: NewtonOptions | None = None,
    linear: str = "auto",
    progress: Callable[[dict], None] | None = None,
    checkpoint: str | os.PathLike | None = None,
    stop: Callable[[dict], bool] | None = None,
    **settings,
) -> Result:
    """Solve ``problem`` by Newton–Raphson with line search and adaptive load steps.

    Parameters
    ----------
    problem : Problem
    options : NewtonOptions or None
        Newton and load-stepping settings (default ``NewtonOptions()``).
    **settings
        Any :class:`NewtonOptions` field as a keyword (``steps``, ``max_steps``,
        ``min_dload``, ``max_dload``, ``max_iter``, ``easy_iterations``, ``tol``,
        ``energy_tol``, ``cut_factor``, ``grow_factor``, ``line_search``, ``predictor``,
        ``mixed``); given with ``options``, they override its values.
    linear : {"auto", "direct", "pardiso", "scipy", "cg"}
        Linear solver (see :func:`fem.linear.make_linear_solver`).
    progress : callable(dict) or None
        Called with each step's history entry.  A converged step's entry holds
        ``plane_forces`` ((p,) N, compressive > 0: the normal contact force on each plane)
        and ``plane_offsets`` ((p,) mm: how far each plane has travelled along its normal).
    stop : callable(dict) -> bool, or None
        Called with each converged step's entry; when it returns True the solve ends there
        (``Result.load`` < 1, ``converged`` True) — e.g. once a plate force is reached.
    checkpoint : path or None
        Where to save the last converged state if the solve fails (default: a new file in
        the temporary directory).  The raised :class:`FEMError` names it.

    Returns
    -------
    Result

    Raises
    ------
    FEMError
        When the load cannot be reached; ``err.result`` holds the last converged state
        (``converged=False``), ``err.state_path`` its file.  Also for invalid settings.
    TypeError
        For an unknown keyword.
    """
    opts = _newton_options(options, settings)
    t0 = time.perf_counter()
    s = _System(problem)
    cons = _Constraints(s)
    lin = make_linear_solver(linear, s.pattern, s.pattern.size)
    n = s.n
    semismooth = opts.mixed and s.nodal  # the mixed Newton needs the nodal volumes
    u = np.zeros((n, 3))
    start = _State(
        load=0.0,
        u=u,
        active=[np.zeros(n, bool) for _ in problem.planes],
        ev=s.evaluate(u, 0.0, tangent=False),
        Jb=np.ones(n) if semismooth else None,
    )
    step = partial(_newton, s, cons, lin, opts=opts, semismooth=semismooth)
    try:
        state, history, failure = _drive(
            step, start, opts, problem.planes, lambda: lin.factorizations, progress, stop
        )
        if failure is not None:
            _fail(failure, s, cons, state, history, checkpoint, t0, lin)
        return _result(
            s, cons, state.u, state.load, state.active, state.ev, history, True, None, t0, lin
        )
    finally:
        lin.close()
