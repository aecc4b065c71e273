r"""Whole-movement trajectory optimisation: the problem (SPEC §3; the solvers are in
:mod:`hydrostat.control.trajectory_solvers`).

Choose the activations a_0 … a_{K−1} of all K steps to minimise the terms'
whole-movement objective (the same term objects as the local QP and the
horizon, compiled by :class:`~hydrostat.control.stages.StageTerms` with
``problem='trajectory'``)

    J(a) = Σ_j ℓ_j(a_j, a_{j−1}, v_j, p_{j+1}; π_j) + ℓ_traj,     0 ≤ a ≤ 1 (and the terms' Bounds),

subject to the nonlinear FE dynamics. The discrete map is the *fully
implicit* backward-Euler step R(q_j, u_j, u_{j+1}, λ_j, a_j) = 0 of
:func:`hydrostat.fe.symbolic.step_residual`, solved to a relative residual
``step_tol`` (:class:`hydrostat.fe.implicit.ImplicitStep`); q_{j+1} = q_j +
h u_{j+1}, v_j = J_m u_{j+1}, p_{j+1} = J_m q_{j+1}. Both methods optimise
this map: the reduced method simulates it, the full-space method transcribes
R as constraints. (The tracking controller's step is its first Newton
iterate, so a local run replayed under this map moves by O(h² ‖u‖/L) less.)

Targets: p*(t_{j+1}) from the task, and v*_j = (p*(t_{j+1}) − p*(t_j))/h, or
ṗ*(t_j + h/2) for a task that knows its velocity (a marker task's spline
derivative; :mod:`hydrostat.control.controller` compares the two); the
task's own target rows where it has them (markers), else its nodes in x, y
and z. No position feedback (the whole movement is planned).

Control grid: with ``grid = None`` every step's activations are variables;
with ``grid = Δ`` (a multiple of h that divides the movement) they are
piecewise linear between knots every Δ, a_j = Σ_i B_ji α_i with the hat
functions B (K × (K h/Δ + 1)). Convex weights keep 0 ≤ α ≤ 1 ⇒ 0 ≤ a ≤ 1.

Reduced gradient by the adjoint (Q, U: sensitivities of J to q_j, u_j):

    Q_K = J_mᵀ ∂ℓ_{K−1}/∂p,  U_K = J_mᵀ ∂ℓ_{K−1}/∂v;  for j = K−1 … 0:
    b = U_{j+1} + h Q_{j+1};   J_wᵀ μ = −(b, 0);
    ∂J/∂a_j = ∂ℓ_j/∂a_j + ∂ℓ_{j+1}/∂a_prev + (∂R/∂a)ᵀμ,
    Q_j = Q_{j+1} + (∂R/∂q)ᵀμ + J_mᵀ ∂ℓ_{j−1}/∂p,   U_j = (∂R/∂u)ᵀμ + J_mᵀ ∂ℓ_{j−1}/∂v,

then ∂J/∂α = Bᵀ ∂J/∂a.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import validate
from ..errors import HydrostatError
from ..fe.implicit import ImplicitSolution, ImplicitStep
from ..fe.step import Simulator
from .controller import ControllerSettings, task_point_weights, task_reference
from .horizon import HorizonSettings, default_horizon_terms
from .stages import StageTerms
from .terms import Term

OPTIMISERS = ("sqp", "lbfgsb", "ipopt")
METHODS = ("reduced", "full")
GAUSS_NEWTON_MAX_VARIABLES = 600
"""Above this many knot values the SQP's default Hessian is the frozen one with BFGS updates."""
HESSIANS = ("limited-memory", "exact", "gauss-newton")


