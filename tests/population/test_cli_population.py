"""`phantomgen population`'s answers to bad input: one line and exit code 2, before any work."""

import pytest

from cli import main


@pytest.mark.parametrize(
    "spec_text, args, words",
    [
        (None, [], ["no such spec file"]),
        ("[cohort]\nsize = 2\nseed = 1\n[imaging]\nmodes = ['dm', 'ct']\n", [], ["line 5", "'ct'"]),
        ("[cohort]\nsize = 2\nseed = 1\n", ["--only", "1,x"], ["--only wants patient indices"]),
        ("[cohort]\nsize = 2\nseed = 1\n", ["--only", "5"], ["--only 5", "patients 0-1"]),
        (
            "[cohort]\nsize = 2\nseed = 1\n[subject]\nsize_density = 'birads'\n"
            "glandular_fraction = [0.2, 0.5]\n",
            [],
            ["birads_mix gives class 'a'"],
        ),
    ],
)
def test_bad_population_input_is_one_line(tmp_path, capsys, spec_text, args, words):
    spec = tmp_path / "spec.toml"
    if spec_text is not None:
        spec.write_text(spec_text)
    rc = main(["population", str(spec), "--out", str(tmp_path / "out"), *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("phantomgen population: error: ") and "\n" not in err, err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "out" / "patients").exists()  # nothing was started
