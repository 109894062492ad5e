"""Regenerate the shipped DgN table ``phantomgen/data/dgn_table.npz``.

Usage::

    python tools/build_dgn_table.py                 # the shipped table (about 9 min on one core)
    python tools/build_dgn_table.py --jobs 2        # same bytes, two processes
    python tools/build_dgn_table.py --photons 20000 --out /tmp/quick.npz   # a quick look

Grid: energies 5-50 keV in 1 keV steps, thickness 20-110 mm in 10 mm steps, glandular fraction
0, 0.1, 0.25, 0.5, 0.75, 1 (by weight); skin 1.45 mm, radius 100 mm (semicircular breast,
parallel beam; see :mod:`phantomgen.xray.dosimetry`).

Photons per point: ``--photons`` (default 250 000) at 8-50 keV; the lowest energies, where
only a small fraction of the photons crosses the skin, get more (5 keV: 20×, 6-7 keV: 4×), so
that the relative standard error stays near or below 1 % everywhere.

Seeding: grid point (thickness index it, glandular index ig) and photon-count group j are
simulated with ``seed=[SEED, it, ig, j]`` (``numpy.random.default_rng`` of that list), so a
point does not depend on the rest of the grid or on ``--jobs``.  The output is written
atomically (temporary file + rename).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phantomgen.core.version import __version__  # noqa: E402
from phantomgen.xray.dosimetry import DEFAULT_TABLE, dgn_monoenergetic  # noqa: E402

ENERGIES_KEV = np.arange(5.0, 50.0 + 0.5, 1.0)
THICKNESS_MM = np.arange(20.0, 110.0 + 0.5, 10.0)
GLANDULAR_FRACTION = np.array([0.0, 0.1, 0.25, 0.5, 0.75, 1.0])
SKIN_MM = 1.45
RADIUS_MM = 100.0
SEED = 20240501
#: multiplier of --photons by energy (keV) for the skin-limited lowest energies
LOW_ENERGY_FACTOR = {5.0: 20, 6.0: 4, 7.0: 4}


def photons_per_energy(base: int) -> np.ndarray:
    """(ne,) photons per point at each tabulated energy."""
    return np.array([base * LOW_ENERGY_FACTOR.get(float(e), 1) for e in ENERGIES_KEV])


def _point(args):
    it, ig, base = args
    n = photons_per_energy(base)
    dgn = np.empty(ENERGIES_KEV.size)
    sigma = np.empty(ENERGIES_KEV.size)
    for j, count in enumerate(np.unique(n)):
        sel = n == count
        r = dgn_monoenergetic(
            ENERGIES_KEV[sel],
            float(THICKNESS_MM[it]),
            float(GLANDULAR_FRACTION[ig]),
            skin_mm=SKIN_MM,
            radius_mm=RADIUS_MM,
            n_photons=int(count),
            seed=[SEED, it, ig, j],
        )
        dgn[sel] = r.dgn
        sigma[sel] = r.dgn_sigma
    return it, ig, dgn, sigma


def build(base_photons: int, jobs: int = 1) -> dict[str, np.ndarray]:
    """Simulate the whole grid; return the npz fields."""
    shape = (ENERGIES_KEV.size, THICKNESS_MM.size, GLANDULAR_FRACTION.size)
    dgn = np.empty(shape)
    sigma = np.empty(shape)
    tasks = [
        (it, ig, base_photons)
        for it in range(THICKNESS_MM.size)
        for ig in range(GLANDULAR_FRACTION.size)
    ]
    t0 = time.perf_counter()
    if jobs > 1:
        with ProcessPoolExecutor(jobs) as pool:
            results = list(pool.map(_point, tasks))
    else:
        results = [_point(t) for t in tasks]
    for it, ig, d, s in results:
        dgn[:, it, ig] = d
        sigma[:, it, ig] = s
    seconds = time.perf_counter() - t0
    import xraydb

    return {
        "energies_kev": ENERGIES_KEV,
        "thickness_mm": THICKNESS_MM,
        "glandular_fraction": GLANDULAR_FRACTION,
        "dgn": dgn,
        "dgn_sigma": sigma,
        "n_photons": photons_per_energy(base_photons),
        "seed": np.int64(SEED),
        "skin_mm": np.float64(SKIN_MM),
        "radius_mm": np.float64(RADIUS_MM),
        "materials": np.str_(
            "skin=skin (skin_icru44), adipose=adipose (adipose_hammerstein), "
            "glandular=glandular (glandular_hammerstein)"
        ),
        "model": np.str_(
            "semicircular breast, skin top/bottom/curved edge, parallel beam normal incidence "
            "over the footprint, no paddle; photo + bound incoherent (KN angles) + coherent "
            "(Thomson x F^2); Woodcock tracking; Boone G-factor with KN mu_en"
        ),
        "version": np.str_(__version__),
        "numpy_version": np.str_(np.__version__),
        "xraydb_version": np.str_(xraydb.__version__),
        "build_seconds": np.float64(seconds),
        "jobs": np.int64(jobs),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photons", type=int, default=250_000, help="photons per point, 8-50 keV")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (output identical)")
    ap.add_argument("--out", type=Path, default=DEFAULT_TABLE, help="output .npz")
    a = ap.parse_args(argv)
    fields = build(a.photons, a.jobs)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=a.out.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **fields)
        os.replace(tmp, a.out)
    except BaseException:
        os.unlink(tmp)
        raise
    rel = fields["dgn_sigma"] / fields["dgn"]
    print(
        f"wrote {a.out} ({a.out.stat().st_size / 1024:.0f} KiB) in "
        f"{fields['build_seconds']:.0f} s with {a.jobs} job(s); relative standard error: "
        f"max {rel.max():.4f}, max at >= 8 keV {rel[3:].max():.4f}, median {np.median(rel):.4f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
