"""Realism (β, FD) of the default DM and DBT central projection, and their doses, for
docs/imaging.md.

Usage: python docs/scripts/imaging_figures.py RUN_DIR   (RUN_DIR written by `phantomgen run`)
"""

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pydicom

from phantomgen.analysis.realism import analyze, plot_analysis
from phantomgen.core.folder import read_phantom
from phantomgen.core.geometry import breast_views
from phantomgen.xray.project import path_lengths
from phantomgen.xray.systems import PRESETS

run_dir = Path(sys.argv[1])
img_dir = Path(__file__).resolve().parents[1] / "img"
compressed = read_phantom(run_dir / "compressed", validate=False)
v = compressed.outer.vertices
bounds = np.stack([v.min(0), v.max(0)])
system = PRESETS["siemens-mammomat-inspiration"]
dbt_geometry = replace(system.geometry, pixel_mm=system.geometry.pixel_mm * 2)  # run's binning
cases = {
    "dm": (system.dm_geometry(), 0, run_dir / "images" / "dm_for_presentation.dcm"),
    "dbt": (dbt_geometry, 12, run_dir / "images" / "dbt" / "proj_12_for_presentation.dcm"),
}
for mode, (geometry, k, path) in cases.items():
    view = breast_views(geometry, bounds)[k]
    mask = path_lengths(v, compressed.outer.faces, view) > 0
    image = pydicom.dcmread(path).pixel_array.astype(float)
    result = analyze(image, view.pixel_mm[0], breast_mask=mask)
    plot_analysis(result, img_dir / f"imaging_{mode}_analysis.png", image=image)
    record = json.loads((run_dir / "images" / f"{mode}.json").read_text())
    band = ", ".join(f"{b:.3g}" for b in result.fit_band)
    print(
        f"{mode}: beta = {result.beta:.2f} ± {result.beta_std:.2f}, "
        f"FD = {result.fd:.2f} ± {result.fd_std:.2f}, band [{band}] cycles/mm, "
        f"mean-spectrum beta {result.beta_mean_spectrum:.2f}; "
        f"mAs {record['total_mas']:.1f}, ESAK {record['entrance_air_kerma_mgy']:.2f} mGy, "
        f"MGD {record['mean_glandular_dose_mgy']:.2f} mGy "
        f"(DgN {record['dosimetry']['dgn_mgy_per_mgy']:.3f}, "
        f"g_w {record['dosimetry']['glandular_fraction_by_weight']:.3f})"
    )
