"""Verification figures for docs/fem.md.

Usage: python docs/scripts/fem_figures.py   (writes docs/img/fem_closed_form.png and
docs/img/fem_cook.png, prints the numbers behind them)
"""

import importlib.util
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

from fem import NeoHookean, Problem, RigidPlane, solve  # noqa: E402
from fem.mesh import box_mesh  # noqa: E402

root = Path(__file__).resolve().parents[2]
img = root / "docs" / "img"
spec = importlib.util.spec_from_file_location("cook", root / "tests" / "test_fem_cook.py")
cook = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cook)

E, H = 5.0, 10.0


def closed_form(nu, s):
    m = NeoHookean.from_E_nu(E, nu, form="coupled")
    mu, lam = m.mu_kpa, m.lambda_kpa
    t = brentq(lambda t: mu * (t * t - 1) + lam * np.log(s * t * t), 0.5, 3.0)
    return mu * (s * s - t * t) / s


def plates(nu, s):
    mesh = box_mesh((3, 3, 3), size=(H, H, H))
    X = mesh.nodes
    pl = [
        RigidPlane((0, 0, 0), (0, 0, 1)),
        RigidPlane((0, 0, H), (0, 0, -1), travel=(0, 0, (s - 1) * H)),
    ]
    rollers = [(np.flatnonzero(X[:, i] < 1e-9), np.eye(3)[i]) for i in (0, 1)]
    pr = Problem(mesh, {0: NeoHookean.from_E_nu(E, nu, form="coupled")}, rollers=rollers, planes=pl)
    return solve(pr, steps=4).plane_forces[1][2] * 1000 / H**2


fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=100)
ss = np.linspace(0.45, 1.0, 60)
for nu, c in ((0.49, "C0"), (0.499, "C1")):
    ax.plot(ss, [closed_form(nu, s) for s in ss], c, lw=1.2, label=f"closed form, ν = {nu}")
    pts = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    fe = np.array([plates(nu, s) for s in pts])
    ex = np.array([closed_form(nu, s) for s in pts])
    print(f"nu={nu}: max rel err {np.max(np.abs(fe / ex - 1)):.2e}  P(0.5)={fe[-1]:.4f} kPa")
    ax.plot(pts, fe, "o", mfc="none", color=c, label=f"FE, rigid plates, ν = {nu}")
ax.plot(ss, 5.0 / 3.0 * (ss - ss**-2), "k:", lw=1, label="incompressible limit")
ax.set_xlabel("stretch s along the compression axis")
ax.set_ylabel("nominal stress P (kPa)")
ax.set_ylim(-8, 0.5)
ax.legend(fontsize=8)
ax.set_title("Cube between frictionless rigid plates, E = 5 kPa", fontsize=10)
fig.tight_layout()
fig.savefig(img / "fem_closed_form.png")

ns = np.array([4, 8, 16, 24, 32])
nodal = np.array([cook.cook_tip(n, "nodal") for n in ns])
plain = np.array([cook.cook_tip(n, "element") for n in ns])
t6, t12 = cook.t10_tip(6), cook.t10_tip(12)
ref = t12 + (t12 - t6) / 3
err_n, err_p = np.abs(nodal - ref) / ref, np.abs(plain - ref) / ref
rate = np.polyfit(np.log(1.0 / ns), np.log(err_n), 1)[0]
print("Cook tip (mm): nodal", np.round(nodal, 4), "plain", np.round(plain, 4))
print(f"T10 P2/P0: n=6 {t6:.4f}, n=12 {t12:.4f}, Richardson {ref:.4f}; fitted rate {rate:.2f}")
fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=100)
h = 44.0 / ns
ax.loglog(h, err_n, "o-", label=f"nodal-volume tets (rate {rate:.2f})")
ax.loglog(h, err_p, "s-", label="plain displacement tets (locked)")
ax.set_xlabel("element size on the clamped edge (mm)")
ax.set_ylabel("|tip − reference| / reference")
ax.legend(fontsize=8)
ax.set_title("Cook's membrane, ν = 0.4999, reference T10 P2/P0", fontsize=10)
fig.tight_layout()
fig.savefig(img / "fem_cook.png")
