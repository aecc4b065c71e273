"""hydrostat.fe.step: factorising a step's matrix into another solver; the constraint predictor."""
import numpy as np
import pytest

from hydrostat.errors import HydrostatError
from hydrostat.fe.linsolve import SuperLU, make_solver
from hydrostat.fe.step import Simulator
from problems.beam import beam


def _stepped_beam(solver="auto"):
    from hydrostat.fe.step import StepSettings

    sim = Simulator(beam(divisions=(4, 2, 2)), StepSettings(linear_solver=solver))
    sim.step(np.full(sim.m, 0.3))
    return sim, sim.linearise()


@pytest.mark.parametrize("solver", ["auto", "superlu-kkt"])
def test_refactorize_into_another_solver_leaves_the_steps_own_factorisation(solver):
    """A copy of a step's factorisation, made with refactorize(solver), answers the step's system as the
    step's own solver does, and keeps answering it after the simulator's solver has moved on to the next step."""
    sim, ls = _stepped_beam(solver)
    B = np.column_stack([ls.rhs0, ls.rhs_activation])
    X = ls.solve(B)
    kept = make_solver(sim.settings.linear_solver, n=sim.disc.n)
    ls.refactorize(kept)
    np.testing.assert_allclose(kept.solve(B), X, rtol=0, atol=1e-12 * np.abs(X).max())
    sim.step(np.full(sim.m, 0.6))  # the simulator's solver now holds the next step's factorisation
    later = sim.linearise()
    assert np.abs(later.solve(B) - X).max() > 1e-6 * np.abs(X).max()  # the shared solver moved on ...
    np.testing.assert_allclose(kept.solve(B), X, rtol=0, atol=1e-12 * np.abs(X).max())  # ... the copy did not


def test_refactorize_into_a_solver_that_cannot_take_the_split_parts_says_so():
    _, ls = _stepped_beam("auto")
    with pytest.raises(HydrostatError, match="cannot take the step's SPD parts"):
        ls.refactorize(SuperLU())


# -- the constraint predictor (StepSettings.constraint_predictor) ---------------------------------------
def _ramp(m: int, steps: int, h: float = 0.01) -> list[np.ndarray]:
    rates = np.linspace(0.5, 1.5, m)
    return [np.clip(0.4 * rates * np.sin(np.pi * (k + 0.5) * h / 0.2) ** 2, 0.0, 1.0) for k in range(steps)]


def _counting(sim: Simulator) -> list[int]:
    """Counts the simulator's solves (calls, each any number of columns)."""
    calls, solve = [0], sim.solver.solve

    def counted(B, refine=True):
        calls[0] += 1
        return solve(B, refine)

    sim.solver.solve = counted
    return calls


def test_constraint_predictor_saves_solves_and_ends_at_the_same_tolerances():
    """Starting the constraint iterations from the extrapolated shift takes fewer solves over a movement, and
    lands on the same step to the iterations' tolerance: both runs meet volume_tolerance and the solver's
    backward error, so their positions may differ by at most ~volume_tolerance × element size per step."""
    from hydrostat.fe.step import StepSettings

    model = beam(divisions=(4, 2, 2))
    runs = {p: Simulator(model, StepSettings(constraint_predictor=p)) for p in ("none", "extrapolated")}
    calls = {p: _counting(sim) for p, sim in runs.items()}
    plan = _ramp(runs["none"].m, 15)
    for a in plan:
        for sim in runs.values():
            s = sim.step(a)
            assert np.abs(model.mesh.element_volumes(s.x) / sim.disc.V0 - 1).max() <= sim.settings.volume_tolerance
    assert calls["extrapolated"][0] < calls["none"][0]
    disc = runs["none"].disc
    size = float(np.cbrt(disc.V0.mean()))
    bound = len(plan) * runs["none"].settings.volume_tolerance * size
    diff = np.abs(runs["none"].state.x - runs["extrapolated"].state.x).max()
    assert 0 < diff <= bound


