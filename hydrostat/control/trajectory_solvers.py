r"""Solvers of the whole-movement problem (:mod:`hydrostat.control.trajectory`), both through Ipopt.

- ``reduced``: min_α Ĵ(α) s.t. lower ≤ α ≤ upper, Ĵ = J / J(α₀); Ĵ and ∇Ĵ
  from a CasADi Callback that simulates the implicit map and runs its adjoint
  (one forward simulation per objective, one adjoint per gradient, cached
  per α); limited-memory Hessian.
- ``full``: direct transcription, variables α and per step (u_{j+1}, λ_j,
  q_{j+1}); constraints R(q_j, u_j, u_{j+1}, λ_j, a_j) = 0 from
  :func:`~hydrostat.fe.symbolic.step_residual` (rows scaled to velocity and
  relative volume units) and q_{j+1} − q_j − h u_{j+1} = 0; the same stage
  functions as objective; exact AD Hessian by default. Started from the
  simulated warm start, so the first iterate is feasible.

Both report the stationarity of the reduced problem at their answer,
evaluated by one forward simulation and one adjoint.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import HydrostatError, SimulationError
from ..fe.symbolic import step_residual
from .trajectory import Evaluation, TrajectoryProblem


@dataclass
class OptimisationResult:
    """What an optimisation did (written to ``optimisation.json``)."""

    method: str
    status: str
    """Ipopt's return status ('Solve_Succeeded', 'Maximum_Iterations_Exceeded', 'User_Requested_Stop' …)."""
    success: bool
    iterations: int
    objective: float
    """J at the returned (best) point."""
    objective_start: float
    """J at the warm start."""
    objective_history: list[float]
    stationarity: float
    """‖α − Π(α − ∇Ĵ)‖∞ at the returned point (Ĵ = J / objective_scale)."""
    tol: float
    objective_scale: float
    wall_time_s: float
    forward_simulations: int
    adjoint_simulations: int
    alpha: np.ndarray = field(repr=False, default=None)
    timings_s: dict = field(default_factory=dict)
    ipopt_inf_du: float | None = None
    interrupted: bool = False
    model_decrease: float | None = None
    """SQP: the decrease its last QP model predicted, relative to J (``TrajectorySettings.decrease_tol``)."""

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "alpha"}
        return out


class _Stop(Exception):
    pass


class Monitor:
    """Per-iteration bookkeeping shared by the solvers: history, best point, checkpoint, progress, stop."""

    def __init__(self, on_iteration=None):
        self.history: list[float] = []
        self.times: list[float] = []
        """Wall time, s, from the monitor's creation to each iteration (time-to-objective curves)."""
        self._t0 = time.perf_counter()
        self.best_alpha = None
        self.best_f = np.inf
        self.on_iteration = on_iteration
        self.stop_requested = False
        self.start_alpha = None
        """The optimisation's starting point (the last resort of the final evaluation)."""

    def iteration(self, alpha: np.ndarray, f_scaled: float, stationarity: float | None) -> bool:
        self.history.append(float(f_scaled))
        self.times.append(time.perf_counter() - self._t0)
        if self.on_iteration is not None:
            self.on_iteration(len(self.history) - 1, alpha, f_scaled, stationarity)
        return self.stop_requested


