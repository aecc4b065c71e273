r"""The per-step activation problem, built once from terms, solved by name.

    min_a  Σ_terms objective(a; p)   s.t.  lower ≤ a ≤ upper,  constraints(a; p)

with parameters p = (vec H_m, J_m u₀, v̄, a_prev, p_k, p*(t_{k+1}), t_k, d) that change
every step (the stage of :class:`~hydrostat.control.terms.StageContext`; d the
terms' per-step data, :class:`~hydrostat.control.terms.StepData`). The problem
is built symbolically once. A quadratic one (every term quadratic in x, every
constraint affine, both smooth in x: :func:`~hydrostat.control.terms.quadratic_in`)
is also compiled into its data p ↦ (Q, c, f₀, C, g₀):

    min_x ½ xᵀQx + cᵀx + f₀   s.t.  lbg ≤ C x + g₀ ≤ ubg,  lower ≤ x ≤ upper,

evaluated once per step and handed to the QP solver (CasADi's conic), which also
gives the objective's scale without evaluating the expressions again; the
reported value is the terms' own expression at the solution. Both the data and
the solvers are called through their buffers
(:class:`~hydrostat.control.buffered.BufferedFunction`): a keyword call's
conversions had cost more than the solve. Ipopt takes the problem
as written, also a non-quadratic one. Each step passes only new values and the
previous solution as a warm start, which qpOASES (from its own last active set) and
OSQP use, Ipopt only for its primal start (without ``warm_start_init_point`` it drops
the multipliers: with them it took 8 instead of 16 iterations a step on the built-in
tongue, but its answers then depend on the path to ~1e-5, its accuracy along the
weakly regularised directions, and a one-stage horizon no longer reproduces the local
controller to 1e-8), and ProxQP and HiGHS, through CasADi, not at all. Solvers are chosen by name; when one fails,
the next in the fallback list is tried and the event is recorded.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings
from dataclasses import InitVar, dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from ..errors import HydrostatError
from .buffered import BufferedFunction
from .terms import StageContext, StepData, Term, checked_terms, declared_variables, quadratic_in

#: QP plugins that ship with casadi and solve this dense box-constrained QP,
#: fastest first as measured (22 activations, 42 targets: daqp 0.14 ms,
#: qpoases 0.17, osqp 0.19, proxqp 0.21, highs 0.29; ipopt 2.8). HPIPM is left
#: out: in casadi 3.8 it crashes on a QP without general constraints and
#: returns a wrong point with one.
QP_SOLVERS = ("qpoases", "daqp", "osqp", "proxqp", "highs")
SOLVERS = QP_SOLVERS + ("ipopt",)
#: solvers that need a positive definite Hessian: DAQP (as casadi calls it, without its proximal
#: iterations) fails on a problem that is linear in some unknown, e.g. MinMax's bound t
STRICTLY_CONVEX = ("daqp",)

_OPTIONS = {
    "qpoases": {"printLevel": "none"},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 20000, "polish": True}},
    "proxqp": {"proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0, "max_iter": 20000}},
    "daqp": {},
    "highs": {"highs": {"output_flag": False, "dual_feasibility_tolerance": 1e-10,
                        "primal_feasibility_tolerance": 1e-10, "qp_regularization_value": 0.0}},
    "ipopt": {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
              "ipopt.acceptable_tol": 1e-10},
}


@dataclass
class QPResult:
    a: np.ndarray
    """The activations (m,), clipped to their bounds (interior-point and ADMM
    solvers return points up to their tolerance outside)."""
    solver: str
    """The solver that produced ``a``."""
    status: str
    """That solver's return status."""
    seconds: float
    """Wall time of all attempts."""
    failures: list[str] = field(default_factory=list)
    """Messages of solvers that failed before ``solver`` succeeded."""
    objective: InitVar[float | Callable[[], float]] = float("nan")
    """The objective at the solution, or a function that gives it: evaluated at the first read of
    :attr:`objective`, since a controlled step does not read it (the terms' expressions cost 0.3 ms a step
    with 22 activations and 42 target rows)."""
    plan: np.ndarray | None = None
    """A horizon's whole plan (N, m), whose first row is ``a``; None for the local QP."""
    auxiliary: np.ndarray | None = None
    """The terms' auxiliary decision variables (empty when none): in declaration order (local QP), or
    each stage's own then the shared ones (horizon, :class:`~hydrostat.control.horizon.CondensedQP`)."""

    def __post_init__(self, objective):
        self._objective = objective

    def __getstate__(self):  # (pickled with its value: a function of a solver's data does not travel)
        state = dict(self.__dict__)
        state["_objective"] = self.objective
        return state


