r"""The fully implicit step, solved numerically, with its exact Jacobian and adjoint.

Whole-movement optimisation needs one discrete map that both of its methods
optimise. It is the fully implicit backward-Euler step of
:func:`hydrostat.fe.symbolic.step_residual` (on the free dofs, with
q⁺ = q + h u⁺):

    R_u = M(u⁺ − u) − h[f_e(q⁺) + A(q⁺) a + f_P(q⁺) + f_ext − αM u⁺ − βK_t(q) u⁺] − G(q⁺)ᵀ λ = 0
    R_λ = (V(q⁺) − V₀) / h = 0.

The full-space method transcribes R symbolically; here R is evaluated with
the numeric kernels (compiled, all cores) and solved by chord iterations

    (u⁺, ν) ← (u⁺, ν) + K̂⁻¹(−R),      ν = −λ,

with the factorised step matrix K̂ of :class:`~hydrostat.fe.step.LinearisedStep`
(its first iterate is the numeric step itself), until ‖R‖∞ ≤ tol · ‖rhs‖∞.

The exact Jacobian in the unknowns (u⁺, ν) is the symmetric saddle point

    J_w = [ (1 + hα)M + hβK_t(q) + h C   G(q⁺)ᵀ ]     C = h K_t(q⁺) + h K_f(q⁺, a) − Σ_e λ_e ∇²V_e(q⁺),
          [ G(q⁺)                          0     ]

which differs from K̂ by the pressure term, K(q⁺) against K(q) and (with
``fibre_stiffness='nonnegative'``) the dropped negative fibre stiffness. The
adjoint of one step solves J_wᵀ μ = −(b, 0) by GMRES with K̂ as preconditioner
(J_w is applied as a sparse product) and gives

    (∂R/∂a)ᵀμ = −h A(q⁺)ᵀ μ_u,   (∂R/∂u)ᵀμ = −M μ_u,
    (∂R/∂q)ᵀμ = C μ_u + G(q⁺)ᵀ μ_λ / h + hβ ∇_q(μ_uᵀ K_t(q) u⁺).

The last term (a third derivative of the strain energy, contracted) and the
volume Hessians ∇²V_e come from per-element CasADi kernels, compiled and
mapped over all hexes like the others.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import casadi as ca
import numpy as np
import scipy.sparse.linalg as spla

from . import kernels
from .assembly import Discretisation, FibreState, TissueState, _Kernel
from .linsolve import make_solver
from .step import LinearisedStep, State
from ..errors import SimulationError


def volume_hessian_function(material, incomp) -> ca.Function:
    """(x, dNdX, w, V0) → ∇²V_e (576): the curvature of one hex's volume (the pressure term of J_w)."""
    args, _, V = kernels.element_energy_expressions(material, incomp)
    H, _ = ca.hessian(V, args[0])
    return ca.Function("hex_volume_hessian", list(args), [ca.densify(ca.reshape(H, 576, 1))], ["x", "dNdX", "w", "V0"], ["H"])


def stiffness_derivative_function(material, incomp) -> ca.Function:
    """(x, dNdX, w, V0, u, μ) → ∇_x(μᵀ ∇²E_e(x) u) (24): the damping term's share of (∂R/∂q)ᵀμ."""
    args, E, _ = kernels.element_energy_expressions(material, incomp)
    x = args[0]
    u, mu = ca.SX.sym("u", 24), ca.SX.sym("mu", 24)
    Ku = ca.jtimes(ca.gradient(E, x), x, u)
    return ca.Function("hex_stiffness_derivative", [*args, u, mu], [ca.densify(ca.gradient(ca.dot(mu, Ku), x))],
                       ["x", "dNdX", "w", "V0", "u", "mu"], ["dKu"])


@dataclass
class ImplicitSolution:
    """One solved implicit step from (x, u) with activations a."""

    x: np.ndarray
    """Start positions (N, 3)."""
    u: np.ndarray
    """Start velocities on the free dofs (n,)."""
    a: np.ndarray
    w: np.ndarray
    """(u⁺, ν = −λ) (n + c,)."""
    x_next: np.ndarray
    """q⁺ as all nodal positions (N, 3)."""
    ls: LinearisedStep
    """The factorised step matrix K̂ (chord matrix and preconditioner)."""
    tissue_next: TissueState
    fibres_next: FibreState
    iterations: int
    residual: float
    """‖R‖∞ / ‖rhs‖∞ at the returned point."""
    exact_solver: object = None
    """A factorisation of J_w near the solution, where the chord iterations made one (a better preconditioner)."""


