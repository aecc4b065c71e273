r"""The per-step activation problem, built once from terms, solved by name.

    min_a  Σ_terms objective(a; p)   s.t.  lower ≤ a ≤ upper,  constraints(a; p)

with parameters p = (vec H_m, v̄, a_prev) that change every step. The problem
is built symbolically once and handed to a CasADi solver once; each step
only passes new parameter values (and the previous solution as a warm
start). Solvers are chosen by name; when one fails, the next in the
fallback list is tried and the event is recorded.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import HydrostatError
from .terms import Term, TermContext

#: QP plugins that ship with casadi and solve this dense box-constrained QP,
#: fastest first as measured (22 activations, 42 targets: daqp 0.14 ms,
#: qpoases 0.17, osqp 0.19, proxqp 0.21, highs 0.29; ipopt 2.8). HPIPM is left
#: out: in casadi 3.8 it crashes on a QP without general constraints and
#: returns a wrong point with one.
QP_SOLVERS = ("qpoases", "daqp", "osqp", "proxqp", "highs")
SOLVERS = QP_SOLVERS + ("ipopt",)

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
    objective: float = float("nan")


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
    """The terms of one activation problem, with the dimensions they act on (no solver in it)."""

    def __init__(self, terms: list[Term], exciter_names, max_force, targets, h: float):
        if not terms:
            raise HydrostatError("an activation problem needs at least one term, e.g. MotionTarget()")
        self.terms = list(terms)
        m, k = len(exciter_names), len(targets)
        self.m, self.k = m, k
        a = ca.SX.sym("a", m)
        H_m = ca.SX.sym("H_m", k, m)
        v_bar = ca.SX.sym("v_bar", k)
        a_prev = ca.SX.sym("a_prev", m)
        self.ctx = TermContext(a, H_m, v_bar, a_prev, tuple(exciter_names), np.asarray(max_force, dtype=float),
                               tuple(targets.labels), np.asarray(targets.nodes), np.asarray(targets.directions), h)
        f = ca.SX(0)
        lower, upper = np.zeros(m), np.ones(m)
        g, lbg, ubg = [], [], []
        for t in self.terms:
            c = t.contribute(self.ctx)
            f = f + c.objective
            if c.lower is not None:
                lower = np.maximum(lower, c.lower)
            if c.upper is not None:
                upper = np.minimum(upper, c.upper)
            for con in c.constraints:
                n = con.expr.numel()
                g.append(ca.vec(con.expr))
                lbg.append(np.broadcast_to(con.lower, (n,)))
                ubg.append(np.broadcast_to(con.upper, (n,)))
        if (lower > upper).any():
            i = int(np.flatnonzero(lower > upper)[0])
            raise HydrostatError(f"bounds of exciter {exciter_names[i]} are empty: {lower[i]} > {upper[i]}")
        self.lower, self.upper = lower, upper
        # the objective is scaled per step so that its Hessian's largest diagonal
        # entry is 1: solver tolerances are absolute, the data's units are not
        scale = ca.SX.sym("scale")
        p = ca.vertcat(ca.vec(H_m), v_bar, a_prev)
        self.hessian_diagonal = ca.Function("hessian_diagonal", [p], [ca.diag(ca.hessian(f, a)[0])])
        self.nlp = {"x": a, "p": ca.vertcat(p, scale), "f": scale * f}
        if g:
            self.nlp["g"] = ca.vertcat(*g)
        self.lbg = np.concatenate(lbg) if g else np.zeros(0)
        self.ubg = np.concatenate(ubg) if g else np.zeros(0)
        self.objective = ca.Function("objective", [a, p], [f])

    def parameters(self, H_m: np.ndarray, v_bar: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
        H_m = np.asarray(H_m, dtype=float)
        if H_m.shape != (self.k, self.m):
            raise HydrostatError(f"H_m has shape {H_m.shape}, the problem expects ({self.k}, {self.m})")
        return np.concatenate([H_m.ravel(order="F"), np.ravel(v_bar), np.ravel(a_prev)])

    def scale(self, p: np.ndarray) -> float:
        """1 / the largest Hessian diagonal entry of the objective at parameters p."""
        d = np.abs(np.asarray(self.hessian_diagonal(p)).ravel())
        top = d.max(initial=0.0)
        return 1.0 / top if top > 0 else 1.0


class ActivationSolver:
    """Solves an :class:`ActivationProblem` step after step with one solver and its fallbacks."""

    def __init__(self, problem: ActivationProblem, solver: str = "qpoases", fallbacks=("ipopt",)):
        order = [solver] + [s for s in fallbacks if s != solver]
        for s in order:
            if s not in SOLVERS:
                raise HydrostatError(f"unknown solver {s!r}; choose one of: {', '.join(SOLVERS)}")
        self.problem, self.order = problem, order
        self._solvers: dict[str, ca.Function] = {}
        self._warm: dict[str, dict] = {}
        self.log: list[str] = []

    def _function(self, name: str) -> ca.Function:
        if name not in self._solvers:
            opts = dict(_OPTIONS[name], error_on_fail=False)
            with _silenced_stdout():
                if name == "ipopt":
                    self._solvers[name] = ca.nlpsol(f"activations_{name}", "ipopt", self.problem.nlp, opts)
                else:
                    self._solvers[name] = ca.qpsol(f"activations_{name}", name, self.problem.nlp, opts)
        return self._solvers[name]

    def solve(self, H_m, v_bar, a_prev, step: int | None = None) -> QPResult:
        pb = self.problem
        p = pb.parameters(H_m, v_bar, a_prev)
        t0 = time.perf_counter()
        scale = pb.scale(p)
        failures = []
        for name in self.order:
            try:
                fn = self._function(name)
                args = dict(p=np.r_[p, scale], lbx=pb.lower, ubx=pb.upper, lbg=pb.lbg, ubg=pb.ubg, **self._warm.get(name, {}))
                first = name not in self._warm
                with warnings.catch_warnings(), (_silenced_stdout() if first else contextlib.nullcontext()):
                    warnings.simplefilter("ignore")
                    sol = fn(**args)
                stats = fn.stats()
                status = str(stats.get("return_status", stats.get("success")))
                a = np.asarray(sol["x"], dtype=float).ravel()
                if not stats.get("success", False) or not np.isfinite(a).all():
                    raise RuntimeError(f"status {status}")
            except RuntimeError as e:
                msg = f"step {step}: solver {name} failed ({e})" if step is not None else f"solver {name} failed ({e})"
                failures.append(msg)
                self.log.append(msg)
                continue
            self._warm[name] = {"x0": sol["x"], "lam_x0": sol["lam_x"]}
            if pb.lbg.size:
                self._warm[name]["lam_g0"] = sol["lam_g"]
            a = np.clip(a, pb.lower, pb.upper)
            if failures:
                self.log.append(f"step {step}: fell back to {name}")
            return QPResult(a, name, status, time.perf_counter() - t0, failures, float(pb.objective(a, p)))
        raise HydrostatError("every activation solver failed: " + "; ".join(failures))
