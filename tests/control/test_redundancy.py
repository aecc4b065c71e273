"""Feasible activation ranges and muscle effectiveness (hydrostat.control.redundancy)."""
import numpy as np
import pytest
from scipy.optimize import minimize

from hydrostat.control.controller import TrackingController
from hydrostat.control.redundancy import effectiveness, feasible_ranges, tracking_optimum
from hydrostat.control.targets import Targets
from hydrostat.errors import HydrostatError
from hydrostat.fe.step import Simulator, StepSettings
from problems.beam import beam

ONE_ROW = np.array([[1.0, 1.0]])  # two muscles with the same effect on one target row: v = a₁ + a₂


@pytest.mark.parametrize("v, lo, hi, necessary", [
    (0.6, 0.0, 0.6, False),  # reachable: a₁ + a₂ = 0.6, a₁ anywhere in [0, 0.6]
    (1.5, 0.5, 1.0, True),   # reachable only with both: a₁ = 1.5 − a₂ ≥ 0.5
])
@pytest.mark.parametrize("eps", [0.0, 0.01, 0.05])
def test_closed_form_ranges_when_the_target_is_reachable(v, lo, hi, necessary, eps):
    """f* = 0, so F_ε is the line a₁ + a₂ = v in the box whatever ε (LPs, to HiGHS's 1e-9)."""
    r = feasible_ranges(ONE_ROW, [v], eps)
    np.testing.assert_allclose(r.lower, [lo, lo], atol=1e-9)
    np.testing.assert_allclose(r.upper, [hi, hi], atol=1e-9)
    assert r.necessary.tolist() == [necessary, necessary]


@pytest.mark.parametrize("eps", [0.01, 0.05])
def test_closed_form_range_when_the_target_is_out_of_reach(eps):
    """v = 2.5 > 2: a* = (1, 1), f* = ½·0.5² = 0.125. F_ε: ½(2.5 − a₁ − a₂)² ≤ (1+ε) f*, i.e.
    a₁ + a₂ ≥ 2.5 − 0.5√(1+ε), so a₁ ∈ [1.5 − 0.5√(1+ε), 1]. Ipopt's tol 1e-10 → 1e-7 on a."""
    r = feasible_ranges(ONE_ROW, [2.5], eps)
    assert r.residual == pytest.approx(0.125, rel=1e-12)
    np.testing.assert_allclose(r.lower, 1.5 - 0.5 * np.sqrt(1 + eps), atol=1e-7)
    np.testing.assert_allclose(r.upper, [1.0, 1.0], atol=1e-7)
    assert r.necessary.all()


@pytest.fixture(scope="module")
def random_case():
    rng = np.random.default_rng(7)
    H = rng.normal(size=(6, 9))
    return H, 1.3 * H @ rng.uniform(0, 1, 9)  # partly out of reach: f* > 0


def test_ranges_contain_the_optimum_nest_with_epsilon_and_match_slsqp(random_case):
    H, v = random_case
    r1, r5 = feasible_ranges(H, v, 0.01), feasible_ranges(H, v, 0.05)
    a_opt, f_opt = tracking_optimum(H, v)
    assert f_opt > 0
    for r in (r1, r5):
        assert (r.lower <= r.optimum + 1e-7).all() and (r.optimum <= r.upper + 1e-7).all()
    assert (r5.lower <= r1.lower + 1e-7).all() and (r1.upper <= r5.upper + 1e-7).all()
    # independent: scipy SLSQP on min ±a_i s.t. f(a) ≤ (1 + ε) f*, a ∈ [0, 1]; SLSQP's ftol 1e-12 → 1e-5
    f = lambda a: 0.5 * np.sum((v - H @ a) ** 2)
    for i in range(H.shape[1]):
        for sign, ref in ((1, r5.lower), (-1, r5.upper)):
            s = minimize(lambda a: sign * a[i], a_opt, jac=lambda a: sign * np.eye(9)[i], method="SLSQP",
                         bounds=[(0, 1)] * 9, options={"ftol": 1e-12, "maxiter": 500},
                         constraints=[{"type": "ineq", "fun": lambda a: 1.05 * f_opt - f(a),
                                       "jac": lambda a: H.T @ (v - H @ a)}])
            assert s.success
            assert s.x[i] == pytest.approx(ref[i], abs=1e-5)


def test_bounds_of_a_paralysed_muscle_give_a_zero_range(random_case):
    H, v = random_case
    upper = np.ones(9)
    upper[2] = 0.0
    r = feasible_ranges(H, v, 0.05, upper=upper)
    assert r.lower[2] == 0.0 and r.upper[2] == 0.0


@pytest.mark.parametrize("eps", [-0.01, float("nan"), "x"])
def test_negative_epsilon_names_the_value(eps):
    with pytest.raises(HydrostatError, match="epsilon"):
        feasible_ranges(ONE_ROW, [0.5], eps)


def test_effectiveness_is_the_finite_difference_of_the_step():
    """With the volume chord iterations off, the step is affine in a: the mean tip velocity after one
    step at a = δ e_j minus that at a = 0, over δ, equals column j of H_m averaged over the tip nodes
    (to rounding / δ: 1e-8 of the largest entry)."""
    model = beam(divisions=(6, 2, 2), longitudinal_force=0.3, transverse_force=0.3, vertical_force=0.3)
    sim = Simulator(model, StepSettings(constraint_iterations=0))
    for _ in range(3):  # a moving, deformed state
        sim.step(np.full(sim.m, 0.2))
    tip = model.node_sets["tip"]
    targets = Targets.of_nodes(tip)
    ctl = TrackingController(sim, targets, lambda t: targets.measure(model.mesh.nodes))
    _, _, H_m, _, _ = ctl.response()
    d = (0.0, 0.3, 1.0)
    eff = effectiveness(H_m, targets, d, names=model.exciter_names)
    start, a_prev, delta = sim.state.copy(), sim.state.a.copy(), 1e-2

    def tip_velocity(a):
        sim.state = start.copy()
        return sim.step(a, stiffness_activation=a_prev).u[tip].mean(axis=0)

    u0 = tip_velocity(np.zeros(sim.m))
    fd = np.array([(tip_velocity(delta * np.eye(sim.m)[j]) - u0) / delta for j in range(sim.m)])
    np.testing.assert_allclose(eff.vectors, fd, atol=1e-8 * np.abs(fd).max())
    dn = np.asarray(d) / np.linalg.norm(d)
    np.testing.assert_allclose(eff.along, fd @ dn, atol=1e-8 * np.abs(fd).max())
    np.testing.assert_allclose(eff.across, np.linalg.norm(fd - np.outer(fd @ dn, dn), axis=1),
                               atol=1e-8 * np.abs(fd).max())
    sim.state = start
    with pytest.raises(HydrostatError, match="direction"):
        effectiveness(H_m, targets, (0, 0, 0))
