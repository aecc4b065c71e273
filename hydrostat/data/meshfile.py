"""Hexahedral meshes from any format meshio reads (VTU, Gmsh .msh, Abaqus .inp, …).

meshio's ``hexahedron`` corner order is VTK's: nodes 0–3 one face
counter-clockwise seen from the outside-opposite side, nodes 4–7 the face
above them, i.e. the same as ANSYS/ArtiSynth's order used by
:class:`~hydrostat.fe.mesh.HexMesh` (Gmsh and Abaqus C3D8 hexes are mapped to
it by meshio); so connectivity is taken as it is. Files that number the
bottom face clockwise give elements with negative Jacobians everywhere: such
an element is turned (corners 1↔3 and 5↔7 swapped, which keeps it the same
solid) and the count is reported in :attr:`MeshFile.turned`. An element whose
Jacobian changes sign inside is refused by :meth:`HexMesh.check`.

Only 8-node hexahedra are accepted as volume cells. Tetrahedra, wedges and
pyramids are refused because they lock under incompressibility (SPEC §1:
the tissue is held at constant volume, and a tet mesh has too few
deformation modes left once every element's volume is fixed); quadratic
hexes (20/27 nodes) because the element is trilinear. Lower-dimensional
cells (vertices, lines, triangles, quads — e.g. Gmsh physical surfaces) are
not part of the body; they only contribute node sets.

Sets found in the file:

* node sets: meshio ``point_sets`` (Abaqus ``*NSET``) and the nodes of every
  ``cell_sets`` entry that selects lower-dimensional cells (Gmsh physical
  surfaces and lines);
* element sets: ``cell_sets`` entries on the hexahedra (Abaqus ``*ELSET``,
  Gmsh physical volumes);
* cell data on the hexahedra (``gmsh:physical``, FEBio/VTK material ids,
  fibre directions): :attr:`MeshFile.cell_data`, element-indexed.

Element index e is the position of the hex among all hexahedron blocks of the
file, in file order.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MeshError
from ..fe import element as hex8
from ..fe.mesh import HexMesh
from .errors import DataFileError

#: cells that make up the body
VOLUME_CELL = "hexahedron"
#: refused volume cells and why
REFUSED = {
    "tetra": "tetrahedra lock under incompressibility (SPEC §1); mesh the body with 8-node hexahedra",
    "tetra10": "tetrahedra lock under incompressibility (SPEC §1); mesh the body with 8-node hexahedra",
    "wedge": "wedges (prisms) lock under incompressibility like tetrahedra (SPEC §1); use 8-node hexahedra",
    "wedge15": "wedges (prisms) lock under incompressibility like tetrahedra (SPEC §1); use 8-node hexahedra",
    "pyramid": "pyramids lock under incompressibility like tetrahedra (SPEC §1); use 8-node hexahedra",
    "pyramid13": "pyramids lock under incompressibility like tetrahedra (SPEC §1); use 8-node hexahedra",
    "hexahedron20": "quadratic hexahedra are not supported: the element is the 8-node trilinear hex (SPEC §1)",
    "hexahedron24": "quadratic hexahedra are not supported: the element is the 8-node trilinear hex (SPEC §1)",
    "hexahedron27": "quadratic hexahedra are not supported: the element is the 8-node trilinear hex (SPEC §1)",
}
#: point data / cell data names under which :func:`write_mesh` keeps node and element labels
NODE_LABELS, ELEMENT_LABELS = "hydrostat:node_label", "hydrostat:element_label"
#: ANSYS corner order with the orientation reversed (same solid)
_TURN = np.array([0, 3, 2, 1, 4, 7, 6, 5])


@dataclass
class MeshFile:
    """What a mesh file holds, as the model file uses it."""

    path: Path
    mesh: HexMesh
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)
    element_sets: dict[str, np.ndarray] = field(default_factory=dict)
    cell_data: dict[str, np.ndarray] = field(default_factory=dict)
    """Hex-indexed cell data, (e,) or (e, c)."""
    point_data: dict[str, np.ndarray] = field(default_factory=dict)
    turned: int = 0
    """Number of elements that were numbered with the opposite orientation and turned."""
    node_map: np.ndarray | None = None
    """After :meth:`drop_orphans`: the new index of each node of the file (−1: dropped); else None."""

    @property
    def n_file_nodes(self) -> int:
        """Nodes in the file's own numbering (the one a model file's index lists use)."""
        return self.mesh.n_nodes if self.node_map is None else len(self.node_map)

    @property
    def dropped(self) -> np.ndarray:
        """File indices of the nodes :meth:`drop_orphans` removed (empty if none or not called)."""
        return np.zeros(0, np.int64) if self.node_map is None else np.flatnonzero(self.node_map < 0)

    def drop_orphans(self) -> "MeshFile":
        """This mesh without the nodes that belong to no element (e.g. Gmsh geometry points).

        The kept nodes stay in file order, numbered 0 … n'−1: new = cumsum(kept) − 1, so
        elements are ``node_map[elements]``; node sets keep their kept members (renumbered), point
        data and node labels their kept rows. Element numbering, element sets and cell data do
        not change.
        """
        keep = self.mesh.nodes_in_elements()
        new = np.where(keep, np.cumsum(keep) - 1, -1).astype(np.int64)
        labels = self.mesh.node_labels
        mesh = HexMesh(self.mesh.nodes[keep], new[self.mesh.elements],
                       node_labels=None if labels is None else np.asarray(labels)[keep],
                       element_labels=self.mesh.element_labels)
        sets = {k: new[v][new[v] >= 0] for k, v in self.node_sets.items()}
        pdata = {k: np.asarray(v)[keep] for k, v in self.point_data.items()}
        return MeshFile(self.path, mesh, sets, self.element_sets, self.cell_data, pdata, self.turned, new)


def read_mesh(path: str | Path) -> MeshFile:
    """Read a hexahedral mesh with meshio; refuse what the solver cannot use, naming the file."""
    import meshio

    path = Path(path)
    if not path.is_file():
        raise DataFileError(path, None, "mesh file does not exist")
    try:
        m = meshio.read(path)
    except (Exception, SystemExit) as exc:  # meshio raises many types, and exits on some unreadable files
        raise DataFileError(path, None, f"meshio cannot read this mesh file ({type(exc).__name__}"
                                     f"{': ' + str(exc) if str(exc) and not isinstance(exc, SystemExit) else ''})") from exc
    for block in m.cells:
        if block.type in REFUSED:
            raise DataFileError(path, None, f"the mesh has {len(block.data)} {block.type} cells: {REFUSED[block.type]}")
    hex_blocks = [i for i, b in enumerate(m.cells) if b.type == VOLUME_CELL]
    if not hex_blocks:
        kinds = ", ".join(sorted({b.type for b in m.cells})) or "no cells"
        raise DataFileError(path, None, f"the mesh has no 8-node hexahedra (it has: {kinds})")
    offsets, start = {}, 0
    for i in hex_blocks:
        offsets[i] = start
        start += len(m.cells[i].data)
    elements = np.vstack([m.cells[i].data for i in hex_blocks]).astype(np.int64)
    nodes = np.asarray(m.points, dtype=float)
    if nodes.ndim != 2 or nodes.shape[1] not in (2, 3):
        raise DataFileError(path, None, f"points have shape {nodes.shape}, expected (n, 3)")
    if nodes.shape[1] == 2:
        raise DataFileError(path, None, "the mesh is 2-D; a hexahedral body needs 3-D points")
    cell_data = {}
    for name, blocks in m.cell_data.items():
        if name == ELEMENT_LABELS:
            continue
        parts = [np.asarray(blocks[i]) for i in hex_blocks]
        try:
            cell_data[name] = np.concatenate(parts, axis=0)
        except ValueError:
            continue  # differently shaped per block: not usable as one field
    node_labels = np.asarray(m.point_data[NODE_LABELS]).astype(np.int64) if NODE_LABELS in m.point_data else None
    element_labels = None
    if ELEMENT_LABELS in m.cell_data:
        element_labels = np.concatenate([np.asarray(m.cell_data[ELEMENT_LABELS][i]) for i in hex_blocks]).astype(
            np.int64)
    point_data = {k: np.asarray(v) for k, v in m.point_data.items() if k != NODE_LABELS}
    try:
        raw = HexMesh(nodes, elements, node_labels=node_labels, element_labels=element_labels)
    except MeshError as exc:
        raise DataFileError(path, None, str(exc)) from exc
    turned = _turn_left_handed(raw)
    mesh = HexMesh(nodes, np.where(turned[:, None], raw.elements[:, _TURN], raw.elements),
                   node_labels=node_labels, element_labels=element_labels)
    try:
        mesh.check()
    except MeshError as exc:
        raise DataFileError(path, None, str(exc)) from exc
    node_sets = {str(k): np.unique(np.asarray(v, dtype=np.int64)) for k, v in getattr(m, "point_sets", {}).items()}
    element_sets = {}
    for name, per_block in m.cell_sets.items():
        hexes, others = [], []
        for i, idx in enumerate(per_block):
            idx = np.asarray(idx, dtype=np.int64).ravel() if idx is not None else np.zeros(0, dtype=np.int64)
            if not len(idx):
                continue
            if i in offsets:
                hexes.append(offsets[i] + idx)
            else:
                others.append(np.asarray(m.cells[i].data)[idx].ravel())
        if hexes:
            element_sets[str(name)] = np.unique(np.concatenate(hexes))
        if others:
            pts = np.unique(np.concatenate(others).astype(np.int64))
            node_sets[str(name)] = np.union1d(node_sets.get(str(name), np.zeros(0, np.int64)), pts)
    return MeshFile(path, mesh, node_sets, element_sets, cell_data, point_data, int(turned.sum()))


def _turn_left_handed(mesh: HexMesh) -> np.ndarray:
    """Mask of elements whose Jacobian is negative at every corner and Gauss point."""
    xi = np.vstack([hex8.gauss_points()[0], hex8.CORNERS])
    det = mesh.jacobian_determinants(xi)
    return (det < 0).all(axis=1)


def write_mesh(path: str | Path, mesh: HexMesh, cell_data: dict[str, np.ndarray] | None = None,
               point_data: dict[str, np.ndarray] | None = None, file_format: str | None = None) -> Path:
    """Write ``mesh`` with meshio (format from the suffix unless ``file_format``); node and
    element labels, if any, go along as point/cell data so that :func:`read_mesh` restores them."""
    import meshio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pdata = dict(point_data or {})
    cdata = {k: [np.asarray(v)] for k, v in (cell_data or {}).items()}
    if mesh.node_labels is not None:
        pdata[NODE_LABELS] = np.asarray(mesh.node_labels, dtype=np.int64)
    if mesh.element_labels is not None:
        cdata[ELEMENT_LABELS] = [np.asarray(mesh.element_labels, dtype=np.int64)]
    out = meshio.Mesh(mesh.nodes, [(VOLUME_CELL, mesh.elements)], point_data=pdata, cell_data=cdata)
    out.write(path, file_format=file_format)
    return path
