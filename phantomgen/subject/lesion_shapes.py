"""Closed triangle-mesh surfaces of breast lesions: masses and calcification clusters.

Every surface is centred at the origin, in mm, closed, manifold, outward-oriented
(counter-clockwise seen from outside) and free of self-intersections.

* :func:`gaussian_random_sphere` -- the log-normal Gaussian random sphere of
  Muinonen (1996), used for mass bodies by de Sisternes et al., Med Phys 42(7)
  2015 (the VICTRE ``breastMass`` model).
* :func:`circumscribed_mass` -- a star-shaped body: an icosphere whose vertices
  are moved to ``radius_mm * r(direction)``; ``lobes > 0`` adds a few broad bumps.
* :func:`spiculated_mass` -- the same body plus trees of straight spicule
  segments (de Sisternes et al. 2015), unioned as a voxel field and meshed by
  marching cubes.
* :func:`calcification_cluster` -- a few small irregular specks in a ~5 mm region.

Every random step takes a :class:`numpy.random.Generator`; the same generator
state gives identical arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from phantomgen.core.errors import PhantomgenError

#: Largest mass radius accepted, mm (a 6 cm lesion is no longer a "mass" phantom insert).
MAX_RADIUS_MM = 30.0
#: Largest voxel field the spiculated union may allocate (float32), voxels.
MAX_FIELD_VOXELS = 250_000_000
_ICO_EDGE = 1.33  # longest edge of a unit icosphere at subdivision k is about 1.33 / 2**k
#: Largest vertex move accepted by :func:`_simplify_untangled`, voxels (ours).
_MAX_UNTANGLE_SHIFT_VOX = 5.0
_MIN_RADIUS_VOX = 1.0  # thinnest spicule radius, voxels: marching cubes resolves a 2-voxel tube


class LesionShapeError(PhantomgenError):
    """A lesion-shape parameter outside its valid range."""


@dataclass(frozen=True)
class MassMesh:
    """A mass surface centred at the origin.

    Attributes
    ----------
    kind : str
        ``"spiculated"`` or ``"circumscribed"``.
    radius_mm : float
        Nominal mean body radius, mm.
    vertices : (n, 3) float64
        mm.
    faces : (m, 3) int64
        Counter-clockwise seen from outside.
    parameters : dict
        Every parameter used (JSON-able), plus what the generator measured
        (e.g. ``segments_used``), for provenance.
    thinnest_mm : float
        Smallest structure diameter present, mm (thinnest spicule, or twice the
        smallest body radius for a circumscribed mass).
    step_mm : float
        Sampling step: voxel size of the field, or the icosphere's longest edge.
    shells : tuple of ((n, 3), (m, 3)) arrays
        The surface grown by ``parameters["shell_gaps_mm"]`` (spiculated, when asked):
        level sets of the same field, so each lies strictly outside the one before.
    """

    kind: str
    radius_mm: float
    vertices: np.ndarray
    faces: np.ndarray
    parameters: dict = field(default_factory=dict)
    thinnest_mm: float = 0.0
    step_mm: float = 0.0
    shells: tuple = ()


@dataclass(frozen=True)
class CalcCluster:
    """A cluster of calcification specks around the origin.

    Attributes
    ----------
    centres_mm : (k, 3) float64
        Speck centres relative to the cluster centre, mm.
    radii_mm : (k,) float64
        Nominal speck radii, mm.
    meshes : tuple of (vertices (n, 3) float64, faces (m, 3) int64)
        One closed surface per speck, already translated to its centre.
    parameters : dict
        Every parameter used (JSON-able).
    """

    centres_mm: np.ndarray
    radii_mm: np.ndarray
    meshes: tuple
    parameters: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- validation


def _check(name: str, value, lo: float, hi: float, *, lo_open: bool = False) -> float:
    """``value`` as a float, or a :class:`LesionShapeError` naming it and the range."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise LesionShapeError(f"{name} = {value!r} is not a number; use {lo}..{hi}") from None
    low_ok = x > lo if lo_open else x >= lo
    if not (np.isfinite(x) and low_ok and x <= hi):
        bracket = "(" if lo_open else "["
        raise LesionShapeError(
            f"{name} = {value!r} is outside the valid range {bracket}{lo}, {hi}]"
        )
    return x


def _check_int(name: str, value, lo: int, hi: int) -> int:
    try:
        bad = isinstance(value, bool) or int(value) != value
    except (TypeError, ValueError, OverflowError):
        bad = True
    if bad:
        raise LesionShapeError(f"{name} = {value!r} is not an integer in {lo}..{hi}")
    if not lo <= int(value) <= hi:
        raise LesionShapeError(f"{name} = {value!r} is outside the valid range {lo}..{hi}")
    return int(value)


