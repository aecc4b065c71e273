"""studies/factor_reuse.py on the beam: its iterations count what they say, and reuse is what it claims."""
import numpy as np
import pytest

from hydrostat.fe.linsolve import make_solver
from hydrostat.fe.step import Simulator
from problems.beam import beam

from conftest import load_study


def _study():
    return load_study("factor_reuse")


@pytest.fixture(scope="module")
def two_steps():
    """The beam's step matrix at two states 3 steps apart: (solver of the old step, the new step)."""
    sim = Simulator(beam(divisions=(6, 2, 2)))
    a = np.full(sim.m, 0.4)
    sim.step(a)
    old = make_solver(sim.settings.linear_solver, n=sim.disc.n)
    sim.linearise().refactorize(old)
    for _ in range(3):
        sim.step(a)
    return old, sim.linearise(), a


def _rhs(ls, a):
    return np.column_stack([ls.rhs0, ls.rhs_activation]), ls.rhs0 + ls.rhs_activation @ a


def test_fgmres_with_the_exact_inverse_converges_in_one_iteration(two_steps):
    fr = _study()
    _, ls, a = two_steps
    A, nA = ls.solver.A, ls.solver.norm_A
    K = A.toarray()
    B, b1 = _rhs(ls, a)
    for rhs in (B, b1):
        r = fr.fgmres(A, nA, lambda R: np.linalg.solve(K, R), rhs)
        assert r.iterations == 1 and len(r.history) == 1 and r.history[0] <= fr.TOL


def test_iterations_are_the_length_of_the_backward_error_history_and_the_answer_meets_it(two_steps):
    """The count is the first application at which the true backward error on the new matrix is ≤ 1e-14;
    the answer returned has that backward error; the own (fresh) factorisation needs as many applications
    as the library's refinement, the stale one more, and fewer in FGMRES than in plain refinement."""
    fr = _study()
    old, ls, a = two_steps
    A, nA = ls.solver.A, ls.solver.norm_A
    B, _ = _rhs(ls, a)
    ls.solver.solve(B)
    fresh_count = 1 + ls.solver.refinements
    own = fr.fgmres(A, nA, fr.stale_precond(ls.solver), B)
    assert own.iterations == fresh_count
    stale = fr.stale_precond(old)
    gm, ref = fr.fgmres(A, nA, stale, B), fr.refinement(A, nA, stale, B)
    for r in (own, gm, ref):
        assert r.iterations == len(r.history)
        assert r.history[-1] <= fr.TOL < min(r.history[:-1], default=np.inf)
        _, err = fr.backward_error(A, nA, B, r.X)
        assert err.max() == pytest.approx(r.history[-1], rel=1e-6)
    assert fresh_count < gm.iterations < ref.iterations
    # the product residual (the timed mode) stops at the same iteration with the same answer
    fast = fr.fgmres(A, nA, stale, B, true_residual=False)
    assert fast.iterations == gm.iterations
    np.testing.assert_allclose(fast.X, gm.X, rtol=0, atol=1e-13 * np.abs(gm.X).max())


def test_a_stale_regularised_p_is_no_preconditioner_for_the_new_one(two_steps):
    """CG on P = H + Gᵀ D⁻¹ G of the new step: with its own factor it converges at once, with the old
    step's it does not get anywhere (the 1/δ penalty carries G's change into P a hundred-million-fold)."""
    fr = _study()
    old, ls, a = two_steps
    n = ls.solver.n
    _, b1 = _rhs(ls, a)
    rhs = b1[:n] + ls.solver.G.T @ (ls.solver.w * b1[n:])
    P = fr._upper(ls.solver)
    own = fr.penalised_pcg(P, lambda v: ls.solver.inner.solve(v[:, None])[:, 0], rhs, tol=1e-12)
    stale = fr.penalised_pcg(P, lambda v: old.inner.solve(v[:, None])[:, 0], rhs, tol=1e-12, max_iterations=40)
    assert len(own) <= 3 and own[-1] <= 1e-12
    assert min(stale) > 1e-6


