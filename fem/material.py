"""Neo-Hookean laws, split into an element part (in F) and a volumetric part (in J).

The solver evaluates the element part with each tet's own F and the volumetric part with
a nodally averaged J (see :mod:`fem.element`); for a homogeneous deformation both agree
with the textbook law.

* ``form="uncoupled"``: W = μ/2 (Ī₁ − 3) + U(J), Ī₁ = J^(−2/3) I₁, with
  U = κ/2 (J − 1)² (``volumetric="quadratic"``) or U = κ/2 (ln J)² (``"log"``).
* ``form="coupled"`` (FEBio "neo-Hookean"): W = μ/2 (I₁ − 3) − μ ln J + λ/2 (ln J)²,
  λ = κ − 2μ/3; the element part is μ/2 (I₁ − 3) − μ ln J, the volumetric part λ/2 (ln J)².

Units: kPa for μ, κ, λ, E; energy densities in kPa, so energies in kPa·mm³ = µJ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import FEMError

__all__ = ["NeoHookean", "element_part", "volumetric_part"]


@dataclass(frozen=True)
class NeoHookean:
    """Nearly incompressible neo-Hookean material.

    Parameters
    ----------
    mu_kpa : float
        Shear modulus μ, kPa.
    kappa_kpa : float
        Bulk modulus κ, kPa (κ/μ ≈ 50 at ν = 0.49, ≈ 500 at ν = 0.499).
    form : {"uncoupled", "coupled"}
        Energy form (module docstring).
    volumetric : {"quadratic", "log"}
        U(J) of the uncoupled form; ignored by ``"coupled"`` (always λ/2 (ln J)²).
    density_kg_m3 : float
        Mass density for gravity loads, kg/m³.
    """

    mu_kpa: float
    kappa_kpa: float
    form: str = "uncoupled"
    volumetric: str = "quadratic"
    density_kg_m3: float = 1000.0

    def __post_init__(self):
        if not (self.mu_kpa > 0 and np.isfinite(self.mu_kpa)):
            raise FEMError(f"mu_kpa must be positive and finite, got {self.mu_kpa}")
        if not (self.kappa_kpa > 2.0 / 3.0 * self.mu_kpa and np.isfinite(self.kappa_kpa)):
            raise FEMError(
                f"kappa_kpa = {self.kappa_kpa} must exceed 2/3 mu_kpa = {2 / 3 * self.mu_kpa} "
                "(Poisson's ratio in (0, 0.5)); use NeoHookean.from_E_nu for (E, nu)"
            )
        if self.form not in ("uncoupled", "coupled"):
            raise FEMError(f"form must be 'uncoupled' or 'coupled', got {self.form!r}")
        if self.volumetric not in ("quadratic", "log"):
            raise FEMError(f"volumetric must be 'quadratic' or 'log', got {self.volumetric!r}")
        if not self.density_kg_m3 >= 0:
            raise FEMError(f"density_kg_m3 must be >= 0, got {self.density_kg_m3}")

    @classmethod
    def from_E_nu(cls, E_kpa: float, nu: float, **kw) -> NeoHookean:
        """From Young's modulus E (kPa) and Poisson's ratio ν in (0, 0.5) (small-strain limit)."""
        if not 0.0 < nu < 0.5:
            raise FEMError(f"nu must be in (0, 0.5), got {nu}")
        if not E_kpa > 0:
            raise FEMError(f"E_kpa must be positive, got {E_kpa}")
        return cls(E_kpa / (2 * (1 + nu)), E_kpa / (3 * (1 - 2 * nu)), **kw)

    @property
    def lambda_kpa(self) -> float:
        """Lamé's λ = κ − 2μ/3, kPa."""
        return self.kappa_kpa - 2.0 * self.mu_kpa / 3.0

    @property
    def E_kpa(self) -> float:
        return 9 * self.kappa_kpa * self.mu_kpa / (3 * self.kappa_kpa + self.mu_kpa)

    @property
    def nu(self) -> float:
        return (3 * self.kappa_kpa - 2 * self.mu_kpa) / (2 * (3 * self.kappa_kpa + self.mu_kpa))

    def coefficients(self) -> tuple[float, int, float, float]:
        """(μ, coupled flag, k_quadratic, k_log): the arrays the kernels use.

        The volumetric energy per reference volume is k_q/2 (J − 1)² + k_l/2 (ln J)².
        """
        if self.form == "coupled":
            return self.mu_kpa, 1, 0.0, self.lambda_kpa
        if self.volumetric == "quadratic":
            return self.mu_kpa, 0, self.kappa_kpa, 0.0
        return self.mu_kpa, 0, 0.0, self.kappa_kpa


def element_part(F: np.ndarray, mu: np.ndarray, coupled: np.ndarray):
    """Coefficients of the element (isochoric or μ) part at deformation gradients F.

    Parameters
    ----------
    F : (m, 3, 3) float
    mu : (m,) float, kPa
    coupled : (m,) bool

    Returns
    -------
    W : (m,) energy per reference volume, kPa
    alpha, beta : (m,) so that P = μ (α F + β F⁻ᵀ)
    g1, g2, g3 : (m,) so that ∂P/∂F = μ [α δ_ik δ_JL + g1 (F⁻ᵀ_iJ F_kL + F_iJ F⁻ᵀ_kL)
                 + g2 F⁻ᵀ_iJ F⁻ᵀ_kL + g3 F⁻ᵀ_iL F⁻ᵀ_kJ]
    J : (m,) det F
    """
    J = np.linalg.det(F)
    I1 = np.einsum("mij,mij->m", F, F)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(J > 0, np.abs(J) ** (-2.0 / 3.0), np.nan)
        lnJ = np.log(np.where(J > 0, J, np.nan))
    W = np.where(coupled, mu / 2 * (I1 - 3) - mu * lnJ, mu / 2 * (a * I1 - 3))
    one = np.ones_like(J)
    alpha = np.where(coupled, one, a)
    beta = np.where(coupled, -one, -a * I1 / 3)
    g1 = np.where(coupled, 0.0, -2.0 * a / 3)
    g2 = np.where(coupled, 0.0, 2.0 * a * I1 / 9)
    g3 = -beta
    return W, alpha, beta, g1, g2, g3, J


def volumetric_part(J: np.ndarray, kq: np.ndarray, kl: np.ndarray):
    """U, U', U'' of U(J) = kq/2 (J − 1)² + kl/2 (ln J)² (any consistent units), (k,) each."""
    with np.errstate(invalid="ignore", divide="ignore"):
        lnJ = np.log(np.where(J > 0, J, np.nan))
    U = kq / 2 * (J - 1) ** 2 + kl / 2 * lnJ**2
    dU = kq * (J - 1) + kl * lnJ / J
    d2U = kq + kl * (1 - lnJ) / J**2
    return U, dU, d2U
