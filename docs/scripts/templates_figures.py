"""Figures of docs/templates.md: the gallery (size x density), shape modes, mid-slices.

Usage: python docs/scripts/templates_figures.py

Every picture is a real morph of the shipped library (1 mm voxels, surfaces built and
checked); the figures printed here are quoted in the docs.
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyvista as pv  # noqa: E402

from phantomgen.core.phantom import glandular_fraction  # noqa: E402
from templates import MorphRequest, load_library, morph  # noqa: E402
from templates.shape import sized_shape  # noqa: E402

pv.OFF_SCREEN = True
IMG = Path(__file__).resolve().parents[1] / "img"
lib = load_library()


def poly(s):
    return pv.PolyData(s.vertices, np.hstack([np.full((len(s.faces), 1), 3), s.faces]).ravel())


# 1. Gallery: volumes x densities, mean shape.
volumes, densities = (300.0, 900.0, 1800.0), (0.08, 0.25, 0.5)
pl = pv.Plotter(off_screen=True, window_size=(1500, 1200), shape=(3, 3), border=False)
slices = {}
records = []
for i, gf in enumerate(densities):
    for j, vol in enumerate(volumes):
        ph = morph(MorphRequest(vol, gf, seed=0, shape=()), lib)
        m = ph.provenance["measured"]
        records.append(
            {
                "volume_ml": vol,
                "glandular_fraction": gf,
                "surface_volume_ml": m["volume_ml"],
                "labels_glandular_fraction": glandular_fraction(ph.label_volume.labels),
                "templates": [t["name"] for t in ph.provenance["templates"]],
                "faces": m["faces"],
            }
        )
        print(json.dumps(records[-1]))
        pl.subplot(i, j)
        pl.add_mesh(poly(ph.surface("breast")), color="#d8a080", opacity=0.15)
        pl.add_mesh(poly(ph.surface("fgt25")), color="#c04050", smooth_shading=True)
        pl.add_text(
            f"{vol:.0f} mL, {100 * gf:.0f} % ({ph.provenance['templates'][0]['name']})",
            font_size=9,
        )
        pl.camera_position = [(300, -300, 150), (50, 0, 0), (0, 0, 1)]
        pl.camera.zoom(1.0 if vol < 1000 else 0.8)
        slices[(vol, gf)] = ph.label_volume
pl.screenshot(str(IMG / "templates_gallery.png"))

# 2. Mid-slices (z through the nipple) of the label volumes of the 900 mL column.
fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
cmap = matplotlib.colors.ListedColormap(
    ["white", "#e6b89c", "#f5e6c8", "#e0a0a0", "#c05060", "#601020"]
)
for ax, gf in zip(axes, densities, strict=True):
    lv = slices[(900.0, gf)]
    lab = lv.labels
    z = int(np.argmax((lab >= 1).sum(axis=(1, 2))))
    ext = [
        lv.origin_mm[2],
        lv.origin_mm[2] + lab.shape[2] * lv.spacing_mm[2],
        lv.origin_mm[1],
        lv.origin_mm[1] + lab.shape[1] * lv.spacing_mm[1],
    ]
    ax.imshow(
        lab[z], cmap=cmap, vmin=0, vmax=5, origin="lower", extent=ext, interpolation="nearest"
    )
    ax.set_title(f"900 mL, glandular {100 * gf:.0f} %: slice z = {z}")
    ax.set_xlabel("x (mm, chest wall at 0)")
axes[0].set_ylabel("y (mm)")
fig.tight_layout()
fig.savefig(IMG / "templates_slices.png", dpi=110)

# 3. Shape modes: mean and +-2 sd of the first two modes, 900 mL, seen from above (z).
space = lib.shape_space
fig, axes = plt.subplots(1, 2, figsize=(10, 4))
for ax, mode in zip(axes, range(2), strict=True):
    for c, style in ((-2.0, "--"), (0.0, "-"), (2.0, ":")):
        coords = np.zeros(space.n_modes)
        coords[mode] = c
        v = sized_shape(space.shape(coords), space.faces, space.landmark_idx, 900.0)
        near = np.abs(v[:, 2]) < 4.0
        order = np.argsort(np.arctan2(v[near, 1], v[near, 0] - 1.0))
        ax.plot(v[near, 0][order], v[near, 1][order], style, label=f"{c:+.0f} sd")
    ax.set_aspect("equal")
    ax.set_title(f"mode {mode + 1} (sd {space.sigma[mode]:.3f} of unit-volume shape)")
    ax.set_xlabel("x (mm)")
    ax.legend()
axes[0].set_ylabel("y (mm), section |z| < 4 mm")
fig.tight_layout()
fig.savefig(IMG / "templates_modes.png", dpi=110)
print(
    json.dumps({"sigma": space.sigma.tolist(), "template_coords": space.coords.round(2).tolist()})
)
