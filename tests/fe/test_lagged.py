"""hydrostat.fe.lagged: the step solved with the previous step's matrix, factorised on a worker thread."""
import numpy as np
import pytest

from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.linsolve import available
from hydrostat.fe.step import LinearisedStep, Simulator, StepSettings
from problems.beam import beam

MODEL = beam(divisions=(4, 2, 2))
DISC = Discretisation(MODEL)


def _plan(m: int, steps: int, h: float = 0.01) -> list[np.ndarray]:
    """A smooth activation ramp of every exciter (different rates), sampled at the steps' midpoints."""
    rates = np.linspace(0.5, 1.5, m)
    return [np.clip(0.4 * rates * np.sin(np.pi * (k + 0.5) * h / 0.2) ** 2, 0.0, 1.0) for k in range(steps)]


def _synchronous_lagged(settings=StepSettings()) -> Simulator:
    """A simulator that takes the lagged step by hand, on one thread: step k factorises step k − 1's matrix
    itself (an independent construction of what the worker thread prepares)."""
    sim = Simulator(MODEL, settings, discretisation=DISC)
    previous = []

    def linearise(stiffness_activation=None, f_ext=None):
        aK = sim.state.a if stiffness_activation is None else stiffness_activation
        if len(aK) != sim.m:
            aK = np.zeros(sim.m)
        ls = LinearisedStep(sim.disc, sim.state, aK, sim.settings.h, sim.solver, f_ext, sim.settings.fibre_stiffness,
                            matrix=previous[0] if previous else None)
        ls.predicted_shift = sim.predicted_shift()  # as Simulator.linearise does
        previous[:] = [ls.own_matrix]
        return ls

    sim.linearise = linearise
    return sim


def _assert_is_the_current_step(state, before, a):
    """``state`` is the current-matrix step with activations ``a`` from the hand-set state ``before``, to
    rounding (no constraint predictor: a hand-set state has no history for it)."""
    current = Simulator(MODEL, StepSettings(constraint_predictor="none"), discretisation=DISC)
    current.state = before
    expected = current.step(a)
    np.testing.assert_allclose(state.x, expected.x, rtol=0, atol=1e-14 * np.abs(expected.x).max())


def test_lagged_run_equals_the_lagged_step_taken_on_one_thread():
    """The pipelined run (worker thread, two alternating solvers) is the W-method step to rounding: the same
    states as a run that factorises the previous step's matrix itself before each step."""
    plan = _plan(Simulator(MODEL, discretisation=DISC).m, 12)
    lagged = Simulator(MODEL, StepSettings(step_matrix="lagged"), discretisation=DISC)
    reference = _synchronous_lagged()
    scale = 0.0
    for a in plan:
        s1, s2 = lagged.step(a), reference.step(a)
        scale = max(scale, np.abs(s2.u).max())
        np.testing.assert_allclose(s1.x, s2.x, rtol=0, atol=1e-13 * np.abs(s2.x).max())
        np.testing.assert_allclose(s1.u, s2.u, rtol=0, atol=1e-10 * scale)
    assert lagged._lagged.lagged_steps == len(plan) - 1  # all but the first used the previous factorisation
    assert lagged.last_step.lagged and lagged.last_step.step_matrix.t == pytest.approx(lagged.last_step.state.t - 0.01)


def test_the_lag_changes_the_step():
    """The lagged matrix is another matrix: the states differ from the current-matrix run (so the test above
    is not comparing a method with itself), by far less than the step moves."""
    sim = Simulator(MODEL, discretisation=DISC)
    plan = _plan(sim.m, 12)
    lagged = Simulator(MODEL, StepSettings(step_matrix="lagged"), discretisation=DISC)
    for a in plan:
        sim.step(a), lagged.step(a)
    moved = np.abs(sim.state.x - MODEL.mesh.nodes).max()
    diff = np.abs(sim.state.x - lagged.state.x).max()
    assert 1e-12 * moved < diff < 1e-2 * moved


