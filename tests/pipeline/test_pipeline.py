"""phantomgen run's orchestration on a small analytic subject (fast)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from phantomgen.core.geometry import SystemGeometry, View
from phantomgen.pipeline.run import RunConfig, run
from phantomgen.xray.project import path_lengths
from phantomgen.xray.systems import ImagingSystem

COARSE = SystemGeometry("coarse-test", 650.0, 600.0, 1.0, 50.0, 5)
COARSE_IMAGING = ImagingSystem("coarse-test", "phantomgen", "test", COARSE, dm_pixel_mm=1.0)


@pytest.fixture
def config():
    return RunConfig(
        compression="simple", thickness_mm=40.0, dbt_binning=2, imaging=COARSE_IMAGING
    )


def test_run_writes_everything_and_resumes(tmp_path, nested_phantom, config):
    calls = []

    def subject():
        calls.append(1)
        return nested_phantom

    record = {"kind": "test", "seed": 1}
    doc = run(tmp_path, subject, record, config)
    assert len(calls) == 1
    assert len(doc["projections"]) == 1 + 5
    assert doc["compression"]["thickness_reached_mm"] == pytest.approx(40.0)
    assert doc["compression"]["max_abs_relative_volume_change"] < 1e-3
    saved = json.loads((tmp_path / "run.json").read_text())
    assert saved["parameters"]["subject"] == record
    assert (tmp_path / "compressed" / "compression.json").is_file()

    with np.load(tmp_path / "projections" / "dm.npz") as z:
        meta = json.loads(str(z["meta"]))
        assert meta["surfaces"] == ["breast", "interior", "fgt25"]
        cc_breast = z["breast"].copy()
    assert cc_breast.dtype == np.float32
    # Closed form: the simple model maps the (60, 50, 40) mm ellipsoid centred at x = 60 to
    # one of semi-axes (60/√r, 50/√r, 40 r), r = 40/80, centre x = 60/√r; its longest chord
    # along the DM view's pixel rays is 40.37 mm (rays ~8° oblique). The tessellated
    # surface lies inside the ellipsoid: measured 6e-4 short, within 2e-3 as in test_project.
    r = 40.0 / 80.0
    axes = np.array([60.0 / np.sqrt(r), 50.0 / np.sqrt(r), 40.0 * r])
    centre = np.array([60.0 / np.sqrt(r), 0.0, 0.0])
    view = View.from_dict(meta["view"])
    s = (np.array(view.source_mm) - centre) / axes
    d = (view.pixel_centres() - centre) / axes - s
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    disc = (d @ s) ** 2 - (s @ s - 1)
    chord = 2 * np.sqrt(np.maximum(disc, 0)) * np.linalg.norm(d * axes, axis=-1)
    assert cc_breast.max() == pytest.approx(chord.max(), rel=2e-3)

    assert (tmp_path / "images" / "dm_for_processing.dcm").is_file()
    assert (tmp_path / "images" / "dm.png").is_file()
    assert len(list((tmp_path / "images" / "dbt").glob("*_for_processing.dcm"))) == 5
    assert doc["images"]["dbt"]["views"] == 5 and doc["images"]["dm"]["total_mas"] > 0
    assert doc["compression"]["state"]["view"] == "CC"
    assert doc["parameters"]["compression"] == "simple"

    def stamps():
        return {
            p: p.stat().st_mtime_ns
            for p in tmp_path.rglob("*")
            if p.is_file() and p.name != "run.json" and "compressed" not in p.parts
        }

    mtimes = stamps()
    run(tmp_path, subject, record, config)  # everything current: nothing recomputed
    assert len(calls) == 1
    assert mtimes == stamps()

    (tmp_path / "projections" / "dbt_03.npz").write_bytes(b"damaged")
    run(tmp_path, subject, record, config)  # a damaged view is recomputed, others kept
    with np.load(tmp_path / "projections" / "dbt_03.npz") as z:
        assert z["breast"].shape == tuple(doc["projections"][4]["shape"])


def test_same_inputs_same_bytes(tmp_path, nested_phantom, config):
    run(tmp_path / "a", lambda: nested_phantom, {"kind": "test"}, config)
    run(tmp_path / "b", lambda: nested_phantom, {"kind": "test"}, config)
    for sub in ("projections", "compressed", "subject", "images"):
        files = sorted(
            p.relative_to(tmp_path / "a") for p in (tmp_path / "a" / sub).rglob("*") if p.is_file()
        )
        assert files
        for name in files:
            a, b = ((tmp_path / d / name).read_bytes() for d in "ab")
            if name.suffix == ".json":  # records: every time in one "timings" block
                a, b = (_untimed(json.loads(x)) for x in (a, b))
            assert a == b, name
    a, b = (_untimed(json.loads((tmp_path / d / "run.json").read_text())) for d in "ab")
    assert a == b


def _untimed(record: dict) -> dict:
    """A record without its top-level ``timings``; no other key may hold a time."""
    assert not _time_keys(record, top=True), _time_keys(record, top=True)
    return {k: v for k, v in record.items() if k != "timings"}


def _time_keys(doc, top=False) -> list[str]:
    if isinstance(doc, dict):
        found = [k for k in doc if k.endswith("time_s") or (k == "timings" and not top)]
        return found + [
            k2 for k, v in doc.items() if not (top and k == "timings") for k2 in _time_keys(v)
        ]
    if isinstance(doc, list):
        return [k for v in doc for k in _time_keys(v)]
    return []


def test_projection_matches_direct_call(tmp_path, nested_phantom, config):
    doc = run(tmp_path, lambda: nested_phantom, {"kind": "test"}, config)
    from phantomgen.core.folder import read_phantom

    compressed = read_phantom(tmp_path / "compressed")
    with np.load(tmp_path / "projections" / "dbt_00.npz") as z:
        view = View.from_dict(json.loads(str(z["meta"]))["view"])
        stored = z["fgt25"].copy()
    direct = path_lengths(
        compressed.surface("fgt25").vertices, compressed.surface("fgt25").faces, view
    )
    np.testing.assert_array_equal(stored, direct)
    assert doc["projections"][1]["angle_deg"] == pytest.approx(-25.0)


def test_images_come_from_the_saved_path_lengths(tmp_path, nested_phantom, config, monkeypatch):
    """One projection pass: the imaging chain never projects again."""
    import phantomgen.xray.imaging as imaging

    def no_projection(*args, **kwargs):
        raise AssertionError("the imaging chain projected again")

    monkeypatch.setattr(imaging, "stacked_path_lengths", no_projection)
    doc = run(tmp_path, lambda: nested_phantom, {"kind": "test"}, config)
    assert doc["images"]["dm"]["views"] == 1 and doc["images"]["dbt"]["views"] == 5


def test_mlo_and_no_dbt(tmp_path, nested_phantom):
    import pydicom

    cfg = RunConfig(
        compression="simple", thickness_mm=40.0, view="mlo", dbt=False, imaging=COARSE_IMAGING
    )
    doc = run(tmp_path, lambda: nested_phantom, {"kind": "test"}, cfg)
    assert set(doc["images"]) == {"dm"} and len(doc["projections"]) == 1
    ds = pydicom.dcmread(tmp_path / "images" / "dm_for_processing.dcm")
    assert ds.ViewPosition == "MLO"
    assert float(ds.BodyPartThickness) == pytest.approx(40.0)
    assert doc["compression"]["state"]["angle_deg"] == 45.0


def test_bad_settings_are_named():
    from phantomgen.pipeline.run import RunConfigError

    with pytest.raises(RunConfigError, match="no force"):
        RunConfig(compression="simple", thickness_mm=None, force_n=100.0)
    with pytest.raises(RunConfigError, match="exactly one"):
        RunConfig(thickness_mm=None)
    with pytest.raises(RunConfigError, match="view"):
        RunConfig(view="ml")


def _uncoupled_closed_form(s, mu, kappa):
    """Lateral stretch t and nominal stress P (kPa) of the uncoupled neo-Hookean between
    frictionless plates: F = diag(t, t, s), ∂W/∂t = 0, P = ∂W/∂s."""
    from scipy.optimize import brentq

    def d_w(t):
        j, i1 = t * t * s, 2 * t * t + s * s
        dt = mu / 2 * (-4 / 3 * j ** (-5 / 3) * t * s * i1 + 4 * t * j ** (-2 / 3))
        ds = mu / 2 * (-2 / 3 * j ** (-5 / 3) * t * t * i1 + 2 * s * j ** (-2 / 3))
        return dt + kappa * (j - 1) * 2 * t * s, ds + kappa * (j - 1) * t * t

    t = brentq(lambda t: d_w(t)[0], 1.0, 3.0, xtol=1e-14)
    return t, d_w(t)[1]


@pytest.mark.slow
def test_fe_is_the_default_and_resumes(tmp_path):
    import trimesh

    from phantomgen.compress.fe import FEOptions
    from phantomgen.compress.tissue_mechanics import load_mechanics
    from phantomgen.core.phantom import Surface, SurfacePhantom

    m = trimesh.creation.box(extents=(50.0, 50.0, 50.0)).subdivide().subdivide()
    box = SurfacePhantom(
        (Surface("breast", m.vertices + [25.0, 0.0, 0.0], m.faces, "adipose", None),)
    )

    cfg = RunConfig(
        thickness_mm=40.0,
        dbt=False,
        imaging=COARSE_IMAGING,
        fe=FEOptions(thickness_mm=1.0, target_tets=3000),
    )
    assert cfg.compression == "fe"
    doc = run(tmp_path, lambda: box, {"kind": "test"}, cfg)
    state = doc["compression"]["state"]
    assert state["model"] == "fe" and state["thickness_mm"] == 40.0
    # One tissue between frictionless plates, the wall sliding: homogeneous F = diag(t, t, s),
    # s = 40/50, of the shipped uncoupled law W = μ/2 (J^(-2/3) I₁ - 3) + κ/2 (J - 1)² with
    # σ_xx = 0 (closed form; measured to 3e-11 in force, 1e-14 in area, asserted as in
    # test_compress_fe's homogeneous box)
    fat = load_mechanics().tissues["adipose"]
    t, P = _uncoupled_closed_form(0.8, fat.mu_kpa, fat.kappa_kpa)
    assert state["force_n"] == pytest.approx(-P * 50 * 50 / 1000, rel=2e-3)  # kPa mm² -> N
    assert state["contact_area_mm2"] == pytest.approx((50 * t) ** 2, rel=1e-3)
    assert (tmp_path / "compressed" / "fe_mesh.vtu").is_file()
    mtime = (tmp_path / "compressed" / "compression.json").stat().st_mtime_ns
    run(tmp_path, lambda: box, {"kind": "test"}, cfg)  # FE reused
    assert (tmp_path / "compressed" / "compression.json").stat().st_mtime_ns == mtime


def _check_truth(out, doc):
    """Every truth box holds the lesion's footprint in the saved path lengths, every view."""
    truth = json.loads((out / "images" / "truth.json").read_text())
    assert doc["lesions"]["truth"] == "images/truth.json"
    for entry in truth["lesions"]:
        views = [("dm.npz", entry["dm_boxes"])] + [
            (f"dbt_{b['view']:02d}.npz", b) for b in entry.get("dbt_boxes", [])
        ]
        for name, b in views:
            with np.load(out / "projections" / name) as z:
                foot = sum(z[n] for n in entry["surfaces"]) > 0
            rows, cols = np.nonzero(foot)
            assert rows.size > 0
            c0, r0, c1, r1 = b["box"]
            assert cols.min() >= c0 and cols.max() <= c1 and rows.min() >= r0 and rows.max() <= r1
    return truth


