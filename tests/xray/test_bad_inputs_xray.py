"""Bad values through the x-ray side's public functions: named one-line errors, no tracebacks.

Each test fed its input to the code before these checks and got a traceback (AttributeError,
KeyError, TypeError, IndexError, MemoryError, a segmentation fault on a NaN vertex) or a
silently wrong result (an all-zero image, 116 mm through a 60 mm solid).
"""

import json
import math

import numpy as np
import pytest
import trimesh
from xray_fixtures import COARSE

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.geometry import (
    MAX_DETECTOR_GIB,
    GeometryError,
    SystemGeometry,
    View,
    read_view,
)
from phantomgen.core.phantom import CompressionState, Surface, SurfacePhantom
from phantomgen.xray.imaging import (
    ExposureSettings,
    ImagingError,
    imaging_views,
    simulate,
    simulate_bytes_per_pixel,
    write_images,
)
from phantomgen.xray.project import ProjectionError, path_lengths
from phantomgen.xray.systems import PRESETS, ImagingSystem, load_system


def slab(thickness=40.0):
    box = trimesh.creation.box(extents=(80.0, 120.0, thickness))
    state = CompressionState("simple", "CC", (0.0, 0.0, 1.0), -thickness / 2, thickness)
    surface = Surface("breast", box.vertices + [40.0, 0.0, 0.0], box.faces, "adipose", None)
    return SurfacePhantom((surface,), compression=state)


def sphere(radius=30.0, centre=(0.0, 0.0, 200.0), subdivisions=2):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices) + centre, np.asarray(m.faces, dtype=np.int64)


def square_view(n=81, pitch=1.0, sid=700.0):
    half = (n - 1) / 2 * pitch
    return View((0, 0, sid), (-half, -half, 0), (1, 0, 0), (0, 1, 0), (pitch, pitch), (n, n))


def one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text and isinstance(exc.value, PhantomgenError)
    return text


# --------------------------------------------------------------------------- 1. exposure


@pytest.mark.parametrize("mas", [-5, 0, math.nan, math.inf, -math.inf, 1e6, "5", True])
def test_bad_mas_is_refused_with_range_and_unit(mas):
    with pytest.raises(ImagingError, match="mas must be") as exc:
        ExposureSettings(mas=mas)
    text = one_line(exc)
    assert "mAs" in text and "1000" in text and repr(mas) in text


def test_sane_mas_values_are_accepted():
    assert ExposureSettings(mas=1000).mas == 1000
    assert ExposureSettings(mas=0.5).mas == 0.5
    assert ExposureSettings().mas is None  # AEC


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("aec_detector_kerma_ugy", -1.0),
        ("aec_detector_kerma_ugy", math.nan),
        ("dbt_dose_factor", 0.0),
        ("bin_kev", 0.3),
        ("bin_kev", 100.0),
        ("seed", -1),
        ("seed", 1.5),
        ("seed", "x"),
        ("noise", "no"),
    ],
)
def test_other_bad_exposure_settings_are_named(key, value):
    with pytest.raises(ImagingError, match=key) as exc:
        ExposureSettings(**{key: value})
    one_line(exc)


# --------------------------------------------------------------------------- 2. system TOML

TOP = 'name = "lab"\nmanufacturer = "Lab"\nmodel = "P1"\ndm_pixel_mm = 0.1\n'
GEO = (
    "[geometry]\nsource_to_detector_mm = 640.0\nsource_to_pivot_mm = 620.0\n"
    "pixel_mm = 0.1\narc_deg = 30.0\nn_views = 11\n"
)


