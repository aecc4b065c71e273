"""hydrostat.fe.step.LinearisedStep: factorising a step's matrix into another solver."""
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