def test_constraint_predictor_records_the_shift_its_iterations_ended_at():
    """The shift kept for the next step is what the constraint rows of the step taken hold beyond the
    linearised volume error: s = G u⁺ − (V₀ − V(q))/h, recomputed from the committed state, to the solver's
    backward error; the prediction extrapolates the last two (an identity)."""
    sim = Simulator(beam(divisions=(4, 2, 2)))
    disc, h = sim.disc, sim.settings.h
    plan = _ramp(sim.m, 6)
    assert sim.predicted_shift() is None  # the first step has no history
    shifts = []
    for a in plan:
        s = sim.step(a)
        ls = sim.last_step
        u = disc.reduce(s.u.ravel())
        x = np.concatenate([u, -s.constraint_impulse])
        b = np.concatenate([ls.rhs0[: disc.n], (disc.V0 - ls.tissue.V) / h])
        scale = np.abs(b).max() + ls.solver.norm_A * np.abs(x).max()
        independent = ls.constraint_matrix @ u - (disc.V0 - ls.tissue.V) / h
        recorded = sim._shifts[-1][2]
        np.testing.assert_allclose(recorded, independent, rtol=0, atol=2 * ls.solver.tolerance * scale)
        shifts.append(recorded)
    np.testing.assert_allclose(sim.predicted_shift(), 2 * shifts[-1] - shifts[-2], rtol=1e-15, atol=0)


def test_constraint_predictor_has_no_history_for_a_state_set_by_hand_or_after_a_failure():
    from hydrostat.errors import SimulationError
    from hydrostat.fe.step import StepSettings

    model = beam(divisions=(4, 2, 2))
    sim = Simulator(model)
    for a in _ramp(sim.m, 3):
        sim.step(a)
    assert sim.predicted_shift() is not None
    sim.state = sim.state.copy()  # the same numbers, not the state the steps committed
    assert sim.predicted_shift() is None
    sim.step(np.full(sim.m, 0.1))
    assert sim.predicted_shift() is not None  # one step of history: its shift
    np.testing.assert_array_equal(sim.predicted_shift(), sim._shifts[-1][2])
    with pytest.raises(SimulationError):
        sim.guarded(lambda: (_ for _ in ()).throw(FloatingPointError("injected")))
    assert sim.predicted_shift() is None
    off = Simulator(model, StepSettings(constraint_predictor="none"))
    for a in _ramp(off.m, 3):
        off.step(a)
    assert off.predicted_shift() is None and off.last_step.shift_solution is None


def test_constraint_predictor_is_validated():
    from hydrostat.fe.step import StepSettings
    from hydrostat.validate import ParameterError

    with pytest.raises(ParameterError, match="constraint_predictor"):
        StepSettings(constraint_predictor="linear")


# -- continuing a run (Simulator.continuation / resume) ---------------------------------------------------
@pytest.mark.parametrize("step_matrix", ["current", "lagged"])
def test_a_run_resumed_with_its_continuation_steps_as_the_uninterrupted_one(step_matrix):
    """A second simulator given a saved state and its continuation (λ, the constraint predictor's history,
    and, lagged, the matrix of the state the last step started from) takes the same steps as the simulator
    that made them, to rounding; from the state alone it differs (at the volume tolerance, or by the lag),
    so the comparison can fail."""
    from hydrostat.fe.step import State, StepSettings

    model = beam(divisions=(4, 2, 2))
    settings = StepSettings(step_matrix=step_matrix)
    sim = Simulator(model, settings)
    plan = _ramp(sim.m, 12)
    for a in plan[:6]:
        sim.step(a)
    saved = State(sim.state.t, sim.state.x.copy(), sim.state.u.copy(), sim.state.a.copy())  # as a record holds it
    continuation = {k: v.copy() for k, v in sim.continuation().items()}
    expected = {"constraint_impulse", "constraint_shifts"} | (
        {"matrix_positions", "matrix_stiffness_activation", "matrix_time"} if step_matrix == "lagged" else set())
    assert set(continuation) == expected and continuation["constraint_shifts"].shape == (2, sim.disc.n_constraints)
    exact, bare = (Simulator(model, settings, discretisation=sim.disc) for _ in range(2))
    exact.resume(saved, continuation)
    bare.resume(saved)
    for a in plan[6:]:
        s, e, b = sim.step(a), exact.step(a), bare.step(a)
        np.testing.assert_allclose(e.x, s.x, rtol=0, atol=1e-15 * np.abs(s.x).max())
        np.testing.assert_allclose(e.u, s.u, rtol=0, atol=1e-12 * np.abs(s.u).max())
    assert np.abs(b.x - s.x).max() > 1e-13 * np.abs(s.x).max()
    if step_matrix == "lagged":
        assert exact._lagged.lagged_steps == len(plan) - 6  # the first resumed step solved with the saved matrix


