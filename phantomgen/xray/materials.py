"""Materials and x-ray attenuation: tissue compositions, μ/ρ from xraydb, line integrals.

A material is a density and a composition by weight.  Its mass attenuation
coefficient is the weight-averaged elemental one (the mixture rule),

    μ/ρ(E) = Σ_j w_j (μ/ρ)_j(E),        μ(E) = ρ · μ/ρ(E),

with elemental (μ/ρ)_j from the Elam tables in :mod:`xraydb`
(``mu_elam(..., kind="total")``: photoelectric + incoherent + **coherent**
scattering, the convention of NIST XCOM "total attenuation with coherent
scattering" and of mammography simulation, where a scatter-rejecting geometry
is not assumed in μ).

The table of materials is a TOML file shipped as ``phantomgen/xray/data/materials.toml``
(editable; see that file for the format).  :func:`load_materials` reads it,
resolves mixtures by weight (1/ρ = Σ w_i/ρ_i) and aliases (``adipose`` ->
``adipose_hammerstein`` ...), and validates every entry.

Line integrals.  For nested closed surfaces s, each holding material m_s inside
a parent holding p_s (``"air"`` for the outermost), a ray crossing surface s
over a chord of length L_s (mm) has

    ∫ μ dl − μ_air · D = Σ_s (μ_{m_s} − μ_{p_s})(E) · L_s,

D the whole source-to-pixel length: the result is the attenuation *relative to
a ray through air only*.  Add μ_air(E) · D for the absolute value (about
9.4e-5 /mm at 20 keV, 0.061 over 650 mm: a 6 % fluence change, which matters
only where absolute air kerma does).  :func:`delta_mu_table` builds the
(s, k) table of Δμ; :func:`contract_path_lengths` contracts it with stacked
path lengths (s, r, c) into (k, r, c).

Units: energies in keV, lengths in mm, μ in 1/mm, μ/ρ in cm²/g, ρ in g/cm³.
"""

from __future__ import annotations

import functools
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from phantomgen.core.errors import PhantomgenError

__all__ = [
    "DEFAULT_TABLE",
    "ENERGY_RANGE_KEV",
    "Material",
    "MaterialTableError",
    "contract_path_lengths",
    "delta_mu_table",
    "line_integrals",
    "linear_attenuation_per_mm",
    "load_materials",
    "mass_attenuation_cm2_g",
    "mixture_by_weight",
    "phantom_material_pairs",
]

#: The shipped table.
DEFAULT_TABLE: Path = Path(__file__).with_name("data") / "materials.toml"

#: Energies accepted, keV: the range where the Elam tables are reliable (xraydb warns outside).
ENERGY_RANGE_KEV: tuple[float, float] = (1.0, 800.0)

#: Tolerance on the sum of weight fractions.
SUM_TOL = 1e-3

# Element symbols H..Cf (Z = 1..98), the elements in the Elam tables.
_ELEMENTS = (
    "H He Li Be B C N O F Ne Na Mg Al Si P S Cl Ar K Ca Sc Ti V Cr Mn Fe Co Ni Cu Zn Ga Ge As "
    "Se Br Kr Rb Sr Y Zr Nb Mo Tc Ru Rh Pd Ag Cd In Sn Sb Te I Xe Cs Ba La Ce Pr Nd Pm Sm Eu "
    "Gd Tb Dy Ho Er Tm Yb Lu Hf Ta W Re Os Ir Pt Au Hg Tl Pb Bi Po At Rn Fr Ra Ac Th Pa U Np "
    "Pu Am Cm Bk Cf"
).split()
_ELEMENT_SET = frozenset(_ELEMENTS)


class MaterialTableError(PhantomgenError):
    """A material table (TOML) entry is malformed; the message names file, material, problem."""


