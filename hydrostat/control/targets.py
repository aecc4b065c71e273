r"""Target subspaces: v = J_m u, the quantities a tracking objective controls.

A target is a set of rows; row r measures the velocity of node n_r along a
unit direction d_r, so (J_m)_{r, 3 n_r + i} = d_{r,i}. Tracking the tongue
tip's 14 nodes in x, y and z is 42 such rows; tracking only the lateral
motion of one node is one. The same J_m maps positions: p = J_m x.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import HydrostatError

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


@dataclass(frozen=True)
class Targets:
    """Rows (node, direction) of the target map J_m."""

    nodes: np.ndarray
    """Node index of each row (k,)."""
    directions: np.ndarray
    """Unit direction of each row (k, 3)."""
    labels: tuple[str, ...]
    """A name per row, e.g. ``"338.x"`` (used as column names in output files)."""

    @classmethod
    def of_nodes(cls, nodes, axes: str = "xyz", names=None) -> "Targets":
        """Rows for each node × each of ``axes`` (node-major: n0.x, n0.y, n0.z, n1.x …)."""
        nodes = np.asarray(nodes, dtype=np.int64).ravel()
        bad = [c for c in axes if c not in AXES]
        if bad or not axes:
            raise HydrostatError(f"axes must be letters of 'xyz', got {axes!r}")
        names = [str(n) for n in nodes] if names is None else list(names)
        rows = [(n, AXES[c], f"{name}.{c}") for n, name in zip(nodes, names) for c in axes]
        return cls(np.array([r[0] for r in rows], dtype=np.int64), np.array([r[1] for r in rows]),
                   tuple(r[2] for r in rows))

    @classmethod
    def along(cls, nodes, directions, names=None) -> "Targets":
        """One row per node along its own direction (normalised), e.g. a lateral direction only."""
        nodes = np.asarray(nodes, dtype=np.int64).ravel()
        d = np.broadcast_to(np.asarray(directions, dtype=float), (len(nodes), 3)).copy()
        norm = np.linalg.norm(d, axis=1)
        if (norm == 0).any():
            raise HydrostatError(f"target direction {int(np.flatnonzero(norm == 0)[0])} is zero")
        names = [f"{n}.d" for n in nodes] if names is None else list(names)
        return cls(nodes, d / norm[:, None], tuple(names))

    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def target_nodes(self) -> np.ndarray:
        """The distinct nodes, in first-appearance order."""
        _, first = np.unique(self.nodes, return_index=True)
        return self.nodes[np.sort(first)]

    def matrix(self, n_nodes: int) -> sp.csr_matrix:
        """J_m (k, 3N) over all nodal dofs."""
        if len(self.nodes) and (self.nodes.min() < 0 or self.nodes.max() >= n_nodes):
            bad = int(self.nodes[(self.nodes < 0) | (self.nodes >= n_nodes)][0])
            raise HydrostatError(f"target node {bad} is not in the mesh (nodes 0…{n_nodes - 1})")
        k = len(self.nodes)
        rows = np.repeat(np.arange(k), 3)
        cols = (3 * self.nodes[:, None] + np.arange(3)).ravel()
        return sp.csr_matrix((self.directions.ravel(), (rows, cols)), shape=(k, 3 * n_nodes))

    def measure(self, x: np.ndarray) -> np.ndarray:
        """p = J_m x for nodal positions (or velocities) x (N, 3)."""
        return np.einsum("ki,ki->k", x[self.nodes], self.directions)
