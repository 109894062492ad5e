"""The command's outputs: checked before work, one writer, nothing half-written, bugs loud."""

import signal
import subprocess
import sys
import textwrap

import pytest

from cli import main
from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.phantom import PhantomFormatError


def _no_work(*args, **kwargs):
    raise AssertionError("the command started work before checking --out")


def test_bad_out_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    import phantomgen.subject.synth as synth

    monkeypatch.setattr(synth, "synthesize_phantom", _no_work)
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["synth", "--seed", "1", "--out", str(afile)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert main(["synth", "--seed", "1", "--out", str(afile / "sub")]) == 2
    assert "nothing can be created under it" in capsys.readouterr().err
    data = tmp_path / "data"
    data.mkdir()
    (data / "notes.txt").write_text("mine")
    assert main(["synth", "--seed", "1", "--out", str(data)]) == 2
    assert "not phantomgen output" in capsys.readouterr().err
    assert (data / "notes.txt").read_text() == "mine"


_HOLD = textwrap.dedent(
    """
    import sys, time
    from phantomgen.core.atomic import output_lock
    with output_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(60)
    """
)


def test_a_second_process_on_the_same_out_is_refused(tmp_path, nested_phantom, capsys):
    write_phantom(nested_phantom, tmp_path / "in")
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"locked"
        args = ["compress", str(tmp_path / "in"), "--model", "simple", "--thickness", "60"]
        assert main([*args, "--out", str(out)]) == 2
        assert "another phantomgen process" in capsys.readouterr().err
        assert not out.exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert main([*args, "--out", str(out)]) == 0  # the holder is gone: the lock with it


def test_failed_fe_compress_leaves_no_folder(tmp_path, nested_phantom, monkeypatch, capsys):
    import phantomgen.compress.fe as fe
    from phantomgen.compress.simple import CompressionError

    def fails(*args, **kwargs):
        raise CompressionError("did not converge at load 0.4")

    monkeypatch.setattr(fe, "compress_fe", fails)
    write_phantom(nested_phantom, tmp_path / "in")
    out = tmp_path / "out"
    assert main(["compress", str(tmp_path / "in"), "--thickness", "60", "--out", str(out)]) == 2
    assert "did not converge" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def test_failed_templates_add_leaves_no_library_copy(tmp_path, nested_phantom, capsys):
    write_phantom(nested_phantom, tmp_path / "subject")  # surfaces only: no label volume
    lib = tmp_path / "lib"
    assert main(["templates", "add", str(tmp_path / "subject"), "--templates", str(lib)]) == 2
    assert "label volume" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["subject"]


def test_a_bug_keeps_its_traceback(tmp_path, nested_phantom, monkeypatch):
    import phantomgen.core.folder as folder

    write_phantom(nested_phantom, tmp_path / "in")

    def bug(*args, **kwargs):
        raise ValueError("a plain ValueError from deep inside is a bug, not a user error")

    monkeypatch.setattr(folder, "read_phantom", bug)
    with pytest.raises(ValueError, match="is a bug"):
        main(["validate", str(tmp_path / "in")])


def test_usage_errors_are_one_line(tmp_path, nested_phantom, capsys):
    write_phantom(nested_phantom, tmp_path / "in")
    out = str(tmp_path / "out")
    assert main(["compress", str(tmp_path / "in"), "--out", out]) == 2
    assert "exactly one of --thickness MM or --force N" in capsys.readouterr().err
    args = ["compress", str(tmp_path / "in"), "--model", "simple", "--force", "80", "--out", out]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "the simple model has no forces" in err and err.count("\n") == 1
    assert main(["morph", "--seed", "1", "--shape", "1,x", "--out", out]) == 2
    assert "--shape wants comma-separated numbers" in capsys.readouterr().err


@pytest.mark.parametrize(
    "doc, message",
    [
        ("[1, 2]", "must be a JSON object"),
        ('{"format": "phantomgen-phantom", "format_version": 1, "surfaces": 3}', "must be a list"),
        ('{"format": "phantomgen-phantom", "format_version": "1"}', "must be an integer"),
        ('{"format": "phantomgen-phantom", "format_version": 1, "surfaces": [7]}', "object"),
    ],
)
def test_malformed_phantom_json_is_a_named_error(tmp_path, nested_phantom, doc, message, capsys):
    write_phantom(nested_phantom, tmp_path / "ph")
    import json

    real = json.loads((tmp_path / "ph" / "phantom.json").read_text())
    doc = doc.replace("phantomgen-phantom", real["format"])
    (tmp_path / "ph" / "phantom.json").write_text(doc)
    with pytest.raises(PhantomFormatError, match=message):
        read_phantom(tmp_path / "ph")
    assert main(["validate", str(tmp_path / "ph")]) == 2
    assert message in capsys.readouterr().err