def test_run_task_on_the_beam_records_consistent_counts():
    fr = _study()
    case = fr.run_task("beam", "protrusion", None, ages=(1, 2), steps=4, detail_every=3, timing=True,
                       progress=False)
    steps = case["steps"]
    assert [sorted(r["ages"]) for r in steps] == [[], ["1"], ["1", "2"], ["1", "2"]]
    for r in steps:
        assert r["fresh"]["fgmres"]["multi"] == r["fresh"]["multi"]
        for age, v in r["ages"].items():
            g = v["fgmres"]
            assert g["multi"] == len(g["history"]) and g["history"][-1] <= fr.TOL
            assert g["backward_error"] <= fr.TOL
            assert r["timings"][age]["iterations"][0] == g["multi"]  # the timed run iterates as the measured one
    assert "penalised_pcg" in steps[2]["ages"]["1"] and "H_stale" in steps[2]["ages"]["1"]["refinement"]
    s = case["summary"]
    assert s["ages"]["1"]["steps"] == 3 and s["ages"]["2"]["steps"] == 2
    assert set(s["timing_ms"]["reuse"]) == {"1", "2"} and set(s["timing_ms"]["refactorise_every"]) == {"1", "2", "3"}


def test_the_controllers_response_tolerance_times_one_fresh_application_against_fgmres_to_it():
    """With ``response_tol`` the timed m + 1 columns are what the controller takes: one unrefined
    application of the fresh factorisation, and FGMRES with the stale one stopped at that backward error,
    so fewer iterations than to 1e-14; the one-column solve (the step taken) still goes to 1e-14. The
    summary's break-even then counts one fresh application."""
    fr = _study()
    case = fr.run_task("beam", "protrusion", None, ages=(1,), steps=4, detail_every=100, timing=True,
                       progress=False, response_tol=1e-9)
    for r in case["steps"][1:]:
        counts = r["timings"]["1"]["iterations"]
        g = r["ages"]["1"]["fgmres"]
        assert counts[1] == g["one"]  # the step taken: to 1e-14, as measured
        assert counts[0] == next(i for i, e in enumerate(g["history"], 1) if e <= 1e-9) < g["multi"]
    t = case["summary"]["timing_ms"]
    assert t["response_tolerance"] == 1e-9 and t["reuse"]["1"]["unconverged"] == 0
    assert t["break_even_multi_applications"] == pytest.approx(1 + t["fresh"]["factor"] / t["fresh"]["multi"])
    assert t["reuse"]["1"]["iterations"]["multi"] < case["summary"]["ages"]["1"]["fgmres_multi"]


def test_the_fresh_path_solves_the_response_unrefined_only_under_a_response_tolerance(two_steps):
    """What the timing compares: with ``response_tol`` the fresh factorisation's m + 1 columns are one
    unrefined solve (the controller's), without it a refined one; the step taken is refined either way."""
    from types import SimpleNamespace

    fr = _study()
    old, ls, a = two_steps
    history = SimpleNamespace(get=lambda age: {}, solver=lambda age: old)
    for tol, expected in ((1e-9, [False, True]), (None, [True, True])):
        spare = make_solver(ls.solver.name, n=ls.disc.n)
        flags, solve = [], spare.solve
        spare.solve = lambda B, refine=True: (flags.append(refine), solve(B, refine))[1]
        out = fr.step_timings(ls, a, history, (1,), spare, np.random.default_rng(0), response_tol=tol)
        assert flags == expected
        assert out["1"]["iterations"][0] is not None


def test_an_unknown_model_is_refused():
    from hydrostat.errors import HydrostatError

    with pytest.raises(HydrostatError, match="unknown model 'beam-coarse'"):
        _study().run_task("beam-coarse", "protrusion", None, ages=(1,), steps=1, detail_every=10, timing=False,
                          progress=False)
