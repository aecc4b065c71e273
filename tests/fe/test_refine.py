"""Uniform refinement of a model (hydrostat/fe/refine.py): geometry, mass, boundary, fibres, statics."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.refine import refine_model
from hydrostat.fe.step import Simulator
from problems.beam import beam

L = 0.04


@pytest.fixture(scope="module")
def coarse():
    return beam(length=L, width=0.02, height=0.02, divisions=(4, 2, 2))


@pytest.fixture(scope="module")
def fine(coarse):
    return refine_model(coarse)


def test_volume_and_mass_preserved(coarse, fine):
    assert fine.mesh.n_elements == 8 * coarse.mesh.n_elements
    V0, V1 = coarse.mesh.element_volumes().sum(), fine.mesh.element_volumes().sum()
    assert abs(V1 - V0) <= 1e-12 * V0
    m0, m1 = Discretisation(coarse).nodal_mass.sum(), Discretisation(fine).nodal_mass.sum()
    assert abs(m1 - m0) <= 1e-12 * m0


def test_boundary_fibres_and_sets_carried_along(coarse, fine):
    x = fine.mesh.nodes
    # the fixed face x = 0 is fixed entirely on the refined mesh, and nothing else is
    assert np.array_equal(fine.fixed_nodes, np.flatnonzero(x[:, 0] < 1e-12))
    assert np.array_equal(fine.node_sets["fixed"], fine.fixed_nodes)
    assert np.array_equal(fine.node_sets["tip"], coarse.node_sets["tip"])  # old nodes keep their indices
    assert np.array_equal(x[: coarse.mesh.n_nodes], coarse.mesh.nodes)
    for g0, g1 in zip(coarse.muscles.groups, fine.muscles.groups):
        assert g1.name == g0.name and g1.max_force == g0.max_force and len(g1.fascicles) == len(g0.fascicles)
        for f0, f1 in zip(g0.fascicles, g1.fascicles):
            assert len(f1) == 2 * len(f0) - 1 and np.array_equal(f1[::2], f0)  # a midpoint between each pair
            np.testing.assert_allclose(x[f1[1::2]], 0.5 * (x[f1[:-1:2]] + x[f1[2::2]]), atol=1e-15)
    s0, s1 = coarse.muscles.segments(coarse.mesh), fine.muscles.segments(fine.mesh)
    assert len(s1) == 2 * len(s0)
    assert s1.rest_length.sum() == pytest.approx(s0.rest_length.sum(), rel=1e-12)
    assert fine.exciter_names == coarse.exciter_names


def test_refined_rest_state_is_static(fine):
    sim = Simulator(fine)
    s = sim.step()
    assert np.abs(s.u).max() <= 1e-12
    assert np.abs(s.x - fine.mesh.nodes).max() <= 1e-14


def _tip_displacement(model, node):
    """Small-load (linear) statics of the incompressible beam under its own weight (1 m/s² along −z)."""
    d = Discretisation(model)
    t = d.tissue(model.mesh.nodes)
    A = d.kkt_matrix(np.zeros(d.n), t.K, np.zeros((d.n_segments, 36)), t.dV)
    f = np.zeros((model.mesh.n_nodes, 3))
    f[:, 2] = -d.nodal_mass
    b = np.concatenate([d.reduce(f.ravel()), np.zeros(d.n_constraints)])
    return d.expand(spla.spsolve(A.tocsc(), b)[: d.n]).reshape(-1, 3)[node]


def test_refined_statics_converge(coarse):
    """The tip deflection changes less with each refinement (measured rate ≈ h^1.1 for this Q1-P0 beam)."""
    node = int(np.flatnonzero((np.abs(coarse.mesh.nodes - [L, 0.01, 0.01]) < 1e-12).all(axis=1))[0])
    u = [_tip_displacement(refine_model(coarse, k), node) for k in range(3)]
    changes = [np.abs(u[k + 1] - u[k]).max() for k in range(2)]
    assert changes[1] < 0.6 * changes[0]
    assert changes[1] < 0.05 * np.abs(u[2]).max()


def test_refine_levels_are_checked(coarse):
    from hydrostat.validate import ParameterError

    assert refine_model(coarse, 0) is coarse
    with pytest.raises(ParameterError):
        refine_model(coarse, -1)
