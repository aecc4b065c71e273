"""Per-element and per-segment CasADi kernels: the single source of the physics.

Every force, stiffness and constraint used anywhere in hydrostat — the
numeric fast path as well as the symbolic step for trajectory optimisation —
is derived here by automatic differentiation from two scalar definitions:

* the strain energy of one hex, E_e(x_e) = Σ_q w_q W_dev(F_q) + U_vol, and
  its volume V_e(x_e) = Σ_q w_q det F_q;
* the unit force of one fibre segment, f(x_i, x_j) = f_L(l/l_opt) (x_j−x_i)/l
  on node i and its negative on node j.

The numeric hex kernel differentiates the energy density W(F) at each quadrature
point and carries the result to the nodes through the constant, sparse map
B_q = ∂vec F_q/∂x (F_q is linear in x): the same exact Hessian as differentiating
E_e twice, for 0.69× the instructions. The symbolic paths differentiate E_e.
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
    the numeric path, in the B-matrix form of :func:`_element_kernel_bform`."""
    return _element_kernel_bform(material, incomp)


def _element_kernel_ad(material, incomp) -> ca.Function:
    """The same outputs as :func:`element_kernel_function`, by differentiating the element energy
    E_e(x) twice: the reference the B-matrix form is tested against (and 1.4× its cost)."""
    args, E, V = element_energy_expressions(material, incomp)
    x = args[0]
    g = ca.gradient(E, x)
    K = ca.jacobian(g, x)  # symmetric; same as the Hessian, but reuses g's graph
    K_upper = ca.vertcat(*[K[int(i), int(j)] for i, j in zip(UPPER_ROWS, UPPER_COLS)])
    return ca.Function(
        "hex_kernel_ad",
        list(args),
        [-g, K_upper, V, ca.gradient(V, x), E],
        ["x", "dNdX", "w", "V0"],
        ["f", "K_upper", "V", "dV", "E"],
    )


def _point_function(material, incomp) -> ca.Function:
    """F ↦ (W, ∂W/∂F, ∂²W/∂F², det F, ∂det/∂F, ∂²det/∂F²) at one quadrature point, F flattened
    column-major (F_kJ at 3J + k); W = W_dev, plus ½κ(det F − 1)² in the displacement formulation.

    Differentiating W of 9 inputs once per point, not E_e of 24 inputs, is what makes the B-matrix
    form cheap: the chain rule through the linear map x ↦ F_q is then a sparse contraction.
    """
    F = ca.SX.sym("F", 3, 3)
    f = ca.vec(F)
    W = material.deviatoric_energy(F)
    J = ca.det(F)
    kappa = incomp.kappa(material)
    if kappa > 0 and incomp.formulation == "displacement":
        W += 0.5 * kappa * (J - 1) ** 2
    C, P = ca.hessian(W, f)
    dJ = ca.gradient(J, f)
    return ca.Function("hex_point", [F], [W, P, C, J, dJ, ca.jacobian(dJ, f)])


def _contract(D, A):
    """B_qᵀ A B_q (24 × 24) for B_q = ∂vec F_q/∂x = D_qᵀ ⊗ I₃ (B_{kJ, ak} = ∂N_a/∂X_J = D_aJ) and a
    symmetric A (9 × 9, read from its upper triangle).

    Block (k, l) of the node pairs (a, b) is M^{kl} = D A^{kl} Dᵀ with A^{kl}_{JL} = A_{kJ, lL}: nine
    products per entry factored as (D (A^{kl} Dᵀ)), and M^{lk} = (M^{kl})ᵀ, so only k ≤ l are formed
    (measured: 32.2k → 29.7k operations per hex against forming all nine blocks).
    """
    K = ca.SX(24, 24)
    for k in range(3):
        for l in range(k, 3):
            Akl = ca.SX(3, 3)
            for J in range(3):
                for L in range(3):
                    i, j = 3 * J + k, 3 * L + l
                    Akl[J, L] = A[min(i, j), max(i, j)]
            M = D @ (Akl @ D.T)
            K[k::3, l::3] += M
            if k < l:
                K[l::3, k::3] += M.T
    return K


