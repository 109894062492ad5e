"""Lesion ROI gallery of a ``phantomgen run`` folder with lesions (docs/img/lesion_gallery.png).

    python docs/scripts/lesion_gallery.py RUN_DIR docs/img/lesion_gallery.png

Per lesion, a square region around its truth box (``images/truth.json``, at least 16 mm) of
the DM and of the central DBT projection, lesion-present beside lesion-absent (same exposure
and noise seed), shown as −log of the linear image above the detector offset with one window
per pair (the 1st-99th percentile of the pair), the truth box drawn on the present image.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pydicom  # noqa: E402


def _image(folder: Path, mode: str, k: int | None) -> np.ndarray:
    name = "dm_for_processing.dcm" if mode == "dm" else f"dbt/proj_{k:02d}_for_processing.dcm"
    return pydicom.dcmread(folder / name).pixel_array.astype(np.float64)


def _roi(box, shape, pixel_mm: float, least_mm: float = 16.0):
    c0, r0, c1, r1 = box
    half = max(least_mm / pixel_mm / 2, (c1 - c0) * 0.75, (r1 - r0) * 0.75)
    cc, rc = (c0 + c1) / 2, (r0 + r1) / 2
    rs = slice(max(int(rc - half), 0), min(int(rc + half), shape[0]))
    cs = slice(max(int(cc - half), 0), min(int(cc + half), shape[1]))
    return rs, cs


def main(run_dir: str, out_png: str) -> int:
    run = Path(run_dir)
    truth = json.loads((run / "images" / "truth.json").read_text())
    offset = json.loads((run / "images" / "dm.json").read_text())["detector"]["offset_adu"]
    pixel = {
        m: json.loads((run / "images" / f"{m}.json").read_text())["detector"]["pixel_mm"]
        for m in ("dm", "dbt")
        if (run / "images" / f"{m}.json").is_file()
    }
    lesions = truth["lesions"]
    cols = 2 * len(pixel)
    fig, axes = plt.subplots(len(lesions), cols, figsize=(2.6 * cols, 2.8 * len(lesions)))
    axes = np.atleast_2d(axes)
    for i, e in enumerate(lesions):
        j = 0
        for mode in pixel:
            if mode == "dm":
                box, k = e["dm_boxes"]["box"], None
            else:
                central = len(e["dbt_boxes"]) // 2
                box, k = e["dbt_boxes"][central]["box"], central
            present = _image(run / "images", mode, k)
            absent = _image(run / "images_lesion_absent", mode, k)
            rs, cs = _roi(box, present.shape, pixel[mode])
            pair = [-np.log(np.maximum(a[rs, cs] - offset, 1.0)) for a in (present, absent)]
            lo, hi = np.percentile(np.concatenate([p.ravel() for p in pair]), [1, 99])
            for p, title in zip(pair, ("present", "absent"), strict=True):
                ax = axes[i, j]
                ax.imshow(p, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                label = "DM" if mode == "dm" else f"DBT view {k}"
                ax.set_title(f"{e['kind']}:{e['size']:g} {label}\n{title}", fontsize=8)
                if title == "present":
                    c0, r0, c1, r1 = box
                    ax.add_patch(
                        plt.Rectangle(
                            (c0 - cs.start - 0.5, r0 - rs.start - 0.5),
                            c1 - c0 + 1,
                            r1 - r0 + 1,
                            fill=False,
                            color="tab:orange",
                            lw=0.8,
                        )
                    )
                j += 1
        if "sdnr_dm" in e:
            axes[i, 0].set_xlabel(f"DM SDNR {e['sdnr_dm']['sdnr']:.2f}", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=130)
    print(f"wrote {out_png}")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
