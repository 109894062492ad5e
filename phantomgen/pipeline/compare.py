"""Comparison of compression models: the seed's simple model against the FE model.

Both models move the same surfaces, so every original vertex has a partner in the other model
(the FE model refines its carried surfaces where the field bends, appending vertices after the
original ones): the displacement difference is the distance between partners, and Hausdorff
distances are computed between the two point sets.  The geometric measures are the
ones a mammogram reader sees: the breast's footprint on the paddle (projected area), how much
of it touches the paddle (contact area), how far it spreads (nipple and transverse extents),
and where the glandular tissue ends up (centroid, path-length images along the beam).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from phantomgen.core.geometry import SIEMENS_LIKE, breast_views
from phantomgen.core.phantom import SurfacePhantom, mesh_volume
from phantomgen.xray.project import path_lengths

CONTACT_TOL_MM = 0.5


def projected_area_mm2(vertices: np.ndarray, faces: np.ndarray, axis: np.ndarray) -> float:
    """Area (mm²) of a closed surface's shadow along ``axis``.

    ½ Σ |Aₓ n·a| over the faces — exact when every line along ``axis`` crosses the surface
    twice, as for a compressed breast.
    """
    t = vertices[faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])  # 2 A n
    return float(0.25 * np.abs(n @ axis).sum())


def contact_area_mm2(
    vertices: np.ndarray, faces: np.ndarray, plane_point, normal, tol_mm: float = CONTACT_TOL_MM
) -> float:
    """Area (mm²) of the faces whose three vertices lie within ``tol_mm`` of a plane."""
    g = np.abs((vertices - np.asarray(plane_point)) @ np.asarray(normal))
    near = (g[faces] <= tol_mm).all(axis=1)
    t = vertices[faces[near]]
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def volume_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3,) mm: centroid of the solid a closed, outward surface encloses."""
    c0 = vertices.mean(axis=0)
    a, b, c = (vertices[faces[:, k]] - c0 for k in range(3))
    v6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    return c0 + (v6[:, None] * (a + b + c) / 4.0).sum(axis=0) / v6.sum()


