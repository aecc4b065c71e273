import numpy as np
import pytest
import scipy.linalg as sla

from hydrostat.fe.kernels import Incompressibility
from hydrostat.fe.model import RayleighDamping
from hydrostat.fe.static import solve_static
from hydrostat.fe.step import Simulator, StepSettings
from problems.beam import beam


def _vibrating(h_factor, damping=RayleighDamping(0.0, 0.0)):
    """Cantilever in its first mode (soft incompressibility, tiny amplitude: linear)."""
    model = beam(divisions=(6, 2, 2), incompressibility=Incompressibility(hard=False), damping=damping)
    sim = Simulator(model)
    d = sim.disc
    K = d.stiffness_matrix(d.tissue(model.mesh.nodes).K).toarray()
    w2, phi = sla.eigh(K, d.M.toarray())
    omega = np.sqrt(w2[0])
    sim = sim.with_settings(h=h_factor / omega)
    sim.state.u = d.expand(1e-4 * phi[:, 0] / np.abs(phi[:, 0]).max()).reshape(-1, 3)
    return sim, omega


def _energy(sim):
    return sim.kinetic_energy() + sim.strain_energy()


def test_undamped_energy_drift_is_backward_eulers():
    """Backward Euler loses a factor 1/(1 + ω²h²) of a mode's energy per step:
    per period T the drift is 1 − (1 + ω²h²)^(−T/h) ≈ 2π ωh (18 % at ωh = 0.03,
    the tongue's first mode at h = 10 ms is of that order). Measured on the
    beam's first mode it must match the closed form, and vanish at rate 1 in h."""
    drifts, expect = [], []
    for wh in (0.04, 0.02, 0.01):
        sim, omega = _vibrating(wh)
        steps = int(round(2 * np.pi / wh))  # one period
        E0 = _energy(sim)
        for _ in range(steps):
            sim.step()
        drift = 1 - _energy(sim) / E0
        expected = 1 - (1 + wh**2) ** (-steps)
        assert drift == pytest.approx(expected, rel=2e-3)
        drifts.append(drift)
        expect.append(expected)
    # first order in h: the log–log slope tends to 1 (0.93 over this range, as the closed form's)
    slope = np.polyfit(np.log([0.04, 0.02, 0.01]), np.log(drifts), 1)[0]
    assert slope == pytest.approx(np.polyfit(np.log([0.04, 0.02, 0.01]), np.log(expect), 1)[0], abs=0.01)
    assert 0.9 < slope <= 1.0


def test_damping_makes_energy_decay_faster():
    sim0, _ = _vibrating(0.02)
    sim1, _ = _vibrating(0.02, RayleighDamping(40.0, 0.03))
    E0, E1 = [_energy(sim0)], [_energy(sim1)]
    for _ in range(100):
        sim0.step(), sim1.step()
        E0.append(_energy(sim0)), E1.append(_energy(sim1))
    assert (np.diff(E1) < 0).all()
    assert E1[-1] < 0.5 * E0[-1]


def test_static_load_converges_to_quasi_static_equilibrium():
    """A tip load held constant: the damped step comes to rest where Newton's
    static solve (exact AD Jacobian, no time stepping) puts it."""
    model = beam(divisions=(6, 2, 2))
    sim = Simulator(model, StepSettings(h=0.01))
    tip = model.node_sets["tip"]
    f_ext = np.zeros((model.mesh.n_nodes, 3))
    f_ext[tip, 2] = 2e-3 / len(tip)  # 2 mN upwards, spread over the tip face
    for _ in range(400):
        sim.step(f_ext=f_ext.ravel())
    ref = solve_static(sim.disc, f_ext=f_ext.ravel())
    disp = ref.x[tip] - model.mesh.nodes[tip]
    assert np.abs(disp[:, 2]).mean() > 1e-3  # a real deflection, not the linear regime
    err = np.abs(sim.state.x - ref.x).max() / np.abs(disp).max()
    assert err < 1e-6
    assert np.abs(sim.state.u).max() < 1e-6


@pytest.mark.parametrize("P1, P2, name", [(-5.0, 6.6, "P1"), (0.05, -6.6, "P2"), (0.05, 0.0, "P2"),
                                          (float("nan"), 6.6, "P1")])
def test_passive_fibre_parameters_that_push_or_switch_off_are_refused(P1, P2, name):
    from hydrostat.fe.forcelength import PassiveExponential
    from hydrostat.validate import ParameterError

    with pytest.raises(ParameterError, match=f"PassiveExponential.{name}"):
        PassiveExponential(P1, P2)
