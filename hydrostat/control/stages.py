r"""Terms over stages: one description, evaluated by the horizon and trajectory problems.

A stage j is described by its quantities z_j = (a_j, a_{j−1}, v_j, p_{j+1})
and its data π_j = (v*_j, p*(t_{j+1}), j, t_j). From the terms,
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
from .terms import StageContext, Term, checked_terms


@dataclass
class StageLayout:
    """Sizes and slices of z = (a, a_prev, v, p) and π = (v*, p*, stage, t)."""

    m: int
    k: int

    @property
    def nz(self) -> int:
        return 2 * self.m + 2 * self.k

    @property
    def npi(self) -> int:
        return 2 * self.k + 2

    def split(self, z):
        m, k = self.m, self.k
        return z[:m], z[m:2 * m], z[2 * m:2 * m + k], z[2 * m + k:]


class _StageFunctions:
    """Objective value/gradient/Hessian and constraints of one kind of stage (interior or terminal)."""

    def __init__(self, terms, layout: StageLayout, ctx_of, terminal: bool):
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
            affine = True
            for con in c.constraints:
                e = ca.vec(con.expr)
                n = e.numel()
                g.append(e)
                lbg.append(np.broadcast_to(np.asarray(con.lower, dtype=float), (n,)))
                ubg.append(np.broadcast_to(np.asarray(con.upper, dtype=float), (n,)))
                affine &= not ca.depends_on(ca.jacobian(e, z), z)
            if c.lower is not None:
                lower = np.maximum(lower, c.lower)
            if c.upper is not None:
                upper = np.minimum(upper, c.upper)
            if not affine or ca.depends_on(ca.hessian(c.objective, z)[0], z):
                self.nonquadratic.append(repr(t))
        self.lower, self.upper = lower, upper
        H, grad = ca.hessian(f, z)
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
        self.layout = StageLayout(len(exciter_names), len(targets))
        self.n_stages, self.h, self.problem = int(n_stages), float(h), problem
        self._static = dict(exciter_names=tuple(exciter_names), max_force=np.asarray(max_force, dtype=float),
                            target_labels=tuple(targets.labels), target_nodes=np.asarray(targets.nodes),
                            target_axes=np.asarray(targets.directions), h=float(h))
        self.interior = _StageFunctions(self.terms, self.layout, self.context, terminal=False) \
            if n_stages > 1 else None
        self.terminal = _StageFunctions(self.terms, self.layout, self.context, terminal=True)
        kinds = [s for s in (self.interior, self.terminal) if s is not None]
        self.nonquadratic = sorted({t for s in kinds for t in s.nonquadratic})
        empty = self.terminal.lower > self.terminal.upper
        if self.interior is not None:
            empty |= self.interior.lower > self.interior.upper
        if empty.any():
            i = int(np.flatnonzero(empty)[0])
            raise HydrostatError(f"bounds of exciter {exciter_names[i]} are empty (the terms' Bounds contradict "
                                 "each other)")
        self.trajectory = self._trajectory_function()

    def context(self, z, pi, terminal: bool) -> StageContext:
        a, a_prev, v, p = self.layout.split(z)
        k = self.layout.k
        return StageContext(a=a, a_prev=a_prev, velocity=v, position=p, velocity_target=pi[:k],
                            position_target=pi[k:2 * k], stage=pi[2 * k], time=pi[2 * k + 1],
                            n_stages=self.n_stages, terminal=terminal, problem=self.problem, **self._static)

    def stage(self, j: int) -> _StageFunctions:
        return self.terminal if j == self.n_stages - 1 else self.interior

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of all stacked activations (N·m,)."""
        lo = [self.stage(j).lower for j in range(self.n_stages)]
        up = [self.stage(j).upper for j in range(self.n_stages)]
        return np.concatenate(lo), np.concatenate(up)

    def _trajectory_function(self):
        N, L = self.n_stages, self.layout
        Z = ca.SX.sym("Z", L.nz, N)
        P = ca.SX.sym("P", L.npi, N)
        ctxs = [self.context(Z[:, j], P[:, j], j == N - 1) for j in range(N)]
        f = ca.SX(0)
        for t in self.terms:
            part = t.contribute_trajectory(ctxs)
            if not (part.is_constant() and float(part) == 0.0):
                if ca.depends_on(ca.hessian(part, ca.vec(Z))[0], ca.vec(Z)):
                    self.nonquadratic.append(repr(t))
                f = f + part
        if f.is_constant() and float(f) == 0.0:
            return None
        H, g = ca.hessian(f, ca.vec(Z))
        return ca.Function("trajectory_objective", [ca.vec(Z), ca.vec(P)], [f, g, H])

    def stage_data(self, v_target: np.ndarray, p_target: np.ndarray, t0: float) -> np.ndarray:
        """π_j for all stages (N, npi) from target velocities and positions (N, k)."""
        N, h = self.n_stages, self.h
        return np.column_stack([v_target, p_target, np.arange(N), t0 + h * np.arange(N)])