def _objective_value(self: QPResult) -> float:
    if callable(self._objective):
        self._objective = float(self._objective())
    return self._objective


QPResult.objective = property(_objective_value, doc="The objective at the solution, from the terms' own "
                              "expressions (the local QP's; a horizon's is its condensed QP's value).")


@dataclass(frozen=True)
class QuadraticData:
    """One step's quadratic problem, min ½ xᵀQx + cᵀx + f₀ s.t. lbg ≤ C x + g₀ ≤ ubg and the bounds on x
    (:meth:`ActivationProblem.quadratic`). Q and C are held as their nonzeros in the sparsity of
    :attr:`ActivationProblem.qp_structure`, which is what the QP solvers take."""

    Q_nonzeros: np.ndarray
    c: np.ndarray
    f0: float
    C_nonzeros: np.ndarray
    g0: np.ndarray
    scale: float
    """1 / the largest diagonal entry of Q: the solvers get the objective times this (their tolerances
    are absolute, the data's units are not)."""
    structure: dict
    """The sparsity of Q (``h``) and C (``a``)."""

    @property
    def Q(self) -> ca.DM:
        return ca.DM(self.structure["h"], self.Q_nonzeros)

    @property
    def C(self) -> ca.DM:
        return ca.DM(self.structure["a"], self.C_nonzeros)

    def objective(self, x: np.ndarray) -> float:
        """½ xᵀQx + cᵀx + f₀: the objective to an absolute error of ~eps·|f₀| (expanded about x = 0), so not
        for values far below f₀ (:meth:`ActivationProblem.objective` evaluates the terms' expressions)."""
        return float(0.5 * x @ np.asarray(self.Q) @ x + self.c @ x + self.f0)


@contextlib.contextmanager
def _silenced_stdout():
    """Silence C-level stdout: qpOASES prints its licence banner when its
    problem object is created and first solved, whatever printLevel says."""
    try:
        sys.stdout.flush()
        fd = os.dup(1)
    except (OSError, ValueError):  # no real file descriptor 1: nothing to silence
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


