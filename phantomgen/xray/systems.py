"""Mammography / tomosynthesis system presets and user-defined systems (TOML).

A system is the DBT sweep geometry (:class:`~phantomgen.core.geometry.SystemGeometry`)
plus what an imaging chain and a DICOM header need: the DM and DBT pixel pitch,
the beam quality, whether DM uses an anti-scatter grid, and the vendor's names.

Presets (geometry as given in ``../shared/DESIGN.md``; verify before relying on them):

========================================  =====  =====  ======  ==============  ===========
system                                    arc    views  SID mm  pivot           pixel
========================================  =====  =====  ======  ==============  ===========
Siemens Mammomat Inspiration              ±25°   25     650     600 mm from     85 µm,
                                                                source (50 mm   fixed
                                                                above detector) detector
Hologic Selenia Dimensions                ±7.5°  15     700     at the detector 70 µm DM,
                                                                                140 µm DBT,
                                                                                rotating
GE Senographe Essential                   ±12.5° 9      660     40 mm above     100 µm,
                                                                the detector    fixed
========================================  =====  =====  ======  ==============  ===========

A user system is a TOML file with the same fields as :class:`ImagingSystem`
(``[geometry]`` table for the sweep), see ``docs/xray.md`` and ``docs/imaging.md``.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from phantomgen.core.geometry import SIEMENS_LIKE, GeometryError, SystemGeometry


@dataclass(frozen=True)
class ImagingSystem:
    """One x-ray system.

    Attributes
    ----------
    name : str
        Identifier (``"siemens-mammomat-inspiration"``).
    manufacturer, model : str
        As written to DICOM (Manufacturer, ManufacturerModelName).
    geometry : SystemGeometry
        Sweep geometry; its ``pixel_mm`` is the DBT projection pitch.
    dm_pixel_mm : float
        Pitch of the DM ("2D") image.
    dm_spectrum, dbt_spectrum : str
        Beam quality presets (:data:`phantomgen.xray.spectra.PRESETS` keys).
    dm_kvp, dbt_kvp : float
        Tube voltage used with those presets.
    dm_grid : bool
        DM uses an anti-scatter grid (DBT: none, as on these systems).
    focal_spot_mm : float
        Nominal focal spot size.
    """

    name: str
    manufacturer: str
    model: str
    geometry: SystemGeometry
    dm_pixel_mm: float
    dm_spectrum: str = "W/Rh"
    dbt_spectrum: str = "W/Rh"
    dm_kvp: float = 28.0
    dbt_kvp: float = 29.0
    dm_grid: bool = True
    focal_spot_mm: float = 0.3

    def __post_init__(self):
        g = self.geometry
        if not (0 < g.source_to_pivot_mm <= g.source_to_detector_mm):
            raise GeometryError(
                f"system {self.name!r}: source_to_pivot_mm must be in (0, source_to_detector_mm]"
                f" = (0, {g.source_to_detector_mm}], got {g.source_to_pivot_mm}"
            )
        if g.n_views < 1 or g.arc_deg < 0 or g.pixel_mm <= 0 or self.dm_pixel_mm <= 0:
            raise GeometryError(
                f"system {self.name!r}: need n_views >= 1, arc_deg >= 0 and positive pixel sizes"
            )

    def dm_geometry(self) -> SystemGeometry:
        """The single-view DM geometry (0°, DM pitch)."""
        return replace(self.geometry, pixel_mm=self.dm_pixel_mm, n_views=1, arc_deg=0.0)

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, ImagingSystem] = {
    s.name: s
    for s in (
        ImagingSystem(
            "siemens-mammomat-inspiration",
            "Siemens Healthineers",
            "MAMMOMAT Inspiration",
            SIEMENS_LIKE,
            dm_pixel_mm=0.085,
            dm_kvp=28.0,
            dbt_kvp=28.0,
        ),
        ImagingSystem(
            "hologic-selenia-dimensions",
            "Hologic",
            "Selenia Dimensions",
            SystemGeometry(
                "hologic-selenia-dimensions", 700.0, 700.0, 0.140, 15.0, 15, detector_rotates=True
            ),
            dm_pixel_mm=0.070,
            dm_spectrum="W/Rh",
            dbt_spectrum="W/Al",
            dm_kvp=29.0,
            dbt_kvp=31.0,
        ),
        ImagingSystem(
            "ge-senographe-essential",
            "GE Healthcare",
            "Senographe Essential",
            SystemGeometry("ge-senographe-essential", 660.0, 620.0, 0.100, 25.0, 9),
            dm_pixel_mm=0.100,
            dm_spectrum="Mo/Rh",
            dbt_spectrum="Mo/Rh",
            dm_kvp=28.0,
            dbt_kvp=29.0,
        ),
    )
}


def load_system(name_or_path: str | Path) -> ImagingSystem:
    """A preset by name, or a user system from a TOML file.

    The TOML holds the :class:`ImagingSystem` fields at top level and a
    ``[geometry]`` table with the :class:`SystemGeometry` fields (``name`` may be
    left out there).  Unknown or missing keys are errors naming the key.
    """
    key = str(name_or_path)
    if key in PRESETS:
        return PRESETS[key]
    path = Path(key)
    if not path.is_file():
        raise GeometryError(
            f"unknown system {key!r}: not a preset ({', '.join(PRESETS)}) and no such TOML file"
        )
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise GeometryError(f"{path}: not valid TOML ({exc})") from exc
    geo = dict(doc.pop("geometry", {}) or {})
    geo.setdefault("name", doc.get("name", path.stem))
    for cls, d, where in ((SystemGeometry, geo, "[geometry]"), (ImagingSystem, doc, "top level")):
        names = {f.name for f in fields(cls)} - ({"geometry"} if cls is ImagingSystem else set())
        unknown = sorted(set(d) - names)
        if unknown:
            raise GeometryError(
                f"{path}: unknown keys at {where}: {unknown}; allowed {sorted(names)}"
            )
    try:
        geometry = SystemGeometry(**geo)
        return ImagingSystem(geometry=geometry, **doc)
    except TypeError as exc:
        raise GeometryError(f"{path}: {exc}") from exc