def _check_rng(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise LesionShapeError(
            f"rng = {rng!r} is not a numpy.random.Generator; pass np.random.default_rng(seed)"
        )


# --------------------------------------------------------------------------- random sphere


def _degrees(l_min: int, l_max: int) -> tuple[np.ndarray, np.ndarray]:
    """(K,) degrees and orders, l ascending, m = -l..l (the coefficient draw order)."""
    ls = np.arange(l_min, l_max + 1)
    l_of = np.repeat(ls, 2 * ls + 1)
    m_of = np.concatenate([np.arange(-k, k + 1) for k in ls])
    return l_of, m_of


def _grs_scales(l_of: np.ndarray, sigma_rel: float, power_law: float) -> np.ndarray:
    """(K,) sqrt(C_l) with C_l = c l**-power_law and sum_l (2l+1)/(4 pi) C_l = sigma_rel**2."""
    ls = np.unique(l_of)
    norm = np.sum((2 * ls + 1) / (4 * np.pi) * ls ** (-power_law))
    return np.sqrt(sigma_rel**2 / norm * l_of ** (-power_law))


def _angles(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polar angle in [0, pi] and azimuth in [0, 2 pi) of (n, 3) non-zero vectors."""
    d = np.asarray(directions, dtype=np.float64)
    rho = np.linalg.norm(d, axis=1)
    theta = np.arccos(np.clip(d[:, 2] / rho, -1.0, 1.0))
    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    return theta, phi


def _legendre(l_of, m_of, theta) -> np.ndarray:
    """(n, K) ``N_lm P_l^|m|(cos theta)``: scipy's ``Y_l^|m|(theta, 0)``, Condon-Shortley included.

    ``sph_legendre_p_all`` runs one recurrence for every degree (~10x faster than
    ``sph_harm_y`` per (l, m)).
    """
    from scipy.special import sph_legendre_p_all

    mm = np.abs(m_of)
    return sph_legendre_p_all(int(l_of.max()), int(mm.max()), theta)[0][l_of, mm].T


def _trig(m_of, phi) -> np.ndarray:
    """(n, K) ``sqrt2 cos(m phi)`` (m > 0), 1 (m = 0), ``sqrt2 sin(|m| phi)`` (m < 0)."""
    mm = np.abs(m_of)
    ang = np.arange(mm.max() + 1)[None, :] * np.asarray(phi)[:, None]
    cos, sin = np.sqrt(2) * np.cos(ang), np.sqrt(2) * np.sin(ang)  # (n, m_max + 1): cheap
    out = np.where(m_of > 0, cos[:, mm], sin[:, mm])
    out[:, m_of == 0] = 1.0
    return out


def _real_harmonics(l_of, m_of, theta, phi) -> np.ndarray:
    """(n, K) orthonormal real spherical harmonics at (n,) angles.

    m > 0: sqrt(2) Re Y_l^m; m = 0: Y_l^0; m < 0: sqrt(2) Im Y_l^|m|, with
    scipy's ``Y_l^m(theta=polar, phi=azimuth)``.
    """
    return _legendre(l_of, m_of, theta) * _trig(m_of, phi)


def _log_radius(directions, weights, l_of, m_of, chunk: int = 8192) -> np.ndarray:
    """(n, j) field sum_K weights[K, j] Y_K(direction), in chunks of directions."""
    theta, phi = _angles(directions)
    out = np.empty((len(theta), weights.shape[1]))
    for s in range(0, len(theta), chunk):  # chunks bound the (n, K) complex table's memory
        out[s : s + chunk] = (
            _real_harmonics(l_of, m_of, theta[s : s + chunk], phi[s : s + chunk]) @ weights
        )
    return out


def _grs_weights(rng, sigma_rel, power_law, l_min, l_max, n_fields=None):
    """Random coefficients times sqrt(C_l): (K,) or (K, n_fields), and the (l, m) lists."""
    l_of, m_of = _degrees(l_min, l_max)
    shape = (len(l_of),) if n_fields is None else (n_fields, len(l_of))
    a = rng.standard_normal(shape)
    return (a * _grs_scales(l_of, sigma_rel, power_law)).T, l_of, m_of


def gaussian_random_sphere(
    directions: np.ndarray,
    rng: np.random.Generator,
    *,
    sigma_rel: float,
    power_law: float = 4.0,
    l_min: int = 2,
    l_max: int = 16,
) -> np.ndarray:
    """Relative radii of one log-normal Gaussian random sphere (Muinonen 1996).

    ``log r = s(direction) - sigma_rel**2 / 2`` with ``s`` a zero-mean Gaussian
    field on the unit sphere, ``s = sum_{l, m} a_lm sqrt(C_l) Y_lm`` over real
    orthonormal spherical harmonics of degree ``l_min..l_max``, ``a_lm ~ N(0, 1)``
    and angular power ``C_l ∝ l**-power_law`` normalised so that
    ``Var s = sum_l (2l+1)/(4 pi) C_l = sigma_rel**2``.  Hence ``E r = 1`` and
    ``std(log r) = sigma_rel`` at every direction.

    Parameters
    ----------
    directions : (n, 3) float
        Non-zero vectors (need not be unit).
    rng : numpy.random.Generator
        Draws the ``K = (l_max+1)**2 - l_min**2`` coefficients with one
        ``rng.standard_normal(K)``, ordered by l ascending then m = -l..l.
    sigma_rel : float
        Standard deviation of log-radius (relative radius roughness), >= 0.
    power_law : float
        Exponent of the angular power spectrum.
    l_min, l_max : int
        Degree range; l_min >= 1 (l = 0 would only rescale the body, l = 1 shift it).

    Returns
    -------
    (n,) float64
        Relative radius in each direction (> 0).
    """
    _check_rng(rng)
    sigma_rel = _check("sigma_rel", sigma_rel, 0.0, 2.0)
    power_law = _check("power_law", power_law, 0.0, 10.0)
    l_min = _check_int("l_min", l_min, 1, 64)
    l_max = _check_int("l_max", l_max, l_min, 64)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(d)) or np.any(np.linalg.norm(d, axis=1) == 0):
        raise LesionShapeError("directions must be finite, non-zero (n, 3) vectors")
    w, l_of, m_of = _grs_weights(rng, sigma_rel, power_law, l_min, l_max)
    s = _log_radius(d, w[:, None], l_of, m_of)[:, 0]
    return np.exp(s - sigma_rel**2 / 2)


def _lobe_term(directions, centres, amplitudes, kappa) -> np.ndarray:
    """(n,) zero-mean broad bumps sum_k A_k (exp(kappa (d . u_k - 1)) - mean over the sphere)."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    mean = (1 - np.exp(-2 * kappa)) / (2 * kappa)  # sphere average of exp(kappa (cos - 1))
    return (np.exp(kappa * (d @ centres.T - 1)) - mean) @ amplitudes


# --------------------------------------------------------------------------- meshes


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=1.0)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _mesh_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = (v[f[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _sigma_rel(sigma2_mm2: float, reference_radius_mm: float) -> float:
    return math.sqrt(sigma2_mm2) / reference_radius_mm


def circumscribed_mass(
    radius_mm: float,
    rng: np.random.Generator,
    *,
    sigma2_mm2: float = 0.31,
    reference_radius_mm: float = 2.5,
    power_law: float = 4.0,
    lobes: int = 0,
    step_mm: float | None = None,
) -> MassMesh:
    """A circumscribed (or lobulated) mass: a star-shaped Gaussian random sphere.

    An icosphere with every vertex moved to ``radius_mm * r(direction)``, ``r``
    from :func:`gaussian_random_sphere` (degrees 2..16).  The roughness is
    VICTRE ``breastMass``'s default variance ``sigma2_mm2 = 0.31 mm²`` at its
    mean radius ``reference_radius_mm = 2.5 mm``, applied as the *relative*
    log-radius std ``sigma_rel = sqrt(sigma2_mm2) / reference_radius_mm``
    (0.223), so that a mass of any size is as rough, relative to its size, as
    VICTRE's 2.5 mm one (our choice; a fixed absolute variance would make large
    masses nearly spherical).  A radial surface ``x = rho(u) u`` with ``rho > 0``
    over a spherical triangulation cannot self-intersect.

    Parameters
    ----------
    radius_mm : float
        Nominal mean radius, (0, 30] mm.
    rng : numpy.random.Generator
        Draws the body's coefficients, then the lobes.
    sigma2_mm2, reference_radius_mm : float
        Roughness, see above.
    power_law : float
        Angular power exponent (VICTRE: 4).
    lobes : int
        0 for a circumscribed mass; 1..12 adds that many broad zero-mean bumps
        of log-radius (amplitude 0.25 ± 30 %, angular half-width ~ 1/sqrt(kappa)
        with kappa = 6; our values) for a lobulated mass.
    step_mm : float, optional
        Longest wanted edge of the final surface, mm; default ``radius_mm / 20``.
        The subdivision stops at 6 (81920 faces), so the bound may be missed
        for small steps (``MassMesh.step_mm`` is the longest edge reached).

    Returns
    -------
    MassMesh
        ``kind = "circumscribed"``; ``thinnest_mm`` is twice the smallest vertex radius.
    """
    _check_rng(rng)
    radius = _check("radius_mm", radius_mm, 0.0, MAX_RADIUS_MM, lo_open=True)
    sigma2 = _check("sigma2_mm2", sigma2_mm2, 0.0, 25.0)
    ref = _check("reference_radius_mm", reference_radius_mm, 0.0, MAX_RADIUS_MM, lo_open=True)
    power_law = _check("power_law", power_law, 0.0, 10.0)
    lobes = _check_int("lobes", lobes, 0, 12)
    target = (
        radius / 20 if step_mm is None else _check("step_mm", step_mm, 0.0, radius, lo_open=True)
    )
    sigma_rel = _sigma_rel(sigma2, ref)
    w, l_of, m_of = _grs_weights(rng, sigma_rel, power_law, 2, 16)
    lobe_amp = kappa = 0.0
    if lobes:
        kappa, lobe_amp = 6.0, 0.25
        u = rng.standard_normal((lobes, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        amps = lobe_amp * rng.uniform(0.7, 1.3, lobes)
    # Smallest subdivision (of the same field) whose longest edge is <= target; 6 at most.
    # Start at twice the unit-sphere estimate: roughness stretches the longest edge ~2x.
    k0 = int(np.clip(np.ceil(np.log2(2 * _ICO_EDGE * radius / target)), 1, 6))
    for k in range(k0, 7):
        v0, f = _icosphere(k)
        log_r = _log_radius(v0, w[:, None], l_of, m_of)[:, 0] - sigma_rel**2 / 2
        if lobes:
            log_r = log_r + _lobe_term(v0, u, amps, kappa)
        rho = radius * np.exp(log_r)
        v = v0 * rho[:, None]
        tri = v[f]
        step = float(np.sqrt(((tri - tri[:, [1, 2, 0]]) ** 2).sum(axis=2)).max())
        if step <= target:
            break
    params = {
        "kind": "circumscribed" if lobes == 0 else "lobulated",
        "radius_mm": radius,
        "sigma2_mm2": sigma2,
        "reference_radius_mm": ref,
        "sigma_rel": sigma_rel,
        "power_law": power_law,
        "l_min": 2,
        "l_max": 16,
        "lobes": lobes,
        "lobe_amplitude": lobe_amp,
        "lobe_kappa": kappa,
        "subdivisions": k,
        "step_mm_requested": None if step_mm is None else float(step_mm),
        "volume_mm3": _mesh_volume(v, f),
    }
    return MassMesh(
        kind="circumscribed",
        radius_mm=radius,
        vertices=v,
        faces=f,
        parameters=params,
        thinnest_mm=float(2 * rho.min()),
        step_mm=step,
    )


# --------------------------------------------------------------------------- spicules


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _deviate(d: np.ndarray, angle_rad: np.ndarray, rng) -> np.ndarray:
    """Unit vectors at ``angle_rad`` from each (n, 3) unit ``d``, in a random plane through it."""
    t = _unit(np.cross(d, rng.standard_normal(d.shape)))
    a = np.asarray(angle_rad)[:, None]
    return _unit(np.cos(a) * d + np.sin(a) * t)


def _grow_spicules(
    roots,
    normals,
    rng,
    *,
    n_segments,
    p_continue,
    p_branch,
    branch_angle,
    wiggle,
    seg_len,
    r_root,
    taper,
    r_min,
    max_generations,
):
    """Spicule trees, generation by generation; see :func:`spiculated_mass`.

    Returns (k, 3) starts, (k, 3) ends, (k,) radii, (k,) generation, (k,) tree.
    """
    n_roots = len(roots)
    start = [roots]
    direction = _deviate(normals, np.abs(rng.normal(0.0, 2 * wiggle, n_roots)), rng)
    gen = [np.zeros(n_roots, dtype=np.int64)]
    tree = [np.arange(n_roots)]
    dirs = [direction]
    for g in range(1, max_generations):
        d, p, t = dirs[-1], start[-1] + seg_len * dirs[-1], tree[-1]
        go = rng.random(len(d)) < p_continue
        branch = go & (rng.random(len(d)) < p_branch)
        if not go.any():
            break
        cont = _deviate(d[go], np.abs(rng.normal(0.0, wiggle, go.sum())), rng)
        side = _deviate(d[branch], np.full(branch.sum(), branch_angle), rng)
        start.append(np.concatenate([p[go], p[branch]]))
        dirs.append(np.concatenate([cont, side]))
        tree.append(np.concatenate([t[go], t[branch]]))
        gen.append(np.full(go.sum() + branch.sum(), g, dtype=np.int64))
    s, d = np.concatenate(start), np.concatenate(dirs)
    g, t = np.concatenate(gen), np.concatenate(tree)
    # Keep whole trees in order, then a generation-ordered prefix of the last: a valid forest.
    order = np.lexsort((g, t))[:n_segments]
    s, d, g, t = s[order], d[order], g[order], t[order]
    radius = np.maximum(r_root * taper**g, r_min)
    return s, s + seg_len * d, radius, g, t


def _body_table(w, l_of, m_of, n_theta=361, n_phi=720):
    """(n_theta, n_phi + 1) log-radius field on a polar x azimuth grid (last column = first).

    Separable, as Y_lm(theta, phi) = N P_l^|m|(cos theta) x trig(m phi): one
    (n_theta, K) x (K, n_phi + 1) product.
    """
    theta = np.linspace(0.0, np.pi, n_theta)
    phi = np.arange(n_phi + 1) * (2 * np.pi / n_phi)
    return (_legendre(l_of, m_of, theta) * w) @ _trig(m_of, phi).T


def _table_lookup(table, points) -> np.ndarray:
    """Bilinear look-up of :func:`_body_table` at the directions of (n, 3) points."""
    theta, phi = _angles(points)
    n_theta, n_phi1 = table.shape
    coords = np.stack([theta / np.pi * (n_theta - 1), phi / (2 * np.pi) * (n_phi1 - 1)])
    return ndimage.map_coordinates(table, coords, order=1, mode="nearest")


def _stamp_segments(fld, lo, step, a, b, radius) -> None:
    """Max a capsule ramp ``0.5 + (r - dist(x, segment)) / step`` into ``fld`` (in place).

    Samples every segment at spacing <= step, takes the voxels within
    ``r + 1.5 step`` of each sample (a ball of offsets, one per kernel
    half-width class) and evaluates the exact point-to-segment distance there.
    """
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    half = np.ceil(radius / step + 1.5).astype(np.int64)
    shape = np.array(fld.shape)
    flat = fld.reshape(-1)
    for h in np.unique(half):  # one kernel per radius class
        rng_ = np.arange(-h, h + 1)
        off = np.stack(np.meshgrid(rng_, rng_, rng_, indexing="ij"), -1).reshape(-1, 3)
        off = off[(off**2).sum(1) <= (h + 0.5) ** 2]
        idx = np.flatnonzero(half == h)
        n_s = np.ceil(length[idx] / step).astype(np.int64) + 1
        sid = np.repeat(idx, n_s)
        tpar = (np.arange(n_s.sum()) - np.repeat(np.cumsum(n_s) - n_s, n_s)) / np.repeat(
            n_s - 1, n_s
        )
        pts = a[sid] + tpar[:, None] * seg[sid]
        base = np.rint((pts - lo) / step).astype(np.int64)
        chunk = max(1, 4_000_000 // len(off))  # bound the (points, offsets) temporaries
        for c in range(0, len(sid), chunk):
            vox = base[c : c + chunk, None, :] + off[None, :, :]
            s = np.repeat(sid[c : c + chunk], len(off))
            vox = vox.reshape(-1, 3)
            ok = np.all((vox >= 0) & (vox < shape), axis=1)
            vox, s = vox[ok], s[ok]
            x = lo + vox * step
            t = np.einsum("ij,ij->i", x - a[s], seg[s]) / np.maximum(length[s] ** 2, 1e-300)
            near = a[s] + np.clip(t, 0.0, 1.0)[:, None] * seg[s]
            val = 0.5 + (radius[s] - np.linalg.norm(x - near, axis=1)) / step
            keep = val > 0
            lin = np.ravel_multi_index(vox[keep].T, fld.shape)
            np.maximum.at(flat, lin, val[keep].astype(np.float32))


# Freudenthal (Kuhn) split of the unit cube into 6 tets: corner index dx + 2 dy + 4 dz.
_TETS = np.array(
    [[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]]
)
_CORNER = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def marching_tetrahedra(field, level, step, origin):
    """The level set ``{field = level}`` of a grid field, closed and outward (inside: above).

    The surface is the exact level set of the field's piecewise-linear interpolant on the
    Freudenthal split of each voxel cube into six tetrahedra (one plane piece per tet, so it
    is a 2-manifold without self-intersections).  Level sets of one continuous function at
    two levels never meet, so two levels of the same field nest strictly — which marching
    cubes, whose per-cube triangulation changes with the level, does not promise.

    Parameters
    ----------
    field : (nx, ny, nz) float
        Changes by about one per voxel near the level (values within 1e-4 of the level are
        moved just below it, keeping vertices off the grid points); zero outside a margin.
    level : float
    step : float
        Voxel size, mm.
    origin : (3,) float
        Position of voxel [0, 0, 0], mm.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    """
    f = np.array(field, dtype=np.float64)
    # a grid value on the level would put one vertex on several edges: nudge it out
    tie = np.abs(f - level) < 1e-4
    if tie.any():
        f[tie] = level - 1e-4
    inside = f > level
    shape = np.array(f.shape)
    # cubes with corners on both sides
    cube_any = np.zeros(shape - 1, bool)
    cube_all = np.ones(shape - 1, bool)
    for dx, dy, dz in _CORNER:
        s = inside[dx : shape[0] - 1 + dx, dy : shape[1] - 1 + dy, dz : shape[2] - 1 + dz]
        cube_any |= s
        cube_all &= s
    cubes = np.argwhere(cube_any & ~cube_all)  # (c, 3)
    corner_idx = cubes[:, None, :] + _CORNER[None]  # (c, 8, 3)
    lin = np.ravel_multi_index(corner_idx.reshape(-1, 3).T, f.shape).reshape(-1, 8)
    tet = lin[:, _TETS].reshape(-1, 4)  # (6c, 4) global vertex ids
    ins = f.reshape(-1)[tet] > level
    n_in = ins.sum(axis=1)
    mixed = (n_in > 0) & (n_in < 4)
    tet, ins, n_in = tet[mixed], ins[mixed], n_in[mixed]
    # crossing edges of each tet
    a, b = _EDGES[:, 0], _EDGES[:, 1]
    cross = ins[:, a] != ins[:, b]  # (t, 6)
    ka = np.minimum(tet[:, a], tet[:, b])
    kb = np.maximum(tet[:, a], tet[:, b])
    n = f.size
    key = ka.astype(np.int64) * n + kb  # (t, 6)
    # triangles: 1 or 3 inside -> one triangle of the 3 crossing edges; 2 -> a quad
    tris = []
    odd = (n_in == 1) | (n_in == 3)
    e_odd = np.nonzero(cross[odd])[1].reshape(-1, 3)
    rows = np.flatnonzero(odd)
    tris.append((rows, key[rows[:, None], e_odd]))
    two = np.flatnonzero(n_in == 2)
    e2 = np.nonzero(cross[two])[1].reshape(-1, 4)  # 4 crossing edges, ascending edge index
    e2k = key[two[:, None], e2]
    # the quad's cycle: the edge sharing no tet vertex with e0 is opposite it
    ea, eb = _EDGES[e2, 0], _EDGES[e2, 1]  # (q, 4)
    share = (ea[:, :1] == ea) | (ea[:, :1] == eb) | (eb[:, :1] == ea) | (eb[:, :1] == eb)
    opp0 = np.argmin(share | (np.arange(4) == 0)[None], axis=1)
    others = np.array([[j for j in range(1, 4) if j != o] for o in range(1, 4)])[opp0 - 1]
    cyc = np.stack([np.zeros(len(two), int), others[:, 0], opp0, others[:, 1]], axis=1)
    q = np.take_along_axis(e2k, cyc, axis=1)
    tris.append((two, q[:, [0, 1, 2]]))  # a tet's level set is planar: either diagonal
    tris.append((two, q[:, [0, 2, 3]]))
    owner = np.concatenate([t[0] for t in tris])
    fk = np.concatenate([t[1] for t in tris])
    # vertices: unique crossing edges, interpolated
    keys, inv = np.unique(fk.ravel(), return_inverse=True)
    ga, gb = keys // n, keys % n
    fa, fb = f.reshape(-1)[ga], f.reshape(-1)[gb]
    t = (level - fa) / (fb - fa)
    pa = np.stack(np.unravel_index(ga, f.shape), axis=1).astype(np.float64)
    pb = np.stack(np.unravel_index(gb, f.shape), axis=1).astype(np.float64)
    verts = origin + step * (pa + t[:, None] * (pb - pa))
    faces = inv.reshape(-1, 3)
    # orientation: normal towards the outside vertices of the owning tet
    tv, ti = tet[owner], ins[owner]
    pts = np.stack(np.unravel_index(tv.ravel(), f.shape), axis=1).reshape(-1, 4, 3).astype(float)
    cin = (pts * ti[:, :, None]).sum(1) / ti.sum(1, keepdims=True)
    cout = (pts * ~ti[:, :, None]).sum(1) / (~ti).sum(1, keepdims=True)
    tri = verts[faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", nrm, cout - cin) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces.astype(np.int64)


def _mesh_field(fld: np.ndarray, lo: np.ndarray, step: float, level: float = 0.5):
    """Largest closed component of the level-``level`` surface of an (x, y, z) field, outward."""
    from skimage.measure import marching_cubes

    v, f, _, _ = marching_cubes(
        fld, level=level, spacing=(step,) * 3, method="lewiner", allow_degenerate=False
    )
    v, f = _largest_face_component(v.astype(np.float64) + lo, f.astype(np.int64))
    if _mesh_volume(v, f) < 0:  # marching cubes' winding depends on the axis order
        f = f[:, ::-1].copy()
    return v, f


def _simplify_untangled(v: np.ndarray, f: np.ndarray, step: float, max_rounds: int = 6):
    """Bounded simplification, then local smoothing until :func:`surface_problems` is empty.

    manifold3d's simplification (tolerance ``step / 4``) leaves a few crossings
    on thin spicules; each round takes the vertices of the intersecting face
    pairs plus two rings of neighbours and moves them half-way to their
    neighbours' mean (uniform Laplacian; topology unchanged).

    Returns
    -------
    (vertices, faces, rounds, max_shift_mm) or None
        None when ``max_rounds`` did not give a valid surface, or a vertex
        moved more than ``_MAX_UNTANGLE_SHIFT_VOX`` steps.
    """
    from scipy.sparse import coo_matrix

    from phantomgen.core.meshcheck import self_intersecting_pairs, surface_problems
    from phantomgen.subject.surfaces import simplify_bounded

    vs, fs = simplify_bounded(v, f, 0.25 * step)
    if len(fs) == 0:
        return None
    n = len(vs)
    rows = np.concatenate([fs[:, 0], fs[:, 1], fs[:, 2], fs[:, 1], fs[:, 2], fs[:, 0]])
    cols = np.concatenate([fs[:, 1], fs[:, 2], fs[:, 0], fs[:, 0], fs[:, 1], fs[:, 2]])
    adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    adj.data[:] = 1.0  # each edge once, whichever faces list it
    deg = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)
    vu = np.array(vs, dtype=np.float64)
    pairs = self_intersecting_pairs(vu, fs)
    for rounds in range(1, max_rounds + 1):
        if len(pairs):
            sel = np.zeros(n, dtype=bool)
            sel[fs[np.asarray(pairs).ravel()].ravel()] = True
            for _ in range(2):
                sel |= adj @ sel.astype(np.float64) > 0
            avg = (adj @ vu) / deg[:, None]
            vu[sel] += 0.5 * (avg[sel] - vu[sel])
        shift = float(np.linalg.norm(vu - vs, axis=1).max())
        if shift > _MAX_UNTANGLE_SHIFT_VOX * step:
            return None
        if surface_problems(vu, fs) == []:  # the full check, crossings included
            return vu, fs, rounds if len(pairs) else 0, shift
        pairs = self_intersecting_pairs(vu, fs)
        if len(pairs) == 0:  # a problem smoothing cannot fix
            return None
    return None


def _largest_face_component(v: np.ndarray, f: np.ndarray):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(v)
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    ncomp, comp = connected_components(graph, directed=False)
    fcomp = comp[f[:, 0]]
    big = np.argmax(np.bincount(fcomp, minlength=ncomp))
    ff = f[fcomp == big]
    used = np.unique(ff)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[ff]


def spiculated_mass(
    radius_mm: float,
    rng: np.random.Generator,
    *,
    sigma2_mm2: float = 0.31,
    reference_radius_mm: float = 2.5,
    power_law: float = 4.0,
    n_segments: int = 1360,
    p_continue: float = 0.72,
    branch_angle_deg: float = 6.5,
    p_branch: float = 0.2,
    segment_mm: float | None = None,
    root_radius_mm: float | None = None,
    taper: float = 0.85,
    wiggle_deg: float = 8.0,
    max_generations: int = 16,
    step_mm: float | None = None,
    simplify: bool = True,
    shell_gaps_mm=(),
) -> MassMesh:
    """A spiculated mass after de Sisternes et al., Med Phys 42(7) 2015 (VICTRE ``breastMass``).

    The body is the Gaussian random sphere of :func:`circumscribed_mass` (same
    relative roughness).  Spicules are trees of straight segments grown
    generation by generation from random points on the body surface: a root
    starts ``2 root_radius_mm`` (radially) inside the surface and points along
    the outward normal (``u - grad_S log r``, finite differences), deviated by
    a half-normal angle of ``2 wiggle_deg``; each tip continues with probability
    ``p_continue`` (deviating by a half-normal ``wiggle_deg``) and, when it
    does, also branches with probability ``p_branch`` at ``branch_angle_deg``.
    Radii taper by ``taper`` per generation, never below one voxel (diameter
    >= 2 ``step_mm``).  Enough trees are grown for
    ``n_segments`` segments; whole trees are kept in order and the last one
    truncated in generation order, so exactly ``n_segments`` are used.

    ``n_segments``, ``p_continue`` and ``branch_angle_deg`` are the values the
    VICTRE breastMass model is quoted with (taken from our brief, not checked
    against the VICTRE source); ``p_branch``, ``segment_mm``, ``root_radius_mm``,
    ``taper``, ``wiggle_deg`` and ``max_generations`` are ours, not published.
    With them a spicule path is at most ``max_generations * segment_mm`` = 2
    radii long (the mean chain is ~3.6 segments, 0.45 radii), so the longest
    spicules reach ~2 radii beyond the body.

    The union is an implicit field on a grid of spacing ``step_mm``: body
    ``0.5 + (R r(dir) - |x|) / step`` (``r`` from a 0.5° direction table,
    bilinear), each segment a capsule ramp ``0.5 + (r - dist) / step``; the
    6-connected voxel component of ``field > 0.5`` holding the centre is kept
    (disconnected bits dropped), meshed by marching cubes (Lewiner) at 0.5, and
    only the largest surface component is kept.  With ``simplify`` (default)
    manifold3d's bounded simplification (tolerance ``step / 4``) cuts the faces
    ~2.5-3.5x; it leaves a few (8-80) self-intersecting face pairs on thin
    spicules, which :func:`_simplify_untangled` removes by local Laplacian
    smoothing (typically one round; a few vertices move 2-5 steps, the median
    moved one ~0.3 step; volume change < 0.5 %).  The result is kept only if no
    vertex moved more than 5 steps and
    :func:`phantomgen.core.meshcheck.surface_problems` finds nothing; else the
    marching-cubes mesh is returned (``parameters["simplify_tolerance_mm"] == 0``).

    Parameters
    ----------
    radius_mm : float
        Nominal mean body radius, (0, 30] mm.
    rng : numpy.random.Generator
        Draws the body, the roots, then the trees.
    sigma2_mm2, reference_radius_mm, power_law : float
        Body roughness, as in :func:`circumscribed_mass`.
    n_segments : int
        Total spicule segments, 0..100000.
    p_continue, p_branch : float
        Per-tip probabilities, [0, 1].
    branch_angle_deg : float
        Angle of a branch from its parent's direction, [0, 90] degrees.
    segment_mm : float, optional
        Segment length, mm; default ``radius_mm / 8``.
    root_radius_mm : float, optional
        Root spicule radius, mm; default ``0.04 radius_mm`` (at least one voxel).
    taper : float
        Radius factor per generation, (0, 1].
    wiggle_deg : float
        Scale of the half-normal direction change per segment, degrees.
    max_generations : int
        Longest chain, segments (1..30).
    step_mm : float, optional
        Voxel size; default ``min(0.1, radius_mm / 40)`` mm.
    simplify : bool
        Reduce the faces as above.
    shell_gaps_mm : sequence of float
        Also return the surface grown by each of these gaps (:attr:`MassMesh.shells`;
        ascending, each < 0.4 step: the field is distance-like within half a step of the
        surface).  The surface and its shells are then level sets of one field by
        :func:`marching_tetrahedra`, nested strictly, and not simplified.

    Returns
    -------
    MassMesh
        ``kind = "spiculated"``; ``parameters["segments_used"] == n_segments``,
        ``parameters["n_spicules"]`` trees; ``thinnest_mm`` is the smallest
        spicule diameter stamped.
    """
    _check_rng(rng)
    radius = _check("radius_mm", radius_mm, 0.0, MAX_RADIUS_MM, lo_open=True)
    sigma2 = _check("sigma2_mm2", sigma2_mm2, 0.0, 25.0)
    ref = _check("reference_radius_mm", reference_radius_mm, 0.0, MAX_RADIUS_MM, lo_open=True)
    power_law = _check("power_law", power_law, 0.0, 10.0)
    n_segments = _check_int("n_segments", n_segments, 0, 100_000)
    p_continue = _check("p_continue", p_continue, 0.0, 1.0)
    p_branch = _check("p_branch", p_branch, 0.0, 1.0)
    branch_angle_deg = _check("branch_angle_deg", branch_angle_deg, 0.0, 90.0)
    wiggle_deg = _check("wiggle_deg", wiggle_deg, 0.0, 45.0)
    taper = _check("taper", taper, 0.0, 1.0, lo_open=True)
    max_generations = _check_int("max_generations", max_generations, 1, 30)
    step = (
        min(0.1, radius / 40)
        if step_mm is None
        else _check("step_mm", step_mm, 0.0, radius / 5, lo_open=True)
    )
    seg_len = (
        radius / 8
        if segment_mm is None
        else _check("segment_mm", segment_mm, 0.0, radius, lo_open=True)
    )
    r_min = float(_MIN_RADIUS_VOX * step)
    r_root = (
        0.04 * radius
        if root_radius_mm is None
        else _check("root_radius_mm", root_radius_mm, 0.0, radius / 2, lo_open=True)
    )
    r_root = max(r_root, r_min)
    sigma_rel = _sigma_rel(sigma2, ref)

    # Body: one coefficient draw, tabulated on directions for the voxel inside test.
    w, l_of, m_of = _grs_weights(rng, sigma_rel, power_law, 2, 16)
    table = _body_table(w, l_of, m_of) - sigma_rel**2 / 2

    # Roots on the surface; normal of x = rho(u) u is u - grad_S log rho (finite differences).
    b = p_continue * (1 + p_branch)
    tree_size = max(1.0, sum(b**k for k in range(max_generations)))
    n_roots = max(1, int(np.ceil(1.3 * n_segments / tree_size))) if n_segments else 0
    starts = np.zeros((0, 3))
    ends = np.zeros((0, 3))
    rad = np.zeros(0)
    gens = np.zeros(0, dtype=np.int64)
    n_trees = 0
    for _ in range(8):  # batches of trees until the budget is met (one, almost always)
        if len(starts) >= n_segments:
            break
        u = _unit(rng.standard_normal((n_roots, 3)))
        e1 = _unit(np.cross(u, np.where(np.abs(u[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])))
        e2 = np.cross(u, e1)
        h = 1e-3
        probe = np.concatenate([u, u + h * e1, u - h * e1, u + h * e2, u - h * e2])
        lr = _log_radius(probe, w[:, None], l_of, m_of)[:, 0].reshape(5, n_roots)
        grad = ((lr[1] - lr[2])[:, None] * e1 + (lr[3] - lr[4])[:, None] * e2) / (2 * h)
        normal = _unit(u - grad)
        rho = radius * np.exp(lr[0] - sigma_rel**2 / 2)
        root = u * (rho - 2 * r_root)[:, None]
        s, e, r, g, t = _grow_spicules(
            root,
            normal,
            rng,
            n_segments=n_segments - len(starts),
            p_continue=p_continue,
            p_branch=p_branch,
            branch_angle=np.deg2rad(branch_angle_deg),
            wiggle=np.deg2rad(wiggle_deg),
            seg_len=seg_len,
            r_root=r_root,
            taper=taper,
            r_min=r_min,
            max_generations=max_generations,
        )
        starts, ends = np.concatenate([starts, s]), np.concatenate([ends, e])
        rad, gens = np.concatenate([rad, r]), np.concatenate([gens, g])
        n_trees += int(t.max()) + 1 if len(t) else 0
    if len(starts) < n_segments:
        raise LesionShapeError(
            f"could not grow n_segments = {n_segments} spicule segments with p_continue = "
            f"{p_continue} and max_generations = {max_generations}; lower n_segments or raise "
            "p_continue"
        )

    # Grid: origin-aligned lattice covering body and spicules, 3 voxels of margin.
    body_max = radius * float(np.exp(table.max()))
    ext = np.concatenate([ends, starts]) if len(ends) else np.zeros((1, 3))
    hi_pt = np.maximum(np.abs(ext).max(axis=0) + (rad.max() if len(rad) else 0), body_max)
    n_half = np.ceil(hi_pt / step).astype(np.int64) + 3
    shape = tuple(int(k) for k in 2 * n_half + 1)
    if np.prod(shape, dtype=np.float64) > MAX_FIELD_VOXELS:
        raise LesionShapeError(
            f"step_mm = {step} needs a {shape} voxel field (> {MAX_FIELD_VOXELS}); raise step_mm"
        )
    lo = -n_half * step  # (x, y, z) of voxel [0, 0, 0]; field axes are (x, y, z) here
    fld = np.zeros(shape, dtype=np.float32)
    nb = int(np.ceil(body_max / step)) + 2
    sl = tuple(slice(int(c - nb), int(c + nb + 1)) for c in n_half)
    ax2 = (np.arange(-nb, nb + 1) * step) ** 2
    rr = np.sqrt(ax2[:, None, None] + ax2[None, :, None] + ax2[None, None, :])
    body = (rr < radius * np.exp(table.min()) - step).astype(np.float32)
    # Only the shell where the ramp is between 0 and 1 needs the direction look-up.
    shell = (rr >= radius * np.exp(table.min()) - step) & (rr <= body_max + step)
    ii = np.nonzero(shell)
    pts = np.stack(ii, axis=1) * step - nb * step
    body[ii] = 0.5 + (radius * np.exp(_table_lookup(table, pts)) - rr[ii]) / step
    np.clip(body, 0.0, 1.0, out=body)
    fld[sl] = body
    if len(starts):
        _stamp_segments(fld, lo, step, starts, ends, rad)
    np.clip(fld, 0.0, 1.0, out=fld)

    # Drop bits not 6-connected to the body (the centre voxel is inside the body).
    lab, n_lab = ndimage.label(fld > 0.5)
    main = lab[tuple(n_half)]
    if n_lab > 1:
        fld[(lab != main) & (lab > 0)] = 0.0
    del lab
    gaps = [float(g) for g in shell_gaps_mm]
    if gaps and not (0 < gaps[0] and np.all(np.diff(gaps) > 0) and gaps[-1] < 0.4 * step):
        raise LesionShapeError(
            f"shell_gaps_mm = {gaps} must ascend within (0, {0.4 * step:g}) mm (0.4 step)"
        )
    grown = ()
    if gaps:
        v, f = _largest_face_component(*marching_tetrahedra(fld, 0.5, step, lo))
        grown = tuple(
            _largest_face_component(*marching_tetrahedra(fld, 0.5 - g / step, step, lo))
            for g in gaps
        )
    else:
        v, f = _mesh_field(fld, lo, step)
    n_mc = len(f)
    simplified, n_untangle, shift = 0.0, 0, 0.0
    if simplify and not gaps:
        out = _simplify_untangled(v, f, step)
        if out is not None:
            v, f, n_untangle, shift = out
            simplified = 0.25 * step
    params = {
        "kind": "spiculated",
        "radius_mm": radius,
        "sigma2_mm2": sigma2,
        "reference_radius_mm": ref,
        "sigma_rel": sigma_rel,
        "power_law": power_law,
        "l_min": 2,
        "l_max": 16,
        "n_segments": n_segments,
        "segments_used": int(len(starts)),
        "n_spicules": int(n_trees),
        "max_generation_used": int(gens.max()) if len(gens) else 0,
        "p_continue": p_continue,
        "p_branch": p_branch,
        "branch_angle_deg": branch_angle_deg,
        "wiggle_deg": wiggle_deg,
        "segment_mm": seg_len,
        "root_radius_mm": r_root,
        "min_radius_mm": r_min,
        "taper": taper,
        "max_generations": max_generations,
        "step_mm": step,
        "grid_shape": list(shape),
        "voxel_components_dropped": int(max(n_lab - 1, 0)),
        "faces_marching_cubes": int(n_mc),
        "simplify_tolerance_mm": simplified,
        "untangle_iterations": int(n_untangle),
        "untangle_max_shift_mm": shift,
        "volume_mm3": _mesh_volume(v, f),
        "body_volume_mm3": float(np.count_nonzero(body > 0.5) * step**3),
        "shell_gaps_mm": gaps,
    }
    return MassMesh(
        kind="spiculated",
        radius_mm=radius,
        vertices=np.ascontiguousarray(v, dtype=np.float64),
        faces=np.ascontiguousarray(f, dtype=np.int64),
        parameters=params,
        thinnest_mm=float(2 * rad.min()) if len(rad) else float(2 * np.exp(table.min()) * radius),
        step_mm=step,
        shells=grown,
    )


# --------------------------------------------------------------------------- calcifications


def _place_specks(radii, rng, region_radius, min_gap, rounds=200, tries=32):
    """(k, 3) centres with |c| + r <= region_radius and gaps >= min_gap, by rejection.

    Each round draws ``tries`` uniform candidates per unplaced speck, takes each
    speck's first candidate clear of the placed ones, and accepts those also
    clear of every lower-index choice of the round.
    """
    k = len(radii)
    centres = np.zeros((k, 3))
    placed = np.zeros(k, dtype=bool)
    for _ in range(rounds):
        todo = np.flatnonzero(~placed)
        if len(todo) == 0:
            break
        reach = region_radius - radii[todo]  # centre ball radius per speck
        d = _unit(rng.standard_normal((len(todo), tries, 3)))
        c = d * (reach[:, None] * rng.random((len(todo), tries)) ** (1 / 3))[..., None]
        if placed.any():
            p = centres[placed]
            gap = np.linalg.norm(c[:, :, None, :] - p[None, None], axis=-1)
            need = radii[todo][:, None, None] + radii[placed][None, None, :] + min_gap
            clear = np.all(gap >= need, axis=2)
        else:
            clear = np.ones(c.shape[:2], dtype=bool)
        has = clear.any(axis=1)
        pick = c[np.arange(len(todo)), np.argmax(clear, axis=1)]
        gap = np.linalg.norm(pick[:, None] - pick[None], axis=-1)
        need = radii[todo][:, None] + radii[todo][None, :] + min_gap
        clash = np.tril(gap < need, k=-1) & has[None, :]
        ok = has & ~clash.any(axis=1)
        centres[todo[ok]] = pick[ok]
        placed[todo[ok]] = True
    return centres, placed


def calcification_cluster(
    n_specks: int,
    rng: np.random.Generator,
    *,
    region_mm: float = 5.0,
    radius_range_mm: tuple[float, float] = (0.05, 0.15),
    irregular: bool = True,
    min_gap_mm: float = 0.1,
) -> CalcCluster:
    """A microcalcification cluster (VICTRE: 4-10 specks of 50-150 µm radius in ~5 mm).

    Radii are uniform in ``radius_range_mm``; centres uniform inside the sphere
    of diameter ``region_mm`` such that each whole speck lies inside it and no
    two are closer than ``r_i + r_j + min_gap_mm`` (vectorised rejection, 200
    rounds at most).  Each speck is an icosphere (subdivision 2, 320 faces)
    scaled by a low-order Gaussian random sphere (degrees 2..4, ``sigma_rel =
    0.15``, our choice) when ``irregular``; star-shaped, so valid.

    Parameters
    ----------
    n_specks : int
        1..50.
    rng : numpy.random.Generator
        Draws radii, centres, then shapes.
    region_mm : float
        Diameter of the cluster region, (0, 50] mm.
    radius_range_mm : (float, float)
        Speck radius range, 0 < lo <= hi <= 2 mm.
    irregular : bool
        Perturb the speck shapes (else icospheres).
    min_gap_mm : float
        Least surface-to-surface gap between specks, [0, 10] mm.

    Returns
    -------
    CalcCluster

    Raises
    ------
    LesionShapeError
        A parameter outside its range, or the specks do not fit.
    """
    _check_rng(rng)
    n = _check_int("n_specks", n_specks, 1, 50)
    region = _check("region_mm", region_mm, 0.0, 50.0, lo_open=True)
    try:
        r_lo, r_hi = (float(x) for x in radius_range_mm)
    except (TypeError, ValueError):
        raise LesionShapeError(
            f"radius_range_mm = {radius_range_mm!r} is not a (low, high) pair of numbers"
        ) from None
    r_lo = _check("radius_range_mm[0]", r_lo, 0.0, 2.0, lo_open=True)
    r_hi = _check("radius_range_mm[1]", r_hi, r_lo, 2.0)
    gap = _check("min_gap_mm", min_gap_mm, 0.0, 10.0)
    if 2 * r_hi > region:
        raise LesionShapeError(
            f"radius_range_mm = {radius_range_mm!r} does not fit region_mm = {region}; "
            "enlarge region_mm or use smaller radii"
        )
    radii = rng.uniform(r_lo, r_hi, n)
    centres, placed = _place_specks(radii, rng, region / 2, gap)
    if not placed.all():
        raise LesionShapeError(
            f"could place only {int(placed.sum())} of n_specks = {n} specks with min_gap_mm = "
            f"{gap} in region_mm = {region}; lower n_specks or min_gap_mm, or enlarge region_mm"
        )
    v0, f = _icosphere(2)
    sigma_rel = 0.15 if irregular else 0.0
    if irregular:
        w, l_of, m_of = _grs_weights(rng, sigma_rel, 4.0, 2, 4, n_fields=n)
        rel = np.exp(_log_radius(v0, w, l_of, m_of) - sigma_rel**2 / 2)  # (n_vertices, n)
    else:
        rel = np.ones((len(v0), n))
    verts = v0[None, :, :] * (rel.T * radii[:, None])[..., None] + centres[:, None, :]
    meshes = tuple((verts[i], f.copy()) for i in range(n))
    params = {
        "n_specks": n,
        "region_mm": region,
        "radius_range_mm": [r_lo, r_hi],
        "irregular": bool(irregular),
        "min_gap_mm": gap,
        "sigma_rel": sigma_rel,
        "l_min": 2,
        "l_max": 4,
        "power_law": 4.0,
        "subdivisions": 2,
    }
    return CalcCluster(centres_mm=centres, radii_mm=radii, meshes=meshes, parameters=params)