def test_first_step_and_a_state_set_by_hand_use_their_own_matrix():
    """Without a previous step for this state (the first step; a state assigned by hand) the lagged
    simulator steps with the state's own matrix: the current-matrix step exactly. (Without the constraint
    predictor: a hand-set state has no history for it, so the two runs would differ at the constraint
    iterations' tolerance.)"""
    current = Simulator(MODEL, StepSettings(constraint_predictor="none"), discretisation=DISC)
    lagged = Simulator(MODEL, StepSettings(step_matrix="lagged", constraint_predictor="none"), discretisation=DISC)
    plan = _plan(current.m, 6)
    s1, s2 = current.step(plan[0]), lagged.step(plan[0])
    np.testing.assert_array_equal(s1.x, s2.x)
    assert not lagged.last_step.lagged
    for a in plan[1:4]:
        current.step(a), lagged.step(a)
    assert lagged.last_step.lagged
    lagged.state = current.state.copy()  # a state the lagged run did not commit
    s1, s2 = current.step(plan[4]), lagged.step(plan[4])
    assert not lagged.last_step.lagged
    np.testing.assert_allclose(s2.x, s1.x, rtol=0, atol=1e-14 * np.abs(s1.x).max())
    lagged.step(plan[5])  # and the step after it lags again, on the hand-set state's matrix
    assert lagged.last_step.lagged and lagged.last_step.step_matrix.t == pytest.approx(s2.t - 0.01)


def test_a_linearisation_that_is_not_stepped_does_not_leak_into_the_next_step():
    """A look at the step (linearise without stepping, as a study does) leaves the next step correct:
    the factorisation made for a step that was never taken is not used. (Without the constraint predictor,
    as above: the hand-set state of the comparison has no history.)"""
    plan = _plan(Simulator(MODEL, discretisation=DISC).m, 5)
    settings = StepSettings(step_matrix="lagged", constraint_predictor="none")
    probe = Simulator(MODEL, settings, discretisation=DISC)
    plain = Simulator(MODEL, settings, discretisation=DISC)
    for a in plan[:3]:
        probe.step(a), plain.step(a)
    before = probe.state.copy()
    probe.linearise(np.zeros(probe.m))  # consumes the lagged factorisation; submits its own
    s_probe = probe.step(plan[3])
    assert not probe.last_step.lagged  # the step falls back to its own matrix: the current-matrix step
    _assert_is_the_current_step(s_probe, before, plan[3])
    plain.step(plan[3])
    assert plain.last_step.lagged


def test_a_failed_background_factorisation_falls_back_to_the_steps_own_matrix():
    """When the worker cannot factorise a step's matrix, the step that would have used it takes its own
    matrix (the current-matrix step from that state, to rounding), and the run lags again after it."""
    import threading

    from hydrostat.fe.step import StepMatrix

    settings = StepSettings(step_matrix="lagged", constraint_predictor="none")
    sim = Simulator(MODEL, settings, discretisation=DISC)
    plan = _plan(sim.m, 6)
    for a in plan[:3]:
        sim.step(a)
    factorize = StepMatrix.factorize
    failed = []

    def failing(self, disc, solver):
        if threading.current_thread().name.startswith("hydrostat-factor") and not failed:
            failed.append(self.t)
            raise np.linalg.LinAlgError("injected")
        return factorize(self, disc, solver)

    StepMatrix.factorize = failing
    try:
        sim.step(plan[3])  # its own matrix goes to the worker, which fails
        before = sim.state.copy()
        s = sim.step(plan[4])
    finally:
        StepMatrix.factorize = factorize
    assert failed and not sim.last_step.lagged
    _assert_is_the_current_step(s, before, plan[4])
    sim.step(plan[5])
    assert sim.last_step.lagged