@dataclass(frozen=True)
class TrajectorySettings:
    """Settings of whole-movement optimisation (the objective comes from the terms)."""

    grid: float | None = None
    """Control grid spacing Δ, s: piecewise-linear activation knots every Δ (a multiple of h that
    divides the movement). None: every step's activations are variables."""
    method: str = "reduced"
    """'reduced' (simulate, adjoint gradient; the method for the tongues) or 'full' (direct
    transcription of the implicit step; small meshes)."""
    optimiser: str = "sqp"
    """Optimiser of the reduced method: 'sqp' (sequential box QPs from the Gauss–Newton Hessian of the
    frozen linearisation, damped BFGS updates, exact gradients; fastest measured), 'lbfgsb' (scipy's
    L-BFGS-B) or 'ipopt' (limited-memory interior point). The full method always uses Ipopt."""
    max_iter: int = 200
    """Iteration limit; reaching it ends with the best point saved and the status written."""
    tol: float = 1e-6
    """Stationarity tolerance: ‖α − Π(α − ∇Ĵ(α))‖∞ with Ĵ = J / J(warm start) and Π the projection
    onto the bounds (the reported ``stationarity``); also Ipopt's ``tol``."""
    decrease_tol: float = 0.0
    """SQP only: also stop (converged) when the QP model at the iterate, with its Levenberg–Marquardt
    damping at most 1e-2 of H's diagonal, predicts a decrease of at most ``decrease_tol``·J (the reported
    ``model_decrease``). It is the Newton decrement of the box-constrained problem: it is
    scale-invariant where the projected gradient is not. On the ArtiSynth tongue's protrusion, stiff
    directions keep ‖α − Π(α − ∇Ĵ)‖∞ at 0.04–0.5 while the last iterations move no activation by more
    than 0.5–3 %.
    0 disables it."""
    hessian: str | None = None
    """'gauss-newton' (SQP only: Σ_j T_jᵀ∇²ℓ_j T_j from the tangents of the movement simulated at
    each iterate, :meth:`TrajectoryProblem.gauss_newton`), 'limited-memory' (SQP: the frozen
    linearisation at the start corrected by BFGS; L-BFGS for 'lbfgsb'/'ipopt') or 'exact' (full
    method only). None: 'gauss-newton' for SQP on a control grid of ≤ 600 knot values (its cost
    grows with their number), 'limited-memory' for other reduced runs, 'exact' for 'full'."""
    warm_start: object = "local"
    """'local' (a local-tracking run first, the default), 'zero', or a RunRecord whose activations
    start the optimisation."""
    step_tol: float = 1e-11
    """Relative residual to which every implicit step is solved (and GMRES's for the adjoint)."""

    def __post_init__(self):
        if self.grid is not None:
            validate.positive("grid", self.grid, "control grid spacing in seconds")
        validate.choice("method", self.method, METHODS, "trajectory optimisation method")
        validate.choice("optimiser", self.optimiser, OPTIMISERS, "optimiser of the reduced method")
        # (stored as an int: a whole float such as 100.0 passes the check but cannot count iterations)
        object.__setattr__(self, "max_iter", validate.integer("max_iter", self.max_iter, "iteration limit",
                                                              minimum=0))
        validate.positive("tol", self.tol, "stationarity tolerance", maximum=1.0)
        validate.real("decrease_tol", self.decrease_tol, "relative model decrease at which the SQP stops (0: off)",
                      minimum=0.0, maximum=1.0)
        if self.method == "full" and self.optimiser == "lbfgsb":
            raise validate.ParameterError("optimiser", self.optimiser, "'ipopt' or the default with method='full'",
                                          "the full method always uses Ipopt")
        if self.decrease_tol > 0 and (self.method, self.optimiser) != ("reduced", "sqp"):
            raise validate.ParameterError("decrease_tol", self.decrease_tol, "0 unless method='reduced' and "
                                          "optimiser='sqp'", "the SQP's stopping test on its model decrease")
        if self.hessian is not None:
            validate.choice("hessian", self.hessian, HESSIANS, "Hessian approximation")
            if self.method == "reduced" and self.hessian == "exact":
                raise validate.ParameterError("hessian", self.hessian, "'limited-memory' or 'gauss-newton' with "
                                              "method='reduced'", "the reduced method has exact gradients, "
                                              "not Hessians")
            if self.hessian == "gauss-newton" and (self.method, self.optimiser) != ("reduced", "sqp"):
                raise validate.ParameterError("hessian", self.hessian, "'gauss-newton' with method='reduced', "
                                              "optimiser='sqp' only", "Hessian approximation")
        if isinstance(self.warm_start, str):
            validate.choice("warm_start", self.warm_start, ("local", "zero"), "starting activations")
        elif not hasattr(self.warm_start, "activations"):
            raise validate.ParameterError("warm_start", type(self.warm_start).__name__,
                                          "'local', 'zero' or a RunRecord", "starting activations")
        validate.positive("step_tol", self.step_tol, "relative residual of the implicit step", maximum=1e-3)

    @property
    def hessian_approximation(self) -> str:
        return self.hessian or ("limited-memory" if self.method == "reduced" else "exact")

    def sqp_hessian(self, n_variables: int) -> str:
        """The SQP's Hessian for a problem with ``n_variables`` knot values."""
        if self.hessian is not None:
            return self.hessian
        return "gauss-newton" if n_variables <= GAUSS_NEWTON_MAX_VARIABLES else "limited-memory"


