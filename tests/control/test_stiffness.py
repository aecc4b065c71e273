"""Stiffness measurement (one solve of the constrained static system) and the StiffnessTarget term."""
import numpy as np
import pytest

from hydrostat.control.controller import TrackingController
from hydrostat.control.qp import ActivationProblem
from hydrostat.control.stiffness import StiffnessTarget
from hydrostat.control.targets import Targets
from hydrostat.control.terms import L2, ActivationRate, MotionTarget
from hydrostat.errors import HydrostatError
from hydrostat.fe.materials import NeoHookean
from hydrostat.fe.static import solve_static
from hydrostat.fe.step import Simulator, State
from hydrostat.fe.stiffness import linear_model_error, load_vector, max_stiffness, stiffness
from problems.beam import beam


def finite_static_stiffness(sim, nodes, d, a, load, eq=None):
    """2F / (δ(+F) − δ(−F)) from two static Newton solves about the equilibrium under a (or eq, solved
    before under the same a)."""
    disc = sim.disc
    eq = solve_static(disc, a, tol=1e-12) if eq is None else eq
    b = load_vector(disc, nodes, d)
    q = [disc.reduce(solve_static(disc, a, f_ext=s * disc.expand(load * b), x0=eq.x, tol=1e-13).x.ravel())
         for s in (1, -1)]
    return 2 * load / (b @ (q[0] - q[1])), eq


@pytest.fixture(scope="module")
def patch():
    model = beam(divisions=(4, 2, 2), material=NeoHookean())
    return Simulator(model), model.node_sets["tip"]


@pytest.mark.parametrize("activation", [0.0, 0.3])
@pytest.mark.parametrize("direction", [(0, 0, 1), (1, 0, 0)])
def test_measurement_matches_finite_static_solve_on_a_linear_material_patch(patch, activation, direction):
    sim, tip = patch
    a = np.full(sim.m, activation)
    k_fd, eq = finite_static_stiffness(sim, tip, direction, a, 1e-5)
    sim.state = State(0.0, eq.x, np.zeros_like(eq.x), a, eq.lam * sim.settings.h)  # pressures as the step stores them
    k = stiffness(sim, tip, direction, a)
    assert abs(k - k_fd) / k_fd < 1e-4


def test_linear_model_is_an_upper_bound_and_exact_to_first_order(patch):
    sim, tip = patch
    sim.state = State(0.0, sim.model.mesh.nodes.copy(), np.zeros((sim.disc.n_nodes, 3)), np.zeros(sim.m),
                      np.zeros(sim.disc.n_constraints))
    a0 = np.full(sim.m, 0.1)
    errors = []
    for step in (1e-4, 1e-2, 0.3):
        e = linear_model_error(sim, tip, (0, 0, 1), a0, a0 + step)
        assert e["k_linear"] >= e["k"] * (1 - 1e-9)  # k is concave in a
        errors.append(e["relative_error"])
    assert errors[0] < 1e-6  # second order: error ∝ Δa²
    assert errors[0] < errors[1] < errors[2]


