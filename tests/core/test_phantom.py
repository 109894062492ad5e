"""The phantom folder format: round trip, determinism, and clear errors for bad files."""

import json

import numpy as np
import pytest

from phantomgen.core.folder import read_phantom, write_phantom
from phantomgen.core.phantom import LabelVolume, PhantomFormatError, Surface, SurfacePhantom


def with_labels(phantom):
    labels = np.zeros((4, 5, 6), dtype=np.uint8)
    labels[1:3, 1:4, 2:5] = 2
    labels[2, 2, 3] = 5
    lv = LabelVolume(labels, (0.5, 0.25, 0.25), (1.0, -2.0, 3.0))
    return SurfacePhantom(phantom.surfaces, lv, phantom.provenance)


def test_round_trip_is_exact_and_deterministic(tmp_path, nested_phantom):
    phantom = with_labels(nested_phantom)
    write_phantom(phantom, tmp_path / "a")
    write_phantom(phantom, tmp_path / "b")
    back = read_phantom(tmp_path / "a")
    assert [s.name for s in back.surfaces] == ["breast", "interior", "fgt25"]
    for s0, s1 in zip(phantom.surfaces, back.surfaces, strict=True):
        np.testing.assert_array_equal(s0.vertices, s1.vertices)  # float64 PLY: bit-exact
        np.testing.assert_array_equal(s0.faces, s1.faces)
        assert (s0.material, s0.parent) == (s1.material, s1.parent)
    np.testing.assert_array_equal(back.label_volume.labels, phantom.label_volume.labels)
    assert back.label_volume.spacing_mm == (0.5, 0.25, 0.25)
    assert back.label_volume.origin_mm == (1.0, -2.0, 3.0)
    assert back.provenance == {"kind": "test"}
    for name in ("phantom.json", "breast.ply", "fgt25.ply", "labels.nrrd"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert not list((tmp_path / "a").glob("*.tmp"))


def test_open_surface_error_names_file_and_surface(tmp_path, nested_phantom):
    s = nested_phantom.surface("fgt25")
    broken = Surface(s.name, s.vertices, s.faces[1:], s.material, s.parent)
    phantom = SurfacePhantom((*nested_phantom.surfaces[:2], broken))
    write_phantom(phantom, tmp_path)
    with pytest.raises(PhantomFormatError) as err:
        read_phantom(tmp_path)
    msg = str(err.value)
    assert "fgt25" in msg and "fgt25.ply" in msg and "closed" in msg


def test_inverted_surface_is_reported(tmp_path, nested_phantom):
    s = nested_phantom.surface("breast")
    flipped = Surface(s.name, s.vertices, s.faces[:, ::-1], s.material, None)
    write_phantom(SurfacePhantom((flipped,)), tmp_path)
    with pytest.raises(PhantomFormatError, match="inward"):
        read_phantom(tmp_path)


def test_child_outside_parent_is_reported(tmp_path, nested_phantom):
    outer, inner, gland = nested_phantom.surfaces
    escaped = gland.with_vertices(gland.vertices + [45.0, 0, 0])  # pokes through the skin
    write_phantom(SurfacePhantom((outer, inner, escaped)), tmp_path)
    with pytest.raises(PhantomFormatError) as err:
        read_phantom(tmp_path)
    assert "fgt25" in str(err.value) and "interior" in str(err.value)


def test_missing_and_corrupt_files(tmp_path, nested_phantom):
    with pytest.raises(PhantomFormatError, match="not found"):
        read_phantom(tmp_path / "nowhere")
    write_phantom(nested_phantom, tmp_path)
    (tmp_path / "interior.ply").unlink()
    with pytest.raises(PhantomFormatError, match="interior.ply"):
        read_phantom(tmp_path)
    (tmp_path / "interior.ply").write_bytes(b"ply\nformat garbage\n")
    with pytest.raises(PhantomFormatError, match="interior.ply"):
        read_phantom(tmp_path)
    (tmp_path / "phantom.json").write_text("{ not json")
    with pytest.raises(PhantomFormatError, match="JSON"):
        read_phantom(tmp_path)
    doc = {"format": "something-else", "surfaces": []}
    (tmp_path / "phantom.json").write_text(json.dumps(doc))
    with pytest.raises(PhantomFormatError, match="format"):
        read_phantom(tmp_path)


def test_bad_in_memory_data():
    v = np.zeros((3, 3))
    with pytest.raises(PhantomFormatError, match="NaN"):
        Surface("s", np.full((3, 3), np.nan), [[0, 1, 2]], "skin")
    with pytest.raises(PhantomFormatError, match="out of range"):
        Surface("s", v, [[0, 1, 3]], "skin")
    with pytest.raises(PhantomFormatError, match="before it"):
        SurfacePhantom((Surface("a", v, [[0, 1, 2]], "x", parent="b"),))
    with pytest.raises(PhantomFormatError, match="spacing"):
        LabelVolume(np.zeros((2, 2, 2)), (0, 1, 1))


def test_atomic_writes_get_ordinary_permissions(tmp_path):
    import os

    from phantomgen.core.atomic import atomic_write_bytes

    mask = os.umask(0o022)
    try:
        path = atomic_write_bytes(tmp_path / "a.bin", b"x")
    finally:
        os.umask(mask)
    assert path.read_bytes() == b"x"
    assert (path.stat().st_mode & 0o777) == 0o644  # not the temporary file's 0600


def test_compressed_state_round_trips_and_bad_entries_are_named(tmp_path, nested_phantom):
    import json

    from phantomgen.core.phantom import CompressionState, PhantomFormatError

    th = np.deg2rad(45.0)
    state = CompressionState(
        "fe", "mlo", (0.0, np.sin(th), np.cos(th)), -12.5, 50.0, 45.0, 95.5, 12000.0
    )
    assert state.view == "MLO" and state.paddle_mm == pytest.approx(37.5)
    ph = SurfacePhantom(nested_phantom.surfaces, None, {"k": 1}, state)
    write_phantom(ph, tmp_path / "p")
    back = read_phantom(tmp_path / "p", validate=False)
    assert back.compression == state
    assert read_phantom(tmp_path / "p", validate=False).provenance == {"k": 1}
    write_phantom(nested_phantom, tmp_path / "u")
    assert read_phantom(tmp_path / "u", validate=False).compression is None

    doc = json.loads((tmp_path / "p" / "phantom.json").read_text())
    for bad, msg in [
        ({**doc["compression"], "view": "ML"}, "view"),
        ({**doc["compression"], "axis": [0, 0, 2]}, "unit vector"),
        ({**doc["compression"], "thickness_mm": -5}, "positive"),
        ({**doc["compression"], "force": 3}, "unknown keys"),
        ([1, 2], "must be an object"),
    ]:
        (tmp_path / "p" / "phantom.json").write_text(json.dumps({**doc, "compression": bad}))
        with pytest.raises(PhantomFormatError, match=msg):
            read_phantom(tmp_path / "p", validate=False)