class _Evaluator:
    """Caches simulations per α; tracks the best evaluated point."""

    def __init__(self, problem: TrajectoryProblem, scale: float, monitor: Monitor):
        self.problem, self.scale, self.monitor = problem, scale, monitor
        self._key, self._ev = None, None
        self.t_forward = self.t_adjoint = 0.0

    def _eval(self, x: np.ndarray, gradient: bool) -> Evaluation | None:
        key = x.tobytes()
        if key == self._key and (self._ev is None or not gradient or self._ev.gradient is not None):
            return self._ev
        pb = self.problem
        try:
            if key == self._key and self._ev is not None:
                t = time.perf_counter()
                Z = pb.stage_quantities(pb.activations(x), self._ev.steps)
                _, G = pb.objective_of(Z)
                self._ev.gradient = pb.gradient(G, self._ev.steps)
                self.t_adjoint += time.perf_counter() - t
                return self._ev
            # one movement's steps (each with its factorisations, tens of MB on a tongue) in memory at a time
            self._key, self._ev = None, None
            ev = pb.evaluate(x, gradient=gradient)
        except SimulationError:
            self._key, self._ev = key, None
            return None
        self.t_forward += ev.seconds_forward
        self.t_adjoint += ev.seconds_adjoint
        self._key, self._ev = key, ev
        if ev.objective < self.monitor.best_f:
            self.monitor.best_f, self.monitor.best_alpha = ev.objective, x.copy()
        return ev

    def value(self, x) -> float:
        ev = self._eval(x, False)
        return np.inf if ev is None else ev.objective * self.scale

    def gradient(self, x) -> np.ndarray:
        ev = self._eval(x, True)
        return np.full(x.size, np.nan) if ev is None else ev.gradient * self.scale

    def steps(self, x) -> list:
        """The simulated steps at x (from the cache when x was the last point evaluated)."""
        ev = self._eval(x, False)
        if ev is None:
            raise HydrostatError("the movement at the current iterate does not simulate")
        return ev.steps

    def cached_stationarity(self, x) -> float | None:
        if self._key == x.tobytes() and self._ev is not None and self._ev.gradient is not None:
            return self.problem.stationarity(x, self._ev.gradient * self.scale)
        return None


class _Objective(ca.Callback):
    def __init__(self, ev: _Evaluator, nx: int):
        ca.Callback.__init__(self)
        self.ev, self.nx = ev, nx
        self.construct("trajectory_objective", {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.nx, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, 1)

    def eval(self, arg):
        return [self.ev.value(np.asarray(arg[0], dtype=float).ravel())]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _Gradient(name, self.ev, self.nx, opts)
        return self._jac


class _Gradient(ca.Callback):
    def __init__(self, name, ev: _Evaluator, nx: int, opts):
        ca.Callback.__init__(self)
        self.ev, self.nx = ev, nx
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.nx, 1) if i == 0 else ca.Sparsity.dense(1, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, self.nx)

    def eval(self, arg):
        return [self.ev.gradient(np.asarray(arg[0], dtype=float).ravel()).reshape(1, -1)]


class _IterationCallback(ca.Callback):
    """Ipopt's intermediate callback: returns 1 to stop (Ctrl-C or a request)."""

    def __init__(self, nx: int, ng: int, handler):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.handler = nx, ng, handler
        self.construct("trajectory_iteration", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.dense(1, 1)
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx, 1)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng, 1)
        return ca.Sparsity.dense(0, 1)

    def eval(self, arg):
        x = np.asarray(arg[0], dtype=float).ravel()
        return [1 if self.handler(x, float(arg[1])) else 0]


def _ipopt_options(problem: TrajectoryProblem, hessian: str, callback, max_iter: int, tol: float) -> dict:
    return {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.max_iter": int(max_iter), "ipopt.tol": tol, "ipopt.acceptable_iter": 0,
            "ipopt.hessian_approximation": hessian, "ipopt.bound_relax_factor": 0.0,
            # (the adaptive barrier chooses its own first value: mu_init, given here before, is read only by
            # the monotone strategy, which stops 2e-6 short of the optimum in the test problem's 150 iterations)
            "ipopt.nlp_scaling_method": "none", "ipopt.mu_strategy": "adaptive",
            # start at the warm start itself: the default push into the interior (1e-2) moves
            # every idle muscle to a visible activation and undoes the warm start
            "ipopt.bound_push": 1e-8, "ipopt.bound_frac": 1e-8,
            "iteration_callback": callback, "iteration_callback_ignore_errors": False}


