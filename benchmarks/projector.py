"""Benchmark: the L-buffer projector against trimesh + embreex multi-hit ray casting.

Usage::

    python benchmarks/projector.py [--quick] [--out FILE.json] [--profile]

Both methods compute, for the same mesh(es) and the same rays (source to every
pixel centre of a :class:`phantomgen.core.geometry.View`), the path length inside a
closed outward-oriented surface as ``Σ sign(n·d) · t`` over the crossed
triangles (``t`` the distance from the source):

* **ours**: :func:`phantomgen.xray.project.path_lengths` with its default arguments
  (float32 output, closedness check on), once per surface, images summed;
* **embree**: ``trimesh.ray.ray_pyembree.RayMeshIntersector.intersects_location
  (origins, directions, multiple_hits=True)`` on one scene holding every surface
  (one BVH, one trace), ``Σ sign(n·d)·|x − s|`` per ray with ``np.bincount``.
  Its time includes building the trimesh object and the BVH (reported apart as
  ``build_s``), making the rays and the per-ray sum.

One core: before numpy, trimesh or embree are imported the process pins itself
to the first core it may use (``os.sched_setaffinity``; embree's TBB pool and
BLAS size themselves from the affinity mask) and sets ``OMP_NUM_THREADS``,
``MKL_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``TBB_NUM_THREADS`` ... to 1.
Each measurement runs in its own subprocess (same pinning), which gives a fair
peak-RSS figure for both methods: once the mesh is loaded the process resets its
RSS high-water mark (``/proc/self/clear_refs``); ``peak_rss_mib`` is the
high-water mark (VmHWM) of the whole process over the runs (interpreter,
libraries and mesh included) and ``peak_rss_delta_mib`` that minus the RSS
before the runs.  (``ru_maxrss`` is not used: it keeps the parent's peak across
fork + exec.)  For ours a
further, untimed run under ``tracemalloc`` gives the peak of numpy allocations
and the crossing count (``return_crossings=True``).  ``cpu_s`` (user + system
time of all threads) ≈ wall time confirms that a single core was used.

Cases (full run):

1. ``icosphere_*``: ``trimesh.creation.icosphere(subdivisions=8)`` (1.3 M
   triangles), radius 60 mm, centred 250 mm above a detector 650 mm below the
   source; 1000×1000 and 3000×1500 pixels.  The pitch is chosen per axis so the
   sphere's shadow (about 197 mm across) fills ~69 % of a 210 mm × 210 mm
   detector in both shapes (3000×1500: 0.07 mm along rows, 0.14 mm along columns).
2. ``phantom_*``: the default subject (:func:`phantomgen.subject.synth.synthesize_phantom`)
   compressed to 50 mm CC (:func:`phantomgen.compress.simple.compress_simple`), all its
   surfaces; the 0° CC view of :data:`SIEMENS_LIKE` at 3000×1500 (0.085 mm) and a
   hand-built 1000×1000 view with the same source and detector plane and a
   coarser pitch that holds the breast's shadow; and the 25-view ±25° sweep at
   3000×1500.  For the sweep embree is timed on its first, middle and last views
   only and extrapolated (one BVH build + 25 × mean trace time), flagged by
   ``"extrapolated": true``.

Times are the best of N runs (``times_s`` lists all): ours 5, embree 3 at up to
1 M pixels and 2 above, the sweep once each.  The machine may be shared, so
the best, not the mean, is the figure compared.

Agreement: ``max_abs_diff_mm`` between the two path-length images and the
number of pixels differing by more than 1e-3 mm.  Embree misses or duplicates a
few hits at shared edges and vertices (ours counts each exactly once and checks
``Σ sign = 0`` at every pixel), so embree's own ``Σ sign(n·d)`` per ray is kept:
``..._embree_unbalanced`` counts the differing pixels where it is non-zero
(embree provably dropped or doubled a hit) and ``max_abs_diff_mm_embree_balanced``
is the largest difference over the rays where it is zero.

``--quick`` runs a small version (icosphere subdivisions 5, 200×200 / 300×150
pixels, and a 2 mm-voxel phantom at reduced detector sizes) as a smoke test.
``--cases`` runs a subset.  The record starts with the command line, a UTC timestamp and
the environment (``benchmarks/_env.py``); ``"excluded"`` lists the cases not run (not
selected, phantom unavailable) and the sweep views embree was not timed on, with the reason.
``--profile`` also prints a cProfile of ``path_lengths`` on the 3000×1500
phantom CC view (the icosphere when the phantom is unavailable) to stderr.
"""

