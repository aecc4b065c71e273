"""The benchmarks' unit of cost: a factorisation of the step's matrix by the step's own path."""
import numpy as np

from hydrostat.control.timing import factorisation_ms
from hydrostat.fe.step import Simulator
from problems.beam import beam


def test_factorisation_unit_refactorises_the_same_matrix():
    """Timing the unit must not change the step: solutions after the repeated factorisations equal those
    before to the solver's backward error (refined solves, 1e-14 relative)."""
    sim = Simulator(beam(divisions=(4, 2, 2)))
    sim.step(np.full(sim.m, 0.3))
    ls = sim.linearise(np.full(sim.m, 0.3))
    rhs = ls.rhs(np.full(sim.m, 0.5))
    before = ls.solve(rhs)
    ms = factorisation_ms(ls, reps=3)
    after = ls.solve(rhs)
    assert ms > 0
    np.testing.assert_allclose(after, before, rtol=0, atol=1e-12 * np.abs(before).max())


def test_factorisation_unit_into_another_solver_leaves_the_steps_own():
    """With ``solver`` the unit factorises into that solver: the step's own factorisation is not touched
    (a lagged step's solver keeps serving the run), and the other solver then answers the same system."""
    from hydrostat.fe.linsolve import make_solver

    sim = Simulator(beam(divisions=(4, 2, 2)))
    sim.step(np.full(sim.m, 0.3))
    ls = sim.linearise(np.full(sim.m, 0.3))
    rhs = ls.rhs(np.full(sim.m, 0.5))
    before = ls.solve(rhs)
    own, calls = ls.solver, []
    factorize_split = own.factorize_split
    own.factorize_split = lambda *a: calls.append(1) or factorize_split(*a)
    other = make_solver(sim.settings.linear_solver, n=sim.disc.n)
    assert factorisation_ms(ls, reps=2, solver=other) > 0
    assert ls.solver is own and not calls
    assert factorisation_ms(ls, reps=2) > 0 and len(calls) == 2  # (without ``solver``: the step's own)
    np.testing.assert_allclose(other.solve(rhs), before, rtol=0, atol=1e-12 * np.abs(before).max())
