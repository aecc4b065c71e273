r"""The per-step tracking controller of Stavness et al. 2012 (SPEC §2).

For the step t_k → t_{k+1} the step system is factorised once at the
current state (fibre stiffness at the previous activations, so the system
is linear in a). One multi-right-hand-side solve gives

    u⁺ = u₀ + H_u a          (columns: rhs at a = 0, then h A(q) e_j),

and with the target map J_m (:mod:`hydrostat.control.targets`)

    v̄ = v* − J_m u₀,   H_m = J_m H_u,

the activation problem of the terms (default: the paper's
(w_m/2)‖v̄ − H_m a‖² + (w_a/2)‖a‖², 0 ≤ a ≤ 1) gives a, and the step is
taken with the solution u₀ + H_u a — no second factorisation.

Target velocity: v* = (p*(t_{k+1}) − p*(t_k)) / h, the central difference
about the step's midpoint, which is what makes q_{k+1} = q_k + h u⁺ land on
the target when tracking is exact; plus optional position feedback
(p*(t_k) − p_k)/τ so that errors do not accumulate.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .qp import ActivationProblem, ActivationSolver, QPResult
from .timing import PhaseTimer
from ..fe.step import Simulator, State
from .targets import Targets
from .terms import L2, MotionTarget, Term


@dataclass(frozen=True)
class ControllerSettings:
    """Settings of the tracking controller (the objective's weights and the solver)."""

    w_m: float = 1.0
    """Weight of the motion-target term, (w_m/2)‖v̄ − H_m a‖² with v in m/s."""
    w_a: float = 0.3
    """Weight of the L2 regulariser (w_a/2)‖a‖². Relative to w_m it trades squared
    velocity error summed over the target rows, (m/s)², against activation². Chosen
    on the ArtiSynth tongue (studies/weights.py, results/weights/): from 0.3 up the
    recruitment ranks as the paper reports (upward bending led by SL); smaller
    weights track closer (protrusion 3.7 % RMS at 1e-3 against 9.5 % at 0.3) by
    loading a few muscles (GGM, MH) far more."""
    feedback_time: float | None = 0.05
    """τ (s) of the position feedback v* += (p* − p)/τ; None turns it off."""
    solver: str = "qpoases"
    """Activation solver: qpoases, daqp, osqp, proxqp, highs or ipopt."""
    fallbacks: tuple[str, ...] = ("ipopt",)
    """Solvers tried in order when ``solver`` fails (each failure is logged)."""

    def __post_init__(self):
        from .. import validate as v

        # weights: 0 switches a term off; negative makes the QP non-convex; huge ones overflow it
        object.__setattr__(self, "w_m", v.nonnegative("w_m", self.w_m, "weight of the motion-target term", maximum=1e12))
        object.__setattr__(self, "w_a", v.nonnegative("w_a", self.w_a, "weight of the L2 activation regulariser",
                                                      maximum=1e12))
        if self.w_m == 0 and self.w_a == 0:
            raise v.ParameterError("w_m", self.w_m, "> 0 when w_a is 0 too (the objective would be empty)",
                                   "weight of the motion-target term")
        if self.feedback_time is not None:
            object.__setattr__(self, "feedback_time", v.positive(
                "feedback_time", self.feedback_time,
                "time constant τ of the position feedback, s (None turns the feedback off)", maximum=1e6))
        if not isinstance(self.solver, str) or not self.solver:
            raise v.ParameterError("solver", self.solver, "a solver name", "activation QP solver")
        if isinstance(self.fallbacks, str) or not all(isinstance(f, str) for f in self.fallbacks):
            raise v.ParameterError("fallbacks", self.fallbacks, "a tuple of solver names",
                                   "solvers tried when the first fails")
        object.__setattr__(self, "fallbacks", tuple(self.fallbacks))


@dataclass
class ControlStep:
    """What one controlled step did."""

    state: State
    a: np.ndarray
    target: np.ndarray
    """p*(t_{k+1}) (k,)."""
    actual: np.ndarray
    """p(t_{k+1}) (k,)."""
    qp: QPResult
    predicted: np.ndarray
    """J_m u⁺ predicted by the linear response (k,)."""
    timings: dict = field(default_factory=dict)
    """Milliseconds: assembly, factor, h (m + 1 back-solves and H_m), qp, finish, total."""


class TrackingController:
    """Chooses each step's activations so that the targets follow a reference.

    ``reference(t)`` returns the target positions p*(t) (k,) in the rows of
    ``targets``; ``terms`` default to the paper's objective from ``settings``.
    """

    def __init__(self, sim: Simulator, targets: Targets, reference: Callable[[float], np.ndarray],
                 terms: list[Term] | None = None, settings: ControllerSettings = ControllerSettings()):
        self.sim, self.targets, self.reference, self.settings = sim, targets, reference, settings
        disc = sim.disc
        J = targets.matrix(disc.n_nodes)
        self.J = J[:, disc.free_dofs_full].tocsr()  # target map on the free dofs
        self.terms = list(terms) if terms is not None else [MotionTarget(settings.w_m), L2(settings.w_a)]
        self.problem, self.solver = self._build_local(self.terms)

    def _build_local(self, terms):
        problem = ActivationProblem(terms, self.sim.model.exciter_names, self.exciter_max_force(), self.targets,
                                    self.sim.settings.h)
        return problem, ActivationSolver(problem, self.settings.solver, self.settings.fallbacks)

    @property
    def solver_log(self) -> list[str]:
        """Solver failures and fallbacks so far."""
        return list(self.solver.log)

    def describe(self) -> dict:
        """What a run record stores about the method (besides settings and terms)."""
        return {"method": "local"}

    @classmethod
    def for_task(cls, sim: Simulator, task, **kw) -> "TrackingController":
        """Track a task's nodes in x, y and z (``task.nodes``, ``task.position(t)`` (n, 3)); a task with its
        own target rows (``task.targets()`` and ``task.reference(t)``, e.g. markers) is tracked on those."""
        if callable(getattr(task, "targets", None)) and callable(getattr(task, "reference", None)):
            return cls(sim, task.targets(), task.reference, **kw)
        targets = Targets.of_nodes(task.nodes)
        return cls(sim, targets, lambda t: np.asarray(task.position(t)).ravel(), **kw)

    def exciter_max_force(self) -> np.ndarray:
        """Σ over an exciter's segments of F_max,seg, N (for effort terms)."""
        disc = self.sim.disc
        if disc.m == 0:
            return np.zeros(0)
        return np.asarray(disc.excitation.T @ disc.segments.max_force).ravel()

    def target_velocity(self, t: float, x: np.ndarray) -> np.ndarray:
        h = self.sim.settings.h
        p_now, p_next = self.reference(t), self.reference(t + h)
        v = (p_next - p_now) / h
        tau = self.settings.feedback_time
        if tau is not None:
            v = v + (p_now - self.targets.measure(x)) / tau
        return v

    def step(self, step_index: int | None = None) -> ControlStep:
        """One controlled step (raises SimulationError with the last good state kept on failure)."""
        sim = self.sim
        s0 = sim.state
        a_prev = s0.a if len(s0.a) == sim.m else np.zeros(sim.m)
        out = {}
        timer = PhaseTimer()

        def solve():
            ls = sim.linearise(stiffness_activation=a_prev)
            timer.add("assembly", ls.timings.assembly)
            timer.add("factor", ls.timings.factor)
            timer.mark()
            qp, x, predicted, t_response = self._choose(ls, a_prev, step_index)
            timer.add("h", t_response)
            timer.add("qp", timer.lap() - t_response)
            out.update(qp=qp, predicted=predicted)
            return ls, x, qp.a

        state = sim.guarded(solve)
        timer.lap("finish")
        timings = timer.result()
        return ControlStep(state, state.a.copy(), self.reference(state.t), self.targets.measure(state.x),
                           out["qp"], out["predicted"], timings)

    def _choose(self, ls, a_prev: np.ndarray, step_index: int | None):
        """The step's activations from the factorised step ``ls``: (QPResult, step solution (u⁺, −λ),
        predicted J_m u⁺, seconds spent on the response)."""
        sim = self.sim
        s0, n = sim.state, sim.disc.n
        t1 = time.perf_counter()
        # refined: an unrefined H (relative error ~1e-7 on the beam) was measured to move the activations by
        # ~2e-8 between the local and the one-stage horizon controller, beyond their 1e-8 agreement
        x0, H = ls.activation_response()
        H_m = self.J @ H[:n]
        v0 = self.J @ x0[:n]
        v_bar = self.target_velocity(s0.t, s0.x) - v0
        extra = {"step_data": self.problem.prepare(ls, a_prev)} if self.problem.needs_step_data else {}
        t_response = time.perf_counter() - t1
        qp = self.solver.solve(H_m, v_bar, a_prev, step_index, v0=v0, p0=self.targets.measure(s0.x),
                               p_star=self.reference(s0.t + sim.settings.h), t=s0.t, **extra)
        return qp, x0 + H @ qp.a, v0 + H_m @ qp.a, t_response