def _element_kernel_bform(material, incomp) -> ca.Function:
    """The element kernel through the constant maps B_q = ∂vec F_q/∂x (F_q = X D_q is linear in x):

        f   = −Σ_q w_q B_qᵀ ∂W/∂F(F_q) − s ∂V/∂x,        ∂V/∂x = Σ_q w_q B_qᵀ ∂det/∂F(F_q),
        K   =  Σ_q w_q B_qᵀ [∂²W/∂F²(F_q) + s ∂²det/∂F²(F_q)] B_q + (κ/V0) ∂V/∂x ∂V/∂xᵀ,

    s = κ(V − V0)/V0 in the mixed formulation (0 otherwise; the displacement formulation's
    ½κ(J_q − 1)² is part of W). This is E_e's exact Hessian, equal to :func:`_element_kernel_ad`'s
    to rounding; only the 300 upper entries survive in the generated code.
    """
    x = ca.SX.sym("x", 24)
    dNdX = ca.SX.sym("dNdX", 24 * NQ)
    w = ca.SX.sym("w", NQ)
    V0 = ca.SX.sym("V0")
    kappa = incomp.kappa(material)
    if incomp.formulation not in ("mixed", "displacement"):
        raise ValueError(f"unknown formulation {incomp.formulation!r}; use 'mixed' or 'displacement'")
    mixed = kappa > 0 and incomp.formulation == "mixed"
    point = _point_function(material, incomp)
    X = ca.reshape(x, 3, 8)
    Ds = [ca.reshape(dNdX[q * 24 : (q + 1) * 24], 8, 3) for q in range(NQ)]
    pts = [point(X @ D) for D in Ds]  # (W, P, C, J, ∂J/∂F, ∂²J/∂F²) per point

    def Bt(D, v):
        # B_qᵀ v for v = vec(Y): (B_qᵀ v)_{ak} = Σ_J D_aJ Y_kJ, i.e. vec(Y Dᵀ) node-major
        return ca.vec(ca.reshape(v, 3, 3) @ D.T)

    V = sum(w[q] * pts[q][3] for q in range(NQ))
    E = sum(w[q] * pts[q][0] for q in range(NQ))
    dV = sum(Bt(Ds[q], w[q] * pts[q][4]) for q in range(NQ))
    g = sum(Bt(Ds[q], w[q] * pts[q][1]) for q in range(NQ))
    if mixed:
        s = kappa * (V - V0) / V0
        E += 0.5 * kappa * (V - V0) ** 2 / V0
        g += s * dV
    K = ca.SX(24, 24)
    for q in range(NQ):
        C = pts[q][2] + s * pts[q][5] if mixed else pts[q][2]
        wC = ca.SX(9, 9)
        for i in range(9):
            for j in range(i, 9):
                wC[i, j] = w[q] * C[i, j]
        K += _contract(Ds[q], wC)
    if mixed:
        K += ((kappa / V0) * dV) @ dV.T
    K_upper = ca.vertcat(*[K[int(i), int(j)] for i, j in zip(UPPER_ROWS, UPPER_COLS)])
    return ca.Function("hex_kernel", [x, dNdX, w, V0], [-g, K_upper, V, dV, E],
                       ["x", "dNdX", "w", "V0"], ["f", "K_upper", "V", "dV", "E"])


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


def hex_geometry_function() -> ca.Function:
    """x (24, node-major) → (V = Σ_q w_q det J_q, det J_q at the 2×2×2 Gauss points (8)) of one hex,
    J_q = ∂x/∂ξ(ξ_q): what the step's volume iterations and its inversion check ask of every element,
    in one compiled pass (the same quantities as :meth:`HexMesh.element_volumes` and
    :meth:`HexMesh.jacobian_determinants`)."""
    from .element import gauss_points, shape_gradients

    xi, w = gauss_points()
    dN = shape_gradients(xi)  # (q, 8, 3)
    x = ca.SX.sym("x", 24)
    X = ca.reshape(x, 3, 8)
    dets = [ca.det(X @ ca.DM(dN[q])) for q in range(len(w))]
    V = sum(float(w[q]) * dets[q] for q in range(len(w)))
    return ca.Function("hex_geometry", [x], [V, ca.vertcat(*dets)], ["x"], ["V", "detJ"])
