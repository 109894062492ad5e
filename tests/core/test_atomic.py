"""Atomic outputs: folders that are old or new, never a mix; one writer per output."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import trimesh

from phantomgen.core.atomic import (
    OutputError,
    atomic_folder,
    check_output_file,
    check_output_folder,
    output_lock,
)
from phantomgen.core.folder import phantom_files, read_phantom, write_phantom
from phantomgen.core.phantom import Surface, SurfacePhantom


def _sphere_phantom(radius: float, tag: str) -> SurfacePhantom:
    outer = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    inner = trimesh.creation.icosphere(subdivisions=2, radius=radius / 2)
    return SurfacePhantom(
        (
            Surface("skin", outer.vertices, outer.faces, "skin"),
            Surface("fgt", inner.vertices, inner.faces, "glandular", "skin"),
        ),
        None,
        {"tag": tag},
    )


def test_write_phantom_replaces_the_whole_folder(tmp_path):
    out = tmp_path / "ph"
    write_phantom(_sphere_phantom(30.0, "old"), out, extra={"old_only.json": {"a": 1}})
    write_phantom(_sphere_phantom(20.0, "new"), out)
    assert not (out / "old_only.json").exists()  # no stale file of the old folder
    assert read_phantom(out).provenance == {"tag": "new"}
    assert [p.name for p in tmp_path.iterdir()] == ["ph"]  # no temporary sibling left


def test_failed_write_leaves_the_old_folder(tmp_path):
    out = tmp_path / "ph"
    write_phantom(_sphere_phantom(30.0, "old"), out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_folder(out) as tmp:
            (tmp / "phantom.json").write_text("{}")
            raise RuntimeError("disk on fire")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["ph"]


def test_phantom_files_are_deterministic_and_json_last():
    a = phantom_files(_sphere_phantom(30.0, "x"))
    b = phantom_files(_sphere_phantom(30.0, "x"))
    assert a == b
    assert list(a)[-1] == "phantom.json"


def test_output_checks_refuse_before_any_work(tmp_path):
    afile = tmp_path / "a_file"
    afile.write_text("x")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        check_output_folder(afile)
    with pytest.raises(OutputError, match="is a file, so nothing can be created"):
        check_output_folder(afile / "sub")
    with pytest.raises(OutputError, match="is a folder; give a file path"):
        check_output_file(tmp_path)
    data = tmp_path / "data"
    data.mkdir()
    (data / "thesis.tex").write_text("years of work")
    with pytest.raises(OutputError, match="not phantomgen output"):
        check_output_folder(data)
    with pytest.raises(OutputError, match="not phantomgen output"):
        write_phantom(_sphere_phantom(30.0, "x"), data)
    assert (data / "thesis.tex").read_text() == "years of work"
    check_output_folder(tmp_path / "new" / "deeper")  # not there yet: fine
    (tmp_path / "empty").mkdir()
    check_output_folder(tmp_path / "empty")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through permission bits")
def test_read_only_parent_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(OutputError, match="cannot write in"):
            check_output_folder(ro / "out")
    finally:
        ro.chmod(0o755)


_HOLDER = textwrap.dedent(
    """
    import sys, time
    from phantomgen.core.atomic import output_lock
    with output_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(60)
    """
)


def test_second_writer_is_refused_and_a_killed_holder_frees_the_lock(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutputError, match=rf"pid {holder.pid}\) is writing"):
            with output_lock(out):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with output_lock(out):  # flock dies with its process: no stale lock
        pass
    assert not (tmp_path / ".out.lock").exists()


_SLOW_WRITER = textwrap.dedent(
    """
    import sys, time
    import trimesh
    from phantomgen.core import folder
    from phantomgen.core.phantom import Surface, SurfacePhantom

    real = folder.write_files
    def slow(dest, files):  # one file at a time, slowly: a kill lands mid-write
        for name, content in files.items():
            real(dest, {name: content})
            time.sleep(0.02)
    folder.write_files = slow
    radius = float(sys.argv[2])
    surfaces = []
    parent = None
    for k in range(6):
        m = trimesh.creation.icosphere(subdivisions=1, radius=radius * (1 - 0.12 * k))
        surfaces.append(Surface(f"s{k}", m.vertices, m.faces, "glandular", parent))
        parent = f"s{k}"
    print("start", flush=True)
    folder.write_phantom(SurfacePhantom(tuple(surfaces), None, {"r": radius}), sys.argv[1])
    print("done", flush=True)
    """
)


def _write_slowly(out, radius, kill_after_s):
    p = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITER, str(out), str(radius)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdout.readline().strip() == "start"
    if kill_after_s is None:
        p.wait()
        return
    time.sleep(kill_after_s)
    p.send_signal(signal.SIGKILL)
    p.wait()


@pytest.mark.slow
def test_sigkill_mid_overwrite_never_leaves_a_mixed_folder(tmp_path):
    out = tmp_path / "ph"
    _write_slowly(out, 40.0, None)
    assert read_phantom(out).provenance == {"r": 40.0}
    seen = set()
    for k, kill_after in enumerate(np.linspace(0.0, 0.2, 6)):
        radius = 30.0 + k
        _write_slowly(out, radius, float(kill_after))
        if not out.exists():  # killed between the two renames: nothing reads as complete
            seen.add("none")
            continue
        ph = read_phantom(out)  # whatever is there reads as ONE complete phantom
        r = ph.provenance["r"]
        assert r in (40.0, radius) or r < radius, r
        got = np.ptp(ph.surfaces[0].vertices[:, 0]) / 2
        np.testing.assert_allclose(got, r, rtol=1e-6)  # surfaces match the json
        seen.add("new" if r == radius else "old")
    assert "old" in seen  # at least one kill landed mid-write
    _write_slowly(out, 50.0, None)  # the next writer cleans the dead one's temporary folders
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ph"]
    assert read_phantom(out).provenance == {"r": 50.0}


def test_a_writer_killed_mid_probe_leaves_no_probe_folder(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".phantomgen-probe-{dead.pid}-abc"
    live = tmp_path / f".phantomgen-probe-{os.getpid()}-abc"
    foreign = tmp_path / ".phantomgen-probe-notapid"
    for p in (stale, live, foreign):
        p.mkdir()
    (tmp_path / f".phantomgen-probe-{dead.pid}-full").mkdir()
    (tmp_path / f".phantomgen-probe-{dead.pid}-full" / "x").write_text("kept")
    check_output_folder(tmp_path / "out")
    left = sorted(p.name for p in tmp_path.iterdir())
    # the dead writer's empty probe goes; a live one, an unparsed name and a non-empty
    # folder (not ours to delete) stay
    assert left == sorted([live.name, foreign.name, f".phantomgen-probe-{dead.pid}-full"])
