"""Small FE problems the fem tests share (imported by the test modules beside it)."""

import numpy as np

from fem import NeoHookean, Problem, RigidPlane
from fem.mesh import half_ellipsoid_mesh

E_KPA = 5.0


def pressed_half_ellipsoid(nu, h=25.0):
    """A half-ellipsoid (chest wall x = 0 on rollers) between plates that halve its height."""
    mesh = half_ellipsoid_mesh((30.0, 40.0, h), n=3)
    planes = [
        RigidPlane((0, 0, -h), (0, 0, 1), (0, 0, h / 2), name="support"),
        RigidPlane((0, 0, h), (0, 0, -1), (0, 0, -h / 2), name="paddle"),
    ]
    return Problem(
        mesh,
        {0: NeoHookean.from_E_nu(E_KPA, nu)},
        rollers=[(np.flatnonzero(mesh.nodes[:, 0] < 1e-9), (1, 0, 0))],
        planes=planes,
    )
