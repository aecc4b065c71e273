r"""Target subspaces: v = J_m u, the quantities a tracking objective controls.

A target is a set of rows. Row r measures the velocity of a *point* along a
unit direction d_r, the point being a weighted combination of nodes,
p_r = Σ_j c_{rj} x_{n_{rj}}, so (J_m)_{r, 3 n_{rj} + i} = c_{rj} d_{r,i}.

* A node target has one node with weight 1 (``of_nodes``, ``along``):
  tracking the tongue tip's 14 nodes in x, y and z is 42 rows.
* A marker at a material point inside element e with natural coordinates ξ
  has the element's 8 nodes with the trilinear shape functions N_a(ξ) as
  weights (``of_points``), so its row has 8 nonzeros.

``nodes`` holds one *point id* per row: the node index for node targets, an
id chosen by the caller for markers (:mod:`hydrostat.data.markers` uses
n_nodes + marker index, so ids never collide with nodes and indexing nodal
arrays by them fails loudly). Rows with the same id belong to the same
point (run records group errors by it). The same J_m maps positions:
p = J_m x.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import HydrostatError

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def _check_axes(axes: str) -> None:
    bad = [c for c in axes if c not in AXES]
    if bad or not axes or len(set(axes)) != len(axes):
        raise HydrostatError(f"axes must be distinct letters of 'xyz', got {axes!r}")


@dataclass(frozen=True)
class Targets:
    """Rows (point, direction) of the target map J_m."""

    nodes: np.ndarray
    """Point id of each row (k,): the node index for node targets."""
    directions: np.ndarray
    """Unit direction of each row (k, 3)."""
    labels: tuple[str, ...]
    """A name per row, e.g. ``"338.x"`` (used as column names in output files)."""
    support: np.ndarray | None = None
    """(k, p) node indices combined by each row; ``None``: the row's own node (``nodes[:, None]``)."""
    coefficients: np.ndarray | None = None
    """(k, p) weights of ``support`` (e.g. shape function values); ``None``: ones."""

    def __post_init__(self):
        if (self.support is None) != (self.coefficients is None):
            raise HydrostatError("Targets: give support and coefficients together")
        if self.support is not None:
            s = np.asarray(self.support, dtype=np.int64)
            c = np.asarray(self.coefficients, dtype=float)
            if s.ndim != 2 or s.shape != c.shape or len(s) != len(self.nodes):
                raise HydrostatError(f"Targets: support {s.shape} and coefficients {c.shape} must both be "
                                     f"({len(self.nodes)}, p)")
            if not np.isfinite(c).all():
                raise HydrostatError("Targets: coefficients must be finite")
            object.__setattr__(self, "support", s)
            object.__setattr__(self, "coefficients", c)

    @classmethod
    def of_nodes(cls, nodes, axes: str = "xyz", names=None) -> "Targets":
        """Rows for each node × each of ``axes`` (node-major: n0.x, n0.y, n0.z, n1.x …)."""
        nodes = np.asarray(nodes, dtype=np.int64).ravel()
        _check_axes(axes)
        names = [str(n) for n in nodes] if names is None else list(names)
        rows = [(n, AXES[c], f"{name}.{c}") for n, name in zip(nodes, names) for c in axes]
        return cls(np.array([r[0] for r in rows], dtype=np.int64), np.array([r[1] for r in rows]).reshape(-1, 3),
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

    @classmethod
    def of_points(cls, ids, support, coefficients, axes="xyz", names=None) -> "Targets":
        """Rows for points that combine nodes: point i is Σ_j coefficients[i, j] x[support[i, j]].

        ``axes`` is one string for all points or one per point (e.g. ``["xyz", "xz"]``);
        rows are point-major, labelled ``<name>.<axis>``.
        """
        ids = np.asarray(ids, dtype=np.int64).ravel()
        support = np.asarray(support, dtype=np.int64).reshape(len(ids), -1)
        coefficients = np.asarray(coefficients, dtype=float).reshape(len(ids), -1)
        per = [axes] * len(ids) if isinstance(axes, str) else list(axes)
        if len(per) != len(ids):
            raise HydrostatError(f"{len(per)} axis strings for {len(ids)} points")
        for a in per:
            _check_axes(a)
        names = [str(i) for i in ids] if names is None else list(names)
        rows = [(i, c) for i in range(len(ids)) for c in per[i]]
        r = np.array([i for i, _ in rows], dtype=np.int64)
        return cls(ids[r], np.array([AXES[c] for _, c in rows]).reshape(-1, 3),
                   tuple(f"{names[i]}.{c}" for i, c in rows), support[r], coefficients[r])

    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def target_nodes(self) -> np.ndarray:
        """The distinct point ids (nodes for node targets), in first-appearance order."""
        return self.nodes[self._first_rows()]

    @property
    def point_names(self) -> list[str]:
        """A name per distinct point (its rows' label without the axis, e.g. ``"338"`` or ``"tip"``)."""
        return [self.labels[r].rpartition(".")[0] or self.labels[r] for r in self._first_rows()]

    def points(self, x: np.ndarray) -> np.ndarray:
        """Positions (P, 3) of the distinct points, in :attr:`target_nodes` order, for nodal positions x (N, 3):
        p = Σ_j c_j x_{n_j} over the point's support (all three axes, whichever its rows measure)."""
        first = self._first_rows()
        support, coef = self._rows()
        return np.einsum("kp,kpi->ki", coef[first], x[support[first]])

    def _first_rows(self) -> np.ndarray:
        _, first = np.unique(self.nodes, return_index=True)
        return np.sort(first)

    def _rows(self) -> tuple[np.ndarray, np.ndarray]:
        if self.support is None:
            return self.nodes[:, None], np.ones((len(self.nodes), 1))
        return self.support, self.coefficients

    def matrix(self, n_nodes: int) -> sp.csr_matrix:
        """J_m (k, 3N) over all nodal dofs."""
        support, coef = self._rows()
        if support.size and (support.min() < 0 or support.max() >= n_nodes):
            bad = int(support[(support < 0) | (support >= n_nodes)][0])
            raise HydrostatError(f"target node {bad} is not in the mesh (nodes 0…{n_nodes - 1})")
        k, p = support.shape
        rows = np.repeat(np.arange(k), 3 * p)
        cols = (3 * support[:, :, None] + np.arange(3)).ravel()
        vals = (coef[:, :, None] * self.directions[:, None, :]).ravel()
        J = sp.csr_matrix((vals, (rows, cols)), shape=(k, 3 * n_nodes))
        J.sum_duplicates()
        return J

    def free_matrix(self, disc) -> sp.csr_matrix:
        """J_m (k, n) on the free dofs of ``disc`` (a :class:`~hydrostat.fe.assembly.Discretisation`).

        A row with no free dof (a target on fixed nodes, or along a direction only fixed dofs have) cannot
        move whatever the muscles do: it is refused by its label, instead of being tracked in vain.
        """
        J = self.matrix(disc.n_nodes)[:, disc.free_dofs_full].tocsr()
        moving = J.copy()
        moving.eliminate_zeros()  # (a marker at a fixed corner has zero weights on the free nodes next to it)
        stuck = np.flatnonzero(np.diff(moving.indptr) == 0)
        if stuck.size:
            labels = ", ".join(self.labels[int(r)] for r in stuck[:6]) + (", …" if stuck.size > 6 else "")
            raise HydrostatError(f"{stuck.size} target row(s) cannot move: {labels} (on fixed nodes only): "
                                 "choose target points the model lets move")
        return J

    def measure(self, x: np.ndarray) -> np.ndarray:
        """p = J_m x for nodal positions (or velocities) x (N, 3)."""
        support, coef = self._rows()
        pts = np.einsum("kp,kpi->ki", coef, x[support])
        return np.einsum("ki,ki->k", pts, self.directions)
