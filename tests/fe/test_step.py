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
