"""Figures for docs/segmentation.md: the segmentation steps on one simulated breast CT.

Usage: python docs/scripts/segmentation_figure.py [name volume_ml glandular_fraction seed]
(default: the benchmark's small_dense subject, 300 mL, 35 %, seed 11; CT seed 1).  Writes
docs/img/segmentation_steps.png (one coronal CT slice through the stages) and
docs/img/segmentation_threshold.png (the threshold signal per slice, the seed's Figure 6);
prints the evaluation as JSON.
"""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from phantomgen.ctsim import CTSimParams, simulate_ct  # noqa: E402
from phantomgen.segment import SegmentParams, segment_volume, truth_on_grid  # noqa: E402
from phantomgen.synth import SubjectParams, synthesize  # noqa: E402

img = Path(__file__).resolve().parents[1] / "img"
name, vol, gf, seed = "small_dense", 300.0, 0.35, 11
if len(sys.argv) == 5:
    name, vol, gf, seed = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])

labels = synthesize(SubjectParams.draw(seed, volume_ml=vol, glandular_fraction=gf), 0.5, seed)
ct = simulate_ct(labels, seed=1, params=CTSimParams())
res = segment_volume(ct, SegmentParams(surfaces=False), truth=labels, keep_steps=True)
st, rec = res.steps, res.record
lab = res.labels.labels
truth = truth_on_grid(labels, lab.shape, res.labels.spacing_mm, res.labels.origin_mm)
sp = res.labels.spacing_mm

# the coronal slice (constant x) with the most FGT
k = int(np.argmax((truth >= 3).sum(axis=(0, 1))))
rows = np.flatnonzero(st["breast"][:, :, k].any(axis=1))
cols = np.flatnonzero(st["breast"][:, :, k].any(axis=0))
crop = (slice(max(rows[0] - 8, 0), rows[-1] + 9), slice(max(cols[0] - 8, 0), cols[-1] + 9))
ext = (0, (crop[1].stop - crop[1].start) * sp[1], (crop[0].stop - crop[0].start) * sp[0], 0)


def sl(a):
    return np.asarray(a[:, :, k])[crop]


cls_cmap = ListedColormap(["black", "#d9b38c", "#f5e6a3", "#8fbf8f", "#3f8f5f", "#1f4f7f"])
sig = rec["threshold_signal"]
level = sig.get("adipose_level", 9858.0)
win = dict(cmap="gray", vmin=level - 60, vmax=level + 220, extent=ext)
fig, ax = plt.subplots(2, 4, figsize=(16, 8.6))
panels = [
    ("CT (simulated: cupping, blur, noise)", sl(st["ct"]), win),
    ("1. denoised (partial diffusion)", sl(st["denoised"]), win),
    ("3. scatter-corrected (adipose fit)", sl(st["corrected"]), win),
    (None, None, None),
    ("5. classified (> threshold)", sl(st["dense"]), dict(cmap="gray", extent=ext)),
    ("final labels", sl(lab), dict(cmap=cls_cmap, vmin=-0.5, vmax=5.5, extent=ext)),
    ("truth labels", sl(truth), dict(cmap=cls_cmap, vmin=-0.5, vmax=5.5, extent=ext)),
    (None, None, None),
]
for a, (title, data, kw) in zip(ax.flat, panels, strict=True):
    if title is None:
        continue
    im = a.imshow(data, interpolation="nearest", **kw)
    a.set_title(title, fontsize=10)
    a.set_xlabel("y (mm)")
    a.set_ylabel("z (mm)")
    if kw.get("cmap") == "gray" and "vmin" in kw:
        fig.colorbar(im, ax=a, fraction=0.046, label="CT number")
# masks: breast and skin mask over the corrected slice
a = ax[0, 3]
a.imshow(sl(st["corrected"]), **win)
a.contour(sl(st["breast"]), levels=[0.5], colors="c", linewidths=0.8, extent=ext, origin="upper")
sk = np.ma.masked_where(~sl(st["skin_mask"]), np.ones(sl(st["skin_mask"]).shape))
a.imshow(sk, cmap=ListedColormap(["m"]), alpha=0.5, extent=ext, interpolation="nearest")
a.set_title("2./4. breast (cyan), skin mask (magenta)", fontsize=10)
a.set_xlabel("y (mm)")
# radial profile: found vs simulated cupping, ring medians of adipose-classified voxels
a = ax[1, 3]
sc = rec["scatter_correction"]
md = ct.metadata
ca, cb = md["params"]["cupping_coeffs"]
s_ = md["params"]["cupping_x_edge"] / max(r for r in md["slice_radius_mm"] if r)
rg = np.asarray(sc["radius_mm"])
c = np.asarray(sc["coeffs_mm"])
a.plot(rg, np.asarray(sc["profile"]) - c[-1], ".", ms=3, color="0.5", label="ring medians, adipose")
a.plot(rg, np.polyval(c, rg) - c[-1], "b-", label="fitted profile P(r) - P(0)")
a.plot(rg, ca * (s_ * rg) ** 2 + cb * s_ * rg, "r--", label="simulated cupping")
r0 = sc["rounds"][0]["coeffs_mm"]
a.plot(rg, np.polyval(r0, rg) - r0[-1], "g:", label="round 0 (2 % ring quantile)")
a.set(xlabel="radius from slice centre (mm)", ylabel="CT number", title="3. cupping profile")
a.legend(fontsize=8)
fig.suptitle(
    f"{name} ({vol:g} mL, {100 * gf:g} % glandular): coronal slice {k} "
    f"(x = {rec['threshold_signal']['slice_position_mm'][k]:.1f} mm)"
)
fig.tight_layout()
fig.savefig(img / "segmentation_steps.png", dpi=90)
plt.close(fig)

# the threshold signal per slice (the seed's Figure 6)
x = np.asarray(sig["slice_position_mm"])
fig, a = plt.subplots(figsize=(8, 4.6))
a.plot(x, sig["raw"], ".", ms=4, color="0.4", label="raw (per slice)")
a.plot(x, sig["smoothed"], "-", color="tab:orange", label=f"{7}-point moving average")
a.plot(x, sig["fit"], "--", color="tab:green", label="2nd-degree fit")
a.plot(x, sig["applied"], "-", color="tab:blue", lw=2, label="applied (first 60: average)")
a.axhline(level, color="k", lw=0.8, ls=":", label=f"adipose level {level:.1f}")
g = sig.get("glandular_level")
if g is not None:
    a.axhline(level + 0.25 * (g - level), color="tab:red", lw=0.8, ls=":", label="FGT25 level")
a.set(xlabel="slice position x from the chest wall (mm)", ylabel="threshold (CT number)")
a.set_title(f"Threshold signal, {name} (rule {sig['rule']})")
a.legend(fontsize=8)
fig.tight_layout()
fig.savefig(img / "segmentation_threshold.png", dpi=90)
plt.close(fig)

ev = rec["evaluation"]
print(
    json.dumps(
        {
            "subject": name,
            "slice": k,
            "dice": ev["dice"],
            "glandular_fraction": ev["glandular_fraction"],
        },
        indent=1,
    )
)
