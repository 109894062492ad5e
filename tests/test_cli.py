"""The phantomgen command: thin wrappers, clear errors, exit codes."""

import json

import numpy as np
import pytest
import trimesh

from cli import main
from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.geometry import View
from phantomgen.xray.project import path_lengths


@pytest.fixture
def view_file(tmp_path):
    view = View((0, 0, 650.0), (-40.0, -40.0, 0.0), (1, 0, 0), (0, 1, 0), (1.0, 1.0), (81, 81))
    path = tmp_path / "view.json"
    path.write_text(json.dumps(view.to_dict()))
    return path, view


def test_project_writes_float32_path_lengths(tmp_path, view_file):
    path, view = view_file
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    mesh.apply_translation([0, 0, 300])
    mesh.export(tmp_path / "sphere.stl")
    out = tmp_path / "L.npy"
    assert (
        main(
            [
                "project",
                "--mesh",
                str(tmp_path / "sphere.stl"),
                "--geometry",
                str(path),
                "--path-length",
                str(out),
            ]
        )
        == 0
    )
    got = np.load(out)
    assert got.dtype == np.float32 and got.shape == (81, 81)
    ref = path_lengths(mesh.vertices, mesh.faces, view)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    assert got.max() == pytest.approx(40.0, rel=0.01)


def test_project_bad_inputs_exit_2_with_message(tmp_path, view_file, capsys):
    path, _ = view_file
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    mesh.apply_translation([0, 0, 300])
    open_mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[2:], process=False)
    open_mesh.export(tmp_path / "open.ply")
    args = [
        "project",
        "--mesh",
        str(tmp_path / "open.ply"),
        "--geometry",
        str(path),
        "--path-length",
        str(tmp_path / "x.npy"),
    ]
    assert main(args) == 2
    assert "not closed" in capsys.readouterr().err
    assert not (tmp_path / "x.npy").exists()  # no output on failure

    doc = json.loads(path.read_text())
    doc["pixel_mm"] = [0.0, 1.0]
    path.write_text(json.dumps(doc))
    mesh.export(tmp_path / "ok.ply")
    args[2] = str(tmp_path / "ok.ply")
    assert main(args) == 2
    assert "pixel_mm" in capsys.readouterr().err


def test_compress_and_validate(tmp_path, nested_phantom, capsys):
    write_phantom(nested_phantom, tmp_path / "in")
    assert (
        main(
            [
                "compress",
                str(tmp_path / "in"),
                "--model",
                "simple",
                "--thickness",
                "45",
                "--view",
                "mlo",
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 0
    )
    record = json.loads((tmp_path / "out" / "compression.json").read_text())
    assert record["thickness_reached_mm"] == pytest.approx(45.0)
    assert record["view"] == "mlo"
    read_phantom(tmp_path / "out")  # valid: closed, nested
    assert main(["validate", str(tmp_path / "out")]) == 0
    assert (
        main(["compress", str(tmp_path / "in"), "--thickness", "500", "--out", str(tmp_path / "x")])
        == 2
    )
    assert "cannot be reached" in capsys.readouterr().err


@pytest.mark.slow
def test_synth_writes_a_valid_deterministic_subject(tmp_path, capsys):
    args = ["synth", "--seed", "5", "--voxel", "1.5", "--volume", "250", "--glandular", "0.3"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    phantom = read_phantom(tmp_path / "a")  # validated on load
    assert [s.name for s in phantom.surfaces] == ["breast", "interior", "fgt25", "fgt75", "fgt100"]
    assert phantom.provenance["seed"] == 5
    assert phantom.outer.volume_mm3 / 1000 == pytest.approx(250, rel=0.05)
    for f in (tmp_path / "a").iterdir():
        assert f.read_bytes() == (tmp_path / "b" / f.name).read_bytes(), f.name
    assert main(["synth", "--seed", "1", "--volume", "5", "--out", str(tmp_path / "c")]) == 2
    assert "volume_ml" in capsys.readouterr().err


@pytest.mark.slow
def test_ct_simulates_a_subject_and_rejects_one_without_labels(tmp_path, nested_phantom, capsys):
    from phantomgen.subject.ctvolume import read_ct

    subject = tmp_path / "subject"
    args = ["synth", "--seed", "2", "--voxel", "2", "--volume", "150", "--glandular", "0.2"]
    assert main([*args, "--out", str(subject)]) == 0
    assert main(["ct", str(subject), "--out", str(tmp_path / "ct.nrrd"), "--seed", "3"]) == 0
    ct = read_ct(tmp_path / "ct.nrrd")
    assert ct.spacing_mm == pytest.approx((0.25, 0.25, 0.5))
    assert ct.metadata["seed"] == 3
    air = ct.values[0, 0, -1]
    assert 8800 < air < 9200  # the seed's scale: air ~9000, adipose ~9858
    write_phantom(nested_phantom, tmp_path / "nolabels")
    assert main(["ct", str(tmp_path / "nolabels"), "--out", str(tmp_path / "x.nrrd")]) == 2
    assert "label volume" in capsys.readouterr().err


def test_segment_missing_ct_exits_2_with_the_path(tmp_path, capsys):
    missing = tmp_path / "nope.nrrd"
    assert main(["segment", str(missing), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "phantomgen segment: error" in err and "nope.nrrd" in err


@pytest.mark.slow
def test_lesion_inserts_and_writes_a_phantom_that_reads_back(tmp_path, gland_phantom, capsys):
    write_phantom(gland_phantom, tmp_path / "in")
    args = ["lesion", str(tmp_path / "in"), "--mass", "circumscribed:4", "--calc", "cluster:5"]
    assert main([*args, "--seed", "3", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert (
        "lesion 0: circumscribed:4 mass" in out and "inserted 2 lesion(s) before compression" in out
    )
    ph = read_phantom(tmp_path / "out")  # validated on reading: the carving nests
    names = [s.name for s in ph.surfaces]
    assert "lesion_00" in names and sum(n.startswith("lesion_01_calc_") for n in names) == 5
    assert ph.provenance["lesion_insertion"]["seed"] == 3


def test_lesion_errors_are_named(tmp_path, gland_phantom, capsys):
    write_phantom(gland_phantom, tmp_path / "in")
    args = ["lesion", str(tmp_path / "in"), "--mass", "circumscribed:4"]
    assert (
        main(
            [
                "lesion",
                str(tmp_path / "in"),
                "--mass",
                "spiky:3",
                "--seed",
                "1",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 2
    )
    assert "kind 'spiky'" in capsys.readouterr().err
    assert main(["lesion", str(tmp_path / "in"), "--seed", "1", "--out", str(tmp_path / "x")]) == 2
    assert "at least one lesion" in capsys.readouterr().err
    assert main([*args, "--seed", "1", "--out", str(tmp_path / "in")]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