def test_lagged_step_meets_the_volume_tolerance():
    """The constraint iterations drive the volumes to rest with the previous step's G as they do with the
    current one (the same fixed point)."""
    sim = Simulator(MODEL, StepSettings(step_matrix="lagged", volume_tolerance=1e-10), discretisation=DISC)
    for a in _plan(sim.m, 8):
        s = sim.step(a)
    V = MODEL.mesh.element_volumes(s.x)
    assert np.abs(V / DISC.V0 - 1).max() < 1e-10


@pytest.mark.skipif("pardiso" not in available(), reason="pypardiso is not installed")
def test_lagged_solvers_keep_to_one_mkl_thread(monkeypatch):
    """A lagged run's two solvers each factorise and solve on one MKL thread, whatever the matrix's size
    (the step and the worker take a core each), while a current-matrix run's solver goes by size; both
    lagged solvers are used, and PARDISO_THREADS still overrides."""
    monkeypatch.delenv("PARDISO_THREADS", raising=False)
    plan = _plan(Simulator(MODEL, discretisation=DISC).m, 4)
    lagged = Simulator(MODEL, StepSettings(step_matrix="lagged"), discretisation=DISC)
    current = Simulator(MODEL, discretisation=DISC)
    for sim in (lagged, current):
        sim.solver.inner.SERIAL_BELOW_NNZ = 0  # as if the model were large
        sim.step(plan[0])  # (a lagged run makes its second solver here; it first factorises at the next step)
        if sim._lagged is not None:
            sim._lagged._solvers[1].inner.SERIAL_BELOW_NNZ = 0
        for a in plan[1:]:
            sim.step(a)
    lagged.wait_for_factorisation()
    solvers = lagged._lagged._solvers
    assert {solver.inner.threads for solver in solvers} == {1}
    assert {solver.inner.requested_threads for solver in solvers} == {1}
    assert current.solver.inner.threads == current.solver.inner.ps.libmkl.MKL_Get_Max_Threads()
    assert current.solver.inner.requested_threads is None
    monkeypatch.setenv("PARDISO_THREADS", "2")
    assert solvers[0].inner._threads_for(solvers[0].inner.upper) == 2


def test_step_matrix_is_validated():
    from hydrostat.validate import ParameterError

    with pytest.raises(ParameterError, match="step_matrix"):
        StepSettings(step_matrix="previous")


def _replay(settings: StepSettings, T: float, h: float) -> np.ndarray:
    sim = Simulator(MODEL, settings, discretisation=DISC)
    steps = int(round(T / h))
    m = sim.m
    rates = np.linspace(0.5, 1.5, m)
    for k in range(steps):
        t = (k + 0.5) * h
        sim.step(np.clip(0.4 * rates * np.sin(np.pi * t / 0.2) ** 2, 0.0, 1.0))
    return sim.state.x


def test_lag_error_is_of_higher_order_than_the_steps_own():
    """Under refinement of h (same smooth activation history, same end time) the lagged step's difference
    from the current-matrix step falls as h² (one chord iteration from the previous solution: a product of
    two one-step changes), the step's own error (against h = 0.25 ms) as h: the lag is below the
    discretisation error and falls faster. Rates from log-log slopes over h = 8, 4, 2 ms (measured: 1.8
    and 1.0; without the predictor correction the lag fell as h^0.8, the step's own order)."""
    T = 0.08
    hs = np.array([0.008, 0.004, 0.002])
    ref = _replay(StepSettings(h=0.00025), T, 0.00025)
    lag_diff, own_err = [], []
    for h in hs:
        cur = _replay(StepSettings(h=h), T, h)
        lag = _replay(StepSettings(h=h, step_matrix="lagged"), T, h)
        lag_diff.append(np.abs(lag - cur).max())
        own_err.append(np.abs(cur - ref).max())
    lag_rate = np.polyfit(np.log(hs), np.log(lag_diff), 1)[0]
    own_rate = np.polyfit(np.log(hs), np.log(own_err), 1)[0]
    assert 0.8 < own_rate < 1.3, own_err
    assert lag_rate > 1.6, lag_diff
    assert all(d < 0.1 * e for d, e in zip(lag_diff, own_err)), (lag_diff, own_err)


