"""Label-slice figure and measured figures of the default subject for docs/synth.md."""

import json
import time
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.colors import ListedColormap

from phantomgen.core.meshcheck import validate_phantom
from phantomgen.core.phantom import SurfacePhantom, glandular_fraction
from phantomgen.subject.surfaces import surfaces_from_labels
from phantomgen.subject.synth import DEFAULT_SEED, default_subject_params, synthesize

p = default_subject_params()
t0 = time.perf_counter()
vol, info = synthesize(p, 0.5, DEFAULT_SEED, return_info=True)
t_syn = time.perf_counter() - t0
t0 = time.perf_counter()
surfs, sinfo = surfaces_from_labels(vol, return_info=True)
t_surf = time.perf_counter() - t0
t0 = time.perf_counter()
validate_phantom(SurfacePhantom(surfs, vol))
t_val = time.perf_counter() - t0
res = dict(
    t_synth=t_syn,
    t_surf=t_surf,
    t_validate=t_val,
    shape=vol.labels.shape,
    volume_ml=info["volume_ml"],
    gf=glandular_fraction(vol.labels),
    counts=info["label_counts"],
    sinfo=sinfo,
    surf_vol_ml={s.name: s.volume_mm3 / 1e3 for s in surfs},
)
print(json.dumps(res, indent=1, default=str))
# (the 3D render: docs/scripts/synth_render.py on a written phantom folder)
lab = vol.labels
cmap = ListedColormap(["black", "#c08060", "#f0e0b0", "#e08080", "#b03040", "#600010"])
h = 0.5
z0, y0, x0 = vol.origin_mm
nz, ny, nx = lab.shape
ext_x = (x0 - h / 2, x0 + (nx - 0.5) * h)
ext_y = (y0 - h / 2, y0 + (ny - 0.5) * h)
ext_z = (z0 - h / 2, z0 + (nz - 0.5) * h)
zz, yy, xx = [int(np.mean(a)) for a in np.nonzero(lab >= 3)]
fig, ax = plt.subplots(1, 3, figsize=(13, 4.6), gridspec_kw=dict(width_ratios=[ny, nx, nx]))
ax[0].imshow(
    lab[:, :, xx],
    cmap=cmap,
    vmin=-0.5,
    vmax=5.5,
    origin="lower",
    extent=(*ext_y, *ext_z),
    interpolation="nearest",
)
ax[0].set(
    title=f"coronal, x = {x0 + xx * h:.0f} mm", xlabel="y (mm, medial → lateral)", ylabel="z (mm)"
)
ax[1].imshow(
    lab[zz],
    cmap=cmap,
    vmin=-0.5,
    vmax=5.5,
    origin="lower",
    extent=(*ext_x, *ext_y),
    interpolation="nearest",
)
ax[1].set(
    title=f"axial, z = {z0 + zz * h:.0f} mm", xlabel="x (mm, chest wall → nipple)", ylabel="y (mm)"
)
im = ax[2].imshow(
    lab[:, yy],
    cmap=cmap,
    vmin=-0.5,
    vmax=5.5,
    origin="lower",
    extent=(*ext_x, *ext_z),
    interpolation="nearest",
)
ax[2].set(title=f"sagittal, y = {y0 + yy * h:.0f} mm", xlabel="x (mm)", ylabel="z (mm)")
cb = fig.colorbar(im, ax=ax, ticks=range(6), fraction=0.02)
cb.ax.set_yticklabels(["air", "skin", "adipose", "fgt25", "fgt75", "fgt100"])
plt.savefig(Path(__file__).resolve().parents[1] / "img" / "synth_slices.png", dpi=72)
