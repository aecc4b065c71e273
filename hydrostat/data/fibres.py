r"""Fascicles along mesh lines from per-element fibre directions.

The construction (used for a muscle's ``fibres`` given as cell data or as a
direction field, see :mod:`hydrostat.data.modelfile`):

1. Each element of the group has a fibre direction d_e (cell data, or the
   field evaluated at the element's centroid, the mean of its 8 nodes);
   a direction of zero length is an error naming the element.
2. Of the element's three families of four parallel edges (along ξ, η and
   ζ), the one whose mean edge vector g makes the smallest angle with the
   fibre axis (largest |g·d| / |g|; the sign of d does not matter, fibres
   are axial) is chosen, and its four edges become fibre segments. An edge
   shared by neighbouring elements is used once.
3. The segments are joined into chains (fascicles) at nodes where exactly
   two segments meet; a chain ends at a node where one or more than two
   meet (the group's boundary, or a junction where neighbours chose
   different families). Closed loops (a ring of circumferential fibres) are
   opened at their lowest node index. Chains are ordered by their first
   node and start at their lower-numbered end.

On a structured block with a uniform direction along a mesh line this gives
exactly the grid lines through the group, one fascicle per line.
"""
from __future__ import annotations

import numpy as np

from ..errors import ModelError
from ..fe.mesh import HexMesh

#: the ξ, η and ζ edge families of the ANSYS-ordered hex, as corner pairs
EDGE_FAMILIES = np.array([
    [[0, 1], [3, 2], [4, 5], [7, 6]],
    [[0, 3], [1, 2], [4, 7], [5, 6]],
    [[0, 4], [1, 5], [2, 6], [3, 7]],
])


def fibre_edges(mesh: HexMesh, elements: np.ndarray, directions: np.ndarray, what: str = "group") -> np.ndarray:
    """The chosen edges (s, 2) (each sorted, unique) for ``directions`` (len(elements), 3)."""
    elements = np.asarray(elements, dtype=np.int64)
    d = np.asarray(directions, dtype=float).reshape(len(elements), 3)
    norm = np.linalg.norm(d, axis=1)
    bad = np.flatnonzero(~(norm > 0) | ~np.isfinite(norm))
    if len(bad):
        e = int(elements[bad[0]])
        raise ModelError(f"{what}: the fibre direction of element {mesh.element_name(e)} has zero length "
                         f"({d[bad[0]].tolist()}); {len(bad)} element(s) have no usable direction")
    d = d / norm[:, None]
    conn = mesh.elements[elements]  # (e, 8)
    x = mesh.nodes[conn]  # (e, 8, 3)
    g = (x[:, EDGE_FAMILIES[:, :, 1]] - x[:, EDGE_FAMILIES[:, :, 0]]).mean(axis=2)  # (e, 3 families, 3)
    score = np.abs(np.einsum("efi,ei->ef", g, d)) / np.linalg.norm(g, axis=2)
    fam = np.argmax(score, axis=1)
    pairs = conn[np.arange(len(elements))[:, None, None], EDGE_FAMILIES[fam]]  # (e, 4, 2)
    return np.unique(np.sort(pairs.reshape(-1, 2), axis=1), axis=0)


def chains(edges: np.ndarray) -> list[np.ndarray]:
    """Split an undirected edge set into maximal chains through degree-2 nodes (see the module docstring)."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    adj: dict[int, list[int]] = {}
    for a, b in edges.tolist():
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    for v in adj.values():
        v.sort()
    used: set[tuple[int, int]] = set()
    out = []

    def walk(start: int, nxt: int) -> list[int]:
        path = [start]
        prev, cur = start, nxt
        used.add((min(prev, cur), max(prev, cur)))
        while True:
            path.append(cur)
            if len(adj[cur]) != 2 or cur == start:
                return path
            step = adj[cur][0] if adj[cur][0] != prev else adj[cur][1]
            key = (min(cur, step), max(cur, step))
            if key in used:
                return path
            used.add(key)
            prev, cur = cur, step

    for node in sorted(adj):
        if len(adj[node]) != 2:
            for nb in adj[node]:
                if (min(node, nb), max(node, nb)) not in used:
                    out.append(walk(node, nb))
    for node in sorted(adj):  # what is left are closed loops
        for nb in adj[node]:
            if (min(node, nb), max(node, nb)) not in used:
                out.append(walk(node, nb))
    out = [np.array(p if p[0] <= p[-1] else p[::-1], dtype=np.int64) for p in out]
    return sorted(out, key=lambda p: (int(p[0]), int(p[1])))


def fascicles_from_directions(mesh: HexMesh, elements, directions, what: str = "group") -> list[np.ndarray]:
    """Fascicles along mesh lines that follow per-element ``directions`` (module docstring)."""
    return chains(fibre_edges(mesh, elements, directions, what))


def field_directions(mesh: HexMesh, elements, kind: str, axis=(1.0, 0.0, 0.0), origin=(0.0, 0.0, 0.0),
                     direction=None) -> np.ndarray:
    """A direction field at the centroids of ``elements``: ``"uniform"`` (``direction``), ``"radial"``
    (away from the line through ``origin`` along ``axis``, perpendicular to it) or ``"circumferential"``
    (axis × radial: around the line, as the circular muscles of an arm or trunk)."""
    c = mesh.nodes[mesh.elements[np.asarray(elements, dtype=np.int64)]].mean(axis=1)
    if kind == "uniform":
        return np.broadcast_to(np.asarray(direction, dtype=float), c.shape).copy()
    a = np.asarray(axis, dtype=float)
    if not np.linalg.norm(a) > 0:
        raise ModelError(f"the {kind} fibre field needs a nonzero axis, got {a.tolist()}")
    a = a / np.linalg.norm(a)
    r = c - np.asarray(origin, dtype=float)
    r = r - np.outer(r @ a, a)
    if kind == "radial":
        return r
    if kind == "circumferential":
        return np.cross(a, r)
    raise ModelError(f"unknown fibre field {kind!r}; use 'radial' or 'circumferential' (or a direction)")
