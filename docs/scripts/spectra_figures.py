"""Preset spectra figure and table for docs/spectra.md.

Usage: python docs/scripts/spectra_figures.py   (writes docs/img/spectra_presets.png, prints the
Markdown table)
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from phantomgen.xray.spectra import PRESETS, SpectrumSpec, make_spectrum  # noqa: E402

img = Path(__file__).resolve().parents[1] / "img"
DISTANCE_MM = 650.0

fig, ax = plt.subplots(figsize=(6.0, 3.4), dpi=100)
rows = []
for name, spec in PRESETS.items():
    s = make_spectrum(spec)
    ax.plot(
        s.energies_kev,
        s.normalized / s.bin_kev,
        drawstyle="steps-mid",
        lw=1.2,
        label=f"{name} {spec.kvp:g} kVp, {spec.filter_mm * 1e3:g} µm {spec.filter_material}",
    )
    rows.append((name, spec, s))
ax.set_xlabel("energy (keV)")
ax.set_ylabel("fraction of photons per keV")
ax.set_xlim(5, 31)
ax.set_ylim(bottom=0)
ax.legend(fontsize=7, frameon=False)
ax.set_title("phantomgen.xray.spectra PRESETS (SpekPy, 0.5 mm Be, 12°, no paddle)", fontsize=9)
fig.tight_layout()
fig.savefig(img / "spectra_presets.png")

paddle = SpectrumSpec(extra_filters=(("Be", 0.5), ("PMMA", 2.5)))
rows.append(("W/Rh + 2.5 mm PMMA", paddle, make_spectrum(paddle)))

print(
    "| preset | kVp | filter | HVL SpekPy (mm Al) | HVL ours (mm Al) | difference "
    f"| mean energy (keV) | air kerma at {DISTANCE_MM:g} mm (µGy/mAs) ours / SpekPy |"
)
print("|---|---|---|---|---|---|---|---|")
for name, spec, s in rows:
    rep = s.hvl_report()
    k_ours = s.air_kerma_ugy_per_mas(DISTANCE_MM)
    k_spek = s.spekpy_air_kerma_ugy_per_mas_1m * (1000.0 / DISTANCE_MM) ** 2
    print(
        f"| {name} | {spec.kvp:g} | {spec.filter_mm:g} mm {spec.filter_material} "
        f"| {rep['spekpy']:.3f} | {rep['beer_lambert']:.3f} | {100 * rep['rel_diff']:+.1f} % "
        f"| {s.mean_energy_kev:.2f} | {k_ours:.1f} / {k_spek:.1f} |"
    )
