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

With few target rows (k well below m: one target point, as when a user drags a single target) H_m
comes from k adjoint solves instead, H_m = Wᵀ B_u with W the velocity rows of K⁻¹ [J_mᵀ; 0] for the
symmetric step matrix K and the activation columns B_u = h A(q), and the step taken from one more solve
for the chosen a
(``ControllerSettings.target_response``).

Target velocity over the step [t_k, t_k + h] (:meth:`TrackingController.step_velocity`):

* by default the mean velocity v̂* = (p*(t_k + h) − p*(t_k)) / h, the central
  difference about the step's midpoint, which is what makes
  q_{k+1} = q_k + h u⁺ land on the target when tracking is exact;
* for a task that knows its velocity (``reference_velocity``, e.g. the
  derivative of a marker task's spline) its value at the midpoint,
  v̂* = ṗ*(t_k + h/2). For any C³ reference the two agree to second order,

      (p*(t_k + h) − p*(t_k)) / h = ṗ*(t_k + h/2) + (h²/24) p⃛*(ξ),

  whereas the derivative at the step's end, ṗ*(t_k + h) = mean + (h/2) p̈* +
  O(h²), is only first order (it leads the movement by half a step). The
  midpoint derivative is the spline's own velocity, not a difference of two
  positions, and the O(h²) gap it leaves per step sums to at most
  (h²/24)·|p̈*(T) − p̈*(0)| of position over a movement (micrometres at
  h = 10 ms), which the position feedback removes.

Plus optional position feedback (p*(t_k) − p_k)/τ so that errors do not accumulate.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from .prediction import step_response
from .qp import ActivationProblem, ActivationSolver, QPResult
from .timing import PhaseTimer
from ..errors import HydrostatError
from ..fe.step import Simulator, State
from .targets import Targets
from .terms import L2, MotionTarget, Term


TARGET_RESPONSES = ("auto", "direct", "adjoint")

#: with ``target_response = 'auto'`` the adjoint response is taken when k ≤ m − ADJOINT_MARGIN. It solves
#: k + 1 columns (and the predicted shift's) and then the step taken, one column more in a call of its own;
#: the direct one m + 1 columns in one call. On the 740-hex tongue with the lagged matrix (one thread beside
#: the worker's factorisation), per call in the loop: 1 column 0.4–0.6 ms, 5 columns 1.8–2.1, 8 columns
#: 2.2–2.5, 11 columns 2.9–3.0, 13 columns 3.0–3.2. Per controlled step (results/target_response/, medians
#: of 4 interleaved runs, two runs of the study): with 22 activations the adjoint response gains 2.5–3.0
#: and 3.2 ms at k = 3 and 6, −0.4 to 2.1 ms at k = 9, and loses 0.6–2.0 ms at k = 15; with 11 it gains
#: 0.3–1.9 ms at k = 3 and gives no reliable gain from k = 6 on.
ADJOINT_MARGIN = 8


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
    target_response: str = "auto"
    """How H_m = J_m H_u is computed each step: ``direct`` solves the m activation columns (H_u for every
    unknown, then J_m H_u), ``adjoint`` the k target rows (H_m = Wᵀ B_u with W the velocity rows of
    K⁻¹ [J_mᵀ; 0], the step matrix being symmetric; :meth:`~hydrostat.fe.step.LinearisedStep.target_response`) and then the step taken
    with one more back-solve; ``auto`` takes ``adjoint`` when k ≤ m − 8 (:data:`ADJOINT_MARGIN`; one target
    point with 11 activations, up to four with 22) and no term needs the full response (a stiffness
    target's step data), else ``direct``. Both agree to the unrefined solve's accuracy (~2e-7 relative on
    the 740-hex tongue); the step taken is refined either way. A horizon always takes ``direct``."""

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
        if self.target_response not in TARGET_RESPONSES:
            raise v.ParameterError("target_response", self.target_response, " or ".join(TARGET_RESPONSES),
                                   "how the target rows' response H_m is computed")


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
    """Milliseconds: assembly, factor, h (the response: m + 1 back-solves and H_m, or with the adjoint
    response k + 1 and the step taken's), qp, finish, total."""


class TrackingController:
    """Chooses each step's activations so that the targets follow a reference.

    ``reference(t)`` returns the target positions p*(t) (k,) in the rows of
    ``targets``; ``terms`` default to the paper's objective from ``settings``;
    ``reference_velocity(t)``, if given, ṗ*(t) (k,), which the velocity targets are
    taken from (module doc): a task's exact one, or an estimate
    (:meth:`~hydrostat.control.live.MovableTargets.velocity` of a dragged target).
    """

    def __init__(self, sim: Simulator, targets: Targets, reference: Callable[[float], np.ndarray],
                 terms: list[Term] | None = None, settings: ControllerSettings = ControllerSettings(),
                 reference_velocity: Callable[[float], np.ndarray] | None = None,
                 point_weights: Mapping[int, float] | None = None):
        self.sim, self.targets, self.settings = sim, targets, settings
        self.reference = StepMemo(reference)
        """p*(t) (k,), each t evaluated once per step (:class:`StepMemo`)."""
        self.reference_velocity = reference_velocity
        """ṗ*(t) (k,) in the rows of ``targets``, or None: velocity targets by differences (module doc)."""
        disc = sim.disc
        if disc.m == 0:
            raise HydrostatError(f"model {sim.model.name} has no exciters: a controller has no activation to choose "
                                 "(simulate the passive model instead: hydrostat simulate --activate)")
        self.J = targets.free_matrix(disc)  # target map on the free dofs
        # point_weights (target point id → weight, e.g. a marker task's) shape the default terms only
        self.terms = list(terms) if terms is not None else [MotionTarget(settings.w_m, node_weights=point_weights),
                                                            L2(settings.w_a)]
        self.problem, self.solver = self._build_local(self.terms)
        self.adjoint = self._adjoint_response(settings.target_response)
        """True when H_m comes from k adjoint solves (``ControllerSettings.target_response``)."""
        self._J_free = self.J.T.toarray() if self.adjoint else None

    def _build_local(self, terms):
        problem = ActivationProblem(terms, self.sim.model.exciter_names, self.exciter_max_force(), self.targets,
                                    self.sim.settings.h)
        return problem, ActivationSolver(problem, self.settings.solver, self.settings.fallbacks)

    @property
    def solver_log(self) -> list[str]:
        """Solver failures and fallbacks so far."""
        return list(self.solver.log)

    def _adjoint_response(self, mode: str) -> bool:
        """Whether H_m is computed by adjoint solves, for ``mode`` (``ControllerSettings.target_response``)."""
        k, m = self.J.shape[0], self.sim.m
        full = self.problem.needs_step_data
        if mode == "adjoint" and full:
            raise HydrostatError("target_response='adjoint' gives H_m only, and a term of this controller needs the "
                                 "full response H_u (per-step data, e.g. a stiffness target): use "
                                 "target_response='direct' or 'auto'")
        if mode == "auto":
            return not full and k <= m - ADJOINT_MARGIN
        return mode == "adjoint"

    def describe(self) -> dict:
        """What a run record stores about the method (besides settings and terms)."""
        return {"method": "local", "target_response": "adjoint" if self.adjoint else "direct"}

    @classmethod
    def for_task(cls, sim: Simulator, task, **kw) -> "TrackingController":
        """The controller on a task's target rows, references and point weights (:func:`task_reference`,
        :func:`task_point_weights`)."""
        targets, reference, velocity = task_reference(task)
        kw.setdefault("point_weights", task_point_weights(task))
        return cls(sim, targets, reference, reference_velocity=velocity, **kw)

    def exciter_max_force(self) -> np.ndarray:
        """Σ over an exciter's segments of F_max,seg, N (for effort terms)."""
        disc = self.sim.disc
        if disc.m == 0:
            return np.zeros(0)
        return np.asarray(disc.excitation.T @ disc.segments.max_force).ravel()

    def step_velocity(self, t: float) -> np.ndarray:
        """v̂* (k,) over the step [t, t + h]: the mean velocity, or ṗ*(t + h/2) when the reference's
        velocity is known (module doc)."""
        h = self.sim.settings.h
        if self.reference_velocity is None:
            return (self.reference(t + h) - self.reference(t)) / h
        return np.asarray(self.reference_velocity(t + 0.5 * h), dtype=float)

    def target_velocity(self, t: float, x: np.ndarray) -> np.ndarray:
        """v* = v̂* + (p*(t) − p)/τ (without the feedback term when τ is None)."""
        v = self.step_velocity(t)
        tau = self.settings.feedback_time
        if tau is not None:
            v = v + (self.reference(t) - self.targets.measure(x)) / tau
        return v

    def step(self, step_index: int | None = None) -> ControlStep:
        """One controlled step (raises SimulationError with the last good state kept on failure)."""
        sim = self.sim
        s0 = sim.state
        a_prev = s0.a if len(s0.a) == sim.m else np.zeros(sim.m)
        out = {}
        timer = PhaseTimer()
        self.reference.clear()  # (a reference that changes between steps, e.g. a target being dragged)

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

    def response(self, ls=None):
        """The linear response of the step from the current state: (x₀, H, H_m, J_m u₀, v̄).

        x(a) = x₀ + H a is the step's solution (u⁺, −λ) for activations a, H_m = J_m H_u the target
        rows' response and v̄ = v* − J_m u₀ (module doc). H is None when H_m comes from adjoint solves
        (:attr:`adjoint`); :meth:`~hydrostat.fe.step.LinearisedStep.activation_response` of ``ls`` gives
        it. ``ls`` is the factorised step (default: the controller's own linearisation, fibre stiffness
        at the state's activations), so a study can ask for the problem the controller solves at this
        state without taking the step.
        """
        sim = self.sim
        if ls is None:  # (asked outside a step: the reference is read afresh, as a step would)
            self.reference.clear()
            s0 = sim.state
            ls = sim.linearise(stiffness_activation=s0.a if len(s0.a) == sim.m else np.zeros(sim.m))
        n = sim.disc.n
        if self.adjoint:
            x0, H_m = ls.target_response(self._J_free)
            H = None
        else:
            x0, H = step_response(ls, sensitive=self.problem.needs_step_data)
            H_m = self.J @ H[:n]
        v0 = self.J @ x0[:n]
        return x0, H, H_m, v0, self.target_velocity(sim.state.t, sim.state.x) - v0

    def _choose(self, ls, a_prev: np.ndarray, step_index: int | None):
        """The step's activations from the factorised step ``ls``: (QPResult, step solution (u⁺, −λ),
        predicted J_m u⁺, seconds spent on the response)."""
        sim = self.sim
        s0 = sim.state
        t1 = time.perf_counter()
        x0, H, H_m, v0, v_bar = self.response(ls)
        extra = {"step_data": self.problem.prepare(ls, a_prev)} if self.problem.needs_step_data else {}
        t_response = time.perf_counter() - t1
        qp = self.solver.solve(H_m, v_bar, a_prev, step_index, v0=v0, p0=self.targets.measure(s0.x),
                               p_star=self.reference(s0.t + sim.settings.h), t=s0.t, **extra)
        if H is None:  # (the step taken: its one back-solve belongs to the response's cost)
            t2 = time.perf_counter()
            x = ls.step_solution(qp.a)
            t_response += time.perf_counter() - t2
        else:
            x = x0 + H @ qp.a
        return qp, x, v0 + H_m @ qp.a, t_response


class StepMemo:
    """A reference p*(t) that evaluates each t once until :meth:`clear`: one step asks for p*(t_k) and
    p*(t_{k+1}) several times (target velocity, feedback, the QP's position terms, the record), ~30 µs a
    spline evaluation on the tongue tasks. The controller clears it at every step, so a reference that
    changes between steps (a target dragged by a user) is read afresh. A reference whose
    ``time_independent`` attribute is true (:class:`~hydrostat.control.live.MovableTargets`) is read once
    per step for every t. Values are read-only arrays."""

    def __init__(self, fn: Callable[[float], np.ndarray]):
        self.fn = fn
        # a reference without a schedule (a target moved by a user's thread) is read once per step, so that
        # the step's two ends, its feedback and its QP see one snapshot, not a move made between two reads
        self._independent = bool(getattr(fn, "time_independent", False))
        self._values: dict[float | None, np.ndarray] = {}

    def __call__(self, t: float) -> np.ndarray:
        key = None if self._independent else float(t)
        value = self._values.get(key)
        if value is None:
            value = np.array(self.fn(t), dtype=float)
            value.flags.writeable = False
            self._values[key] = value
        return value

    @property
    def time_independent(self) -> bool:
        """The reference has no schedule (a target moved from outside): one snapshot serves every t."""
        return self._independent

    def clear(self) -> None:
        self._values.clear()


def task_point_weights(task) -> dict[int, float] | None:
    """A task's weight per target point id (``task.point_weights()``, e.g. a marker task's per-marker
    weights), or None: all points weigh 1. The default terms of every controller apply them."""
    fn = getattr(task, "point_weights", None)
    return dict(fn()) if callable(fn) else None


def task_reference(task) -> tuple[Targets, Callable[[float], np.ndarray], Callable[[float], np.ndarray] | None]:
    """A task's target rows, p*(t) and ṗ*(t) (or None) in those rows.

    A task with its own rows (``task.targets()`` and ``task.reference(t)``,
    e.g. markers) is tracked on those; any other on its nodes in x, y and z
    (``task.nodes``, ``task.position(t)`` (n, 3)). ``task.reference_velocity(t)``,
    where a task has it, is the exact derivative of ``reference`` (a marker
    task's spline); the built-in tasks have none and get differences.
    """
    if callable(getattr(task, "targets", None)) and callable(getattr(task, "reference", None)):
        targets, reference = task.targets(), task.reference
    else:
        targets = Targets.of_nodes(task.nodes)
        reference = lambda t: np.asarray(task.position(t)).ravel()  # noqa: E731
    velocity = getattr(task, "reference_velocity", None)
    return targets, reference, velocity if callable(velocity) else None