def _finish(problem, method, evaluator_or_none, scale, monitor, status, success, stats, t_start, j_start,
            alpha_final, interrupted, timings) -> OptimisationResult:
    # the best point evaluated (never worse than the final iterate), clipped to the bounds
    alpha = alpha_final
    if monitor.best_alpha is not None and (alpha is None or np.array_equal(alpha, monitor.best_alpha)
                                           or monitor.best_f <= problem.evaluate(alpha, False).objective):
        alpha = monitor.best_alpha
    alpha = np.clip(alpha, problem.lower, problem.upper)
    if evaluator_or_none is not None:
        evaluator_or_none._key = evaluator_or_none._ev = None  # free the cached movement first
    # the implicit step near f_L's kinks under a sudden load can converge from one solver state and cycle from
    # another: if the best point does not simulate again, the last iterate, then the start (nothing is lost)
    ev = None
    for candidate in (alpha, alpha_final, monitor.start_alpha):
        if candidate is None:
            continue
        try:
            alpha = np.clip(candidate, problem.lower, problem.upper)
            ev = problem.evaluate(alpha, gradient=True)
            break
        except SimulationError as e:
            status = f"{status} (best point did not simulate again: {e})"
    if ev is None:
        raise HydrostatError(f"no point of the optimisation simulates again ({status})")
    stat = problem.stationarity(alpha, ev.gradient * scale)
    objective = float(ev.objective)
    del ev
    inf_du = None
    it = stats.get("iterations", {}) if stats else {}
    if it and it.get("inf_du"):
        inf_du = float(it["inf_du"][-1])
    timings = {**timings, "iteration_times_s": list(monitor.times)}
    return OptimisationResult(method, status, bool(success), int(stats.get("iter_count", len(monitor.history)))
                              if stats else len(monitor.history), objective, float(j_start),
                              list(monitor.history), stat, problem.settings.tol, float(1.0 / scale),
                              time.perf_counter() - t_start, problem.forward_simulations,
                              problem.adjoint_simulations, alpha, timings, inf_du, interrupted)


def _start(problem: TrajectoryProblem, alpha0, monitor: Monitor, scale: float | None):
    """The reduced solvers' start: α₀ clipped to the bounds, its evaluator, J(α₀) and the scale 1/J(α₀)."""
    alpha0 = np.clip(np.asarray(alpha0, dtype=float), problem.lower, problem.upper)
    monitor.start_alpha = alpha0.copy()
    ev = _Evaluator(problem, 1.0, monitor)
    j0 = ev.value(alpha0)
    if not np.isfinite(j0):
        raise HydrostatError("the warm start's activations do not simulate (the implicit step failed)")
    ev.scale = scale if scale is not None else 1.0 / max(j0, 1e-300)
    return alpha0, ev, j0, ev.scale


def solve_reduced(problem: TrajectoryProblem, alpha0: np.ndarray, monitor: Monitor,
                  scale: float | None = None) -> OptimisationResult:
    """Ipopt on the reduced problem from α₀ (module doc)."""
    t_start = time.perf_counter()
    s = problem.settings
    alpha0, ev, j0, scale = _start(problem, alpha0, monitor, scale)
    nx = problem.n_variables
    f = _Objective(ev, nx)
    x = ca.MX.sym("alpha", nx)

    def handler(xk, fk):
        return monitor.iteration(xk, fk, ev.cached_stationarity(xk))

    it_cb = _IterationCallback(nx, 0, handler)
    solver = ca.nlpsol("trajectory_reduced", "ipopt", {"x": x, "f": f(x)},
                       _ipopt_options(problem, "limited-memory", it_cb, s.max_iter, s.tol))
    t_ipopt = time.perf_counter()
    interrupted = False
    try:
        sol = solver(x0=alpha0, lbx=problem.lower, ubx=problem.upper)
        alpha = np.asarray(sol["x"]).ravel()
    except (RuntimeError, KeyboardInterrupt):
        interrupted, alpha = True, None
    stats = solver.stats()
    wall = time.perf_counter() - t_ipopt
    status = stats.get("return_status", "unknown")
    interrupted |= monitor.stop_requested
    timings = {"forward_s": ev.t_forward, "adjoint_s": ev.t_adjoint,
               "ipopt_and_other_s": wall - ev.t_forward - ev.t_adjoint}
    return _finish(problem, "reduced", ev, scale, monitor, "interrupted" if interrupted and status == "unknown"
                   else status, stats.get("success", False), stats, t_start, j0 / 1.0, alpha, interrupted, timings)


