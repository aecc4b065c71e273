"""Per-element and per-segment CasADi kernels: the single source of the physics.

Every force, stiffness and constraint used anywhere in hydrostat — the
numeric fast path as well as the symbolic step for trajectory optimisation —
is derived here by automatic differentiation from two scalar definitions:

* the strain energy of one hex, E_e(x_e) = Σ_q w_q W_dev(F_q) + U_vol, and
  its volume V_e(x_e) = Σ_q w_q det F_q;
* the unit force of one fibre segment, f(x_i, x_j) = f_L(l/l_opt) (x_j−x_i)/l
  on node i and its negative on node j.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from .forcelength import PassiveExponential, blemker_active

NQ = 8  # quadrature points per hex

#: the element stiffness K_e (24 × 24) is symmetric: kernels output its upper triangle, row by row
#: (300 of 576 entries; measured 49k against 63k instructions in the compiled hex kernel)
UPPER_ROWS, UPPER_COLS = (a.astype(np.int64) for a in np.triu_indices(24))
#: position in the upper-triangle layout of each entry (a, b) of the full block, row-major
UPPER_OF_FULL = np.zeros((24, 24), dtype=np.int64)
UPPER_OF_FULL[UPPER_ROWS, UPPER_COLS] = UPPER_OF_FULL[UPPER_COLS, UPPER_ROWS] = np.arange(len(UPPER_ROWS))
UPPER_OF_FULL = UPPER_OF_FULL.ravel()


@dataclass(frozen=True)
class Incompressibility:
    """How the tissue resists volume change (SPEC §1)."""

    hard: bool = True
    """Hold every element's volume by a constraint row in G (mixed u–P, Q1-P0)."""
    bulk_modulus: float | None = None
    """κ of the soft bulk energy ½κ(J−1)² in Pa; ``None`` means 10·c10, ArtiSynth's tongue setting."""
    formulation: Literal["mixed", "displacement"] = "mixed"
    """'mixed': one dilatation per hex, J = V_e/V_e0 (mean dilatation, no locking);
    'displacement': J at every Gauss point (the classic locking element, for comparison)."""

    def __post_init__(self):
        from .. import validate as v

        if not isinstance(self.hard, bool):
            raise v.ParameterError("incompressibility.hard", self.hard, "True or False",
                                   "hold element volumes by hard constraints")
        if self.bulk_modulus is not None:
            v.nonnegative("incompressibility.bulk_modulus", self.bulk_modulus,
                          "bulk modulus κ of the soft volume term, Pa (None: 10·c10)", maximum=1e12)
        v.choice("incompressibility.formulation", self.formulation, ("mixed", "displacement"),
                 "how the dilatation is sampled")

    def kappa(self, material) -> float:
        return 10.0 * material.c10 if self.bulk_modulus is None else float(self.bulk_modulus)

    def key(self, material) -> tuple:
        return ("Incompressibility", self.hard, self.kappa(material), self.formulation)


def _deformation_gradients(x, dNdX):
    """F_q = Σ_a x_a ⊗ ∂N_a/∂X at each quadrature point; x is 24 (node-major)."""
    X = ca.reshape(x, 3, 8)  # column a = node a
    return [X @ ca.reshape(dNdX[q * 24 : (q + 1) * 24], 8, 3) for q in range(NQ)]


def element_energy_expressions(material, incomp: Incompressibility):
    """Symbols and expressions of one hex: (x, dNdX, w, V0) → (E, V)."""
    x = ca.SX.sym("x", 24)
    dNdX = ca.SX.sym("dNdX", 24 * NQ)  # per q: ∂N/∂X as an (8, 3) block, column-major
    w = ca.SX.sym("w", NQ)  # w_q det J0
    V0 = ca.SX.sym("V0")
    Fs = _deformation_gradients(x, dNdX)
    dets = [ca.det(F) for F in Fs]
    V = sum(w[q] * dets[q] for q in range(NQ))
    E = sum(w[q] * material.deviatoric_energy(Fs[q]) for q in range(NQ))
    kappa = incomp.kappa(material)
    if kappa > 0:
        if incomp.formulation == "mixed":
            E += 0.5 * kappa * (V - V0) ** 2 / V0
        elif incomp.formulation == "displacement":
            E += sum(w[q] * 0.5 * kappa * (dets[q] - 1) ** 2 for q in range(NQ))
        else:
            raise ValueError(f"unknown formulation {incomp.formulation!r}; use 'mixed' or 'displacement'")
    return (x, dNdX, w, V0), E, V


