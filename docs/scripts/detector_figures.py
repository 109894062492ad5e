"""Figures and check numbers for docs/detector.md.

Usage: python docs/scripts/detector_figures.py   (writes docs/img/detector_eta.png and
docs/img/detector_mtf.png, prints the noise-check table)
"""

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from phantomgen import detector as det  # noqa: E402
from phantomgen.xray.materials import linear_attenuation_per_mm  # noqa: E402
from phantomgen.xray.spectra import make_spectrum  # noqa: E402

img = Path(__file__).resolve().parents[1] / "img"
model = det.DetectorModel()

# η(E) and the K-escape-corrected fraction of energy deposited
e = np.arange(5.0, 50.01, 0.1)
eta = det.absorption_efficiency(model, e)
q, e_k = det.k_escape(model, e)
fig, ax = plt.subplots(figsize=(5.6, 3.2), dpi=100)
ax.plot(e, eta, label="η(E), 200 µm a-Se")
ax.plot(e, eta * (1 - q * e_k / e), "--", label="η · deposited fraction (K escape)")
ax.axvline(det.SE_K_EDGE_KEV, color="0.7", lw=0.8)
ax.set_xlabel("photon energy [keV]")
ax.set_ylabel("efficiency")
ax.set_ylim(0, 1.02)
ax.legend(loc="lower left", fontsize=8)
fig.tight_layout()
fig.savefig(img / "detector_eta.png")

# MTF
f = np.linspace(0, 1 / (2 * model.pixel_mm), 200)
fig, ax = plt.subplots(figsize=(5.6, 3.2), dpi=100)
ax.plot(f, det.detector_mtf(model, f), label="aperture × charge spread (5 µm)")
ax.plot(f, det.aperture_mtf(f, model.pixel_mm), ":", label="85 µm aperture only")
sfs = det.focal_spot_sigma_mm(650.0, 15.0 + 25.0)
ax.plot(
    f,
    det.detector_mtf(model, f) * det.charge_spread_mtf(f, sfs * 1e3),
    "--",
    label=f"with focal spot 0.3 mm at 40 mm (σ = {sfs * 1e3:.1f} µm)",
)
ax.set_xlabel("spatial frequency [cycles/mm] (to Nyquist)")
ax.set_ylabel("MTF")
ax.set_ylim(0, 1.02)
ax.legend(loc="lower left", fontsize=8)
fig.tight_layout()
fig.savefig(img / "detector_mtf.png")

# Noise check: 40 mm adipose, W/Rh 28 kV at 650 mm, 512 × 512 uniform image
s = make_spectrum().at_distance(650.0)
mu = linear_attenuation_per_mm("adipose", s.energies_kev)
print("| mAs | M [e⁻] | sample mean | V + σ_e² [e⁻²] | sample var | ratio |")
print("|---|---|---|---|---|---|")
for mas in (0.001, 0.1, 4.0, 100.0):
    L = np.broadcast_to((mu * 40.0)[:, None, None], (mu.size, 512, 512))
    m = det.signal_moments(model, s.energies_kev, s.fluence * mas, L)
    x = det.add_noise(m.mean_e, m.var_e, model, np.random.default_rng(0))
    v = float(m.var_e[0, 0]) + model.electronic_noise_e**2
    print(
        f"| {mas:g} | {m.mean_e[0, 0]:.4g} | {x.mean():.4g} | {v:.4g} | {x.var():.4g} "
        f"| {x.var() / v:.4f} |"
    )

# timing of one 1500 × 1000 view, 54 energies, float32 line integrals
L = (mu[:, None, None] * np.random.default_rng(1).uniform(30, 50, (1, 1500, 1000))).astype(
    np.float32
)
t0 = time.perf_counter()
out = det.detect(
    model,
    s.energies_kev,
    s.fluence * 4.0,
    L,
    spr=det.spr_boone2000(40.0),
    rng=np.random.default_rng(0),
)
print(f"detect() 1500×1000×{mu.size}: {time.perf_counter() - t0:.2f} s")