def test_a_lagged_run_stopped_in_the_middle_of_a_step_keeps_its_next_matrix():
    """Ctrl-C after a step's linearisation (which has begun the next factorisation) but before its commit:
    the continuation still names the matrix the stopped step was solving with, and a resumed run takes the
    uninterrupted run's steps; a state's own λ is kept when no continuation gives one."""
    from hydrostat.fe.step import State, StepSettings

    model = beam(divisions=(4, 2, 2))
    settings = StepSettings(step_matrix="lagged")
    plan = _ramp(Simulator(model).m, 10)
    uninterrupted, stopped = Simulator(model, settings), Simulator(model, settings)
    for a in plan[:5]:
        uninterrupted.step(a), stopped.step(a)

    def interrupted():
        stopped.linearise(plan[5])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        stopped.guarded(interrupted)
    st = stopped.state
    continuation = stopped.continuation()
    assert {"matrix_positions", "matrix_stiffness_activation", "matrix_time"} <= set(continuation)
    resumed = Simulator(model, settings, discretisation=stopped.disc)
    resumed.resume(State(st.t, st.x, st.u, st.a), continuation)
    for a in plan[5:]:
        e, r = uninterrupted.step(a), resumed.step(a)
        np.testing.assert_allclose(r.x, e.x, rtol=0, atol=1e-15 * np.abs(e.x).max())
    kept = Simulator(model, settings, discretisation=stopped.disc)
    kept.resume(st)
    np.testing.assert_array_equal(kept.state.constraint_impulse, st.constraint_impulse)
    assert np.abs(st.constraint_impulse).max() > 0


def test_resume_refuses_a_continuation_that_does_not_fit_the_model():
    from hydrostat.fe.step import State

    model = beam(divisions=(4, 2, 2))
    sim = Simulator(model)
    for a in _ramp(sim.m, 3):
        sim.step(a)
    state, good = sim.state, sim.continuation()
    c = sim.disc.n_constraints
    cases = [({"constraint_impulse": np.zeros(c + 1)}, rf"constraint_impulse has shape \({c + 1},\), this model needs \({c}\)"),
             ({"constraint_shifts": np.zeros((3, c))}, r"constraint_shifts has shape \(3, %d\)" % c),
             ({"constraint_impulse": np.full(c, np.nan)}, "non-finite"),
             ({"pressure": np.zeros(c)}, "unknown continuation entries"),
             ({"matrix_positions": state.x}, "saved without matrix_stiffness_activation and matrix_time"),
             # a lagged run's matrix, continued with the current matrix (--override): not needed, not refused
             ({"matrix_positions": state.x, "matrix_stiffness_activation": state.a, "matrix_time": state.t}, None)]
    for bad, message in cases:
        fresh = Simulator(model, discretisation=sim.disc)
        if message is None:
            fresh.resume(State(state.t, state.x, state.u, state.a), {**good, **bad})
            continue
        with pytest.raises(HydrostatError, match=message):
            fresh.resume(State(state.t, state.x, state.u, state.a), {**good, **bad})