def element_force_function(material, incomp) -> ca.Function:
    """(x, dNdX, w, V0) → (f = −∂E/∂x, V, ∂V/∂x): what the symbolic step needs."""
    args, E, V = element_energy_expressions(material, incomp)
    x = args[0]
    f = -ca.gradient(E, x)
    return ca.Function("hex_force", list(args), [f, V, ca.gradient(V, x), E], ["x", "dNdX", "w", "V0"], ["f", "V", "dV", "E"])


def element_kernel_function(material, incomp) -> ca.Function:
    """(x, dNdX, w, V0) → (f, upper triangle of K = ∂²E/∂x² (300, :data:`UPPER_ROWS`), V, ∂V/∂x, E):
    the numeric path."""
    args, E, V = element_energy_expressions(material, incomp)
    x = args[0]
    g = ca.gradient(E, x)
    K = ca.jacobian(g, x)  # symmetric; same as the Hessian, but reuses g's graph
    K_upper = ca.vertcat(*[K[int(i), int(j)] for i, j in zip(UPPER_ROWS, UPPER_COLS)])
    return ca.Function(
        "hex_kernel",
        list(args),
        [-g, K_upper, V, ca.gradient(V, x), E],
        ["x", "dNdX", "w", "V0"],
        ["f", "K_upper", "V", "dV", "E"],
    )


def full_blocks(upper: np.ndarray) -> np.ndarray:
    """(E, 576) row-major 24 × 24 blocks from their upper triangles (E, 300)."""
    return upper[:, UPPER_OF_FULL]


def upper_blocks(full: np.ndarray) -> np.ndarray:
    """(E, 300) upper triangles of symmetric (E, 576) blocks."""
    return np.asarray(full).reshape(-1, 24, 24)[:, UPPER_ROWS, UPPER_COLS]


def segment_force_expressions(passive: PassiveExponential):
    """Unit active and passive forces of one fibre segment on its two nodes.

    f_active = f_L(l/l_opt) n on node i and −f_L n on node j, n = (x_j − x_i)/l:
    the force at F_max = 1, a = 1. The passive force has the same form with f_P.
    """
    xi = ca.SX.sym("xi", 3)
    xj = ca.SX.sym("xj", 3)
    lopt = ca.SX.sym("lopt")
    d = xj - xi
    l = ca.norm_2(d)
    n = d / l
    r = l / lopt
    fa = ca.vertcat(blemker_active(r) * n, -blemker_active(r) * n)
    fp = ca.vertcat(passive(r) * n, -passive(r) * n)
    return (xi, xj, lopt), fa, fp, l


def segment_kernel_function(passive: PassiveExponential) -> ca.Function:
    """(x_i, x_j, l_opt) → unit active/passive forces (6) and stiffnesses K = −∂f/∂x (36)."""
    (xi, xj, lopt), fa, fp, l = segment_force_expressions(passive)
    x = ca.vertcat(xi, xj)
    Ka = -ca.jacobian(fa, x)
    Kp = -ca.jacobian(fp, x)
    return ca.Function(
        "segment_kernel",
        [xi, xj, lopt],
        [fa, ca.reshape(Ka, 36, 1), fp, ca.reshape(Kp, 36, 1), l],
        ["xi", "xj", "lopt"],
        ["fa", "Ka", "fp", "Kp", "l"],
    )


def segment_force_function(passive: PassiveExponential) -> ca.Function:
    (xi, xj, lopt), fa, fp, l = segment_force_expressions(passive)
    return ca.Function("segment_force", [xi, xj, lopt], [fa, fp], ["xi", "xj", "lopt"], ["fa", "fp"])