class ActivationProblem:
    """The terms of the local (one-stage) activation problem, with the dimensions they act on.

    The stage is the step t_k → t_{k+1}: v = J_m u₀ + H_m a, p = p_k + h v
    (:class:`~hydrostat.control.terms.StageContext`). No solver in it.
    """

    def __init__(self, terms: list[Term], exciter_names, max_force, targets, h: float):
        self.terms = checked_terms(terms)
        m, k = len(exciter_names), len(targets)
        self.m, self.k, self.h = m, k, h
        a = ca.SX.sym("a", m)
        H_m = ca.SX.sym("H_m", k, m)
        v0 = ca.SX.sym("v0", k)
        v_bar = ca.SX.sym("v_bar", k)
        a_prev = ca.SX.sym("a_prev", m)
        p0 = ca.SX.sym("p0", k)
        p_star = ca.SX.sym("p_star", k)
        time = ca.SX.sym("t")
        velocity = v0 + ca.mtimes(H_m, a)
        # per-step data the terms declare (terms.py, "Per-step data"), appended to p in term order
        self.step = StepData(self.terms, m, k)
        step_sym = ca.SX.sym("step_data", self.step.size)
        # auxiliary decision variables the terms declare (terms.py, "Auxiliary variables"), after a
        # (one stage: a variable's scope, stage or horizon, makes no difference here)
        declared = declared_variables(self.terms, m, k)
        aux = [ca.SX.sym(f"{type(v.term).__name__}_{v.name}", v.size) for v in declared]
        aux_vars = {(id(v.term), v.name): sym for v, sym in zip(declared, aux)}
        aux_lo, aux_hi = [v.lower for v in declared], [v.upper for v in declared]
        x = ca.vertcat(a, *aux)
        self.ctx = StageContext(
            a=a, a_prev=a_prev, velocity=velocity, position=p0 + h * velocity, velocity_target=v0 + v_bar,
            position_target=p_star, exciter_names=tuple(exciter_names), max_force=np.asarray(max_force, dtype=float),
            target_labels=tuple(targets.labels), target_nodes=np.asarray(targets.nodes),
            target_axes=np.asarray(targets.directions), h=h, stage=0, time=time, n_stages=1, terminal=True,
            problem="local", _H_m=H_m, _v_bar=v_bar, _step_data=self.step.symbols(step_sym),
            _step_activations=a_prev, _variables=aux_vars)
        p = ca.vertcat(ca.vec(H_m), v0, v_bar, a_prev, p0, p_star, time, step_sym)
        f = ca.SX(0)
        lower, upper = np.zeros(m), np.ones(m)
        g, lbg, ubg = [], [], []
        self.nonquadratic: list[str] = []
        """Terms whose objective is not quadratic or whose constraints are not affine in a."""
        for t in self.terms:
            c = t.contribute(self.ctx)
            obj = c.objective + t.contribute_trajectory([self.ctx])
            f = f + obj
            if c.lower is not None:
                lower = np.maximum(lower, c.lower)
            if c.upper is not None:
                upper = np.minimum(upper, c.upper)
            for con in c.constraints:
                n = con.expr.numel()
                g.append(ca.vec(con.expr))
                lbg.append(np.broadcast_to(con.lower, (n,)))
                ubg.append(np.broadcast_to(con.upper, (n,)))
            if not quadratic_in(obj, [ca.vec(con.expr) for con in c.constraints], x, p):
                self.nonquadratic.append(repr(t))
        empty = lower > upper
        if empty.any():
            i = int(np.flatnonzero(empty)[0])
            raise HydrostatError(f"bounds of exciter {exciter_names[i]} are empty: {lower[i]} > {upper[i]} "
                                 "(the terms' Bounds contradict each other)")
        self.lower, self.upper = lower, upper
        self.flat = flat_variables(declared, aux, ca.hessian(f, x)[0], m)
        """Terms whose auxiliary variables the objective has no curvature in (refused by DAQP)."""
        self.n_x = x.numel()
        """Size of the decision vector x = (a, auxiliary variables)."""
        self.x_lower = np.concatenate([lower, *aux_lo])
        self.x_upper = np.concatenate([upper, *aux_hi])
        # the objective is scaled per step so that its Hessian's largest diagonal
        # entry is 1: solver tolerances are absolute, the data's units are not
        scale = ca.SX.sym("scale")
        self.n_parameters = p.numel()
        self.hessian_diagonal = ca.Function("hessian_diagonal", [x, p], [ca.diag(ca.hessian(f, x)[0])])
        self.nlp = {"x": x, "p": ca.vertcat(p, scale), "f": scale * f}
        if g:
            self.nlp["g"] = ca.vertcat(*g)
        self.lbg = np.concatenate(lbg) if g else np.zeros(0)
        self.ubg = np.concatenate(ubg) if g else np.zeros(0)
        self.objective = ca.Function("objective", [x, p], [f])
        """Objective at (x, p); x = a when no term declares auxiliary variables."""
        self.qp_data: ca.Function | None = None
        """p ↦ (Q, c, f₀, C, g₀) of a quadratic problem, f(x) = ½ xᵀQx + cᵀx + f₀ and constraints
        g(x) = C x + g₀ (None when a term is not quadratic): one evaluation per step gives the QP
        solvers their data and the objective's scale (:meth:`quadratic`)."""
        self.qp_structure: dict | None = None
        """Sparsity of Q and C, as :func:`casadi.conic` takes it (None when a term is not quadratic)."""
        if not self.nonquadratic:
            gv = ca.vertcat(*g) if g else ca.SX(0, 1)
            zero = ca.SX.zeros(x.sparsity())
            Q, c = ca.hessian(f, x)
            # at x = 0 (exact for a quadratic f and an affine g): the data depend on p only
            data = (Q, ca.densify(c), ca.densify(f), ca.jacobian(gv, x), ca.densify(gv))  # (dense: full buffers)
            outs = [ca.substitute(e, x, zero) for e in data]
            self.qp_data = ca.Function("qp_data", [p], outs, ["p"], ["Q", "c", "f0", "C", "g0"], {"cse": True})
            self.qp_structure = {"h": outs[0].sparsity(), "a": outs[3].sparsity()}
            rows, cols = outs[0].sparsity().get_triplet()
            self._diagonal = np.flatnonzero(np.asarray(rows) == np.asarray(cols))
            self._qp_data_call = BufferedFunction(self.qp_data)

    @property
    def needs_step_data(self) -> bool:
        return bool(self.step)

    def prepare(self, ls, a_prev: np.ndarray) -> dict:
        """Every term's per-step data for the step factorised in ``ls``: {term: {name: values}}."""
        return self.step.prepare(ls, a_prev)

    def parameters(self, H_m: np.ndarray, v_bar: np.ndarray, a_prev: np.ndarray, v0=None, p0=None, p_star=None,
                   t: float = 0.0, step_data: dict | None = None) -> np.ndarray:
        """The parameter vector of one step. ``v0`` = J_m u₀ (velocity at a = 0), ``p0`` = p_k and
        ``p_star`` = p*(t_{k+1}) are needed by velocity-level terms that look at v itself and by position
        terms; the tracking controller passes them all. ``step_data`` ({term: {name: values}}, from
        :meth:`prepare`) fills the terms' declared per-step parameters."""
        H_m = np.asarray(H_m, dtype=float)
        if H_m.shape != (self.k, self.m):
            raise HydrostatError(f"H_m has shape {H_m.shape}, the problem expects ({self.k}, {self.m})")
        z = np.zeros(self.k)
        parts = [np.ravel(v0) if v0 is not None else z, np.ravel(v_bar), np.ravel(a_prev),
                 np.ravel(p0) if p0 is not None else z, np.ravel(p_star) if p_star is not None else z]
        for name, x, n in zip(("v0", "v_bar", "a_prev", "p0", "p_star"), parts, (self.k, self.k, self.m, self.k, self.k)):
            if x.shape != (n,):
                raise HydrostatError(f"{name} has {x.size} entries, the problem expects {n}")
        p = np.concatenate([H_m.ravel(order="F"), *parts, [float(t)], self.step.values(step_data)])
        if not np.isfinite(p).all():
            raise HydrostatError("non-finite data in the activation problem (response, targets or previous "
                                 "activations): the simulation or the reference produced NaN/inf")
        return p

    def quadratic(self, p: np.ndarray) -> "QuadraticData":
        """The quadratic problem at parameters p (:attr:`qp_data`; a quadratic problem only)."""
        d = self._qp_data_call(p=p)
        peak = np.abs(d["Q"][self._diagonal]).max(initial=0.0)
        return QuadraticData(d["Q"], d["c"], float(d["f0"][0]), d["C"], d["g0"], 1.0 / peak if peak > 0 else 1.0,
                             self.qp_structure)

    def scale(self, p: np.ndarray, a: np.ndarray | None = None) -> float:
        """1 / the largest Hessian diagonal entry of the objective at parameters p (and decision vector a)."""
        a = np.zeros(self.n_x) if a is None else a
        d = np.abs(np.asarray(self.hessian_diagonal(a, p)).ravel())
        top = d.max(initial=0.0)
        return 1.0 / top if top > 0 else 1.0