def grid_matrix(n_steps: int, h: float, grid: float | None) -> np.ndarray:
    """B (K × n_knots): a_j = Σ_i B_ji α_i, hat functions on knots every ``grid`` (identity for None)."""
    if grid is None:
        return np.eye(n_steps)
    ratio = grid / h
    g = int(round(ratio))
    if g < 1 or abs(ratio - g) > 1e-9 * max(1.0, ratio):
        raise validate.ParameterError("grid", grid, f"a whole multiple of the step h = {h:g} s",
                                      "control grid spacing in seconds")
    if n_steps % g:
        raise validate.ParameterError("grid", grid, f"a divisor of the movement's {n_steps} steps × h = "
                                      f"{n_steps * h:g} s (e.g. {_divisor_hint(n_steps, h)})",
                                      "control grid spacing in seconds")
    knots = n_steps // g + 1
    j = np.arange(n_steps)
    i, frac = j // g, (j % g) / g
    B = np.zeros((n_steps, knots))
    B[j, i] = 1.0 - frac
    B[j, i + 1] += frac
    return B


def _divisor_hint(n: int, h: float) -> str:
    ds = [d for d in range(2, n + 1) if n % d == 0][:4]
    return ", ".join(f"{d * h:g}" for d in ds) or f"{h:g}"


@dataclass
class Evaluation:
    """J and (optionally) ∂J/∂α at one α, with the simulated steps."""

    alpha: np.ndarray
    objective: float
    gradient: np.ndarray | None
    steps: list[ImplicitSolution]
    seconds_forward: float = 0.0
    seconds_adjoint: float = 0.0


