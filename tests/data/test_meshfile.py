"""Hex meshes through meshio: Gmsh, Abaqus and VTU read with the corner order intact; tets/wedges refused."""
from __future__ import annotations

import meshio
import numpy as np
import pytest

from hydrostat.data.errors import DataFileError
from hydrostat.data.meshfile import read_mesh, write_mesh
from hydrostat.fe.mesh import box


@pytest.fixture
def mesh():
    m = box((0.03, 0.02, 0.01), (3, 2, 1))
    X = m.nodes.copy()
    X[:, 2] += 0.1 * X[:, 0] * X[:, 1] / 0.03  # not a box: volumes differ per element
    return type(m)(X, m.elements)


@pytest.mark.parametrize("ext, kw", [("vtu", {}), ("msh", {"file_format": "gmsh22", "binary": False}),
                                     ("msh", {"file_format": "gmsh", "binary": True}), ("inp", {})])
def test_formats_keep_the_corner_order(tmp_path, mesh, ext, kw):
    path = tmp_path / f"m.{ext}"
    cells = [("hexahedron", mesh.elements)]
    cell_data = {"gmsh:physical": [np.arange(mesh.n_elements) % 2 + 1],
                 "gmsh:geometrical": [np.ones(mesh.n_elements, dtype=int)]} if ext == "msh" else {}
    meshio.write_points_cells(path, mesh.nodes, cells, cell_data=cell_data, **kw)
    mf = read_mesh(path)
    assert np.array_equal(mf.mesh.elements, mesh.elements)
    assert np.allclose(mf.mesh.nodes, mesh.nodes)
    assert np.allclose(mf.mesh.element_volumes(), mesh.element_volumes())
    assert (mf.mesh.jacobian_determinants(np.zeros((1, 3))) > 0).all()
    assert mf.turned == 0
    if kw.get("file_format") == "gmsh22":  # (meshio's Gmsh 4 writer keeps tags only with physical names)
        assert np.array_equal(mf.cell_data["gmsh:physical"], np.arange(mesh.n_elements) % 2 + 1)


def test_clockwise_numbering_is_turned(tmp_path, mesh):
    flipped = mesh.elements[:, [0, 3, 2, 1, 4, 7, 6, 5]]
    meshio.write_points_cells(tmp_path / "m.vtu", mesh.nodes, [("hexahedron", flipped)])
    mf = read_mesh(tmp_path / "m.vtu")
    assert mf.turned == mesh.n_elements
    assert np.allclose(mf.mesh.element_volumes(), mesh.element_volumes())


def test_sets_from_abaqus_and_labels_from_vtu(tmp_path, mesh):
    m = meshio.Mesh(mesh.nodes, [("hexahedron", mesh.elements)], point_sets={"ROOT": np.array([0, 4, 8])},
                    cell_sets={"FRONT": [np.array([0, 1])]})
    m.write(tmp_path / "m.inp")
    mf = read_mesh(tmp_path / "m.inp")
    assert np.array_equal(mf.node_sets["ROOT"], [0, 4, 8])
    assert np.array_equal(mf.element_sets["FRONT"], [0, 1])
    labelled = type(mesh)(mesh.nodes, mesh.elements, node_labels=np.arange(mesh.n_nodes) + 1,
                          element_labels=np.arange(mesh.n_elements) + 100)
    write_mesh(tmp_path / "l.vtu", labelled)
    back = read_mesh(tmp_path / "l.vtu").mesh
    assert np.array_equal(back.node_labels, labelled.node_labels)
    assert np.array_equal(back.element_labels, labelled.element_labels)


@pytest.mark.parametrize("cell, n, word", [("tetra", 4, "tetrahedra lock under incompressibility"),
                                           ("wedge", 6, "wedges .* lock under incompressibility"),
                                           ("hexahedron20", 20, "quadratic hexahedra")])
def test_other_volume_cells_are_refused_with_the_reason(tmp_path, cell, n, word):
    pts = np.random.default_rng(1).random((n, 3))
    meshio.write_points_cells(tmp_path / "m.vtu", pts, [(cell, np.arange(n)[None])])
    with pytest.raises(DataFileError, match=rf"m\.vtu: the mesh has 1 {cell} cells: {word}.*SPEC §1"):
        read_mesh(tmp_path / "m.vtu")


def test_unreadable_and_missing_files(tmp_path):
    (tmp_path / "bad.vtu").write_text("<VTKFile>not really")
    with pytest.raises(DataFileError, match=r"bad\.vtu: meshio cannot read this mesh file"):
        read_mesh(tmp_path / "bad.vtu")
    with pytest.raises(DataFileError, match=r"none\.msh: mesh file does not exist"):
        read_mesh(tmp_path / "none.msh")
    meshio.write_points_cells(tmp_path / "q.vtu", np.random.default_rng(0).random((4, 3)), [("quad", [[0, 1, 2, 3]])])
    with pytest.raises(DataFileError, match=r"no 8-node hexahedra \(it has: quad\)"):
        read_mesh(tmp_path / "q.vtu")