@dataclass(frozen=True)
class Material:
    """A homogeneous material: density and composition by weight.

    Parameters
    ----------
    name : str
        Table name (e.g. ``"adipose_hammerstein"``).
    density_g_cm3 : float
        Mass density, g/cm³, > 0.
    composition : mapping str -> float
        Element symbol -> weight fraction.  Stored normalised to sum exactly 1,
        as a read-only mapping in element order of the input.
    source : str
        Citation for the density and composition.
    """

    name: str
    density_g_cm3: float
    composition: Mapping[str, float]
    source: str = ""

    def __post_init__(self):
        comp = _check_composition(dict(self.composition), f"material {self.name!r}")
        rho = float(self.density_g_cm3)
        if not (math.isfinite(rho) and rho > 0):
            raise MaterialTableError(
                f"material {self.name!r}: density_g_cm3 must be a positive number, got {rho!r}"
            )
        object.__setattr__(self, "density_g_cm3", rho)
        object.__setattr__(self, "composition", MappingProxyType(comp))
        object.__setattr__(self, "source", str(self.source))

    def __repr__(self) -> str:
        comp = ", ".join(f"{k}={v:.4g}" for k, v in self.composition.items())
        return f"Material({self.name!r}, {self.density_g_cm3:.6g} g/cm3, {{{comp}}})"


def _check_composition(comp: dict, where: str) -> dict[str, float]:
    """Validate element -> fraction; return a normalised float dict.  Raises ValueError."""
    if not isinstance(comp, dict) or not comp:
        raise MaterialTableError(f"{where}: composition must be a non-empty table")
    out: dict[str, float] = {}
    for el, w in comp.items():
        if el not in _ELEMENT_SET:
            hint = (
                f" (did you mean {el.capitalize()!r}?)" if el.capitalize() in _ELEMENT_SET else ""
            )
            raise MaterialTableError(f"{where}: unknown element {el!r}{hint}")
        if isinstance(w, bool) or not isinstance(w, int | float) or not math.isfinite(w) or w < 0:
            raise MaterialTableError(
                f"{where}: weight fraction of {el} must be a number >= 0, got {w!r}"
            )
        out[el] = float(w)
    total = sum(out.values())
    if abs(total - 1.0) > SUM_TOL:
        raise MaterialTableError(
            f"{where}: weight fractions sum to {total:.6g}, not 1 (tolerance {SUM_TOL:g})"
        )
    return {el: w / total for el, w in out.items()}


def mixture_by_weight(
    name: str, parts: Mapping[Material, float] | Sequence[tuple[Material, float]], source: str = ""
) -> Material:
    """Mix materials by weight: w_j = Σ_i f_i w_ij and 1/ρ = Σ_i f_i/ρ_i.

    Parameters
    ----------
    parts : sequence of (Material, weight fraction), fractions summing to 1 (±1e-3).

    The density rule assumes volumes add (no packing change on mixing).
    """
    items = list(parts.items()) if isinstance(parts, Mapping) else list(parts)
    if not items:
        raise MaterialTableError(f"material {name!r}: empty mixture")
    total = sum(float(f) for _, f in items)
    if any(float(f) < 0 for _, f in items) or abs(total - 1.0) > SUM_TOL:
        raise MaterialTableError(
            f"material {name!r}: mixture fractions must be >= 0 and sum to 1 "
            f"(tolerance {SUM_TOL:g}), got sum {total:.6g}"
        )
    comp: dict[str, float] = {}
    inv_rho = 0.0
    for m, f in items:
        f = float(f) / total
        inv_rho += f / m.density_g_cm3
        for el, w in m.composition.items():
            comp[el] = comp.get(el, 0.0) + f * w
    return Material(name, 1.0 / inv_rho, comp, source)


# --------------------------------------------------------------------------- the table


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as e:
        raise MaterialTableError(f"{path}: cannot read material table: {e}") from e
    except tomllib.TOMLDecodeError as e:
        raise MaterialTableError(f"{path}: not valid TOML: {e}") from e