@pytest.mark.slow
def test_a_run_with_a_lesion_has_truth_and_a_lesion_absent_twin(tmp_path, gland_phantom):
    from phantomgen.subject.lesions import LesionSpec

    config = RunConfig(
        compression="simple",
        thickness_mm=40.0,
        imaging=COARSE_IMAGING,
        lesions=(LesionSpec("circumscribed", 5.0),),
        lesion_seed=2,
    )
    doc = run(tmp_path, lambda: gland_phantom, {"kind": "test"}, config)
    truth = _check_truth(tmp_path, doc)
    (mass,) = truth["lesions"]
    before, after = mass["before_compression"], mass["after_compression"]
    # the simple model preserves volume and moves the lesion with the tissue
    assert after["volume_mm3"] == pytest.approx(before["volume_mm3"], rel=1e-3)
    assert after["centre_mm"] != before["centre_mm"]
    assert len(mass["dbt_boxes"]) == 5
    # the twin: same exposure, same noise seed; the images differ only where the lesion is
    present = json.loads((tmp_path / "images" / "dm.json").read_text())
    absent = json.loads((tmp_path / "images_lesion_absent" / "dm.json").read_text())
    assert absent["total_mas"] == present["total_mas"] and absent["settings"]["seed"] == 0
    from PIL import Image

    a = np.asarray(Image.open(tmp_path / "images_lesion_absent" / "dm_raw.tif"), float)
    p = np.asarray(Image.open(tmp_path / "images" / "dm_raw.tif"), float)
    c0, r0, c1, r1 = mass["dm_boxes"]["box"]
    inside = np.zeros(a.shape, bool)
    inside[r0 : r1 + 1, c0 : c1 + 1] = True
    assert (a - p)[inside].mean() > 0  # the mass attenuates more than the gland it replaced
    # a 1.06 g/cm3 mass replacing 75-100 % gland: a faint but positive signal
    assert mass["sdnr_dm"]["signal_adu"] > 0 and mass["sdnr_dm"]["sdnr"] > 0
    assert doc["lesions"]["sdnr_dm"] == [mass["sdnr_dm"]["sdnr"]]
    # another lesion seed: the lesioned subject and its compression are made again
    stamp = (tmp_path / "compressed" / ".digest").read_text()
    run(tmp_path, lambda: gland_phantom, {"kind": "test"}, replace(config, lesion_seed=3))
    assert (tmp_path / "compressed" / ".digest").read_text() != stamp
    moved = json.loads((tmp_path / "images" / "truth.json").read_text())["lesions"][0]
    assert moved["before_compression"]["centre_mm"] != before["centre_mm"]


