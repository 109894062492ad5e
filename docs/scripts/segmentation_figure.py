"""Figures for docs/segmentation.md: the segmentation steps on one simulated breast CT.

Usage: python docs/scripts/segmentation_figure.py [name volume_ml glandular_fraction seed]
(default: the benchmark's small_dense subject, 300 mL, 35 %, seed 11; CT seed 1).  Writes
docs/img/segmentation_steps.png (one coronal CT slice through the stages),
docs/img/segmentation_threshold.png (the threshold signal per slice, the seed's Figure 6) and
docs/img/segmentation_fig7_9.png (the seed's Figures 7-9 on the same slice: the binary FGT
classification before / after island removal and bridging, the ellipsoidal connection, the
targeted region growing, the volumetric pass, and the final FGT density levels, with the
voxels each step set / cleared in the slice and in the volume); prints the evaluation and
the counts as JSON.
"""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from scipy import ndimage  # noqa: E402

from phantomgen.subject.ctsim import CTSimParams, simulate_ct  # noqa: E402
from phantomgen.subject.segment import SegmentParams, segment_volume, truth_on_grid  # noqa: E402
from phantomgen.subject.synth import SubjectParams, synthesize  # noqa: E402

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
    ("3. scatter-corrected", sl(st["corrected"]), win),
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
# the cupping: what the correction subtracted in this slice against the simulated profile,
# both over the radius from the slice centre the simulator used (any scatter_method)
a = ax[1, 3]
sc = rec["scatter_correction"]
md = ct.metadata
ca, cb = md["params"]["cupping_coeffs"]
s_ = md["params"]["cupping_x_edge"] / max(r for r in md["slice_radius_mm"] if r)
zc, yc = md["slice_centre_zy_mm"][k]
zz = ct.origin_mm[0] + ct.spacing_mm[0] * np.arange(ct.shape[0])
yy = ct.origin_mm[1] + ct.spacing_mm[1] * np.arange(ct.shape[1])
rr = np.hypot(zz[:, None] - zc, yy[None, :] - yc)
inside = np.asarray(st["breast"][:, :, k])
field = np.asarray(st["denoised"][:, :, k], float) - np.asarray(st["corrected"][:, :, k], float)
pick = np.flatnonzero(inside.ravel())[:: max(1, int(inside.sum()) // 4000)]
a.plot(
    rr.ravel()[pick],
    field.ravel()[pick],
    ".",
    ms=2,
    color="0.5",
    label=f"subtracted field ({sc['method']})",
)
rg = np.linspace(0.0, float(rr[inside].max()), 200)
a.plot(rg, ca * (s_ * rg) ** 2 + cb * s_ * rg, "r--", label="simulated cupping")
a.set(xlabel="radius from slice centre (mm)", ylabel="CT number", title="3. cupping")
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

# the seed's Figures 7-9: the binary FGT mask of one slice through the connection steps;
# the slice: of those where the island/bridge, ellipse and ladder steps all changed pixels,
# the one where they changed most
seq = [
    ("classified FGT (after skin removal)", "fgt_initial", None),
    ("islands < 5 px removed, bridged", "fgt_islands", ("islands", "bridge")),
    ("ellipsoidal connection", "fgt_ellipse", ("ellipsoidal_connection",)),
    ("targeted region growing (ladders)", "fgt_ladder", ("region_growing",)),
    ("volumetric pass (other planes)", "fgt_volumetric", ("volumetric",)),
]
chg = rec["fgt_changes"]
per = np.stack(
    [
        (np.asarray(st[a]) != np.asarray(st[b])).sum(axis=(0, 1))
        for a, b in (("fgt_initial", "fgt_islands"), ("fgt_islands", "fgt_ellipse"))
        + (("fgt_ellipse", "fgt_ladder"),)
    ]
)
# ... among slices with true FGT (at least a quarter of the most) and at least 2 mm past the
# first one: the synthetic gland starts at a flat face parallel to the slices, and the slices
# within the blur of that face hold a partial-volume image of it (see the JSON)
t_fgt = (truth >= 3).sum(axis=(0, 1))
past = np.arange(t_fgt.size) >= np.flatnonzero(t_fgt)[0] + int(round(2.0 / sp[2]))
ok7 = (per > 0).all(axis=0) & (t_fgt >= 0.25 * t_fgt.max()) & past
score = np.where(ok7, per.sum(axis=0), -1)
k7 = int(np.argmax(score)) if score.max() >= 0 else k
rows7 = np.flatnonzero(st["breast"][:, :, k7].any(axis=1))
cols7 = np.flatnonzero(st["breast"][:, :, k7].any(axis=0))
crop7 = (slice(max(rows7[0] - 8, 0), rows7[-1] + 9), slice(max(cols7[0] - 8, 0), cols7[-1] + 9))
ext7 = (0, (crop7[1].stop - crop7[1].start) * sp[1], (crop7[0].stop - crop7[0].start) * sp[0], 0)


def sl7(a):
    return np.asarray(a[:, :, k7])[crop7]


masks = [sl7(st[key]).astype(bool) for _, key, _ in seq]
weight = (5.0, 100.0, 5.0, 1.0)  # zoom on the rarer changes first (ellipse, then 2D steps)
counts = []
moved = np.zeros(masks[0].shape)
for i in range(1, len(seq)):
    add = masks[i] & ~masks[i - 1]
    rem = masks[i - 1] & ~masks[i]
    moved = moved + weight[i - 1] * (add | rem)
    vol = {"added": 0, "removed": 0}
    for nm in seq[i][2]:
        vol = {kk: vol[kk] + chg[nm][kk] for kk in vol}
    counts.append(
        {
            "step": seq[i][0],
            "slice_added": int(add.sum()),
            "slice_removed": int(rem.sum()),
            "volume_added": vol["added"],
            "volume_removed": vol["removed"],
        }
    )
# zoom: the 100 x 100 px window of the slice where the steps changed most (weighted)
win = 100
dens = ndimage.uniform_filter(moved, size=win, mode="constant")
ci, cj = np.unravel_index(int(np.argmax(dens)), dens.shape)
zi = slice(int(np.clip(ci - win // 2, 0, moved.shape[0] - win)), None)
zi = slice(zi.start, zi.start + win)
zj = slice(int(np.clip(cj - win // 2, 0, moved.shape[1] - win)), None)
zj = slice(zj.start, zj.start + win)
zext = (zj.start * sp[1], zj.stop * sp[1], zi.stop * sp[0], zi.start * sp[0])


def rgb(prev, cur):
    """Tissue white, set by the step red, cleared by it blue, background black."""
    im = np.zeros(cur.shape + (3,))
    im[cur] = 1.0
    if prev is not None:
        im[cur & ~prev] = (1.0, 0.1, 0.1)
        im[prev & ~cur] = (0.2, 0.5, 1.0)
    return im


fig, ax = plt.subplots(3, 4, figsize=(16, 12.6))
for c in range(4):
    prev = masks[c - 1] if c else None
    title = seq[c][0]
    if c:
        n = counts[c - 1]
        title += (
            f"\nslice +{n['slice_added']} / -{n['slice_removed']}, "
            f"volume +{n['volume_added']} / -{n['volume_removed']}"
        )
    else:
        title += f"\nslice {int(masks[0].sum())} px, volume {chg['initial']} voxels"
    a = ax[0, c]
    a.imshow(rgb(prev, masks[c]), interpolation="nearest", extent=ext7)
    a.add_patch(
        plt.Rectangle(
            (zext[0], zext[3]), zext[1] - zext[0], zext[2] - zext[3], fill=False, ec="y", lw=1
        )
    )
    a.set_title(f"({'abcd'[c]}) {title}", fontsize=9)
    a = ax[1, c]
    a.imshow(
        rgb(None if prev is None else prev[zi, zj], masks[c][zi, zj]),
        interpolation="nearest",
        extent=zext,
    )
    a.set_title(f"({'abcd'[c]}) zoom (yellow box)", fontsize=9)
n = counts[3]
a = ax[2, 0]
a.imshow(rgb(masks[3], masks[4]), interpolation="nearest", extent=ext7)
a.set_title(
    f"(e) {seq[4][0]} (seed Fig. 8)\nslice +{n['slice_added']} / -{n['slice_removed']}, "
    f"volume +{n['volume_added']} / -{n['volume_removed']}",
    fontsize=9,
)
a = ax[2, 1]
a.imshow(rgb(masks[3][zi, zj], masks[4][zi, zj]), interpolation="nearest", extent=zext)
a.set_title("(e) zoom", fontsize=9)
lv = sl7(lab)
tr = sl7(truth)
lv_counts = {nm: int((lv == kk).sum()) for kk, nm in ((3, "fgt25"), (4, "fgt75"), (5, "fgt100"))}
tr_counts = {nm: int((tr == kk).sum()) for kk, nm in ((3, "fgt25"), (4, "fgt75"), (5, "fgt100"))}
for a, im, cnt, t in (
    (ax[2, 2], lv, lv_counts, "(f) final labels, FGT density levels (seed Fig. 9)"),
    (ax[2, 3], tr, tr_counts, "truth labels (nearest neighbour on the CT grid)"),
):
    a.imshow(im, cmap=cls_cmap, vmin=-0.5, vmax=5.5, interpolation="nearest", extent=ext7)
    a.set_title(
        f"{t}\nfgt25 / fgt75 / fgt100: {cnt['fgt25']} / {cnt['fgt75']} / {cnt['fgt100']} px",
        fontsize=9,
    )
for a in ax.flat:
    a.set_xlabel("y (mm)")
    a.set_ylabel("z (mm)")
handles = [
    plt.Rectangle((0, 0), 1, 1, color=c)
    for c in (
        "white",
        (1.0, 0.1, 0.1),
        (0.2, 0.5, 1.0),
        "#d9b38c",
        "#f5e6a3",
        "#8fbf8f",
        "#3f8f5f",
        "#1f4f7f",
    )
]
fig.legend(
    handles,
    [
        "FGT",
        "set by the step",
        "cleared by the step",
        "skin",
        "adipose",
        "fgt25",
        "fgt75",
        "fgt100",
    ],
    loc="lower center",
    ncol=8,
    fontsize=9,
    facecolor="0.85",
)
fig.suptitle(
    f"{name}: the seed's Figures 7-9 on coronal slice {k7} "
    f"(x = {rec['threshold_signal']['slice_position_mm'][k7]:.1f} mm); counts: pixels of this "
    f"slice / voxels of the volume set (+) and cleared (-) by each step"
)
fig.tight_layout(rect=(0, 0.03, 1, 1))
fig.savefig(img / "segmentation_fig7_9.png", dpi=80)
plt.close(fig)

ev = rec["evaluation"]
print(
    json.dumps(
        {
            "subject": name,
            "slice_steps_figure": k,
            "slice_fig7_9": k7,
            "slice_fig7_9_x_mm": rec["threshold_signal"]["slice_position_mm"][k7],
            "zoom_rows_cols": [[zi.start, zi.stop], [zj.start, zj.stop]],
            "dice": ev["dice"],
            "glandular_fraction": ev["glandular_fraction"],
            "fgt_changes_volume": chg,
            "ellipsoidal_connection": rec["ellipsoidal_connection"],
            "region_growing": rec["region_growing"],
            "volumetric": rec["volumetric"],
            "fig7_9_counts": counts,
            "fig9_slice_levels": lv_counts,
            "fig9_slice_levels_truth": tr_counts,
            "slices_without_true_fgt": {
                "slices": [int(i) for i in np.flatnonzero(t_fgt == 0)],
                "fgt_found_there": int((lab >= 3)[:, :, t_fgt == 0].sum()),
                "fgt_found_total": int((lab >= 3).sum()),
                "first_true_fgt_slice": int(np.flatnonzero(t_fgt)[0]),
                "fgt_found_by_slice_0_15": [int(c) for c in (lab >= 3).sum(axis=(0, 1))[:16]],
                "fgt_true_by_slice_0_15": [int(c) for c in t_fgt[:16]],
            },
        },
        indent=1,
    )
)