@pytest.mark.parametrize(
    ("top", "geo", "key", "expected"),
    [
        (TOP + 'dm_spectrum = "W/Xx"\n', GEO, "dm_spectrum", "W/Rh"),
        (TOP + "dbt_spectrum = 3\n", GEO, "dbt_spectrum", "Mo/Rh"),
        (TOP, GEO.replace("n_views = 11", "n_views = 2.5"), "[geometry] n_views", "integer"),
        (TOP, GEO.replace("n_views = 11", "n_views = 0"), "[geometry] n_views", "integer"),
        (TOP, GEO.replace("n_views = 11", 'n_views = "11"'), "[geometry] n_views", "string"),
        (TOP, GEO.replace("640.0", '"640"'), "[geometry] source_to_detector_mm", "string"),
        (TOP, GEO.replace("620.0", "-620.0"), "[geometry] source_to_pivot_mm", "mm"),
        (TOP, GEO.replace("620.0", "700.0"), "[geometry] source_to_pivot_mm", "mm"),
        (TOP, GEO.replace("arc_deg = 30.0", "arc_deg = 400.0"), "[geometry] arc_deg", "deg"),
        (TOP, GEO.replace("arc_deg = 30.0", "arc_deg = nan"), "[geometry] arc_deg", "deg"),
        (TOP, GEO.replace("arc_deg = 30.0", "arc_deg = -30.0"), "[geometry] arc_deg", "deg"),
        (TOP, GEO + "detector_rotates = 1\n", "[geometry] detector_rotates", "true or false"),
        (TOP, GEO + "breast_support_gap_mm = -5\n", "[geometry] breast_support_gap_mm", "mm"),
        (TOP.replace("0.1", "1e-4"), GEO, "dm_pixel_mm", "10 µm to 5 mm"),
        (TOP.replace("0.1", '"0.1"'), GEO, "dm_pixel_mm", "string"),
        (TOP, GEO.replace("pixel_mm = 0.1", "pixel_mm = 50.0"), "[geometry] pixel_mm", "mm"),
        (TOP + "dm_kvp = 100\n", GEO, "dm_kvp", "kV"),
        (TOP + 'dbt_kvp = "29"\n', GEO, "dbt_kvp", "string"),
        (TOP + "dm_grid = 1\n", GEO, "dm_grid", "true or false"),
        (TOP + "focal_spot_mm = -0.3\n", GEO, "focal_spot_mm", "mm"),
        (TOP.replace('model = "P1"', "model = 7"), GEO, "model", "string"),
        (TOP.replace('model = "P1"\n', ""), GEO, "missing keys at top level", "model"),
        (TOP, GEO.replace("n_views = 11\n", ""), "missing keys at [geometry]", "n_views"),
        (TOP, "", "[geometry] table", "source_to_detector_mm"),
        (TOP + "geometry = 5\n", "", "[geometry] table", "5"),
    ],
)
def test_bad_system_toml_names_file_key_and_expectation(tmp_path, top, geo, key, expected):
    path = tmp_path / "mine.toml"
    path.write_text(top + geo)
    with pytest.raises(GeometryError) as exc:
        load_system(path)
    text = one_line(exc)
    assert str(path) in text and key in text and expected in text, text


def test_system_files_that_cannot_be_read(tmp_path):
    with pytest.raises(GeometryError, match="no such TOML file"):
        load_system(tmp_path / "nope.toml")
    with pytest.raises(GeometryError, match="is a directory"):
        load_system(tmp_path)
    with pytest.raises(GeometryError, match="no system given"):
        load_system("")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(GeometryError, match="not valid TOML") as exc:
        load_system(bad)
    assert str(bad) in one_line(exc)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(GeometryError, match="UTF-8"):
        load_system(binary)


def test_presets_and_a_good_toml_still_load(tmp_path):
    for name in PRESETS:
        assert load_system(name) is PRESETS[name]
    path = tmp_path / "mine.toml"
    path.write_text(TOP + 'dm_spectrum = "Mo/Rh"\n' + GEO + "detector_rotates = true\n")
    s = load_system(path)
    assert s.dm_spectrum == "Mo/Rh" and s.geometry.detector_rotates and s.geometry.n_views == 11


def test_system_dataclasses_check_their_fields():
    with pytest.raises(GeometryError, match="dm_spectrum"):
        ImagingSystem("x", "m", "p", COARSE.geometry, dm_pixel_mm=1.0, dm_spectrum="W/Xx")
    with pytest.raises(GeometryError, match="n_views"):
        SystemGeometry("x", 650.0, 600.0, 1.0, 30.0, 2.5)
    with pytest.raises(GeometryError, match="source_to_detector_mm"):
        SystemGeometry("x", math.inf, 600.0, 1.0, 30.0, 3)


# --------------------------------------------------------------------------- 3. sizes


@pytest.mark.parametrize("pixel_mm", [1e-4, 0.005, 6.0, 50.0, math.nan])
def test_pixel_outside_10um_to_5mm_is_refused_where_the_geometry_is_built(pixel_mm):
    with pytest.raises(GeometryError, match="pixel_mm") as exc:
        SystemGeometry("x", 650.0, 600.0, pixel_mm, 30.0, 3)
    assert "10 µm to 5 mm" in one_line(exc)
    with pytest.raises(GeometryError, match="dm_pixel_mm"):
        ImagingSystem("x", "m", "p", COARSE.geometry, dm_pixel_mm=pixel_mm)


def test_a_detector_too_large_for_memory_is_refused_before_allocating():
    bounds = np.array([[0.0, -1e5, -20.0], [1e5, 1e5, 20.0]])  # a phantom in µm, say
    with pytest.raises(ImagingError, match="GiB") as exc:
        imaging_views(bounds, COARSE, "dm")
    text = one_line(exc)
    assert f"{MAX_DETECTOR_GIB:g} GiB limit" in text and "the breast spans" in text


