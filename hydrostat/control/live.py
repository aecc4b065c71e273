r"""Interactive tracking: targets moved from outside the run, steps paced by the wall clock.

A clinician drags a target point and the muscles answer: the controller's reference is a
:class:`MovableTargets`, whose positions another thread (a mouse handler, a motion tracker, a script)
sets at any time with :meth:`MovableTargets.move_point` or :meth:`MovableTargets.move`. Each controlled
step reads the latest positions once, for all its times (the controller's
:class:`~hydrostat.control.controller.StepMemo`, cleared every step, keeps one snapshot of a
``time_independent`` reference), so a move reaches the muscles at the next step, whole.

A moved target has no known velocity: both ends of the step see the same positions, the step's mean
target velocity (p*(t + h) − p*(t))/h is zero, and the controller's position feedback (p* − p)/τ
(``ControllerSettings.feedback_time``) alone pulls the points towards it, so a dragged target is
trailed by a lag of the order of τ. With ``velocity_window`` W a :class:`MovableTargets` also estimates
the target's velocity, the slope of the least-squares line through the target as it was held over the last
W seconds of its clock (:meth:`MovableTargets.velocity`), and :func:`point_controller` gives it to the
controller as ṗ*, so the tip is led by the hand's velocity rather than pulled by its distance (both
measured in ``results/live_drag/``). :func:`point_controller` stamps the moves with the simulated time:
the velocity the controller needs is the target's per simulated second, which on a machine slower than
real time is larger than the hand's per wall-clock second (the simulation sees the hand move faster).
A move made while step k runs is stamped t_k, the time that step reads the estimate at, so its hold has
no length yet and no weight in that step's estimate: the step's velocity depends only on the moves made
before it, whenever it reads it. A horizon controller holds a moved target over its stages, or, given
the velocity estimate as ``reference_velocity``, extrapolates it along that velocity
(:meth:`~hydrostat.control.horizon.HorizonController.stage_targets`).

:class:`PacedRun` steps the controller against the wall clock: step k is due at k h after the run starts.
It never skips a step (each carries the dynamics), so a step that takes longer than h makes the later
ones start late; :class:`PacedStep` records by how much, and the run's log keeps every finished step when a
step fails.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import HydrostatError
from ..validate import ParameterError, integer, positive, real, reals
from .controller import TrackingController
from .targets import Targets


class MovableTargets:
    """p*(t) (k,) in the rows of ``targets``, set from outside the run; starts at the rows' values in the
    nodal positions ``x`` (N, 3). Safe to move from any thread while a run reads it.

    ``velocity_window``: W, seconds of ``clock`` over which :meth:`velocity` estimates the target's
    velocity (None: no estimate). ``clock``: the time of a move and of a velocity read, s, needed with a
    window: the simulated time (``lambda: sim.state.t``, what :func:`point_controller` passes) gives the
    velocity the controller tracks in. The least-squares slope over W is, for a smooth move, the velocity of
    about W/2 ago: on a circle of period T it points 180° W/T off, so W should be well under T
    (results/live_drag/: a 100 ms window helps at T = 0.3 s and hurts at T = 0.1 s)."""

    #: read once per step for all times (:class:`~hydrostat.control.controller.StepMemo`)
    time_independent = True

    def __init__(self, targets: Targets, x: np.ndarray, velocity_window: float | None = None,
                 clock: Callable[[], float] | None = None):
        self.targets = targets
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != 3 or not np.isfinite(x).all():
            raise ParameterError("x", f"an array of shape {x.shape}", "finite nodal positions (n_nodes, 3), e.g. "
                                 "sim.state.x", "where the targets start")
        try:
            self._values = np.array(targets.measure(x), dtype=float)
        except IndexError:
            raise ParameterError("x", f"{len(x)} nodes", "the nodal positions of the model the targets were made "
                                 "for (sim.state.x)", "where the targets start") from None
        self._lock = threading.Lock()
        self.moves = 0
        """How many times the positions were set."""
        self.velocity_window = None if velocity_window is None else \
            real("velocity_window", velocity_window, "seconds of moves the target velocity is estimated over",
                 minimum=1e-6, maximum=60.0)
        """W of :meth:`velocity`, s, or None."""
        if self.velocity_window is not None and not callable(clock):
            raise ParameterError("clock", clock, "a function giving the time in s (e.g. lambda: sim.state.t, the "
                                 "simulated time), needed with velocity_window")
        self.clock = clock if clock is not None else time.perf_counter
        # (time, values) of the start and of each move, oldest first; the newest older than W is kept, since
        # its value holds into the window
        self._held = deque([(self.clock(), self._values)])

    def __call__(self, t: float) -> np.ndarray:
        """The latest positions (``t`` is ignored: a moved target has no schedule)."""
        with self._lock:
            return self._values.copy()

    def move(self, values) -> None:
        """Set every row: ``values`` (k,) in the rows of :attr:`targets` (finite)."""
        values = reals("target positions", values, "p* in the target rows, m", shape=self._values.shape)
        with self._lock:
            self._set(values.copy())

    def move_point(self, point: int | str, position) -> None:
        """Put target point ``point`` (its index in :attr:`Targets.target_nodes` or its name in
        :attr:`Targets.point_names`) at ``position`` (3,), m: each of its rows takes direction · position."""
        rows = self.rows_of(point)
        position = reals(f"position of target point {point!r}", position, "x, y, z in m", shape=(3,))
        with self._lock:
            values = self._values.copy()
            values[rows] = self.targets.directions[rows] @ position
            self._set(values)

    def _set(self, values: np.ndarray) -> None:  # (under the lock)
        self._values = values
        self.moves += 1
        if self.velocity_window is not None:
            now = self.clock()
            # a clock set back (a simulator resumed from an earlier state): the moves after it are undone
            while self._held and self._held[-1][0] > now:
                self._held.pop()
            self._held.append((now, values))
            while len(self._held) > 1 and self._held[1][0] <= now - self.velocity_window:
                self._held.popleft()

    def velocity(self, t: float | None = None) -> np.ndarray:
        r"""The target's velocity (k,), m per second of :attr:`clock`: the slope of the least-squares line
        through the target as held over the window [c − W, c] (c the clock now),

            v = ∫ (s − s̄)(p*(s) − p̄) ds / ∫ (s − s̄)² ds,

        p*(s) the value last set at or before s (a piecewise-constant signal, so the integrals are sums over
        the holds). Moves at a steady velocity v every Δ seconds give v (1 − 1/N²) for a window of N = W/Δ
        whole intervals ending at a move; once the target stops, the estimate falls to zero within W.
        ``t`` is ignored (the controller's ṗ*(t) signature). The window starts where the target was made
        when that is later than c − W. A window of one move interval or less (N ≤ 1) gives zero: W should
        span at least two moves (two steps, with the simulated time as the clock)."""
        if self.velocity_window is None:
            raise HydrostatError("this MovableTargets estimates no velocity: make it with velocity_window=W "
                                 "(seconds, e.g. 0.1), or point_controller(..., velocity_window=W)")
        with self._lock:
            now = self.clock()
            held = list(self._held)
        times = np.array([s for s, _ in held])
        values = np.array([v for _, v in held])
        values = values - values[-1]  # (about the latest: a held target's estimate is exactly zero)
        start = np.clip(times, now - self.velocity_window, now) - now  # (times about now: no cancellation)
        end = np.append(start[1:], 0.0)
        length = end - start
        s1, s2 = (end ** 2 - start ** 2) / 2, (end ** 3 - start ** 3) / 3
        S0, S1, S2 = length.sum(), s1.sum(), s2.sum()
        denominator = S0 * S2 - S1 ** 2
        if not denominator > 0:  # (no time held yet)
            return np.zeros(values.shape[1])
        return (S0 * (s1 @ values) - S1 * (length @ values)) / denominator

    def index_of(self, point: int | str) -> int:
        """The index in :attr:`Targets.target_nodes` of target point ``point`` (index or name, as
        :meth:`move_point` takes it)."""
        names = self.targets.point_names
        if isinstance(point, str):
            if point not in names:
                raise HydrostatError(f"no target point named {point!r}; the points are: {', '.join(names)}")
            return names.index(point)
        return integer("target point", point, "index into Targets.target_nodes", minimum=0, maximum=len(names) - 1)

    def rows_of(self, point: int | str) -> np.ndarray:
        """The rows of target point ``point`` (index or name, as :meth:`move_point` takes it)."""
        return np.flatnonzero(self.targets.nodes == self.targets.target_nodes[self.index_of(point)])


@dataclass(frozen=True)
class PacedStep:
    """One step of a :class:`PacedRun`."""

    index: int
    """The step's index in the run's :attr:`PacedRun.log`."""
    t: float
    """Simulated time at the step's end, s."""
    due_s: float
    """When the step was due, s after the start of the :meth:`PacedRun.run` call that took it (k h)."""
    late_ms: float
    """How much later than due it started (0 when on time)."""
    compute_ms: float
    """Wall time of the controlled step."""
    target: np.ndarray
    """p* the step tracked (k,)."""
    actual: np.ndarray
    """The target rows at the step's end (k,)."""
    a: np.ndarray
    """The step's activations (m,)."""


class PacedRun:
    """Steps ``controller`` in time with the wall clock: step k starts no earlier than k·h after the first.

    ``clock`` and ``sleep`` (seconds) default to :func:`time.perf_counter` and :func:`time.sleep`; a test
    gives its own. :attr:`log` holds every finished step, also after a failed one.
    """

    def __init__(self, controller: TrackingController, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep):
        self.controller, self.clock, self.sleep = controller, clock, sleep
        self.log: list[PacedStep] = []

    def run(self, steps: int, on_step: Callable[[PacedStep], bool | None] | None = None) -> list[PacedStep]:
        """Take up to ``steps`` steps; ``on_step(step)`` after each may move targets, and stops the run by
        returning False. Returns this call's steps (also appended to :attr:`log`), what
        :func:`pacing_summary` takes."""
        steps = integer("steps", steps, "steps of the paced run", minimum=1)
        h = self.controller.sim.settings.h
        start, first = self.clock(), len(self.log)
        for k in range(steps):
            due = start + k * h
            now = self.clock()
            if now < due:
                self.sleep(due - now)
                now = self.clock()
            index = len(self.log)  # (a second run continues the step count)
            result = self.controller.step(index)
            done = self.clock()
            entry = PacedStep(index, result.state.t, k * h, max(0.0, now - due) * 1e3, (done - now) * 1e3,
                              result.target, result.actual, result.a)
            self.log.append(entry)
            if on_step is not None and on_step(entry) is False:
                break
        return self.log[first:]


def pacing_summary(log: list[PacedStep], h: float) -> dict:
    """What one :meth:`PacedRun.run` call met (the steps it returned, ``log``): median, 95th percentile and
    slowest compute time of its steps after the first (ms; a run's first step may carry one-off work, a
    solver's analysis or the start of a thread), the share of those slower than ``h``, the largest start
    lateness, and the wall time over the simulated time."""
    h = positive("h", h, "time step, s")
    if len(log) < 2:
        raise ParameterError("log", f"{len(log)} step(s)", "at least 2 steps (the first is left out)")
    due = np.array([s.due_s for s in log])
    if due[0] != 0.0 or (np.diff(due) <= 0).any():
        raise ParameterError("log", "steps of several runs", "the steps of one PacedRun.run call (due from 0 on)")
    compute = np.array([s.compute_ms for s in log[1:]])
    wall = log[-1].due_s + (log[-1].late_ms + log[-1].compute_ms) * 1e-3
    return {"steps": len(log), "compute_ms_median": float(np.median(compute)),
            "compute_ms_p95": float(np.percentile(compute, 95)), "compute_ms_max": float(compute.max()),
            "late_step_share": float(np.mean(compute > h * 1e3)),
            "max_late_ms": float(max(s.late_ms for s in log)),
            "wall_over_simulated": wall / (len(log) * h)}


def point_controller(sim, node: int, settings=None, velocity_window: float | None = None,
                     clock: Callable[[], float] | None = None) -> tuple[TrackingController, MovableTargets]:
    """A controller of ``sim`` tracking one node in x, y and z towards a :class:`MovableTargets` that starts
    at the node's position (what a user drags), and that reference. ``settings``: the controller's
    (:class:`~hydrostat.control.controller.ControllerSettings`; a tongue's one-point weights are
    ``problems.tasks.one_point_controller_defaults``). With ``velocity_window`` (s) the controller takes the
    reference's :meth:`MovableTargets.velocity` as the target velocity ṗ*, on ``clock`` (default: the simulated
    time, ``sim.state.t``; module docstring)."""
    from .controller import ControllerSettings

    node = integer("node", node, "the tracked node's index", minimum=0, maximum=len(sim.state.x) - 1)
    targets = Targets.of_nodes([node])
    if clock is None:
        clock = lambda: sim.state.t  # noqa: E731  (the time the moves reach the simulation at)
    reference = MovableTargets(targets, sim.state.x, velocity_window=velocity_window, clock=clock)
    controller = TrackingController(sim, targets, reference, settings=settings or ControllerSettings(),
                                    reference_velocity=reference.velocity if velocity_window is not None else None)
    return controller, reference
