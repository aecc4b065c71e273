"""The simulator's implicit integrator: the same discrete map as whole-movement optimisation."""
import casadi as ca
import numpy as np
import pytest

from hydrostat.control.controller import ControllerSettings
from hydrostat.fe.implicit import ImplicitStep
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.fe.symbolic import step_residual
from hydrostat.output.run import replay, track
from hydrostat.validate import ParameterError
from problems.beam import beam
from problems.tasks import get_task


@pytest.fixture(scope="module")
def model():
    return beam(divisions=(4, 2, 2), longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)


def test_an_implicit_step_under_load_is_a_root_of_the_symbolic_residual(model, rng):
    """The step's (u⁺, λ) solve R(q, u, u⁺, λ, a, f_ext) = 0 of the symbolic transcription to the step's
    tolerance (1e-11 relative to the right-hand side; checked at 1e-10 for the transcription's rounding)."""
    sim = Simulator(model, StepSettings(integrator="implicit"))
    d, h = sim.disc, sim.settings.h
    a = rng.uniform(0, 0.6, sim.m)
    load = np.zeros((d.n_nodes, 3))
    load[d.free_nodes, 2] = rng.uniform(-1e-3, 1e-3, len(d.free_nodes))
    for _ in range(2):
        sim.step(a)
    x, u = sim.state.x.copy(), d.reduce(sim.state.u.ravel())
    new = sim.step(a, f_ext=load.ravel())
    nc = d.n_constraints
    R = step_residual(d, h)
    q, f = d.reduce(x.ravel()), d.reduce(load.ravel())
    r = np.asarray(ca.evalf(ca.vertcat(*R(q, u, d.reduce(new.u.ravel()), new.constraint_impulse, a, f)))).ravel()
    # the residual's natural size: its value at (u⁺, λ) = (0, 0), the linearised step's right-hand side
    scale = np.abs(np.asarray(ca.evalf(ca.vertcat(*R(q, u, np.zeros(d.n), np.zeros(nc), a, f))))).max()
    assert np.abs(r).max() <= 1e-10 * scale
    # and the linearised step from the same state is not (it is one Newton iterate)
    lin = Simulator(model, discretisation=d)
    lin.state = sim.state.copy()
    lin.state.x, lin.state.u = x, d.expand(u).reshape(-1, 3)
    step = lin.step(a, f_ext=load.ravel())
    assert np.abs(step.x - new.x).max() > 1e-9


@pytest.mark.filterwarnings("ignore::hydrostat.output.run.TrackingWarning")  # 8 steps of a 1 s task lag
def test_a_controller_run_on_the_implicit_integrator_lies_on_the_optimiser_s_map(model, tmp_path):
    """Tracking with integrator='implicit', then the recorded activations through ImplicitStep.movement (the
    map TrajectoryProblem optimises) and through replay(): the same states, to the step tolerance's effect
    on positions (≪ 1e-9 m on a 1 cm beam)."""
    task = get_task("upward-bending", model)
    sim = Simulator(model, StepSettings(integrator="implicit"))
    rec = track(sim, task, tmp_path / "run", settings=ControllerSettings(w_a=1e-5), steps=8, progress=False,
                frames=False)
    assert rec.settings["step"]["integrator"] == "implicit"
    d = sim.disc
    imp = ImplicitStep(d, sim.settings.h)
    x0 = np.asarray(rec.positions[0])
    X = [s.x_next for s in imp.movement(x0, np.zeros(d.n), 0.0, [np.asarray(a) for a in rec.activations])]
    np.testing.assert_allclose(np.array(X), np.array(rec.positions[1:]), rtol=0, atol=1e-9)
    states = replay(Simulator(model, discretisation=d), rec)
    np.testing.assert_allclose(np.array([s.x for s in states]), np.array(rec.positions), rtol=0, atol=1e-9)


def test_integrator_settings_are_validated():
    with pytest.raises(ParameterError, match="integrator"):
        StepSettings(integrator="rk4")
    with pytest.raises(ParameterError, match="implicit_tol"):
        StepSettings(integrator="implicit", implicit_tol=0.0)


def test_without_a_linearised_start_the_implicit_step_starts_from_the_state_and_finds_the_same_root(model, rng):
    """Where the linearised step overshoots, the plant's implicit solve starts from the state's (u⁺, −λ) of the
    previous step: it must reach the same root as from the linearised start (both solved to 1e-11 relative;
    compared at 1e-8 of the velocities' size)."""
    sim = Simulator(model, StepSettings(integrator="implicit"))
    a = rng.uniform(0, 0.6, sim.m)
    for _ in range(2):
        sim.step(a)
    ls = sim.linearise(a)
    from_linearised = sim._solve_implicit(ls, ls.solve(ls.rhs(a)), a)
    from_state = sim._solve_implicit(ls, None, a)
    n = sim.disc.n
    np.testing.assert_allclose(from_state[:n], from_linearised[:n], rtol=0,
                               atol=1e-8 * np.abs(from_linearised[:n]).max())
