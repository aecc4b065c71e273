import numpy as np
import pytest

from hydrostat.assembly import Discretisation
from hydrostat.forcelength import blemker_active, evaluate
from hydrostat.step import Simulator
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
