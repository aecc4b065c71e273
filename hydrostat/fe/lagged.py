r"""The lagged step matrix: step k solves with the factorisation of step k − 1's matrix.

With ``StepSettings.step_matrix = 'lagged'`` step k solves

    K_{k−1} x = b_k + (K_{k−1} − K_k) x_p,     x = (u⁺, −λ),   x_p = (u_k, −λ_k),

where K_j = [[M̂(q_j), G(q_j)ᵀ], [G(q_j), 0]] is the step matrix of state j, b_k the current step's
right-hand side and x_p the previous step's solution (the state's velocity and constraint impulse):
one chord iteration from x_p on the current step's system K_k x = b_k, with the previous step's
matrix. Its solution differs from the current step's by K_{k−1}⁻¹ (K_{k−1} − K_k)(x − x_p), a product
of two one-step changes: O(h²) relative per step against the O(h) of a step taken with the old matrix
alone (K_{k−1} x = b_k, in which the pressure acts along the old volume gradients G(q_{k−1})ᵀ λ: that
is as large as the step's own truncation error, first order). Under refinement of h on the beam the
difference from the current step falls as h^1.8 and is 20–85× below the step's own error at
h = 8…1 ms (``tests/fe/test_lagged.py``); on the tongue tasks ``studies/lagged_step.py`` measures it.
The product (K_{k−1} − K_k) x_p costs one sparse product with the difference of the two matrices,
which share their pattern. The constraint iterations still drive every volume to rest.

Why: step k's own matrix is known as soon as its kernels have run, and is not needed until step k + 1,
so its factorisation (P = H + Gᵀ D⁻¹ G and the numeric Cholesky) runs on a worker thread while step k
solves, chooses its activations and finishes with the previous one, and while step k + 1 assembles
its own matrix and right-hand side: that step waits for the factorisation only then, before its lag
correction and its first solve. PARDISO and scipy's sparse products release the GIL, and on the two-core
machine the factorisation leaves the critical path. Measured on the 740-hex tongue, the three tasks
interleaved in one process: 21.5–23.1 against 13.8–17.1 ms per controlled step (results/lagged_step/);
waiting at the start of the next step's assembly instead, 0.5–2.7 ms more per step where the worker
was the longer thread (protrusion, upward bending). Assembling P on the calling thread instead cost 2 ms
more; submitting the factorisation before the step's right-hand side and lag correction (1 ms earlier)
moved the wait into contention, gaining nothing.
Both solvers keep to one MKL thread: the run's two threads, the step's and the worker's, take a core each.
Where PARDISO would factorise on both cores (the refined tongue, 5920 hexes) the worker's factorisation
and the step's solves otherwise contend for the two cores and the memory bus: interleaved in one process,
protrusion / left lateral bending, mean ms per controlled step, PARDISO on both cores against one thread
per solver 274 / 291 against 229 / 261 (the current matrix, on both cores: 275 / 304). The step then
waits 63–68 ms for the worker (a one-thread factorisation of 220 ms against ~165 ms of the step's own
work), so on large models the lagged step gains 0.83–0.86 of the current step's time, not the factorisation.
Tried and dropped: one factorisation serving r steps (step j's matrix for steps j + r … j + 2r − 1, the
worker given r steps for it). On the refined tongue's protrusion r = 2 took 220 against 252 ms per step
with r = 1 (one thread each, same run), but the chord iterations contract more slowly with the older G
(1/37 per iteration against 1/60) and the lag grows faster than the age: 5–9e-5 m at r = 2, 1.8e-3 m
at r = 3, and at r = 4 an element inverted at step 36.

Two solvers alternate: the one the current step solves with, and the one the worker fills. A
factorisation is only used for the state that the step which made it committed (by identity); any
other state (the first step, a state set by hand, a step that was not taken) is stepped with its own
matrix, factorised at once, and that factorisation serves the next step.
"""
from __future__ import annotations

import os
import weakref
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from .linsolve import make_solver
from .step import LinearisedStep, StepMatrix, factorisation_finished


#: every lagged run of this process, so that a fork waits for their workers first (:func:`_settle_before_fork`)
_RUNS: "weakref.WeakSet[LaggedFactorisation]" = weakref.WeakSet()


def _settle_before_fork() -> None:
    """Before this process forks (a process pool of a study), let every worker finish its factorisation: a
    child inherits the memory but not the thread, so a factorisation in flight would stay half-written in
    its solver and its Future would never complete there (the child's next step would wait forever)."""
    for run in list(_RUNS):
        run.wait()


os.register_at_fork(before=_settle_before_fork)