def flat_variables(declared, symbols, hessian: ca.SX, offset: int) -> list[str]:
    """Terms (repr) with an auxiliary variable whose Hessian diagonal is structurally zero; the variables
    ``declared`` sit, as ``symbols``, in the decision vector from ``offset`` on."""
    d = ca.diag(hessian)
    out, i = [], offset
    for v, sym in zip(declared, symbols):
        n = sym.numel()
        if any(d[j].is_zero() for j in range(i, i + n)):
            out.append(repr(v.term))
        i += n
    return list(dict.fromkeys(out))


class SolverChain:
    """A solver and its fallbacks, tried in order for each problem; every failure is logged.

    Subclasses say how a solver is built (``_build``), called (``_arguments``)
    and warm-started (``_warm_start``); ``_solve_chain`` is the shared loop.
    """

    def __init__(self, solver: str, fallbacks, nonquadratic: list[str], flat: list[str] = ()):
        order = [solver] + [s for s in fallbacks if s != solver]
        for s in order:
            if s not in SOLVERS:
                raise HydrostatError(f"unknown solver {s!r}; choose one of: {', '.join(SOLVERS)}")
        strict = [s for s in order if s in STRICTLY_CONVEX]
        if flat and strict:
            others = ", ".join(s for s in SOLVERS if s not in STRICTLY_CONVEX)
            raise HydrostatError(
                f"the QP solver {strict[0]} needs an objective strictly convex in every unknown, but the auxiliary "
                f"variables of {', '.join(flat)} enter it without curvature (an LP part): use another solver "
                f"({others}), e.g. solver='qpoases', and leave {strict[0]} out of the fallbacks")
        if nonquadratic:
            qp = [s for s in order if s in QP_SOLVERS]
            if qp:
                raise HydrostatError(
                    f"the QP solver {qp[0]} needs objectives quadratic and constraints affine in the activations, "
                    f"and smooth in them (no |·|, min, max, if_else or comparison of them), but "
                    f"{', '.join(nonquadratic)} is not: write a kink with auxiliary variables and constraints "
                    "(as MinMax does), or use solver='ipopt' (--solver ipopt) with no QP fallbacks")
        self.order = order
        self._solvers: dict[str, ca.Function] = {}
        self._calls: dict[str, BufferedFunction] = {}  # (each solver called through its buffers: module doc)
        self._warm: dict[str, dict] = {}
        self.log: list[str] = []

    def _function(self, name: str) -> ca.Function:
        if name not in self._solvers:
            with _silenced_stdout():
                self._solvers[name] = self._build(name, dict(_OPTIONS[name], error_on_fail=False))
        return self._solvers[name]

    def _solve_chain(self, step, *data):
        """(solver name, solution dict, status, failures) of the first solver that succeeds."""
        failures = []
        for name in self.order:
            try:
                fn = self._function(name)
                call = self._calls.get(name)
                fresh = call is None or call.fn is not fn
                if fresh:  # (qpOASES prints its banner when a memory of it is made, as the buffer's is)
                    with _silenced_stdout():
                        call = self._calls[name] = BufferedFunction(fn)
                first = fresh or name not in self._warm
                args = {**self._arguments(name, *data), **self._warm.get(name, {})}
                with warnings.catch_warnings(), (_silenced_stdout() if first else contextlib.nullcontext()):
                    warnings.simplefilter("ignore")
                    sol = call(**args)
                stats = call.stats()
                status = str(stats.get("return_status", stats.get("success")))
                if not stats.get("success", False) or not np.isfinite(np.asarray(sol["x"], dtype=float)).all():
                    raise RuntimeError(f"status {status}")
            except RuntimeError as e:
                msg = f"step {step}: solver {name} failed ({e})" if step is not None else f"solver {name} failed ({e})"
                failures.append(msg)
                self.log.append(msg)
                continue
            self._warm[name] = self._warm_start(sol)
            if failures:
                self.log.append(f"step {step}: fell back to {name}")
            return name, sol, status, failures
        raise HydrostatError("every activation solver failed: " + "; ".join(failures))

    def _build(self, name: str, opts: dict) -> ca.Function:
        raise NotImplementedError

    def _arguments(self, name: str, *data) -> dict:
        raise NotImplementedError

    def _warm_start(self, sol) -> dict:
        raise NotImplementedError


