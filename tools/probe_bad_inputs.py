#!/usr/bin/env python
"""Hostile-user probe of every ``phantomgen`` command.

Builds small valid fixtures once in a work folder, then runs a table of bad (and a few
legitimately unusual) inputs through the command line, two at a time, and classifies each run:

``ok``                  as expected: a bad input exits 2 with one line
                        ``phantomgen CMD: error: ...`` (or an argparse usage error) that says what
                        is wrong; an ``ok`` case exits 0
``traceback``           stderr holds a Python traceback (a bug)
``silent``              a bad input exited 0 (a silent wrong output)
``vague``               exit 2, but the message is missing, several lines, too short, or does not
                        name the bad value / option / file
``wrong-exit``          a bad input exited with a code other than 0 or 2 (or was killed by a signal)
``unbounded``           still running at the case's timeout (or a MemoryError under the memory cap)
``unexpected-failure``  a legitimate input failed

Writes ``benchmarks/results/bad_inputs.json`` and ``docs/bad_inputs.md``.  Exit code 0 when
every case run is ``ok``, else 1.

    python tools/probe_bad_inputs.py                 # everything (fixtures are reused)
    python tools/probe_bad_inputs.py --only synth-voxel-neg,img-mas-nan
    python tools/probe_bad_inputs.py --list          # case ids
    python tools/probe_bad_inputs.py --rebuild       # rebuild the fixtures

In the table, ``W/`` is the work folder with the shared fixtures and ``O/`` the case's own
scratch folder (emptied before the case runs).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "cli.py"
RESULTS_JSON = ROOT / "benchmarks" / "results" / "bad_inputs.json"
DOC_MD = ROOT / "docs" / "bad_inputs.md"
DEFAULT_WORK = Path(tempfile.gettempdir()) / "phantomgen-probe"
FIXTURE_STAMP = "fixtures.json"
FIXTURE_LAYOUT = 5  # bump when the fixtures change
MEMORY_CAP_BYTES = 8 * 1024**3  # address-space cap per case: a huge allocation fails, not the host
READ_ONLY_DIR = "/sys/phantomgen-probe"  # not writable even by root (chmod is, for root)
CLASSES = ("ok", "traceback", "silent", "vague", "wrong-exit", "unbounded", "unexpected-failure")


# --------------------------------------------------------------------------------------------
# cases


@dataclass(frozen=True)
class Case:
    id: str
    args: tuple[str, ...]  # after "phantomgen"; W/ and O/ are placeholders
    desc: str
    expect: str = "error"  # "error" or "ok"
    mention: tuple[str, ...] = ()  # the message names at least one of these (case-insensitive)
    timeout: float = 60.0
    prep: tuple[tuple[str, ...], ...] = ()  # ("file", "O/x", text) | ("copy", "W/src", "O/dst")

    @property
    def command(self) -> str:
        return "phantomgen " + shlex.join(self.args) if self.args else "phantomgen"


CASES: list[Case] = []


def case(cid, cmd, desc, expect="error", mention=(), timeout=60.0, prep=()):
    if any(c.id == cid for c in CASES):
        raise RuntimeError(f"duplicate case id {cid}")
    if isinstance(mention, str):
        mention = (mention,)
    CASES.append(Case(cid, tuple(shlex.split(cmd)), desc, expect, tuple(mention), timeout, prep))


AFILE = (("file", "O/afile.txt", "not a folder\n"),)

# --- the command itself
case("cli-no-command", "", "no command at all", mention=("command", "required"))
case("cli-unknown-command", "frobnicate", "unknown command", mention="frobnicate")
case("cli-version", "--version", "--version", expect="ok")

# --- synth (base: 200 mL at 1 mm, ~20 s when it succeeds)
S = "synth --seed 1 --volume 200 --voxel 1 --out O/s"
case("synth-seed-missing", "synth --out O/s", "no --seed", mention="seed")
case("synth-seed-text", "synth --seed abc --out O/s", "--seed abc", mention="abc")
case("synth-seed-float", "synth --seed 1.5 --out O/s", "--seed 1.5", mention="1.5")
case("synth-seed-neg", S.replace("--seed 1", "--seed -1"), "negative seed", mention="seed")
for tag, val, desc in (
    ("zero", "0", "zero voxel"),
    ("neg", "-1", "negative voxel"),
    ("nan", "nan", "NaN voxel"),
    ("inf", "inf", "infinite voxel"),
    ("50", "50", "voxel 50 mm (wrong unit: µm meant?) = a few voxels per breast"),
    ("tiny", "0.001", "voxel 1 µm: a 10^11-voxel grid"),
):
    case(f"synth-voxel-{tag}", S.replace("--voxel 1", f"--voxel {val}"), desc, mention="voxel")
case("synth-voxel-text", S.replace("--voxel 1", "--voxel one"), "--voxel one", mention="one")
for tag, val, desc in (
    ("zero", "0", "zero volume"),
    ("neg", "-200", "negative volume"),
    ("nan", "nan", "NaN volume"),
    ("inf", "inf", "infinite volume"),
    ("huge", "1e7", "10 m³ breast"),
    ("tiny", "0.01", "0.01 mL breast"),
):
    case(
        f"synth-volume-{tag}", S.replace("--volume 200", f"--volume {val}"), desc, mention="volume"
    )
for tag, val, desc in (
    ("neg", "-0.1", "negative glandular fraction"),
    ("over1", "1.5", "glandular fraction 1.5"),
    ("nan", "nan", "NaN glandular fraction"),
    ("percent", "20", "glandular 20 (percent, not a fraction)"),
):
    case(f"synth-glandular-{tag}", S + f" --glandular {val}", desc, mention="glandular")
case(
    "synth-out-file",
    S.replace("O/s", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "synth-out-readonly",
    S.replace("O/s", READ_ONLY_DIR),
    "--out in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case("synth-out-empty", S.replace("O/s", "''"), "--out ''", mention=("out", "empty"))
case("synth-out-missing", "synth --seed 1", "no --out", mention="out")

# --- compress, simple model (~9 s when it succeeds)
CS = "compress W/ph --model simple --thickness 50 --out O/c"
for tag, val, desc in (
    ("zero", "0", "zero thickness"),
    ("neg", "-50", "negative thickness"),
    ("nan", "nan", "NaN thickness"),
    ("inf", "inf", "infinite thickness"),
    ("5cm", "5", "thickness 5 (cm meant): 5 mm"),
    ("huge", "1e6", "thickness 1 km: no compression at all"),
    ("tiny", "1e-6", "thickness 1 nm"),
):
    case(
        f"cs-thick-{tag}",
        CS.replace("--thickness 50", f"--thickness {val}"),
        desc,
        mention="thickness",
    )
case(
    "cs-thick-text",
    CS.replace("--thickness 50", "--thickness 5cm"),
    "--thickness 5cm",
    mention="5cm",
)
case(
    "cs-neither",
    CS.replace(" --thickness 50", ""),
    "neither --thickness nor --force",
    mention=("thickness", "force"),
)
case("cs-both", CS + " --force 50", "both --thickness and --force", mention=("thickness", "force"))
case(
    "cs-force-only",
    CS.replace("--thickness 50", "--force 50"),
    "--force with the simple model (it has no forces)",
    mention="force",
)
case(
    "cs-mlo-angle-400",
    CS + " --view mlo --mlo-angle 400",
    "MLO angle 400°",
    mention=("angle", "400"),
)
case("cs-mlo-angle-nan", CS + " --view mlo --mlo-angle nan", "NaN MLO angle", mention="angle")
case(
    "cs-mlo-angle-neg90",
    CS + " --view mlo --mlo-angle -90",
    "MLO angle -90° (paddle vertical)",
    mention="angle",
)
case("cs-view-bad", CS + " --view lateral", "--view lateral", mention="lateral")
case("cs-model-bad", CS.replace("simple", "magic"), "--model magic", mention="magic")
case(
    "cs-phantom-missing",
    CS.replace("W/ph", "W/nope"),
    "phantom folder does not exist",
    mention="nope",
)
case(
    "cs-phantom-file",
    CS.replace("W/ph", "O/afile.txt"),
    "phantom is a file",
    mention="afile",
    prep=AFILE,
)
case(
    "cs-phantom-emptydir",
    CS.replace("W/ph", "W/emptydir"),
    "phantom is an empty folder",
    mention=("emptydir", "phantom.json"),
)
case(
    "cs-already-compressed",
    CS.replace("W/ph", "W/cmp"),
    "an already compressed phantom",
    mention="compress",
)
case(
    "cs-out-file",
    CS.replace("O/c", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "cs-out-readonly",
    CS.replace("O/c", READ_ONLY_DIR),
    "--out in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case(
    "cs-out-same",
    "compress O/ph --model simple --thickness 50 --out O/ph",
    "--out is the input phantom (overwrites it)",
    mention=("ph", "same", "input"),
    prep=(("copy", "W/ph", "O/ph"),),
)
case(
    "cs-pj-list",
    CS.replace("W/ph", "W/bad/pj_list"),
    "phantom.json is a list",
    mention="phantom.json",
)
case("cs-ok-mlo", CS + " --view mlo", "simple MLO at 45° (legitimate)", expect="ok")
case(
    "cs-ok-mlo-60",
    CS + " --view mlo --mlo-angle 60",
    "MLO at 60° (steep but legitimate)",
    expect="ok",
)

# --- compress, FE model: argument checks must fail in seconds (a real FE run takes minutes)
CF = "compress W/ph --model fe --thickness 50 --out O/c"
for tag, val, desc in (
    ("zero", "0", "zero thickness"),
    ("neg", "-50", "negative thickness"),
    ("nan", "nan", "NaN thickness"),
    ("inf", "inf", "infinite thickness"),
    ("5cm", "5", "thickness 5 (cm meant)"),
    ("huge", "1e6", "thickness 1 km"),
):
    case(
        f"cf-thick-{tag}",
        CF.replace("--thickness 50", f"--thickness {val}"),
        desc,
        mention="thickness",
    )
for tag, val, desc in (
    ("zero", "0", "zero force"),
    ("neg", "-50", "negative force"),
    ("nan", "nan", "NaN force"),
    ("inf", "inf", "infinite force"),
    ("huge", "1e9", "10^9 N"),
):
    case(f"cf-force-{tag}", CF.replace("--thickness 50", f"--force {val}"), desc, mention="force")
case("cf-both", CF + " --force 50", "both --thickness and --force", mention=("thickness", "force"))
case(
    "cf-neither",
    CF.replace(" --thickness 50", ""),
    "neither --thickness nor --force",
    mention=("thickness", "force"),
)
for tag, val, desc in (
    ("zero", "0", "zero tets"),
    ("neg", "-5", "negative tet count"),
    ("tiny", "10", "10 tets for a breast"),
    ("huge", "1000000000", "10^9 tets"),
):
    case(f"cf-tets-{tag}", CF + f" --target-tets {val}", desc, mention=("tets", "tet"))
case("cf-tets-float", CF + " --target-tets 2e4", "--target-tets 2e4 (not an int)", mention="2e4")
case("cf-steps-zero", CF + " --steps 0", "zero load steps", mention="steps")
case("cf-steps-neg", CF + " --steps -3", "negative load steps", mention="steps")
for tag, val, desc in (
    ("zero", "0", "zero surface edge"),
    ("neg", "-3", "negative surface edge"),
    ("nan", "nan", "NaN surface edge"),
    ("huge", "1e4", "10 m surface edge"),
):
    case(f"cf-edge-{tag}", CF + f" --surface-edge {val}", desc, mention=("edge", "surface"))
case(
    "cf-materials-missing",
    CF + " --materials W/nope.toml",
    "--materials file missing",
    mention="nope.toml",
)
case(
    "cf-materials-syntax",
    CF + " --materials W/mat/syntax.toml",
    "mechanics TOML syntax error",
    mention="syntax.toml",
)
case(
    "cf-materials-nu-half",
    CF + " --materials W/mat/nu_half.toml",
    "mechanics nu = 0.5 (must be < 0.5)",
    mention=("nu", "0.5"),
)
case(
    "cf-materials-neg-e",
    CF + " --materials W/mat/neg_e.toml",
    "mechanics negative E_kpa",
    mention=("e_kpa", "-4"),
)
case(
    "cf-materials-law",
    CF + " --materials W/mat/bad_law.toml",
    "mechanics unknown law form",
    mention=("form", "magic"),
)
case(
    "cf-materials-dir",
    CF + " --materials W/emptydir",
    "--materials is a folder",
    mention="emptydir",
)
case(
    "cf-labels-without",
    CF.replace("W/ph", "W/ph_nolabels") + " --material-source labels",
    "--material-source labels on a phantom without labels",
    mention=("label",),
)
case(
    "cf-already-compressed",
    CF.replace("W/ph", "W/cmp"),
    "an already compressed phantom",
    mention="compress",
)
case("cf-mlo-angle-nan", CF + " --view mlo --mlo-angle nan", "NaN MLO angle", mention="angle")
case(
    "cf-phantom-missing",
    CF.replace("W/ph", "W/nope"),
    "phantom folder does not exist",
    mention="nope",
)
case(
    "cf-out-file",
    CF.replace("O/c", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "cf-out-readonly",
    CF.replace("O/c", READ_ONLY_DIR),
    "--out in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case("cf-mesher-bad", CF + " --mesher gmsh", "--mesher gmsh", mention="gmsh")

# --- compare (both models; must fail in seconds)
Q = "compare W/ph --thickness 50 --out O/q"
case(
    "cmp-neither",
    Q.replace(" --thickness 50", ""),
    "neither --thickness nor --force",
    mention=("thickness", "force"),
)
case("cmp-both", Q + " --force 50", "both --thickness and --force", mention=("thickness", "force"))
for tag, val in (("zero", "0"), ("neg", "-50"), ("nan", "nan"), ("5cm", "5"), ("inf", "inf")):
    case(
        f"cmp-thick-{tag}",
        Q.replace("--thickness 50", f"--thickness {val}"),
        f"thickness {val}",
        mention="thickness",
    )
case("cmp-force-neg", Q.replace("--thickness 50", "--force -20"), "negative force", mention="force")
case(
    "cmp-phantom-missing",
    Q.replace("W/ph", "W/nope"),
    "phantom folder does not exist",
    mention="nope",
)
case(
    "cmp-compressed",
    Q.replace("W/ph", "W/cmp"),
    "an already compressed phantom",
    mention="compress",
)
case("cmp-tets-zero", Q + " --target-tets 0", "zero tets", mention=("tets", "tet"))
case("cmp-steps-zero", Q + " --steps 0", "zero load steps", mention="steps")
case(
    "cmp-out-file",
    Q.replace("O/q", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "cmp-pj-surfaces-number",
    Q.replace("W/ph", "W/bad/pj_surfaces_number"),
    "phantom.json 'surfaces' is a number",
    mention="surfaces",
)

# --- project
J = "project --mesh W/mesh/sphere.ply --geometry W/view/ok.json --path-length O/L.npy"
case("prj-ok-ply", J, "icosphere PLY (legitimate)", expect="ok")
case("prj-ok-stl", J.replace("sphere.ply", "sphere.stl"), "icosphere STL (legitimate)", expect="ok")
case("prj-ok-obj", J.replace("sphere.ply", "sphere.obj"), "icosphere OBJ (legitimate)", expect="ok")
case(
    "prj-ok-miss",
    J.replace("ok.json", "miss.json"),
    "detector that the mesh's shadow misses: all zeros (legitimate)",
    expect="ok",
)
for name, desc, mention in (
    ("missing.ply", "mesh file does not exist", "missing.ply"),
    ("empty.ply", "0-byte PLY", "empty.ply"),
    ("trunc.ply", "truncated PLY (half the bytes)", "trunc.ply"),
    ("text.ply", "text file named .ply", "text.ply"),
    ("nan.ply", "PLY with a NaN vertex", ("nan", "finite")),
    ("oob.ply", "face index past the last vertex", ("index", "range", "vertex", "vertices")),
    ("negidx.ply", "negative face index", ("index", "negative", "range", "vertex -1", "[-1")),
    ("open.ply", "open mesh (faces removed)", ("closed", "open", "boundary")),
    ("inverted.ply", "inverted normals (inside out)", ("orient", "inward", "inverted", "volume")),
    ("selfx.ply", "self-intersecting mesh", ("intersect",)),
    ("overlap.ply", "two overlapping spheres in one mesh", ("intersect", "overlap")),
    ("degenerate.ply", "a zero-area face", ("degenerate", "area")),
    ("pointcloud.ply", "vertices but no faces", ("face", "triangle")),
    ("huge.ply", "vertex coordinates 1e200 mm", ("finite", "coordinate", "large", "1e+200")),
    ("unknown.xyz", "unknown mesh format .xyz", ("xyz", "format")),
):
    case(f"prj-mesh-{name.split('.')[0]}", J.replace("sphere.ply", name), desc, mention=mention)
case(
    "prj-mesh-dir",
    J.replace("W/mesh/sphere.ply", "W/emptydir"),
    "mesh is a folder",
    mention="emptydir",
)
for name, desc, mention in (
    ("huge.json", "200000 x 200000 detector (160 GB of float32)", ("shape", "pixel", "large")),
    ("tiny_pixel.json", "0.0001 mm pixels (metres for mm?)", ("pixel",)),
    ("tiny_pixel_wide.json", "0.0001 mm pixels over 80 mm: 800000² pixels", ("pixel", "shape")),
    ("nokey.json", "no 'shape' key", "shape"),
    ("extrakey.json", "unknown key 'pixel_size'", "pixel_size"),
    ("list.json", "a JSON list", ("object", "list", "dict", "view")),
    ("empty.json", "0-byte file", ("json", "empty")),
    ("trunc.json", "truncated JSON", "json"),
    ("nan_source.json", "NaN source position", ("source", "finite", "nan")),
    ("zero_pixel.json", "zero pixel pitch", "pixel"),
    ("neg_pixel.json", "negative pixel pitch", "pixel"),
    ("shape_float.json", "shape [81.5, 81]", "shape"),
    ("shape_zero.json", "shape [0, 81]", "shape"),
    ("shape_3d.json", "shape [81, 81, 3]", "shape"),
    ("shape_str.json", "shape ['81', '81']", "shape"),
    ("axes_parallel.json", "u_axis = v_axis", ("orthogonal", "axis")),
    ("axes_zero.json", "zero u_axis", ("unit", "axis")),
    ("axes_long.json", "u_axis (2,0,0)", ("unit", "axis")),
    ("in_plane.json", "source in the detector plane", ("plane", "source")),
    ("strings.json", "source_mm 'abc'", ("source", "abc")),
):
    case(f"prj-view-{name.split('.')[0]}", J.replace("ok.json", name), desc, mention=mention)
case(
    "prj-view-missing",
    J.replace("W/view/ok.json", "W/view/nope.json"),
    "geometry file missing",
    mention="nope.json",
)
case(
    "prj-view-toml",
    J.replace("W/view/ok.json", "W/sys/ok.toml"),
    "a system TOML given as VIEW.json",
    mention=("ok.toml", "json"),
)
case(
    "prj-out-dir",
    J.replace("O/L.npy", "W/emptydir"),
    "--path-length is a folder",
    mention="emptydir",
)
case(
    "prj-out-readonly",
    J.replace("O/L.npy", READ_ONLY_DIR + "/L.npy"),
    "--path-length in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case(
    "prj-out-empty",
    J.replace("O/L.npy", "''"),
    "--path-length ''",
    mention=("path-length", "path_length", "empty", "output"),
)
# (no device-file outputs such as /dev/full: as root, an atomic write renames its temporary
# file over the device node and replaces it)
case(
    "prj-out-same",
    "project --mesh O/sphere.ply --geometry W/view/ok.json --path-length O/sphere.ply",
    "--path-length is the input mesh (overwrites it)",
    mention=("sphere.ply", "same", "input", "npy"),
    prep=(("copy", "W/mesh/sphere.ply", "O/sphere.ply"),),
)
case(
    "prj-no-geometry",
    "project --mesh W/mesh/sphere.ply --path-length O/L.npy",
    "no --geometry",
    mention="geometry",
)

# --- run (argument checks must fail in seconds; the run itself takes minutes)
R = "run --out O/r --compression simple --no-dbt"
RF = "run --out O/r --no-dbt"
for tag, val, desc in (
    ("zero", "0", "zero volume"),
    ("neg", "-600", "negative volume"),
    ("nan", "nan", "NaN volume"),
    ("inf", "inf", "infinite volume"),
    ("huge", "1e6", "1000 L breast"),
    ("tiny", "0.5", "0.5 mL breast"),
):
    case(f"run-volume-{tag}", R + f" --volume {val}", desc, mention="volume")
for tag, val, desc in (
    ("neg", "-0.1", "negative density"),
    ("over1", "1.5", "density 1.5"),
    ("nan", "nan", "NaN density"),
    ("percent", "20", "density 20 (percent)"),
    ("above-max", "0.95", "density 0.95 (help: 0-0.7)"),
):
    case(f"run-density-{tag}", R + f" --density {val}", desc, mention=("density", "glandular"))
for tag, val, desc in (
    ("zero", "0", "zero thickness"),
    ("neg", "-50", "negative thickness"),
    ("nan", "nan", "NaN thickness"),
    ("5cm", "5", "thickness 5 (cm meant)"),
    ("huge", "1e6", "thickness 1 km"),
):
    case(f"run-thick-{tag}", R + f" --thickness {val}", desc, mention="thickness")
case("run-force-simple", R + " --force 50", "--force with --compression simple", mention="force")
case("run-force-zero", RF + " --force 0", "FE run with zero force", mention="force")
case("run-force-neg", RF + " --force -10", "FE run with negative force", mention="force")
case("run-force-nan", RF + " --force nan", "FE run with NaN force", mention="force")
case(
    "run-fe-thick-neg",
    RF + " --thickness -50",
    "FE run with negative thickness",
    mention="thickness",
)
case(
    "run-both",
    R + " --thickness 50 --force 50",
    "both --thickness and --force (argparse)",
    mention=("thickness", "force"),
)
case("run-system-unknown", R + " --system siemens", "unknown system preset", mention="siemens")
case(
    "run-system-syntax",
    R + " --system W/sys/syntax.toml",
    "system TOML syntax error",
    mention="syntax.toml",
)
case("run-system-dir", R + " --system W/emptydir", "system is a folder", mention="emptydir")
case(
    "run-system-spectrum",
    R + " --system W/sys/spectrum.toml",
    "unknown spectrum in TOML",
    mention=("spectrum", "W/Xx"),
)
case("run-seed-neg", R + " --seed -1", "negative seed", mention="seed")
case("run-seed-text", R + " --seed x", "--seed x", mention="x")
case("run-subject-bad", R + " --subject real", "--subject real", mention="real")
case(
    "run-compression-bad",
    "run --out O/r --compression rubber",
    "--compression rubber",
    mention="rubber",
)
case(
    "run-out-file",
    R.replace("O/r", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "run-out-readonly",
    R.replace("O/r", READ_ONLY_DIR),
    "--out in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case(
    "run-out-phantom",
    R.replace("O/r", "O/ph"),
    "--out is an existing phantom folder",
    mention=("ph", "phantom", "exists"),
    prep=(("copy", "W/ph", "O/ph"),),
)

# --- morph
M = "morph --volume 400 --density 0.2 --seed 1 --out O/m"
for tag, val, desc in (
    ("zero", "0", "zero volume"),
    ("neg", "-400", "negative volume"),
    ("nan", "nan", "NaN volume"),
    ("inf", "inf", "infinite volume"),
    ("huge", "1e6", "1000 L breast"),
    ("tiny", "1", "1 mL breast"),
):
    case(
        f"morph-volume-{tag}", M.replace("--volume 400", f"--volume {val}"), desc, mention="volume"
    )
for tag, val, desc in (
    ("neg", "-0.1", "negative density"),
    ("over1", "1.2", "density 1.2"),
    ("nan", "nan", "NaN density"),
    ("above-max", "0.9", "density 0.9 (help: 0-0.7)"),
    ("percent", "20", "density 20 (percent)"),
):
    case(
        f"morph-density-{tag}",
        M.replace("--density 0.2", f"--density {val}"),
        desc,
        mention=("density", "glandular"),
    )
for tag, val, desc, mention in (
    ("text", "a,b", "--shape a,b", ("shape", "a,b")),
    ("nan", "1,nan", "NaN shape coordinate", ("shape", "nan")),
    ("inf", "inf,0", "infinite shape coordinate", ("shape", "inf")),
    ("extreme", "100,-100", "shape 100 standard deviations out", ("shape", "100")),
    ("long", ",".join(["0.5"] * 40), "40 shape coordinates", ("shape", "coordinates", "40")),
):
    case(f"morph-shape-{tag}", M + f" --shape {val}", desc, mention=mention)
for tag, val, desc in (
    ("neg", "-5", "negative nipple distance"),
    ("zero", "0", "zero nipple distance"),
    ("huge", "1e5", "nipple 100 m from the chest wall"),
    ("nan", "nan", "NaN nipple distance"),
):
    case(f"morph-nipple-{tag}", M + f" --nipple-distance {val}", desc, mention="nipple")
for tag, val, desc in (
    ("zero", "0", "zero voxel"),
    ("neg", "-1", "negative voxel"),
    ("nan", "nan", "NaN voxel"),
    ("50", "50", "voxel 50 mm (wrong unit)"),
    ("tiny", "0.001", "voxel 1 µm"),
):
    case(f"morph-voxel-{tag}", M + f" --voxel {val}", desc, mention="voxel")
for tag, val, desc in (
    ("zero", "0", "blend 0 templates"),
    ("neg", "-2", "blend -2"),
    ("huge", "100", "blend 100 of 8 templates"),
):
    case(f"morph-blend-{tag}", M + f" --blend {val}", desc, mention="blend")
case(
    "morph-template-unknown",
    M + " --template T99",
    "--template T99 (not in the library)",
    mention="T99",
)
case(
    "morph-templates-missing",
    M + " --templates W/nope",
    "--templates folder missing",
    mention="nope",
)
case(
    "morph-templates-empty",
    M + " --templates W/emptydir",
    "--templates is an empty folder",
    mention="emptydir",
)
case(
    "morph-templates-badjson",
    M + " --templates W/lib/badjson",
    "library.json is not JSON",
    mention=("library.json", "badjson"),
)
case("morph-birads-bad", M + " --birads e", "--birads e", mention="'e'")
case(
    "morph-birads-density",
    "morph --birads a --density 0.3 --seed 1 --out O/m",
    "--birads with --density (conflict)",
    mention=("birads", "density"),
)
case("morph-seed-neg", M.replace("--seed 1", "--seed -1"), "negative seed", mention="seed")
case("morph-seed-missing", M.replace(" --seed 1", ""), "no --seed", mention="seed")
case(
    "morph-out-file",
    M.replace("O/m", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "morph-out-readonly",
    M.replace("O/m", READ_ONLY_DIR),
    "--out in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)

# --- templates
case("tpl-list-ok", "templates list", "the shipped library (legitimate)", expect="ok")
case(
    "tpl-list-missing",
    "templates list --templates W/nope",
    "library folder missing",
    mention="nope",
)
case(
    "tpl-list-empty",
    "templates list --templates W/emptydir",
    "library is an empty folder",
    mention="emptydir",
)
case(
    "tpl-list-file", "templates list --templates W/afile.txt", "library is a file", mention="afile"
)
case(
    "tpl-list-badjson",
    "templates list --templates W/lib/badjson",
    "library.json not JSON",
    mention=("library.json", "badjson"),
)
case(
    "tpl-list-listjson",
    "templates list --templates W/lib/listjson",
    "library.json is a list",
    mention=("library.json", "listjson"),
)
case(
    "tpl-list-noref",
    "templates list --templates W/lib/noref",
    "library.json without its reference.ply",
    mention=("reference", "noref"),
)
case(
    "tpl-list-notemplates",
    "templates list --templates W/lib/notemplates",
    "library with zero templates",
    mention=("no templates", "notemplates"),
)
case(
    "tpl-list-missingdir",
    "templates list --templates W/lib/missingdir",
    "library.json names a template folder that is missing",
    mention="T99",
)
case(
    "tpl-action-bad", "templates remove T01", "templates remove (no such action)", mention="remove"
)
TA = "templates add W/ph --templates O/lib"
case(
    "tpl-add-nolabels",
    TA.replace("W/ph", "W/ph_nolabels"),
    "subject without a label volume",
    mention=("label",),
)
case(
    "tpl-add-compressed",
    TA.replace("W/ph", "W/cmp"),
    "a compressed phantom",
    mention=("label", "compress"),
)
case("tpl-add-missing", TA.replace("W/ph", "W/nope"), "subject folder missing", mention="nope")
case("tpl-add-no-templates", "templates add W/ph", "no --templates", mention="templates")
case(
    "tpl-add-templates-file",
    TA.replace("O/lib", "O/afile.txt"),
    "--templates is a file",
    mention="afile",
    prep=AFILE,
)
case(
    "tpl-add-name-exists",
    TA + " --name T01",
    "name of an existing template, no --replace",
    mention=("T01", "exists"),
)
case(
    "tpl-add-name-traversal",
    TA + " --name ../escape",
    "--name ../escape",
    mention=("name", "escape"),
)
case("tpl-add-name-empty", TA + " --name ''", "--name ''", mention="name")
case("tpl-add-name-slash", TA + " --name a/b", "--name a/b", mention=("name", "a/b"))
case(
    "tpl-add-pj-list",
    TA.replace("W/ph", "W/bad/pj_list"),
    "phantom.json is a list",
    mention="phantom.json",
)
case(
    "tpl-add-lv-nospacing",
    TA.replace("W/ph", "W/bad/lv_nospacing"),
    "label volume entry without spacing_mm_zyx",
    mention="spacing",
)

# --- image (of the compressed fixture; ~20 s when it succeeds)
IM = "image W/cmp --out O/i"
case(
    "img-uncompressed",
    IM.replace("W/cmp", "W/ph"),
    "an uncompressed phantom",
    mention=("compress",),
)
case("img-missing", IM.replace("W/cmp", "W/nope"), "phantom folder missing", mention="nope")
for tag, val, desc in (
    ("zero", "0", "zero mAs"),
    ("neg", "-5", "negative mAs"),
    ("nan", "nan", "NaN mAs"),
    ("inf", "inf", "infinite mAs"),
    ("huge", "1e9", "10^9 mAs"),
    ("tiny", "1e-9", "10^-9 mAs (no photons)"),
):
    case(f"img-mas-{tag}", IM + f" --mas {val}", desc, mention="mas")
case("img-mas-text", IM + " --mas auto", "--mas auto", mention="auto")
case("img-mode-bad", IM + " --mode ct", "--mode ct", mention="ct")
case("img-laterality-bad", IM + " --laterality X", "--laterality X", mention="X")
case("img-seed-neg", IM + " --seed -1", "negative noise seed", mention="seed")
case("img-system-unknown", IM + " --system hologic", "unknown system preset", mention="hologic")
case("img-system-empty", IM + " --system ''", "--system ''", mention="system")
case("img-system-dir", IM + " --system W/emptydir", "--system is a folder", mention="emptydir")
case(
    "img-system-ok-toml",
    IM + " --system W/sys/ok.toml --no-noise",
    "a preset copied to TOML (legitimate)",
    expect="ok",
)
for name, desc, mention in (
    ("syntax", "TOML syntax error", "syntax.toml"),
    ("empty", "0-byte TOML", ("empty.toml", "missing", "required")),
    ("spectrum", "unknown spectrum 'W/Xx'", "W/Xx"),
    ("nviews_float", "n_views = 2.5", "n_views"),
    ("nviews_str", 'n_views = "25"', "n_views"),
    ("nviews_zero", "n_views = 0", "n_views"),
    ("nviews_huge", "n_views = 100000 (DBT)", "n_views"),
    ("nokey", "no dm_pixel_mm", "dm_pixel_mm"),
    ("nogeometry", "no [geometry] table", "geometry"),
    ("unknownkey", "unknown key 'pixel_size_mm'", "pixel_size_mm"),
    ("neg_pixel", "negative pixel_mm", "pixel"),
    ("pixel_um", "dm_pixel_mm = 85 (µm meant)", ("pixel", "85")),
    ("kvp_zero", "dm_kvp = 0", "kvp"),
    ("kvp_huge", "dm_kvp = 500", "kvp"),
    ("kvp_nan", "dm_kvp = nan", "kvp"),
    ("arc_huge", "arc_deg = 400", "arc"),
    ("pivot_gt_sid", "source_to_pivot_mm > source_to_detector_mm", "pivot"),
    ("grid_str", 'dm_grid = "yes"', "grid"),
    ("focal_neg", "focal_spot_mm = -0.3", "focal"),
    ("gap_neg", "breast_support_gap_mm = -100 (breast below the detector)", "gap"),
    ("sid_tiny", "source_to_detector_mm = 65 (cm meant?), pivot 60", ("source", "short")),
    ("name_num", "name = 5 (not a string)", "name"),
):
    mode = " --mode dbt" if name == "nviews_huge" else ""
    case(
        f"img-toml-{name.replace('_', '-')}",
        IM + f" --system W/sys/{name}.toml{mode}",
        desc,
        mention=mention,
    )
case(
    "img-out-file",
    IM.replace("O/i", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "img-out-readonly",
    IM.replace("O/i", READ_ONLY_DIR),
    "--out in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case(
    "img-pj-list",
    IM.replace("W/cmp", "W/bad/pj_list"),
    "phantom.json is a list",
    mention="phantom.json",
)
for name, desc, mention in (
    ("cs_model", "compression.model 'rubber'", ("model", "rubber")),
    ("cs_neg_thickness", "compression.thickness_mm -50", "thickness"),
    ("cs_axis", "compression.axis (0,0,2) (not unit)", "axis"),
    ("cs_string", "compression is a string", "compression"),
    ("cs_unknown_key", "compression has an unknown key", ("key", "paddle_colour")),
    ("cs_view", "compression.view 'XX'", ("view", "XX")),
):
    case(
        f"img-{name.replace('_', '-')}", IM.replace("W/cmp", f"W/bad/{name}"), desc, mention=mention
    )

# --- analyze
AN = "analyze W/an/ok.npy --pixel-mm 0.085 --out O/a"
case("an-ok-npy", AN, "the DM image as .npy (legitimate)", expect="ok")
case(
    "an-ok-dcm",
    "analyze W/img/dm_for_processing.dcm --out O/a",
    "the DICOM of phantomgen image, pitch from the file (legitimate)",
    expect="ok",
)
for name, desc, mention in (
    ("const.npy", "constant image", ("constant", "variation", "flat", "const")),
    ("tiny.npy", "4x4 image", ("small", "4", "roi")),
    ("nan.npy", "image with a NaN pixel", ("nan", "finite")),
    ("allnan.npy", "all-NaN image", ("nan", "finite")),
    ("inf.npy", "image with an inf pixel", ("inf", "finite")),
    ("oned.npy", "1-D array", ("2-d", "2d", "1-d", "1d", "dimension")),
    ("threed.npy", "3-D array (3 x 256 x 256)", ("2-d", "2d", "3-d", "3d", "dimension")),
    ("empty.npy", "0 x 0 array", ("empty", "0", "small")),
    ("complex.npy", "complex image", "complex"),
    ("bool.npy", "boolean image", ("bool", "binary")),
    ("str.npy", "array of strings", ("str", "numeric", "dtype")),
    ("object.npy", "pickled object array", ("object", "pickle")),
    ("garbage.npy", "random bytes named .npy", "garbage.npy"),
    ("trunc.npy", "truncated .npy", "trunc.npy"),
    ("empty_file.npy", "0-byte .npy", "empty_file.npy"),
    ("const.png", "constant PNG", ("constant", "variation", "flat", "const")),
    ("tiny.png", "8x8 PNG", ("small", "8", "roi")),
    ("texture.jpg", "JPEG (unsupported format)", ("jpg", "format", "suffix")),
    ("fake.dcm", "text file named .dcm", "fake.dcm"),
    ("image.txt", "text file named .txt", ("txt", "format", "suffix")),
):
    case(
        f"an-{name.replace('.', '-').replace('_', '-')}",
        AN.replace("ok.npy", name),
        desc,
        mention=mention,
    )
case("an-missing", AN.replace("ok.npy", "nope.npy"), "image file missing", mention="nope.npy")
case("an-dir", AN.replace("W/an/ok.npy", "W/emptydir"), "image is a folder", mention="emptydir")
case("an-no-pixel", AN.replace(" --pixel-mm 0.085", ""), ".npy without --pixel-mm", mention="pixel")
for tag, val, desc in (
    ("zero", "0", "zero pitch"),
    ("neg", "-0.1", "negative pitch"),
    ("nan", "nan", "NaN pitch"),
    ("inf", "inf", "infinite pitch"),
    ("85", "85", "pitch 85 (µm meant)"),
    ("tiny", "1e-9", "pitch 1 pm"),
):
    case(
        f"an-pixel-{tag}",
        AN.replace("--pixel-mm 0.085", f"--pixel-mm {val}"),
        desc,
        mention="pixel",
    )
case(
    "an-out-file",
    AN.replace("O/a", "O/afile.txt"),
    "--out is an existing file",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)

# --- ct (simulated CT of a subject; ~7 s when it succeeds)
CT = "ct W/ph --out O/ct.nrrd"
case("ct-missing", CT.replace("W/ph", "W/nope"), "subject folder missing", mention="nope")
case(
    "ct-nolabels",
    CT.replace("W/ph", "W/ph_nolabels"),
    "subject without a label volume",
    mention="label",
)
case(
    "ct-compressed",
    CT.replace("W/ph", "W/cmp"),
    "a compressed phantom (no labels)",
    mention=("label", "compress"),
)
case(
    "ct-suffix-bad",
    CT.replace("ct.nrrd", "ct.xyz"),
    "--out with an unknown suffix .xyz",
    mention=("xyz", "suffix", "format"),
)
case(
    "ct-suffix-none",
    CT.replace("ct.nrrd", "ct"),
    "--out without a suffix",
    mention=("suffix", "format", "nrrd"),
)
case("ct-out-dir", CT.replace("O/ct.nrrd", "W/emptydir"), "--out is a folder", mention="emptydir")
case(
    "ct-out-readonly",
    CT.replace("O/ct.nrrd", READ_ONLY_DIR + "/ct.nrrd"),
    "--out in a read-only folder",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case(
    "ct-out-same",
    "ct O/ph --out O/ph/labels.nrrd",
    "--out is the subject's own labels.nrrd",
    mention=("labels.nrrd", "same", "input"),
    prep=(("copy", "W/ph", "O/ph"),),
)
case("ct-seed-neg", CT + " --seed -1", "negative noise seed", mention="seed")
case("ct-seed-text", CT + " --seed abc", "--seed abc", mention="abc")
for name, desc, mention in (
    ("lv_nospacing", "label entry without spacing_mm_zyx", "spacing"),
    ("lv_missing_file", "labels.nrrd listed but missing", "labels.nrrd"),
    ("lv_corrupt", "labels.nrrd is random bytes", "labels.nrrd"),
    ("lv_float", "labels.nrrd of float32", ("float", "integer")),
    ("lv_2d", "a 2-D labels.nrrd", ("3d", "2d", "dimension")),
    ("lv_bad_label", "a voxel with label 9 (not in the table)", ("9", "label")),
):
    case(f"ct-{name.replace('_', '-')}", CT.replace("W/ph", f"W/bad/{name}"), desc, mention=mention)

# --- segment (valid CTs take minutes; bad ones must fail in seconds)
SG = "segment W/ctv/const.nrrd --out O/s"
for name, desc, mention in (
    ("missing.nrrd", "CT file missing", "missing.nrrd"),
    ("empty.nrrd", "0-byte .nrrd", "empty.nrrd"),
    ("garbage.nrrd", "random bytes named .nrrd", "garbage.nrrd"),
    ("trunc.nrrd", "truncated gzip NRRD (first 2 MB of the fixture CT)", "trunc.nrrd"),
    ("two_d.nrrd", "a 2-D image", ("3d", "2d", "dimension")),
    ("const.nrrd", "all-constant 48³ volume", ("constant", "breast", "air", "empty")),
    ("air.nrrd", "all-air 48³ volume (-1000)", ("breast", "air", "empty")),
    ("nan.nrrd", "volume with NaN voxels", ("nan", "finite")),
    ("complex.mha", "complex voxels", "complex"),
    ("vector.mha", "RGB vector voxels", ("vector", "component", "channel", "scalar")),
    ("tiny.nrrd", "a 2x2x2 volume", ("small", "2", "size")),
    ("noise.nrrd", "48³ random noise (no breast in it)", ("breast", "found", "noise")),
    ("zero_spacing.nrrd", "voxel spacing 0 in the header", "spacing"),
    ("notct.txt", "text file named .txt", ("txt", "suffix", "format")),
):
    case(
        f"seg-{name.split('.')[0].replace('_', '-')}",
        SG.replace("const.nrrd", name),
        desc,
        mention=mention,
    )
case(
    "seg-labels-as-ct",
    SG.replace("W/ctv/const.nrrd", "W/ph/labels.nrrd"),
    "the label volume (0-5) given as a CT",
    mention=("label", "hu", "ct", "breast"),
)
case(
    "seg-emptydir",
    SG.replace("W/ctv/const.nrrd", "W/emptydir"),
    "an empty folder",
    mention=("emptydir", "dicom"),
)
case(
    "seg-fake-dicom-dir",
    SG.replace("W/ctv/const.nrrd", "W/ctv/fakedicom"),
    "folder of text files named .dcm",
    mention=("dicom", "fakedicom"),
)
SGR = "segment W/ct.nrrd --out O/s"
case(
    "seg-slice-axis-3",
    SGR + " --slice-axis 3",
    "--slice-axis 3 of a 3-D volume",
    mention=("slice", "axis"),
)
case("seg-slice-axis-neg", SGR + " --slice-axis -1", "--slice-axis -1", mention=("slice", "axis"))
case(
    "seg-truth-missing",
    SGR + " --truth W/nope",
    "--truth folder missing (check it first)",
    mention="nope",
)
case(
    "seg-truth-nolabels",
    SGR + " --truth W/ph_nolabels",
    "--truth without a label volume (check it first)",
    mention="label",
)
case(
    "seg-truth-file",
    SGR + " --truth W/afile.txt",
    "--truth is a file (check it first)",
    mention="afile",
)
case(
    "seg-out-file",
    SGR.replace("O/s", "O/afile.txt"),
    "--out is an existing file (check first)",
    mention=("afile", "not a directory", "exists", "file"),
    prep=AFILE,
)
case(
    "seg-out-readonly",
    SGR.replace("O/s", READ_ONLY_DIR),
    "--out in a read-only folder (check first)",
    mention=("/sys", "permission", "not permitted", "read-only"),
)
case(
    "seg-out-same",
    "segment O/ct.nrrd --out O/ct.nrrd",
    "--out is the input CT file",
    mention=("ct.nrrd", "same", "input", "exists"),
    prep=(("copy", "W/ctv/noise.nrrd", "O/ct.nrrd"),),
)

# --- validate
case("val-ok-ph", "validate W/ph", "the synthetic subject (legitimate)", expect="ok")
case("val-ok-cmp", "validate W/cmp", "the compressed phantom (legitimate)", expect="ok")
case("val-missing", "validate W/nope", "folder missing", mention="nope")
case("val-file", "validate W/afile.txt", "a file, not a folder", mention="afile")
case("val-emptydir", "validate W/emptydir", "an empty folder", mention=("phantom.json",))
case("val-no-arg", "validate", "no phantom argument", mention="phantom")
for name, desc, mention in (
    ("pj_list", "phantom.json is a list", "phantom.json"),
    ("pj_empty", "phantom.json is empty", "phantom.json"),
    ("pj_trunc", "phantom.json truncated", "phantom.json"),
    ("pj_surfaces_number", "'surfaces' is a number", "surfaces"),
    ("pj_surfaces_empty", "'surfaces' is []", "surfaces"),
    ("pj_surface_str", "a surface entry is a string", "surfaces"),
    ("pj_surface_noname", "a surface entry without 'name'", "name"),
    ("pj_missing_surface", "fgt100.ply listed but missing", "fgt100"),
    ("pj_wrong_format", "'format' is 'something-else'", "format"),
    ("pj_future_version", "format_version 99", ("format_version", "99")),
    ("pj_version_str", 'format_version "1"', "format_version"),
    ("pj_units_cm", "units 'cm'", ("units", "cm")),
    ("pj_dup_names", "two surfaces named 'breast'", ("breast", "duplicate")),
    ("pj_unknown_parent", "parent 'nonexistent'", "nonexistent"),
    ("pj_parent_cycle", "breast's parent is fgt100 (a cycle)", ("parent", "cycle", "breast")),
    ("pj_unknown_material", "material 'unobtainium'", "unobtainium"),
    ("pj_abs_path", "a surface file '/etc/hostname'", ("hostname", "/etc")),
    ("pj_provenance_list", "'provenance' is a list", "provenance"),
    ("lv_nospacing", "label entry without spacing_mm_zyx", "spacing"),
    ("lv_neg_spacing", "negative label spacing", "spacing"),
    ("lv_nan_spacing", "NaN label spacing", "spacing"),
    ("lv_spacing_2", "two spacing numbers for a 3-D volume", "spacing"),
    ("lv_missing_file", "labels.nrrd listed but missing", "labels.nrrd"),
    ("lv_corrupt", "labels.nrrd is random bytes", "labels.nrrd"),
    ("lv_2d", "a 2-D labels.nrrd", ("3d", "2d")),
    ("lv_float", "labels.nrrd of float32", ("float", "integer")),
    ("lv_bad_label", "a voxel with label 9 (not in the table)", ("9", "label")),
    ("lv_labels_str", "'labels' is a string", "labels"),
    ("ply_nan", "breast.ply with a NaN vertex", ("nan", "finite")),
    ("ply_oob", "breast.ply face index past the last vertex", ("index", "range", "vert")),
    ("ply_negidx", "breast.ply negative face index", ("index", "negative", "range", "[-1")),
    ("ply_open", "breast.ply open (faces removed)", ("closed", "boundary")),
    ("ply_inverted", "breast.ply inside out", ("orient", "outward", "inward", "volume")),
    ("ply_selfx", "breast.ply self-intersecting (a vertex pulled through)", "intersect"),
    ("ply_degenerate", "breast.ply with a zero-area face", ("degenerate", "area")),
    ("ply_empty", "breast.ply is 0 bytes", "breast.ply"),
    ("ply_trunc", "breast.ply truncated", "breast.ply"),
    ("ply_text", "breast.ply is text", "breast.ply"),
    ("ply_pointcloud", "breast.ply has no faces", ("face", "triangle")),
    ("child_outside", "fgt100 scaled x3: sticks out of its parent", ("inside", "parent")),
    ("cs_model", "compression.model 'rubber'", ("model", "rubber")),
    ("cs_neg_thickness", "compression.thickness_mm -50", "thickness"),
):
    case(f"val-{name.replace('_', '-')}", f"validate W/bad/{name}", desc, mention=mention)


# --------------------------------------------------------------------------------------------
# fixtures


def _ply_bytes(vertices, faces) -> bytes:
    import numpy as np

    v = np.ascontiguousarray(vertices, dtype="<f8")
    f = np.asarray(faces, dtype="<i4")
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    return head + v.tobytes() + rec.tobytes()


def _read_ply(path):
    import numpy as np
    import trimesh

    m = trimesh.load(path, process=False, force="mesh")
    return np.array(m.vertices, dtype=float), np.array(m.faces, dtype=np.int64)


def _toml_dumps(top: dict, geometry: dict | None) -> str:
    def val(x):
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, int):
            return str(x)
        if isinstance(x, float):
            return "nan" if x != x else ("inf" if x == float("inf") else repr(x))
        return json.dumps(str(x))

    lines = [f"{k} = {val(v)}" for k, v in top.items()]
    if geometry is not None:
        lines += ["", "[geometry]"] + [f"{k} = {val(v)}" for k, v in geometry.items()]
    return "\n".join(lines) + "\n"


def _preset_system() -> tuple[dict, dict]:
    """The Siemens preset as (top-level, geometry) TOML tables."""
    try:
        sys.path.insert(0, str(ROOT))
        from phantomgen.xray.systems import PRESETS

        d = PRESETS["siemens-mammomat-inspiration"].to_dict()
        geo = d.pop("geometry")
        geo.pop("name", None)
        return d, geo
    except Exception:  # the library is being edited: the preset's values as of writing
        top = {
            "name": "siemens-mammomat-inspiration",
            "manufacturer": "Siemens Healthineers",
            "model": "MAMMOMAT Inspiration",
            "dm_pixel_mm": 0.085,
            "dm_spectrum": "W/Rh",
            "dbt_spectrum": "W/Rh",
            "dm_kvp": 28.0,
            "dbt_kvp": 28.0,
            "dm_grid": True,
            "focal_spot_mm": 0.3,
        }
        geo = {
            "source_to_detector_mm": 650.0,
            "source_to_pivot_mm": 600.0,
            "pixel_mm": 0.085,
            "arc_deg": 50.0,
            "n_views": 25,
            "detector_rotates": False,
            "breast_support_gap_mm": 20.0,
        }
        return top, geo


def _power_law(n: int, beta: float, seed: int):
    import numpy as np

    rng = np.random.default_rng(seed)
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n), indexing="ij"))
    f[0, 0] = 1.0
    amp = f ** (-beta / 2)
    amp[0, 0] = 0.0
    img = np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * amp).real
    return (img - img.mean()) / img.std()


def _cli(python: str, args: list[str], log) -> None:
    cmd = [python, str(CLI), *map(str, args)]
    log("  $ phantomgen " + " ".join(map(str, args)))
    t = time.time()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(
            f"fixture command failed (exit {p.returncode}): {' '.join(map(str, args))}\n"
            + p.stderr[-3000:]
        )
    log(f"    {time.time() - t:.1f} s")


def build_fixtures(work: Path, python: str, log) -> None:
    import numpy as np

    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    log(f"building fixtures in {work}")
    _cli(
        python,
        ["synth", "--seed", "1", "--volume", "200", "--voxel", "1", "--out", work / "ph"],
        log,
    )
    _cli(
        python,
        ["compress", work / "ph", "--model", "simple", "--thickness", "50", "--out", work / "cmp"],
        log,
    )
    _cli(python, ["ct", work / "ph", "--out", work / "ct.nrrd"], log)
    _cli(python, ["image", work / "cmp", "--out", work / "img", "--no-noise"], log)

    (work / "afile.txt").write_text("not a folder\n")
    (work / "emptydir").mkdir()
    ph, cmp = work / "ph", work / "cmp"
    base_doc = json.loads((ph / "phantom.json").read_text())

    # a subject without a label volume
    nolab = work / "ph_nolabels"
    shutil.copytree(ph, nolab)
    (nolab / "labels.nrrd").unlink()
    d = json.loads((nolab / "phantom.json").read_text())
    d["label_volume"] = None
    (nolab / "phantom.json").write_text(json.dumps(d, indent=2))

    # broken phantom folders: hard links to the fixture's files, the changed ones new files
    bad = work / "bad"
    bad.mkdir()

    def variant(name, src=ph, doc=None, files=None):
        d = bad / name
        d.mkdir()
        for f in src.iterdir():
            if f.name != "phantom.json":
                try:  # a hard link: a symlink points outside the folder, which is refused
                    os.link(f, d / f.name)
                except OSError:
                    shutil.copy(f, d / f.name)
        text = (
            doc
            if isinstance(doc, str)
            else json.dumps(
                doc if doc is not None else json.loads((src / "phantom.json").read_text()), indent=2
            )
        )
        (d / "phantom.json").write_text(text)
        for fname, content in (files or {}).items():
            (d / fname).unlink(missing_ok=True)
            if content is not None:
                (d / fname).write_bytes(content)

    def edited(fn, src_doc=base_doc):
        doc = json.loads(json.dumps(src_doc))
        fn(doc)
        return doc

    raw = (ph / "phantom.json").read_text()
    variant("pj_list", doc=json.dumps([base_doc["surfaces"]]))
    variant("pj_empty", doc="")
    variant("pj_trunc", doc=raw[: len(raw) // 2])
    variant("pj_surfaces_number", doc=edited(lambda d: d.update(surfaces=5)))
    variant("pj_surfaces_empty", doc=edited(lambda d: d.update(surfaces=[])))
    variant("pj_surface_str", doc=edited(lambda d: d["surfaces"].__setitem__(1, "interior.ply")))
    variant("pj_surface_noname", doc=edited(lambda d: d["surfaces"][2].pop("name")))
    variant("pj_missing_surface", files={"fgt100.ply": None})
    variant("pj_wrong_format", doc=edited(lambda d: d.update(format="something-else")))
    variant("pj_future_version", doc=edited(lambda d: d.update(format_version=99)))
    variant("pj_version_str", doc=edited(lambda d: d.update(format_version="1")))
    variant("pj_units_cm", doc=edited(lambda d: d.update(units="cm")))
    variant("pj_dup_names", doc=edited(lambda d: d["surfaces"][1].update(name="breast")))
    variant(
        "pj_unknown_parent", doc=edited(lambda d: d["surfaces"][2].update(parent="nonexistent"))
    )
    variant("pj_parent_cycle", doc=edited(lambda d: d["surfaces"][0].update(parent="fgt100")))
    variant(
        "pj_unknown_material", doc=edited(lambda d: d["surfaces"][2].update(material="unobtainium"))
    )
    variant("pj_abs_path", doc=edited(lambda d: d["surfaces"][4].update(file="/etc/hostname")))
    variant("pj_provenance_list", doc=edited(lambda d: d.update(provenance=[1, 2])))

    lv = "label_volume"
    variant("lv_nospacing", doc=edited(lambda d: d[lv].pop("spacing_mm_zyx")))
    variant("lv_neg_spacing", doc=edited(lambda d: d[lv].update(spacing_mm_zyx=[-1, 1, 1])))
    variant(
        "lv_nan_spacing", doc=edited(lambda d: d[lv].update(spacing_mm_zyx=[float("nan"), 1, 1]))
    )
    variant("lv_spacing_2", doc=edited(lambda d: d[lv].update(spacing_mm_zyx=[1, 1])))
    variant("lv_labels_str", doc=edited(lambda d: d[lv].update(labels="air,skin,adipose")))
    variant("lv_missing_file", files={"labels.nrrd": None})
    rng = np.random.default_rng(0)
    variant("lv_corrupt", files={"labels.nrrd": rng.integers(0, 256, 4096, np.uint8).tobytes()})
    import nrrd

    data, header = nrrd.read(str(ph / "labels.nrrd"))
    tmp = work / "tmp.nrrd"
    nrrd.write(
        str(tmp),
        data.astype(np.float32),
        {k: v for k, v in header.items() if k not in ("type", "encoding")},
    )
    variant("lv_float", files={"labels.nrrd": tmp.read_bytes()})
    bad_label = data.copy()
    bad_label.flat[bad_label.size // 2] = 9
    nrrd.write(str(tmp), bad_label, {k: v for k, v in header.items() if k != "type"})
    variant("lv_bad_label", files={"labels.nrrd": tmp.read_bytes()})
    nrrd.write(str(tmp), data[:, :, data.shape[2] // 2].copy())
    variant("lv_2d", files={"labels.nrrd": tmp.read_bytes()})
    tmp.unlink()

    v, f = _read_ply(ph / "breast.ply")
    good = (ph / "breast.ply").read_bytes()

    def ply(vv=v, ff=f):
        return _ply_bytes(vv, ff)

    vn = v.copy()
    vn[0] = np.nan
    variant("ply_nan", files={"breast.ply": ply(vn)})
    fo = f.copy()
    fo[0, 0] = len(v) + 100
    variant("ply_oob", files={"breast.ply": ply(ff=fo)})
    fneg = f.copy()
    fneg[0, 0] = -1
    variant("ply_negidx", files={"breast.ply": ply(ff=fneg)})
    variant("ply_open", files={"breast.ply": ply(ff=f[10:])})
    variant("ply_inverted", files={"breast.ply": ply(ff=f[:, ::-1])})
    vs = v.copy()
    centre = v.mean(axis=0)
    k = int(np.argmax(v[:, 0]))  # the nipple tip, pulled back through the breast
    vs[k] = centre + (centre - v[k]) * 1.5  # out through the chest wall
    variant("ply_selfx", files={"breast.ply": ply(vs)})
    fd = f.copy()
    fd[0, 1] = fd[0, 0]
    variant("ply_degenerate", files={"breast.ply": ply(ff=fd)})
    variant("ply_empty", files={"breast.ply": b""})
    variant("ply_trunc", files={"breast.ply": good[: len(good) // 2]})
    variant("ply_text", files={"breast.ply": b"this is not a mesh\n"})
    variant("ply_pointcloud", files={"breast.ply": ply(ff=np.zeros((0, 3), int))})
    v100, f100 = _read_ply(ph / "fgt100.ply")
    c100 = v100.mean(axis=0)
    variant("child_outside", files={"fgt100.ply": ply(c100 + (v100 - c100) * 3.0, f100)})

    # compressed-state variants of the compressed fixture
    cdoc = json.loads((cmp / "phantom.json").read_text())

    def cstate(fn):
        doc = json.loads(json.dumps(cdoc))
        if isinstance(doc.get("compression"), dict):
            fn(doc["compression"])
        return doc

    variant("cs_model", src=cmp, doc=cstate(lambda c: c.update(model="rubber")))
    variant("cs_neg_thickness", src=cmp, doc=cstate(lambda c: c.update(thickness_mm=-50.0)))
    variant("cs_axis", src=cmp, doc=cstate(lambda c: c.update(axis=[0.0, 0.0, 2.0])))
    variant("cs_unknown_key", src=cmp, doc=cstate(lambda c: c.update(paddle_colour="blue")))
    variant("cs_view", src=cmp, doc=cstate(lambda c: c.update(view="XX")))
    cs = json.loads(json.dumps(cdoc))
    cs["compression"] = "CC 50 mm"
    variant("cs_string", src=cmp, doc=cs)

    # meshes for project
    import trimesh

    mesh = work / "mesh"
    mesh.mkdir()
    sph = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    sph.apply_translation([0, 0, 300])
    sv, sf = np.array(sph.vertices), np.array(sph.faces)
    (mesh / "sphere.ply").write_bytes(_ply_bytes(sv, sf))
    sph.export(mesh / "sphere.stl")
    sph.export(mesh / "sphere.obj")
    good = (mesh / "sphere.ply").read_bytes()
    (mesh / "empty.ply").write_bytes(b"")
    (mesh / "trunc.ply").write_bytes(good[: len(good) // 2])
    (mesh / "text.ply").write_text("this is not a mesh\n")
    a = sv.copy()
    a[0] = np.nan
    (mesh / "nan.ply").write_bytes(_ply_bytes(a, sf))
    b = sf.copy()
    b[0, 0] = len(sv) + 100
    (mesh / "oob.ply").write_bytes(_ply_bytes(sv, b))
    b = sf.copy()
    b[0, 0] = -1
    (mesh / "negidx.ply").write_bytes(_ply_bytes(sv, b))
    (mesh / "open.ply").write_bytes(_ply_bytes(sv, sf[2:]))
    (mesh / "inverted.ply").write_bytes(_ply_bytes(sv, sf[:, ::-1]))
    a = sv.copy()
    c = np.array([0, 0, 300.0])
    a[0] = c + (c - sv[0]) * 1.5  # a vertex pulled through, out of the far side
    (mesh / "selfx.ply").write_bytes(_ply_bytes(a, sf))
    (mesh / "overlap.ply").write_bytes(
        _ply_bytes(np.vstack([sv, sv + [10.0, 0, 0]]), np.vstack([sf, sf + len(sv)]))
    )
    b = sf.copy()
    b[0, 1] = b[0, 0]
    (mesh / "degenerate.ply").write_bytes(_ply_bytes(sv, b))
    (mesh / "pointcloud.ply").write_bytes(_ply_bytes(sv, np.zeros((0, 3), int)))
    (mesh / "huge.ply").write_bytes(_ply_bytes(sv * 1e200, sf))
    (mesh / "unknown.xyz").write_text("\n".join(" ".join(map(str, p)) for p in sv[:50]) + "\n")

    # views
    view = work / "view"
    view.mkdir()
    ok = {
        "source_mm": [0.0, 0.0, 650.0],
        "detector_origin_mm": [-40.0, -40.0, 0.0],
        "u_axis": [1.0, 0.0, 0.0],
        "v_axis": [0.0, 1.0, 0.0],
        "pixel_mm": [1.0, 1.0],
        "shape": [81, 81],
    }

    def vw(name, **kw):
        d = {**ok, **kw}
        for key in [k for k, x in kw.items() if x is _DROP]:
            d.pop(key)
        (view / name).write_text(json.dumps(d))

    vw("ok.json")
    vw("miss.json", detector_origin_mm=[1000.0, 1000.0, 0.0])
    vw("huge.json", shape=[200000, 200000], pixel_mm=[0.1, 0.1])
    vw("tiny_pixel.json", pixel_mm=[0.0001, 0.0001])
    vw("tiny_pixel_wide.json", pixel_mm=[0.0001, 0.0001], shape=[800000, 800000])
    vw("nokey.json", shape=_DROP)
    vw("extrakey.json", pixel_size=[1.0, 1.0])
    (view / "list.json").write_text(json.dumps(list(ok.values())))
    (view / "empty.json").write_text("")
    (view / "trunc.json").write_text(json.dumps(ok)[:40])
    vw("nan_source.json", source_mm=[0.0, float("nan"), 650.0])
    vw("zero_pixel.json", pixel_mm=[0.0, 1.0])
    vw("neg_pixel.json", pixel_mm=[-1.0, 1.0])
    vw("shape_float.json", shape=[81.5, 81])
    vw("shape_zero.json", shape=[0, 81])
    vw("shape_3d.json", shape=[81, 81, 3])
    vw("shape_str.json", shape=["81", "81"])
    vw("axes_parallel.json", v_axis=[1.0, 0.0, 0.0])
    vw("axes_zero.json", u_axis=[0.0, 0.0, 0.0])
    vw("axes_long.json", u_axis=[2.0, 0.0, 0.0])
    vw("in_plane.json", source_mm=[0.0, 0.0, 0.0])
    vw("strings.json", source_mm="abc")

    # system TOMLs (the Siemens preset, then one thing broken each)
    sysd = work / "sys"
    sysd.mkdir()
    top, geo = _preset_system()

    def st(name, top_kw=None, geo_kw=None, drop_top=(), no_geometry=False, text=None):
        if text is not None:
            (sysd / f"{name}.toml").write_text(text)
            return
        t = {k: x for k, x in {**top, **(top_kw or {})}.items() if k not in drop_top}
        g = None if no_geometry else {**geo, **(geo_kw or {})}
        (sysd / f"{name}.toml").write_text(_toml_dumps(t, g))

    st("ok")
    st("syntax", text=_toml_dumps(top, geo).replace("dm_kvp = ", "dm_kvp = = "))
    st("empty", text="")
    st("spectrum", top_kw={"dm_spectrum": "W/Xx"})
    st("nviews_float", geo_kw={"n_views": 2.5})
    st("nviews_str", geo_kw={"n_views": "25"})
    st("nviews_zero", geo_kw={"n_views": 0})
    st("nviews_huge", geo_kw={"n_views": 100000})
    st("nokey", drop_top=("dm_pixel_mm",))
    st("nogeometry", no_geometry=True)
    st("unknownkey", top_kw={"pixel_size_mm": 0.085})
    st("neg_pixel", geo_kw={"pixel_mm": -0.085})
    st("pixel_um", top_kw={"dm_pixel_mm": 85.0})
    st("kvp_zero", top_kw={"dm_kvp": 0.0})
    st("kvp_huge", top_kw={"dm_kvp": 500.0})
    st("kvp_nan", top_kw={"dm_kvp": float("nan")})
    st("arc_huge", geo_kw={"arc_deg": 400.0})
    st("pivot_gt_sid", geo_kw={"source_to_pivot_mm": 900.0})
    st("grid_str", top_kw={"dm_grid": "yes"})
    st("focal_neg", top_kw={"focal_spot_mm": -0.3})
    st("gap_neg", geo_kw={"breast_support_gap_mm": -100.0})
    st("sid_tiny", geo_kw={"source_to_detector_mm": 65.0, "source_to_pivot_mm": 60.0})
    st("name_num", top_kw={"name": 5})

    # mechanics TOMLs
    mat = work / "mat"
    mat.mkdir()
    (mat / "syntax.toml").write_text("[tissues.adipose\nE_kpa = 4.46\n")
    (mat / "nu_half.toml").write_text(
        '[tissues.adipose]\nE_kpa = 4.46\nnu = 0.5\ndensity_kg_m3 = 950.0\nsource = "probe"\n'
    )
    (mat / "neg_e.toml").write_text(
        '[tissues.adipose]\nE_kpa = -4.46\nnu = 0.499\ndensity_kg_m3 = 950.0\nsource = "probe"\n'
    )
    (mat / "bad_law.toml").write_text('[law]\nform = "magic"\n')

    # template libraries
    lib = work / "lib"
    shipped = ROOT / "templates" / "data" / "library"
    ldoc = json.loads((shipped / "library.json").read_text())
    for name in ("badjson", "listjson", "noref", "notemplates", "missingdir"):
        (lib / name).mkdir(parents=True)
    (lib / "badjson" / "library.json").write_text("{oops")
    (lib / "listjson" / "library.json").write_text(json.dumps([ldoc]))
    (lib / "noref" / "library.json").write_text(json.dumps(ldoc))
    for name, templates in (("notemplates", []), ("missingdir", ["T99"])):
        (lib / name / "library.json").write_text(json.dumps({**ldoc, "templates": templates}))
        shutil.copy(shipped / ldoc.get("reference", "reference.ply"), lib / name)

    # images for analyze
    an = work / "an"
    an.mkdir()
    import pydicom

    dm = pydicom.dcmread(work / "img" / "dm_for_processing.dcm").pixel_array.astype(np.float64)
    np.save(an / "ok.npy", dm)  # the DM image of the compressed fixture, 0.085 mm pitch
    tex = _power_law(512, 3.0, 1)
    np.save(an / "const.npy", np.ones((512, 512)))
    np.save(an / "tiny.npy", tex[:4, :4])
    t = dm.copy()
    t[t.shape[0] // 2, t.shape[1] // 2] = np.nan
    np.save(an / "nan.npy", t)
    np.save(an / "allnan.npy", np.full((512, 512), np.nan))
    t = dm.copy()
    t[t.shape[0] // 2, t.shape[1] // 2] = np.inf
    np.save(an / "inf.npy", t)
    np.save(an / "oned.npy", tex[0])
    np.save(an / "threed.npy", np.stack([tex[:256, :256]] * 3))
    np.save(an / "empty.npy", np.zeros((0, 0)))
    np.save(an / "complex.npy", tex + 1j * tex)
    np.save(an / "bool.npy", tex > 0)
    np.save(an / "str.npy", np.full((64, 64), "x"))
    np.save(an / "object.npy", np.array([[1, "a"], [None, 2.0]], dtype=object))
    (an / "garbage.npy").write_bytes(rng.integers(0, 256, 4096, np.uint8).tobytes())
    good = (an / "ok.npy").read_bytes()
    (an / "trunc.npy").write_bytes(good[: len(good) // 3])
    (an / "empty_file.npy").write_bytes(b"")
    from PIL import Image

    Image.fromarray(np.full((512, 512), 128, np.uint8)).save(an / "const.png")
    Image.fromarray((rng.random((8, 8)) * 255).astype(np.uint8)).save(an / "tiny.png")
    u8 = np.clip(tex * 40 + 128, 0, 255).astype(np.uint8)
    Image.fromarray(u8).save(an / "texture.jpg")
    (an / "fake.dcm").write_text("not DICOM\n")
    (an / "image.txt").write_text("1 2 3\n4 5 6\n")

    # CT volumes for segment
    ctv = work / "ctv"
    ctv.mkdir()
    hdr = {
        "space": "left-posterior-superior",
        "space directions": np.eye(3),
        "space origin": np.zeros(3),
    }

    def wn(name, arr, header=hdr):
        nrrd.write(str(ctv / name), arr, header)

    (ctv / "empty.nrrd").write_bytes(b"")
    (ctv / "garbage.nrrd").write_bytes(rng.integers(0, 256, 8192, np.uint8).tobytes())
    with open(work / "ct.nrrd", "rb") as fh:
        (ctv / "trunc.nrrd").write_bytes(fh.read(2_000_000))
    nrrd.write(str(ctv / "two_d.nrrd"), np.zeros((64, 64), np.float32))
    wn("const.nrrd", np.zeros((48, 48, 48), np.float32))
    wn("air.nrrd", np.full((48, 48, 48), -1000.0, np.float32))
    vol = np.zeros((48, 48, 48), np.float32)
    vol[10:20, 10:20, 10:20] = np.nan
    wn("nan.nrrd", vol)
    wn("tiny.nrrd", rng.normal(0, 300, (2, 2, 2)).astype(np.float32))
    wn("noise.nrrd", rng.normal(0, 300, (48, 48, 48)).astype(np.float32))
    raw_hdr = (
        "NRRD0004\ntype: float\ndimension: 3\nspace: left-posterior-superior\n"
        "sizes: 16 16 16\nspace directions: (0,0,0) (0,0,0) (0,0,0)\n"
        "kinds: domain domain domain\nendian: little\nencoding: raw\n"
        "space origin: (0,0,0)\n\n"
    )
    (ctv / "zero_spacing.nrrd").write_bytes(raw_hdr.encode() + np.zeros(16**3, "<f4").tobytes())
    (ctv / "notct.txt").write_text("not a CT\n")
    import SimpleITK as sitk

    sitk.WriteImage(
        sitk.GetImageFromArray(np.zeros((16, 16, 16), np.complex64)), str(ctv / "complex.mha")
    )
    sitk.WriteImage(
        sitk.GetImageFromArray(np.zeros((16, 16, 16, 3), np.uint8), isVector=True),
        str(ctv / "vector.mha"),
    )
    (ctv / "fakedicom").mkdir()
    for i in range(3):
        (ctv / "fakedicom" / f"slice{i}.dcm").write_text("not DICOM\n")

    (work / FIXTURE_STAMP).write_text(
        json.dumps({"layout": FIXTURE_LAYOUT, "built": _dt.datetime.now().isoformat()})
    )
    log("fixtures ready")


_DROP = object()


def fixtures_ready(work: Path) -> bool:
    try:
        return json.loads((work / FIXTURE_STAMP).read_text())["layout"] == FIXTURE_LAYOUT
    except (OSError, ValueError, KeyError):
        return False


# --------------------------------------------------------------------------------------------
# running and classifying

_PROGRESS = re.compile(r"\d+%\|")
_ERROR_LINE = re.compile(r"phantomgen [\w-]+: error:")


def _clean_lines(text: str) -> list[str]:
    """Non-empty stderr lines, tqdm progress bars dropped (an error line that a bar left
    unterminated, ``denoise: 0%|...| phantomgen segment: error: ...``, keeps its message)."""
    out = []
    for line in re.split(r"[\r\n]+", text):
        s = line.strip()
        if s and _PROGRESS.search(s):
            m = _ERROR_LINE.search(s)
            s = s[m.start() :] if m else ""
        if s:
            out.append(s)
    return out


def _expand(arg: str, work: Path, odir: Path) -> str:
    if arg.startswith("W/"):
        return str(work / arg[2:])
    if arg.startswith("O/"):
        return str(odir / arg[2:])
    return arg


def _stable(text: str, work: Path, odir: Path) -> str:
    for p, rep in ((odir, "O"), (work, "W"), (ROOT, ".")):
        for s in {str(p), str(p.resolve())}:
            text = text.replace(s + "/", rep + "/").replace(s, rep)
    return text


def _limit_memory():
    try:
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP_BYTES, MEMORY_CAP_BYTES))
    except (ImportError, ValueError, OSError):
        pass


def run_case(c: Case, work: Path, python: str, keep: bool) -> dict:
    odir = work / "o" / c.id
    if odir.exists():
        shutil.rmtree(odir)
    odir.mkdir(parents=True)
    for step in c.prep:
        kind, *rest = step
        if kind == "file":
            Path(_expand(rest[0], work, odir)).write_text(rest[1])
        elif kind == "copy":
            src, dst = Path(_expand(rest[0], work, odir)), Path(_expand(rest[1], work, odir))
            if src.is_dir():
                shutil.copytree(src, dst, symlinks=False)
            else:
                shutil.copy(src, dst)
    cmd = [python, str(CLI), *(_expand(a, work, odir) for a in c.args)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    t0 = time.time()
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
        errors="replace",
        env=env,
        start_new_session=True,
        preexec_fn=_limit_memory,
    )
    timed_out = False
    try:
        out, err = proc.communicate(timeout=c.timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        try:
            os.killpg(proc.pid, 9)
        except ProcessLookupError:
            pass
        out, err = proc.communicate()
    wall = time.time() - t0
    rc = proc.returncode
    out, err = _stable(out, work, odir), _stable(err, work, odir)
    cls, reason, message = classify(c, rc, out, err, timed_out)
    lines = _clean_lines(err)
    if not keep:
        shutil.rmtree(odir, ignore_errors=True)
    return {
        "id": c.id,
        "command": c.command,
        "input": c.desc,
        "expect": c.expect,
        "exit_code": None if timed_out else rc,
        "stderr_first_line": lines[0] if lines else "",
        "message": message,
        "class": cls,
        "reason": reason,
        "time_s": round(wall, 2),
        "timeout_s": c.timeout,
        "run_at": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
    }


def classify(c: Case, rc: int, out: str, err: str, timed_out: bool) -> tuple[str, str, str]:
    """(class, reason, message shown in the table)."""
    lines = _clean_lines(err)
    out_lines = _clean_lines(out)
    if timed_out:
        tail = lines[-1] if lines else (out_lines[-1] if out_lines else "")
        return "unbounded", f"still running after {c.timeout:.0f} s; killed", tail
    if "Traceback (most recent call last)" in err:
        last = lines[-1] if lines else ""
        if "MemoryError" in last:
            return "unbounded", "MemoryError under the 8 GiB address-space cap", last
        return "traceback", "traceback on stderr", last
    if c.expect == "ok":
        if rc == 0:
            return "ok", "", out_lines[0] if out_lines else ""
        msg = next((x for x in lines if ": error:" in x), lines[-1] if lines else "")
        return "unexpected-failure", f"exit {rc} on a legitimate input", msg
    if rc == 0:
        return "silent", "exit 0 on a bad input", "(exit 0) " + (out_lines[0] if out_lines else "")
    if rc is None or rc < 0:
        return "wrong-exit", f"killed by signal {-rc if rc else '?'}", lines[-1] if lines else ""
    errs = [i for i, x in enumerate(lines) if x.startswith("phantomgen") and ": error:" in x]
    if rc != 2:
        msg = lines[errs[0]] if errs else (lines[-1] if lines else "")
        return "wrong-exit", f"exit {rc}, the contract is 2", msg
    if not errs:
        return "vague", "exit 2 without a 'phantomgen CMD: error:' line", lines[-1] if lines else ""
    i = errs[0]
    line = lines[i]
    text = line.split(": error:", 1)[1].strip()
    usage = any(x.startswith("usage:") for x in lines[:i])
    if len(errs) > 1 or lines[i + 1 :]:
        return "vague", f"the message spans {len(lines) - i} lines", line
    if lines[:i] and not usage:
        return "vague", f"{i} other stderr line(s) before the message: {lines[0][:80]}", line
    if len(text) < 25:
        return "vague", "message shorter than 25 characters", line
    if c.mention and not any(m.lower() in text.lower() for m in c.mention):
        return "vague", "does not name any of " + ", ".join(repr(m) for m in c.mention), line
    return "ok", "", line


# --------------------------------------------------------------------------------------------
# reports


def _version(python: str) -> str:
    try:
        p = subprocess.run(
            [python, str(CLI), "--version"], cwd=ROOT, capture_output=True, text=True, timeout=60
        )
        return (p.stdout.strip() or p.stderr.strip()).replace("phantomgen ", "") or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _summary(results: list[dict]) -> dict:
    counts = {k: 0 for k in CLASSES}
    for r in results:
        counts[r["class"]] = counts.get(r["class"], 0) + 1
    return {"total": len(results), **counts}


def _md_cell(s: str, limit: int = 140) -> str:
    s = " ".join(str(s).split())
    if len(s) > limit:
        s = s[: limit - 1] + "…"
    return s.replace("|", "\\|")


def write_reports(results: list[dict], version: str, date: str) -> None:
    summary = _summary(results)
    doc = {
        "what": "hostile-user probe of the phantomgen command (tools/probe_bad_inputs.py)",
        "phantomgen_version": version,
        "date": date,
        "python": sys.version.split()[0],
        "placeholders": {
            "W/": "work folder with the shared fixtures",
            "O/": "the case's own scratch folder",
        },
        "memory_cap_bytes": MEMORY_CAP_BYTES,
        "summary": summary,
        "cases": results,
    }
    RESULTS_JSON.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_JSON.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")

    counts = ", ".join(f"{k} {summary[k]}" for k in CLASSES if summary.get(k))
    lines = [
        "# Bad inputs: a hostile-user probe of every command",
        "",
        "`tools/probe_bad_inputs.py` builds small valid fixtures (a 200 mL synthetic subject at",
        "1 mm, its simple compression to 50 mm, its simulated CT and DM image, icosphere meshes,",
        "VIEW.json and system TOML files) and then feeds every command bad inputs: negative, zero,",
        "NaN, infinite, huge and tiny numbers, wrong units and types; missing, empty, truncated,",
        "corrupt and wrong-format files (phantom folders, meshes, views, system and mechanics",
        "TOMLs, template libraries, images, CT volumes); unwritable or clashing outputs.  A few",
        "legitimate but unusual inputs check that the guards do not refuse good work.",
        "",
        "The contract: a named problem prints **one** line `phantomgen CMD: error: ...` naming the",
        "bad value, option or file and exits 2 (argparse usage errors also exit 2).  Each case is",
        "classified `ok` (as expected), `traceback` (a bug), `silent` (a bad input exited 0),",
        "`vague` (exit 2, but the message is missing, several lines, shorter than 25 characters,",
        "or names none of the expected words), `wrong-exit` (another exit code), `unbounded`",
        "(still running at its timeout, 60 s unless stated, or a MemoryError under the probe's",
        "8 GiB address-space cap) or `unexpected-failure` (a legitimate input failed).",
        "",
        "Rerun it (two cases at a time; fixtures are reused from the work folder):",
        "",
        "```bash",
        "python tools/probe_bad_inputs.py              # all cases",
        "python tools/probe_bad_inputs.py --only ID,ID  # some (the record keeps the others)",
        "```",
        "",
        f"Record updated: phantomgen {version}, {date} (each case's own time is its `run_at`",
        "in `benchmarks/results/bad_inputs.json`; the full run takes about 17 minutes on 2 cores).",
        "`W/` is the work folder with the fixtures, `O/` the case's own scratch folder;",
        f"`{READ_ONLY_DIR}` serves as the read-only folder (a chmod does not stop root).",
        "",
        f"**{summary['total']} cases: {counts}.**",
        "",
        "| # | id | command | input | exit | message (first line) | class |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, r in enumerate(results, 1):
        exit_code = "timeout" if r["exit_code"] is None else str(r["exit_code"])
        cls = r["class"] if r["class"] == "ok" else f"**{r['class']}**"
        lines.append(
            f"| {n} | `{r['id']}` | `{_md_cell(r['command'], 200)}` | {_md_cell(r['input'])} "
            f"| {exit_code} | {_md_cell(r['message'])} | {cls} |"
        )
    DOC_MD.parent.mkdir(parents=True, exist_ok=True)
    DOC_MD.write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None, help="comma-separated case ids to (re)run")
    ap.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    ap.add_argument("--work", type=Path, default=DEFAULT_WORK, help="fixture/work folder")
    ap.add_argument("--rebuild", action="store_true", help="rebuild the fixtures")
    ap.add_argument("--python", default=sys.executable, help="interpreter that runs cli.py")
    ap.add_argument("--keep", action="store_true", help="keep each case's O/ folder")
    ap.add_argument("--list", action="store_true", help="print the case ids and exit")
    ap.add_argument("--no-write", action="store_true", help="do not write the JSON and the doc")
    args = ap.parse_args(argv)

    if args.list:
        for c in CASES:
            print(f"{c.id:32s} {c.expect:5s} {c.command}")
        return 0
    cases = CASES
    if args.only:
        wanted = [s.strip() for s in args.only.split(",") if s.strip()]
        unknown = [w for w in wanted if not any(c.id == w for c in CASES)]
        if unknown:
            print(f"unknown case id(s): {', '.join(unknown)} (see --list)", file=sys.stderr)
            return 2
        cases = [c for c in CASES if c.id in wanted]
    if args.jobs < 1:
        print("--jobs must be >= 1", file=sys.stderr)
        return 2

    work = args.work.resolve()
    if args.rebuild or not fixtures_ready(work):
        build_fixtures(work, args.python, lambda s: print(s, flush=True))

    version = _version(args.python)
    date = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
    lock = threading.Lock()
    done = [0]

    def one(c: Case) -> dict:
        r = run_case(c, work, args.python, args.keep)
        with lock:
            done[0] += 1
            note = "" if r["class"] == "ok" else f"  <- {r['reason']}: {r['message'][:100]}"
            print(
                f"[{done[0]:3d}/{len(cases)}] {c.id:28s} exit {str(r['exit_code']):7s} "
                f"{r['time_s']:6.1f} s  {r['class']}{note}",
                flush=True,
            )
        return r

    t0 = time.time()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(one, cases))
    print(f"{len(cases)} cases in {time.time() - t0:.0f} s")

    if not args.no_write:
        merged = {r["id"]: r for r in results}
        if args.only and RESULTS_JSON.is_file():
            try:
                old = {r["id"]: r for r in json.loads(RESULTS_JSON.read_text())["cases"]}
            except (OSError, ValueError, KeyError):
                old = {}
            merged = {**old, **merged}
        ordered = [merged[c.id] for c in CASES if c.id in merged]
        write_reports(ordered, version, date)
        print(f"wrote {RESULTS_JSON.relative_to(ROOT)} and {DOC_MD.relative_to(ROOT)}")
    summary = _summary(results)
    print("summary: " + ", ".join(f"{k} {summary[k]}" for k in CLASSES if summary.get(k)))
    return 0 if all(r["class"] == "ok" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
