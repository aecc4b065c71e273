"""Constitutive laws as CasADi expression factories.

A material is a small frozen dataclass with one method,
``deviatoric_energy(F)``, that returns the strain-energy density (J/m³) as a
CasADi expression of the deformation gradient. Stress and tangent are never
written by hand: they come from automatic differentiation of this energy.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca


def invariants(F):
    """Deviatoric invariants (Ī1, Ī2, J) of C̄ = J^(−2/3) FᵀF."""
    C = F.T @ F
    J = ca.det(F)
    I1 = ca.trace(C)
    I2 = 0.5 * (I1**2 - ca.trace(C @ C))
    return J ** (-2.0 / 3.0) * I1, J ** (-4.0 / 3.0) * I2, J


@dataclass(frozen=True)
class MooneyRivlin:
    """Five-parameter incompressible Mooney–Rivlin solid (Pa).

    W = c10(Ī1−3) + c01(Ī2−3) + c11(Ī1−3)(Ī2−3) + c20(Ī1−3)² + c02(Ī2−3)².
    Defaults are Buchaillard et al. 2009's tongue tissue: rest shear modulus
    μ = 2(c10 + c01) = 2074 Pa.
    """

    c10: float = 1037.0
    """Coefficient of (Ī1 − 3), Pa."""
    c01: float = 0.0
    """Coefficient of (Ī2 − 3), Pa."""
    c11: float = 0.0
    """Coefficient of (Ī1 − 3)(Ī2 − 3), Pa."""
    c20: float = 486.0
    """Coefficient of (Ī1 − 3)², Pa."""
    c02: float = 0.0
    """Coefficient of (Ī2 − 3)², Pa."""

    @property
    def shear_modulus(self) -> float:
        """Rest shear modulus μ = 2(c10 + c01)."""
        return 2.0 * (self.c10 + self.c01)

    def deviatoric_energy(self, F):
        I1, I2, _ = invariants(F)
        a, b = I1 - 3.0, I2 - 3.0
        return self.c10 * a + self.c01 * b + self.c11 * a * b + self.c20 * a**2 + self.c02 * b**2

    def __post_init__(self):
        from ..validate import real

        for name in ("c10", "c01", "c11", "c20", "c02"):
            real(f"material.{name}", getattr(self, name), "Mooney–Rivlin coefficient, Pa", minimum=-1e9, maximum=1e9)
        if self.c10 + self.c01 <= 0:
            from ..validate import ParameterError

            raise ParameterError("material.c10", self.c10, "such that the shear modulus 2(c10 + c01) > 0",
                                 "Mooney–Rivlin coefficient, Pa")

    def key(self) -> tuple:
        return ("MooneyRivlin", self.c10, self.c01, self.c11, self.c20, self.c02)


@dataclass(frozen=True)
class NeoHookean(MooneyRivlin):
    """Incompressible neo-Hookean solid: Mooney–Rivlin with only c10 = μ/2."""

    c20: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        from ..validate import ParameterError

        for name in ("c01", "c11", "c20", "c02"):  # else it would be a Mooney–Rivlin solid under another name
            if getattr(self, name) != 0:
                raise ParameterError(f"material.{name}", getattr(self, name), "0 for a neo-Hookean solid "
                                     "(only c10); use MooneyRivlin for higher-order terms",
                                     "Mooney–Rivlin coefficient, Pa")


def cauchy_stress_function(material: MooneyRivlin) -> ca.Function:
    """σ(F) = J⁻¹ (∂W/∂F) Fᵀ of the deviatoric energy, as a CasADi Function.

    The hydrostatic part is the pressure of the incompressibility constraint
    (or of the bulk term) and is not included.
    """
    F = ca.SX.sym("F", 3, 3)
    W = material.deviatoric_energy(F)
    P = ca.jacobian(W, F[:]).reshape((3, 3))
    sigma = P @ F.T / ca.det(F)
    return ca.Function("cauchy_stress", [F], [sigma], ["F"], ["sigma"])