class ActivationSolver(SolverChain):
    """Solves an :class:`ActivationProblem` step after step with one solver and its fallbacks."""

    def __init__(self, problem: ActivationProblem, solver: str = "qpoases", fallbacks=("ipopt",)):
        super().__init__(solver, fallbacks, problem.nonquadratic, problem.flat)
        self.problem = problem

    def _build(self, name, opts):
        # Ipopt takes the problem as the terms wrote it (also a non-quadratic one); a QP solver its
        # numeric data, evaluated once per step (:meth:`ActivationProblem.quadratic`): handed the symbolic
        # problem (qpsol), it would evaluate the same expressions again inside every call
        if name == "ipopt":
            return ca.nlpsol(f"activations_{name}", "ipopt", self.problem.nlp, opts)
        return ca.conic(f"activations_{name}", name, self.problem.qp_structure, opts)

    def _arguments(self, name, p, data: QuadraticData | None, scale: float):
        pb = self.problem
        if name == "ipopt":
            return dict(p=np.r_[p, scale], lbx=pb.x_lower, ubx=pb.x_upper, lbg=pb.lbg, ubg=pb.ubg)
        return dict(h=scale * data.Q_nonzeros, g=scale * data.c, a=data.C_nonzeros, lba=pb.lbg - data.g0,
                    uba=pb.ubg - data.g0, lbx=pb.x_lower, ubx=pb.x_upper)

    def _warm_start(self, sol):
        warm = {"x0": sol["x"], "lam_x0": sol["lam_x"]}
        if self.problem.lbg.size:
            multipliers = "lam_a" if "lam_a" in sol else "lam_g"  # (a QP solver's; Ipopt's)
            warm[multipliers + "0"] = sol[multipliers]
        return warm

    def solve(self, H_m, v_bar, a_prev, step: int | None = None, **stage) -> QPResult:
        """Solve one step's problem; ``stage`` passes ``v0``, ``p0``, ``p_star``, ``t`` (see
        :meth:`ActivationProblem.parameters`)."""
        pb = self.problem
        p = pb.parameters(H_m, v_bar, a_prev, **stage)
        t0 = time.perf_counter()
        data = pb.quadratic(p) if pb.qp_data is not None else None
        scale = data.scale if data is not None else pb.scale(p)
        name, sol, status, failures = self._solve_chain(step, p, data, scale)
        x = np.clip(np.asarray(sol["x"], dtype=float).ravel(), pb.x_lower, pb.x_upper)
        # the value from the terms' own expressions: the expanded ½xᵀQx + cᵀx + f₀ carries an error of
        # eps·|f₀|, which near exact tracking (f ≪ f₀) can make a sum of squares come out negative
        return QPResult(x[: pb.m], name, status, time.perf_counter() - t0, failures,
                        lambda: float(pb.objective(x, p)), auxiliary=x[pb.m:])
