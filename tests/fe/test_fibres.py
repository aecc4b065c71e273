import numpy as np

from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.forcelength import blemker_active, evaluate
from hydrostat.fe.step import Simulator
from problems.beam import beam


def test_blemker_check_values():
    np.testing.assert_allclose(evaluate(blemker_active, [0.5, 0.8, 1.0]), [0.09, 0.84, 1.0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(evaluate(blemker_active, [0.3, 0.4, 1.6, 2.0]), 0.0, atol=0)
    # continuous at the joins 0.6 and 1.4
    r = np.array([0.6 - 1e-12, 0.6 + 1e-12, 1.4 - 1e-12, 1.4 + 1e-12])
    v = evaluate(blemker_active, r)
    assert abs(v[0] - v[1]) < 1e-10 and abs(v[2] - v[3]) < 1e-10


def test_activation_force_matrix_equals_summed_fibre_forces(rng):
    model = beam(divisions=(6, 2, 2))
    d = Discretisation(model)
    x = model.mesh.nodes + 5e-4 * rng.standard_normal(model.mesh.nodes.shape)
    fib = d.fibres(x)
    A = d.activation_force_matrix(fib)
    a = rng.uniform(0, 1, d.m)
    direct = d.fibre_force(fib, a)  # Σ_s F_max,s a_s f_L(l_s/l_opt) n_s, passive off
    np.testing.assert_allclose(A @ a, direct, rtol=0, atol=1e-12 * np.abs(direct).max())
    # each column is the exciter at a_j = 1: the sum over its segments' end forces is zero (internal)
    np.testing.assert_allclose(A.reshape(-1, 3, d.m).sum(axis=0), 0.0, atol=1e-12 * np.abs(A).max())


def _tip_motion(exciters, steps=30):
    model = beam(divisions=(8, 2, 2), longitudinal_force=0.1)
    sim = Simulator(model)
    a = np.zeros(sim.m)
    for name in exciters:
        a[model.exciter_names.index(name)] = 1.0
    for _ in range(steps):
        sim.step(a)
    tip = model.node_sets["tip"]
    return (sim.state.x[tip] - model.mesh.nodes[tip]).mean(axis=0)


def test_beam_bends_towards_active_side():
    up = _tip_motion(["UL_L", "UL_R"])
    assert up[2] > 1e-3 and abs(up[1]) < 1e-9 * 1e3 * abs(up[2])  # symmetric: no sideways motion
    down = _tip_motion(["LL_L", "LL_R"])
    assert down[2] < -1e-3
    left = _tip_motion(["UL_L", "LL_L"])
    assert left[1] > 1e-3 and abs(left[2]) < 1e-3 * abs(left[1])


def test_nonnegative_fibre_stiffness_drops_exactly_the_falling_limb_axial_part(rng):
    """StepSettings(fibre_stiffness='nonnegative'): segments with f_L' < 0 lose
    their negative axial stiffness F_max a f_L'/l_opt n nᵀ (then exactly zero
    axial stiffness); segments on the rising limb keep the exact block."""
    from hydrostat.fe.forcelength import blemker_active_slope

    model = beam(divisions=(4, 2, 2))
    d = Discretisation(model)
    x = model.mesh.nodes.copy()
    x[:, 0] *= rng.uniform(0.7, 1.3)  # stretch or shorten the longitudinal fibres
    x += 2e-4 * rng.standard_normal(x.shape)
    fib = d.fibres(x)
    a = rng.uniform(0.2, 1.0, d.m)
    exact = d.fibre_stiffness_blocks(fib, a).reshape(-1, 6, 6)
    clamped = d.fibre_stiffness_blocks(fib, a, nonnegative=True).reshape(-1, 6, 6)
    r = fib.length / d.segments.rest_length
    falling = blemker_active_slope(r) < 0
    assert falling.any() and (~falling).any()
    np.testing.assert_array_equal(clamped[~falling], exact[~falling])
    n = fib.direction
    ax = np.concatenate([n, -n], axis=1)  # the axial mode of each segment
    k_axial = np.einsum("si,sij,sj->s", ax, clamped, ax)
    assert np.abs(k_axial[falling]).max() < 1e-9 * np.abs(exact).max()
    # what was dropped is a rank-one, positive semi-definite correction
    diff = clamped[falling] - exact[falling]
    eig = np.linalg.eigvalsh(0.5 * (diff + diff.transpose(0, 2, 1)))
    assert eig.min() > -1e-9 * np.abs(diff).max() and (np.sum(eig > 1e-9 * np.abs(diff).max(), axis=1) == 1).all()
    # the slope itself against central differences of f_L
    rr = np.array([0.45, 0.7, 0.95, 1.05, 1.3, 1.5])
    fd = (evaluate(blemker_active, rr + 1e-6) - evaluate(blemker_active, rr - 1e-6)) / 2e-6
    np.testing.assert_allclose(blemker_active_slope(rr), fd, rtol=0, atol=1e-6)
