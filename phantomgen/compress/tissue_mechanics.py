"""Tissue-specific mechanics: neo-Hookean parameters per tissue and per tetrahedron.

A breast tet mesh is coarser than the tissue surfaces (a 3–5 mm tet holds skin, fat and gland
at once), so a tet gets the *volume fractions* of the tissues inside it — sampled at fixed
barycentric points, classified by the generalized winding number of every nested surface (or
by the label volume) — and its shear and bulk moduli are mixed from those fractions by a
stated rule (Voigt, iso-strain, by default; Reuss as the other bound).  The three FGT levels
of the seed are themselves glandular/adipose mixtures (25, 75, 100 % glandular), so only
four base tissues carry parameters: adipose, glandular, skin and mass (a lesion;
``data/mechanics.toml``, with sources).  Calcification specks are *inclusions*: far smaller
than a tet, they count as the tissue around them.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.meshcheck import points_inside
from phantomgen.core.phantom import LabelVolume, SurfacePhantom

DEFAULT_MECHANICS = Path(__file__).parent / "data" / "mechanics.toml"
BASE_TISSUES = ("adipose", "glandular", "skin", "mass")

# Sample points per tet, as barycentric coordinates (rows sum to 1).  Equal weights: every
# point stands for the same share of the tet's volume.
_A, _B = 0.5854101966249685, 0.1381966011250105  # the 4-point rule's interior points
_C, _D = 0.4, 0.1
_SAMPLES = {
    1: np.full((1, 4), 0.25),
    5: np.vstack([np.full((1, 4), 0.25), np.full((4, 4), _B) + (_A - _B) * np.eye(4)]),
}
_pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
_six = np.full((6, 4), _D)
_six[np.arange(6), _pairs[:, 0]] = _C
_six[np.arange(6), _pairs[:, 1]] = _C
_SAMPLES[11] = np.vstack([_SAMPLES[5], _six])


class MechanicsError(PhantomgenError):
    """A mechanics table or a tissue assignment that cannot be used."""


@dataclass(frozen=True)
class TissueLaw:
    """Small-strain parameters of one base tissue.

    Attributes
    ----------
    E_kpa : float
        Young's modulus, kPa.
    nu : float
        Poisson's ratio (nearly incompressible: 0.49–0.4999).
    density_kg_m3 : float
    source : str
    """

    name: str
    E_kpa: float
    nu: float
    density_kg_m3: float = 1000.0
    source: str = ""

    def __post_init__(self):
        if not (np.isfinite(self.E_kpa) and self.E_kpa > 0):
            raise MechanicsError(f"tissue {self.name!r}: E_kpa must be > 0, got {self.E_kpa!r}")
        if not (np.isfinite(self.nu) and 0.0 <= self.nu < 0.5):
            raise MechanicsError(
                f"tissue {self.name!r}: nu must be in [0, 0.5) (0.5 is incompressible, which "
                f"linear tets cannot represent; use 0.499 or 0.4999), got {self.nu!r}"
            )
        if not (np.isfinite(self.density_kg_m3) and self.density_kg_m3 > 0):
            raise MechanicsError(f"tissue {self.name!r}: density_kg_m3 must be > 0")

    @property
    def mu_kpa(self) -> float:
        """Shear modulus E / (2 (1 + ν)), kPa."""
        return self.E_kpa / (2.0 * (1.0 + self.nu))

    @property
    def kappa_kpa(self) -> float:
        """Bulk modulus E / (3 (1 − 2ν)), kPa."""
        return self.E_kpa / (3.0 * (1.0 - 2.0 * self.nu))


@dataclass(frozen=True)
class Mechanics:
    """The mechanics table: base tissues, FGT levels, law and mixing rule.

    Attributes
    ----------
    tissues : dict of str to TissueLaw
        At least adipose, glandular and skin.
    fgt_levels : dict of str to float
        Glandular volume fraction of each FGT level (the rest adipose).
    form : {"uncoupled", "coupled"}
        Neo-Hookean form (see :class:`fem.NeoHookean`).
    mixing : {"voigt", "reuss"}
    samples : {1, 5, 11}
        Sample points per tet for the tissue fractions.
    inclusions : tuple of str
        Surface materials that count as the tissue around them (calcifications).
    source_file : str
    """

    tissues: dict
    fgt_levels: dict = field(default_factory=lambda: {"fgt25": 0.25, "fgt75": 0.75, "fgt100": 1.0})
    form: str = "uncoupled"
    mixing: str = "voigt"
    samples: int = 11
    inclusions: tuple = ()
    source_file: str = ""

    def __post_init__(self):
        missing = [t for t in BASE_TISSUES if t not in self.tissues]
        if missing:
            raise MechanicsError(f"mechanics table lacks tissues {missing}; add [tissues.NAME]")
        if self.form not in ("uncoupled", "coupled"):
            raise MechanicsError(f"[law] form must be 'uncoupled' or 'coupled', got {self.form!r}")
        if self.mixing not in ("voigt", "reuss"):
            raise MechanicsError(f"[mixing] rule must be 'voigt' or 'reuss', got {self.mixing!r}")
        if self.samples not in _SAMPLES:
            raise MechanicsError(f"[mixing] samples must be one of {sorted(_SAMPLES)}")
        for k, g in self.fgt_levels.items():
            if not 0.0 <= float(g) <= 1.0:
                raise MechanicsError(f"[fgt_levels] {k} must be a fraction in [0, 1], got {g!r}")

    def composition(self, material: str) -> dict:
        """Base-tissue volume fractions of a surface material name."""
        if material in self.fgt_levels:
            g = float(self.fgt_levels[material])
            return {"glandular": g, "adipose": 1.0 - g}
        if material in self.tissues:
            return {material: 1.0}
        raise MechanicsError(
            f"no mechanics for tissue {material!r}: add [tissues.{material}] or an "
            f"[fgt_levels] entry to the mechanics table (have {sorted(self.tissues)})"
        )

    def to_dict(self) -> dict:
        """JSON-ready record of every parameter used."""
        return {
            "source_file": self.source_file,
            "form": self.form,
            "mixing": self.mixing,
            "samples_per_tet": self.samples,
            "fgt_levels": dict(self.fgt_levels),
            "inclusions": list(self.inclusions),
            "tissues": {
                k: {
                    "E_kpa": t.E_kpa,
                    "nu": t.nu,
                    "mu_kpa": t.mu_kpa,
                    "kappa_kpa": t.kappa_kpa,
                    "density_kg_m3": t.density_kg_m3,
                    "source": t.source,
                }
                for k, t in self.tissues.items()
            },
        }


def load_mechanics(path: str | Path | None = None) -> Mechanics:
    """Read the shipped mechanics table, overridden by the entries of ``path``.

    Parameters
    ----------
    path : str or Path, optional
        A TOML file in the format of ``phantomgen/compress/data/mechanics.toml``; its
        ``[tissues.NAME]`` entries replace the shipped ones of the same name.

    Raises
    ------
    MechanicsError
        Unreadable file or an invalid entry (the message names it).
    """

    def read(p: Path) -> dict:
        try:
            return tomllib.loads(p.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise MechanicsError(f"cannot read mechanics table {p}: {exc}") from exc

    doc = read(DEFAULT_MECHANICS)
    files = [str(DEFAULT_MECHANICS)]
    if path is not None:
        user = read(Path(path))
        files.append(str(path))
        doc["tissues"] = {**doc.get("tissues", {}), **user.get("tissues", {})}
        for key in ("law", "mixing", "fgt_levels", "inclusions"):
            doc[key] = {**doc.get(key, {}), **user.get(key, {})}
    tissues = {}
    for name, e in doc.get("tissues", {}).items():
        try:
            tissues[name] = TissueLaw(
                name,
                float(e["E_kpa"]),
                float(e["nu"]),
                float(e.get("density_kg_m3", 1000.0)),
                str(e.get("source", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, MechanicsError):
                raise
            raise MechanicsError(f"[tissues.{name}] needs numeric E_kpa and nu: {exc}") from exc
    return Mechanics(
        tissues=tissues,
        fgt_levels={k: float(v) for k, v in doc.get("fgt_levels", {}).items()},
        form=str(doc.get("law", {}).get("form", "uncoupled")),
        mixing=str(doc.get("mixing", {}).get("rule", "voigt")),
        samples=int(doc.get("mixing", {}).get("samples", 11)),
        inclusions=tuple(str(m) for m in doc.get("inclusions", {}).get("materials", ())),
        source_file=" + ".join(files),
    )


def tet_sample_points(nodes: np.ndarray, tets: np.ndarray, samples: int = 11) -> np.ndarray:
    """(m, s, 3) mm: the sample points of every tet (fixed barycentric positions)."""
    if samples not in _SAMPLES:
        raise MechanicsError(f"samples must be one of {sorted(_SAMPLES)}, got {samples}")
    corners = np.asarray(nodes, float)[np.asarray(tets)]  # (m, 4, 3)
    return np.einsum("sk,mkd->msd", _SAMPLES[samples], corners)


def without_inclusions(phantom: SurfacePhantom, inclusions) -> SurfacePhantom:
    """The phantom without its inclusion surfaces (their volume counts as their parent's).

    Raises
    ------
    MechanicsError
        An inclusion with surfaces inside it (an inclusion is a leaf: a speck).
    """
    drop = {s.name for s in phantom.surfaces if s.material in set(inclusions)}
    if not drop:
        return phantom
    nested = [s.name for s in phantom.surfaces if s.parent in drop]
    if nested:
        raise MechanicsError(
            f"surfaces {nested[:3]} lie inside an inclusion ({sorted(drop)[:3]}); an "
            "inclusion material (mechanics [inclusions]) must not hold other surfaces"
        )
    kept = tuple(s for s in phantom.surfaces if s.name not in drop)
    return SurfacePhantom(kept, phantom.label_volume, phantom.provenance, phantom.compression)


def material_fractions_from_surfaces(
    phantom: SurfacePhantom, nodes: np.ndarray, tets: np.ndarray, samples: int = 11
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Volume fraction of every surface material in every tet (winding numbers).

    A sample point belongs to the deepest surface that contains it (surfaces are nested,
    listed parents first).  Points outside the outer surface — the tet mesh is built from a
    coarsened copy of it, so a few sample points of boundary tets fall just outside — count
    as the outer surface's material.

    Returns
    -------
    fractions : (m, k) float64
        Rows sum to 1.
    names : tuple of k str
        The material names, in the order of the phantom's surfaces (duplicates merged).
    """
    pts = tet_sample_points(nodes, tets, samples).reshape(-1, 3)
    names = tuple(dict.fromkeys(s.material for s in phantom.surfaces))
    index = {q.name: j for j, q in enumerate(phantom.surfaces)}
    deepest = np.zeros(len(pts), np.int64)  # index into phantom.surfaces
    for i, s in enumerate(phantom.surfaces[1:], start=1):
        # a child lies inside its parent, so only points already inside the parent are tested
        if s.parent is None:
            cand = np.arange(len(pts))
        else:
            cand = np.flatnonzero(deepest == index[s.parent])
        if len(cand):
            inside = points_inside(s.vertices, s.faces, pts[cand])
            deepest[cand[inside]] = i
    mat_index = np.array([names.index(s.material) for s in phantom.surfaces])[deepest]
    m = len(tets)
    counts = np.bincount(
        np.repeat(np.arange(m), samples) * len(names) + mat_index, minlength=m * len(names)
    ).reshape(m, len(names))
    return counts / float(samples), names


def material_fractions_from_labels(
    labels: LabelVolume, nodes: np.ndarray, tets: np.ndarray, samples: int = 11
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Volume fraction of every label tissue in every tet (nearest voxel per sample point).

    Air samples (label 0, or outside the volume) are dropped and the rest renormalized; a tet
    whose samples are all air counts as skin (it sits on the coarsened outer boundary).

    Returns
    -------
    fractions : (m, k) float64
    names : tuple of k str
        Tissue names of the non-air labels, ordered by label value.
    """
    pts = tet_sample_points(nodes, tets, samples).reshape(-1, 3)
    lab = labels.labels
    idx = np.rint((pts[:, ::-1] - np.asarray(labels.origin_mm)) / np.asarray(labels.spacing_mm))
    idx = idx.astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.asarray(lab.shape)), axis=1)
    val = np.zeros(len(pts), np.int64)
    val[ok] = lab[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    values = sorted(k for k in labels.label_names if k != 0)
    names = tuple(labels.label_names[k] for k in values)
    lut = np.full(256, -1, np.int64)
    lut[values] = np.arange(len(values))
    col = lut[val]
    m = len(tets)
    row = np.repeat(np.arange(m), samples)
    keep = col >= 0
    counts = (
        np.bincount(row[keep] * len(names) + col[keep], minlength=m * len(names))
        .reshape(m, len(names))
        .astype(np.float64)
    )
    tot = counts.sum(axis=1)
    if "skin" in names:
        counts[tot == 0, names.index("skin")] = 1.0
    tot = counts.sum(axis=1)
    if (tot == 0).any():
        raise MechanicsError(
            f"{int((tot == 0).sum())} tets lie outside the label volume's tissue and there is "
            "no 'skin' label to give them; use the surfaces as the material source"
        )
    return counts / tot[:, None], names


def base_fractions(fractions: np.ndarray, names, mechanics: Mechanics) -> np.ndarray:
    """(m, 4) volume fractions of adipose, glandular, skin and mass (BASE_TISSUES order)."""
    comp = np.zeros((len(names), len(BASE_TISSUES)))
    for i, name in enumerate(names):
        for t, f in mechanics.composition(name).items():
            if t not in BASE_TISSUES:
                raise MechanicsError(f"tissue {t!r} is not a base tissue {BASE_TISSUES}")
            comp[i, BASE_TISSUES.index(t)] += f
    return np.asarray(fractions, float) @ comp


def mixed_moduli(base: np.ndarray, mechanics: Mechanics) -> dict:
    """Per-tet μ, κ (kPa) and density (kg/m³) mixed from base-tissue fractions (m, 3).

    Voigt: μ = Σ fᵢ μᵢ (likewise κ); Reuss: 1/μ = Σ fᵢ / μᵢ.  Density is always the
    volume-weighted mean.
    """
    laws = [mechanics.tissues[t] for t in BASE_TISSUES]
    mu = np.array([t.mu_kpa for t in laws])
    kappa = np.array([t.kappa_kpa for t in laws])
    rho = np.array([t.density_kg_m3 for t in laws])
    if mechanics.mixing == "voigt":
        mu_t, kappa_t = base @ mu, base @ kappa
    else:
        mu_t, kappa_t = 1.0 / (base @ (1.0 / mu)), 1.0 / (base @ (1.0 / kappa))
    return {"mu_kpa": mu_t, "kappa_kpa": kappa_t, "density_kg_m3": base @ rho}


def material_ids(moduli: dict, decimals: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Group tets with identical (μ, κ, ρ) into material ids.

    Returns
    -------
    ids : (m,) int64
        Material id per tet.
    table : (k, 3) float64
        μ (kPa), κ (kPa), ρ (kg/m³) of each id.
    """
    rows = np.stack([moduli["mu_kpa"], moduli["kappa_kpa"], moduli["density_kg_m3"]], axis=1)
    table, ids = np.unique(np.round(rows, decimals), axis=0, return_inverse=True)
    return ids.reshape(-1).astype(np.int64), table
