import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hydrostat.errors import MeshError
from hydrostat.fe.mesh import HexMesh, box, refine


def test_box_counts_volume_and_surface():
    m = box((0.07, 0.05, 0.04), (7, 5, 4))
    assert m.n_nodes == 8 * 6 * 5 and m.n_elements == 140
    assert np.isclose(m.element_volumes().sum(), 0.07 * 0.05 * 0.04, rtol=1e-12)
    faces, owner = m.surface_faces()
    assert len(faces) == 2 * (7 * 5 + 5 * 4 + 7 * 4)
    # outward orientation: face normals point away from the owning element's centre
    x = m.nodes
    n = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 3]] - x[faces[:, 0]])
    d = x[faces].mean(axis=1) - x[m.elements[owner]].mean(axis=1)
    assert (np.einsum("ij,ij->i", n, d) > 0).all()
    m.check()


def test_refine_preserves_geometry_and_shares_nodes(rng):
    m = box((1.0, 2.0, 3.0), (2, 3, 4))
    X = m.nodes + 0.05 * rng.standard_normal(m.nodes.shape)
    m = HexMesh(X, m.elements).check()
    f, parent = refine(m)
    f.check()
    assert f.n_elements == 8 * m.n_elements
    # a structured box refines to the box with doubled divisions: same node count
    assert f.n_nodes == 5 * 7 * 9
    assert np.allclose(f.nodes[: m.n_nodes], m.nodes, atol=0)
    np.testing.assert_allclose(np.bincount(parent, f.element_volumes()), m.element_volumes(), rtol=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=9, max_size=9), st.integers(1, 3))
def test_refine_of_affine_box_keeps_volume(vals, n):
    A = np.eye(3) + np.reshape(vals, (3, 3)) * 0.5
    if np.linalg.det(A) < 0.2:
        return
    m = box((1, 1, 1), (n, n, n))
    m = HexMesh(m.nodes @ A.T, m.elements)
    f, _ = refine(m)
    assert np.isclose(f.element_volumes().sum(), np.linalg.det(A), rtol=1e-12)


def test_inverted_element_is_named():
    m = box((1, 1, 1), (2, 1, 1))
    E = m.elements.copy()
    E[1] = E[1][[4, 5, 6, 7, 0, 1, 2, 3]]  # top and bottom swapped: inside out
    with pytest.raises(MeshError, match=r"element 1 is inverted"):
        HexMesh(m.nodes, E).check()


def test_degenerate_element_is_named():
    m = box((1, 1, 1), (1, 1, 2))
    X = m.nodes.copy()
    top = X[:, 2] > 0.75
    X[top, 2] = 0.5  # the upper element collapses to zero height
    with pytest.raises(MeshError, match=r"element 1 is degenerate"):
        HexMesh(X, m.elements).check()


def test_bad_node_index_and_labels():
    m = box((1, 1, 1), (1, 1, 1))
    E = m.elements.copy()
    E[0, 3] = 99
    with pytest.raises(MeshError, match=r"element 0 \(id 17\) refers to node index 99"):
        HexMesh(m.nodes, E, element_labels=np.array([17]))
    X = m.nodes.copy()
    X[2, 1] = np.nan
    with pytest.raises(MeshError, match="node 2 has a non-finite"):
        HexMesh(X, m.elements)