@pytest.mark.slow
def test_lesions_after_compression_in_mlo(tmp_path, gland_phantom):
    from phantomgen.subject.lesions import LesionSpec

    config = RunConfig(
        compression="simple",
        thickness_mm=40.0,
        view="mlo",
        # 0.1 mm pixels: a 50-150 um speck shadows a few pixel centres
        imaging=ImagingSystem("fine-test", "phantomgen", "test", COARSE, dm_pixel_mm=0.1),
        dbt=False,
        lesions=(LesionSpec("circumscribed", 4.0), LesionSpec("cluster", 5)),
        lesion_stage="after",
        lesion_absent=False,
    )
    doc = run(tmp_path, lambda: gland_phantom, {"kind": "test"}, config)
    truth = _check_truth(tmp_path, doc)
    assert [e["before_compression"] for e in truth["lesions"]] == [None, None]
    assert truth["lesions"][1]["after_compression"]["files"][0].startswith("lesions/")
    assert not (tmp_path / "images_lesion_absent").exists()


@pytest.mark.slow
def test_fe_carries_a_lesion_and_its_boxes_hold_in_every_view(tmp_path):
    # MLO here (FE CC on six template breasts: benchmarks/lesions.py "grid")
    view = "mlo"
    import manifold3d as m3

    from phantomgen.compress.fe import FEOptions
    from phantomgen.core.phantom import Surface, SurfacePhantom

    def half(axes, cut):  # a half ellipsoid on the chest wall x = 0 (cut at x = cut)
        m = m3.Manifold.sphere(1.0, 48).scale(axes).trim_by_plane((1.0, 0.0, 0.0), cut)
        mesh = m.to_mesh64()
        return np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts, np.int64)

    def ell(axes, centre):
        m = m3.Manifold.sphere(1.0, 32).scale(axes).translate(centre).to_mesh64()
        return np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts, np.int64)

    gland_phantom = SurfacePhantom(
        (
            Surface("breast", *half((70.0, 50.0, 40.0), 0.0), "skin", None),
            Surface("interior", *half((68.0, 48.0, 38.0), 0.5), "adipose", "breast"),
            Surface("fgt25", *ell((25.0, 20.0, 15.0), (35.0, 0.0, 0.0)), "fgt25", "interior"),
            Surface("fgt75", *ell((12.0, 10.0, 8.0), (37.0, 3.0, 0.0)), "fgt75", "fgt25"),
        )
    )
    from phantomgen.core.folder import read_phantom
    from phantomgen.core.lesions import lesion_pair
    from phantomgen.core.meshcheck import surface_problems, surfaces_intersect
    from phantomgen.subject.lesions import LesionSpec

    config = RunConfig(
        thickness_mm=45.0,
        view=view,
        imaging=COARSE_IMAGING,
        dbt=False,
        lesions=(LesionSpec("circumscribed", 5.0, centre_mm=(37.0, 3.0, 5.0)),),
        lesion_absent=False,
        fe=FEOptions(thickness_mm=1.0, target_tets=1200),
    )
    doc = run(tmp_path, lambda: gland_phantom, {"kind": "test"}, config)
    _check_truth(tmp_path, doc)
    # the carried lesion: valid, inside its parent, crossing no tissue surface
    present, _, _ = lesion_pair(read_phantom(tmp_path / "compressed"))
    lesion = present.surface("lesion_00")
    assert surface_problems(lesion.vertices, lesion.faces) == []
    for s in present.surfaces:
        if s.name != "lesion_00":
            assert len(surfaces_intersect(lesion.vertices, lesion.faces, s.vertices, s.faces)) == 0
    from phantomgen.core.meshcheck import points_inside

    parent = present.surface(lesion.parent)
    assert points_inside(parent.vertices, parent.faces, lesion.vertices).all()
