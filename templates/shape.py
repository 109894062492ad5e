"""Shape space: PCA of the corresponded outer surfaces, size taken out.

Every template's corresponded surface is put in a canonical frame — chest-wall plane at
x = 0, the chest-wall face centred at y = z = 0 (midpoints of its medial/lateral and
inferior/superior extremes), scaled to unit volume — so the modes describe shape only;
volume and chest-wall-to-nipple distance are set afterwards by :func:`sized_shape`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import mesh_volume

from .correspond import chest_wall_vertices, landmark_indices


class ShapeError(PhantomgenError):
    """Shape-space coefficients or meshes that cannot be used."""


@dataclass(frozen=True)
class ShapeSpace:
    """PCA of canonical (unit-volume) corresponded surfaces.

    Attributes
    ----------
    faces : (f, 3) int
        The reference's faces (shared by every shape).
    mean : (n, 3) float
        Mean canonical shape (unit volume, mm³ / mm³ = 1; lengths in units of V^(1/3)).
    modes : (k, n, 3) float
        Orthonormal modes (as flattened vectors), largest variance first.
    sigma : (k,) float
        Standard deviation of the templates along each mode.
    coords : (t, k) float
        Each template's coordinates in units of ``sigma``.
    names : tuple of str
        Template names, rows of ``coords``.
    landmark_idx : (5,) int
        Reference vertex indices of the landmarks.
    chest_wall_idx : (c,) int
        Reference vertices on the chest-wall face.
    """

    faces: np.ndarray = field(repr=False)
    mean: np.ndarray = field(repr=False)
    modes: np.ndarray = field(repr=False)
    sigma: np.ndarray
    coords: np.ndarray
    names: tuple[str, ...]
    landmark_idx: np.ndarray = field(repr=False)
    chest_wall_idx: np.ndarray = field(repr=False)

    @property
    def n_modes(self) -> int:
        return len(self.sigma)

    def shape(self, coords) -> np.ndarray:
        """Canonical shape at ``coords`` (units of sigma; missing trailing modes are 0), (n, 3)."""
        c = np.zeros(self.n_modes)
        given = np.atleast_1d(np.asarray(coords, dtype=np.float64))
        if given.size > self.n_modes:
            raise ShapeError(
                f"{given.size} shape coordinates given; this library has {self.n_modes} modes"
            )
        if not np.all(np.isfinite(given)):
            raise ShapeError(f"shape coordinates must be finite, got {given.tolist()}")
        c[: given.size] = given
        return self.mean + np.tensordot(c * self.sigma, self.modes, axes=1)


def canonical(vertices: np.ndarray, faces: np.ndarray, chest_wall_idx, landmark_idx):
    """Canonical frame of one corresponded surface.

    Returns
    -------
    shape : (n, 3) float
        Unit-volume shape, chest wall at x = 0, chest-wall face centred on y = z = 0.
    scale : float
        V^(1/3) of the input, mm.
    offset : (3,) float
        The translation that was subtracted, mm.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lm = v[landmark_idx]
    offset = np.array(
        [v[chest_wall_idx, 0].mean(), 0.5 * (lm[1, 1] + lm[2, 1]), 0.5 * (lm[3, 2] + lm[4, 2])]
    )
    scale = float(np.cbrt(mesh_volume(v, faces)))
    shape = (v - offset) / scale
    shape[chest_wall_idx, 0] = 0.0
    return shape, scale, offset


def shape_space(reference_vertices, reference_faces, corresponded, names) -> ShapeSpace:
    """PCA of corresponded surfaces.

    Parameters
    ----------
    reference_vertices : (n, 3) float
        The reference surface (for its landmark and chest-wall vertex indices), mm.
    reference_faces : (f, 3) int
    corresponded : sequence of (n, 3) float
        Each template's corresponded vertices, mm.
    names : sequence of str

    Returns
    -------
    ShapeSpace
        ``len(corresponded) - 1`` modes.
    """
    cw = chest_wall_vertices(reference_vertices)
    lm = landmark_indices(reference_vertices)
    shapes = np.stack([canonical(c, reference_faces, cw, lm)[0] for c in corresponded])  # (t, n, 3)
    t = len(shapes)
    if t < 2:
        raise ShapeError("a shape space needs at least two templates")
    mean = shapes.mean(axis=0)
    dev = (shapes - mean).reshape(t, -1)
    _, s, vt = np.linalg.svd(dev, full_matrices=False)
    k = t - 1
    sigma = s[:k] / np.sqrt(t - 1)
    modes = vt[:k]
    # A deterministic sign: the largest component of each mode is positive.
    sign = np.sign(modes[np.arange(k), np.abs(modes).argmax(axis=1)])
    modes = modes * sign[:, None]
    coords = (dev @ modes.T) / sigma
    return ShapeSpace(
        np.asarray(reference_faces),
        mean,
        modes.reshape(k, -1, 3),
        sigma,
        coords,
        tuple(names),
        lm,
        cw,
    )


def sized_shape(
    shape: np.ndarray,
    faces: np.ndarray,
    landmark_idx,
    volume_ml: float,
    nipple_distance_mm: float | None = None,
) -> np.ndarray:
    """Scale a canonical shape to a volume and (optionally) a chest-wall-to-nipple distance.

    The shape is scaled uniformly to ``volume_ml``; with ``nipple_distance_mm`` it is then
    stretched by ``a`` along x and by ``1/sqrt(a)`` across, which keeps the volume.

    Returns
    -------
    (n, 3) float
        Vertices in mm, chest wall at x = 0, volume exactly ``volume_ml`` (to round-off).
    """
    if not volume_ml > 0:
        raise ShapeError(f"volume_ml must be positive, got {volume_ml}")
    v = np.asarray(shape, dtype=np.float64)
    s0 = float(np.cbrt(volume_ml * 1e3 / mesh_volume(v, faces)))
    v = v * s0
    if nipple_distance_mm is not None:
        if not nipple_distance_mm > 0:
            raise ShapeError(f"nipple_distance_mm must be positive, got {nipple_distance_mm}")
        a = float(nipple_distance_mm) / float(v[landmark_idx[0], 0])
        v = v * np.array([a, 1.0 / np.sqrt(a), 1.0 / np.sqrt(a)])
    return v
