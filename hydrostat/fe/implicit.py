r"""The fully implicit step, solved numerically, with its exact Jacobian and adjoint.

Whole-movement optimisation needs one discrete map that both of its methods
optimise. It is the fully implicit backward-Euler step of
:func:`hydrostat.fe.symbolic.step_residual` (on the free dofs, with
q⁺ = q + h u⁺):

    R_u = M(u⁺ − u) − h[f_e(q⁺) + A(q⁺) a + f_P(q⁺) + f_ext − αM u⁺ − βK_t(q) u⁺] − G(q⁺)ᵀ λ = 0
    R_λ = (V(q⁺) − V₀) / h = 0.

The full-space method transcribes R symbolically; here R is evaluated with
the numeric kernels (compiled, all cores; the residual needs forces only, a
tenth of the cost of forces and stiffness) and solved by chord iterations

    (u⁺, ν) ← (u⁺, ν) − Ĵ⁻¹ R,      ν = −λ,

until ‖R‖∞ ≤ tol · ‖rhs‖∞ (rhs: the linearised step's right-hand side). Ĵ is
the most recent factorisation of the exact Jacobian in the unknowns (u⁺, ν),
the symmetric saddle point

    J_w = [ (1 + hα)M + hβK_t(q) + h C   G(q⁺)ᵀ ]     C = h K_t(q⁺) + h K_f(q⁺, a) − Σ_e λ_e ∇²V_e(q⁺),
          [ G(q⁺)                          0     ]

carried from step to step and factorised afresh at the iterate only when the
iterations contract too slowly. (The linearised step's matrix K̂ lacks the
pressure term λ∇²V, K(q⁺) against K(q) and, with ``fibre_stiffness=
'nonnegative'``, the negative fibre stiffness; under load it contracts by
only ~0.3 per iteration, against ~10⁻² for a J_w a few steps old. Measured
on the ArtiSynth tongue's protrusion, 30 steps, interleaved in one run: 203
against 671 ms per step (medians of 3) for chord iterations on K̂ with Newton
refreshes, positions equal to 1e-14 m.) The start is the predictor a
movement passes (its last two steps' solutions extrapolated), or the
linearised step's solution where a fresh Newton step does not reduce R.

The adjoint of one step solves J_wᵀ μ = −(b, 0) with a factorisation of J_w
at the solution (refined; GMRES preconditioned by it if needed) and gives

    (∂R/∂a)ᵀμ = −h A(q⁺)ᵀ μ_u,   (∂R/∂u)ᵀμ = −M μ_u,
    (∂R/∂q)ᵀμ = C μ_u + G(q⁺)ᵀ μ_λ / h + hβ ∇_q(μ_uᵀ K_t(q) u⁺).

The last term (a third derivative of the strain energy, contracted) and the
volume Hessians ∇²V_e come from per-element CasADi kernels, compiled and
mapped over all hexes like the others.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial

import casadi as ca
import numpy as np
import scipy.sparse as sp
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
    t: float
    """Time at the start of the step."""
    K_q: np.ndarray
    """Element stiffness blocks K_t(q) (E, 576) at the start (the damping term's matrix)."""
    tissue_next: TissueState
    fibres_next: FibreState
    iterations: int
    residual: float
    """‖R‖∞ / ‖rhs‖∞ at the returned point."""
    scale: float
    """‖rhs‖∞ of the linearised step at the start: M u + h f(q, a), (V₀ − V(q))/h."""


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
        self.chord_iterations = 0
        self.newton_refreshes = 0
        """Factorisations of J_w in the forward steps."""
        self.robust_starts = 0
        """Steps that fell back to the linearised step's solution as their start."""
        self._chord = None
        self._solvers: dict[str, object] = {}
        self.seconds = {"residual": 0.0, "chord_solve": 0.0, "factorisation": 0.0}
        """Wall time of the forward steps by phase, summed over the steps."""
        self.max_halvings = 4
        """Halvings of a chord step that does not reduce the residual before the matrix is refreshed."""
        self.refresh_rate = 0.1
        """Chord contraction per iteration above which the exact Jacobian is factorised again."""

    # -- residual --------------------------------------------------------------------
    def _Ku(self, K_blocks: np.ndarray, v: np.ndarray) -> np.ndarray:
        """K v (n,) from element blocks: Σ_e K_e v_e scattered, without assembling K."""
        disc = self.disc
        ve = disc.expand(v)[disc.el_dofs_full]
        Kv = np.einsum("eij,ej->ei", K_blocks.reshape(-1, 24, 24), ve)
        return disc.reduce(np.bincount(disc.el_dofs_full.ravel(), weights=Kv.ravel(), minlength=3 * disc.n_nodes))

    def _Gt(self, dV: np.ndarray, v: np.ndarray) -> np.ndarray:
        """G(q)ᵀ v (n,) for one value per constraint: row e of G is ∂V_e/∂x (``dV``, (E, 24))."""
        disc = self.disc
        full = np.bincount(disc.el_dofs_full.ravel(), weights=(dV * v[:, None]).ravel(), minlength=3 * disc.n_nodes)
        return disc.reduce(full)

    def _segment_product(self, seg_blocks: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Σ_s K_s v_s (n,) from segment blocks (S, 36)."""
        disc = self.disc
        if not disc.n_segments:
            return np.zeros(disc.n)
        vs = disc.expand(v)[disc.seg_dofs_full]
        Kv = np.einsum("sij,sj->si", seg_blocks.reshape(-1, 6, 6), vs)
        return disc.reduce(disc.scatter_full(Kv))

    def residual(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, a: np.ndarray, K_q: np.ndarray,
                 load: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, TissueState, FibreState]:
        """R(q, u, u⁺, λ, a) stacked (n + c,), with the tissue (forces only) and fibre states at q⁺;
        ``K_q``: the element blocks (E, 576) of K_t(q); ``load``: the external forces on the free dofs (n,)
        held over the step, gravity included (default: gravity's alone)."""
        disc, h = self.disc, self.h
        n = disc.n
        un, nu = w[:n], w[n:]
        xn = x + h * disc.expand(un).reshape(-1, 3)
        tis = disc.tissue_forces(xn)
        fib = disc.fibres(xn)
        f = disc.reduce(tis.f + disc.fibre_force(fib, a)) + (self.f_ext if load is None else load)
        Mun = disc.M @ un
        Ru = disc.M @ (un - u) - h * (f - self.alpha * Mun - self.beta * self._Ku(K_q, un))
        if disc.n_constraints:
            Ru = Ru + self._Gt(tis.dV, nu)  # −G(q⁺)ᵀλ = +G(q⁺)ᵀν
            Rl = (tis.V - disc.V0) / h
        else:
            Rl = np.zeros(0)
        return np.concatenate([Ru, Rl]), xn, tis, fib

    def _scale(self, u, a, tis_q, fib_q, load=None) -> float:
        """‖rhs‖∞ of the linearised step at the start (the residual's natural size)."""
        disc, h = self.disc, self.h
        f = disc.reduce(tis_q.f + disc.fibre_force(fib_q, a)) + (self.f_ext if load is None else load)
        r = np.abs(disc.M @ u + h * f).max(initial=0.0)
        if disc.n_constraints:
            r = max(r, np.abs(disc.V0 - tis_q.V).max() / h)
        return max(r, 1e-300)

    # -- forward ---------------------------------------------------------------------
    def reset(self):
        """Forget the chord matrix (a movement starts afresh, so its result depends on its inputs only)."""
        self._chord = None

    def movement(self, x: np.ndarray, u: np.ndarray, t: float, activations):
        """The steps of a movement from (x, u) at t, one per row of ``activations``, as they are solved.

        Starts afresh (:meth:`reset`); each step's predictor is the last two solutions (u⁺, ν)
        extrapolated linearly.
        """
        self.reset()
        w1 = w2 = None
        for a in activations:
            guess = None if w1 is None else w1 if w2 is None else 2 * w1 - w2
            sol = self.solve(x, u, a, t, guess)
            yield sol
            w1, w2 = sol.w, w1
            x, u, t = sol.x_next, sol.w[: self.disc.n], t + self.h

    def solve(self, x: np.ndarray, u: np.ndarray, a: np.ndarray, t: float = 0.0,
              guess: np.ndarray | None = None, f_ext: np.ndarray | None = None) -> ImplicitSolution:
        r"""Solve the step from positions x (N, 3), free velocities u (n,) with activations a.

        Chord iterations from the predictor ``guess`` = (u⁺, ν) (a movement passes its last
        steps' solutions, extrapolated; default (u, 0)) on the most recent factorisation of J_w,
        carried from step to step: J_w changes little over one step, so one factorisation serves
        many. J_w is factorised afresh at the iterate (a Newton step) when the iterations contract
        by less than ``refresh_rate`` per iteration. If even a fresh Newton step does not reduce
        the residual, the robust start: the linearised step's solution, then the same iterations
        from there. Each iterate costs one force-only residual and one back-solve. ``f_ext`` (3N,):
        external nodal forces held over the step (as :meth:`hydrostat.fe.step.Simulator.step` takes them).
        """
        disc = self.disc
        a = np.asarray(a, dtype=float)
        with np.errstate(divide="raise", over="raise", invalid="raise"):
            try:
                load = None if f_ext is None else self.f_ext + disc.reduce(np.asarray(f_ext, dtype=float).ravel())
                tis_q = disc.tissue(x)
                scale = self._scale(u, a, tis_q, disc.fibres(x), load)
                w0 = np.concatenate([u, np.zeros(disc.n_constraints)]) if guess is None else \
                    np.array(guess, dtype=float)
                out = self._iterate(x, u, a, t, w0, tis_q.K, scale, robust=False, load=load)
                if out is None:
                    if "linearised" not in self._solvers:
                        self._solvers["linearised"] = make_solver(self.linear_solver, n=disc.n)
                    ls = LinearisedStep(disc, self._state(x, u, a, t), a, self.h, self._solvers["linearised"],
                                        f_ext, self.fibre_stiffness)
                    self._chord = ls
                    self.robust_starts += 1
                    out = self._iterate(x, u, a, t, ls.solve(ls.rhs(a)), tis_q.K, scale, robust=True, load=load)
            except (FloatingPointError, ArithmeticError, np.linalg.LinAlgError, ValueError) as e:
                raise SimulationError(f"implicit step at t = {t:.4f} s failed: {e}", 0,
                                      self._state(x, u, a, t)) from e
        w, xn, tis, fib, it, err = out
        self.forward_steps += 1
        self.chord_iterations += it
        return ImplicitSolution(x, u, a, w, xn, t, tis_q.K, tis, fib, it, err, scale)

    def _iterate(self, x, u, a, t, w, K_q, scale, robust: bool, load=None):
        """Chord iterations from w, each step halved (up to ``max_halvings`` times) until it reduces
        ‖R‖∞ (from the robust start: until it keeps ‖R‖∞ below 10× its value). Where a step on a
        fresh J_w cannot: None from a predictor (the caller starts again from the linearised
        step), a SimulationError from the robust start."""
        disc = self.disc
        r, xn, tis, fib = self.residual(x, u, w, a, K_q, load)
        err = np.abs(r).max() / scale
        previous, it = np.inf, 0
        while not err <= self.tol:
            if not robust and it == self.max_iterations // 2:  # slow from the predictor: start robustly
                return None
            if it == self.max_iterations * 2:  # K̂'s contraction is slower than Newton's
                raise SimulationError(f"implicit step at t = {t:.4f} s: chord iterations reached "
                                      f"{it} with relative residual {err:.2e} > {self.tol:g}",
                                      0, self._state(x, u, a, t))
            t0 = time.perf_counter()
            fresh = self._chord is None or err > self.refresh_rate * previous
            if fresh:
                J = self._jacobian(x, w, a, xn, tis, fib, K_q, disc.tissue(xn).K)[0]
                self._chord = self._factorised(J)
                self.newton_refreshes += 1
            t1 = time.perf_counter()
            # refined: the regularised saddle-point solve alone has a small relative error of its own; a
            # chord step needs no more accuracy than its contraction, but near f_L's kinks every digit helps
            delta = self._chord.solve(-r, refine=True)
            t2 = time.perf_counter()
            # from a predictor a step must reduce ‖R‖∞; from the robust start Newton may raise it for a
            # while on the way (a saddle point has no monotone merit), but not explode
            bound = 10.0 * err if robust else err
            step = 1.0
            for _ in range(self.max_halvings + 1):
                trial = self.residual(x, u, w + step * delta, a, K_q, load)
                e = np.abs(trial[0]).max() / scale
                if e < bound:  # False for NaN
                    break
                step *= 0.5
            sec = self.seconds
            sec["factorisation"] += t1 - t0
            sec["chord_solve"] += t2 - t1
            sec["residual"] += time.perf_counter() - t2
            it += 1
            if not e < bound:
                if not fresh:  # an old chord matrix: factorise at this iterate and try again
                    self._chord, previous = None, np.inf
                    continue
                if not robust:
                    return None
                raise SimulationError(f"implicit step at t = {t:.4f} s: no Newton step reduces the residual "
                                      f"{err:.2e} (the step is too large for this h, or the state diverges)",
                                      0, self._state(x, u, a, t))
            previous, w = err, w + step * delta
            r, xn, tis, fib = trial
            err = e
        return w, xn, tis, fib, it, err

    def _state(self, x, u, a, t) -> State:
        disc = self.disc
        return State(t, x, disc.expand(u).reshape(-1, 3), a, np.zeros(disc.n_constraints))

    def _factorised(self, J, slot: str = "chord"):
        """J_w factorised by the step's saddle-point solver kept in ``slot`` (one per use: a refactorisation
        of the same pattern skips the symbolic analysis and frees nothing), or by LU where J_w's upper
        block is not positive (pressure term, fibres on a falling limb)."""
        solver = self._solvers.get(slot)
        if solver is None:
            solver = self._solvers[slot] = make_solver(self.linear_solver, n=self.disc.n)
        try:
            solver.factorize(J)
        except np.linalg.LinAlgError:
            solver = make_solver("superlu-kkt")
            solver.factorize(J)
        return solver

    # -- Jacobian and adjoint ------------------------------------------------------------
    def _curvature_blocks(self, x_next, K_next, fib, w, a):
        """Element and segment blocks of C = h K_t(q⁺) + h K_f(q⁺, a) − Σ λ_e ∇²V_e(q⁺) (K_next: K_t(q⁺))."""
        disc, h = self.disc, self.h
        el = h * K_next
        if disc.n_constraints:
            xe = x_next[disc.mesh.elements].reshape(disc.n_elements, 24)
            (H,) = self._vol_hess(xe)
            lam = -w[disc.n:]
            el = el - lam[:, None] * H
        seg = h * disc.fibre_stiffness_blocks(fib, a, nonnegative=False)
        return el, seg

    def _jacobian(self, x, w, a, x_next, tis, fib, K_q_blocks, K_next_blocks):
        disc, h = self.disc, self.h
        el, seg = self._curvature_blocks(x_next, K_next_blocks, fib, w, a)
        cM = 1.0 + h * self.alpha
        el_all = h * el + h * self.beta * K_q_blocks
        if disc.mass_blocks is not None:
            el_all = el_all + cM * disc.mass_blocks
        dV = tis.dV if disc.n_constraints else np.zeros((disc.n_elements, 24))
        return disc.kkt_matrix(cM * disc.mass_diag, el_all, h * seg, dV), el, seg

    def jacobian_blocks(self, sol: ImplicitSolution, K_next: np.ndarray | None = None):
        """(J_w as CSC, element blocks of C, segment blocks of C) at a solved step (K_next: K_t(q⁺) if known)."""
        K_next = self.disc.tissue(sol.x_next).K if K_next is None else K_next
        return self._jacobian(sol.x, sol.w, sol.a, sol.x_next, sol.tissue_next, sol.fibres_next, sol.K_q, K_next)

    def factorised(self, J):
        """A factorisation of J_w for tangents (valid until the next call; see :meth:`_factorised`)."""
        return self._factorised(J, "tangent")

    def curvature_product(self, el: np.ndarray, seg: np.ndarray, V: np.ndarray) -> np.ndarray:
        """C V for V (n,) or (n, p) from C's element and segment blocks: element by element for one
        column; for many, through the assembled sparse C (measured on the ArtiSynth tongue, 231
        columns: 50 ms against 60–150 ms for batched element products)."""
        if V.ndim == 2:
            return self.disc.stiffness_matrix(el, seg).tocsr() @ V
        return self._Ku(el, V) + self._segment_product(seg, V)

    def constraint_product(self, sol: ImplicitSolution, V: np.ndarray) -> np.ndarray:
        """G(q⁺) V (c,) or (c, p): row e of G is ∂V_e/∂x at q⁺."""
        disc = self.disc
        keep = disc.el_dofs >= 0
        rows = np.broadcast_to(np.arange(disc.n_elements)[:, None], keep.shape)[keep]
        G = sp.csr_matrix((sol.tissue_next.dV[keep], (rows, disc.el_dofs[keep])), shape=(disc.n_elements, disc.n))
        return G @ V

    def jacobian(self, sol: ImplicitSolution, K_next: np.ndarray | None = None):
        """(J_w, C): the exact ∂R/∂(u⁺, ν) (module doc) and C (n × n) at a solved step."""
        J, el, seg = self.jacobian_blocks(sol, K_next)
        return J.tocsr(), self.disc.stiffness_matrix(el, seg).tocsr()

    def adjoint(self, sol: ImplicitSolution, b: np.ndarray, K_next: np.ndarray | None = None):
        """For the sensitivity b = ∂J/∂u⁺ (n,) of the step's output: (∂J/∂q, ∂J/∂u, ∂J/∂a) through the step.

        Solves J_wᵀ μ = −(b, 0) (J_w is symmetric) with a factorisation of J_w at the solution
        (refined; GMRES preconditioned by it if refinement stops short of ``adjoint_tol``), then
        applies the products of the module doc element by element. ``K_next``: K_t(q⁺) as element
        blocks if known (in a movement, the next step's K_q).
        """
        disc, h = self.disc, self.h
        n = disc.n
        rhs = np.concatenate([-b, np.zeros(disc.n_constraints)])
        norm = np.abs(rhs).max()
        if norm == 0.0:
            return np.zeros(n), np.zeros(n), np.zeros(disc.m)
        J, el, seg = self.jacobian_blocks(sol, K_next)
        pre = self._factorised(J, "adjoint")
        mu = pre.solve(rhs, refine=True)
        res = np.abs(J @ mu - rhs).max() / norm
        if res > self.adjoint_tol:
            A = spla.LinearOperator(J.shape, matvec=lambda v: J @ v, dtype=float)
            P = spla.LinearOperator(J.shape, matvec=lambda v: pre.solve(v, refine=False), dtype=float)
            count = [0]

            def cb(_):
                count[0] += 1

            mu, info = spla.gmres(A, rhs, x0=mu, M=P, rtol=self.adjoint_tol, atol=0.0, restart=50, maxiter=200,
                                  callback=cb, callback_type="pr_norm")
            self.gmres_iterations += count[0]
            if info != 0:
                res = np.abs(J @ mu - rhs).max() / norm
                raise SimulationError(f"adjoint of the step at t = {sol.t:.4f} s: GMRES stopped "
                                      f"(info {info}) at relative residual {res:.2e}", 0,
                                      self._state(sol.x, sol.u, sol.a, sol.t))
        self.adjoint_steps += 1
        mu_u = mu[:n]
        mu_l = mu[n:]  # multiplier of the ν column, i.e. of R_λ with the symmetric sign convention
        A_next = disc.activation_force_matrix(sol.fibres_next)[disc.free_dofs_full]
        grad_a = -h * (A_next.T @ mu_u)
        grad_u = -(disc.M @ mu_u)
        grad_q = self._Ku(el, mu_u) + self._segment_product(seg, mu_u)
        if disc.n_constraints:
            grad_q = grad_q + self._Gt(sol.tissue_next.dV, mu_l) / h
        if self.beta:
            E = disc.n_elements
            xe = sol.x[disc.mesh.elements].reshape(E, 24)
            ue = disc.expand(sol.w[:n])[disc.el_dofs_full]
            me = disc.expand(mu_u)[disc.el_dofs_full]
            (dK,) = self._dK(xe, None, None, None, ue, me)
            full = np.bincount(disc.el_dofs_full.ravel(), weights=dK.ravel(), minlength=3 * disc.n_nodes)
            grad_q = grad_q + h * self.beta * disc.reduce(full)
        return grad_q, grad_u, grad_a