def _raw_entries(path: Path) -> tuple[dict[str, tuple[Path, dict]], dict[str, tuple[Path, str]]]:
    """Parse one file into {name: (file, entry)} and {alias: (file, target)}; shape checks only."""
    doc = _read_toml(path)
    unknown = set(doc) - {"materials", "aliases"}
    if unknown:
        raise MaterialTableError(
            f"{path}: unknown top-level key(s) {sorted(unknown)}; expected [materials.NAME] "
            "tables and an optional [aliases] table"
        )
    mats = doc.get("materials", {})
    aliases = doc.get("aliases", {})
    if not isinstance(mats, dict) or not isinstance(aliases, dict):
        raise MaterialTableError(f"{path}: 'materials' and 'aliases' must be tables")
    entries: dict[str, tuple[Path, dict]] = {}
    for name, e in mats.items():
        where = f"{path}: material {name!r}"
        if not isinstance(e, dict):
            raise MaterialTableError(f"{where}: must be a table, got {type(e).__name__}")
        extra = set(e) - {"density_g_cm3", "composition", "mixture", "source"}
        if extra:
            raise MaterialTableError(f"{where}: unknown key(s) {sorted(extra)}")
        if ("composition" in e) == ("mixture" in e):
            raise MaterialTableError(
                f"{where}: give exactly one of 'composition' (with 'density_g_cm3') or 'mixture'"
            )
        if "composition" in e and "density_g_cm3" not in e:
            raise MaterialTableError(f"{where}: missing 'density_g_cm3'")
        if "mixture" in e and "density_g_cm3" in e:
            raise MaterialTableError(
                f"{where}: a mixture's density follows from its parts (1/rho = sum w_i/rho_i); "
                "remove 'density_g_cm3' or give an elemental 'composition' instead"
            )
        if not isinstance(e.get("source"), str) or not e["source"].strip():
            raise MaterialTableError(f"{where}: missing 'source' (a citation string)")
        entries[name] = (path, e)
    out_aliases: dict[str, tuple[Path, str]] = {}
    for a, target in aliases.items():
        if not isinstance(target, str):
            raise MaterialTableError(f"{path}: alias {a!r} must name a material, got {target!r}")
        out_aliases[a] = (path, target)
    return entries, out_aliases


def _resolve(entries, aliases) -> dict[str, Material]:
    """Build Materials, resolving mixtures (recursively, cycle-checked) and aliases."""
    for a, (path, target) in aliases.items():
        if a in entries:
            raise MaterialTableError(
                f"{path}: alias {a!r} clashes with a material of the same name "
                f"(defined in {entries[a][0]})"
            )
        if target not in entries:
            raise MaterialTableError(
                f"{path}: alias {a!r} -> {target!r}: no such material; have {sorted(entries)}"
            )
    built: dict[str, Material] = {}

    def build(name: str, stack: tuple[str, ...]) -> Material:
        name = aliases[name][1] if name in aliases else name
        if name in built:
            return built[name]
        path, e = entries[name]
        where = f"{path}: material {name!r}"
        if name in stack:
            err = MaterialTableError(f"{where}: mixture cycle {' -> '.join((*stack, name))}")
            err.located = True
            raise err
        try:
            if "composition" in e:
                rho = e["density_g_cm3"]
                if isinstance(rho, bool) or not isinstance(rho, int | float):
                    raise MaterialTableError(f"density_g_cm3 must be a number, got {rho!r}")
                m = Material(name, rho, e["composition"], e["source"])
            else:
                mix = e["mixture"]
                if not isinstance(mix, dict) or not mix:
                    raise MaterialTableError("mixture must be a non-empty table")
                parts = []
                for part, f in mix.items():
                    if part not in entries and part not in aliases:
                        raise MaterialTableError(
                            f"mixture part {part!r} is not a material or alias in the table"
                        )
                    if isinstance(f, bool) or not isinstance(f, int | float):
                        raise MaterialTableError(
                            f"fraction of {part!r} must be a number, got {f!r}"
                        )
                    parts.append((build(part, (*stack, name)), f))
                m = mixture_by_weight(name, parts, e["source"])
        except MaterialTableError as err:
            if getattr(err, "located", False):  # raised for a nested part: already says where
                raise
            msg = str(err).removeprefix(f"material {name!r}: ")
            located = MaterialTableError(f"{where}: {msg}")
            located.located = True
            raise located from None
        built[name] = m
        return m

    out = {name: build(name, ()) for name in entries}
    for a in aliases:
        out[a] = build(a, ())
    return out


