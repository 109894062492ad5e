"""Bad inputs found by tools/probe_bad_inputs.py: one-line errors, exit 2 (docs/bad_inputs.md)."""

import json

import numpy as np
import pytest
import trimesh

from cli import main
from phantomgen.core.folder import write_phantom


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    return err.splitlines()[-1] if err else ""


@pytest.mark.parametrize(
    "argv",
    [
        ["synth", "--seed", "-1", "--out", "X"],
        ["morph", "--seed", "-3", "--out", "X"],
        ["ct", "PH", "--out", "X.nrrd", "--seed", "-1"],
        ["run", "--seed", "-1", "--out", "X"],
    ],
)
def test_negative_seed_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "a seed is an integer >= 0" in capsys.readouterr().err


def test_output_that_would_overwrite_an_input_is_refused(tmp_path, nested_phantom, capsys):
    ph = tmp_path / "ph"
    write_phantom(nested_phantom, ph)
    before = {p.name: p.read_bytes() for p in ph.iterdir()}
    simple = ["--model", "simple", "--thickness", "60"]
    assert main(["compress", str(ph), *simple, "--out", str(ph)]) == 2
    assert "would overwrite the input" in _err(capsys)
    assert main(["compress", str(ph), *simple, "--out", str(tmp_path)]) == 2  # holds the input
    assert "would overwrite the input" in _err(capsys)
    assert main(["ct", str(ph), "--out", str(ph / "labels.nrrd")]) == 2
    assert "would overwrite the input" in _err(capsys)
    mesh = tmp_path / "m.ply"
    trimesh.creation.icosphere().export(mesh)
    view = tmp_path / "v.json"
    argv = ["project", "--mesh", str(mesh), "--geometry", str(view), "--path-length", str(mesh)]
    assert main(argv) == 2
    assert "would overwrite the input" in _err(capsys)
    assert {p.name: p.read_bytes() for p in ph.iterdir()} == before


def test_empty_or_special_output_paths_are_refused(tmp_path, capsys):
    mesh = tmp_path / "m.ply"
    trimesh.creation.icosphere().export(mesh)
    base = ["project", "--mesh", str(mesh), "--geometry", str(tmp_path / "v.json")]
    assert main([*base, "--path-length", ""]) == 2
    assert "--path-length is empty" in _err(capsys)
    assert main([*base, "--path-length", "/dev/null"]) == 2
    assert "is a device, pipe or socket" in _err(capsys)


def test_run_into_a_phantom_folder_is_refused(tmp_path, nested_phantom, capsys):
    write_phantom(nested_phantom, tmp_path / "ph")
    assert main(["run", "--out", str(tmp_path / "ph"), "--compression", "simple"]) == 2
    assert "not a run folder" in _err(capsys)


def test_templates_add_with_an_empty_name(tmp_path, nested_phantom, capsys):
    write_phantom(nested_phantom, tmp_path / "ph")
    argv = ["templates", "add", str(tmp_path / "ph"), "--templates", str(tmp_path / "lib")]
    assert main([*argv, "--name", ""]) == 2
    assert "--name is empty" in _err(capsys)


def _edit_json(path, edit):
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def test_validate_refuses_unknown_materials_and_labels(tmp_path, nested_phantom, capsys):
    ph = tmp_path / "ph"
    write_phantom(nested_phantom, ph)
    _edit_json(ph / "phantom.json", lambda d: d["surfaces"][2].update(material="unobtainium"))
    assert main(["validate", str(ph)]) == 2
    assert "['unobtainium'] are not in the materials table" in _err(capsys)


def test_label_values_outside_the_table_are_refused(tmp_path, capsys):
    from phantomgen.core.phantom import LabelVolume, SurfacePhantom

    labels = np.zeros((6, 6, 6), np.uint8)
    labels[2:4, 2:4, 2:4] = 9
    ph = tmp_path / "lv"
    write_phantom(SurfacePhantom((), LabelVolume(labels, (1.0, 1.0, 1.0), (0, 0, 0))), ph)
    assert main(["validate", str(ph)]) == 2
    assert "label values [9] are not in the label table" in _err(capsys)


