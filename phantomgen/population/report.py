"""``report.html`` of a cohort: one self-contained page of distributions and DM thumbnails.

The page needs no other file, no JavaScript and no network: the plots are matplotlib PNGs
(Agg, drawn without a timestamp or version stamp, so the same rows give the same bytes) and
the thumbnails the patients' own ``thumbnail.png`` files, both embedded as base64
``data:`` URIs.  Each distribution of the ok patients is drawn with the published
population figure it should be compared with, and a small table puts the cohort's figure
beside the published one.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from phantomgen.core.atomic import atomic_write_bytes
from phantomgen.core.version import __version__
from phantomgen.population.cohort import PATIENTS
from phantomgen.population.spec import YAFFE_THICKNESS_MEAN_SD_MM, CohortSpec

#: Breast volume of the size model's calibration, mL: median and interquartile range
#: (``templates.sampling.VOLUME_MEDIAN_ML`` / ``VOLUME_IQR_ML``; copied here because
#: phantomgen must not import templates).
VOLUME_MEDIAN_ML = 886.0
VOLUME_IQR_ML = (587.0, 1277.0)

#: Volumetric glandular fraction of a screening population, % (Yaffe et al. 2009, Med Phys
#: 36(12):5437): mean 19.3 %; 80 % of women lie below 27 %, 95 % below 45 %.
YAFFE_GF_MEAN_PCT = 19.3
YAFFE_GF_QUANTILES_PCT = ((27.0, 80.0), (45.0, 95.0))

#: Power-law exponent β of real mammograms by view, mean and sd (Chen et al. 2012; the
#: published window of docs/analysis.md).
CHEN_BETA_MEAN_SD = {"cc": (3.17, 0.23), "mlo": (3.30, 0.24)}

_CSS = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 72em; color: #222;
       line-height: 1.35; padding: 0 1em; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; }
h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em;
     margin-top: 1.6em; }
h3 { font-size: 1.0em; margin: 0.4em 0; }
table { border-collapse: collapse; margin: 0.4em 0 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left;
         vertical-align: top; }
th { background: #f2f2f2; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.plot { display: flex; flex-wrap: wrap; gap: 1.2em; align-items: flex-start;
        margin-bottom: 1em; }
.plot img { max-width: 100%; border: 1px solid #eee; }
.muted { color: #777; }
.grid { display: flex; flex-wrap: wrap; gap: 0.8em; }
.grid figure { margin: 0; text-align: center; font-size: 0.8em; }
.grid img { height: 160px; border: 1px solid #ddd; background: #000; }
pre.error { white-space: pre-wrap; margin: 0; font-size: 0.95em; }
"""


# --------------------------------------------------------------------------- values


def _num(v) -> float | None:
    """A finite float from a manifest cell, or None (missing, empty, text, NaN, bool)."""
    if v is None or isinstance(v, bool):
        return None
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _first(row: dict, *keys: str) -> float | None:
    """The first of ``keys`` with a number in ``row``."""
    for k in keys:
        x = _num(row.get(k))
        if x is not None:
            return x
    return None


def _values(rows: Sequence[dict], *keys: str, scale: float = 1.0) -> list[float]:
    """The numbers of ``keys`` (first present per row) over ``rows``, times ``scale``."""
    out = []
    for r in rows:
        x = _first(r, *keys)
        if x is not None:
            out.append(x * scale)
    return out