def test_lagged_step_agrees_across_solvers():
    """The lagged step is a property of the method, not of the solver: the fused SPD path (PARDISO or
    SuperLU Cholesky on P, refined) and LU on the assembled KKT matrix (the correction then from two
    products with the assembled matrices) take the same steps to the solvers' tolerance."""
    runs = {}
    for solver in ("auto", "superlu-kkt"):
        sim = Simulator(MODEL, StepSettings(step_matrix="lagged", linear_solver=solver), discretisation=DISC)
        for a in _plan(sim.m, 8):
            sim.step(a)
        assert sim.last_step.lagged
        runs[solver] = sim.state
    moved = np.abs(runs["auto"].x - MODEL.mesh.nodes).max()
    np.testing.assert_allclose(runs["superlu-kkt"].x, runs["auto"].x, rtol=0, atol=1e-9 * moved)


def test_a_lagged_tracked_run_replays_open_loop_to_rounding():
    """The controller's lagged run and an open-loop replay of its activations on a lagged simulator take
    the same chain of matrices (the replay's first step, from a state set by hand, uses its own, as the
    run's first did), so the replay reproduces the run; the record names the step matrix it ran with."""
    from hydrostat.control.controller import ControllerSettings
    from hydrostat.output.run import replay, track
    from problems.tasks import get_task

    model = beam(longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0, divisions=(6, 2, 2))
    task = get_task("upward-bending", model)
    lagged = StepSettings(step_matrix="lagged")
    rec = track(Simulator(model, lagged), task, settings=ControllerSettings(w_a=1e-5), progress=False,
                frames=False, steps=20)
    assert rec.settings["step"]["step_matrix"] == "lagged"
    states = replay(Simulator(model, lagged), rec)
    scale = max(np.abs(x - model.mesh.nodes).max() for x in rec.positions)
    worst = max(np.abs(s.x - x).max() for s, x in zip(states, rec.positions))
    assert worst < 1e-10 * scale
    current = replay(Simulator(model), rec)  # the other map: not the run
    assert max(np.abs(s.x - x).max() for s, x in zip(current, rec.positions)) > 1e3 * worst


def test_a_forked_child_steps_with_its_own_worker():
    """A lagged simulator used in a forked child (a process pool) gets a worker thread there: the
    inherited executor has none, and a job submitted to it would never run. The fork comes while the
    worker is still factorising (made slow here): the parent lets it finish first, else the child would
    wait for it forever (this failed once in CI, under load, before the fork hook)."""
    import multiprocessing as mp

    import threading
    import time

    from hydrostat.fe.step import StepMatrix

    sim = Simulator(MODEL, StepSettings(step_matrix="lagged"), discretisation=DISC)
    plan = _plan(sim.m, 6)
    factorize = StepMatrix.factorize

    def slow_on_the_worker(self, disc, solver):  # the fork falls inside the worker's factorisation
        if threading.current_thread().name.startswith("hydrostat-factor"):
            time.sleep(0.5)
        return factorize(self, disc, solver)

    StepMatrix.factorize = slow_on_the_worker
    try:
        for a in plan[:3]:
            sim.step(a)
    finally:
        StepMatrix.factorize = factorize

    def child(q):
        for a in plan[3:]:
            sim.step(a)
        q.put(sim.state.x)

    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=child, args=(q,))
    p.start()
    try:
        x_child = q.get(timeout=60)
    finally:  # (a child that hangs must not hang the test session at exit)
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
    for a in plan[3:]:
        sim.step(a)
    np.testing.assert_allclose(x_child, sim.state.x, rtol=0, atol=1e-13 * np.abs(sim.state.x).max())