@functools.lru_cache(maxsize=8)
def _load_cached(paths: tuple[Path, ...], mtimes: tuple[float, ...]) -> dict[str, Material]:
    entries: dict[str, tuple[Path, dict]] = {}
    aliases: dict[str, tuple[Path, str]] = {}
    for p in paths:
        e, a = _raw_entries(p)
        entries.update(e)
        for name in e:  # a user material named like a shipped alias replaces the alias
            aliases.pop(name, None)
        aliases.update(a)
    return _resolve(entries, aliases)


def load_materials(
    path: str | Path | None = None, *, include_default: bool = True
) -> dict[str, Material]:
    """Read the material table; return {name or alias: Material}.

    Parameters
    ----------
    path : str or Path, optional
        A user TOML in the format of ``phantomgen/xray/data/materials.toml``.  Its
        entries replace shipped entries of the same name wholesale and add new
        ones; its ``[aliases]`` replace shipped aliases.  Mixtures are resolved
        after merging, so overriding ``adipose_hammerstein`` also changes
        ``fgt25`` ... ``fgt100``.
    include_default : bool
        Start from the shipped table (default).  ``False`` reads ``path`` alone.

    Returns
    -------
    dict
        Every material by table name, plus every alias mapped to its target
        (the same :class:`Material` object, whose ``name`` is the target's).
        A fresh dict on each call; the Materials are immutable.

    Raises
    ------
    MaterialTableError
        Naming the file, the material and the problem: fractions not summing to
        1 (±1e-3), unknown element symbol (case matters: ``"Cl"``), density not
        positive, missing source, unknown mixture part or alias target, cycles.
    """
    paths: list[Path] = [DEFAULT_TABLE] if include_default else []
    if path is not None:
        paths.append(Path(path))
    if not paths:
        raise MaterialTableError("no table to read: give path or include_default=True")
    for p in paths:
        if not p.is_file():
            raise MaterialTableError(f"{p}: material table not found")
    key = tuple(p.resolve() for p in paths)
    return dict(_load_cached(key, tuple(p.stat().st_mtime_ns for p in key)))


def _as_material(m: Material | str, table: Mapping[str, Material] | None) -> Material:
    if isinstance(m, Material):
        return m
    tab = load_materials() if table is None else table
    try:
        return tab[m]
    except KeyError:
        raise KeyError(f"no material {m!r} in the table; have {sorted(tab)}") from None


def _energies_ev(energies_kev) -> np.ndarray:
    e = np.asarray(energies_kev, dtype=np.float64)
    if e.ndim > 1:
        raise MaterialTableError(
            f"energies_kev must be a scalar or (k,) array, got shape {e.shape}"
        )
    e = np.atleast_1d(e)
    lo, hi = ENERGY_RANGE_KEV
    if not np.all(np.isfinite(e)) or (e.size and (e.min() < lo or e.max() > hi)):
        raise MaterialTableError(
            f"energies_kev must be finite and within {lo:g}-{hi:g} keV (Elam tables), "
            f"got {e.min():g} to {e.max():g} keV"
        )
    return e * 1e3


@functools.lru_cache(maxsize=512)
def _mu_elam_cached(element: str, energies_ev: bytes) -> np.ndarray:
    import xraydb  # optional at import time; required to compute attenuation

    e = np.frombuffer(energies_ev, dtype=np.float64)
    out = np.asarray(xraydb.mu_elam(element, e, kind="total"), dtype=np.float64).reshape(e.shape)
    out.flags.writeable = False
    return out


