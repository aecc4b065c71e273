"""The idealised muscular-hydrostat beam of Stavness et al. 2012, Fig. 7.

A block along x, fixed at x = 0, with longitudinal fibres in four quadrants
(upper/lower × left/right), transverse fibres along y and vertical fibres
along z, the smallest model on which hydrostatic bending can be studied.
Coordinates: x along the beam (tip at x = length), y left (+) / right (−),
z up. Left means +y here.
"""
from __future__ import annotations

import numpy as np

from hydrostat.fe.mesh import box
from hydrostat.fe.model import Model
from hydrostat.fe.muscles import MuscleGroup, MuscleSystem


def _lines(X, axis: int, select) -> list[np.ndarray]:
    """Node chains along ``axis`` through the grid nodes where ``select`` holds."""
    other = [k for k in range(3) if k != axis]
    key = np.round(X[:, other] / (np.abs(X).max() + 1e-300) * 1e9).astype(np.int64)
    chains = []
    for k in np.unique(key[select], axis=0):
        idx = np.flatnonzero((key == k).all(axis=1))
        chains.append(idx[np.argsort(X[idx, axis])])
    return chains


def beam(length: float = 0.06, width: float = 0.02, height: float = 0.02, divisions=(12, 4, 4),
         longitudinal_force: float = 0.5, transverse_force: float = 0.5, vertical_force: float = 0.5,
         **model_options) -> Model:
    """The Fig. 7 beam. Forces are group maxima in N; the rest goes to :class:`Model`."""
    from hydrostat import validate as v

    for name, val in (("length", length), ("width", width), ("height", height)):
        v.positive(name, val, "beam dimension, m", maximum=10.0)
    for name, val in (("longitudinal_force", longitudinal_force), ("transverse_force", transverse_force),
                      ("vertical_force", vertical_force)):
        v.nonnegative(name, val, "group maximum force, N (plausibility: hydrostat.fe.checks)", maximum=1e9)
    if len(tuple(divisions)) != 3:
        raise v.ParameterError("divisions", divisions, "three integers (nx, ny, nz)", "elements along x, y, z")
    nx, ny, nz = (v.integer(f"divisions[{i}]", d, "elements along an axis", minimum=1, maximum=200)
                  for i, d in enumerate(divisions))
    if ny % 2 or nz % 2:
        raise ValueError(f"divisions in y and z must be even so that the quadrants split on nodes, got {divisions}")
    mesh = box((length, width, height), divisions, origin=(0.0, -width / 2, -height / 2))
    X = mesh.nodes
    eps = 1e-9 * max(width, height)
    y, z = X[:, 1], X[:, 2]
    groups = []
    for vert, zsel in (("U", z > eps), ("L", z < -eps)):
        for side, ysel in (("L", y > eps), ("R", y < -eps)):
            groups.append(MuscleGroup(f"{vert}L_{side}", _lines(X, 0, zsel & ysel), longitudinal_force / 2))
    inner = X[:, 0] > eps
    trans = _lines(X, 1, inner)
    vert = _lines(X, 2, inner)
    left_v = [c for c in vert if X[c[0], 1] > eps]
    right_v = [c for c in vert if X[c[0], 1] < -eps]
    groups.append(MuscleGroup("TRANS", trans, transverse_force))
    groups.append(MuscleGroup("VERT_L", left_v, vertical_force / 2))
    groups.append(MuscleGroup("VERT_R", right_v, vertical_force / 2))
    fixed = np.flatnonzero(X[:, 0] < eps)
    tip = np.flatnonzero(X[:, 0] > length - eps)
    return Model(mesh, fixed_nodes=fixed, muscles=MuscleSystem(groups), name="beam",
                 node_sets={"tip": tip, "fixed": fixed}, **model_options)
