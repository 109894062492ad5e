"""phantomgen run's orchestration on a small analytic subject (fast)."""

import json

import numpy as np
import pytest

from phantomgen.core.geometry import SystemGeometry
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
    assert cc_breast.max() > 35.0  # about the compressed thickness, slightly oblique rays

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
            if name.suffix == ".json":  # records: equal but for their wall times
                a, b = ({**json.loads(x), "wall_time_s": 0} for x in (a, b))
            assert a == b, name


def test_projection_matches_direct_call(tmp_path, nested_phantom, config):
    doc = run(tmp_path, lambda: nested_phantom, {"kind": "test"}, config)
    from phantomgen.core.folder import read_phantom
    from phantomgen.core.geometry import View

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


@pytest.mark.slow
def test_fe_is_the_default_and_resumes(tmp_path):
    import trimesh

    from phantomgen.compress.fe import FEOptions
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
    assert state["force_n"] > 0 and state["contact_area_mm2"] > 0
    assert (tmp_path / "compressed" / "fe_mesh.vtu").is_file()
    mtime = (tmp_path / "compressed" / "compression.json").stat().st_mtime_ns
    run(tmp_path, lambda: box, {"kind": "test"}, cfg)  # FE reused
    assert (tmp_path / "compressed" / "compression.json").stat().st_mtime_ns == mtime