# ruff: noqa: E402  (the core pinning must happen before numpy / embree are imported)
from __future__ import annotations

import os

from _env import THREAD_VARS as _THREAD_VARS  # stdlib only: safe before numpy

for _var in _THREAD_VARS:
    os.environ[_var] = "1"
try:
    _CORE = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {_CORE})
except (AttributeError, OSError):  # not Linux: run unpinned, say so in the JSON
    _CORE = None

import argparse
import cProfile
import gc
import io
import json
import pstats
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
from _env import record_header, reset_peak_rss, rss_bytes

from phantomgen.core.geometry import SIEMENS_LIKE, View, breast_views
from phantomgen.xray.project import path_lengths

GIB = 1 << 30
MIB = 1 << 20
DIFF_TOL_MM = 1e-3

# --------------------------------------------------------------------------- meshes


def icosphere_mesh(subdivisions: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """One closed sphere, radius 60 mm, centre (0, 0, 250) mm."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=60.0)
    v = np.asarray(m.vertices, dtype=np.float64) + np.array([0.0, 0.0, 250.0])
    return [(v, np.asarray(m.faces, dtype=np.int64))]


def icosphere_view(shape: tuple[int, int]) -> View:
    """Source at z = 650 mm, detector z = 0 centred under it, 210 mm × 210 mm."""
    rows, cols = shape
    side = 210.0
    pu, pv = side / cols, side / rows
    origin = (-(cols - 1) / 2 * pu, -(rows - 1) / 2 * pv, 0.0)
    return View((0.0, 0.0, 650.0), origin, (1, 0, 0), (0, 1, 0), (pu, pv), (rows, cols))


def phantom_meshes(voxel_mm: float):
    """The default subject, compressed 50 mm CC: list of (vertices, faces), and bounds.

    Raises whatever :mod:`phantomgen.subject.synth` raises while it (or what it needs) is missing.
    """
    from phantomgen.compress.simple import compress_simple
    from phantomgen.subject.synth import default_subject_params, synthesize_phantom

    phantom = synthesize_phantom(default_subject_params(), voxel_mm=voxel_mm)
    compressed, _ = compress_simple(phantom, 50.0, "cc")
    meshes = [
        (np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64))
        for s in compressed.surfaces
    ]
    allv = np.concatenate([v for v, _ in meshes])
    bounds = np.array([allv.min(axis=0), allv.max(axis=0)])
    names = [s.name for s in compressed.surfaces]
    return meshes, bounds, names


def framed_view(view: View, shape: tuple[int, int], pitch: float) -> View:
    """A detector of ``shape`` and square ``pitch`` in ``view``'s plane and frame.

    Same source, detector plane, axes, chest-wall edge (u = 0) and v centre line
    as ``view`` (a :func:`breast_views` view).
    """
    p0 = view.pixel_mm[0]
    rows0 = view.shape[0]
    rows, cols = shape
    u, v = np.asarray(view.u_axis), np.asarray(view.v_axis)
    edge = np.asarray(view.detector_origin_mm) - 0.5 * p0 * u  # chest-wall edge, row 0 side
    centre = edge + (rows0 / 2 - 0.5) * p0 * v
    origin = centre + 0.5 * pitch * u - (rows / 2 - 0.5) * pitch * v
    return View(view.source_mm, tuple(origin), view.u_axis, view.v_axis, (pitch, pitch), shape)


def rebinned_view(view: View, bounds: np.ndarray, n: int) -> View:
    """A square n×n detector in ``view``'s frame whose pitch just holds the breast's shadow."""
    auto = breast_views(SIEMENS_LIKE, bounds, angles_deg=[0.0])[0]  # shape fits the shadow
    return framed_view(view, (n, n), auto.pixel_mm[0] * max(auto.shape) / n)


# --------------------------------------------------------------------------- methods


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def ours_image(meshes, view: View, crossings: bool = False):
    """Σ over surfaces of path_lengths (float64 sum of the float32 images)."""
    total = np.zeros(view.shape, dtype=np.float64)
    count = 0
    for v, f in meshes:
        if crossings:
            img, c = path_lengths(v, f, view, return_crossings=True)
            count += int(c.sum(dtype=np.int64))
        else:
            img = path_lengths(v, f, view)
        total += img
    return total, count


class EmbreeProjector:
    """All surfaces in one trimesh/embree scene; per-ray Σ sign(n·d)·distance."""

    def __init__(self, meshes):
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        offs = np.cumsum([0] + [len(v) for v, _ in meshes])
        verts = np.concatenate([v for v, _ in meshes])
        faces = np.concatenate([f + o for (_, f), o in zip(meshes, offs[:-1], strict=True)])
        self.mesh = trimesh.Trimesh(verts, faces, process=False, validate=False)
        self.normals = self.mesh.face_normals
        self.rmi = RayMeshIntersector(self.mesh)
        scene = self.rmi._scene  # the BVH is committed on the first query: force it now
        scene.run(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))

    def image(self, view: View) -> tuple[np.ndarray, int, np.ndarray]:
        """(path-length image, number of hits, Σ sign(n·d) per pixel as int32)."""
        s = np.asarray(view.source_mm)
        d = view.pixel_centres().reshape(-1, 3) - s
        origins = np.broadcast_to(s, d.shape)
        loc, iray, itri = self.rmi.intersects_location(origins, d, multiple_hits=True)
        dist = np.linalg.norm(loc - s, axis=1)
        sgn = np.sign(np.einsum("ij,ij->i", self.normals[itri], d[iray]))
        img = np.bincount(iray, weights=sgn * dist, minlength=len(d))
        balance = np.bincount(iray, weights=sgn, minlength=len(d))  # 0 if no hit missed
        return img.reshape(view.shape), len(iray), balance.reshape(view.shape).astype(np.int32)


# --------------------------------------------------------------------------- worker


def worker(spec_path: str) -> dict:
    """One measurement in this (fresh, pinned) process; see ``_measure``."""
    spec = json.loads(Path(spec_path).read_text())
    data = np.load(spec["mesh_file"])
    meshes = [(data[f"v{i}"], data[f"f{i}"]) for i in range(int(data["n"]))]
    views = [View.from_dict(d) for d in spec["views"]]
    keep = set(spec.get("save_views", range(len(views))))
    if spec["method"] != "ours":
        import trimesh.ray.ray_pyembree  # noqa: F401  (import time is not build time)
    gc.collect()
    reset_peak_rss()
    rss0 = rss_bytes()[0]  # interpreter + libraries + the mesh
    out: dict = {"method": spec["method"], "repeats": spec["repeats"]}
    saved = {}
    walls, cpus = [], []
    if spec["method"] == "ours":
        for _ in range(spec["repeats"]):
            c0, t0 = _cpu_s(), time.perf_counter()
            for k, view in enumerate(views):
                img, _ = ours_image(meshes, view)
                if k in keep:
                    saved[f"img{k}"] = img
            walls.append(time.perf_counter() - t0)
            cpus.append(_cpu_s() - c0)
        rss1 = rss_bytes()[1]
        if spec.get("tracemalloc", True):
            tracemalloc.start()
            crossings = 0
            for view in views[: spec.get("crossing_views", len(views))]:
                crossings += ours_image(meshes, view, crossings=True)[1]
            out["tracemalloc_peak_mib"] = tracemalloc.get_traced_memory()[1] / MIB
            tracemalloc.stop()
            out["crossings"] = crossings
    else:
        builds, traces, hits = [], [], 0
        for _ in range(spec["repeats"]):
            c0, t0 = _cpu_s(), time.perf_counter()
            proj = EmbreeProjector(meshes)
            t1 = time.perf_counter()
            hits = 0
            for k, view in enumerate(views):
                img, h, balance = proj.image(view)
                hits += h
                if k in keep:
                    saved[f"img{k}"], saved[f"bal{k}"] = img, balance
            t2 = time.perf_counter()
            builds.append(t1 - t0)
            traces.append(t2 - t1)
            walls.append(t2 - t0)
            cpus.append(_cpu_s() - c0)
            del proj
        rss1 = rss_bytes()[1]
        best = int(np.argmin(walls))
        out.update(build_s=builds[best], trace_s=traces[best], hits=hits)
        out["builds_s"], out["traces_s"] = builds, traces
    np.savez(spec["image_file"], **saved)
    best = int(np.argmin(walls))
    out.update(
        best_s=walls[best],
        times_s=walls,
        cpu_s=cpus[best],
        peak_rss_mib=rss1 / MIB,
        peak_rss_delta_mib=max(rss1 - rss0, 0) / MIB,
        affinity=sorted(os.sched_getaffinity(0)) if _CORE is not None else None,
    )
    return out


def _measure(tmp: Path, tag: str, method: str, mesh_file: Path, views, repeats: int, **kw):
    """Run one method in a subprocess; return its report and its saved images."""
    spec = {
        "method": method,
        "mesh_file": str(mesh_file),
        "views": [v.to_dict() for v in views],
        "repeats": repeats,
        "image_file": str(tmp / f"{tag}_{method}.npz"),
        **kw,
    }
    spec_file = tmp / f"{tag}_{method}.json"
    spec_file.write_text(json.dumps(spec))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(spec_file)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{tag}/{method} worker failed:\n{proc.stderr[-4000:]}")
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    with np.load(spec["image_file"]) as z:
        images = {k: z[k] for k in z.files}
    print(f"  {tag:<34s} {method:<6s} best {report['best_s']:8.3f} s", file=sys.stderr)
    return report, images


def _save_meshes(path: Path, meshes) -> None:
    arrays = {"n": len(meshes)}
    for i, (v, f) in enumerate(meshes):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, f
    np.savez(path, **arrays)


def _compare(ours: np.ndarray, emb: np.ndarray, balance: np.ndarray) -> dict:
    """Agreement of the two images; ``balance`` is embree's Σ sign(n·d) per ray.

    A non-zero balance means embree missed or duplicated a hit on that ray (ours
    is balanced at every pixel: path_lengths checks it), which pins each
    disagreement on one side.
    """
    diff = np.abs(ours - emb)
    bad = diff > DIFF_TOL_MM
    balanced = diff[balance == 0]
    return {
        "max_abs_diff_mm": float(diff.max()),
        "max_abs_diff_mm_embree_balanced": float(balanced.max()) if balanced.size else None,
        "pixels_diff_gt_1e-3mm": int(np.count_nonzero(bad)),
        "pixels_diff_gt_1e-3mm_embree_unbalanced": int(np.count_nonzero(bad & (balance != 0))),
        "embree_unbalanced_rays": int(np.count_nonzero(balance)),
        "max_path_mm_ours": float(ours.max()),
    }


def run_case(tmp, name, mesh_file, meshes, views, repeats_ours, repeats_embree, **extra):
    """One single-view case: both methods, agreement, derived figures."""
    ours, img_o = _measure(tmp, name, "ours", mesh_file, views, repeats_ours)
    emb, img_e = _measure(tmp, name, "embree", mesh_file, views, repeats_embree)
    rows, cols = views[0].shape
    case = {
        "name": name,
        "triangles": int(sum(len(f) for _, f in meshes)),
        "surfaces": len(meshes),
        "shape": [rows, cols],
        "pixel_mm": list(views[0].pixel_mm),
        "pixels": rows * cols * len(views),
        "views": len(views),
        "crossings": ours["crossings"],
        "embree_hits": emb["hits"],
        "ours": ours,
        "embree": emb,
        "ratio_embree_over_ours": emb["best_s"] / ours["best_s"],
        "ratio_embree_trace_only_over_ours": emb["trace_s"] / ours["best_s"],
        "crossings_per_s_ours": ours["crossings"] / ours["best_s"],
        "crossings_per_s_embree": ours["crossings"] / emb["best_s"],
        **_compare(img_o["img0"], img_e["img0"], img_e["bal0"]),
        **extra,
    }
    return case


def run_sweep(tmp, name, mesh_file, meshes, views, embree_views: list[int]):
    """The tomosynthesis sweep: ours on all views; embree on a few, extrapolated."""
    ours, img_o = _measure(
        tmp, name, "ours", mesh_file, views, 1, save_views=embree_views, tracemalloc=True
    )
    emb, img_e = _measure(tmp, name, "embree", mesh_file, [views[k] for k in embree_views], 1)
    n = len(views)
    per_view = emb["trace_s"] / len(embree_views)
    emb_total = emb["build_s"] + n * per_view
    diffs = [
        _compare(img_o[f"img{k}"], img_e[f"img{i}"], img_e[f"bal{i}"])
        for i, k in enumerate(embree_views)
    ]
    rows, cols = views[0].shape
    return {
        "name": name,
        "triangles": int(sum(len(f) for _, f in meshes)),
        "surfaces": len(meshes),
        "shape": [rows, cols],
        "pixel_mm": list(views[0].pixel_mm),
        "views": n,
        "pixels": rows * cols * n,
        "crossings": ours["crossings"],
        "ours": ours,
        "ours_per_view_s": ours["best_s"] / n,
        "embree": {
            **emb,
            "extrapolated": True,
            "views_timed": embree_views,
            "trace_per_view_s": per_view,
            "estimated_total_s": emb_total,
            "note": "one BVH build + n_views x mean trace time of the timed views",
        },
        "ratio_embree_over_ours": emb_total / ours["best_s"],
        "crossings_per_s_ours": ours["crossings"] / ours["best_s"],
        "max_abs_diff_mm": max(d["max_abs_diff_mm"] for d in diffs),
        "max_abs_diff_mm_embree_balanced": max(
            d["max_abs_diff_mm_embree_balanced"] or 0.0 for d in diffs
        ),
        **{
            k: int(sum(d[k] for d in diffs))
            for k in (
                "pixels_diff_gt_1e-3mm",
                "pixels_diff_gt_1e-3mm_embree_unbalanced",
                "embree_unbalanced_rays",
            )
        },
        "max_path_mm_ours": max(d["max_path_mm_ours"] for d in diffs),
        "agreement_views": embree_views,
    }


def profile_case(meshes, view: View, top: int = 25) -> str:
    """cProfile of path_lengths over all surfaces for one view (cumulative and total time)."""
    prof = cProfile.Profile()
    prof.enable()
    ours_image(meshes, view)
    prof.disable()
    buf = io.StringIO()
    st = pstats.Stats(prof, stream=buf)
    st.sort_stats("cumulative").print_stats(top)
    st.sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small smoke-test version (< 30 s)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--profile", action="store_true", help="cProfile path_lengths to stderr")
    ap.add_argument(
        "--cases",
        default="icosphere,phantom",
        help="comma-separated subset of: icosphere, phantom (default: both)",
    )
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker)))
        return 0

    quick = args.quick
    selected = {c.strip() for c in args.cases.split(",") if c.strip()}
    if not selected <= {"icosphere", "phantom"}:
        ap.error(f"--cases: unknown {sorted(selected - {'icosphere', 'phantom'})}")
    t_start = time.perf_counter()
    header = record_header(argv, script=__file__, packages=("trimesh", "embreex"))
    header["environment"]["pinned_core"] = _CORE
    result: dict = {"benchmark": "projector", **header, "quick": quick}
    excluded: list[dict] = []
    if "icosphere" not in selected:
        excluded.append({"case": "icosphere", "reason": "not selected (--cases)"})
    cases: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench_projector_") as tmpdir:
        tmp = Path(tmpdir)

        prof_target = None
        # 1. icosphere
        if "icosphere" in selected:
            sub = 5 if quick else 8
            shapes = [(200, 200), (300, 150)] if quick else [(1000, 1000), (3000, 1500)]
            ico = icosphere_mesh(sub)
            ico_file = tmp / "icosphere.npz"
            _save_meshes(ico_file, ico)
            for shape in shapes:
                name = f"icosphere_s{sub}_{shape[0]}x{shape[1]}"
                n_emb = 3 if shape[0] * shape[1] <= 1_000_000 else 2
                view = icosphere_view(shape)
                cases.append(run_case(tmp, name, ico_file, ico, [view], 5, n_emb))
            prof_target = (ico, icosphere_view(shapes[-1]))

        # 2. default phantom, 50 mm CC
        ph = None
        try:
            if "phantom" not in selected:
                raise LookupError("not selected (--cases)")
            t0 = time.perf_counter()
            ph, bounds, names = phantom_meshes(2.0 if quick else 0.5)
            result["phantom"] = {
                "voxel_mm": 2.0 if quick else 0.5,
                "surfaces": names,
                "faces": [int(len(f)) for _, f in ph],
                "bounds_mm": bounds.tolist(),
                "synthesis_s": time.perf_counter() - t0,
            }
        except Exception as exc:  # synth / surfaces missing or failing: report, go on
            result["phantom"] = {"skipped": f"phantom not available: {type(exc).__name__}: {exc}"}
            why = result["phantom"]["skipped"] if "phantom" in selected else str(exc)
            excluded.append({"case": "phantom", "reason": why})
            print(f"phantom skipped: {exc!r}", file=sys.stderr)
        if ph is not None:
            ph_file = tmp / "phantom.npz"
            _save_meshes(ph_file, ph)
            big = (300, 150) if quick else (3000, 1500)
            small = 100 if quick else 1000
            full = (3000, 1500)
            cc = breast_views(SIEMENS_LIKE, bounds, angles_deg=[0.0], shape=full)[0]
            if quick:  # the same field of view, 10x coarser
                cc = framed_view(cc, big, 10 * cc.pixel_mm[0])
            coarse = rebinned_view(cc, bounds, small)
            name = f"phantom_cc_{small}x{small}"
            cases.append(run_case(tmp, name, ph_file, ph, [coarse], 5, 3))
            name = f"phantom_cc_{big[0]}x{big[1]}"
            cases.append(run_case(tmp, name, ph_file, ph, [cc], 5, 2))
            if quick:
                sweep = breast_views(SIEMENS_LIKE, bounds, angles_deg=[-25.0, 0.0, 25.0])
                sweep = [framed_view(v, big, 10 * v.pixel_mm[0]) for v in sweep]
                sweep_views = [0, 2]
            else:
                sweep = breast_views(SIEMENS_LIKE, bounds, shape=big)
                sweep_views = [0, len(sweep) // 2, len(sweep) - 1]
            sh = sweep[0].shape
            sweep_name = f"phantom_sweep_{len(sweep)}x{sh[0]}x{sh[1]}"
            cases.append(run_sweep(tmp, sweep_name, ph_file, ph, sweep, sweep_views))
            excluded.append(
                {
                    "case": sweep_name,
                    "method": "embree",
                    "views": [k for k in range(len(sweep)) if k not in sweep_views],
                    "reason": f"embree timed and compared on views {sweep_views} only; its"
                    " sweep time is extrapolated",
                }
            )
            prof_target = (ph, cc)

    result["excluded"] = excluded
    result["cases"] = cases
    by = {c["name"]: c for c in cases}
    ico_cases = [c for c in cases if c["name"].startswith("icosphere")]
    ph_single = [c for c in cases if c["name"].startswith("phantom_cc")]
    sweeps = [c for c in cases if c["name"].startswith("phantom_sweep")]
    peak_rss = max((c["ours"]["peak_rss_mib"] for c in cases), default=0.0)
    peak_tm = max((c["ours"].get("tracemalloc_peak_mib", 0.0) for c in cases), default=0.0)
    targets = {
        "faster_than_embree_icosphere": (
            all(c["ratio_embree_over_ours"] > 1 for c in ico_cases) if ico_cases else None
        ),
        "faster_than_embree_phantom": (
            all(c["ratio_embree_over_ours"] > 1 for c in ph_single) if ph_single else None
        ),
        "cc_view_3000x1500_le_10s": (
            by["phantom_cc_3000x1500"]["ours"]["best_s"] <= 10.0
            if "phantom_cc_3000x1500" in by
            else None
        ),
        "sweep_25_views_le_240s": (
            sweeps[0]["ours"]["best_s"] <= 240.0 if sweeps and not quick else None
        ),
        "peak_memory_le_4GiB": peak_rss * MIB <= 4 * GIB,
        "peak_rss_mib_ours_max": peak_rss,
        "tracemalloc_peak_mib_ours_max": peak_tm,
        "agreement_pixels_diff_gt_1e-3mm": {c["name"]: c["pixels_diff_gt_1e-3mm"] for c in cases},
    }
    if quick:
        targets["note"] = "quick run: sizes are not the issue's; the timing targets are not judged"
        for k in ("cc_view_3000x1500_le_10s", "sweep_25_views_le_240s"):
            targets[k] = None
    result["targets"] = targets
    result["total_wall_s"] = time.perf_counter() - t_start

    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    if args.profile and prof_target is not None:
        print(profile_case(*prof_target), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
