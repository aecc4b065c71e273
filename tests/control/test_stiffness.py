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
from hydrostat.fe.stiffness import linear_model_error, load_vector, stiffness
from problems.beam import beam


def finite_static_stiffness(sim, nodes, d, a, load):
    """2F / (δ(+F) − δ(−F)) from two static Newton solves about the equilibrium under a."""
    disc = sim.disc
    eq = solve_static(disc, a, tol=1e-12)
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
    term = StiffnessTarget(tip, (0, 0, 1), 2.0, weight=1.0)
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

    Reaching 2×/4×/8× passive with the posture held within 0.5 mm on the built-in
    tongue is NOT achieved yet (see results/redundancy/README.md): this checks the mechanism.
    """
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
    for d in ((1, 0, 0), (0, 0, 1)):
        k_fd, _ = finite_static_stiffness(sim, tip, d, np.zeros(sim.m), 1e-4)
        assert abs(stiffness(sim, tip, d) - k_fd) / k_fd < 0.02
