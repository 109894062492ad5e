"""Time and memory of phantomgen.subject.segment on a volume of the seed's size (768 x 768 x 255).

The seed's scanner reconstructs 255 slices of 768 x 768 pixels (250 µm in plane, 500 µm
slices).  Target (issue #4): such a volume segmented in <= 5 min on 2 cores with a peak
memory <= 8 GB.

The volume: a large synthetic subject (``SUBJECT``) synthesized at 0.5 mm, its label
volume padded with air to 384 x 384 x 255 voxels (centred in z and y; all extra x
slices beyond the nipple, the chest wall stays at x = 0) and simulated with
``phantomgen.subject.ctsim`` at the default 0.25 x 0.25 x 0.5 mm grid, which doubles z and y:
exactly 768 x 768 x 255 CT voxels (slice axis 2).  The padded air gets the simulator's
noise like the rest of the field of view.  The CT is written as uncompressed NIfTI
(``.nii``) and the truth labels as ``.npy`` to ``--cache`` (reused if present).

The segmentation runs in a fresh subprocess that reads the CT with ``read_ct`` (as
``phantomgen segment`` does; ``slice_axis=2`` passed, NIfTI keeps no metadata), resets
its peak-RSS counter (``/proc/self/clear_refs``) and then calls ``segment_volume`` with
the default ``SegmentParams`` (surfaces off unless ``--surfaces``: this measures the
segmentation).  Peak memory: ``VmHWM`` of ``/proc/self/status`` over the segmentation
only (the loaded CT, resident throughout, included) and ``ru_maxrss`` of the whole
worker (reading included).  The parent compares the labels with the truth.

    python benchmarks/segment.py --out benchmarks/results/segment.json

The record starts with the command line, a UTC timestamp and the environment
(``benchmarks/_env.py``; the load average after the run is added); the one volume is always
run, so ``"excluded"`` is empty.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _env import record_header

#: (name, volume mL, glandular fraction, shape/texture seed): the largest drawn shape of
#: this seed whose 0.5 mm label grid fits 384 x 384 in (z, y)
SUBJECT = ("large_768", 1100.0, 0.20, 16)
SHAPE = (768, 768, 255)
TARGET_S = 300.0
TARGET_BYTES = 8e9  # "8 GB", decimal: 7629 MiB
DEFAULT_CACHE = Path("/tmp/phantomgen_bench_segment")


def _status_kib(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return -1


def _pad_labels(lab: np.ndarray, target) -> tuple[np.ndarray, list]:
    """Pad (or crop, centred) z and y to ``target[:2]``; pad / crop x at the far end."""
    pads = []
    out = lab
    for ax in range(3):
        n, t = out.shape[ax], int(target[ax])
        if ax < 2:
            lo = (t - n) // 2
        else:
            lo = 0  # the chest wall stays at the first slice
        hi = t - n - lo
        sl = [slice(None)] * 3
        sl[ax] = slice(max(-lo, 0), n - max(-hi, 0))
        out = out[tuple(sl)]
        pw = [(0, 0)] * 3
        pw[ax] = (max(lo, 0), max(hi, 0))
        out = np.pad(out, pw)
        pads.append([lo, hi])
    return out, pads


def build_ct(cache: Path) -> dict:
    """Synthesize the subject, pad its labels, simulate the CT; write both to ``cache``."""
    from phantomgen.core.phantom import LabelVolume, glandular_fraction
    from phantomgen.subject.ctsim import CTSimParams, simulate_ct
    from phantomgen.subject.ctvolume import write_ct
    from phantomgen.subject.synth import SubjectParams, synthesize

    name, vol, gf, seed = SUBJECT
    t0 = time.perf_counter()
    sp = SubjectParams.draw(seed, volume_ml=vol, glandular_fraction=gf)
    labels = synthesize(sp, 0.5, seed)
    t_synth = time.perf_counter() - t0
    h = labels.spacing_mm
    target = (SHAPE[0] // 2, SHAPE[1] // 2, SHAPE[2])  # label voxels at 0.5 mm
    lab, pads = _pad_labels(np.asarray(labels.labels), target)
    org = [o - p[0] * s for o, p, s in zip(labels.origin_mm, pads, h, strict=True)]
    lost = int(np.count_nonzero(labels.labels)) - int(np.count_nonzero(lab))
    truth = LabelVolume(lab, h, tuple(org))
    t0 = time.perf_counter()
    ct = simulate_ct(truth, seed=1, params=CTSimParams())
    t_ct = time.perf_counter() - t0
    if tuple(ct.shape) != SHAPE:
        raise RuntimeError(f"simulated CT has shape {ct.shape}, expected {SHAPE}")
    cache.mkdir(parents=True, exist_ok=True)
    write_ct(ct, cache / "ct.nii")
    np.save(cache / "truth.npy", lab)
    info = {
        "subject": {"name": name, "volume_ml": vol, "glandular_fraction": gf, "seed": seed},
        "label_shape_synthesized": list(labels.labels.shape),
        "label_shape_padded": list(lab.shape),
        "padding_label_voxels": pads,
        "breast_voxels_cropped": lost,
        "truth_spacing_mm": list(h),
        "truth_origin_mm": org,
        "ct_shape": list(ct.shape),
        "ct_spacing_mm": list(ct.spacing_mm),
        "ct_origin_mm": list(ct.origin_mm),
        "ct_seed": 1,
        "glandular_fraction_true": glandular_fraction(lab),
        "timing_s": {"synthesize": t_synth, "simulate_ct": t_ct},
    }
    (cache / "ct.json").write_text(json.dumps(info, indent=1))
    return info


def worker(ct_path: str, out_dir: str, surfaces: bool) -> None:
    """Read the CT, reset the peak RSS, segment; write record.json and labels.npy."""
    import resource

    from phantomgen.subject.ctvolume import read_ct
    from phantomgen.subject.segment import SegmentParams, segment_volume

    t0 = time.perf_counter()
    ct = read_ct(ct_path)
    t_read = time.perf_counter() - t0
    rss_loaded = _status_kib("VmRSS")
    hwm_read = _status_kib("VmHWM")
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
        reset = _status_kib("VmHWM") <= rss_loaded + 1024
    except OSError:
        reset = False
    t0 = time.perf_counter()
    res = segment_volume(ct, SegmentParams(surfaces=surfaces), slice_axis=2, source=ct_path)
    wall = time.perf_counter() - t0
    hwm = _status_kib("VmHWM")
    usage = resource.getrusage(resource.RUSAGE_SELF)
    out = Path(out_dir)
    np.save(out / "labels.npy", np.asarray(res.labels.labels))
    rec = {
        "record": res.record,
        "wall_s": wall,
        "read_s": t_read,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "rss_after_read_mib": rss_loaded / 1024,
        "peak_during_read_mib": hwm_read / 1024,
        "peak_segmentation_mib": hwm / 1024 if reset else None,
        "peak_reset_ok": reset,
        "ru_maxrss_mib": usage.ru_maxrss / 1024,
    }
    (out / "record.json").write_text(json.dumps(rec, default=float))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the JSON here too")
    ap.add_argument("--cache", default=str(DEFAULT_CACHE), help="folder for the CT and truth")
    ap.add_argument("--rebuild", action="store_true", help="rebuild the CT even if cached")
    ap.add_argument("--surfaces", action="store_true", help="also build the surfaces")
    ap.add_argument("--worker", nargs=2, metavar=("CT", "OUTDIR"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.worker[0], args.worker[1], args.surfaces)
        return
    from phantomgen.core.atomic import atomic_write_json, json_dumps
    from phantomgen.core.phantom import LabelVolume
    from phantomgen.subject.segment import evaluate, truth_on_grid

    header = record_header(argv, script=__file__)
    cache = Path(args.cache)
    if args.rebuild or not (cache / "ct.json").exists() or not (cache / "ct.nii").exists():
        build = build_ct(cache)
        build["built_now"] = True
    else:
        build = json.loads((cache / "ct.json").read_text())
        build["built_now"] = False
    load0 = os.getloadavg()
    header["environment"]["load_average_before"] = list(load0)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(cache / "ct.nii")]
    cmd.append(str(cache))
    if args.surfaces:
        cmd.append("--surfaces")
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    t_proc = time.perf_counter() - t0
    header["environment"]["load_average_after"] = list(os.getloadavg())
    w = json.loads((cache / "record.json").read_text())
    rec = w["record"]
    found = np.load(cache / "labels.npy")
    truth = LabelVolume(
        np.load(cache / "truth.npy"), build["truth_spacing_mm"], build["truth_origin_mm"]
    )
    t_grid = truth_on_grid(truth, found.shape, build["ct_spacing_mm"], build["ct_origin_mm"])
    ev = evaluate(found, t_grid)
    timing = {k: v for k, v in rec["timings"].items() if k != "total_s"}
    peak = w["peak_segmentation_mib"]
    peak_target = TARGET_BYTES / 2**20
    doc = {
        "benchmark": "segment",
        **header,
        "excluded": [],  # one volume, always run
        "volume": build,
        "params": "SegmentParams() defaults" + ("" if args.surfaces else ", surfaces=False"),
        "timing_s": {
            "segment_total": rec["timings"]["total_s"],
            "segment_wall": w["wall_s"],
            "steps": timing,
            "read_ct": w["read_s"],
            "worker_process": t_proc,
        },
        "cpu_s_worker": w["cpu_s"],
        "memory_mib": {
            "peak_segmentation": peak,
            "rss_after_read": w["rss_after_read_mib"],
            "peak_during_read": w["peak_during_read_mib"],
            "ru_maxrss_worker": w["ru_maxrss_mib"],
            "peak_reset_ok": w["peak_reset_ok"],
        },
        "targets": {
            "time_s": TARGET_S,
            "peak_mib": peak_target,
            "time_met": rec["timings"]["total_s"] <= TARGET_S,
            "memory_met": (peak if peak is not None else w["ru_maxrss_mib"]) <= peak_target,
        },
        "evaluation": {
            "dice": ev["dice"],
            "glandular_fraction": ev["glandular_fraction"],
            "volume_fraction": ev["volume_fraction"],
        },
        "segmentation": {
            k: rec.get(k)
            for k in (
                "denoise",
                "breast_mask",
                "ellipsoidal_connection",
                "region_growing",
                "volumetric",
                "result",
            )
        },
    }
    if args.out:
        atomic_write_json(args.out, doc)
    print(json_dumps(doc))


if __name__ == "__main__":
    main()
