r"""Static stiffness of the constrained (incompressible) model seen by chosen nodes along a direction.

A load F spread evenly over n nodes along the unit direction d is the nodal
force F b, with b = (1/n) Σ_i e_i ⊗ d on the free dofs; bᵀΔq is then the
nodes' mean displacement along d, so F·bᵀΔq is the work of the load. The
static response with the incompressibility constraints in force solves

    [ K  Gᵀ ] [x]   [b]
    [ G  0  ] [μ] = [0],        c = bᵀx,   k = 1 / c,

with K = K_t + K_f(a) (+ λ∇²V, the constraint curvature of the current
pressures) the tangent stiffness at the current state: one solve with one
factorisation. Equivalently (the variational form used below)

    k(a) = min { xᵀ K(a) x : G x = 0, bᵀx = 1 },

the smallest strain energy (×2) of a constrained deflection with unit mean
displacement; the minimiser is x̂ = x / c.

Sensitivity. Each fibre's stiffness is linear in its activation, K(a) =
K_0 + Σ_j a_j K_j (K_j: exciter j's active fibre blocks at a_j = 1), so by
the envelope theorem ∂k/∂a_j = x̂ᵀ K_j x̂ — no further solve. The first-order
model about a₀ is therefore k_lin(a) = x̂₀ᵀ K(a) x̂₀: the energy of the old
deflection shape at the new activations. Because k is a minimum of functions
linear in a it is concave, and the model's error is exactly

    k_lin(a) − k(a) = (x̂₀ − x̂_a)ᵀ K(a) (x̂₀ − x̂_a) ≥ 0,

the energy of the change of deflection shape: the model never underestimates
and is exact when the shape does not change (e.g. one muscle dominating the
deflection's energy). :func:`linear_model_error` measures it.

The fibre tangent here is the exact one (including the negative axial part of
segments on a falling limb of f_L), whatever the step's ``fibre_stiffness``.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import validate
from ..errors import HydrostatError
from .linsolve import make_solver


def load_vector(disc, nodes, direction) -> np.ndarray:
    """b (n,) on the free dofs: 1/len(nodes) × the unit ``direction`` at each of ``nodes``."""
    nodes = np.atleast_1d(np.asarray(nodes))
    if nodes.size == 0:
        raise validate.ParameterError("nodes", nodes.tolist(), "at least one node", "nodes whose stiffness is measured")
    if nodes.dtype.kind not in "iu" or (nodes < 0).any() or (nodes >= disc.n_nodes).any():
        raise validate.ParameterError("nodes", nodes.tolist(), f"node indices in [0, {disc.n_nodes})",
                                      "nodes whose stiffness is measured")
    d = unit_direction(direction)
    dof = disc.dof[nodes]
    fixed = nodes[(dof < 0).any(axis=1)]
    if fixed.size:
        raise validate.ParameterError("nodes", fixed.tolist(), "free (not fixed) nodes",
                                      "a fixed node does not move, so it has no stiffness")
    b = np.zeros(disc.n)
    np.add.at(b, dof.ravel(), np.tile(d, len(nodes)) / len(nodes))
    return b


def unit_direction(direction) -> np.ndarray:
    d = validate.reals("direction", direction, "direction of the stiffness (3 components)", shape=(3,))
    norm = float(np.linalg.norm(d))
    if norm <= 1e-12:
        raise validate.ParameterError("direction", d.tolist(), "a nonzero vector",
                                      "direction of the stiffness (3 components)")
    return d / norm


_VOLUME_HESSIAN: list = []


def volume_hessians(disc, x: np.ndarray) -> np.ndarray:
    """∇²V_e (E, 576) of every element at nodal positions x (N, 3), by CasADi AD (built once)."""
    if not _VOLUME_HESSIAN:
        from .kernels import NQ, _deformation_gradients

        xs = ca.SX.sym("x", 24)
        dNdX = ca.SX.sym("dNdX", 24 * NQ)
        w = ca.SX.sym("w", NQ)
        V = sum(w[q] * ca.det(F) for q, F in enumerate(_deformation_gradients(xs, dNdX)))
        _VOLUME_HESSIAN.append(ca.Function("hex_volume_hessian", [xs, dNdX, w], [ca.reshape(ca.hessian(V, xs)[0], 576, 1)]))
    f = _VOLUME_HESSIAN[0]
    xe = x[disc.mesh.elements].reshape(disc.n_elements, 24)
    return np.asarray(f.map(disc.n_elements)(xe.T, disc.dNdX.T, disc.wdet.T)).T


class StiffnessSystem:
    """The factorised static system [K Gᵀ; G 0] of one linearised step, at activations ``a``.

    Built from a :class:`~hydrostat.fe.step.LinearisedStep`'s tissue and fibre
    states (no re-evaluation of the kernels); ``pressure`` are the hard
    constraints' static multipliers (the step's impulses / h) whose curvature
    λ∇²V enters K. The static K need not have a positive diagonal (exact fibre
    tangent, pressure curvature), so the default solver is a full sparse LU of
    the KKT matrix rather than the step's regularised Cholesky.
    """

    def __init__(self, ls, a, linear_solver: str = "superlu-kkt", pressure=None):
        disc = self.disc = ls.disc
        self.a = np.asarray(a, dtype=float)
        self.fib = ls.fib
        el = ls.tissue.K
        hard = disc.n_constraints > 0
        if hard and pressure is not None and np.any(pressure):
            HV = volume_hessians(disc, ls.state.x)
            # static equilibrium: f_e + f_f + Gᵀλ_s = 0 ⇒ tangent K = −∂(f + Gᵀλ_s)/∂q = K_t − λ_s ∇²V
            el = el - np.asarray(pressure)[:, None] * HV
        self.fibre_blocks = disc.fibre_stiffness_blocks(ls.fib, self.a, nonnegative=False)
        dV = ls.tissue.dV if hard else np.zeros((disc.n_elements, 24))
        self.matrix = disc.kkt_matrix(np.zeros(disc.n), el, self.fibre_blocks, dV)
        self.solver = make_solver(linear_solver, n=disc.n)
        self.solver.factorize(self.matrix)
        self._active = None

    def deflection(self, b: np.ndarray) -> np.ndarray:
        """x (n,) with [K Gᵀ; G 0][x; μ] = [b; 0]."""
        rhs = np.zeros(self.disc.kkt_size)
        rhs[: self.disc.n] = b
        return np.asarray(self.solver.solve(rhs, True)).ravel()[: self.disc.n]

    def measure(self, b: np.ndarray) -> "StiffnessMeasurement":
        x = self.deflection(b)
        c = float(b @ x)
        if not c > 0:
            raise HydrostatError(f"the constrained stiffness is not positive (compliance bᵀK⁻¹b = {c:.3g}): the "
                                 "state is statically unstable along this direction")
        xh = x / c
        return StiffnessMeasurement(1.0 / c, self.gradient(xh), xh)

    def gradient(self, xh: np.ndarray) -> np.ndarray:
        """∂k/∂a_j = x̂ᵀ K_j x̂ for all exciters (m,)."""
        disc = self.disc
        if disc.m == 0 or disc.n_segments == 0:
            return np.zeros(disc.m)
        full = disc.expand(xh)
        xs = full[disc.seg_dofs_full]  # (S, 6); fixed dofs are zero
        Ka = self.fib.Ka.reshape(-1, 6, 6)
        e = np.einsum("si,sij,sj->s", xs, Ka, xs) * disc.segments.max_force
        return np.asarray(disc.excitation.T @ e).ravel()


@dataclass
class StiffnessMeasurement:
    k: float
    """Stiffness, N/m."""
    gradient: np.ndarray
    """∂k/∂a (m,), N/m per unit activation."""
    shape: np.ndarray
    """x̂ (n,): the deflection with unit mean displacement along the direction."""

    def linear(self, a, a0) -> float:
        """The first-order model k + ∇k·(a − a0)."""
        return float(self.k + self.gradient @ (np.asarray(a, dtype=float) - np.asarray(a0, dtype=float)))


def stiffness_system(sim, a=None, state=None) -> StiffnessSystem:
    """The factorised static system of ``sim`` at ``state`` (default: its current one) and activations ``a``."""
    a = sim.check_activation(sim.state.a if a is None and len(sim.state.a) == sim.m else a)
    old = sim.state
    if state is not None:
        sim.state = state
    try:
        ls = sim.linearise(stiffness_activation=a)
    finally:
        sim.state = old
    s = state or old
    pressure = s.constraint_impulse / sim.settings.h if len(s.constraint_impulse) == sim.disc.n_constraints else None
    return StiffnessSystem(ls, a, pressure=pressure)


def stiffness(sim, nodes, direction, a=None, state=None, gradient: bool = False):
    """Static stiffness (N/m) of ``nodes`` along ``direction`` at ``sim``'s current state and activations ``a``.

    The force per mean displacement of the nodes along the direction of a
    load spread evenly over them, with the incompressibility constraints in
    force (module doc). ``gradient=True`` returns (k, ∂k/∂a).
    """
    b = load_vector(sim.disc, nodes, direction)
    meas = stiffness_system(sim, a, state).measure(b)
    return (meas.k, meas.gradient) if gradient else meas.k


def linear_model_error(sim, nodes, direction, a0, a, state=None) -> dict:
    """The first-order model's error at ``a`` about ``a0``: {k, k_linear, relative_error} (k_linear ≥ k)."""
    k0, g = stiffness(sim, nodes, direction, a0, state, gradient=True)
    k = stiffness(sim, nodes, direction, a, state)
    lin = float(k0 + g @ (np.asarray(a, dtype=float) - np.asarray(a0, dtype=float)))
    return {"k0": k0, "k": k, "k_linear": lin, "relative_error": (lin - k) / k}