def solve_full(problem: TrajectoryProblem, alpha0: np.ndarray, monitor: Monitor,
               scale: float | None = None) -> OptimisationResult:
    """Ipopt on the direct transcription of the implicit map (module doc)."""
    t_start = time.perf_counter()
    pb, s = problem, problem.settings
    disc, h, K, m = pb.disc, pb.h, pb.n_steps, pb.m
    n, nc, nk = disc.n, disc.n_constraints, pb.n_knots
    alpha0 = np.clip(np.asarray(alpha0, dtype=float), pb.lower, pb.upper)
    ev0 = pb.evaluate(alpha0, gradient=False)
    j0 = ev0.objective
    scale = scale if scale is not None else 1.0 / max(j0, 1e-300)
    t_build = time.perf_counter()
    R = step_residual(disc, h).map(K)
    alpha = ca.MX.sym("alpha", nk * m)
    U, L, Q = ca.MX.sym("U", n, K), ca.MX.sym("L", max(nc, 0), K), ca.MX.sym("Q", n, K)
    A = ca.mtimes(ca.reshape(alpha, m, nk), ca.DM(pb.B.T))
    q0, u0 = disc.reduce(pb.x0.ravel()), pb.u0
    Qp = ca.horzcat(ca.DM(q0), Q[:, :K - 1]) if K > 1 else ca.DM(q0)
    Up = ca.horzcat(ca.DM(u0), U[:, :K - 1]) if K > 1 else ca.DM(u0)
    fext = ca.repmat(ca.DM(pb.step.f_ext), 1, K)
    Ru, Rl = R(Qp, Up, U, L, A, fext)
    mdiag = np.asarray(disc.M.diagonal()).ravel()
    g = [ca.vec(Ru / ca.repmat(ca.DM(mdiag), 1, K)), ca.vec((Q - Qp - h * U) / h)]
    if nc:
        g.insert(1, ca.vec(Rl * h / ca.repmat(ca.DM(disc.V0), 1, K)))
    # the stage quantities as expressions: z_j = (a_j, a_{j−1}, J u_{j+1}, J q_{j+1} + fixed part)
    x_fixed = pb.x0.ravel().copy()
    x_fixed[disc.free_dofs_full] = 0.0
    Jfull = pb.targets.matrix(disc.n_nodes)
    p_off = ca.DM(Jfull @ x_fixed)
    Jm = ca.DM(pb.J)
    A_prev = ca.horzcat(ca.DM(pb.a_init), A[:, :K - 1]) if K > 1 else ca.DM(pb.a_init)
    Z = ca.vertcat(A, A_prev, ca.mtimes(Jm, U), ca.mtimes(Jm, Q) + ca.repmat(p_off, 1, K))
    Pi = ca.DM(pb.stage_pi.T)
    obj = 0
    lbg_extra, ubg_extra = [], []
    for j in range(K):
        sf = pb.stages.stage(j)
        obj = obj + sf.objective(Z[:, j], Pi[:, j])[0]
        if sf.n_constraints:
            g.append(sf.constraints(Z[:, j], Pi[:, j])[0])
            lbg_extra.append(sf.lbg)
            ubg_extra.append(sf.ubg)
    if pb.stages.trajectory is not None:
        obj = obj + pb.stages.trajectory(ca.vec(Z), ca.vec(Pi))[0]
    X = ca.vertcat(alpha, ca.vec(U), ca.vec(L), ca.vec(Q))
    G = ca.vertcat(*g)
    n_dyn = G.numel() - sum(len(v) for v in lbg_extra)
    lbg = np.concatenate([np.zeros(n_dyn)] + lbg_extra)
    ubg = np.concatenate([np.zeros(n_dyn)] + ubg_extra)
    nx = X.numel()
    big = np.inf
    lbx = np.concatenate([pb.lower, np.full(nx - nk * m, -big)])
    ubx = np.concatenate([pb.upper, np.full(nx - nk * m, big)])
    x0 = np.concatenate([alpha0, np.concatenate([st.w[:n] for st in ev0.steps]),
                         np.concatenate([-st.w[n:] for st in ev0.steps]),
                         np.concatenate([disc.reduce(st.x_next.ravel()) for st in ev0.steps])])

    def handler(xk, fk):
        a = xk[: nk * m]
        monitor.best_alpha = a.copy()  # iterates are infeasible: the checkpoint is the current one
        return monitor.iteration(a, fk, None)

    it_cb = _IterationCallback(nx, G.numel(), handler)
    opts = _ipopt_options(pb, s.hessian_approximation, it_cb, s.max_iter, s.tol)
    opts["ipopt.constr_viol_tol"] = 1e-12
    solver = ca.nlpsol("trajectory_full", "ipopt", {"x": X, "f": scale * obj, "g": G}, opts)
    t_ipopt = time.perf_counter()
    interrupted, alpha_out = False, None
    try:
        sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        alpha_out = np.asarray(sol["x"]).ravel()[: nk * m]
    except (RuntimeError, KeyboardInterrupt):
        interrupted = True
    stats = solver.stats()
    monitor.best_f = np.inf  # the full method's answer is its final iterate (feasible at convergence)
    best = monitor.best_alpha
    monitor.best_alpha = None
    status = stats.get("return_status", "unknown")
    interrupted |= monitor.stop_requested
    timings = {"build_s": t_ipopt - t_build, "ipopt_s": time.perf_counter() - t_ipopt}
    res = _finish(pb, "full", None, scale, monitor, "interrupted" if interrupted and status == "unknown"
                  else status, stats.get("success", False), stats, t_start, j0,
                  alpha_out if alpha_out is not None else (best if best is not None else alpha0), interrupted,
                  timings)
    return res


