"""A model refined uniformly: every hex split into 8, with its muscles and boundary carried along.

:func:`refine_model` splits each hex by its edge midpoints, face centres and
body centre (trilinear, :func:`~hydrostat.fe.mesh.refine_with_sources`;
points shared by neighbours are created once), so the refined mesh covers
the same volume and, at the same density, the same mass. Old nodes keep
their indices, so target and tip node sets stay valid as they are.

- Fixed nodes: the old ones, and every new node whose sources are all fixed
  (the refined attachment surfaces: midpoints of fixed edges, centres of
  fixed faces). Node sets made only of fixed nodes (attachments) grow the
  same way; other sets (tips, targets) keep their nodes.
- Fascicles: a new node is inserted between consecutive fascicle nodes that
  are an element edge (its midpoint), a face diagonal (the face centre) or a
  body diagonal (the body centre), so every fibre follows the refined mesh;
  a segment between nodes of no common element stays one segment. Muscle
  element groups become their elements' children. Group forces, exciters
  and everything else carry over; segment forces are distributed again by
  the rule of SPEC §1 on the refined mesh.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .mesh import refine_with_sources
from .model import Model
from .muscles import MuscleGroup, MuscleSystem


def refine_model(model: Model, levels: int = 1) -> Model:
    """``model`` refined ``levels`` times (module docstring); ``levels = 0`` returns it unchanged."""
    from .. import validate as v

    levels = v.integer("levels", levels, "uniform refinements (each splits every hex into 8)", minimum=0,
                       maximum=4)
    for _ in range(levels):
        model = _refine_once(model)
    return model


def _refine_once(model: Model) -> Model:
    mesh, parent, sources = refine_with_sources(model.mesh)
    count = (sources >= 0).sum(axis=1)
    lookup = {tuple(row[:c]): i for i, (row, c) in enumerate(zip(sources, count)) if c > 1}
    children = np.argsort(parent, kind="stable").reshape(-1, 8)  # fine elements of each coarse one

    def closure(nodes: np.ndarray) -> np.ndarray:
        """``nodes`` and every new node whose sources all lie in them."""
        inside = np.zeros(model.mesh.n_nodes + 1, dtype=bool)  # the last entry stands for the padding −1
        inside[nodes] = True
        inside[-1] = True
        grown = inside[sources].all(axis=1)
        grown[: model.mesh.n_nodes] = False
        return np.union1d(nodes, np.flatnonzero(grown)).astype(np.int64)

    fixed = closure(model.fixed_nodes)
    is_fixed = np.zeros(model.mesh.n_nodes, dtype=bool)
    is_fixed[model.fixed_nodes] = True
    sets = {name: closure(s) if len(s) and is_fixed[s].all() else np.asarray(s).copy()
            for name, s in model.node_sets.items()}
    element_nodes = [set(e) for e in model.mesh.elements.tolist()]
    node_elements: dict[int, list[int]] = {}
    for e, nodes in enumerate(element_nodes):
        for a in nodes:
            node_elements.setdefault(a, []).append(e)

    def between(i: int, j: int) -> int | None:
        """The fine node in the middle of (i, j): edge midpoint, face or body centre of a common hex."""
        edge = lookup.get((min(i, j), max(i, j)))
        if edge is not None:
            return edge
        for e in node_elements.get(i, ()):
            if j not in element_nodes[e]:
                continue
            for c in (4, 8):  # the smallest face (or the body) of e holding both
                for key, k in lookup.items():
                    if len(key) == c and i in key and j in key and set(key) <= element_nodes[e]:
                        return k
        return None

    groups = []
    for g in model.muscles.groups:
        fascicles = []
        for f in g.fascicles:
            chain = [int(f[0])]
            for i, j in zip(f[:-1].tolist(), f[1:].tolist()):
                mid = between(i, j)
                if mid is not None:
                    chain.append(mid)
                chain.append(j)
            fascicles.append(np.array(chain, dtype=np.int64))
        elements = None if g.elements is None else np.sort(children[np.asarray(g.elements)].ravel())
        groups.append(MuscleGroup(g.name, fascicles, g.max_force, elements=elements))
    levels = int(model.source.get("refine", 0)) + 1
    return replace(model, mesh=mesh, fixed_nodes=fixed, muscles=MuscleSystem(groups, model.muscles.exciters),
                   node_sets=sets, source={**model.source, "refine": levels})
