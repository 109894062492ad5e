"""Figures of `phantomgen run` output for README.md, docs/projector.md and docs/compression.md.

Usage: python docs/scripts/run_figures.py RUN_DIR   (RUN_DIR written by `phantomgen run`)
"""

import json
import sys
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from phantomgen.core.folder import read_phantom  # noqa: E402

run_dir = Path(sys.argv[1])
img = Path(__file__).resolve().parents[1] / "img"


def load(name):
    with np.load(run_dir / "projections" / f"{name}.npz") as z:
        meta = json.loads(str(z["meta"]))
        return {k: z[k] for k in meta["surfaces"]}, meta


def gland_path(lengths):
    # Glandular-equivalent path: fgt25 counts 0.25, fgt75 0.75, fgt100 1.0 (nested surfaces).
    return 0.25 * lengths["fgt25"] + 0.5 * lengths["fgt75"] + 0.25 * lengths["fgt100"]


cc, cc_meta = load("dm")
d0, d0_meta = load("dbt_00")
dmid, _ = load("dbt_12")
fig, ax = plt.subplots(1, 3, figsize=(13, 5.2))
p = cc_meta["view"]["pixel_mm"][0]
extent = (0, cc["breast"].shape[1] * p, cc["breast"].shape[0] * p, 0)
im0 = ax[0].imshow(cc["breast"], cmap="gray", extent=extent)
ax[0].set(
    title="DM view: path length through the breast (mm)",
    xlabel="u (mm, chest wall → nipple)",
    ylabel="v (mm)",
)
fig.colorbar(im0, ax=ax[0], shrink=0.8)
im1 = ax[1].imshow(gland_path(cc), cmap="magma", extent=extent)
ax[1].set(title="DM view: glandular-equivalent path (mm)", xlabel="u (mm)")
fig.colorbar(im1, ax=ax[1], shrink=0.8)
p2 = d0_meta["view"]["pixel_mm"][0]
extent2 = (0, d0["breast"].shape[1] * p2, d0["breast"].shape[0] * p2, 0)
im2 = ax[2].imshow(gland_path(d0) - gland_path(dmid), cmap="RdBu_r", extent=extent2)
ax[2].set(title=f"DBT {d0_meta['angle_deg']:+.0f}° minus 0°: glandular path (mm)", xlabel="u (mm)")
fig.colorbar(im2, ax=ax[2], shrink=0.8)
fig.tight_layout()
fig.savefig(img / "projector_run.png", dpi=80)

# Compression: outlines of the outer surface before/after (sagittal section y = mid).
subject = read_phantom(run_dir / "subject", validate=False)
compressed = read_phantom(run_dir / "compressed", validate=False)
fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
model = compressed.compression.model
for phantom, colour, label in (
    (subject, "0.6", "uncompressed"),
    (compressed, "C3", f"{model} model"),
):
    v = phantom.outer.vertices
    for k, (i, j, title) in enumerate(((0, 2, "sagittal (x–z)"), (1, 2, "coronal (y–z)"))):
        ax[k].scatter(v[::7, i], v[::7, j], s=0.2, c=colour, label=label)
        ax[k].set(title=title, xlabel="xyz"[i] + " (mm)", ylabel="z (mm)", aspect="equal")
ax[0].legend(markerscale=20, loc="upper right")
fig.tight_layout()
fig.savefig(img / f"compression_{model}_run.png", dpi=80)

# README: the DM image and the central DBT projection, "for presentation", as written.
from PIL import Image  # noqa: E402

dm = np.asarray(Image.open(run_dir / "images" / "dm.png"))
dbt_pngs = sorted((run_dir / "images" / "dbt").glob("proj_*.png"))
central = dbt_pngs[len(dbt_pngs) // 2]
dbt = np.asarray(Image.open(central))
fig, ax = plt.subplots(1, 2, figsize=(10, 4.6))
ax[0].imshow(dm, cmap="gray")
ax[0].set(title="DM (for presentation)")
ax[1].imshow(dbt, cmap="gray")
ax[1].set(title=f"DBT central projection ({central.stem}, 2×2 binned)")
for a in ax:
    a.set_axis_off()
fig.tight_layout()
fig.savefig(img / "run_dm_dbt.png", dpi=90)
print("wrote", img / "projector_run.png", img / f"compression_{model}_run.png")
print("wrote", img / "run_dm_dbt.png")