def solve_lbfgsb(problem: TrajectoryProblem, alpha0: np.ndarray, monitor: Monitor,
                 scale: float | None = None) -> OptimisationResult:
    r"""L-BFGS-B (scipy) on the reduced problem from α₀: projected quasi-Newton with a line search.

    Why beside Ipopt: the warm start has most activations exactly at their lower bound 0, where an
    active-set method starts as it is, while an interior-point method must first move every idle
    muscle inside the box; and a trial point whose simulation fails (an element inverts) is
    rejected by the line search, which backtracks. Its stopping test is the same projected
    gradient ‖α − Π(α − ∇Ĵ)‖∞ ≤ tol that is reported as ``stationarity``.
    """
    from scipy.optimize import minimize

    t_start = time.perf_counter()
    s = problem.settings
    alpha0, ev, j0, scale = _start(problem, alpha0, monitor, scale)
    failed = {"count": 0}

    def fun(x):
        f = ev.value(x)
        if not np.isfinite(f):  # the simulation failed: a value the line search rejects, so it backtracks
            failed["count"] += 1
            return 1e6 * max(1.0, j0 * scale), np.zeros_like(x)
        return f, ev.gradient(x)

    def callback(xk):
        if monitor.iteration(xk, ev.value(xk), ev.cached_stationarity(xk)):
            raise StopIteration

    t_opt = time.perf_counter()
    interrupted = False
    try:
        res = minimize(fun, alpha0, jac=True, method="L-BFGS-B", bounds=list(zip(problem.lower, problem.upper)),
                       callback=callback, options={"maxiter": int(s.max_iter), "gtol": s.tol, "ftol": 1e-15,
                                                   "maxcor": 20, "maxls": 30})
        alpha, status, success, nit = res.x, str(res.message), bool(res.success), int(res.nit)
    except KeyboardInterrupt:
        interrupted, alpha, status, success, nit = True, None, "interrupted", False, len(monitor.history)
    interrupted |= monitor.stop_requested
    if monitor.stop_requested:
        status = "User_Requested_Stop"
    wall = time.perf_counter() - t_opt
    timings = {"forward_s": ev.t_forward, "adjoint_s": ev.t_adjoint,
               "optimiser_and_other_s": wall - ev.t_forward - ev.t_adjoint, "failed_trial_points": failed["count"]}
    return _finish(problem, "reduced", ev, scale, monitor, status, success, {"iter_count": nit}, t_start, j0,
                   alpha, interrupted, timings)


