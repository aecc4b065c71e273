"""hydrostat.control.terms: which terms a QP solver can take (quadratic objective, affine constraints,
smooth in the decision variables)."""
import casadi as ca
import numpy as np
import pytest

from hydrostat.control.qp import ActivationProblem, ActivationSolver
from hydrostat.control.stages import StageTerms
from hydrostat.control.targets import Targets
from hydrostat.control.terms import L2, Constraint, MotionTarget, Term, nonsmooth_in, quadratic_in
from hydrostat.errors import HydrostatError

NAMES = ("A", "B", "C")
TARGETS = Targets.of_nodes([0])


class RateL1(Term):
    """Σ|a − a_prev|: piecewise linear in a, which CasADi's Hessian (zero) does not show."""

    def _objective(self, ctx):
        return ca.sum1(ca.fabs(ctx.a - ctx.a_prev))


class SwitchedWeight(Term):
    """(|a_prev_1| + 1)/2 · aᵀa: a kink in a parameter only, quadratic in a."""

    def _objective(self, ctx):
        return 0.5 * (ca.fabs(ctx.a_prev[0]) + 1.0) * ca.dot(ctx.a, ctx.a)


class PeakChange(Term):
    """The largest |a_j − a_{j−1}| of any exciter over the whole trajectory: non-smooth across stages."""

    def _trajectory(self, stages):
        return ca.mmax(ca.vertcat(*[ca.fabs(s.a - s.a_prev) for s in stages]))


class CappedSum(Term):
    """Σa ≤ 1 written with min(): an affine-looking constraint that is not affine."""

    def _constraints(self, ctx):
        return [Constraint(ca.fmin(ca.sum1(ctx.a), 0.8), -np.inf, 1.0)]


def test_nonsmooth_operations_on_the_variables_are_found_and_those_on_parameters_are_not():
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 2)
    assert nonsmooth_in(ca.fabs(x[0] - p[0]), x, p)
    assert nonsmooth_in(ca.if_else(x[1] > p[1], x[0], 0.0), x, p)
    assert nonsmooth_in(ca.fmax(x[0], 0) ** 2, x, p)
    assert nonsmooth_in(ca.sign(2 * x[0] + p[0]) * p[1], x, p)
    assert not nonsmooth_in(ca.fabs(p[0]) * x[0] ** 2 + ca.fmin(p[1], 1.0) * x[1], x, p)
    assert not nonsmooth_in(x[0] * x[1] + ca.exp(p[0]), x, p)
    assert quadratic_in(ca.fabs(p[0]) * x[0] ** 2, [x[0] + x[1]], x, p)
    assert not quadratic_in(x[0] ** 3, [], x, p) and not quadratic_in(x[0] ** 2, [x[0] * x[1]], x, p)


@pytest.mark.parametrize("term", [RateL1(), CappedSum()])
def test_a_nonsmooth_term_is_refused_by_the_qp_solvers_and_named(term):
    pb = ActivationProblem([MotionTarget(), L2(1e-3), term], NAMES, np.ones(3), TARGETS, 0.01)
    assert pb.nonquadratic == [repr(term)] and pb.qp_data is None
    with pytest.raises(HydrostatError, match=f"{type(term).__name__}.*ipopt"):
        ActivationSolver(pb, "qpoases")
    stages = StageTerms([MotionTarget(), term], NAMES, np.ones(3), TARGETS, 0.01, 3, "horizon")
    assert stages.nonquadratic == [repr(term)]


def test_a_kink_in_a_parameter_leaves_the_term_quadratic_and_exact():
    """|a_prev,1| switches the weight per step, not within one: the QP's data are the term (an identity)."""
    pb = ActivationProblem([MotionTarget(), SwitchedWeight()], NAMES, np.ones(3), TARGETS, 0.01)
    assert pb.nonquadratic == [] and pb.qp_data is not None
    H_m = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.2], [0.3, 0.0, 1.0]])
    for a_prev in (np.array([-0.7, 0.2, 0.1]), np.array([0.4, 0.0, 0.9])):
        p = pb.parameters(H_m, np.array([0.2, -0.1, 0.3]), a_prev)
        data = pb.quadratic(p)
        for x in np.random.default_rng(1).uniform(size=(3, 3)):
            f = float(pb.objective(x, p))
            assert abs(data.objective(x) - f) <= 1e-12 * abs(f)


def test_a_nonsmooth_trajectory_term_is_refused_in_horizons():
    stages = StageTerms([MotionTarget(), PeakChange()], NAMES, np.ones(3), TARGETS, 0.01, 3, "horizon")
    assert repr(PeakChange()) in stages.nonquadratic


def test_a_node_weight_for_a_point_that_is_not_a_target_is_refused():
    """(it would weigh nothing, silently: the run would track every point alike)"""
    targets = Targets.of_nodes([4, 7])
    ActivationProblem([MotionTarget(node_weights={7: 0.5}), L2(1e-3)], NAMES, np.ones(3), targets, 0.01)
    with pytest.raises(HydrostatError, match=r"node_weights names 99999.*its points: 4, 7"):
        ActivationProblem([MotionTarget(node_weights={99999: 0.0}), L2(1e-3)], NAMES, np.ones(3), targets, 0.01)