class TrajectoryProblem:
    """The whole-movement problem of a task on a simulator (module doc).

    ``terms`` default to :func:`~hydrostat.control.horizon.default_horizon_terms`
    of ``controller`` (stage-wise position target w_m/h² plus L2 w_a: one stage
    weighs like the local controller's step). ``steps`` shortens the movement.
    The simulator's current state is the initial state.
    """

    def __init__(self, sim: Simulator, task, terms: list[Term] | None = None,
                 settings: TrajectorySettings = TrajectorySettings(),
                 controller: ControllerSettings = ControllerSettings(), steps: int | None = None):
        self.sim, self.task, self.settings, self.controller = sim, task, settings, controller
        disc, h = sim.disc, sim.settings.h
        self.disc, self.h = disc, h
        K = int(np.ceil(task.duration / h - 1e-9)) if steps is None else \
            validate.integer("steps", steps, "number of steps of the movement", minimum=1)
        self.n_steps = K
        self.B = grid_matrix(K, h, settings.grid)
        self.n_knots = self.B.shape[1]
        self.targets, ref, velocity = task_reference(task)
        self.terms = list(terms) if terms is not None else \
            default_horizon_terms(controller, HorizonSettings(), h, task_point_weights(task))
        names = list(sim.model.exciter_names)
        max_force = np.asarray(disc.excitation.T @ disc.segments.max_force).ravel() if disc.m else np.zeros(0)
        self.stages = StageTerms(self.terms, names, max_force, self.targets, h, K, "trajectory")
        self.m = disc.m
        self.n_stage_constraints = sum(self.stages.stage(j).n_constraints for j in range(K))
        if settings.method == "reduced" and self.n_stage_constraints:
            bad = [repr(t) for t in self.terms if getattr(t, "mode", "cost") == "constraint" or t._constraints]
            raise HydrostatError(f"method='reduced' takes cost terms only; {', '.join(bad) or 'a term'} adds "
                                 "constraints on the stage quantities: use method='full' or mode='cost'")
        self.J = self.targets.free_matrix(disc)
        x0 = sim.state.x.copy()
        self.x0, self.u0 = x0, disc.reduce(sim.state.u.ravel())
        self.t0 = sim.state.t
        self.a_init = sim.state.a.copy() if len(sim.state.a) == self.m else np.zeros(self.m)
        self.reference = ref
        P = np.array([ref(self.t0 + (j + 1) * h) for j in range(K)])
        if velocity is None:
            P_prev = np.vstack([ref(self.t0)[None], P[:-1]])
            V = (P - P_prev) / h
        else:
            V = np.array([velocity(self.t0 + (j + 0.5) * h) for j in range(K)], dtype=float)
        self.stage_velocity = V
        """v*_j (K, k), the stage velocity targets (module doc)."""
        self.stage_pi = self.stages.stage_data(V, P, self.t0)
        lo, up = self.stages.bounds()
        lo, up = lo.reshape(K, self.m), up.reshape(K, self.m)
        # knot bounds: the tightest stage bounds (the terms' Bounds are the same at every stage)
        self.lower = np.tile(lo.max(axis=0), self.n_knots)
        self.upper = np.tile(up.min(axis=0), self.n_knots)
        if (self.lower > self.upper).any():
            i = int(np.flatnonzero(self.lower > self.upper)[0]) % self.m
            raise HydrostatError(f"bounds of exciter {names[i]} are empty: lower {self.lower[i]:g} > upper "
                                 f"{self.upper[i]:g} (the terms' Bounds contradict each other)")
        s = sim.settings
        self.step = ImplicitStep(disc, h, s.linear_solver, tol=settings.step_tol, adjoint_tol=settings.step_tol,
                                 fibre_stiffness=s.fibre_stiffness)
        funcs = {}
        if self.stages.interior is not None:
            funcs["interior"] = self.stages.interior.objective.map(K)
        funcs["terminal"] = self.stages.terminal.objective
        self._objective_functions = funcs
        self.forward_simulations = 0
        self.adjoint_simulations = 0

    # -- activations ---------------------------------------------------------------------
    @property
    def n_variables(self) -> int:
        return self.n_knots * self.m

    def activations(self, alpha: np.ndarray) -> np.ndarray:
        """a_j (K, m) from the knot values α (n_knots·m, knot-major)."""
        return self.B @ np.asarray(alpha, dtype=float).reshape(self.n_knots, self.m)

    def knots_from(self, A: np.ndarray) -> np.ndarray:
        """The knot values whose activations are closest (least squares) to A (K, m), within the bounds."""
        A = np.asarray(A, dtype=float).reshape(self.n_steps, self.m)
        alpha = np.linalg.lstsq(self.B, A, rcond=None)[0].ravel()
        return np.clip(alpha, self.lower, self.upper)

    # -- simulation and objective -------------------------------------------------------------
    def simulate(self, A: np.ndarray) -> list[ImplicitSolution]:
        """The implicit map from the initial state with activations A (K, m)."""
        out = list(self.step.movement(self.x0, self.u0, self.t0, A[: self.n_steps]))
        self.forward_simulations += 1
        return out

    def stage_quantities(self, A: np.ndarray, steps: list[ImplicitSolution]) -> np.ndarray:
        """Z (K, nz): rows z_j = (a_j, a_{j−1}, v_j, p_{j+1})."""
        n = self.disc.n
        A_prev = np.vstack([self.a_init[None], A[:-1]])
        V = np.array([self.J @ s.w[:n] for s in steps])
        P = np.array([self.targets.measure(s.x_next) for s in steps])
        return np.hstack([A, A_prev, V, P])

    def objective_of(self, Z: np.ndarray, gradient: bool = True):
        """J and ∂J/∂Z (K, nz) from the stage functions."""
        K, pi = self.n_steps, self.stage_pi
        G = np.zeros_like(Z)
        total = 0.0
        if "interior" in self._objective_functions:
            f, g, _ = self._objective_functions["interior"](Z.T, pi.T)
            f, g = np.asarray(f).ravel(), np.asarray(g)
            total += float(f[: K - 1].sum())
            G[: K - 1] = g[:, : K - 1].T
        f, g, _ = self._objective_functions["terminal"](Z[-1], pi[-1])
        total += float(f)
        G[-1] = np.asarray(g).ravel()
        if self.stages.trajectory is not None:
            f, g, _ = self.stages.trajectory(Z.T.ravel(order="F"), pi.T.ravel(order="F"))
            total += float(f)
            G += np.asarray(g).reshape(K, -1)
        return total, G

    def evaluate(self, alpha: np.ndarray, gradient: bool = True, steps=None) -> Evaluation:
        """J(α) by one forward simulation and, with ``gradient``, ∂J/∂α by one adjoint sweep (module doc)."""
        t0 = time.perf_counter()
        A = self.activations(alpha)
        steps = self.simulate(A) if steps is None else steps
        Z = self.stage_quantities(A, steps)
        value, G = self.objective_of(Z)
        t1 = time.perf_counter()
        ev = Evaluation(np.asarray(alpha, dtype=float).copy(), value, None, steps, t1 - t0)
        if gradient:
            ev.gradient = self.gradient(G, steps)
            ev.seconds_adjoint = time.perf_counter() - t1
        return ev

    def gradient(self, G: np.ndarray, steps: list[ImplicitSolution]) -> np.ndarray:
        """∂J/∂α from the stage gradients G = ∂J/∂Z by the adjoint recursion (module doc)."""
        m, k, K, h = self.m, len(self.targets), self.n_steps, self.h
        g_a, g_ap = G[:, :m], G[:, m:2 * m]
        g_v, g_p = G[:, 2 * m:2 * m + k], G[:, 2 * m + k:]
        Jt = self.J.T.tocsr()
        dA = g_a.copy()
        dA[:-1] += g_ap[1:]
        Q, U = Jt @ g_p[K - 1], Jt @ g_v[K - 1]
        for j in range(K - 1, -1, -1):
            K_next = steps[j + 1].K_q if j + 1 < K else None  # K_t(q_{j+1}), computed by the forward pass
            gq, gu, ga = self.step.adjoint(steps[j], U + h * Q, K_next)
            dA[j] += ga
            Q, U = Q + gq, gu
            if j:
                Q, U = Q + Jt @ g_p[j - 1], U + Jt @ g_v[j - 1]
        self.adjoint_simulations += 1
        return (self.B.T @ dA).ravel()

    # -- Gauss–Newton Hessian along the movement -----------------------------------------------
    def sensitivities(self, steps: list[ImplicitSolution]) -> tuple[np.ndarray, np.ndarray]:
        r"""(T_v, T_p) (K, k, n_variables): ∂v_j/∂α and ∂p_{j+1}/∂α along the simulated movement.

        Forward (tangent) mode through every step, one block of columns per knot:

            J_w δw_j = −(R_q δq_j + R_u δu_j + R_a δa_j),   δq_{j+1} = δq_j + h δu_{j+1},
            R_q = [C; G(q⁺)/h],  R_u = [−M; 0],  R_a = [−h A(q⁺); 0],  δa_j = (B_j ⊗ I_m) δα,

        with J_w factorised at each solution. R_q omits the damping's third-derivative term
        hβ ∂(K_t(q)u⁺)/∂q (it would cost one element kernel per column; the Hessian is a model,
        the gradient stays exact). A knot's columns start at the first step it acts on, so a grid
        of n_knots costs Σ_j (active knots)·m back-solves, about half of K·n_knots·m.
        """
        disc, step, h, m, K = self.disc, self.step, self.h, self.m, self.n_steps
        n, nv, k = disc.n, self.n_variables, len(self.targets)
        Tv, Tp = np.zeros((K, k, nv)), np.zeros((K, k, nv))
        dq, du = np.zeros((n, nv)), np.zeros((n, nv))
        first = np.argmax(self.B != 0, axis=0)  # first step each knot acts on (nondecreasing)
        for j, sol in enumerate(steps):
            c = m * int(np.count_nonzero(first <= j))  # the active columns are a prefix (knot-major)
            K_next = steps[j + 1].K_q if j + 1 < K else None
            J, el, seg = step.jacobian_blocks(sol, K_next)
            A_next = disc.activation_force_matrix(sol.fibres_next)[disc.free_dofs_full]
            da = np.kron(self.B[j], np.eye(m))[:, :c]
            Dq, Du = dq[:, :c], du[:, :c]
            ru = step.curvature_product(el, seg, Dq) - disc.M @ Du - h * (A_next @ da)
            rhs = np.vstack([ru, step.constraint_product(sol, Dq) / h]) if disc.n_constraints else ru
            dw = step.factorised(J).solve(-rhs, refine=False)
            du[:, :c] = dw[:n]
            dq[:, :c] += h * dw[:n]
            Tv[j, :, :c] = self.J @ du[:, :c]
            Tp[j, :, :c] = self.J @ dq[:, :c]
        return Tv, Tp

    def gauss_newton(self, alpha: np.ndarray, steps: list[ImplicitSolution]) -> np.ndarray:
        r"""∇²J ≈ Σ_j T_jᵀ ∇²ℓ_j T_j (n_variables²) along the movement simulated at α.

        T_j = ∂z_j/∂α stacks (B_j ⊗ I), (B_{j−1} ⊗ I) and the tangents of :meth:`sensitivities`;
        ∇²ℓ_j are the stage functions' Hessians at the movement's z_j (exact for quadratic terms),
        plus the whole-trajectory term's. Exact in the limit of linear dynamics; unlike the frozen
        linearisation at the start it follows the tongue's deformation.
        """
        K, m, nv = self.n_steps, self.m, self.n_variables
        A = self.activations(alpha)
        Z = self.stage_quantities(A, steps)
        Tv, Tp = self.sensitivities(steps)
        Bk = np.kron(self.B, np.eye(m)).reshape(K, m, nv)
        Bprev = np.concatenate([np.zeros((1, m, nv)), Bk[:-1]])
        T = np.concatenate([Bk, Bprev, Tv, Tp], axis=1)  # (K, nz, nv)
        Hs = self.stage_hessians(Z)  # (K, nz, nz)
        Hq = np.einsum("jab,jbv->jav", Hs, T)
        H = np.einsum("jau,jav->uv", T, Hq)
        if self.stages.trajectory is not None:
            _, _, Ht = self.stages.trajectory(Z.T.ravel(order="F"), self.stage_pi.T.ravel(order="F"))
            Tall = T.reshape(-1, nv)
            H += Tall.T @ (np.asarray(ca.densify(Ht)) @ Tall)
        return 0.5 * (H + H.T)

    def stage_hessians(self, Z: np.ndarray) -> np.ndarray:
        """∇²ℓ_j (K, nz, nz) at the stage quantities Z."""
        K, nz = Z.shape
        out = np.zeros((K, nz, nz))
        if "interior" in self._objective_functions:
            _, _, H = self._objective_functions["interior"](Z.T, self.stage_pi.T)
            H = np.asarray(ca.densify(H)).reshape(nz, K, nz)
            out[: K - 1] = H.transpose(1, 0, 2)[: K - 1]
        _, _, H = self._objective_functions["terminal"](Z[-1], self.stage_pi[-1])
        out[-1] = np.asarray(ca.densify(H))
        return out

    def stationarity(self, alpha: np.ndarray, gradient: np.ndarray) -> float:
        """‖α − Π(α − ∇J)‖∞: zero exactly at a stationary point of the bound-constrained problem."""
        return float(np.abs(alpha - np.clip(alpha - gradient, self.lower, self.upper)).max(initial=0.0))