# --------------------------------------------------------------------------- attenuation


def mass_attenuation_cm2_g(
    material: Material | str, energies_kev, *, table: Mapping[str, Material] | None = None
) -> np.ndarray:
    """Mass attenuation coefficient μ/ρ, cm²/g, **including coherent scattering**.

    Σ_j w_j · ``xraydb.mu_elam(j, E, kind="total")`` (Elam, Ravel & Sieber 2002;
    photoelectric + Compton + Rayleigh).  Agrees with NIST XCOM/SRD 126 to
    better than 0.1 % for water at 20-30 keV.

    Parameters
    ----------
    material : Material or str
        A Material, or a name/alias in ``table`` (default: the shipped table).
    energies_kev : float or (k,) array
        Photon energies, keV, within :data:`ENERGY_RANGE_KEV`.

    Returns
    -------
    (k,) float64 ndarray (k = 1 for a scalar energy).
    """
    m = _as_material(material, table)
    e = _energies_ev(energies_kev)
    key = np.ascontiguousarray(e).tobytes()
    out = np.zeros(e.shape, dtype=np.float64)
    for el, w in m.composition.items():
        out += w * _mu_elam_cached(el, key)
    return out


def linear_attenuation_per_mm(
    material: Material | str, energies_kev, *, table: Mapping[str, Material] | None = None
) -> np.ndarray:
    """Linear attenuation coefficient μ = ρ · μ/ρ in 1/mm (coherent included); (k,) float64."""
    m = _as_material(material, table)
    return mass_attenuation_cm2_g(m, energies_kev) * (m.density_g_cm3 / 10.0)


def phantom_material_pairs(phantom) -> dict[str, tuple[str, str]]:
    """{surface name: (material, parent material)} of a
    :class:`~phantomgen.core.phantom.SurfacePhantom`.

    The outermost surface's parent material is ``"air"``.
    """
    return {s.name: (s.material, phantom.parent_material(s)) for s in phantom.surfaces}


def delta_mu_table(
    materials_of_surface: Mapping[str, tuple[Material | str, Material | str]]
    | Sequence[tuple[Material | str, Material | str]],
    energies_kev,
    *,
    table: Mapping[str, Material] | None = None,
) -> np.ndarray:
    """Per-surface attenuation step Δμ_s(E) = μ_material − μ_parent, 1/mm.

    Parameters
    ----------
    materials_of_surface : mapping name -> (material, parent) or sequence of pairs
        Row order is the mapping's iteration order (use the same order for the
        path-length stack), e.g. :func:`phantom_material_pairs`.
    energies_kev : (k,) array

    Returns
    -------
    (s, k) float64 ndarray.
    """
    pairs = (
        list(materials_of_surface.values())
        if isinstance(materials_of_surface, Mapping)
        else list(materials_of_surface)
    )
    tab = load_materials() if table is None else table
    e = np.atleast_1d(np.asarray(energies_kev, dtype=np.float64))
    cache: dict[int, np.ndarray] = {}

    def mu(m):
        mat = _as_material(m, tab)
        if id(mat) not in cache:
            cache[id(mat)] = linear_attenuation_per_mm(mat, e)
        return cache[id(mat)]

    out = np.empty((len(pairs), e.size), dtype=np.float64)
    for i, pair in enumerate(pairs):
        if len(pair) != 2:
            raise MaterialTableError(
                f"surface {i}: expected (material, parent_material), got {pair!r}"
            )
        out[i] = mu(pair[0]) - mu(pair[1])
    return out