def test_every_preset_fits_the_limit_with_margin_on_a_full_field():
    """A 24 × 30 cm, 90 mm breast (beyond a clinical detector) on every preset, both modes."""
    bounds = np.array([[0.0, -150.0, -45.0], [240.0, 150.0, 45.0]])
    for system in PRESETS.values():
        for mode in ("dm", "dbt"):
            views = imaging_views(bounds, system, mode, n_surfaces=5)
            rows, cols = views[0].shape
            gib = rows * cols * simulate_bytes_per_pixel(len(views), 5) / 2**30
            assert gib < MAX_DETECTOR_GIB / 2, (system.name, mode, gib)


def test_path_lengths_refuses_a_huge_or_absurd_user_view(tmp_path):
    v, f = sphere()
    doc = square_view().to_dict()
    path = tmp_path / "view.json"
    path.write_text(json.dumps({**doc, "shape": [200_000, 200_000]}))
    with pytest.raises(ProjectionError, match="GiB") as exc:
        path_lengths(v, f, read_view(path))
    assert "200000 × 200000" in one_line(exc)
    path.write_text(json.dumps({**doc, "pixel_mm": [1e-4, 1e-4]}))
    with pytest.raises(ProjectionError, match="pixel_mm") as exc:
        path_lengths(v, f, read_view(path))
    assert "10 µm to 5 mm" in one_line(exc)


@pytest.mark.parametrize(
    "text",
    [
        "[1, 2]",
        '{"shape": [10, 10]}',
        None,  # a directory
    ],
)
def test_read_view_names_unreadable_files(tmp_path, text):
    path = tmp_path / "view.json"
    if text is None:
        path.mkdir()
    else:
        path.write_text(text)
    with pytest.raises(GeometryError) as exc:
        read_view(path)
    assert str(path) in one_line(exc)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("shape", [10**30, 5]),
        ("shape", [True, True]),
        ("shape", [1e30, 5]),
        ("pixel_mm", ["a", 1]),
        ("source_mm", "abc"),
    ],
)
def test_read_view_bad_values(tmp_path, key, value):
    path = tmp_path / "view.json"
    path.write_text(json.dumps({**square_view().to_dict(), key: value}))
    with pytest.raises(GeometryError, match=key) as exc:
        read_view(path)
    one_line(exc)


def test_read_view_infinite_shape(tmp_path):
    path = tmp_path / "view.json"
    doc = json.dumps(square_view().to_dict()).replace('"shape": [81, 81]', '"shape": [Infinity, 5]')
    path.write_text(doc)
    with pytest.raises(GeometryError, match="shape"):
        read_view(path)


# --------------------------------------------------------------------------- 4. meshes


def test_nan_vertex_is_named():
    v, f = sphere()
    v[17] = np.nan
    with pytest.raises(ProjectionError, match="vertex 17 is NaN") as exc:
        path_lengths(v, f, square_view())
    one_line(exc)
    with pytest.raises(ProjectionError, match="vertex 17 is NaN"):  # also without the check
        path_lengths(v, f, square_view(), check=False)
    v[17, 0] = np.inf
    v[17, 1:] = 0.0
    with pytest.raises(ProjectionError, match="vertex 17 is infinite"):
        path_lengths(v, f, square_view(), check=False)


def test_out_of_range_face_is_named():
    v, f = sphere()
    f[3, 1] = 1200
    with pytest.raises(
        ProjectionError, match="face 3 refers to vertex 1200 but the mesh has 162 vertices"
    ):
        path_lengths(v, f, square_view(), check=False)
    f[3, 1] = -1
    with pytest.raises(ProjectionError, match="face 3 refers to vertex -1"):
        path_lengths(v, f, square_view())


def test_self_intersecting_mesh_is_refused():
    """Two overlapping spheres as one mesh: ~120 mm "inside" along a 61 mm chord."""
    a, fa = sphere(30.0, (0.0, 0.0, 200.0))
    b, fb = sphere(30.0, (0.0, 0.0, 201.0))
    v, f = np.vstack([a, b]), np.vstack([fa, fb + len(a)])
    unchecked = path_lengths(v, f, square_view(), check=False)
    assert unchecked.max() > 100.0  # what the check prevents
    with pytest.raises(ProjectionError, match="self-intersecting") as exc:
        path_lengths(v, f, square_view())
    one_line(exc)


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "empty"),
        ("sphere", "float faces", "integer vertex indices"),
        ("sphere", "str faces", "numbers"),
        ("sphere", None, "numbers"),
        ("2d", "sphere", r"\(n, 3\)"),
        ("sphere", "4 columns", r"\(m, 3\)"),
        ([[0, 0, 1], [1, 0], [0, 1, 1]], "sphere", "vertices"),
    ],
)
def test_malformed_mesh_arrays_are_named(vertices, faces, message):
    v, f = sphere()
    vertices = (
        {"sphere": v, "2d": v[:, :2]}.get(vertices, vertices)
        if isinstance(vertices, str)
        else vertices
    )
    if isinstance(faces, str):
        faces = {
            "sphere": f,
            "float faces": f + 0.5,
            "str faces": f.astype(str),
            "4 columns": np.c_[f, f[:, 0]],
        }[faces]
    with pytest.raises(ProjectionError, match=message) as exc:
        path_lengths(vertices, faces, square_view())
    one_line(exc)