class LaggedFactorisation:
    """The two solvers and the worker thread of one :class:`~hydrostat.fe.step.Simulator`'s lagged run."""

    def __init__(self, sim):
        self._solvers = [sim.solver, make_solver(sim.settings.linear_solver, n=sim.disc.n, threads=1)]
        self._executor: ThreadPoolExecutor | None = None
        self._pid = os.getpid()
        _RUNS.add(self)
        # (the step that made it, the solver it is (being) factorised into, its matrix, the worker's Future
        # or None when it was factorised on the calling thread)
        self._next: tuple[LinearisedStep, object, StepMatrix, Future | None] | None = None
        self.lagged_steps = 0
        """Steps that solved with the previous step's factorisation (the others used their own)."""

    def _worker(self) -> ThreadPoolExecutor:
        # a forked child (a process pool of a study) inherits the executor but not its thread: a new one
        if self._executor is None or self._pid != os.getpid():
            self._executor, self._pid = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hydrostat-factor"), \
                os.getpid()
            weakref.finalize(self, self._executor.shutdown, wait=False)
        return self._executor

    def _ready(self, sim) -> tuple[object, StepMatrix, Future | None] | None:
        """(solver, matrix, the worker's Future or None) of the factorisation made for the simulator's
        current state, not waited for (the step waits once it has assembled its own matrix); or None,
        with no solver busy after it."""
        pending, self._next = self._next, None
        if pending is None:
            return None
        owner, solver, matrix, future = pending
        committed = sim._committed
        if committed is None or committed[0] is not owner or committed[1] is not sim.state:
            if future is not None:
                factorisation_finished(future)
            return None
        return solver, matrix, future

    def linearise(self, sim, stiffness_activation, f_ext) -> LinearisedStep:
        """The step from the simulator's state with the previous step's factorised matrix (when there is
        one for this state), its own matrix submitted to the worker for the next step.

        The step's ``timings.factor`` is the time spent waiting for the worker (none in a run whose
        steps take longer than a factorisation)."""
        ready = self._ready(sim)
        args = (sim.disc, sim.state, stiffness_activation, sim.settings.h)
        kw = dict(f_ext=f_ext, fibre_stiffness=sim.settings.fibre_stiffness)
        if ready is None:
            solver = self._solvers[0]
            ls = LinearisedStep(*args, solver, **kw)
            self._next = (ls, solver, ls.own_matrix, None)
            return ls
        solver, matrix, future = ready
        try:
            ls = LinearisedStep(*args, solver, **kw, matrix=matrix, factorised=True, pending=future)
        except BaseException:
            if future is not None:  # (a failure before the step waited: no solver may stay busy)
                factorisation_finished(future)
            raise
        if not ls.lagged:  # the worker's factorisation failed: the step factorised its own into ``solver``
            self._next = (ls, solver, ls.own_matrix, None)
            return ls
        other = self._solvers[1] if solver is self._solvers[0] else self._solvers[0]
        self._next = (ls, other, ls.own_matrix, self._worker().submit(ls.own_matrix.factorize, sim.disc, other))
        self.lagged_steps += 1
        return ls

    def next_matrix_step(self, sim) -> LinearisedStep | None:
        """The step whose own matrix the simulator's next step will solve with: the last step, when it
        committed the current state (also when a later linearisation was begun and never committed, e.g. a
        step stopped by Ctrl-C), unless the worker's factorisation of that matrix failed (the next step
        then takes its own); else None."""
        committed, pending = sim._committed, self._next
        if committed is None or committed[1] is not sim.state:
            return None
        if pending is not None and pending[0] is committed[0] and pending[3] is not None and pending[3].done() \
                and pending[3].exception() is not None:
            return None
        return committed[0]

    def prime(self, sim, matrix_state, stiffness_activation) -> None:
        """Make the simulator's next step solve with the matrix of ``matrix_state`` (a resumed run: the state
        its last step started from, at that step's stiffness activation), factorised here: the step the
        uninterrupted run would take. A matrix that cannot be factorised leaves the next step its own, as
        the uninterrupted run's worker failure would. (:meth:`Simulator.resume`.)"""
        self.wait()
        self._next = None
        solver = self._solvers[0]
        try:
            ls = LinearisedStep(sim.disc, matrix_state, stiffness_activation, sim.settings.h, solver,
                                fibre_stiffness=sim.settings.fibre_stiffness)
        except (np.linalg.LinAlgError, FloatingPointError, ArithmeticError, ValueError):
            return
        self._next = (ls, solver, ls.own_matrix, None)
        sim._committed = (ls, sim.state)

    def wait(self) -> None:
        """Wait for the worker's factorisation, if one is running (the solvers are then all idle)."""
        if self._next is not None and self._next[3] is not None:
            factorisation_finished(self._next[3])
