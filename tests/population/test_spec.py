"""The cohort spec: the shipped example parses, and every bad value names its line and key."""

from pathlib import Path

import pytest

from phantomgen.population.spec import (
    VICTRE_THICKNESS_MM,
    SpecError,
    load_spec,
    parse_spec,
    spec_to_dict,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "population.toml"
MINIMAL = "[cohort]\nsize = 3\nseed = 1\n"


def test_example_spec_parses_to_the_defaults_it_documents():
    spec = load_spec(EXAMPLE)
    assert spec.cohort.size == 20 and spec.cohort.seed == 2026
    assert spec.subject.generator == "template"
    assert spec.compression.models == ("fe",) and spec.compression.thickness == "yaffe"
    assert spec.compression.density_class_mm == VICTRE_THICKNESS_MM
    assert spec.imaging.modes == ("dm", "dbt")
    # the example's values are the defaults: a minimal spec with its [cohort] gives the same
    minimal = parse_spec("[cohort]\nsize = 20\nseed = 2026\nname = 'example'\n")
    assert spec_to_dict(minimal) == spec_to_dict(spec)


def test_combos_and_their_names():
    spec = parse_spec(
        MINIMAL + '[compression]\nmodels = ["fe", "simple"]\nviews = ["cc", "mlo"]\n'
        'thickness = "fixed"\n'
    )
    names = [spec.combo_name(*c) for c in spec.combos()]
    assert names == ["fe-cc", "fe-mlo", "simple-cc", "simple-mlo"]
    two = parse_spec(
        MINIMAL
        + '[imaging]\nsystems = ["siemens-mammomat-inspiration", "ge-senographe-essential"]\n'
    )
    assert [two.combo_name(*c) for c in two.combos()] == [
        "fe-cc-siemens-mammomat-inspiration",
        "fe-cc-ge-senographe-essential",
    ]


@pytest.mark.parametrize(
    "text, line, words",
    [
        (MINIMAL + "[subject]\ngenerator = 'xcat'\n", 5, ["[subject] generator", "'template'"]),
        (MINIMAL + "[subject]\n\nvolume_ml = [900, 300]\n", 6, ["volume_ml", "low < high"]),
        (MINIMAL + "[compression]\nviews = ['cc', 'ml']\n", 5, ["views", "'ml'"]),
        (MINIMAL + "[compression]\nthickness_mm = 5\n", 5, ["thickness_mm", "20-80"]),
        (MINIMAL + "[imaging]\nmodes = ['dbt']\n", 5, ["modes", "must include 'dm'"]),
        (MINIMAL + "[outputs]\nkeep = ['stl']\n", 5, ["keep", "'stl'"]),
        (MINIMAL + "[execution]\nretries = -1\n", 5, ["retries", ">= 0"]),
        (MINIMAL + "[execution]\nthreads = 4\n", 5, ["unknown key", "threads_per_patient"]),
        (MINIMAL + "[cohorts]\nsize = 4\n", 4, ["[cohorts]", "unknown table"]),
        ("[cohort]\nsize = 0\nseed = 1\n", 2, ["size", ">= 1"]),
        ("[cohort]\nsize = 2.5\nseed = 1\n", 2, ["size", "integer"]),
        ("[cohort]\nsize = 3\n", 1, ["needs seed"]),
        (
            MINIMAL + "[compression]\nmodels = ['fe', 'simple']\nthickness = 'force'\n",
            6,
            ["'force' needs the FE model"],
        ),
        (MINIMAL + "[subject]\nbirads_mix = { a = 0, b = 0 }\n", 5, ["birads_mix", "> 0"]),
        (MINIMAL + "[compression]\ndensity_class_mm = { e = 40 }\n", 5, ["density_class_mm"]),
        (MINIMAL + "[outputs]\nbeta = 1\n", 5, ["beta", "true or false"]),
        (MINIMAL + "[lesions]\nmasses = ['spiky:7']\n", 5, ["masses", "'spiky'"]),
        (MINIMAL + "[lesions]\n\ncalcs = ['cluster:70']\n", 6, ["calcs", "1-50"]),
        (MINIMAL + "[lesions]\nstage = 'during'\n", 5, ["stage", "'before'"]),
        (MINIMAL + "[lesions]\nskin_mm = -1\n", 5, ["skin_mm", "0-100"]),
    ],
)
def test_a_bad_spec_names_file_line_and_key(text, line, words):
    with pytest.raises(SpecError) as err:
        parse_spec(text, "cohort.toml")
    message = str(err.value)
    assert message.startswith(f"cohort.toml, line {line}: "), message
    for w in words:
        assert w in message, message


def test_not_toml_missing_file_and_missing_cohort(tmp_path):
    with pytest.raises(SpecError, match="not valid TOML"):
        parse_spec("[cohort\nsize = 3", "x.toml")
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec(tmp_path / "absent.toml")
    with pytest.raises(SpecError, match=r"no \[cohort\] table"):
        parse_spec("[subject]\ngenerator = 'template'\n")
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"[cohort]\nname = '\xe9'\n")
    with pytest.raises(SpecError, match="UTF-8"):
        load_spec(bad)


def test_systems_are_checked_and_relative_files_resolved(tmp_path):
    with pytest.raises(SpecError, match=r"line 5: \[imaging\] systems: unknown system 'acme'"):
        parse_spec(MINIMAL + "[imaging]\nsystems = ['acme']\n", "c.toml")
    # a relative system file is looked up beside the spec, not in the working directory
    (tmp_path / "c.toml").write_text(MINIMAL + "[imaging]\nsystems = ['sys/my.toml']\n")
    with pytest.raises(SpecError) as err:
        load_spec(tmp_path / "c.toml")
    assert str(tmp_path / "sys" / "my.toml") in str(err.value)


def test_lesions_become_run_settings_with_the_patients_own_seed():
    from phantomgen.population.cohort import _lesion_config, patient_seeds
    from phantomgen.subject.lesions import LesionSpec

    spec = parse_spec(
        MINIMAL + '[lesions]\nmasses = ["spiculated:7"]\ncalcs = ["cluster:8"]\nstage = "after"\n'
    )
    seeds = patient_seeds(1, 4)
    got = _lesion_config(spec, seeds)
    assert got["lesions"] == (LesionSpec("spiculated", 7.0), LesionSpec("cluster", 8))
    assert got["lesion_seed"] == seeds["lesion_seed"] and got["lesion_stage"] == "after"
    assert _lesion_config(parse_spec(MINIMAL), seeds) == {}  # no lesions: run as before
