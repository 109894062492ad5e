"""report.html: self-contained, escaped, deterministic, with the published figures."""

import base64
import re

import pytest
from PIL import Image

from phantomgen.population.report import write_report
from phantomgen.population.spec import parse_spec

SPEC = '[cohort]\nname = "demo"\nsize = 5\nseed = 1\n[compression]\nmodels = ["fe", "simple"]\n'


def _ok_row(i: int, volume: float, gf: float, birads: str, thickness: float) -> dict:
    row = {
        "id": f"patient-{i:04d}",
        "index": i,
        "status": "ok",
        "error": "",
        "subject.volume_ml": volume * 1.02,
        "subject.glandular_fraction": gf,
        "subject.birads": birads,
        "measured.volume_ml": volume,
        "measured.glandular_fraction": gf * 0.98,
        "time.subject_s": 10.0 + i,
        "time.fe-cc.compression_s": 100.0 + 2 * i,
        "time.fe-cc.images_s": 5.5,
    }
    for p, t, force in (("fe-cc", thickness, 90.0 + i), ("simple-cc", thickness + 2, None)):
        row.update(
            {
                f"{p}.thickness_mm": t,
                f"{p}.force_n": force,
                f"{p}.mgd_mgy": 1.2 + 0.1 * i,
                f"{p}.dm_mas": 80.0 + i,
                f"{p}.beta": 3.1 + 0.05 * i,
                f"{p}.fd": 2.4,
                f"{p}.beta_error": None,
            }
        )
    return row


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    out = tmp_path_factory.mktemp("cohort")
    spec = parse_spec(SPEC)
    rows = [
        _ok_row(0, 700.0, 0.15, "b", 55.0),
        _ok_row(1, 950.0, 0.30, "c", 48.0),
        _ok_row(2, 1300.0, 0.10, "a", 62.0),
        {
            "id": "patient-0003",
            "index": 3,
            "status": "failed",
            "error": "RuntimeError: <b>mesh</b> & 'solver' failed",
        },
        {
            "id": "patient-0004",
            "index": 4,
            "status": "ok",
            "error": "",
            "subject.volume_ml": None,
            "subject.glandular_fraction": "",
            "subject.birads": None,
            "measured.volume_ml": "",
            "fe-cc.beta": None,
            "time.subject_s": None,
        },
    ]
    thumbs = {}
    for i, shade in ((0, 60), (2, 200)):
        folder = out / "patients" / f"patient-{i:04d}"
        folder.mkdir(parents=True)
        Image.new("L", (12, 16), shade).save(folder / "thumbnail.png")
        thumbs[i] = base64.b64encode((folder / "thumbnail.png").read_bytes()).decode("ascii")
    path = write_report(out, spec, rows)
    first = path.read_bytes()
    write_report(out, spec, rows)
    return path, first, path.read_bytes().decode("utf-8"), thumbs


def test_report_is_one_html_file(cohort):
    path, _, text, _ = cohort
    assert path.name == "report.html" and path.is_file()
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert "<style>" in text and "<script" not in text
    assert [p.name for p in path.parent.iterdir() if p.is_file()] == ["report.html"]


def test_thumbnails_are_embedded(cohort):
    _, _, text, thumbs = cohort
    for b64 in thumbs.values():
        assert f"data:image/png;base64,{b64}" in text
    assert "patient-0000" in text and "BI-RADS b" in text and "GF 14.7 %" in text


def test_error_is_escaped(cohort):
    _, _, text, _ = cohort
    assert "&lt;b&gt;mesh&lt;/b&gt; &amp; &#x27;solver&#x27; failed" in text
    assert "<b>" not in text


def test_header_and_published_figures(cohort):
    _, _, text, _ = cohort
    assert "demo" in text and "phantomgen" in text
    assert '<tr><th>ok</th><td class="num">4</td></tr>' in text
    assert '<tr><th>failed</th><td class="num">1</td></tr>' in text
    assert '<tr><th>pending</th><td class="num">0</td></tr>' in text
    assert '<td class="num">19.3</td>' in text  # Yaffe 2009 mean glandular fraction
    assert "59 ± 16" in text and '<td class="num">886</td>' in text and "3.17 ± 0.23" in text
    assert "DM AEC dose" in text
    assert "no data" not in text  # the ok patient without values is just left out


def test_stage_means(cohort):
    _, _, text, _ = cohort
    # subject_s: 10, 11, 12 (the fourth ok patient has none) -> 11.00 over 3 patients
    assert '<td>subject_s</td><td class="num">11.00</td><td class="num">3</td>' in text
    assert '<td>fe-cc.compression_s</td><td class="num">102.00</td>' in text


def test_deterministic_bytes(cohort):
    _, first, text, _ = cohort
    assert first == text.encode("utf-8")


def test_no_external_resources(cohort):
    _, _, text, _ = cohort
    srcs = re.findall(r'src="([^"]*)"', text)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r'(src|href)="?https?:', text)


def test_no_ok_patients_says_no_data(tmp_path):
    spec = parse_spec(SPEC)
    rows = [{"id": "patient-0000", "index": 0, "status": "pending", "error": ""}]
    text = write_report(tmp_path, spec, rows).read_text(encoding="utf-8")
    assert "no data" in text and "no thumbnails" in text and "no timings" in text
