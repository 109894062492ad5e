"""``phantomgen segment --params FILE.toml --threshold-rule``: every SegmentParams field from a
file, each bad key or type named, and the parameters used recorded in segmentation.json."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

from cli import _segment_params, main
from phantomgen.subject.segment import SegmentParams

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "segment_params.toml"


def test_the_shipped_example_names_every_field_with_its_default():
    text = EXAMPLE.read_text()
    fields = [f.name for f in dataclasses.fields(SegmentParams)]
    doc = tomllib.loads(text)
    # every field is in the file, as a commented line or a set key
    for name in fields:
        assert f"{name} =" in text, name
    uncommented = _segment_params(str(EXAMPLE))
    assert set(uncommented) <= set(fields)
    assert SegmentParams(**uncommented) == SegmentParams()
    assert set(doc) <= {"segment"}


def _write(tmp_path, text):
    p = tmp_path / "p.toml"
    p.write_text(text)
    return str(p)


def test_values_and_the_segment_table_are_read(tmp_path):
    top = _segment_params(_write(tmp_path, "denoise_iterations = 2\nbridge = false\n"))
    assert top == {"denoise_iterations": 2, "bridge": False}
    table = _segment_params(
        _write(tmp_path, "[segment]\nthreshold_k = 4\nfgt_segment_levels = [3, 4, 4, 5]\n")
    )
    assert table == {"threshold_k": 4, "fgt_segment_levels": (3, 4, 4, 5)}
    assert SegmentParams(**table).threshold_k == 4.0


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("denoise_iteratons = 2\n", "denoise_iteratons"),
        ('threshold_k = "three"\n', "threshold_k"),
        ("bridge = 1\n", "bridge"),
        ("denoise_iterations = 2.5\n", "denoise_iterations"),
        ("scatter_rounds = true\n", "scatter_rounds"),
        ("denoise_iterations = \n", "not valid TOML"),
    ],
)
def test_bad_keys_and_types_are_named(tmp_path, capsys, text, named):
    code = main(
        ["segment", "ct.nrrd", "--out", str(tmp_path / "s"), "--params", _write(tmp_path, text)]
    )
    err = capsys.readouterr().err
    assert code == 2 and named in err and "Traceback" not in err


def test_a_missing_params_file_is_named(tmp_path, capsys):
    code = main(["segment", "ct.nrrd", "--out", str(tmp_path / "s"), "--params", "nope.toml"])
    assert code == 2 and "nope.toml" in capsys.readouterr().err


def test_a_value_out_of_range_is_refused_by_the_params(tmp_path, capsys):
    code = main(
        [
            "segment",
            "ct.nrrd",
            "--out",
            str(tmp_path / "s"),
            "--params",
            _write(tmp_path, 'fgt_split = "median"\n'),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "fgt_split" in err


@pytest.mark.slow
def test_params_reach_the_record(tmp_path):
    from phantomgen.subject.ctsim import CTSimParams, simulate_ct
    from phantomgen.subject.ctvolume import write_ct
    from phantomgen.subject.synth import SubjectParams, synthesize_phantom

    p = SubjectParams.draw(3, volume_ml=200.0, glandular_fraction=0.25)
    phantom = synthesize_phantom(p, 1.0, seed=3)
    ct = simulate_ct(phantom.label_volume, seed=4, params=CTSimParams(spacing_mm=(0.5, 0.5, 1.0)))
    ct_path = tmp_path / "ct.nrrd"
    write_ct(ct, ct_path)
    params = _write(
        tmp_path, "denoise_iterations = 4\nsurfaces = false\nthreshold_rule = 'isodata'\n"
    )
    out = tmp_path / "s"
    code = main(
        [
            "segment",
            str(ct_path),
            "--out",
            str(out),
            "--params",
            params,
            "--threshold-rule",
            "adipose_fit",
        ]
    )
    assert code == 0
    rec = json.loads((out / "segmentation.json").read_text())
    assert rec["params"]["denoise_iterations"] == 4
    assert rec["params"]["surfaces"] is False
    assert rec["params"]["threshold_rule"] == "adipose_fit"  # the option overrides the file
