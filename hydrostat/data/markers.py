r"""Markers at material points of a hexahedral mesh.

A marker sits in element e at natural coordinates ξ ∈ [−1, 1]³ and moves
with the body: its position is the trilinear interpolation of the element's
nodes, p(x) = Σ_a N_a(ξ) x_{e_a}, so its target rows have 8 nonzeros
(:meth:`hydrostat.control.targets.Targets.of_points`).

A marker given by a rest position X is located by :func:`locate`: for each
element whose bounding box (grown by a relative tolerance) contains X,
Newton's method on X(ξ) = Σ_a N_a(ξ) X_a from ξ = 0 (at most 50 iterations,
converged when the step is below 1e-12); the marker belongs to the first
element, in index order, whose converged ξ lies within [−1, 1]³ up to
``tol``, and ξ is then clipped to the cube. On a face shared by two
elements either is correct (the interpolation agrees there).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ModelError
from ..fe import element as hex8
from ..fe.mesh import HexMesh

#: how far outside [−1, 1] a located natural coordinate may be and still count as inside
INSIDE_TOL = 1e-6


@dataclass(frozen=True)
class Marker:
    """A material point: ``element`` and natural coordinates ``xi`` (3,)."""

    name: str
    element: int
    xi: tuple[float, float, float]

    def __post_init__(self):
        xi = np.asarray(self.xi, dtype=float).ravel()
        if xi.shape != (3,) or not np.isfinite(xi).all() or (np.abs(xi) > 1 + INSIDE_TOL).any():
            raise ModelError(f"marker {self.name}: natural coordinates must be 3 numbers in [−1, 1], "
                             f"got {np.asarray(self.xi).tolist()}")
        object.__setattr__(self, "xi", tuple(float(v) for v in np.clip(xi, -1.0, 1.0)))
        object.__setattr__(self, "element", int(self.element))

    def check(self, mesh: HexMesh) -> "Marker":
        if not 0 <= self.element < mesh.n_elements:
            raise ModelError(f"marker {self.name}: element {self.element} is not in the mesh "
                             f"(elements 0…{mesh.n_elements - 1})")
        return self

    def nodes(self, mesh: HexMesh) -> np.ndarray:
        """The 8 nodes of the marker's element (8,)."""
        return mesh.elements[self.check(mesh).element]

    def weights(self) -> np.ndarray:
        """Trilinear shape functions N_a(ξ) (8,), summing to 1."""
        return hex8.shape_functions(np.asarray(self.xi))[0]

    def position(self, mesh: HexMesh, x: np.ndarray | None = None) -> np.ndarray:
        """p = Σ_a N_a(ξ) x_a (3,), at the rest positions unless ``x`` (N, 3) is given."""
        x = mesh.nodes if x is None else x
        return self.weights() @ x[self.nodes(mesh)]


def natural_coordinates(corners: np.ndarray, point: np.ndarray, iterations: int = 50) -> tuple[np.ndarray, bool]:
    """ξ with Σ N_a(ξ) corners_a = point, by Newton from ξ = 0; and whether it converged."""
    xi = np.zeros(3)
    for _ in range(iterations):
        r = hex8.shape_functions(xi)[0] @ corners - point
        J = corners.T @ hex8.shape_gradients(xi)[0]  # ∂x/∂ξ (3, 3)
        try:
            step = np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            return xi, False
        xi = xi - step
        if not np.isfinite(xi).all() or np.abs(xi).max() > 1e3:
            return xi, False
        if np.abs(step).max() < 1e-12:
            return xi, True
    return xi, bool(np.abs(step).max() < 1e-9)


def locate(mesh: HexMesh, point, name: str = "marker", tol: float = INSIDE_TOL) -> Marker:
    """The marker at rest position ``point`` (3,): its element and natural coordinates.

    A point outside every element raises :class:`~hydrostat.errors.ModelError`
    naming the marker, its position and the distance to the nearest node.
    """
    p = np.asarray(point, dtype=float).ravel()
    if p.shape != (3,) or not np.isfinite(p).all():
        raise ModelError(f"marker {name}: rest position must be 3 finite numbers, got {np.asarray(point).tolist()}")
    X = mesh.nodes[mesh.elements]  # (e, 8, 3)
    lo, hi = X.min(axis=1), X.max(axis=1)
    pad = 1e-6 * (hi - lo).max(axis=1, keepdims=True)
    for e in np.flatnonzero(((p >= lo - pad) & (p <= hi + pad)).all(axis=1)):
        xi, ok = natural_coordinates(X[e], p)
        if ok and np.abs(xi).max() <= 1 + tol:
            return Marker(name, int(e), tuple(np.clip(xi, -1, 1)))
    d = np.linalg.norm(mesh.nodes[mesh.nodes_in_elements()] - p, axis=1).min()
    raise ModelError(f"marker {name} at {p.tolist()} m is outside the mesh (nearest node {d * 1e3:.3g} mm away)")
