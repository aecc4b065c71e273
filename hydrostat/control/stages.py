r"""Terms over stages: one description, evaluated by the horizon and trajectory problems.

A stage j is described by its quantities z_j = (a_j, a_{j−1}, v_j, p_{j+1}, w_j)
and its data π_j = (v*_j, p*(t_{j+1}), j, t_j, a_s, d); w_j are the terms' auxiliary
decision variables the stage sees (terms.py, "Auxiliary variables"): its own
copy of each stage-scoped one, then the horizon-scoped ones all stages
share (none in the whole-movement problem, which refuses them). d are the
terms' per-step data (terms.py, "Per-step data") prepared about the
activations a_s from one factorised step, the same at every stage (a
horizon's data are those of its current state); both are absent when no
term declares step data, and the whole-movement problem refuses such terms. From the terms,
:class:`StageTerms` builds once (CasADi SX, then Functions):

- the stage objective ℓ(z; π) of an interior and of the terminal stage,
  with its gradient and Hessian in z;
- the stage constraints lower ≤ c(z; π) ≤ upper and their Jacobian;
- the activation bounds per stage;
- the whole-trajectory part ℓ_traj(z_0 … z_{N−1}; π) where a term has one.

The horizon problem (:mod:`hydrostat.control.horizon`) substitutes the
linear prediction z_j = T_j A + t_j (A = all activations) and gets a dense
QP; the trajectory problem chains the same derivatives through the
simulation's adjoint. Terms thus see the same :class:`StageContext` in the
local, horizon and whole-movement problems.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import HydrostatError
from .qp import flat_variables
from .terms import STEP_DATA_PROBLEMS, StageContext, StepData, Term, checked_terms, declared_variables, quadratic_in


@dataclass
class StageLayout:
    """Sizes and slices of z = (a, a_prev, v, p, w) and π = (v*, p*, stage, t[, a_s, d])."""

    m: int
    k: int
    n_stage_aux: int = 0
    """Entries of w that belong to this stage (stage-scoped auxiliary variables)."""
    n_horizon_aux: int = 0
    """Entries of w shared by all stages (horizon-scoped auxiliary variables), after the stage's own."""
    n_step_data: int = 0
    """Entries of the terms' per-step data d in π; when nonzero, π also holds a_s (m,) before them."""

    @property
    def nz(self) -> int:
        return 2 * self.m + 2 * self.k + self.n_stage_aux + self.n_horizon_aux

    @property
    def npi(self) -> int:
        return 2 * self.k + 2 + (self.m + self.n_step_data if self.n_step_data else 0)

    def split(self, z):
        """(a, a_prev, v, p, w) of z."""
        m, k = self.m, self.k
        return z[:m], z[m:2 * m], z[2 * m:2 * m + k], z[2 * m + k:2 * m + 2 * k], z[2 * m + 2 * k:]


class _StageFunctions:
    """Objective value/gradient/Hessian and constraints of one kind of stage (interior or terminal)."""

    def __init__(self, terms, layout: StageLayout, ctx_of, terminal: bool, variables=()):
        z = ca.SX.sym("z", layout.nz)
        pi = ca.SX.sym("pi", layout.npi)
        ctx = ctx_of(z, pi, terminal)
        f = ca.SX(0)
        g, lbg, ubg = [], [], []
        m = layout.m
        lower, upper = np.zeros(m), np.ones(m)
        self.nonquadratic: list[str] = []
        for t in terms:
            c = t.contribute(ctx)
            f = f + c.objective
            for con in c.constraints:
                e = ca.vec(con.expr)
                n = e.numel()
                g.append(e)
                lbg.append(np.broadcast_to(np.asarray(con.lower, dtype=float), (n,)))
                ubg.append(np.broadcast_to(np.asarray(con.upper, dtype=float), (n,)))
            if c.lower is not None:
                lower = np.maximum(lower, c.lower)
            if c.upper is not None:
                upper = np.minimum(upper, c.upper)
            if not quadratic_in(c.objective, [ca.vec(con.expr) for con in c.constraints], z, pi):
                self.nonquadratic.append(repr(t))
        self.lower, self.upper = lower, upper
        H, grad = ca.hessian(f, z)
        w = 2 * layout.m + 2 * layout.k
        self.flat = flat_variables(variables, [z[w + o:w + o + v.size] for v, o in
                                              zip(variables, np.cumsum([0] + [v.size for v in variables]))], H, w)
        self.objective = ca.Function("stage_objective", [z, pi], [f, grad, H])
        gz = ca.vertcat(*g) if g else ca.SX(0, 1)
        self.n_constraints = gz.numel()
        self.constraints = ca.Function("stage_constraints", [z, pi], [gz, ca.jacobian(gz, z)])
        self.lbg = np.concatenate(lbg) if g else np.zeros(0)
        self.ubg = np.concatenate(ubg) if g else np.zeros(0)


