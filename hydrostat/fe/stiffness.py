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
        self._x = ls.state.x
        self._HV = None
        if hard and pressure is not None and np.any(pressure):
            # static equilibrium: f_e + f_f + Gᵀλ_s = 0 ⇒ tangent K = −∂(f + Gᵀλ_s)/∂q = K_t − λ_s ∇²V
            el = el - np.asarray(pressure)[:, None] * self.volume_hessians()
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

    def volume_hessians(self) -> np.ndarray:
        """∇²V_e (E, 576) at this system's state (computed once)."""
        if self._HV is None:
            self._HV = volume_hessians(self.disc, self._x)
        return self._HV

    def pressure_gradient(self, xh: np.ndarray, dpressure: np.ndarray) -> np.ndarray:
        r"""∂k/∂a (m,) through the pressures p(a) with ∂p/∂a = ``dpressure`` (E, m).

        K depends on the pressures through −Σ_e p_e ∇²V_e, so by the envelope theorem
        ∂k/∂p_e = −x̂_eᵀ ∇²V_e x̂_e and ∂k/∂a_j = −Σ_e (∂p_e/∂a_j) x̂_eᵀ ∇²V_e x̂_e.
        """
        disc = self.disc
        xe = disc.expand(xh).reshape(-1, 3)[disc.mesh.elements].reshape(disc.n_elements, 24)
        s = np.einsum("ei,eij,ej->e", xe, self.volume_hessians().reshape(-1, 24, 24), xe)
        return -np.asarray(dpressure).T @ s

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


@dataclass
class StiffnessMaximum:
    k: float
    """Largest stiffness found, N/m (attained at ``a``)."""
    a: np.ndarray
    """Activations (m,) that attain it."""
    upper_bound: float
    """Certified upper bound on the maximum (the cutting-plane LP's value), N/m."""
    iterations: int
    posture_displacement: np.ndarray | None = None
    """First-order static displacement of the posture rows at ``a`` (rows,), m."""


def max_stiffness(sim, nodes, direction, posture_nodes=None, tolerance: float = 5e-4, state=None,
                  rel_gap: float = 1e-3, max_iter: int = 60) -> StiffnessMaximum:
    r"""The largest static stiffness any activations 0 ≤ a ≤ 1 give, optionally while holding a posture.

        max_a k(a)   s.t.  0 ≤ a ≤ 1,   |J_p D a|_∞ ≤ tolerance  (if ``posture_nodes``),

    at ``sim``'s state (default: the current one), with the state's constraint pressures. k is concave
    (module doc), so this is a convex problem, solved by Kelley's cutting planes: with the
    supergradients of the iterates a_i, k(a) ≤ k(a_i) + ∇k(a_i)·(a − a_i) for all a, and

        max t  s.t.  t ≤ k(a_i) + ∇k(a_i)·(a − a_i)  (all i),  posture rows,  0 ≤ a ≤ 1

    (an LP, scipy HiGHS) bounds the maximum from above while the best k(a_i) bounds it from below;
    iterations stop when the gap is below ``rel_gap`` (relative). Posture: D (n × m) is the static
    response of the constrained system to each exciter's force at full activation,
    [K Gᵀ; G 0][D; ·] = [A; 0] with K at a = 0, so D a is the first-order static displacement the
    activations cause; J_p picks the x, y, z rows of ``posture_nodes``. This is a model of a held
    posture only to first order: the hydrostatic pressure the co-contraction raises and the change of
    geometry it causes (fibre lengths off the plateau of f_L) are not in k here.
    """
    from scipy.optimize import linprog

    disc = sim.disc
    b = load_vector(disc, nodes, direction)
    m = disc.m
    ls_state = state or sim.state
    rows = None
    if posture_nodes is not None:
        tolerance = validate.positive("tolerance", tolerance, "largest posture displacement, m")
        S0 = stiffness_system(sim, np.zeros(m), state)
        old = sim.state
        sim.state = ls_state
        try:
            A = sim.linearise().activation_forces[disc.free_dofs_full]
        finally:
            sim.state = old
        D = np.column_stack([S0.deflection(A[:, j]) for j in range(m)])
        P = posture_matrix(disc, posture_nodes)
        rows = P @ D
    cuts_A, cuts_b = [], []
    a = np.zeros(m)
    best_k, best_a, ub = -np.inf, a, np.inf
    for it in range(1, max_iter + 1):
        meas = stiffness_system(sim, a, state).measure(b)
        if meas.k > ub * (1 + 1e-6):
            raise HydrostatError(f"max_stiffness: k = {meas.k:.6g} N/m at the LP's point exceeds its bound "
                                 f"{ub:.6g}: k is not concave here (the constrained stiffness is indefinite)")
        if meas.k > best_k:
            best_k, best_a = meas.k, a.copy()
        cuts_A.append(np.r_[-meas.gradient, 1.0])
        cuts_b.append(meas.k - meas.gradient @ a)
        A_ub, b_ub = np.array(cuts_A), np.array(cuts_b)
        if rows is not None:
            A_ub = np.vstack([A_ub, np.c_[rows, np.zeros(len(rows))], np.c_[-rows, np.zeros(len(rows))]])
            b_ub = np.r_[b_ub, np.full(2 * len(rows), tolerance)]
        res = linprog(np.r_[np.zeros(m), -1.0], A_ub=A_ub, b_ub=b_ub, bounds=[(0.0, 1.0)] * m + [(None, None)],
                      method="highs")
        if res.status != 0:
            raise HydrostatError(f"max_stiffness: the cutting-plane LP failed ({res.message})")
        a, ub = np.clip(res.x[:m], 0.0, 1.0), float(res.x[m])
        if ub - best_k <= rel_gap * best_k:
            break
    return StiffnessMaximum(best_k, best_a, ub, it, None if rows is None else rows @ best_a)


def posture_matrix(disc, nodes) -> "np.ndarray":
    """J_p (3·len(nodes), n): the x, y, z displacement rows of ``nodes`` on the free dofs."""
    nodes = np.atleast_1d(np.asarray(nodes, dtype=np.int64))
    load_vector(disc, nodes, (1.0, 0.0, 0.0))  # checks the nodes (free, in the mesh)
    J = np.zeros((3 * len(nodes), disc.n))
    for r, (i, c) in enumerate((i, c) for i in nodes for c in range(3)):
        J[r, disc.dof[i, c]] = 1.0
    return J