def hausdorff_mm(p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """Symmetric Hausdorff and mean closest-point distance (mm) between two point sets."""
    d_pq = cKDTree(q).query(p)[0]
    d_qp = cKDTree(p).query(q)[0]
    return float(max(d_pq.max(), d_qp.max())), float(0.5 * (d_pq.mean() + d_qp.mean()))


def geometry_measures(phantom: SurfacePhantom, record: dict) -> dict:
    """Footprint, contact, spread and gland position of one compressed phantom."""
    axis = np.asarray(record["frame"]["axis"])
    nipple = np.asarray(record["frame"]["nipple"])
    trans = np.asarray(record["frame"]["transverse"])
    o = phantom.outer
    v = o.vertices
    contact = {
        name: contact_area_mm2(v, o.faces, record[f"{name}_plane"]["point_mm"], axis)
        for name in ("support", "paddle")
    }
    out = {
        "thickness_mm": float(np.ptp(v @ axis)),
        "projected_area_mm2": projected_area_mm2(v, o.faces, axis),
        "contact_area_mm2": contact,
        "nipple_extent_mm": float((v @ nipple).max()),
        "transverse_extent_mm": float(np.ptp(v @ trans)),
        "outer_volume_mm3": mesh_volume(v, o.faces),
    }
    gland = [s for s in phantom.surfaces if s.material.startswith("fgt")]
    if gland:
        g = gland[0]
        out["gland_centroid_mm"] = volume_centroid(g.vertices, g.faces).tolist()
        out["gland_projected_area_mm2"] = projected_area_mm2(g.vertices, g.faces, axis)
    return out


def surface_differences(a: SurfacePhantom, b: SurfacePhantom) -> list[dict]:
    """Per surface: partner-vertex distances and Hausdorff distance between two models."""
    rows = []
    for sa, sb in zip(a.surfaces, b.surfaces, strict=True):
        n = min(len(sa.vertices), len(sb.vertices))  # the partners: the original vertices
        d = np.linalg.norm(sa.vertices[:n] - sb.vertices[:n], axis=1)
        h, mean_cp = hausdorff_mm(sa.vertices, sb.vertices)
        rows.append(
            {
                "surface": sa.name,
                "vertex_distance_mean_mm": float(d.mean()),
                "vertex_distance_p95_mm": float(np.percentile(d, 95)),
                "vertex_distance_max_mm": float(d.max()),
                "hausdorff_mm": h,
                "mean_closest_point_mm": mean_cp,
            }
        )
    return rows


def gland_path_image(phantom: SurfacePhantom, view, weights: dict) -> np.ndarray:
    """(rows, cols) mm: glandular-equivalent path length along each ray.

    Nested FGT surfaces: a ray's glandular length is Σ_s (g_s − g_parent) L_s, with g the
    glandular fraction of each surface's tissue (0 for adipose and skin).
    """
    out = None
    for s in phantom.surfaces:
        g = weights.get(s.material, 0.0)
        g_par = weights.get(phantom.parent_material(s), 0.0)
        if g == g_par:
            continue
        # validated where the compressed phantom was made (see stacked_path_lengths)
        L = path_lengths(s.vertices, s.faces, view, check=False).astype(np.float64)
        out = (g - g_par) * L if out is None else out + (g - g_par) * L
    return out


def imaging_differences(
    simple: SurfacePhantom, fe: SurfacePhantom, pixel_mm: float = 0.5, weights=None
) -> tuple[dict, dict]:
    """CC path-length images of both models on one detector, and their differences.

    Returns
    -------
    table : dict
        Breast area, mean glandular path, dense area (glandular path > 10 mm) per model and
        the mean absolute difference of the two glandular-path images.
    images : dict
        ``breast_simple``, ``breast_fe``, ``gland_simple``, ``gland_fe`` (rows, cols) mm.
    """
    from dataclasses import replace

    weights = weights or {"fgt25": 0.25, "fgt75": 0.75, "fgt100": 1.0}
    v = np.vstack([simple.outer.vertices, fe.outer.vertices])
    bounds = np.stack([v.min(axis=0), v.max(axis=0)])
    system = replace(SIEMENS_LIKE, pixel_mm=pixel_mm)
    view = breast_views(system, bounds, angles_deg=np.zeros(1))[0]
    images = {}
    table = {}
    px_area = float(np.prod(view.pixel_mm))
    for name, ph in (("simple", simple), ("fe", fe)):
        breast = path_lengths(ph.outer.vertices, ph.outer.faces, view, check=False)
        breast = breast.astype(np.float64)
        gland = gland_path_image(ph, view, weights)
        gland = np.zeros_like(breast) if gland is None else gland
        images[f"breast_{name}"], images[f"gland_{name}"] = breast, gland
        inside = breast > 0
        table[name] = {
            "breast_area_detector_mm2": float(inside.sum() * px_area),
            "mean_breast_path_mm": float(breast[inside].mean()),
            "mean_gland_path_mm": float(gland[inside].mean()),
            "dense_area_detector_mm2": float((gland > 10.0).sum() * px_area),
            "gland_volume_projection_mm3": float(gland.sum() * px_area),
        }
    both = (images["breast_simple"] > 0) | (images["breast_fe"] > 0)
    diff = images["gland_fe"] - images["gland_simple"]
    table["gland_path_mean_abs_difference_mm"] = float(np.abs(diff[both]).mean())
    table["gland_path_max_abs_difference_mm"] = float(np.abs(diff[both]).max())
    table["pixel_mm"] = pixel_mm
    table["view"] = view.to_dict()
    return table, images


def compare_models(phantom: SurfacePhantom, fe_options, progress=None, pixel_mm: float = 0.5):
    """Compress one phantom with both models to the same thickness and compare them.

    Parameters
    ----------
    phantom : SurfacePhantom
        Uncompressed phantom.
    fe_options : phantomgen.compress.fe.FEOptions
        The FE set-up; its thickness (or, in force mode, the thickness the force gives) is
        used for the simple model too.
    pixel_mm : float
        Pitch of the CC path-length images.

    Returns
    -------
    table : dict
        ``simple`` and ``fe`` geometry measures, per-surface differences, imaging measures.
    simple : (SurfacePhantom, dict)
        The simple model's phantom and record.
    fe : FECompressionResult
    images : dict
        The path-length images of :func:`imaging_differences`.
    """
    from phantomgen.compress.fe import compress_fe
    from phantomgen.compress.simple import compress_simple

    fe = compress_fe(phantom, fe_options, progress=progress)
    thickness = fe.record["plate_separation_mm"]
    simple = compress_simple(phantom, thickness, fe_options.view, fe_options.mlo_angle_deg)
    geo_s = geometry_measures(simple[0], simple[1])
    geo_f = geometry_measures(fe.phantom, fe.record)
    table = {
        "thickness_mm": thickness,
        "view": fe_options.view,
        "simple": geo_s,
        "fe": geo_f,
        "fe_force_N": fe.record["plate_force_N"],
        "fe_mean_contact_pressure_kpa": fe.record["mean_contact_pressure_kpa"],
        "surfaces": surface_differences(simple[0], fe.phantom),
        "projected_area_ratio_fe_over_simple": geo_f["projected_area_mm2"]
        / geo_s["projected_area_mm2"],
        "nipple_extent_difference_mm": geo_f["nipple_extent_mm"] - geo_s["nipple_extent_mm"],
        "transverse_extent_difference_mm": geo_f["transverse_extent_mm"]
        - geo_s["transverse_extent_mm"],
    }
    if "gland_centroid_mm" in geo_s:
        table["gland_centroid_shift_mm"] = float(
            np.linalg.norm(np.subtract(geo_f["gland_centroid_mm"], geo_s["gland_centroid_mm"]))
        )
    images = {}
    if fe_options.view == "cc":
        table["imaging"], images = imaging_differences(simple[0], fe.phantom, pixel_mm)
    return table, simple, fe, images


def comparison_figure(uncompressed, simple, fe, images, path) -> None:
    """Outlines, displacement difference and glandular path images of a comparison (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh
    from matplotlib.collections import LineCollection

    simple_ph, fe_ph = simple[0], fe.phantom
    fig, ax = plt.subplots(2, 3, figsize=(13, 7.5), dpi=110)
    y_mid = float(np.median(uncompressed.outer.vertices[:, 1]))
    for ph, colour, label in ((simple_ph, "tab:blue", "simple"), (fe_ph, "tab:red", "FE")):
        for s, lw in ((ph.surfaces[0], 1.2), (ph.surfaces[min(2, len(ph.surfaces) - 1)], 0.7)):
            m = trimesh.Trimesh(s.vertices, s.faces, process=False)
            seg = trimesh.intersections.mesh_plane(m, [0, 1, 0], [0, y_mid, 0])
            ax[0, 0].add_collection(
                LineCollection(
                    seg[:, :, [0, 2]],
                    colors=colour,
                    lw=lw,
                    label=label if s is ph.surfaces[0] else None,
                )
            )
            z_mid = float(np.median(ph.surfaces[0].vertices[:, 2]))
            seg = trimesh.intersections.mesh_plane(m, [0, 0, 1], [0, 0, z_mid])
            ax[0, 1].add_collection(LineCollection(seg[:, :, [0, 1]], colors=colour, lw=lw))
    for a, t in ((ax[0, 0], "sagittal section y = mid (x–z)"), (ax[0, 1], "mid-plane (x–y)")):
        a.autoscale()
        a.set_aspect("equal")
        a.set_title(t, fontsize=9)
        a.set_xlabel("x (mm)")
    ax[0, 0].legend(frameon=False, fontsize=8)
    n = len(simple_ph.outer.vertices)  # partners: the FE surface's first n vertices
    v_s, v_f = simple_ph.outer.vertices, fe_ph.outer.vertices[:n]
    d = np.linalg.norm(v_f - v_s, axis=1)
    top = v_f[:, 2] > np.median(v_f[:, 2])
    sc = ax[0, 2].scatter(v_f[top, 0], v_f[top, 1], c=d[top], s=0.3, cmap="viridis")
    ax[0, 2].set_aspect("equal")
    ax[0, 2].set_title("|x_FE − x_simple| on the outer surface (mm)", fontsize=9)
    fig.colorbar(sc, ax=ax[0, 2], shrink=0.8)
    if images:
        g_s, g_f = images["gland_simple"], images["gland_fe"]
        vmax = float(max(g_s.max(), g_f.max()))
        for a, g, t in ((ax[1, 0], g_s, "simple"), (ax[1, 1], g_f, "FE")):
            im = a.imshow(g, cmap="gray_r", vmin=0, vmax=vmax)
            a.set_title(f"glandular path length, {t} (mm)", fontsize=9)
            fig.colorbar(im, ax=a, shrink=0.8)
        dif = g_f - g_s
        lim = float(np.abs(dif).max()) or 1.0
        im = ax[1, 2].imshow(dif, cmap="RdBu_r", vmin=-lim, vmax=lim)
        ax[1, 2].set_title("FE − simple glandular path (mm)", fontsize=9)
        fig.colorbar(im, ax=ax[1, 2], shrink=0.8)
    for a in ax[1]:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    tmp = str(path) + ".tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    import os

    os.replace(tmp, path)