def gauss_newton_hessian(problem: TrajectoryProblem) -> np.ndarray:
    r"""∇²J in the knots α from the frozen linearisation at the initial state: Bᵀ Tᵀ ∇²ℓ T B.

    The whole movement seen as one receding-horizon plan of N = K stages
    (:func:`~hydrostat.control.prediction.horizon_response`, K(m + 1) back-solves at the
    initial state) gives the stage quantities z_j = T_j A + t_j; with the terms' stage
    Hessians (exact for quadratic terms) this is the Gauss–Newton Hessian of the
    linearised movement, and B maps knots to steps.
    """
    from ..fe.linsolve import make_solver
    from ..fe.step import LinearisedStep, State
    from .horizon import CondensedQP
    from .prediction import horizon_response
    from .stages import StageTerms

    sim, disc, K, m = problem.sim, problem.disc, problem.n_steps, problem.m
    state = State(problem.t0, problem.x0, disc.expand(problem.u0).reshape(-1, 3), problem.a_init,
                  np.zeros(disc.n_constraints))
    ls = LinearisedStep(disc, state, problem.a_init, problem.h, make_solver(sim.settings.linear_solver, n=disc.n),
                        None, sim.settings.fibre_stiffness)
    R = horizon_response(ls, problem.J, problem.targets.measure(problem.x0), K)
    max_force = np.asarray(disc.excitation.T @ disc.segments.max_force).ravel()
    cqp = CondensedQP(StageTerms(problem.terms, sim.model.exciter_names, max_force, problem.targets, problem.h, K,
                                 "horizon"))
    T, t = cqp.stage_maps(R, problem.a_init)
    Q = cqp.assemble(T, t, problem.stage_pi)[0]
    Bk = np.kron(problem.B, np.eye(m))
    return Bk.T @ Q @ Bk


LINE_SEARCH_TRIALS = 4
"""Trial points (step 1, ½, ¼, ⅛) before the SQP raises μ and solves its QP again."""
GN_REFRESH_DECREASE = 1e-3
"""Relative decrease per iteration above which the SQP recomputes its Gauss–Newton Hessian."""


def _bfgs_update(H: np.ndarray, sk: np.ndarray, yk: np.ndarray) -> np.ndarray:
    """Powell-damped BFGS: H stays positive definite when the curvature sᵀy is small or negative."""
    Hs = H @ sk
    sHs = float(sk @ Hs)
    if sHs <= 0:
        return H
    sy = float(sk @ yk)
    theta = 1.0 if sy >= 0.2 * sHs else 0.8 * sHs / (sHs - sy)
    r = theta * yk + (1 - theta) * Hs
    return H - np.outer(Hs, Hs) / sHs + np.outer(r, r) / float(sk @ r)