class ImplicitStep:
    """Solves R = 0 for one step and applies the step's adjoint (module doc).

    ``tol`` is the relative residual the chord iterations reach and ``adjoint_tol``
    GMRES's relative residual. Each solution keeps its own factorisation, so a
    whole movement's adjoint reuses the forward pass's factorisations.
    """

    def __init__(self, disc: Discretisation, h: float, linear_solver: str = "auto", tol: float = 1e-11,
                 max_iterations: int = 40, adjoint_tol: float = 1e-11, fibre_stiffness: str = "nonnegative",
                 jit: bool = True):
        self.disc, self.h = disc, float(h)
        self.linear_solver, self.tol, self.max_iterations = linear_solver, tol, max_iterations
        self.adjoint_tol, self.fibre_stiffness = adjoint_tol, fibre_stiffness
        model = disc.model
        self.alpha, self.beta = model.damping.alpha, model.damping.beta
        mat, inc = model.material, model.incompressibility
        E = disc.n_elements
        self._vol_hess = _Kernel(partial(volume_hessian_function, mat, inc), ("hex_volume_hessian", mat.key(),
                                                                             inc.key(mat)), E, jit)
        self._dK = _Kernel(partial(stiffness_derivative_function, mat, inc), ("hex_stiffness_derivative",
                                                                             mat.key(), inc.key(mat)), E, jit)
        for kern in (self._vol_hess, self._dK):
            kern.set_arg(1, disc.dNdX)
            kern.set_arg(2, disc.wdet)
            kern.set_arg(3, disc.V0[:, None])
        g = np.asarray(model.gravity, dtype=float)
        # gravity enters R as a constant external force M g (the symbolic step's f_ext)
        self.f_ext = disc.M @ np.tile(g, len(disc.free_nodes)) if g.any() else np.zeros(disc.n)
        self.forward_steps = 0
        self.adjoint_steps = 0
        self.gmres_iterations = 0
        self.newton_refreshes = 0
        self.refresh_rate = 0.1
        """Chord contraction per iteration above which the exact Jacobian is factorised."""

    # -- residual --------------------------------------------------------------------
    def residual(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, a: np.ndarray, K_q,
                 ) -> tuple[np.ndarray, np.ndarray, TissueState, FibreState]:
        """R(q, u, u⁺, λ, a) stacked (n + c,), with the tissue and fibre states at q⁺."""
        disc, h = self.disc, self.h
        n = disc.n
        un, nu = w[:n], w[n:]
        xn = x + h * disc.expand(un).reshape(-1, 3)
        tis = disc.tissue(xn)
        fib = disc.fibres(xn)
        f = disc.reduce(tis.f + disc.fibre_force(fib, a)) + self.f_ext
        Mun = disc.M @ un
        Ru = disc.M @ (un - u) - h * (f - self.alpha * Mun - self.beta * (K_q @ un))
        if disc.n_constraints:
            # −G(q⁺)ᵀλ = +G(q⁺)ᵀν
            Gt = np.bincount(disc.el_dofs_full.ravel(), weights=(tis.dV * nu[:, None]).ravel(),
                             minlength=3 * disc.n_nodes)
            Ru = Ru + disc.reduce(Gt)
            Rl = (tis.V - disc.V0) / h
        else:
            Rl = np.zeros(0)
        return np.concatenate([Ru, Rl]), xn, tis, fib

    # -- forward ---------------------------------------------------------------------
    def solve(self, x: np.ndarray, u: np.ndarray, a: np.ndarray, t: float = 0.0) -> ImplicitSolution:
        """Solve the step from positions x (N, 3), free velocities u (n,) with activations a."""
        disc = self.disc
        a = np.asarray(a, dtype=float)
        state = State(t, x, disc.expand(u).reshape(-1, 3), a, np.zeros(disc.n_constraints))
        # the linearised step adds gravity itself (as M g, the same force as self.f_ext)
        ls = LinearisedStep(disc, state, a, self.h, make_solver(self.linear_solver, n=disc.n), None,
                            self.fibre_stiffness)
        K_q = disc.stiffness_matrix(ls.tissue.K)
        ls.K_tissue = K_q
        rhs = ls.rhs(a)
        scale = max(np.abs(rhs).max(), 1e-300)
        solver = ls  # the chord matrix: K̂ first, the exact J_w once K̂ contracts too slowly
        with np.errstate(divide="raise", over="raise", invalid="raise"):
            try:
                w = ls.solve(rhs)
                previous = np.inf
                for it in range(1, self.max_iterations + 1):
                    r, xn, tis, fib = self.residual(x, u, w, a, K_q)
                    err = np.abs(r).max() / scale
                    if err <= self.tol:
                        break
                    if err > self.refresh_rate * previous:
                        # K̂ lacks the pressure term λ∇²V and K(q⁺): under load the chord contracts
                        # slowly, so factorise the exact Jacobian at this iterate (a Newton step)
                        solver = self._factorised(self._jacobian(x, w, a, xn, tis, fib, ls.tissue.K)[0])
                        self.newton_refreshes += 1
                    previous = err
                    w = w + solver.solve(-r, refine=solver is not ls)
                else:
                    raise SimulationError(f"implicit step at t = {t:.4f} s: chord iterations reached "
                                          f"{self.max_iterations} with relative residual {err:.2e} > {self.tol:g}",
                                          0, state)
            except (FloatingPointError, ArithmeticError, np.linalg.LinAlgError, ValueError) as e:
                raise SimulationError(f"implicit step at t = {t:.4f} s failed: {e}", 0, state) from e
        self.forward_steps += 1
        return ImplicitSolution(x, u, a, w, xn, ls, tis, fib, it, err, None if solver is ls else solver)

    def _factorised(self, J):
        """A factorisation of the exact J_w: the step's saddle-point solver, or LU where J_w's upper block
        is not positive (pressure term, fibres on a falling limb)."""
        solver = make_solver(self.linear_solver, n=self.disc.n)
        try:
            solver.factorize(J)
        except np.linalg.LinAlgError:
            solver = make_solver("superlu-kkt")
            solver.factorize(J)
        return solver

    # -- Jacobian and adjoint ------------------------------------------------------------
    def _curvature_blocks(self, x_next, tis, fib, w, a):
        """Element and segment blocks of C = h K_t(q⁺) + h K_f(q⁺, a) − Σ λ_e ∇²V_e(q⁺)."""
        disc, h = self.disc, self.h
        el = h * tis.K
        if disc.n_constraints:
            xe = x_next[disc.mesh.elements].reshape(disc.n_elements, 24)
            (H,) = self._vol_hess(xe)
            lam = -w[disc.n:]
            el = el - lam[:, None] * H
        seg = h * disc.fibre_stiffness_blocks(fib, a, nonnegative=False)
        return el, seg

    def _jacobian(self, x, w, a, x_next, tis, fib, K_q_blocks):
        disc, h = self.disc, self.h
        el, seg = self._curvature_blocks(x_next, tis, fib, w, a)
        cM = 1.0 + h * self.alpha
        el_all = h * el + h * self.beta * K_q_blocks
        if disc.mass_blocks is not None:
            el_all = el_all + cM * disc.mass_blocks
        dV = tis.dV if disc.n_constraints else np.zeros((disc.n_elements, 24))
        return disc.kkt_matrix(cM * disc.mass_diag, el_all, h * seg, dV), el, seg

    def jacobian(self, sol: ImplicitSolution):
        """(J_w, C): the exact ∂R/∂(u⁺, ν) (module doc) and C (n × n) at a solved step."""
        J, el, seg = self._jacobian(sol.x, sol.w, sol.a, sol.x_next, sol.tissue_next, sol.fibres_next,
                                    sol.ls.tissue.K)
        return J.tocsr(), self.disc.stiffness_matrix(el, seg).tocsr()

    def adjoint(self, sol: ImplicitSolution, b: np.ndarray):
        """For the sensitivity b = ∂J/∂u⁺ (n,) of the step's output: (∂J/∂q, ∂J/∂u, ∂J/∂a) through the step.

        Solves J_wᵀ μ = −(b, 0) (J_w symmetric) by GMRES preconditioned with the
        step's factorisation, then applies the products of the module doc.
        """
        disc, h = self.disc, self.h
        n = disc.n
        J, C = self.jacobian(sol)
        rhs = np.concatenate([-b, np.zeros(disc.n_constraints)])
        norm = np.abs(rhs).max()
        if norm == 0.0:
            return np.zeros(n), np.zeros(n), np.zeros(disc.m)
        pre = sol.exact_solver if sol.exact_solver is not None else sol.ls
        # J_w (u⁺, ν) is symmetric, so a factorisation near it preconditions J_wᵀ = J_w directly
        A = spla.LinearOperator(J.shape, matvec=lambda v: J @ v, dtype=float)
        P = spla.LinearOperator(J.shape, matvec=lambda v: pre.solve(v, refine=False), dtype=float)
        count = [0]

        def cb(_):
            count[0] += 1

        mu0 = pre.solve(rhs)
        mu, info = spla.gmres(A, rhs, x0=mu0, M=P, rtol=self.adjoint_tol, atol=0.0, restart=50, maxiter=200,
                              callback=cb, callback_type="pr_norm")
        if info != 0:
            res = np.abs(J @ mu - rhs).max() / norm
            raise SimulationError(f"adjoint of the step at t = {sol.ls.state.t:.4f} s: GMRES stopped "
                                  f"(info {info}) at relative residual {res:.2e}", 0, sol.ls.state)
        self.gmres_iterations += count[0]
        self.adjoint_steps += 1
        mu_u = mu[:n]
        mu_l = mu[n:]  # multiplier of the ν column, i.e. of R_λ with the symmetric sign convention
        A_next = disc.activation_force_matrix(sol.fibres_next)[disc.free_dofs_full]
        grad_a = -h * (A_next.T @ mu_u)
        grad_u = -(disc.M @ mu_u)
        grad_q = C @ mu_u
        if disc.n_constraints:
            grad_q = grad_q + (J[:n, n:] @ mu_l) / h
        if self.beta:
            E = disc.n_elements
            xe = sol.x[disc.mesh.elements].reshape(E, 24)
            ue = disc.expand(sol.w[:n])[disc.el_dofs_full]
            me = disc.expand(mu_u)[disc.el_dofs_full]
            (dK,) = self._dK(xe, None, None, None, ue, me)
            full = np.bincount(disc.el_dofs_full.ravel(), weights=dK.ravel(), minlength=3 * disc.n_nodes)
            grad_q = grad_q + h * self.beta * disc.reduce(full)
        return grad_q, grad_u, grad_a