def test_label_volume_without_spacing(tmp_path, capsys):
    from phantomgen.core.phantom import LabelVolume, SurfacePhantom

    labels = np.ones((4, 4, 4), np.uint8)
    ph = tmp_path / "lv"
    write_phantom(SurfacePhantom((), LabelVolume(labels, (1.0, 1.0, 1.0), (0, 0, 0))), ph)
    _edit_json(ph / "phantom.json", lambda d: d["label_volume"].pop("spacing_mm_zyx"))
    assert main(["validate", str(ph)]) == 2
    assert "needs 'spacing_mm_zyx' as three numbers in mm" in _err(capsys)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "cannot read it as a .npy image"),
        (b"\x93NUMPY garbage", "cannot read it as a .npy image"),
        (None, "image is constant"),
    ],
)
def test_analyze_bad_images(tmp_path, content, message, capsys):
    path = tmp_path / "img.npy"
    if content is None:
        np.save(path, np.full((300, 300), 7.0))
    else:
        path.write_bytes(content)
    assert main(["analyze", str(path), "--pixel-mm", "0.1", "--out", str(tmp_path / "a")]) == 2
    assert message in _err(capsys)
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize("pixel", ["85", "1e-9"])
def test_analyze_pixel_pitch_outside_the_range(tmp_path, pixel, capsys):
    path = tmp_path / "img.npy"
    np.save(path, np.random.default_rng(0).normal(size=(300, 300)))
    assert main(["analyze", str(path), "--pixel-mm", pixel, "--out", str(tmp_path / "a")]) == 2
    assert "(--pixel-mm) is outside 0.005-2 mm" in _err(capsys)


@pytest.mark.parametrize(
    "content, message",
    [("{bad json", "not valid JSON"), ("[1, 2]", "must be a JSON object")],
)
def test_template_library_index_bad_json(tmp_path, content, message, capsys):
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "library.json").write_text(content)
    assert main(["templates", "list", "--templates", str(lib)]) == 2
    assert message in _err(capsys)


def test_view_with_an_unknown_key_and_mesh_in_micrometres(tmp_path, capsys):
    from phantomgen.core.geometry import View

    view = View((0, 0, 650.0), (-40.0, -40.0, 0.0), (1, 0, 0), (0, 1, 0), (1.0, 1.0), (81, 81))
    doc = {**view.to_dict(), "pixel_size": [0.1, 0.1]}
    (tmp_path / "v.json").write_text(json.dumps(doc))
    m = trimesh.creation.icosphere(radius=20.0)
    m.apply_translation([0, 0, 300])
    m.export(tmp_path / "m.ply")
    argv = ["project", "--mesh", str(tmp_path / "m.ply"), "--geometry", str(tmp_path / "v.json")]
    assert main([*argv, "--path-length", str(tmp_path / "L.npy")]) == 2
    assert "unknown keys ['pixel_size']" in _err(capsys)
    (tmp_path / "v.json").write_text(json.dumps(view.to_dict()))
    m.apply_scale(1e4)  # µm read as mm
    m.export(tmp_path / "m.ply")
    assert main([*argv, "--path-length", str(tmp_path / "L.npy")]) == 2
    assert "is the mesh in µm?" in _err(capsys)


@pytest.mark.parametrize("thickness", ["-5", "0", "nan", "5"])
def test_run_checks_the_thickness_before_the_subject(tmp_path, thickness, monkeypatch, capsys):
    import templates

    def no_subject(*args, **kwargs):
        raise AssertionError("the subject was made before the thickness was checked")

    monkeypatch.setattr(templates, "morph", no_subject)
    assert main(["run", "--out", str(tmp_path / "r"), "--thickness", thickness]) == 2
    assert "thickness (--thickness) must be at least 20 mm" in _err(capsys)
