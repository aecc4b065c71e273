"""Hexahedral meshes: storage, generation, refinement, geometry and checks."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import element as hex8
from ..errors import MeshError

#: relative threshold under which a Jacobian counts as degenerate: det J is
#: compared with the cube of the element's mean edge length
DEGENERATE_RTOL = 1e-8


@dataclass(frozen=True)
class HexMesh:
    """Nodes (n, 3) in metres and 8-node hexahedra (e, 8) in ANSYS corner order.

    ``labels`` optionally carries an external id per node and per element
    (e.g. the ANSYS ids of an imported file) so that errors can name them.
    """

    nodes: np.ndarray
    elements: np.ndarray
    node_labels: np.ndarray | None = field(default=None, repr=False)
    element_labels: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        nodes = np.ascontiguousarray(self.nodes, dtype=float)
        elements = np.ascontiguousarray(self.elements, dtype=np.int64)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "elements", elements)
        if nodes.ndim != 2 or nodes.shape[1] != 3:
            raise MeshError(f"nodes must have shape (n, 3), got {nodes.shape}")
        if elements.ndim != 2 or elements.shape[1] != 8:
            raise MeshError(f"elements must have shape (e, 8), got {elements.shape}")
        for what, labels, n in (("node", self.node_labels, len(nodes)), ("element", self.element_labels,
                                                                          len(elements))):
            if labels is not None and len(labels) != n:
                raise MeshError(f"{len(labels)} {what} labels for {n} {what}s")
        bad = ~np.isfinite(nodes).all(axis=1)
        if bad.any():
            raise MeshError(f"node {self.node_name(int(np.flatnonzero(bad)[0]))} has a non-finite coordinate")
        out = (elements < 0) | (elements >= len(nodes))
        if out.any():
            e = int(np.flatnonzero(out.any(axis=1))[0])
            raise MeshError(
                f"element {self.element_name(e)} refers to node index {int(elements[e][out[e]][0])}, "
                f"but the mesh has nodes 0…{len(nodes) - 1}"
            )
        s = np.sort(elements, axis=1)
        rep = (s[:, 1:] == s[:, :-1]).any(axis=1)
        if rep.any():
            e = int(np.flatnonzero(rep)[0])
            raise MeshError(f"element {self.element_name(e)} repeats a node: {elements[e].tolist()}")

    # -- naming ---------------------------------------------------------------
    def node_name(self, i: int) -> str:
        if self.node_labels is not None:
            return f"{i} (id {self.node_labels[i]})"
        return str(i)

    def element_name(self, e: int) -> str:
        if self.element_labels is not None:
            return f"{e} (id {self.element_labels[e]})"
        return str(e)

    # -- sizes ----------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_elements(self) -> int:
        return len(self.elements)

    # -- geometry -------------------------------------------------------------
    def jacobians(self, xi: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """Jacobian matrices ∂x/∂ξ (e, p, 3, 3) at natural points ``xi`` (p, 3)."""
        x = self.nodes if x is None else x
        dN = hex8.shape_gradients(xi)  # (p, 8, 3)
        # J[e, p, i, k] = Σ_a x[e, a, i] dN[p, a, k], as one BLAS product (einsum does not use BLAS here)
        xe = x[self.elements].transpose(0, 2, 1).reshape(-1, 8)  # (e·3, 8)
        J = (xe @ dN.transpose(1, 0, 2).reshape(8, -1)).reshape(len(self.elements), 3, len(xi), 3)
        return J.transpose(0, 2, 1, 3)

    def jacobian_determinants(self, xi: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """det ∂x/∂ξ (e, p) at natural points ``xi``, by the closed-form 3×3 determinant."""
        return det3(self.jacobians(xi, x))

    def element_volumes(self, x: np.ndarray | None = None) -> np.ndarray:
        """V_e = Σ_q w_q det J(ξ_q), exact for trilinear hexes."""
        xi, w = hex8.gauss_points()
        return self.jacobian_determinants(xi, x) @ w

    def quadrature(self) -> tuple[np.ndarray, np.ndarray]:
        """Reference shape gradients ∂N_a/∂X (e, q, 8, 3) and weights w_q det J₀ (e, q)."""
        xi, w = hex8.gauss_points()
        J = self.jacobians(xi)
        dN = hex8.shape_gradients(xi)
        dNdX = np.einsum("pak,epki->epai", dN, np.linalg.inv(J))
        return dNdX, np.linalg.det(J) * w[None, :]

    def edge_length_scale(self) -> np.ndarray:
        """Mean edge length per element (e,)."""
        x = self.nodes[self.elements]
        d = x[:, hex8.EDGES[:, 0]] - x[:, hex8.EDGES[:, 1]]
        return np.linalg.norm(d, axis=2).mean(axis=1)

    def check(self) -> "HexMesh":
        """Refuse inverted or degenerate elements: det J at every corner and
        quadrature point must exceed ``DEGENERATE_RTOL`` × (mean edge)³.

        Checking the corners as well as the Gauss points catches elements whose
        Jacobian changes sign inside although it is positive at the centre.
        Returns the mesh so that calls can be chained.
        """
        xi = np.vstack([hex8.gauss_points()[0], hex8.CORNERS])
        det = self.jacobian_determinants(xi)
        scale = self.edge_length_scale() ** 3
        bad = (det <= DEGENERATE_RTOL * scale[:, None]).any(axis=1)
        if bad.any():
            idx = np.flatnonzero(bad)
            e = int(idx[0])
            kind = "inverted" if (det[e] < -DEGENERATE_RTOL * scale[e]).any() else "degenerate"
            names = ", ".join(self.element_name(int(i)) for i in idx[:10])
            more = f" and {len(idx) - 10} more" if len(idx) > 10 else ""
            raise MeshError(
                f"{len(idx)} element(s) inverted or degenerate: {names}{more}; "
                f"element {self.element_name(e)} is {kind} (min det J = {det[e].min():.3e}, "
                f"nodes {self.elements[e].tolist()}); check its corner order "
                "(ANSYS: bottom face counter-clockwise seen from the top, then the top face)"
            )
        return self

    # -- topology -------------------------------------------------------------
    def surface_faces(self) -> tuple[np.ndarray, np.ndarray]:
        """Boundary quadrilaterals (f, 4), outward-oriented, and their element (f,)."""
        faces = self.elements[:, hex8.FACES].reshape(-1, 4)
        owner = np.repeat(np.arange(self.n_elements), 6)
        keys = np.sort(faces, axis=1)
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        once = counts[inv.ravel()] == 1
        return faces[once], owner[once]

    def surface_nodes(self) -> np.ndarray:
        return np.unique(self.surface_faces()[0])

    def nodes_in_elements(self) -> np.ndarray:
        """Mask (n,) of nodes that belong to at least one element."""
        m = np.zeros(self.n_nodes, dtype=bool)
        m[self.elements.ravel()] = True
        return m


def det3(J: np.ndarray) -> np.ndarray:
    """Determinants of stacked 3×3 matrices (..., 3, 3) by the rule of Sarrus (vectorised)."""
    return (J[..., 0, 0] * (J[..., 1, 1] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 1])
            - J[..., 0, 1] * (J[..., 1, 0] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 0])
            + J[..., 0, 2] * (J[..., 1, 0] * J[..., 2, 1] - J[..., 1, 1] * J[..., 2, 0]))


def box(size=(1.0, 1.0, 1.0), divisions=(1, 1, 1), origin=(0.0, 0.0, 0.0)) -> HexMesh:
    """A box [origin, origin+size] split into ``divisions`` hexes per axis.

    Node (i, j, k) has index i + (nx+1)(j + (ny+1) k), so x varies fastest.
    """
    nx, ny, nz = (int(d) for d in divisions)
    if min(nx, ny, nz) < 1:
        raise MeshError(f"box divisions must be ≥ 1, got {divisions}")
    axes = [np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, size, (nx, ny, nz))]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    nodes = np.column_stack([X.ravel("F"), Y.ravel("F"), Z.ravel("F")])

    def nid(i, j, k):
        return i + (nx + 1) * (j + (ny + 1) * k)

    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = i.ravel("F"), j.ravel("F"), k.ravel("F")
    c = ((hex8.CORNERS + 1) / 2).astype(int)
    elements = np.column_stack([nid(i + c[a, 0], j + c[a, 1], k + c[a, 2]) for a in range(8)])
    return HexMesh(nodes, elements)


def refine(mesh: HexMesh) -> tuple[HexMesh, np.ndarray]:
    """Split every hex into 8 by its edge midpoints, face and body centres.

    Returns the new mesh and ``parent`` (8e,): the coarse element of each fine
    one. The first ``n_nodes`` nodes are the old ones, in the same order, so
    node sets (fixed nodes, fibres) carry over unchanged; points shared by
    neighbours are created once.
    """
    fine, parent, _ = refine_with_sources(mesh)
    return fine, parent


def refine_with_sources(mesh: HexMesh) -> tuple[HexMesh, np.ndarray, np.ndarray]:
    """:func:`refine`, and ``sources`` (N_fine, 8): the coarse nodes whose mean each fine node is, −1-padded
    and sorted (an old node is its own source; an edge midpoint has 2, a face centre 4, a body centre 8).
    The positions are the trilinear map's at the lattice points, so every fine hex is exactly the part
    of its parent's trilinear map it covers."""
    E = mesh.elements
    # lattice point (a, b, c) ∈ {0,1,2}³ of an element is the mean of the
    # corners that agree with it on every axis where it is not at the middle
    lattice = np.array([(a, b, c) for c in range(3) for b in range(3) for a in range(3)])
    side = ((hex8.CORNERS + 1) // 1).astype(int)  # 0 or 2 per axis
    member = ((lattice[:, None, :] == 1) | (lattice[:, None, :] == side[None, :, :])).all(axis=2)  # (27, 8)
    keys = np.full((mesh.n_elements, 27, 8), -1, dtype=np.int64)
    for p in range(27):
        ids = np.sort(E[:, member[p]], axis=1)
        keys[:, p, : ids.shape[1]] = ids
    flat = keys.reshape(-1, 8)
    uniq, inv = np.unique(flat, axis=0, return_inverse=True)
    inv = inv.ravel()
    count = (uniq >= 0).sum(axis=1)
    single = count == 1
    # keep old node numbering first: corners map to themselves
    new_index = np.empty(len(uniq), dtype=np.int64)
    new_index[single] = uniq[single, 0]
    multi = np.flatnonzero(~single)
    new_index[multi] = mesh.n_nodes + np.arange(len(multi))
    pts = np.where(uniq[multi, :, None] >= 0, mesh.nodes[np.maximum(uniq[multi], 0)], 0.0).sum(axis=1)
    pts /= count[multi, None]
    nodes = np.vstack([mesh.nodes, pts])
    local = new_index[inv].reshape(mesh.n_elements, 27)

    def lid(a, b, c):
        return a + 3 * b + 9 * c

    c = ((hex8.CORNERS + 1) / 2).astype(int)
    children = []
    for k in range(2):
        for j in range(2):
            for i in range(2):
                children.append(
                    np.column_stack([local[:, lid(i + c[q, 0], j + c[q, 1], k + c[q, 2])] for q in range(8)])
                )
    elements = np.stack(children, axis=1).reshape(-1, 8)
    parent = np.repeat(np.arange(mesh.n_elements), 8)
    sources = np.full((len(nodes), 8), -1, dtype=np.int64)
    sources[: mesh.n_nodes, 0] = np.arange(mesh.n_nodes)
    sources[mesh.n_nodes :] = uniq[multi]
    return HexMesh(nodes, elements, node_labels=None, element_labels=None), parent, sources