def _fmt(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _mean_sd(xs: Sequence[float], digits: int = 1) -> str:
    if not xs:
        return "no data"
    a = np.asarray(xs, dtype=float)
    sd = float(a.std(ddof=1)) if a.size > 1 else 0.0
    return f"{a.mean():.{digits}f} ± {sd:.{digits}f} (n = {a.size})"


def _share_below(xs: Sequence[float], limit: float) -> float | None:
    return None if not xs else 100.0 * sum(x < limit for x in xs) / len(xs)


# --------------------------------------------------------------------------- plots


def _png(fig) -> bytes:
    """PNG bytes of a figure with no ``Software`` stamp (same figure, same bytes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    return buf.getvalue()


def _bins(series: dict[str, list[float]], n_max: int = 30) -> np.ndarray:
    """Common equal-width bin edges over all series."""
    allv = np.concatenate([np.asarray(v, dtype=float) for v in series.values() if v])
    lo, hi = float(allv.min()), float(allv.max())
    if hi - lo < 1e-12:
        pad = max(abs(lo) * 0.05, 0.5)
        lo, hi = lo - pad, hi + pad
    n = int(min(n_max, max(5, math.ceil(math.sqrt(allv.size)))))
    return np.linspace(lo, hi, n + 1)


def _histogram(
    series: dict[str, list[float]],
    xlabel: str,
    title: str,
    reference: Callable | None = None,
) -> bytes:
    """A PNG histogram of one or more series (legend by label when several), with
    ``reference(ax)`` drawing the published figure (and returning the x values the axis
    must show); a figure without data says so."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 3.4))
    ax = fig.add_subplot()
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("patients")
    filled = {k: v for k, v in series.items() if v}
    if not filled:
        ax.text(
            0.5,
            0.5,
            "no data",
            ha="center",
            va="center",
            transform=ax.transAxes,
            fontsize=14,
            color="#777",
        )
        ax.set_xticks([])
        ax.set_yticks([])
    else:
        bins = _bins(filled)
        several = len(series) > 1
        for i, (label, xs) in enumerate(filled.items()):
            colour = f"C{i}"
            ax.hist(
                xs,
                bins=bins,
                histtype="stepfilled",
                alpha=0.35,
                color=colour,
                label=label if several else None,
            )
            ax.hist(xs, bins=bins, histtype="step", color=colour, linewidth=1.2)
        xs_all = [x for v in filled.values() for x in v]
        if reference is not None:
            xs_all += reference(ax)
        lo, hi = min(xs_all), max(xs_all)
        pad = 0.04 * (hi - lo) if hi > lo else max(abs(lo) * 0.05, 0.5)
        ax.set_xlim(min(lo, bins[0]) - pad, max(hi, bins[-1]) + pad)
        _, labels = ax.get_legend_handles_labels()
        if labels:
            ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    return _png(fig)


def _img(png: bytes, alt: str, height: int | None = None) -> str:
    data = base64.b64encode(png).decode("ascii")
    h = f' height="{height}"' if height else ""
    return f'<img src="data:image/png;base64,{data}" alt="{html.escape(alt)}"{h}>'


def _ref_volume(ax) -> list[float]:
    lo, hi = VOLUME_IQR_ML
    ax.axvspan(lo, hi, color="grey", alpha=0.15, label=f"published IQR {lo:g}–{hi:g} mL")
    ax.axvline(
        VOLUME_MEDIAN_ML,
        color="k",
        linestyle="--",
        linewidth=1,
        label=f"published median {VOLUME_MEDIAN_ML:g} mL",
    )
    return [lo, hi]


def _ref_gf(ax) -> list[float]:
    ax.axvline(
        YAFFE_GF_MEAN_PCT,
        color="k",
        linestyle="--",
        linewidth=1,
        label=f"Yaffe 2009 mean {YAFFE_GF_MEAN_PCT:g} %",
    )
    for (limit, share), style in zip(YAFFE_GF_QUANTILES_PCT, (":", "-."), strict=True):
        ax.axvline(
            limit,
            color="grey",
            linestyle=style,
            linewidth=1,
            label=f"{share:g} % of women below {limit:g} %",
        )
    return [YAFFE_GF_MEAN_PCT] + [limit for limit, _ in YAFFE_GF_QUANTILES_PCT]


def _ref_thickness(ax) -> list[float]:
    mean, sd = YAFFE_THICKNESS_MEAN_SD_MM
    ax.axvspan(
        mean - sd, mean + sd, color="grey", alpha=0.15, label=f"Yaffe 2009 {mean:g} ± {sd:g} mm"
    )
    ax.axvline(mean, color="k", linestyle="--", linewidth=1)
    return [mean - sd, mean + sd]


def _ref_mgd(ax) -> list[float]:
    ax.text(
        0.98,
        0.95,
        "DM AEC dose",
        ha="right",
        va="top",
        transform=ax.transAxes,
        fontsize=9,
        color="#555",
    )
    return []


def _ref_beta(views: Sequence[str]) -> Callable:
    def draw(ax) -> list[float]:
        shown = []
        for view, colour in zip(("cc", "mlo"), ("grey", "plum"), strict=True):
            if view not in views:
                continue
            mean, sd = CHEN_BETA_MEAN_SD[view]
            ax.axvspan(
                mean - sd,
                mean + sd,
                color=colour,
                alpha=0.2,
                label=f"real {view.upper()} {mean:.2f} ± {sd:.2f}",
            )
            ax.axvline(mean, color="k", linestyle="--", linewidth=1)
            shown += [mean - sd, mean + sd]
        return shown

    return draw


# --------------------------------------------------------------------------- tables


def _table(header: Sequence[str], body: Sequence[Sequence[str]], numeric=()) -> str:
    """An HTML table; cells are escaped; columns in ``numeric`` are right-aligned."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    lines = [f"<table><tr>{head}</tr>"]
    for row in body:
        cells = "".join(
            f'<td class="num">{html.escape(c)}</td>'
            if j in numeric
            else f"<td>{html.escape(c)}</td>"
            for j, c in enumerate(row)
        )
        lines.append(f"<tr>{cells}</tr>")
    lines.append("</table>")
    return "\n".join(lines)


def _section(title: str, png: bytes, table: str) -> str:
    return (
        f'<h3>{html.escape(title)}</h3>\n<div class="plot">{_img(png, title)}\n'
        f"<div>{table}</div></div>"
    )


def _volume_section(ok: Sequence[dict]) -> str:
    xs = _values(ok, "measured.volume_ml", "subject.volume_ml")
    png = _histogram({"volume": xs}, "breast volume (mL)", "Breast volume", _ref_volume)
    if xs:
        q1, med, q3 = (float(q) for q in np.percentile(xs, [25, 50, 75]))
        cohort = [_fmt(med, 0), f"{q1:.0f}–{q3:.0f}"]
    else:
        cohort = ["no data", "no data"]
    lo, hi = VOLUME_IQR_ML
    table = _table(
        ["breast volume (mL)", f"cohort (n = {len(xs)})", "published"],
        [["median", cohort[0], f"{VOLUME_MEDIAN_ML:g}"], ["IQR", cohort[1], f"{lo:g}–{hi:g}"]],
        numeric=(1, 2),
    )
    note = (
        '<p class="muted">Published: the size model\'s calibration '
        "(templates.sampling). Measured volume of the made phantom, else the drawn "
        "target.</p>"
    )
    return _section("Breast volume", png, table + note)


def _gf_section(ok: Sequence[dict]) -> str:
    xs = _values(ok, "measured.glandular_fraction", "subject.glandular_fraction", scale=100.0)
    png = _histogram(
        {"glandular fraction": xs},
        "volumetric glandular fraction (%)",
        "Volumetric glandular fraction",
        _ref_gf,
    )
    body = [["mean (%)", _fmt(float(np.mean(xs))) if xs else "no data", f"{YAFFE_GF_MEAN_PCT:g}"]]
    for limit, share in YAFFE_GF_QUANTILES_PCT:
        below = _share_below(xs, limit)
        body.append(
            [
                f"share below {limit:g} % (%)",
                "no data" if below is None else f"{below:.0f}",
                f"{share:g}",
            ]
        )
    table = _table(
        ["glandular fraction", f"cohort (n = {len(xs)})", "Yaffe et al. 2009"], body, numeric=(1, 2)
    )
    note = (
        '<p class="muted">Yaffe et al. 2009, Med Phys 36(12):5437. Measured fraction '
        "of the made phantom, else the drawn target.</p>"
    )
    return _section("Volumetric glandular fraction", png, table + note)


def _per_acquisition(ok: Sequence[dict], prefixes: Sequence[str], column: str) -> dict:
    return {p: _values(ok, f"{p}.{column}") for p in prefixes}


def _acquisition_section(
    title: str,
    series: dict[str, list[float]],
    xlabel: str,
    published: Callable[[str], str],
    reference: Callable | None,
    digits: int = 1,
    source: str = "",
) -> str:
    png = _histogram(series, xlabel, title, reference)
    body = [[p, _mean_sd(xs, digits), published(p)] for p, xs in series.items()]
    table = _table(["acquisition", "cohort mean ± sd", "published"], body, numeric=(1,))
    note = f'<p class="muted">{html.escape(source)}</p>' if source else ""
    return _section(title, png, table + note)


def _distributions(spec: CohortSpec, ok: Sequence[dict]) -> str:
    combos = spec.combos()
    prefixes = [spec.combo_name(*c) for c in combos]
    view_of = {spec.combo_name(*c): c[1] for c in combos}
    fe = [spec.combo_name(*c) for c in combos if c[0] == "fe"]
    t_mean, t_sd = YAFFE_THICKNESS_MEAN_SD_MM
    parts = [_volume_section(ok), _gf_section(ok)]
    parts.append(
        _acquisition_section(
            "Compressed thickness",
            _per_acquisition(ok, prefixes, "thickness_mm"),
            "compressed thickness (mm)",
            lambda p: f"{t_mean:g} ± {t_sd:g}",
            _ref_thickness,
            source="Yaffe et al. 2009, screening population (CC).",
        )
    )
    if fe:
        parts.append(
            _acquisition_section(
                "Paddle force (FE)",
                _per_acquisition(ok, fe, "force_n"),
                "paddle force (N)",
                lambda p: "—",
                None,
            )
        )
    parts.append(
        _acquisition_section(
            "Mean glandular dose",
            _per_acquisition(ok, prefixes, "mgd_mgy"),
            "MGD (mGy)",
            lambda p: "—",
            _ref_mgd,
            digits=2,
            source="DM AEC dose.",
        )
    )

    def beta_published(p: str) -> str:
        mean, sd = CHEN_BETA_MEAN_SD[view_of[p]]
        return f"{mean:.2f} ± {sd:.2f} ({view_of[p].upper()})"

    parts.append(
        _acquisition_section(
            "DM power-law exponent β",
            _per_acquisition(ok, prefixes, "beta"),
            "β",
            beta_published,
            _ref_beta(sorted(set(view_of.values()))),
            digits=2,
            source="Real mammograms: Chen et al. 2012, mean ± 1 sd shaded.",
        )
    )
    return "\n".join(parts)


def _stage_times(ok: Sequence[dict]) -> str:
    """Mean seconds per ``time.*`` column over the ok patients, in first-seen order."""
    stages: list[str] = []
    for r in ok:
        stages += [k for k in r if k.startswith("time.") and k not in stages]
    body = []
    for k in stages:
        xs = _values(ok, k)
        if xs:
            body.append([k[len("time.") :], f"{np.mean(xs):.2f}", str(len(xs))])
    if not body:
        return '<p class="muted">no timings</p>'
    return _table(["stage", "mean (s)", "patients"], body, numeric=(1, 2))


def _failures(rows: Sequence[dict]) -> str:
    failed = [r for r in rows if r.get("status") == "failed"]
    if not failed:
        return '<p class="muted">none</p>'
    lines = ["<table><tr><th>id</th><th>error</th></tr>"]
    for r in failed:
        lines.append(
            f"<tr><td>{html.escape(str(r.get('id', '')))}</td>"
            f'<td><pre class="error">{html.escape(str(r.get("error") or ""))}'
            "</pre></td></tr>"
        )
    lines.append("</table>")
    return "\n".join(lines)


#: Thumbnails embedded in the page (~20 kB each); the rest are linked by path.
MAX_THUMBNAILS = 200


def _thumbnails(out: Path, rows: Sequence[dict]) -> str:
    figures, more = [], 0
    for r in rows:
        if len(figures) >= MAX_THUMBNAILS:
            more += 1
            continue
        pid = str(r.get("id", ""))
        path = out / PATIENTS / pid / "thumbnail.png"
        if not pid or not path.is_file():
            continue
        gf = _first(r, "measured.glandular_fraction", "subject.glandular_fraction")
        birads = r.get("subject.birads")
        caption = [
            pid,
            f"BI-RADS {birads}" if birads not in (None, "") else "BI-RADS —",
            "GF " + ("—" if gf is None else f"{100 * gf:.1f} %"),
        ]
        figures.append(
            f"<figure>{_img(path.read_bytes(), pid)}<figcaption>"
            + "<br>".join(html.escape(c) for c in caption)
            + "</figcaption></figure>"
        )
    if not figures:
        return '<p class="muted">no thumbnails</p>'
    tail = (
        f'<p class="muted">{more} more patients: patients/&lt;id&gt;/thumbnail.png</p>'
        if more
        else ""
    )
    return '<div class="grid">\n' + "\n".join(figures) + "\n</div>" + tail


def _header(spec: CohortSpec, rows: Sequence[dict]) -> str:
    status = [r.get("status") for r in rows]
    c = spec.cohort
    facts = [
        ("cohort", c.name),
        ("size", str(c.size)),
        ("seed", str(c.seed)),
        ("models", ", ".join(spec.compression.models)),
        ("views", ", ".join(spec.compression.views)),
        ("systems", ", ".join(spec.imaging.systems)),
        ("phantomgen", __version__),
    ]
    counts = [(s, str(status.count(s))) for s in ("ok", "failed", "pending")]
    facts_html = "".join(
        f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in facts
    )
    counts_html = "".join(f'<tr><th>{k}</th><td class="num">{v}</td></tr>' for k, v in counts)
    return (
        f"<h1>Cohort report: {html.escape(c.name)}</h1>\n"
        f'<div class="plot"><table>{facts_html}</table>'
        f'<table class="counts">{counts_html}</table></div>'
    )


# --------------------------------------------------------------------------- report


def write_report(out: Path, spec: CohortSpec, rows: list[dict]) -> Path:
    """Write the cohort's ``report.html`` (atomically) and return its path.

    One self-contained HTML file (no other files, no JavaScript, no network): a header
    (cohort name, size, seed, patient counts, software version); histograms of the ok
    patients' breast volume, glandular fraction, compressed thickness, paddle force (FE),
    MGD and DM β, each with the published population figure drawn on it and a "cohort vs
    published" table; the mean time per stage; the failed patients and their errors; and
    a grid of the patients' DM thumbnails.  The same rows and thumbnails give the same
    bytes.

    Parameters
    ----------
    out : Path
        The cohort folder; thumbnails are read from ``out/patients/<id>/thumbnail.png``
        (patients without one are left out of the grid).
    spec : CohortSpec
        The cohort's spec (name, size, seed and acquisitions).
    rows : list of dict
        The manifest rows (:func:`phantomgen.population.cohort.manifest_rows`). A missing,
        empty or non-numeric value is left out of its distribution; a distribution with no
        values says "no data".

    Returns
    -------
    Path
        ``out/report.html``.
    """
    out = Path(out)
    ok = [r for r in rows if r.get("status") == "ok"]
    body = [
        _header(spec, rows),
        f"<h2>Distributions (ok patients, n = {len(ok)})</h2>",
        _distributions(spec, ok),
        "<h2>Time per stage</h2>",
        _stage_times(ok),
        "<h2>Failed patients</h2>",
        _failures(rows),
        "<h2>DM thumbnails</h2>",
        _thumbnails(out, rows),
    ]
    page = (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{html.escape(spec.cohort.name)} – phantomgen cohort report</title>\n"
        f"<style>{_CSS}</style>\n</head>\n<body>\n" + "\n".join(body) + "\n</body>\n</html>\n"
    )
    return atomic_write_bytes(out / "report.html", page.encode("utf-8"))