def solve_sqp(problem: TrajectoryProblem, alpha0: np.ndarray, monitor: Monitor,
              scale: float | None = None) -> OptimisationResult:
    r"""Sequential QP on the reduced problem: Gauss–Newton Hessian, exact gradient, line search.

    Each iteration solves the box QP  min_δ ∇Ĵᵀδ + ½ δᵀ(H + μ diag H)δ,  lower ≤ α + δ ≤ upper  (qpOASES),
    and backtracks on the true Ĵ (Armijo, c = 1e-4; at most ``LINE_SEARCH_TRIALS`` points) along δ.
    μ (Levenberg–Marquardt, scaled by H's diagonal) grows tenfold when no trial passes, when only a shortened step does, or
    when a full step achieves < ¼ of the decrease the QP predicted, and shrinks tenfold when it
    achieves > ¾. H is, by ``settings.sqp_hessian``:

    - 'gauss-newton': from the tangents of the movement just simulated
      (:meth:`~hydrostat.control.trajectory.TrajectoryProblem.gauss_newton`), recomputed at each
      accepted point while the objective still falls by more than ``GN_REFRESH_DECREASE`` of itself
      per iteration (the model follows the deformation), then corrected by BFGS updates (which
      learn what Gauss–Newton leaves out: the residual curvature and the damping's third-derivative
      term, and so reach tight tolerances);
    - 'limited-memory': the Gauss–Newton Hessian of the frozen linearisation at the start
      (:func:`gauss_newton_hessian`), corrected by Powell-damped BFGS updates from the exact
      adjoint gradients (positive definite, tends to the true Hessian; cheap per iteration).

    It stops when the projected gradient ‖α − Π(α − ∇Ĵ)‖∞ ≤ tol (the reported ``stationarity``), when
    the (barely damped) QP model predicts a decrease ≤ ``decrease_tol``·J (``model_decrease``, the
    scale-invariant test; off by default), or at ``max_iter``.
    """
    t_start = time.perf_counter()
    s = problem.settings
    alpha, ev, j0, scale = _start(problem, alpha0, monitor, scale)
    kind = s.sqp_hessian(problem.n_variables)
    t_h = time.perf_counter()
    H = scale * (problem.gauss_newton(alpha, ev.steps(alpha)) if kind == "gauss-newton"
                 else gauss_newton_hessian(problem))
    H = 0.5 * (H + H.T)
    t_h = time.perf_counter() - t_h
    n_hessians = 1
    accepted_steps: list[dict] = []  # per iteration: line-search step, damping, model quality (diagnostics)
    qp_failures = 0
    n = H.shape[0]
    from .qp import _OPTIONS, _silenced_stdout

    with _silenced_stdout():
        qp = ca.conic("sqp_step", "qpoases", {"h": ca.Sparsity.dense(n, n)}, dict(_OPTIONS["qpoases"],
                                                                                   error_on_fail=False))
    f, g = ev.value(alpha), ev.gradient(alpha)
    mu_min = 1e-10
    mu = mu_min  # relative to H's diagonal (Marquardt's scaling, below)
    status, success, interrupted, it = "Maximum_Iterations_Exceeded", False, False, 0
    model_decrease = None
    try:
        for it in range(s.max_iter + 1):
            stat = problem.stationarity(alpha, g)
            if monitor.iteration(alpha, f, stat):
                status, interrupted = "User_Requested_Stop", True
                break
            if stat <= s.tol:
                status, success = "Solve_Succeeded", True
                break
            if it == s.max_iter:
                break
            # Marquardt's scaling, μ·diag(H) rather than μ·I: the knots' curvatures span many decades (a prime
            # mover's against a weak muscle's, held up by w_a alone), and a μ measured against the largest
            # would freeze the weak ones
            D = np.maximum(np.diag(H), 1e-10 * max(np.abs(np.diag(H)).max(initial=0.0), 1e-300))
            with _silenced_stdout():
                sol = qp(h=H + np.diag(mu * D), g=g, lbx=problem.lower - alpha, ubx=problem.upper - alpha)
            d = np.clip(np.asarray(sol["x"]).ravel(), problem.lower - alpha, problem.upper - alpha)
            slope = float(g @ d)
            model_decrease = -(slope + 0.5 * float(d @ (H @ d))) / f if f > 0 else None
            if s.decrease_tol > 0 and qp.stats().get("success", True) and mu <= 1e-2 and model_decrease is not None \
                    and model_decrease <= s.decrease_tol:
                status, success = "Solve_Succeeded", True
                break
            if not qp.stats().get("success", True) or not np.isfinite(slope) or slope >= 0:
                # the QP solver stopped short (e.g. its working-set limit on a dense, ill-conditioned H):
                # a diagonally scaled projected-gradient step, a descent direction whenever not stationary
                qp_failures += 1
                d = np.clip(alpha - g / ((1 + mu) * D), problem.lower, problem.upper) - alpha
                slope = float(g @ d)
            if not np.isfinite(slope) or slope >= 0:
                mu = max(10 * mu, 1e-6)
                continue
            # a few halvings only: each trial is a whole-movement simulation, and a step that needs many
            # says the model is poor here, which the Levenberg–Marquardt μ mends at the cost of one QP
            step, accepted = 1.0, False
            for _ in range(LINE_SEARCH_TRIALS):
                f_new = ev.value(alpha + step * d)
                if np.isfinite(f_new) and f_new <= f + 1e-4 * step * slope:
                    accepted = True
                    break
                step *= 0.5
            predicted = -(slope + 0.5 * float(d @ (H @ d)))  # the QP model's decrease for the full step
            if accepted and step == 1.0 and predicted > 0:
                ratio = (f - f_new) / predicted
                mu = max(mu / 10, mu_min) if ratio > 0.75 else 10 * mu if ratio < 0.25 else mu
            elif accepted:
                mu = max(10 * mu, 1e-6)
            if not accepted:
                mu = 10 * mu if mu > mu_min else 1e-4
                if mu > 1e6:
                    status = "Line_Search_Failed"
                    break
                continue
            new = alpha + step * d
            # ‖δ‖∞ is the change in activation the model still asks for, the predicted decrease what it expects
            # to gain: the scaled measures of how far from stationary the iterate is (‖∇Ĵ‖ is dominated by
            # the stiff directions, where a large gradient asks for a tiny move)
            accepted_steps.append({"step": step, "mu_relative_to_diagonal": mu,
                                   "actual_over_predicted": (f - f_new) / predicted if predicted > 0 else None,
                                   "step_inf_norm": float(np.abs(d).max(initial=0.0)),
                                   "predicted_over_objective": predicted / f if f > 0 else None})
            g_new = ev.gradient(new)
            if kind == "gauss-newton" and f - f_new > GN_REFRESH_DECREASE * abs(f):
                t = time.perf_counter()
                H = scale * problem.gauss_newton(new, ev.steps(new))
                t_h += time.perf_counter() - t
                n_hessians += 1
            else:
                H = _bfgs_update(H, new - alpha, g_new - g)
            alpha, f, g = new, f_new, g_new
    except KeyboardInterrupt:
        status, interrupted = "User_Requested_Stop", True
    interrupted |= monitor.stop_requested
    timings = {"hessian": kind, "hessians": n_hessians, "gauss_newton_hessian_s": t_h, "forward_s": ev.t_forward,
               "adjoint_s": ev.t_adjoint, "accepted_steps": accepted_steps, "qp_failures": qp_failures}
    out = _finish(problem, "reduced", ev, scale, monitor, status, success, {"iter_count": it}, t_start, j0,
                  alpha, interrupted, timings)
    out.model_decrease = model_decrease
    return out
