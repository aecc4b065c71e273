"""Markers at material points: located by Newton, and their J_m rows (8 nonzeros) are the interpolation's derivative."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hydrostat.control.targets import Targets
from hydrostat.data.markers import Marker, locate
from hydrostat.errors import ModelError
from hydrostat.fe.mesh import box


def _mesh():
    m = box((0.03, 0.02, 0.02), (3, 2, 2))
    X = m.nodes.copy()
    rng = np.random.default_rng(3)
    inner = ((X > 1e-9) & (X < np.array([0.03, 0.02, 0.02]) - 1e-9)).all(axis=1)
    X[inner] += rng.uniform(-0.002, 0.002, (inner.sum(), 3))
    return type(m)(X, m.elements).check()


MESH = _mesh()
coord = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=80, deadline=None)
@given(e=st.integers(0, MESH.n_elements - 1), xi=st.tuples(coord, coord, coord))
def test_locate_returns_the_natural_coordinates_used_to_make_the_point(e, xi):
    m = Marker("m", e, xi)
    found = locate(MESH, m.position(MESH), "m")
    assert np.allclose(found.position(MESH), m.position(MESH), atol=1e-12)
    if found.element == e:
        assert np.allclose(found.xi, xi, atol=1e-8)
    else:  # on a shared face: the other element's coordinates describe the same point
        assert np.abs(np.asarray(xi)).max() > 1 - 1e-6


def test_marker_rows_match_finite_differences():
    rng = np.random.default_rng(0)
    markers = [Marker(f"m{i}", int(rng.integers(MESH.n_elements)), tuple(rng.uniform(-1, 1, 3))) for i in range(4)]
    support = np.array([m.nodes(MESH) for m in markers])
    coef = np.array([m.weights() for m in markers])
    t = Targets.of_points(MESH.n_nodes + np.arange(4), support, coef, ["xyz", "xz", "y", "xyz"],
                          [m.name for m in markers])
    J = t.matrix(MESH.n_nodes).toarray()
    assert (np.count_nonzero(J, axis=1) == 8).all()
    x = MESH.nodes + rng.normal(0, 1e-3, MESH.nodes.shape)

    def measured(x):
        pos = np.array([m.position(MESH, x) for m in markers])
        return np.concatenate([pos[0], pos[1, [0, 2]], pos[2, [1]], pos[3]])

    assert np.allclose(t.measure(x), measured(x))
    eps = 1e-7
    fd = np.zeros_like(J)
    for k in range(3 * MESH.n_nodes):
        dx = np.zeros(3 * MESH.n_nodes)
        dx[k] = eps
        fd[:, k] = (measured(x + dx.reshape(-1, 3)) - measured(x - dx.reshape(-1, 3))) / (2 * eps)
    assert np.allclose(J, fd, atol=1e-7)
    assert np.allclose(J @ x.ravel(), t.measure(x))


def test_node_targets_are_unchanged():
    t = Targets.of_nodes([3, 5], axes="xz")
    assert t.support is None and list(t.labels) == ["3.x", "3.z", "5.x", "5.z"]
    J = t.matrix(10).toarray()
    assert J[0, 9] == 1 and J[1, 11] == 1 and J[3, 17] == 1 and np.count_nonzero(J) == 4


def test_outside_marker_is_named():
    with pytest.raises(ModelError, match=r"marker tip at \[0\.1, 0\.0, 0\.0\] m is outside the mesh"):
        locate(MESH, [0.1, 0.0, 0.0], "tip")
    with pytest.raises(ModelError, match=r"marker a: natural coordinates"):
        Marker("a", 0, (0.0, 2.0, 0.0))
