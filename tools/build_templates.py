"""Build the default template library: synthetic subjects -> simulated breast CT -> segmentation.

The whole seed path runs for every template: a synthetic subject (phantomgen.subject.synth, 0.5 mm
labels) is imaged by the breast-CT simulator at its default grid (0.25 x 0.25 x 0.5 mm), the
CT is segmented by phantomgen.subject.segment with its default parameters, and the *segmented*
labels
become the template (templates.library.add_template: labels kept at ~0.5 mm, outer surface,
landmarks, correspondence with the library's reference surface).  The synthetic truth is
used only to record how well the segmentation did (Dice, glandular fraction).

    python tools/build_templates.py --out templates/data/library          # the shipped library
    python tools/build_templates.py --out /tmp/lib --only T03 --stage /tmp/stage

Each subject's segmentation is kept in ``--stage`` (default a folder next to ``--out``), so an
interrupted build resumes where it stopped; the same command gives the same bytes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from phantomgen.core.atomic import atomic_write_json
from phantomgen.core.folder import write_phantom
from phantomgen.core.phantom import SurfacePhantom
from phantomgen.core.version import __version__
from phantomgen.subject.ctsim import CTSimParams, simulate_ct
from phantomgen.subject.segment import SegmentParams, segment_volume
from phantomgen.subject.synth import SubjectParams, synthesize

#: (name, volume mL, glandular fraction, shape/texture seed): 200-2000 mL, 5-60 %, a spread
#: of drawn shapes (SubjectParams.draw with the seed; size and density fixed).
SUBJECTS = (
    ("T01", 220.0, 0.58, 101),
    ("T02", 340.0, 0.38, 102),
    ("T03", 480.0, 0.26, 103),
    ("T04", 620.0, 0.14, 104),
    ("T05", 800.0, 0.20, 105),
    ("T06", 1050.0, 0.10, 106),
    ("T07", 1450.0, 0.07, 107),
    ("T08", 1950.0, 0.05, 108),
)
SYNTH_VOXEL_MM = 0.5
#: The subject whose outer surface, decimated, is the library's reference.
REFERENCE = "T04"


def segment_subject(name: str, volume_ml: float, gf: float, seed: int, stage: Path) -> Path:
    """Synthesize, CT-simulate and segment one subject into ``stage/name`` (resumable)."""
    folder = stage / name
    if (folder / "phantom.json").is_file():
        return folder
    t0 = time.perf_counter()
    params = SubjectParams.draw(seed, volume_ml=volume_ml, glandular_fraction=gf)
    truth, info = synthesize(params, SYNTH_VOXEL_MM, seed, return_info=True)
    ct_params = CTSimParams()
    ct = simulate_ct(truth, seed=seed + 1000, params=ct_params)
    res = segment_volume(
        ct, SegmentParams(surfaces=False), truth=truth, source=f"simulated CT of {name}"
    )
    del ct
    ev = res.record.get("evaluation", {})
    provenance = {
        "source": "tools/build_templates.py: phantomgen.subject.synth -> "
        "phantomgen.subject.ctsim -> phantomgen.subject.segment",
        "software": {"phantomgen": __version__},
        "subject": {
            "name": name,
            "params": params.to_dict(),
            "seed": seed,
            "voxel_mm": SYNTH_VOXEL_MM,
            "true_volume_ml": info["volume_ml"],
            "true_glandular_fraction": info["glandular_fraction"],
        },
        "ct": {"params": ct_params.to_dict(), "seed": seed + 1000},
        "segmentation": {
            "params": dataclasses.asdict(SegmentParams(surfaces=False)),
            "dice": ev.get("dice"),
            "glandular_fraction": ev.get("glandular_fraction"),
        },
    }
    print(f"{name}: segmented in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    # A segmented subject without surfaces: add_template meshes what it keeps.
    write_phantom(SurfacePhantom((), res.labels, provenance), folder)
    return folder


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="library folder to (re)build")
    ap.add_argument("--stage", type=Path, help="segmented subjects (kept for resuming)")
    ap.add_argument("--only", nargs="*", help="template names to build (default: all)")
    ap.add_argument("--segment-only", action="store_true", help="stop after segmentation")
    args = ap.parse_args(argv)
    stage = args.stage or args.out.parent / (args.out.name + "_stage")
    stage.mkdir(parents=True, exist_ok=True)
    subjects = [s for s in SUBJECTS if not args.only or s[0] in args.only]
    report = []
    for name, vol, gf, seed in subjects:
        folder = segment_subject(name, vol, gf, seed, stage)
        prov = json.loads((folder / "phantom.json").read_text())["provenance"]
        report.append(
            {
                "name": name,
                "requested": {"volume_ml": vol, "glandular_fraction": gf, "seed": seed},
                "segmentation": prov["segmentation"],
            }
        )
        print(json.dumps(report[-1]), flush=True)
    if args.segment_only:
        return 0
    from templates.library import add_template, build_reference, read_subject

    if not (args.out / "reference.ply").is_file():  # the median subject gives the reference
        build_reference(read_subject(stage / REFERENCE), args.out)
    for name, *_ in subjects:
        t0 = time.perf_counter()
        tpl = add_template(stage / name, args.out, name=name, replace=True)
        print(
            json.dumps({"name": name, "added": tpl.metadata, "seconds": time.perf_counter() - t0}),
            flush=True,
        )
    atomic_write_json(args.out / "build.json", {"subjects": report, "software": __version__})
    return 0


if __name__ == "__main__":
    sys.exit(main())
