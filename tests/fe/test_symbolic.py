"""The numeric step is one Newton iteration on the symbolic implicit residual."""
import casadi as ca
import numpy as np
import pytest

from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.fe.symbolic import step_residual
from problems.beam import beam


@pytest.fixture(scope="module")
def moving_beam():
    model = beam(divisions=(6, 2, 2), longitudinal_force=0.05, mass="lumped")
    sim = Simulator(model, StepSettings(fibre_stiffness="exact"))
    for _ in range(3):
        sim.step(np.r_[1.0, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0])
    return sim


def _jacobian_and_residual(sim, a, f_ext):
    d = sim.disc
    R = step_residual(d, sim.settings.h)
    q, u = d.reduce(sim.state.x.ravel()), d.reduce(sim.state.u.ravel())
    un, lm = ca.MX.sym("un", d.n), ca.MX.sym("lm", d.n_constraints)
    Ru, Rl = R(q, u, un, lm, a, d.reduce(f_ext))
    r = ca.vertcat(Ru, Rl)
    F = ca.Function("F", [un, lm], [ca.jacobian(r, ca.vertcat(un, lm)), r])
    J, r0 = F(np.zeros(d.n), np.zeros(d.n_constraints))
    return J.sparse(), np.asarray(r0).ravel()


@pytest.mark.parametrize("mass", ["lumped", "consistent"])
def test_step_matrix_and_rhs_equal_ad_of_residual(moving_beam, mass, rng):
    sim = moving_beam
    if mass == "consistent":
        model = beam(divisions=(6, 2, 2), longitudinal_force=0.05, mass="consistent")
        s2 = Simulator(model, StepSettings(fibre_stiffness="exact"))
        s2.state = sim.state.copy()
        sim = s2
    a = rng.uniform(0, 1, sim.m)
    f_ext = 1e-3 * rng.standard_normal(3 * sim.disc.n_nodes)
    ls = sim.linearise(a, f_ext=f_ext)
    J, r0 = _jacobian_and_residual(sim, a, f_ext)
    n = sim.disc.n
    K = ls.matrix.tolil()
    K[:, n:] *= -1  # the symmetric form stores −λ; SPEC's form is [M̂ −Gᵀ; G 0]
    K = K.tocsc()
    assert abs(J - K).max() <= 1e-12 * abs(K).max()
    rhs = ls.rhs(a)
    np.testing.assert_allclose(-r0, rhs, rtol=0, atol=1e-12 * np.abs(rhs).max())


def test_newton_step_from_zero_reproduces_numeric_step(moving_beam):
    sim = moving_beam
    a = np.r_[0.5, 0.2, 0.0, 0.0, 0.0, 0.1, 0.0]
    ls = sim.linearise(a)
    sol = ls.solve(ls.rhs(a))
    J, r0 = _jacobian_and_residual(sim, a, np.zeros(3 * sim.disc.n_nodes))
    import scipy.sparse.linalg as spla

    newton = spla.spsolve(J.tocsc(), -r0)
    n = sim.disc.n
    np.testing.assert_allclose(newton[:n], sol[:n], rtol=0, atol=1e-9 * np.abs(sol[:n]).max())
    np.testing.assert_allclose(newton[n:], -sol[n:], rtol=0, atol=1e-9 * np.abs(sol[n:]).max())
