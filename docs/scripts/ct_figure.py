"""Figures and numbers for docs/ct.md: a simulated breast CT of the default subject.

Usage: python docs/scripts/ct_figure.py [voxel_mm]   (default 0.5; writes docs/img/ct_slices.png
and docs/img/ct_cupping.png, prints timings and measured noise / cupping as JSON)
"""

import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from phantomgen.subject.ctsim import CTSimParams, cupping_profile, noise_sigma, simulate_ct  # noqa: E402
from phantomgen.subject.synth import DEFAULT_SEED, default_subject_params, synthesize  # noqa: E402

img = Path(__file__).resolve().parents[1] / "img"
voxel = float(sys.argv[1]) if len(sys.argv) > 1 else 0.5
out = {"voxel_mm": voxel}

t = time.perf_counter()
lv = synthesize(default_subject_params(), voxel, DEFAULT_SEED)
out["synth_s"] = round(time.perf_counter() - t, 2)
out["label_shape_zyx"] = list(lv.labels.shape)

p = CTSimParams()
times = []
cts = []
for seed in (1, 2):
    t = time.perf_counter()
    cts.append(simulate_ct(lv, seed=seed, params=p))
    times.append(time.perf_counter() - t)
ct = cts[0]
out["ct_shape_zyx"] = list(ct.shape)
out["ct_voxels_million"] = round(ct.values.size / 1e6, 1)
out["simulate_ct_s"] = [round(s, 2) for s in times]

# noise: difference of two seeds / sqrt 2, inside the breast, per depth
sp = ct.spacing_mm
x_mm = ct.origin_mm[2] + sp[2] * np.arange(ct.shape[2])
f = np.repeat(
    np.repeat(
        np.repeat(lv.labels, round(lv.spacing_mm[0] / sp[0]), 0), round(lv.spacing_mm[1] / sp[1]), 1
    ),
    round(lv.spacing_mm[2] / sp[2]),
    2,
)
f = f[: ct.shape[0], : ct.shape[1], : ct.shape[2]]
diff = (cts[0].values - cts[1].values) / np.sqrt(2.0)
length = ct.metadata["breast_length_mm"]
rows = []
for depth in (5.0, 0.25 * length, 0.5 * length, 0.75 * length, length - 5.0):
    k = int(np.argmin(np.abs(x_mm - depth)))
    sel = f[:, :, k] == 2
    rows.append(
        {
            "x_mm": round(float(x_mm[k]), 1),
            "sigma_measured": round(float(diff[:, :, k][sel].std()), 2),
            "sigma_model": round(float(noise_sigma(x_mm[k], length, p)), 2),
        }
    )
out["noise"] = rows
out["breast_length_mm"] = round(length, 1)
out["chest_wall_radius_mm"] = round(max(r for r in ct.metadata["slice_radius_mm"] if r), 1)

# mean CT per tissue (nearest label), whole breast
tv = {}
for k, name in ((2, "adipose"), (3, "fgt25"), (4, "fgt75"), (5, "fgt100"), (1, "skin"), (0, "air")):
    sel = f == k
    tv[name] = round(float(ct.values[sel].mean()), 1) if sel.any() else None
out["mean_ct_by_label"] = tv

# figure 1: coronal (constant x) and sagittal (constant y) slices, truth and CT
kx = int(np.argmin(np.abs(x_mm - 0.3 * length)))
zc, yc = ct.metadata["slice_centre_zy_mm"][kx]
ky = int(round((yc - ct.origin_mm[1]) / sp[1]))
ext_cor = [
    ct.origin_mm[1],
    ct.origin_mm[1] + sp[1] * ct.shape[1],
    ct.origin_mm[0],
    ct.origin_mm[0] + sp[0] * ct.shape[0],
]
ext_sag = [
    ct.origin_mm[2],
    ct.origin_mm[2] + sp[2] * ct.shape[2],
    ct.origin_mm[0],
    ct.origin_mm[0] + sp[0] * ct.shape[0],
]
win = dict(cmap="gray", vmin=9750, vmax=10250, origin="lower")
fig, axs = plt.subplots(
    2,
    2,
    figsize=(10, 8.4),
    dpi=100,
    layout="constrained",
    gridspec_kw={"width_ratios": [ct.shape[1] * sp[1], ct.shape[2] * sp[2]]},
)
axs[0, 0].imshow(
    f[:, :, kx],
    cmap="viridis",
    vmin=0,
    vmax=5,
    origin="lower",
    extent=ext_cor,
    interpolation="nearest",
)
axs[0, 0].set_title(f"truth labels, coronal x = {x_mm[kx]:.1f} mm")
axs[0, 1].imshow(
    f[:, ky, :],
    cmap="viridis",
    vmin=0,
    vmax=5,
    origin="lower",
    extent=ext_sag,
    interpolation="nearest",
)
axs[0, 1].set_title(f"truth labels, sagittal y = {yc:.1f} mm")
axs[1, 0].imshow(ct.values[:, :, kx], extent=ext_cor, **win)
axs[1, 0].set_title("simulated CT, coronal (window 9750-10250)")
im = axs[1, 1].imshow(ct.values[:, ky, :], extent=ext_sag, **win)
axs[1, 1].set_title("simulated CT, sagittal")
for ax in axs[:, 0]:
    ax.set_xlabel("y [mm]")
    ax.set_ylabel("z [mm]")
for ax in axs[:, 1]:
    ax.set_xlabel("x [mm] (chest wall at 0)")
fig.colorbar(im, ax=axs[1, :], shrink=0.8, label="CT number")
fig.savefig(img / "ct_slices.png")

# figure 2: adipose signal against normalised radius in that slice, and the seed's quadratic
r = np.hypot(
    *np.meshgrid(
        ct.origin_mm[0] + sp[0] * np.arange(ct.shape[0]) - zc,
        ct.origin_mm[1] + sp[1] * np.arange(ct.shape[1]) - yc,
        indexing="ij",
    )
)
xr = p.cupping_x_edge * r / out["chest_wall_radius_mm"]
sel = f[:, :, kx] == 2
bins = np.arange(0, 56, 2.5)
idx = np.digitize(xr[sel], bins)
vals = ct.values[:, :, kx][sel]
centres, meds = [], []
for b in range(1, len(bins)):
    m = idx == b
    if m.sum() > 50:
        centres.append(0.5 * (bins[b - 1] + bins[b]))
        meds.append(float(np.median(vals[m])))
xx = np.linspace(0, 55, 200)
fig, ax = plt.subplots(figsize=(5.6, 3.4), dpi=100)
ax.plot(xr[sel][::40], vals[::40], ",", color="0.6", label="adipose voxels")
ax.plot(centres, meds, "o", ms=4, label="median per ring")
ax.plot(xx, p.adipose + cupping_profile(xx, p), "k-", lw=1, label="0.13x² − 0.64x + 9858")
ax.set_xlabel("normalised radius x (chest-wall radius = 50)")
ax.set_ylabel("CT number")
ax.set_ylim(9700, 10300)
ax.legend(fontsize=8, loc="upper left")
fig.tight_layout()
fig.savefig(img / "ct_cupping.png")

print(json.dumps(out, indent=1))
