"""Cost criteria beyond L2 (hydrostat.control.criteria): the min–max criterion against independent solutions."""
import numpy as np
import pytest
from scipy.optimize import linprog, lsq_linear, minimize_scalar

from hydrostat.control.criteria import MinMax
from hydrostat.control.qp import ActivationProblem, ActivationSolver
from hydrostat.control.stages import StageTerms
from hydrostat.control.targets import Targets
from hydrostat.control.terms import MotionTarget
from hydrostat.errors import HydrostatError

M = 6
NAMES = tuple(f"m{i}" for i in range(M))
TARGETS = Targets.of_nodes([0])  # 3 rows


def _case(seed):
    rng = np.random.default_rng(seed)
    H = rng.normal(size=(3, M))
    return H, H @ rng.uniform(0.0, 0.6, M)  # a reachable target


def _solve(terms, H, v, solver):
    pb = ActivationProblem(terms, NAMES, np.ones(M), TARGETS, 0.01)
    return ActivationSolver(pb, solver, ()).solve(H, v, np.zeros(M))


@pytest.mark.parametrize("solver", ["qpoases", "osqp", "highs", "ipopt"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_tracking_with_least_largest_activation_matches_linprog(seed, solver):
    """min max a s.t. H a = v, 0 ≤ a ≤ 1 is an LP; scipy's HiGHS LP on (a, t) is the independent solution.

    Tolerance: the tie-breaking (ε/2)‖a‖² with ε = 1e-8 moves the optimal t by O(ε m / w) ≈ 1e-7, and the
    solvers' own tolerances are ≤ 1e-8 (interior point and ADMM) — so t to 1e-6 absolute."""
    H, v = _case(seed)
    res = linprog(np.r_[np.zeros(M), 1.0], A_ub=np.c_[np.eye(M), -np.ones(M)], b_ub=np.zeros(M),
                  A_eq=np.c_[H, np.zeros(3)], b_eq=v, bounds=[(0, 1)] * (M + 1), method="highs")
    assert res.status == 0
    r = _solve([MotionTarget(mode="constraint"), MinMax(1.0, regularisation=1e-8)], H, v, solver)
    assert r.a.max() == pytest.approx(res.fun, abs=1e-6)
    assert r.auxiliary[0] == pytest.approx(r.a.max(), abs=1e-6)  # t = max a at the optimum
    np.testing.assert_allclose(H @ r.a, v, atol=1e-7)


@pytest.mark.parametrize("seed", [0, 3])
def test_tracking_cost_plus_min_max_matches_a_nested_bounded_least_squares(seed):
    """min ½‖v − H a‖² + w t + (ε/2)‖a‖² over a ∈ [0, t]: for fixed t a bounded least-squares problem
    (scipy lsq_linear, the ε part as extra rows √ε I), then a scalar minimisation over t (the partial
    minimum of a jointly convex function is convex in t). Objective to 1e-7 relative (the outer Brent
    search converges to xatol 1e-10 in t; the objective is flat to second order there), activations to
    1e-4 (the solution's sensitivity to that t error)."""
    H, v = _case(seed)
    v = 1.5 * v  # make the min–max part bind against tracking
    w, eps = 0.05, 1e-3
    Aug = np.vstack([H, np.sqrt(eps) * np.eye(M)])

    def inner(t):
        s = lsq_linear(Aug, np.r_[v, np.zeros(M)], bounds=(0.0, max(t, 1e-15)), tol=1e-14, method="bvls")
        return s.x, 0.5 * np.sum((Aug @ s.x - np.r_[v, np.zeros(M)]) ** 2) + w * t

    best = minimize_scalar(lambda t: inner(t)[1], bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-10})
    a_ref, f_ref = inner(best.x)
    r = _solve([MotionTarget(), MinMax(w, regularisation=eps)], H, v, "qpoases")
    assert r.objective == pytest.approx(f_ref, rel=1e-7)
    np.testing.assert_allclose(r.a, a_ref, atol=1e-4)
    assert r.a.max() == pytest.approx(best.x, abs=1e-4)


def test_two_muscles_closed_form():
    """One target row v = a₁ + a₂ (equal effect): min max a gives a₁ = a₂ = v/2, where L1 would tie."""
    targets = Targets.along([0], [(1.0, 0.0, 0.0)])
    pb = ActivationProblem([MotionTarget(mode="constraint"), MinMax(regularisation=0.0)], ("a", "b"), np.ones(2),
                           targets, 0.01)
    r = ActivationSolver(pb, "highs", ()).solve(np.array([[1.0, 1.0]]), np.array([0.6]), np.zeros(2))
    np.testing.assert_allclose(r.a, [0.3, 0.3], atol=1e-9)


def test_min_max_in_the_whole_movement_problem_is_refused_by_name():
    """The whole-movement problem has no auxiliary variables: a clear error that says where the term works
    (the local controller and the horizon carry them: tests/control/test_horizon.py)."""
    with pytest.raises(HydrostatError, match=r"MinMax\(.*auxiliary decision variables \(t\).*whole-movement.*"
                                             "TrackingController.*HorizonController"):
        StageTerms([MotionTarget(), MinMax()], NAMES, np.ones(M), TARGETS, 0.01, 2, "trajectory")


@pytest.mark.parametrize("bad", [dict(weight=-1.0), dict(regularisation=-1e-3), dict(weight=float("nan")),
                                 dict(over="movement")])
def test_bad_min_max_weights_name_the_value(bad):
    with pytest.raises(HydrostatError, match=next(iter(bad))):
        MinMax(**bad)
