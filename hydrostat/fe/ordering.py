r"""Fill-reducing orderings of the step's SPD matrix P for its sparse Cholesky factor.

The cost of factorising P = L Lᵀ and of every triangular solve with L is set by the
fill of L, and the fill by the order of the unknowns. P's unknowns come in
*supervariables*: rows with one sparsity pattern, here a node's three displacement
components. Nested dissection (George 1973; METIS's multilevel form, Karypis and
Kumar 1998) on the graph of the supervariables, each weighted by its size, orders
whole nodes, with fewer operations than METIS on the unknowns themselves (PARDISO's
own ordering) and in a third to a quarter of the time.

Measured with PARDISO's own operation count (iparm(19)) and factor size (iparm(18)),
one thread, in one process on two shared cores (interleaved, medians):

=========================  =============================  ===============================
P                          PARDISO's METIS on the dofs    METIS on the nodes, ufactor 300
=========================  =============================  ===============================
740-hex tongue, 2493²      163 Mflop, L 0.54 M, 6.5 ms    107 Mflop, L 0.46 M, 5.1–5.4 ms
refined (5920 hexes)       7.7 Gflop, L 9.6 M, 276 ms     6.1 Gflop, L 8.7 M, 233 ms
=========================  =============================  ===============================

(the 24-column triangular solves 2.7 → 2.5 ms and 60 → 56 ms). With METIS's default
options the counts are 6.9 Gflop and 117 Mflop. No option set is best for every mesh
(without the node weights the small tongue preferred the defaults; the seed moves the
count by ±5 %), so :func:`candidate_orderings` offers a few and
the solver keeps the one its analysis counts fewest operations for
(:class:`~hydrostat.fe.linsolve.PardisoCholesky`). Any permutation gives the same
solution up to rounding, so the choice moves speed only.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

#: METIS option sets tried per pattern (besides the factor's own ordering); see the module doc
METIS_OPTIONS: tuple[dict[str, int], ...] = ({}, {"ufactor": 300})


def symmetric_pattern(upper: sp.spmatrix) -> sp.csr_matrix:
    """The pattern of the full symmetric matrix with upper triangle ``upper``, diagonal included (CSR,
    sorted indices, values 1)."""
    U = sp.csr_matrix(upper, copy=True)
    U.data = np.ones_like(U.data)
    n = U.shape[0]
    full = (U + U.T + sp.identity(n, format="csr")).tocsr()
    full.data[:] = 1.0
    full.sort_indices()
    return full


def supervariables(pattern: sp.csr_matrix) -> np.ndarray:
    """Labels (n,) of the groups of rows with identical patterns, numbered by their first row.

    Rows are grouped by their length and two random linear hashes of their column indices (fixed weights,
    so the grouping is the same in every process), and every group is checked row by row against its first
    row, so a hash collision splits a group instead of merging different rows.
    """
    n = pattern.shape[0]
    rng = np.random.default_rng(20261217)
    P = sp.csr_matrix((np.ones(pattern.nnz), pattern.indices, pattern.indptr), shape=pattern.shape)
    keys = np.column_stack([np.diff(P.indptr), P @ rng.random(n), P @ rng.random(n)])
    _, first, labels = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    labels = labels.ravel()
    rep = first[labels]
    mismatch = np.flatnonzero(np.asarray((P != P[rep]).sum(axis=1)).ravel())
    labels = labels.copy()
    labels[mismatch] = first.size + np.arange(mismatch.size)  # a collision: these rows stand alone
    # renumber by first occurrence, so that groups keep the rows' order
    _, first, labels = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[labels.ravel()]


def quotient_graph(pattern: sp.csr_matrix, labels: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """(adjacency of the supervariables without self-loops (CSR, sorted), size of each supervariable)."""
    g = int(labels.max()) + 1
    E = sp.csr_matrix((np.ones(labels.size), (np.arange(labels.size), labels)), shape=(labels.size, g))
    first = np.unique(labels, return_index=True)[1]  # each supervariable's first row
    Q = (pattern[first] @ E).tocsr()
    Q.setdiag(0)
    Q.eliminate_zeros()
    Q.sort_indices()
    return Q, np.bincount(labels, minlength=g)


def have_metis() -> bool:
    """Whether pymetis (METIS) can be imported."""
    try:
        import pymetis  # noqa: F401
    except ImportError:
        return False
    return True


class SupervariableGraph:
    """The graph METIS orders: the supervariables of a symmetric pattern, their adjacency and sizes."""

    def __init__(self, upper: sp.spmatrix):
        pattern = symmetric_pattern(upper)
        self.labels = supervariables(pattern)
        """The supervariable of each row (n,)."""
        self.adjacency, self.sizes = quotient_graph(pattern, self.labels)

    def nested_dissection(self, **options: int) -> np.ndarray:
        """perm (n,), perm[i] the row placed i-th: METIS's nested dissection of the supervariables, each
        weighted by its size, with every supervariable's rows kept together in their own order.

        ``options`` are METIS options (e.g. ``ufactor``, ``seed``); METIS's seed is fixed by default, so the
        order is the same in every run.
        """
        import pymetis

        Q = self.adjacency
        graph = (dict(adjacency=pymetis.CSRAdjacency(Q.indptr, Q.indices)) if hasattr(pymetis, "CSRAdjacency")
                 else dict(xadj=Q.indptr, adjncy=Q.indices))
        order, _ = pymetis.nested_dissection(**graph, vweights=self.sizes, options=pymetis.Options(**options))
        position = np.argsort(np.asarray(order))  # of each supervariable in METIS's order
        return np.argsort(position[self.labels], kind="stable")


def nested_dissection(upper: sp.spmatrix, **options: int) -> np.ndarray:
    """A nested-dissection order of the unknowns of the symmetric matrix with upper triangle ``upper``
    (:meth:`SupervariableGraph.nested_dissection`)."""
    return SupervariableGraph(upper).nested_dissection(**options)


def candidate_orderings(upper: sp.spmatrix) -> list[tuple[str, np.ndarray | None]]:
    """(name, perm) pairs for a solver to choose among; perm None stands for the solver's own ordering,
    which is always offered, and the only one when METIS is absent."""
    out: list[tuple[str, np.ndarray | None]] = [("solver's own", None)]
    if have_metis() and upper.shape[0] > 1:  # (nothing to order in a 0×0 or 1×1 matrix)
        graph = SupervariableGraph(upper)
        for opts in METIS_OPTIONS:
            name = "METIS on supervariables" + "".join(f", {k}={v}" for k, v in opts.items())
            out.append((name, graph.nested_dissection(**opts)))
    return out