def test_stiffness_target_is_a_qp_term_with_per_step_data(patch):
    sim, tip = patch
    targets = Targets.of_nodes(tip)
    term = StiffnessTarget(tip, (0, 0, 1), 2.0, weight=1.0, pressure_response=False)  # fibre part only here
    pb = ActivationProblem([MotionTarget(), L2(0.1), term], sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    assert pb.nonquadratic == [] and pb.needs_step_data
    ls = sim.linearise()
    data = pb.prepare(ls, np.zeros(sim.m))
    k, g = stiffness(sim, tip, (0, 0, 1), np.zeros(sim.m), gradient=True)
    assert data[term]["k"][0] == pytest.approx(k, rel=1e-10)
    np.testing.assert_allclose(data[term]["gradient"], g, rtol=1e-10)
    H = np.zeros((len(targets.labels), sim.m))
    with pytest.raises(HydrostatError, match="step data"):
        pb.parameters(H, np.zeros(len(targets.labels)), np.zeros(sim.m))
    assert pb.parameters(H, np.zeros(len(targets.labels)), np.zeros(sim.m), step_data=data).size == pb.n_parameters


def test_controller_meets_the_stiffness_constraint_of_its_linear_model_and_stiffens_the_beam():
    """Each step's QP keeps k_lin(a) ≥ k*(t); the measured stiffness rises (from below: k ≤ k_lin).
    The built-in tongue's reachable targets are tested below (test_reachable_...)."""
    model = beam(divisions=(6, 2, 2))
    sim = Simulator(model)
    tip = model.node_sets["tip"]
    d = (0, 0, 1)
    k_passive = stiffness(sim, tip, d)
    targets = Targets.of_nodes(tip)
    rest = targets.measure(sim.state.x)
    term = StiffnessTarget(tip, d, 2 * k_passive, as_constraint=True, ramp_time=0.1)
    ctl = TrackingController(sim, targets, lambda t: rest, terms=[MotionTarget(1.0), L2(1e-3), ActivationRate(1.0), term])
    ks = []
    for i in range(9):
        a_prev = sim.state.a.copy()
        k_prev, g = stiffness(sim, tip, d, a_prev, gradient=True)
        t_next = sim.state.t + sim.settings.h
        step = ctl.step(i)
        k_star = 2 * k_passive * min(1.0, t_next / 0.1)
        assert k_prev + g @ (step.a - a_prev) >= k_star * (1 - 1e-6) or k_star <= k_prev
        ks.append(stiffness(sim, tip, d, step.a))
    assert ks[-1] > 1.3 * k_passive
    assert all(b >= a - 1e-9 * k_passive for a, b in zip(ks, ks[1:]))


@pytest.mark.parametrize("bad, match", [
    (dict(k_target=0.0), "k_target"), (dict(k_target=-3.0), "k_target"), (dict(direction=(0, 0, 0)), "direction"),
    (dict(weight=-1.0), "weight"), (dict(ramp_time=-1.0), "ramp_time")])
def test_bad_stiffness_targets_name_the_value(bad, match):
    kw = dict(nodes=[1, 2], direction=(1, 0, 0), k_target=10.0) | bad
    with pytest.raises(HydrostatError, match=match):
        StiffnessTarget(**kw)


def test_measurement_refuses_fixed_nodes_and_zero_direction(patch):
    sim, tip = patch
    fixed = int(sim.model.fixed_nodes[0])
    with pytest.raises(HydrostatError, match="fixed"):
        stiffness(sim, [fixed], (1, 0, 0))
    with pytest.raises(HydrostatError, match="direction"):
        stiffness(sim, tip, (0, 0, 0))


@pytest.mark.slow
def test_measurement_matches_finite_static_solve_on_the_built_in_tongue():
    from problems import get_model

    model = get_model("tongue")
    sim = Simulator(model)
    tip = model.node_sets["tip"]
    eq = solve_static(sim.disc, np.zeros(sim.m), tol=1e-12)
    for d in ((1, 0, 0), (0, 0, 1)):
        k_fd, _ = finite_static_stiffness(sim, tip, d, np.zeros(sim.m), 1e-4, eq)
        assert abs(stiffness(sim, tip, d) - k_fd) / k_fd < 0.02


@pytest.fixture(scope="module")
def tongue_at_rest():
    from problems import get_model

    model = get_model("tongue")
    return model, model.node_sets["tip"]


AXES = {"x": (1.0, 0.0, 0.0), "z": (0.0, 0.0, 1.0)}


@pytest.mark.slow
@pytest.mark.parametrize("axis", ["x", "z"])
def test_eight_times_passive_is_beyond_the_built_in_tongue(tongue_at_rest, axis):
    """The issue's 8× target is not reachable on this model, shown by two independent computations.

    (1) Without any posture constraint: at the rest geometry every fibre sits at r = 1, where
    f_L' = 0, so an active fibre adds only its geometric stiffness (F/l)(I − n nᵀ), which is positive
    semidefinite: every ∂k/∂a_j ≥ 0 and, k being concave, max over [0, 1]^m is k(a = 1): 4.74× (x),
    7.38× (z) passive. (2) Holding the tip within 0.5 mm (first-order static displacement of the 14 tip
    nodes) the certified maximum (cutting planes, gap < 0.1 %) is 1.60× (x), 2.19× (z); scipy SLSQP
    started elsewhere on the same problem finds the same to 1 % (its stopping rule on a concave,
    piecewise-smooth k)."""
    from scipy.optimize import minimize

    model, tip = tongue_at_rest
    sim = Simulator(model)
    d = AXES[axis]
    k0, g0 = stiffness(sim, tip, d, np.zeros(sim.m), gradient=True)
    k1, g1 = stiffness(sim, tip, d, np.ones(sim.m), gradient=True)
    assert (g0 >= -1e-9 * k0).all() and (g1 >= -1e-9 * k0).all()
    free = max_stiffness(sim, tip, d)
    assert free.k == pytest.approx(k1, rel=1e-9) and free.upper_bound <= k1 * (1 + 1e-3)
    assert k1 / k0 == pytest.approx({"x": 4.74, "z": 7.38}[axis], abs=0.01)
    assert k1 < 8 * k0
    held = max_stiffness(sim, tip, d, posture_nodes=tip, tolerance=5e-4)
    assert held.upper_bound - held.k <= 1e-3 * held.k
    assert np.abs(held.posture_displacement).max() <= 5e-4 * (1 + 1e-6)
    assert held.k / k0 == pytest.approx({"x": 1.60, "z": 2.19}[axis], abs=0.01)
    # independent optimiser on max k(a) s.t. |P a| ≤ 0.5 mm, from a = 0.01
    from hydrostat.fe.stiffness import posture_matrix, stiffness_system

    b = load_vector(sim.disc, tip, d)
    ls = sim.linearise()
    S0 = stiffness_system(sim, np.zeros(sim.m))
    A = ls.activation_forces[sim.disc.free_dofs_full]
    P = posture_matrix(sim.disc, tip) @ np.column_stack([S0.deflection(A[:, j]) for j in range(sim.m)])

    def negk(a):
        meas = stiffness_system(sim, a).measure(b)
        return -meas.k / k0, -meas.gradient / k0

    res = minimize(negk, np.full(sim.m, 0.01), jac=True, method="SLSQP", bounds=[(0, 1)] * sim.m,
                   constraints=[{"type": "ineq", "fun": lambda a: 5e-4 - P @ a, "jac": lambda a: -P},
                                {"type": "ineq", "fun": lambda a: 5e-4 + P @ a, "jac": lambda a: P}],
                   options={"ftol": 1e-8, "maxiter": 100})
    assert -res.fun * k0 == pytest.approx(held.k, rel=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("axis, fraction", [("x", 0.9), ("z", 0.6)])
def test_reachable_stiffness_targets_are_met_with_the_posture_held(tongue_at_rest, axis, fraction):
    """Zero-velocity targets on the 14 tip nodes and a stiffness constraint k_lin ≥ k*(t) ramped over
    0.1 s to a fraction of the posture-holding maximum above (x: 0.9 × 1.60 = 1.44× passive; z: 0.6 ×
    2.19 = 1.31×). Over the last 10 of 30 steps (0.2–0.3 s) the mean measured stiffness is within 10 % of
    the target, and no tip node moves more than 0.5 mm. The mean, because the measurement at a moving
    state takes the step's constraint impulses / h as the pressures, and their curvature term swings k by
    ±10 % from step to step (element pressures vary by as much as their mean, ~2 kPa, under
    co-contraction). Along z at 0.7 × the maximum (1.53×) the stiffness is met (1.48×) but the tip moves
    0.85 mm; at 2× and 4× (x and z) and 8× the posture is lost or the simulation diverges within 0.15 s
    (results/redundancy/README.md)."""
    model, tip = tongue_at_rest
    sim = Simulator(model)
    d = AXES[axis]
    k_target = fraction * max_stiffness(sim, tip, d, posture_nodes=tip, tolerance=5e-4).k
    targets = Targets.of_nodes(tip)
    rest = targets.measure(sim.state.x)
    term = StiffnessTarget(tip, d, k_target, as_constraint=True, ramp_time=0.1)
    ctl = TrackingController(sim, targets, lambda t: rest,
                             terms=[MotionTarget(1.0), L2(1e-4), ActivationRate(1e-2), term])
    posture, ks = 0.0, []
    for i in range(30):
        step = ctl.step(i)
        posture = max(posture, np.linalg.norm((step.actual - rest).reshape(-1, 3), axis=1).max())
        if i >= 20:
            ks.append(stiffness(sim, tip, d, step.a))
    assert abs(np.mean(ks) - k_target) <= 0.1 * k_target, (np.mean(ks), k_target)
    assert posture <= 5e-4


def test_pressure_response_of_the_gradient_matches_finite_differences():
    """The term's ∇k includes the step's pressure response: ∂p/∂a from the step's multiplier rows equals a
    finite difference of the step's constraint impulses / h (the step is affine in a with the chord
    iterations off: to rounding, 1e-7 of the largest entry), and the pressure part of ∇k equals a central
    difference of k(a) measured with the pressures p_now + ∂p/∂a (a − a_prev) (1e-5 relative: second
    order in δ = 1e-4 of a concave, smooth k)."""
    from hydrostat.control.stiffness import _pressure_response
    from hydrostat.fe.step import StepSettings
    from hydrostat.fe.stiffness import StiffnessSystem

    model = beam(divisions=(6, 2, 2), longitudinal_force=0.3, transverse_force=0.3, vertical_force=0.3)
    sim = Simulator(model, StepSettings(constraint_iterations=0))
    a_prev = np.array([0.4, 0.1, 0.15, 0.2, 0.3, 0.12, 0.1])[: sim.m]
    for _ in range(4):
        sim.step(a_prev)
    tip, d, h = model.node_sets["tip"], (0.0, 0.0, 1.0), sim.settings.h
    ls = sim.linearise(stiffness_activation=a_prev)
    dp = _pressure_response(ls)
    start, delta = sim.state.copy(), 1e-3
    for j in range(sim.m):
        p = []
        for s in (1, -1):
            sim.state = start.copy()
            p.append(sim.step(a_prev + s * delta * np.eye(sim.m)[j], stiffness_activation=a_prev).constraint_impulse / h)
        fd = (p[0] - p[1]) / (2 * delta)
        assert np.abs(fd - dp[:, j]).max() <= 1e-7 * np.abs(dp).max(), j
    sim.state = start
    p_now = start.constraint_impulse / h
    term = StiffnessTarget(tip, d, 1.0)
    g_full = term.prepare(ls, a_prev)["gradient"]
    g_fibre = StiffnessTarget(tip, d, 1.0, pressure_response=False).prepare(ls, a_prev)["gradient"]
    b = load_vector(sim.disc, tip, d)

    def k(a):
        return StiffnessSystem(ls, a, pressure=p_now + dp @ (a - a_prev)).measure(b).k

    eps = 1e-4
    fd = np.array([(k(a_prev + eps * e) - k(a_prev - eps * e)) / (2 * eps) for e in np.eye(sim.m)])
    np.testing.assert_allclose(g_full, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())
    assert np.abs(g_full - g_fibre).max() > 1e-3 * np.abs(g_fibre).max()  # the pressure part is not negligible
