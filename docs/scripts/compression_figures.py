"""Figures of docs/compression.md (FE model): the compressed default breast, the comparison.

Usage: python docs/scripts/compression_figures.py

The default breast (``phantomgen run``'s subject) compressed CC to 50 % by the FE model and by
the simple model; every number printed here is quoted in the docs.
"""

import json
from pathlib import Path

import numpy as np
import pyvista as pv

from phantomgen.compress.fe import FEOptions, plot_force_thickness
from phantomgen.pipeline.compare import compare_models, comparison_figure
from templates import DEFAULT_REQUEST, morph

pv.OFF_SCREEN = True
IMG = Path(__file__).resolve().parents[1] / "img"


def poly(s):
    return pv.PolyData(s.vertices, np.hstack([np.full((len(s.faces), 1), 3), s.faces]).ravel())


ph = morph(DEFAULT_REQUEST)
h = float(np.ptp(ph.outer.vertices[:, 2]))
table, simple, fe, images = compare_models(ph, FEOptions(thickness_mm=0.5 * h))
comparison_figure(ph, simple, fe, images, IMG / "compression_fe_vs_simple.png")
plot_force_thickness(fe.record, IMG / "compression_force_thickness.png")

# The deformed tet mesh (von Mises stress) beside the carried gland surface, and the same
# breast by the simple model.
mesh = fe.mesh
x = mesh.nodes + np.asarray(fe.result.displacement)
cells = np.hstack([np.full((len(mesh.tets), 1), 4), mesh.tets]).ravel()
grid = pv.UnstructuredGrid(cells, np.full(len(mesh.tets), pv.CellType.TETRA), x)
s = np.asarray(fe.result.cauchy_stress)
dev = s - np.trace(s, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)
grid.cell_data["von Mises (kPa)"] = np.sqrt(1.5 * np.einsum("mij,mij->m", dev, dev))
pl = pv.Plotter(off_screen=True, window_size=(1500, 560), shape=(1, 3), border=False)
pl.subplot(0, 0)
pl.add_mesh(poly(ph.outer), color="#d8a080", opacity=0.25)
pl.add_mesh(poly(ph.surface("fgt25")), color="#c04050", smooth_shading=True)
pl.add_text("uncompressed", font_size=10)
pl.subplot(0, 1)
clipped = grid.clip(normal="y", origin=(0, float(np.median(x[:, 1])), 0))
pl.add_mesh(clipped, scalars="von Mises (kPa)", cmap="viridis", show_edges=True, clim=(0, 6))
pl.add_text(f"FE, {len(mesh.tets)} tets (clipped at mid-y)", font_size=10)
pl.subplot(0, 2)
pl.add_mesh(poly(fe.phantom.outer), color="#d8a080", opacity=0.25)
pl.add_mesh(poly(fe.phantom.surface("fgt25")), color="#c04050", smooth_shading=True)
pl.add_mesh(poly(simple[0].surface("fgt25")), color="#3060c0", opacity=0.35)
pl.add_text("carried surfaces: FE (red) vs simple (blue)", font_size=10)
pl.link_views()
pl.camera_position = [(150, -380, 120), (60, 0, 0), (0, 0, 1)]
pl.screenshot(IMG / "compression_fe_render.png")
pl.close()

brief = {k: v for k, v in table.items() if k not in ("imaging",)}
brief["imaging"] = {k: v for k, v in table.get("imaging", {}).items() if k != "view"}
brief["fe_record"] = {
    k: fe.record[k]
    for k in (
        "thickness_reached_mm",
        "plate_force_N",
        "contact_area_mm2",
        "mean_contact_pressure_kpa",
        "peak_contact_pressure_kpa",
        "mesh_volume_change",
        "max_abs_relative_volume_change",
        "min_J",
        "inverted_elements",
        "max_principal_stretch",
        "timings",
        "carry",
    )
}
print(json.dumps(brief, indent=1, default=float))