def contract_path_lengths(
    delta_mu: np.ndarray,
    path_lengths: np.ndarray,
    *,
    out: np.ndarray | None = None,
    chunk_energies: int = 8,
) -> np.ndarray:
    """Line integrals Σ_s Δμ[s, k] · L[s, r, c] -> (k, r, c), dimensionless.

    Parameters
    ----------
    delta_mu : (s, k) array, 1/mm (from :func:`delta_mu_table`).
    path_lengths : (s, r, c) array, mm (chord length inside each surface, e.g.
        stacked :func:`phantomgen.xray.project.path_lengths`), same surface order.
    out : (k, r, c) float array, optional
        Written in place and returned (float32 is fine for memory).
    chunk_energies : int
        Energies per matrix product; bounds the temporary when ``out`` has a
        different dtype than the product.

    Returns
    -------
    (k, r, c) ndarray.  Computed in the precision of ``path_lengths`` (float32
    in, float32 out; integers count as float64), written into ``out`` if given.
    Inputs are not modified.
    """
    dmu = np.asarray(delta_mu)
    L = np.asarray(path_lengths)
    if dmu.ndim != 2:
        raise MaterialTableError(f"delta_mu must be (s, k), got shape {dmu.shape}")
    if L.ndim != 3 or L.shape[0] != dmu.shape[0]:
        raise MaterialTableError(
            f"path_lengths must be (s, r, c) with s = {dmu.shape[0]}, got shape {L.shape}"
        )
    s, k = dmu.shape
    _, r, c = L.shape
    work = np.result_type(L.dtype, np.float32)  # follow the path lengths' precision
    if out is None:
        out = np.empty((k, r, c), dtype=work)
    elif out.shape != (k, r, c):
        raise MaterialTableError(f"out must have shape {(k, r, c)}, got {out.shape}")
    L2 = L.reshape(s, r * c)
    if L2.dtype != work:
        L2 = L2.astype(work)
    A = np.ascontiguousarray(dmu.T, dtype=work)  # (k, s)
    direct = out.dtype == work and out.flags.c_contiguous
    step = max(1, int(chunk_energies))
    for k0 in range(0, k, step):
        k1 = min(k, k0 + step)
        if direct:
            np.matmul(A[k0:k1], L2, out=out[k0:k1].reshape(k1 - k0, r * c))
        else:
            out[k0:k1] = (A[k0:k1] @ L2).reshape(k1 - k0, r, c)
    return out


def line_integrals(
    path_lengths: Mapping[str, np.ndarray],
    materials_of_surface: Mapping[str, tuple[Material | str, Material | str]],
    energies_kev,
    *,
    table: Mapping[str, Material] | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Σ_s (μ_material − μ_parent)(E) · L_s per pixel and energy -> (k, r, c).

    Parameters
    ----------
    path_lengths : mapping surface name -> (r, c) array, mm
    materials_of_surface : mapping surface name -> (material, parent_material)
        Same keys as ``path_lengths`` (e.g. :func:`phantom_material_pairs`).
    energies_kev : (k,) array

    Returns
    -------
    (k, r, c) ndarray: ∫μ dl − μ_air·D (attenuation relative to air along the
    whole ray; see the module docstring).  Transmission is ``exp(-result)``.
    """
    names = list(materials_of_surface)
    missing = set(names) ^ set(path_lengths)
    if missing:
        raise KeyError(
            f"path_lengths and materials_of_surface must have the same surfaces; "
            f"differ in {sorted(missing)}"
        )
    if not names:
        raise MaterialTableError("no surfaces")
    dmu = delta_mu_table(materials_of_surface, energies_kev, table=table)
    L = np.stack([np.asarray(path_lengths[n]) for n in names])
    return contract_path_lengths(dmu, L, out=out)


def _line_integrals_loop(delta_mu: np.ndarray, path_lengths: np.ndarray) -> np.ndarray:
    """Slow, obviously correct reference for :func:`contract_path_lengths` (float64)."""
    s, k = delta_mu.shape
    out = np.zeros((k, *path_lengths.shape[1:]), dtype=np.float64)
    for j in range(k):
        for i in range(s):
            out[j] += float(delta_mu[i, j]) * np.asarray(path_lengths[i], dtype=np.float64)
    return out
