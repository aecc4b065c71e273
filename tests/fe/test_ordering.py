"""Fill-reducing orderings: supervariables found exactly, METIS's order a permutation that keeps them
together, and PARDISO keeping the ordering with the fewest factorisation operations."""
import numpy as np
import pytest
import scipy.sparse as sp

from hydrostat.fe import linsolve, ordering

needs_metis = pytest.mark.skipif(not ordering.have_metis(), reason="pymetis is not installed")
needs_pardiso = pytest.mark.skipif("pardiso" not in linsolve.available(), reason="pypardiso is not installed")


def _grid_stiffness(k: int, rng, components: int = 3) -> sp.csr_matrix:
    """The upper triangle of an SPD matrix with the pattern of a k³-node hexahedral grid (27-point coupling),
    ``components`` unknowns per node, the nodes numbered in a random order (so that the given order is a
    bad one, as a mesh file's can be)."""
    one = sp.diags([np.ones(k - 1), np.ones(k), np.ones(k - 1)], [-1, 0, 1])
    nodes = sp.kron(sp.kron(one, one), one).tocsr()
    shuffle = sp.identity(k ** 3, format="csr")[rng.permutation(k ** 3)]
    nodes = shuffle @ nodes @ shuffle.T
    block = rng.standard_normal((components, components))
    A = sp.kron(nodes, block @ block.T + components * np.eye(components)).tocsr()
    A = A + sp.diags(np.asarray(abs(A).sum(axis=1)).ravel())  # diagonally dominant: SPD
    return sp.triu(A, format="csr")


def test_supervariables_are_the_rows_with_one_pattern(rng):
    """The three unknowns of a node form one group; a row that shares its length but not its columns with
    another does not join it; labels count groups in the order of their first rows."""
    U = _grid_stiffness(4, rng)
    labels = ordering.supervariables(ordering.symmetric_pattern(U))
    assert labels.max() + 1 == 4 ** 3
    assert np.array_equal(labels, np.repeat(np.arange(4 ** 3), 3))
    path = sp.diags([np.ones(5), np.ones(6), np.ones(5)], [-1, 0, 1]).tocsr()  # inner rows alike in length
    assert np.array_equal(ordering.supervariables(ordering.symmetric_pattern(sp.triu(path))), np.arange(6))


def test_a_hash_collision_splits_a_group_instead_of_merging_rows(monkeypatch):
    """Rows are grouped by hashes and then checked against their group's first row: with hashes that say
    every row of a length is alike, rows with other columns still come out alone."""
    pattern = ordering.symmetric_pattern(sp.triu(sp.diags([np.ones(5), np.ones(6), np.ones(5)], [-1, 0, 1])))

    class Constant:
        def __init__(self, seed):
            pass

        def random(self, n):
            return np.ones(n)

    monkeypatch.setattr(ordering.np.random, "default_rng", Constant)
    labels = ordering.supervariables(pattern)
    assert len(set(labels.tolist())) == 6


@needs_metis
def test_nested_dissection_is_a_permutation_keeping_nodes_together_and_repeatable(rng):
    U = _grid_stiffness(6, rng)
    perm = ordering.nested_dissection(U)
    assert np.array_equal(np.sort(perm), np.arange(U.shape[0]))
    nodes = perm.reshape(-1, 3)
    assert np.array_equal(nodes - nodes[:, :1], np.tile(np.arange(3), (nodes.shape[0], 1)))
    assert np.array_equal(perm, ordering.nested_dissection(U))


def _count_mflop(U, perm):
    """PARDISO's operation count (Mflop) of the factorisation of U in the order ``perm`` (None: its own)."""
    s = linsolve.PardisoCholesky(threads=1)
    s.threads = 1
    s._set_parameters(perm)
    s._phase(11, U, np.zeros((U.shape[0], 1)))
    return int(s.ps.iparm[18])


@needs_metis
@needs_pardiso
def test_pardiso_keeps_the_ordering_with_fewest_operations_and_solves_to_rounding(rng, monkeypatch):
    """On a grid it is METIS on the supervariables, fewer operations than PARDISO's own ordering (and far
    fewer than its inverse: the permutation's sense is right); the solve is at rounding level (backward
    error on P, a check of the solution, not the ordering); a second solver of the pattern analyses once."""
    U = _grid_stiffness(9, rng)
    linsolve._ORDERINGS.clear()
    s = linsolve.PardisoCholesky(threads=1)
    s.factorize(U)
    own = _count_mflop(U, None)
    assert s.ordering.startswith("METIS") and s.factor_mflop < own
    chosen = linsolve._ORDERINGS[linsolve._pattern_key(U)][1]
    assert _count_mflop(U, np.argsort(chosen)) > 2 * s.factor_mflop
    P = U + sp.triu(U, 1).T
    B = rng.standard_normal((U.shape[0], 4))
    X = s.solve(B)
    assert np.abs(P @ X - B).max() / (abs(P).sum(axis=1).max() * np.abs(X).max()) < 1e-15

    phases = []
    original = linsolve.PardisoCholesky._phase
    monkeypatch.setattr(linsolve.PardisoCholesky, "_phase",
                        lambda self, phase, A, B: phases.append(phase) or original(self, phase, A, B))
    s2 = linsolve.PardisoCholesky(threads=1)
    s2.factorize(U)
    assert phases.count(11) == 1 and s2.ordering == s.ordering
    assert np.array_equal(s2.solve(B), X)  # the same order, the same rounding


@needs_pardiso
def test_without_metis_pardiso_orders_itself_and_the_answer_is_the_same(rng, monkeypatch):
    U = _grid_stiffness(5, rng)
    P = U + sp.triu(U, 1).T
    b = rng.standard_normal(U.shape[0])
    linsolve._ORDERINGS.clear()
    monkeypatch.setattr(ordering, "have_metis", lambda: False)
    s = linsolve.PardisoCholesky(threads=1)
    s.factorize(U)
    assert s.ordering == "solver's own"
    x = s.solve(b)
    x_ref = sp.linalg.spsolve(P.tocsc(), b)
    assert np.abs(x - x_ref).max() <= 1e-12 * np.abs(x_ref).max()
    linsolve._ORDERINGS.clear()
