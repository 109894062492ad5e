"""The environment and command line every benchmark record stores (shared by the scripts).

The scripts run as ``python benchmarks/NAME.py``, which puts this folder first on
``sys.path``, so they import it as ``from _env import record_header``.  Only the standard
library is imported here at module level: several scripts set thread counts and CPU
affinity before numpy is imported, and this module must be importable before that.

* :func:`environment`: machine (architecture, CPU model, cpu count, usable cores, load,
  memory), Python, package versions, git commit (and whether the tree is dirty), the
  linear-solver backend that ``fem`` picks, the BLAS numpy was built with and the thread
  environment variables.
* :func:`record_header`: the environment plus the exact command line (the Python
  executable and ``sys.argv``, or the ``argv`` given to a script's ``main``), the working
  folder and a UTC timestamp.
"""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

__all__ = ["ROOT", "THREAD_VARS", "environment", "record_header", "reset_peak_rss", "rss_bytes"]

ROOT = Path(__file__).resolve().parents[1]

#: Thread-count variables recorded with every run (whatever a script sets or leaves).
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "TBB_NUM_THREADS",
    "EMBREE_NUM_THREADS",
)

#: Package versions in every record; a script adds its own (felupe, trimesh, ...).
PACKAGES = ("phantomgen", "numpy", "scipy")


def _version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_total_mib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _git(*args: str) -> str | None:
    # --no-optional-locks: a read-only look (plain ``git status`` may rewrite the index
    # while others work in the same tree)
    try:
        p = subprocess.run(
            ["git", "--no-optional-locks", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.rstrip("\n") if p.returncode == 0 else None


def git_state() -> dict:
    """Commit, ``git describe`` and the files that differ from it (tracked ones)."""
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "describe": None, "dirty": None, "changed_files": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    changed = [ln[3:] for ln in status.splitlines() if ln.strip()] if status else []
    return {
        "commit": commit,
        "describe": _git("describe", "--always", "--tags"),
        "dirty": bool(changed) if status is not None else None,
        "changed_files": changed[:200] if status is not None else None,
    }


def _blas() -> dict:
    """The BLAS / LAPACK numpy was built with (and what threadpoolctl sees, if installed)."""
    out: dict = {}
    try:
        import numpy as np

        cfg = np.show_config(mode="dicts")["Build Dependencies"]
        for key in ("blas", "lapack"):
            d = cfg.get(key, {})
            out[key] = {"name": d.get("name"), "version": d.get("version")}
            if d.get("openblas configuration"):
                out[key]["configuration"] = d["openblas configuration"]
    except Exception as exc:  # noqa: BLE001  (older numpy: no dict config)
        out["error"] = f"{type(exc).__name__}: {exc}"
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        pass
    else:
        out["runtime"] = [
            {k: d.get(k) for k in ("internal_api", "version", "num_threads", "filepath")}
            for d in threadpool_info()
        ]
    return out


def _solver_backend() -> dict:
    """The sparse direct solver ``fem`` uses with ``linear="auto"`` (the compression's)."""
    try:
        from fem.linear import have_pardiso
    except Exception as exc:  # noqa: BLE001
        return {"auto": None, "error": f"fem not importable: {type(exc).__name__}: {exc}"}
    if have_pardiso():
        return {"auto": "pardiso", "pypardiso": _version("pypardiso"), "mkl": _version("mkl")}
    return {"auto": "scipy SuperLU (AMG-CG above 300 000 unknowns)", "pypardiso": None}


def environment(packages: Sequence[str] = ()) -> dict:
    """Where and with what a benchmark runs; ``packages``: extra distributions to version."""
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = None
    try:
        load = list(os.getloadavg())
    except (AttributeError, OSError):
        load = None
    names = list(dict.fromkeys([*PACKAGES, *packages]))
    return {
        "machine": platform.machine(),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "os_cpu_count": os.cpu_count(),
        "cores_available": cores,
        "load_average": load,
        "mem_total_mib": _mem_total_mib(),
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "packages": {n: _version(n) for n in names},
        "git": git_state(),
        "solver_backend": _solver_backend(),
        "blas": _blas(),
        "thread_env": {k: os.environ.get(k) for k in THREAD_VARS},
    }


def command_line(argv: Sequence[str] | None = None, script: str | None = None) -> list[str]:
    """The command as run: the Python executable, then ``sys.argv``.

    ``argv`` (a script's ``main(argv)`` arguments, without the script) replaces
    ``sys.argv[1:]`` and ``script`` its ``sys.argv[0]`` when the script's ``main`` was
    called from Python rather than from the command line.
    """
    if argv is None:
        return [sys.executable, *sys.argv]
    if script is None:
        script = sys.argv[0] if sys.argv and sys.argv[0] else "?"
    else:
        try:
            script = os.path.relpath(script)
        except ValueError:  # another drive (Windows)
            pass
    return [sys.executable, script, *argv]


def record_header(
    argv: Sequence[str] | None = None,
    *,
    script: str | None = None,
    packages: Sequence[str] = (),
) -> dict:
    """``command`` (shell-quoted), ``argv``, ``cwd``, ``timestamp_utc`` and ``environment``.

    Call it with ``argv=None`` from a script run as ``python benchmarks/NAME.py ...``; a
    ``main(argv)`` called with a list passes that list and ``script=__file__``.
    """
    cmd = command_line(argv, script)
    return {
        "command": shlex.join(cmd),
        "argv": cmd,
        "cwd": os.getcwd(),
        "timestamp_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "environment": environment(packages),
    }


def rss_bytes() -> tuple[int, int]:
    """(current, peak) resident set size of this process, bytes.

    From ``/proc/self/status`` (VmRSS, VmHWM): unlike ``ru_maxrss``, which keeps
    the parent's high-water mark across fork + exec, VmHWM belongs to this
    process image and can be reset (:func:`reset_peak_rss`).
    """
    import resource

    vals = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                vals[line[:5]] = int(line.split()[1]) * 1024
        return vals["VmRSS"], vals["VmHWM"]
    except (OSError, KeyError):  # not Linux: ru_maxrss (KiB on Linux, bytes on macOS)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        peak *= 1 if sys.platform == "darwin" else 1024
        return peak, peak


def reset_peak_rss() -> None:
    """Reset VmHWM to the current RSS (Linux >= 4.0); a no-op elsewhere."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass

