"""DgN figure and tables for docs/dosimetry.md.

Usage: python docs/scripts/dosimetry_figure.py   (writes docs/img/dosimetry_dgn.png, prints the
Markdown tables: spectral DgN for W/Rh 28 kVp and a fresh-run skin-thickness comparison)
"""

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from phantomgen.xray.dosimetry import dgn_monoenergetic, load_dgn_table, spectral_dgn  # noqa: E402
from phantomgen.xray.spectra import PRESETS, make_spectrum, muen_rho_air  # noqa: E402

img = Path(__file__).resolve().parents[1] / "img"
tab = load_dgn_table()
s = make_spectrum(PRESETS["W/Rh"])
e = tab.energies_kev

fig, axes = plt.subplots(1, 3, figsize=(11.0, 3.4), dpi=100)
ax = axes[0]
for t in (20, 40, 60, 80, 110):
    ax.plot(e, tab.dgn[:, tab.thickness_mm == t, 2][:, 0], lw=1.2, label=f"{t} mm")
ax.set_title("w_g = 25 %, thickness varies", fontsize=9)
ax = axes[1]
for g in tab.glandular_fraction:
    ax.plot(
        e,
        tab.dgn[:, tab.thickness_mm == 50, tab.glandular_fraction == g][:, 0],
        lw=1.2,
        label=f"{100 * g:g} %",
    )
ax.set_title("50 mm, glandular fraction varies", fontsize=9)
for ax in axes[:2]:
    ax.set_xlabel("photon energy (keV)")
    ax.set_ylabel("DgN (mGy/mGy)")
    ax.set_xlim(5, 50)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, frameon=False)
ax = axes[2]
sel = (s.energies_kev >= 5) & (s.energies_kev <= 50)
ee = s.energies_kev[sel]
kerma = s.fluence[sel] * ee * muen_rho_air(ee)
d = tab.dgn_at(ee, 50.0, 0.2)
sd = spectral_dgn(s.energies_kev, s.fluence, 50.0, 0.2)
ax.plot(
    ee, kerma / kerma.max(), drawstyle="steps-mid", color="0.5", lw=1, label="air kerma (norm.)"
)
ax.plot(ee, d, lw=1.2, label="DgN(E), 50 mm, 20 %")
ax.axhline(sd, ls="--", lw=1, color="C3", label=f"spectral DgN = {sd:.3f}")
ax.set_xlabel("photon energy (keV)")
ax.set_xlim(5, 29)
ax.set_ylim(bottom=0)
ax.legend(fontsize=7, frameon=False, loc="upper left")
ax.set_title("W/Rh 28 kVp (50 µm Rh, SpekPy)", fontsize=9)
fig.suptitle(
    f"phantomgen.xray.dosimetry DgN table (skin {tab.skin_mm:g} mm, R {tab.radius_mm:g} mm, "
    "parallel beam)",
    fontsize=9,
)
fig.tight_layout()
fig.savefig(img / "dosimetry_dgn.png")

print("| thickness | 0 % | 25 % | 50 % |")
print("|---|---|---|---|")
for t in (40.0, 50.0, 60.0):
    row = [spectral_dgn(s.energies_kev, s.fluence, t, g) for g in (0.0, 0.25, 0.5)]
    print(f"| {t:g} mm | " + " | ".join(f"{x:.3f}" for x in row) + " |")
for g in (0.2, 0.5):
    print(f"50 mm, {100 * g:g} %: {spectral_dgn(s.energies_kev, s.fluence, 50.0, g):.4f}")
print("HVL (SpekPy / ours):", s.hvl_report())

# skin-thickness sensitivity by fresh runs (1 keV bins, 5-28 keV)
s1 = s.rebin(1.0)
keep = (s1.energies_kev >= 5) & (s1.energies_kev <= 28)
en, fl = s1.energies_kev[keep], s1.fluence[keep]
k = fl * en * muen_rho_air(en)
for g in (0.0, 0.5):
    vals = {}
    for skin in (1.45, 4.0):
        r = dgn_monoenergetic(en, 50.0, g, skin_mm=skin, n_photons=100_000, seed=5)
        vals[skin] = float(np.sum(r.dgn * k) / k.sum())
    print(
        f"50 mm, {100 * g:g} %: skin 1.45 mm {vals[1.45]:.4f}, 4 mm {vals[4.0]:.4f}, "
        f"ratio {vals[1.45] / vals[4.0]:.3f}"
    )
