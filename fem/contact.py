"""Frictionless contact with moving rigid planes (compression paddles).

A plane is flat and rigid, so node-to-plane contact is exact for linear tets: once the
nodes of a boundary face lie on the plane, the whole face does.  Contact is enforced by an
active set — a node in contact has its displacement along the plane normal prescribed
(a Dirichlet condition in a rotated nodal frame), so penetration of active nodes is zero
to round-off and there is no penalty parameter to tune against κ.  After every Newton
iteration nodes that penetrate are added and nodes whose contact force would pull
(tension) are released; a load step converges only once the set stops changing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import FEMError

__all__ = ["RigidPlane", "tributary_areas"]


@dataclass(frozen=True)
class RigidPlane:
    """A rigid, frictionless plane that moves by ``travel`` over the load path.

    Parameters
    ----------
    point : (3,) float, mm
        A point on the plane at load 0.
    normal : (3,) float
        Normal pointing *into* the body (towards the side the tissue may occupy);
        normalized on construction.
    travel : (3,) float, mm
        Displacement of the plane at load 1; the plane is at ``point + load * travel``.
    name : str
        Label used in errors and results.
    """

    point: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 0.0, 1.0)
    travel: tuple = (0.0, 0.0, 0.0)
    name: str = "plane"

    def __post_init__(self):
        p = np.asarray(self.point, float).reshape(-1)
        nrm = np.asarray(self.normal, float).reshape(-1)
        t = np.asarray(self.travel, float).reshape(-1)
        if p.shape != (3,) or nrm.shape != (3,) or t.shape != (3,):
            raise FEMError(f"plane {self.name!r}: point, normal and travel must be 3-vectors")
        ln = np.linalg.norm(nrm)
        if not ln > 0 or not np.isfinite(np.concatenate([p, nrm, t])).all():
            raise FEMError(f"plane {self.name!r}: normal must be finite and non-zero")
        object.__setattr__(self, "point", tuple(p))
        object.__setattr__(self, "normal", tuple(nrm / ln))
        object.__setattr__(self, "travel", tuple(t))

    def gap(self, x: np.ndarray, load: float) -> np.ndarray:
        """Signed distance (k,) mm of points x (k, 3) at ``load``; negative = penetrating."""
        c = np.asarray(self.point) + load * np.asarray(self.travel)
        return (x - c) @ np.asarray(self.normal)

    def offset(self, X: np.ndarray, load: float) -> np.ndarray:
        """Normal displacement n·u (k,) mm that puts reference points X (k, 3) on the plane."""
        return -self.gap(X, load)


def tributary_areas(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) mm²: a third of the area of every boundary face (f, 3) at each of its nodes."""
    a = 0.5 * np.linalg.norm(
        np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]), axis=1
    )
    return np.bincount(faces.ravel(), np.repeat(a / 3.0, 3), len(x))
