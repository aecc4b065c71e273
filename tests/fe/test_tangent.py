"""Stiffness blocks against central differences of the assembled forces."""
import numpy as np
import pytest

from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.kernels import Incompressibility
from hydrostat.fe.model import Model
from hydrostat.fe.muscles import MuscleGroup, MuscleSystem

from conftest import distorted_patch


def _fd_check(force, K, x0, free, rng, eps):
    v = rng.standard_normal(len(free))
    xp, xm = x0.ravel().copy(), x0.ravel().copy()
    xp[free] += eps * v
    xm[free] -= eps * v
    fd = (force(xp.reshape(-1, 3)) - force(xm.reshape(-1, 3)))[free] / (2 * eps)
    return np.abs(-K @ v - fd).max() / np.abs(fd).max()


@pytest.mark.parametrize("formulation", ["mixed", "displacement"])
def test_tissue_tangent_matches_central_differences(formulation, rng):
    mesh = distorted_patch(rng, 2, 0.02)
    model = Model(mesh, incompressibility=Incompressibility(bulk_modulus=2e4, formulation=formulation),
                  fixed_nodes=np.flatnonzero(mesh.nodes[:, 2] < 1e-12))
    d = Discretisation(model)
    x = mesh.nodes + 2e-3 * rng.standard_normal(mesh.nodes.shape)  # a large, non-affine deformation
    K = d.stiffness_matrix(d.tissue(x).K)
    # central differences: truncation O(ε²), round-off O(1e-16/ε): ε = 1e-6 m balances near 1e-9
    err = _fd_check(lambda y: d.tissue(y).f, K, x, d.free_dofs_full, rng, 1e-6)
    assert err < 1e-6


def test_fibre_tangent_matches_central_differences(rng):
    mesh = distorted_patch(rng, 2, 0.02)
    X = mesh.nodes
    chains = [np.array([0, 1, 2]), np.array([3, 13, 23])]
    model = Model(mesh, muscles=MuscleSystem([MuscleGroup("A", chains, 3.0)]),
                  passive_fibres=__import__("hydrostat.fe.forcelength", fromlist=["x"]).PassiveExponential(0.05, 6.6))
    d = Discretisation(model)
    x = X.copy()
    x[[2, 23]] += 0.004  # stretch into the descending limb and the passive range
    x[1] += (0.002, 0.001, 0.0)
    x[3] -= 0.001
    a = np.array([0.7])
    fib = d.fibres(x)
    # f_L has kinks at r = 0.6, 1.4 and f_P at r = 1: keep central differences off them
    r = fib.length / d.segments.rest_length
    assert np.abs(r[:, None] - np.array([0.4, 0.6, 1.0, 1.4, 1.6])).min() > 1e-3
    K = d.stiffness_matrix(np.zeros((d.n_elements, 576)), d.fibre_stiffness_blocks(fib, a))
    err = _fd_check(lambda y: d.fibre_force(d.fibres(y), a), K, x, d.free_dofs_full, rng, 1e-7)
    assert err < 1e-6