def test_integral_float_faces_and_stl_triangle_soups_project_as_before():
    v, f = sphere()
    ref = path_lengths(v, f, square_view())
    np.testing.assert_array_equal(path_lengths(v, f.astype(float), square_view()), ref)
    soup_v = v[f].reshape(-1, 3)  # STL: every triangle with its own three vertices
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    np.testing.assert_array_equal(path_lengths(soup_v, soup_f, square_view()), ref)


def test_wrong_argument_types_to_path_lengths():
    v, f = sphere()
    with pytest.raises(ProjectionError, match="View"):
        path_lengths(v, f, None)
    with pytest.raises(ProjectionError, match="max_pairs"):
        path_lengths(v, f, square_view(), max_pairs=0)


# --------------------------------------------------------------------------- 5. simulate, files


def test_simulate_and_views_name_wrong_arguments():
    with pytest.raises(ImagingError, match="ImagingSystem"):
        simulate(slab(), "siemens-mammomat-inspiration", "dm")
    with pytest.raises(ImagingError, match="SurfacePhantom"):
        simulate("phantom/", COARSE, "dm")
    with pytest.raises(ImagingError, match="ExposureSettings"):
        simulate(slab(), COARSE, "dm", {"mas": 10})
    with pytest.raises(ImagingError, match="mode"):
        imaging_views(np.array([[0, 0, 0], [1, 1, 1.0]]), COARSE, "ct")
    with pytest.raises(GeometryError, match="bounds_mm"):
        imaging_views(np.array([[0, 0, 0], [np.nan, 1, 1]]), COARSE, "dm")


def test_write_images_checks_its_arguments_before_writing(tmp_path):
    views, record = [object()], {}  # checked before the views and the record are read
    for kwargs, message in (
        ({"laterality": "X"}, "laterality"),
        ({"laterality": None}, "laterality"),
        ({"subject_id": 5}, "subject_id"),
    ):
        with pytest.raises(ImagingError, match=message):
            write_images(views, record, COARSE, tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists()
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(ImagingError, match="not a folder"):
        write_images(views, record, COARSE, a_file)
    with pytest.raises(ImagingError, match="no views"):
        write_images([], record, COARSE, tmp_path / "out")


# --------------------------------------------------------------------------- 6. timings


def test_records_are_equal_apart_from_the_timings_block():
    settings = ExposureSettings(seed=3)
    views_a, a = simulate(slab(), COARSE, "dbt", settings)
    views_b, b = simulate(slab(), COARSE, "dbt", settings)
    ta, tb = a.pop("timings"), b.pop("timings")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    for t in (ta, tb):
        assert set(t) == {"total_s", "views_s"} and len(t["views_s"]) == len(views_a) == 3
        assert t["total_s"] >= sum(t["views_s"]) > 0
    assert "wall_time_s" not in a and not any("time" in k for v in views_a for k in v.info)
    np.testing.assert_array_equal(views_a[1].raw_adu, views_b[1].raw_adu)


def test_a_bad_surface_is_named_in_simulate():
    box = trimesh.creation.box(extents=(80.0, 120.0, 40.0))
    state = CompressionState("simple", "CC", (0.0, 0.0, 1.0), -20.0, 40.0)
    inward = Surface("breast", box.vertices + [40.0, 0.0, 0.0], box.faces[:, ::-1], "adipose", None)
    with pytest.raises(ProjectionError, match="surface 'breast'.*inward") as exc:
        simulate(SurfacePhantom((inward,), compression=state), COARSE, "dm")
    one_line(exc)


@pytest.mark.parametrize(
    ("key", "value"), [("swank", "x"), ("pixel_mm", "0.1"), ("bits", 14.5), ("offset_adu", None)]
)
def test_detector_model_fields_of_the_wrong_type_are_named(key, value):
    from phantomgen.xray.detector import DetectorError, DetectorModel

    with pytest.raises(DetectorError, match=key):
        DetectorModel(**{key: value})
