"""Bad compression requests are refused up front, by name, in one line; records are stable.

Thickness (an absolute floor and the 25 % ratio shared by both models, the cm-for-mm slip),
force, every FEOptions field, fem's errors turned into CompressionError, the tet mesher's
volume-restoring offset, and time measurements kept in one ``timings`` block.
"""

import dataclasses
import json

import numpy as np
import pytest
import trimesh

import fem
from phantomgen.compress import fe, tetmesh
from phantomgen.compress.fe import FEOptions, compress_fe
from phantomgen.compress.simple import (
    MIN_THICKNESS_MM,
    CompressionError,
    check_compression_thickness,
    compress_simple,
)
from phantomgen.compress.tetmesh import TetMeshError, prepare_surface, tetrahedralize
from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import Surface, SurfacePhantom


def test_thickness_in_cm_is_refused_with_a_hint(nested_phantom):  # the phantom is 80 mm tall
    with pytest.raises(CompressionError, match=r"5 mm is 6% of the breast's 80\.0 mm") as err:
        compress_simple(nested_phantom, 5.0)
    msg = str(err.value)
    assert "at least 25%" in msg and "did you mean 5 cm = 50 mm?" in msg and "\n" not in msg
    with pytest.raises(CompressionError, match="at least 25%") as err:
        compress_simple(nested_phantom, 1.0)
    assert "did you mean" not in str(err.value)  # 10 mm would be refused too
    # the FE model refuses it the same way, before any meshing
    with pytest.raises(CompressionError, match="did you mean 5 cm = 50 mm"):
        compress_fe(nested_phantom, FEOptions(thickness_mm=5.0))


def test_absolute_floor(nested_phantom):
    small = SurfacePhantom(
        tuple(s.with_vertices(0.5 * s.vertices) for s in nested_phantom.surfaces)
    )  # 40 mm tall: 25 % would allow 10 mm
    with pytest.raises(CompressionError, match=r"15 mm is below the 20 mm the models support"):
        compress_simple(small, 15.0)
    compress_simple(small, MIN_THICKNESS_MM)  # the floor itself is allowed


@pytest.mark.parametrize(
    ("t", "match"),
    [
        (float("nan"), "positive number of mm"),
        (float("inf"), "positive number of mm"),
        (-3.0, "positive number of mm"),
        (0.0, "positive number of mm"),
        (80.0, r"only 80\.0 mm thick"),
        (120.0, r"only 80\.0 mm thick"),
        (19.0, "at least 25%"),
    ],
)
def test_thickness_checks(t, match):
    with pytest.raises(CompressionError, match=match):
        check_compression_thickness(t, 80.0)


def test_supported_thicknesses_pass():
    assert check_compression_thickness(20.0, 80.0) == 0.25
    assert check_compression_thickness(79.0, 80.0) == pytest.approx(79 / 80)


@pytest.mark.parametrize("angle", [0.0, -10.0, 95.0, float("nan")])
def test_mlo_angle_range(nested_phantom, angle):
    with pytest.raises(CompressionError, match=r"mlo_angle_deg \(--mlo-angle\)"):
        compress_simple(nested_phantom, 40.0, "mlo", angle)
    with pytest.raises(CompressionError, match=r"mlo_angle_deg \(--mlo-angle\)"):
        FEOptions(thickness_mm=40.0, view="mlo", mlo_angle_deg=angle)


def test_simple_records_equal_apart_from_timings(nested_phantom):
    _, a = compress_simple(nested_phantom, 40.0, "mlo")
    _, b = compress_simple(nested_phantom, 40.0, "mlo")
    assert list(a)[-1] == "timings" and set(a["timings"]) == {"wall_time_s"}
    assert all(k.endswith("_s") and v >= 0 for k, v in a["timings"].items())
    strip = [json.dumps({k: v for k, v in r.items() if k != "timings"}) for r in (a, b)]
    assert strip[0] == strip[1]
    assert "wall_time_s" not in a  # only inside timings


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"steps": 0}, r"steps \(--steps\) must be a whole number of load steps >= 1, got 0"),
        ({"steps": 2.5}, r"steps \(--steps\)"),
        ({"steps": 20, "max_steps": 10}, "max_steps must be a whole number >= steps"),
        ({"target_tets": 10}, r"target_tets \(--target-tets\) .* 1000-500000"),
        ({"target_tets": 10_000_000}, r"about 153 GiB in the solver"),
        ({"target_tets": 2000.5}, r"target_tets \(--target-tets\)"),
        ({"surface_edge_mm": 0.0}, r"surface_edge_mm \(--surface-edge\) must be 1-10 mm"),
        ({"surface_edge_mm": 1e4}, r"surface_edge_mm \(--surface-edge\) must be 1-10 mm"),
        ({"surface_edge_mm": float("nan")}, r"surface_edge_mm \(--surface-edge\)"),
        ({"view": "lateral"}, r"view \(--view\)"),
        ({"mesher": "gmsh"}, r"mesher \(--mesher\)"),
        ({"chest_wall": "glued"}, r"chest_wall \(--chest-wall\)"),
        ({"material_source": "voxels"}, r"material_source \(--material-source\)"),
        ({"mechanics": "/no/such/mechanics.toml"}, r"mechanics \(--materials\) .* not a file"),
        ({"tol": 0.0}, "tol must be a relative force tolerance"),
        ({"force_tol": 2.0}, "force_tol must be a relative tolerance"),
        ({"linear": "magic"}, "linear must be one of"),
        ({"gravity": "yes"}, "gravity must be True or False"),
        ({"carry_grid_mm": float("nan")}, "carry_grid_mm"),
    ],
)
def test_fe_options_are_validated_on_construction(fields, match):
    with pytest.raises(CompressionError, match=match) as err:
        FEOptions(**{"thickness_mm": 40.0, **fields})
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("force", "match"),
    [
        (0.0, r"force_n \(--force\) must be a positive number of N"),
        (-5.0, r"force_n \(--force\) must be a positive number of N"),
        (float("nan"), r"force_n \(--force\) must be a positive number of N"),
        (1000.0, r"1000 N is above the 300 N"),
    ],
)
def test_force_range(force, match):
    with pytest.raises(CompressionError, match=match):
        FEOptions(force_n=force)
    FEOptions(force_n=150.0)