def test_a_caller_that_solves_the_step_itself_keeps_the_constraint_prediction():
    """guarded() solves K⁻¹ [0; ŝ] itself for a solve that did not give it: the step starts from the
    prediction as Simulator.step's does and ends at the same state, to the volume tolerance."""
    model = beam(divisions=(4, 2, 2))
    own, library = Simulator(model), Simulator(model, discretisation=None)
    plan = _ramp(own.m, 6)
    for a in plan:
        def solve(a=a):
            ls = own.linearise(a)
            return ls, ls.solve(ls.rhs(a), refine=False), a

        s = own.guarded(solve)
        r = library.step(a)
        np.testing.assert_allclose(s.x, r.x, rtol=0, atol=10 * own.settings.volume_tolerance * np.abs(r.x).max())
    assert own.last_step.predicted_shift is not None and own.last_step.shift_solution is not None


@pytest.mark.parametrize("solver", ["auto", "superlu-kkt"])
def test_target_response_by_adjoint_solves_is_the_direct_one(solver):
    """H_m = (K⁻¹ Jᵀ)ᵀ B_u equals J H_u for any target rows J, since K is symmetric and the activation
    columns have no constraint part: to rounding with the exact LU of the KKT matrix (superlu-kkt); with
    the regularised solve (unrefined, relative error ~1e-7 on the beam) within the direct unrefined
    response's own error of the refined one, up to a factor of 10."""
    sim, ls = _stepped_beam(solver)
    n = sim.disc.n
    J = np.random.default_rng(3).standard_normal((4, n))  # any rows: the identity does not need a selection
    x0_exact, H_exact = ls.activation_response(refine=True)
    x0_direct, H_direct = ls.activation_response(refine=False)
    x0, H_m = ls.target_response(J.T)
    exact = J @ H_exact[:n]
    scale, x_scale = np.abs(exact).max(), np.abs(x0_exact).max()
    if solver == "superlu-kkt":
        tol, x_tol = 1e-12 * scale, 1e-12 * x_scale  # (measured 7e-15 and 0)
    else:
        tol = 10 * np.abs(J @ H_direct[:n] - exact).max()
        x_tol = 10 * np.abs(x0_direct - x0_exact).max()
        assert 0 < tol < 1e-5 * scale  # (the unrefined solve is neither exact nor far off)
    assert H_m.shape == (4, sim.m)
    assert np.abs(H_m - exact).max() <= tol
    assert np.abs(x0 - x0_exact).max() <= x_tol


def test_target_response_refuses_a_map_of_the_wrong_size():
    sim, ls = _stepped_beam()
    with pytest.raises(HydrostatError, match=f"{sim.disc.n} free dofs"):
        ls.target_response(np.zeros((sim.disc.n + 3, 2)))


def test_target_response_solves_the_predicted_shift_in_the_same_back_solves():
    """With a constraint prediction (from the third step on) the adjoint response's back-solves give the
    shift's solution too, as the column solved on its own does (to the unrefined solves' accuracy: their
    rounding depends on the columns solved together, amplified by the regularisation)."""
    sim = Simulator(beam(divisions=(4, 2, 2)))
    for _ in range(3):
        sim.step(np.full(sim.m, 0.3))
    ls = sim.linearise()
    assert ls.predicted_shift is not None and ls.shift_solution is None
    Jt = np.random.default_rng(5).standard_normal((3, sim.disc.n)).T
    first = ls.target_response(Jt)
    column = np.zeros(sim.disc.kkt_size)
    column[sim.disc.n:] = ls.predicted_shift
    alone = ls.solver.solve(column, refine=False)
    assert ls.shift_solution is not None
    assert np.abs(ls.shift_solution - alone).max() <= 1e-6 * np.abs(alone).max()
    assert ls.target_response(Jt)[1] is first[1]  # (once per step and map)