class StageTerms:
    """The terms of a problem with ``n_stages`` stages, compiled to stage functions (module doc)."""

    def __init__(self, terms: list[Term], exciter_names, max_force, targets, h: float, n_stages: int,
                 problem: str):
        self.terms = checked_terms(terms)
        m, k = len(exciter_names), len(targets)
        self.step = StepData(self.terms, m, k)
        """The terms' per-step data (module doc)."""
        if self.step and problem == "trajectory":
            needs = {}
            for t, name, _ in self.step.layout:
                needs.setdefault(t, []).append(repr(name))
            names = "; ".join(f"{type(t).__name__} needs per-step data ({', '.join(n)})" for t, n in needs.items())
            raise HydrostatError(
                f"{names}, prepared from the factorised step at the current state (a first-order model about "
                "it), which the whole-movement problem does not have at each of its steps: use the term in "
                f"{' or '.join(STEP_DATA_PROBLEMS)}")
        self.variables = declared_variables(self.terms, m, k)
        """The terms' auxiliary variables: stage-scoped ones first, then horizon-scoped (module doc)."""
        if self.variables and problem == "trajectory":
            names = ", ".join(dict.fromkeys(repr(v.term) for v in self.variables))
            raise HydrostatError(
                f"{names} declares auxiliary decision variables ({', '.join(v.name for v in self.variables)}), "
                "which the whole-movement problem does not carry: use the term in the local controller "
                "(TrackingController) or a receding horizon (HorizonController)")
        self.variables.sort(key=lambda v: v.scope != "stage")  # stable: declaration order within a scope
        self.layout = StageLayout(m, k, sum(v.size for v in self.variables if v.scope == "stage"),
                                  sum(v.size for v in self.variables if v.scope == "horizon"), self.step.size)
        self.n_stages, self.h, self.problem = int(n_stages), float(h), problem
        self._static = dict(exciter_names=tuple(exciter_names), max_force=np.asarray(max_force, dtype=float),
                            target_labels=tuple(targets.labels), target_nodes=np.asarray(targets.nodes),
                            target_axes=np.asarray(targets.directions), h=float(h))
        self.interior = _StageFunctions(self.terms, self.layout, self.context, False, self.variables) \
            if n_stages > 1 else None
        self.terminal = _StageFunctions(self.terms, self.layout, self.context, True, self.variables)
        kinds = [s for s in (self.interior, self.terminal) if s is not None]
        self.nonquadratic = sorted({t for s in kinds for t in s.nonquadratic})
        self.flat = sorted({t for s in kinds for t in s.flat})
        """Terms whose auxiliary variables the objective has no curvature in (refused by DAQP)."""
        empty = self.terminal.lower > self.terminal.upper
        if self.interior is not None:
            empty |= self.interior.lower > self.interior.upper
        if empty.any():
            i = int(np.flatnonzero(empty)[0])
            raise HydrostatError(f"bounds of exciter {exciter_names[i]} are empty (the terms' Bounds contradict "
                                 "each other)")
        self.trajectory = self._trajectory_function()

    def context(self, z, pi, terminal: bool) -> StageContext:
        a, a_prev, v, p, w = self.layout.split(z)
        m, k = self.layout.m, self.layout.k
        variables, offset = {}, 0
        for var in self.variables:  # w holds them in this order (stage-scoped, then horizon-scoped)
            variables[(id(var.term), var.name)] = w[offset:offset + var.size]
            offset += var.size
        step = {}
        if self.step:
            s = 2 * k + 2
            step = dict(_step_activations=pi[s:s + m], _step_data=self.step.symbols(pi[s + m:]))
        return StageContext(a=a, a_prev=a_prev, velocity=v, position=p, velocity_target=pi[:k],
                            position_target=pi[k:2 * k], stage=pi[2 * k], time=pi[2 * k + 1],
                            n_stages=self.n_stages, terminal=terminal, problem=self.problem,
                            _variables=variables if self.problem != "trajectory" else None, **step, **self._static)

    def stage(self, j: int) -> _StageFunctions:
        return self.terminal if j == self.n_stages - 1 else self.interior

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of all stacked activations (N·m,)."""
        lo = [self.stage(j).lower for j in range(self.n_stages)]
        up = [self.stage(j).upper for j in range(self.n_stages)]
        return np.concatenate(lo), np.concatenate(up)

    def variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of all auxiliary variables of the problem: each stage's own (N × n_stage_aux, stage by
        stage), then the shared ones (n_horizon_aux,)."""
        own = [v for v in self.variables if v.scope == "stage"]
        shared = [v for v in self.variables if v.scope == "horizon"]
        lo = [v.lower for v in own] * self.n_stages + [v.lower for v in shared]
        up = [v.upper for v in own] * self.n_stages + [v.upper for v in shared]
        return (np.concatenate(lo), np.concatenate(up)) if lo else (np.zeros(0), np.zeros(0))

    def _trajectory_function(self):
        N, L = self.n_stages, self.layout
        Z = ca.SX.sym("Z", L.nz, N)
        P = ca.SX.sym("P", L.npi, N)
        ctxs = [self.context(Z[:, j], P[:, j], j == N - 1) for j in range(N)]
        f = ca.SX(0)
        for t in self.terms:
            part = t.contribute_trajectory(ctxs)
            if not (part.is_constant() and float(part) == 0.0):
                if not quadratic_in(part, [], ca.vec(Z), ca.vec(P)):
                    self.nonquadratic.append(repr(t))
                f = f + part
        if f.is_constant() and float(f) == 0.0:
            return None
        H, g = ca.hessian(f, ca.vec(Z))
        return ca.Function("trajectory_objective", [ca.vec(Z), ca.vec(P)], [f, g, H])

    def prepare(self, ls, a_prev: np.ndarray) -> dict:
        """The terms' per-step data for the step factorised in ``ls`` about ``a_prev`` (module doc), as the
        local problem prepares them: {term: {name: values}}."""
        return self.step.prepare(ls, a_prev)

    def stage_data(self, v_target: np.ndarray, p_target: np.ndarray, t0: float, step_data: dict | None = None,
                   step_activations: np.ndarray | None = None) -> np.ndarray:
        """π_j for all stages (N, npi) from target velocities and positions (N, k); with terms that declare
        per-step data, also ``step_data`` (from :meth:`prepare`) and the ``step_activations`` a_s it was
        prepared about, given to every stage (module doc)."""
        N, h = self.n_stages, self.h
        pi = [v_target, p_target, np.arange(N), t0 + h * np.arange(N)]
        if self.step:
            if step_activations is None:
                raise HydrostatError("stage data of terms with per-step data need the activations they were "
                                     "prepared about: pass step_activations=a_prev with step_data="
                                     "stages.prepare(ls, a_prev)")
            a_s = np.ravel(np.asarray(step_activations, dtype=float))
            if a_s.shape != (self.layout.m,):
                raise HydrostatError(f"step_activations has {a_s.size} entries, the problem has {self.layout.m} "
                                     "exciters")
            pi.append(np.tile(np.r_[a_s, self.step.values(step_data)], (N, 1)))
        return np.column_stack(pi)