def test_fem_errors_become_compression_errors(monkeypatch):
    assert not issubclass(fem.FEMError, PhantomgenError)  # fem imports nothing of ours
    opts = FEOptions(thickness_mm=40.0)

    def unconverged(*a, **k):
        raise fem.FEMError("no convergence at load 0.3", state_path="/tmp/state.npz")

    monkeypatch.setattr(fem, "solve", unconverged)
    with pytest.raises(CompressionError, match=r"did not converge: no convergence.*--steps"):
        fe._solve(None, opts, None, None)

    def refused(*a, **k):
        raise fem.FEMError("linear='pardiso' needs pypardiso")

    monkeypatch.setattr(fem, "solve", refused)
    with pytest.raises(CompressionError, match="refused its settings: linear='pardiso'"):
        fe._solve(None, opts, None, None)

    def anywhere(*a, **k):  # e.g. fem.TetMesh rejecting a mesh
        raise fem.FEMError("tets 3 are degenerate")

    monkeypatch.setattr(fe, "_compress_fe", anywhere)
    with pytest.raises(CompressionError, match=r"could not run: tets 3 are degenerate"):
        compress_fe(SurfacePhantom(()), opts)
    with pytest.raises(CompressionError, match="FEOptions"):
        compress_fe(SurfacePhantom(()), {"thickness_mm": 40.0})


# --------------------------------------------------------------------------- tet meshing


def _sphere(r=50.0):
    m = trimesh.creation.icosphere(subdivisions=4, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_unconverged_volume_restore_is_recorded_or_refused(monkeypatch):
    v, f = _sphere()
    monkeypatch.setattr(tetmesh, "_RESTORE_STEPS", 0)  # only the first estimate
    _, _, rep = prepare_surface(v, f, edge_mm=8.0)
    assert rep["volume_restore_converged"] is False
    assert 0 < abs(rep["volume_relative_change"]) < tetmesh._RESTORE_LIMIT
    monkeypatch.setattr(tetmesh, "_RESTORE_LIMIT", 1e-12)
    with pytest.raises(
        TetMeshError, match=r"relative -?\d.* after 0 secant steps .* \(limit 1e-12\)"
    ):
        prepare_surface(v, f, edge_mm=8.0)


def test_tet_mesh_keeps_its_times_out_of_the_parameters():
    v, f = _sphere()
    res = tetrahedralize(v, f, target_tets=1500)
    assert set(res.timings) == {"prepare_s", "mesher_s", "total_s"}
    assert res.timings["total_s"] == res.wall_time_s
    text = json.dumps(res.parameters)
    assert "time" not in text and res.parameters["prepare"]["volume_restore_converged"]
    again = tetrahedralize(v, f, target_tets=1500)
    assert json.dumps(again.parameters) == text


def test_fe_record_builder_holds_no_times():
    """The FE record holds its times (stages, mesher, Newton steps) only in ``timings``, added
    last by compress_fe: the record builder, with the pieces faked (no FE solve), has none."""
    v, f = _sphere(20.0)
    tet = tetrahedralize(v, f, target_tets=1000)
    mesh = fem.TetMesh(tet.nodes, tet.tets, np.zeros(len(tet.tets), np.int64))
    n = len(tet.nodes)
    res = type(
        "R",
        (),
        {
            "displacement": np.zeros((n, 3)),
            "plane_forces": [np.zeros(3), np.zeros(3)],
            "contact_area_mm2": [1.0, 1.0],
            "contact_pressure_kpa": np.zeros(1),
            "history": [
                {
                    "load": 1.0,
                    "status": "converged",
                    "time_s": 0.5,
                    "iterations": 2,
                    "plane_offsets": [5.0, 5.0],
                    "plane_forces": [1.0, 1.0],
                }
            ],
            "linear_solver": "test",
        },
    )()
    surf = Surface("breast", v, f, "skin", None)
    ph = SurfacePhantom((surf,))
    mech = dataclasses.make_dataclass("M", [])()
    mech.to_dict = dict
    outcome = fe.FEOutcome(
        phantom=ph,
        surfaces=(surf,),
        mesh=mesh,
        result=res,
        tet=tet,
        tissue_fractions=np.ones((len(tet.tets), 4)) / 4,
        mechanics=mech,
        options=FEOptions(thickness_mm=30.0),
        frame=(np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])),
        plate_separation_mm=30.0,
        mesh_height_mm=40.0,
        surface_height_mm=40.0,
        mesh_extent_mm=(-20.0, 20.0),
        chest_nodes=np.arange(3),
        carry_info={},
        squeeze={},
        repairs={},
        solves=[],
    )
    rec = fe._record(outcome)
    text = json.dumps(rec, default=str)
    assert "time_s" not in text and "timing" not in text  # all of it goes to "timings"
