"""Output: VTU for ParaView (meshio) and ``.npz`` state files, written atomically."""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np

__all__ = ["write_vtu", "save_state", "load_state"]


def _atomic(path, write):
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_", suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_vtu(path, mesh, result=None, deformed: bool = False, extra_cell_data=None) -> None:
    """Write the mesh (and a result's fields) as a VTU file (meshio).

    Point data: displacement (mm), reaction (N), J_nodal, contact_pressure_kpa (sum over
    planes), pressure_nodal_kpa (recovered) and pressure_nodal_raw_kpa; cell data:
    material, J, pressure_kpa (recovered), cauchy_stress (9 components, kPa),
    von_mises_kpa, plus any ``extra_cell_data`` given ({name: (m,) or (m, k) array}).
    ``deformed=True`` writes current instead of reference coordinates.
    """
    import meshio

    pts = np.asarray(mesh.nodes, float)
    point_data, cell_data = {}, {"material": [np.asarray(mesh.material)]}
    if result is not None:
        u = np.asarray(result.displacement)
        if deformed:
            pts = pts + u
        point_data["displacement"] = u
        point_data["reaction"] = np.asarray(result.reactions)
        point_data["J_nodal"] = np.asarray(result.J_nodal)
        point_data["contact_pressure_kpa"] = np.asarray(result.contact_pressure_kpa).sum(axis=0)
        for k in ("pressure_nodal_kpa", "pressure_nodal_raw_kpa"):
            if getattr(result, k, None) is not None:
                point_data[k] = np.asarray(getattr(result, k))
        s = np.asarray(result.cauchy_stress)
        dev = s - np.trace(s, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)
        cell_data["J"] = [np.asarray(result.J)]
        cell_data["pressure_kpa"] = [np.asarray(result.pressure_kpa)]
        cell_data["cauchy_stress"] = [s.reshape(-1, 9)]
        cell_data["von_mises_kpa"] = [np.sqrt(1.5 * np.einsum("mij,mij->m", dev, dev))]
    for name, arr in (extra_cell_data or {}).items():
        arr = np.asarray(arr)
        if len(arr) != len(mesh.tets):
            raise ValueError(
                f"extra_cell_data[{name!r}] has {len(arr)} rows for {len(mesh.tets)} tets"
            )
        cell_data[name] = [arr]
    m = meshio.Mesh(
        pts, [("tetra", np.asarray(mesh.tets))], point_data=point_data, cell_data=cell_data
    )
    _atomic(path, lambda p: meshio.write(p, m, file_format="vtu"))


def save_state(path, result) -> None:
    """Save a :class:`fem.solver.Result` to ``.npz`` (arrays + JSON history)."""
    arrays = {
        k: np.asarray(getattr(result, k))
        for k in (
            "displacement",
            "reactions",
            "plane_forces",
            "contact_nodes",
            "contact_area_mm2",
            "J",
            "J_nodal",
            "pressure_kpa",
            "cauchy_stress",
            "pressure_nodal_kpa",
            "pressure_nodal_raw_kpa",
            "pressure_raw_kpa",
        )
        if getattr(result, k, None) is not None
    }
    meta = {
        "load": result.load,
        "converged": result.converged,
        "energy": result.energy,
        "history": result.history,
        "linear_solver": result.linear_solver,
    }

    def w(p):
        with open(p, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta, default=float)), **arrays)

    _atomic(path, w)


def load_state(path) -> dict:
    """Read a file written by :func:`save_state`: dict of arrays plus the metadata keys."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files if k != "meta"}
        out.update(json.loads(str(z["meta"])))
    return out
