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


def test_supervariables_need_not_be_contiguous(rng):
    """Unknowns numbered component by component (all x, then all y, then all z) still group by node."""
    U = _grid_stiffness(3, rng)
    N = 27
    by_component = np.concatenate([np.arange(c, 3 * N, 3) for c in range(3)])  # new row i is old row by_component[i]
    full = U + sp.triu(U, 1).T
    permuted = sp.triu(full[by_component][:, by_component], format="csr")
    labels = ordering.supervariables(ordering.symmetric_pattern(permuted))
    assert labels.max() + 1 == N
    assert np.array_equal(labels[:N], labels[N:2 * N]) and np.array_equal(labels[:N], labels[2 * N:])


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
    monkeypatch.setattr(linsolve, "_ORDERINGS", {})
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
    monkeypatch.setattr(linsolve, "_ORDERINGS", {})
    monkeypatch.setattr(ordering, "have_metis", lambda: False)
    s = linsolve.PardisoCholesky(threads=1)
    s.factorize(U)
    assert s.ordering == "solver's own"
    x = s.solve(b)
    x_ref = sp.linalg.spsolve(P.tocsc(), b)
    assert np.abs(x - x_ref).max() <= 1e-12 * np.abs(x_ref).max()


@needs_pardiso
@pytest.mark.parametrize("kind", ["1x1", "diagonal", "dense"])
def test_degenerate_patterns_are_ordered_and_solved(kind, rng, monkeypatch):
    """One unknown, no off-diagonal entries, or one supervariable holding every row: still a valid order and
    a solve at rounding level."""
    monkeypatch.setattr(linsolve, "_ORDERINGS", {})
    if kind == "1x1":
        P = sp.csr_matrix(np.array([[4.0]]))
    elif kind == "diagonal":
        P = sp.diags(rng.uniform(1.0, 2.0, 7)).tocsr()
    else:
        A = rng.standard_normal((6, 6))
        P = sp.csr_matrix(A @ A.T + 6 * np.eye(6))
    U = sp.triu(P, format="csr")
    for _, perm in ordering.candidate_orderings(U):
        assert perm is None or np.array_equal(np.sort(perm), np.arange(U.shape[0]))
    s = linsolve.PardisoCholesky(threads=1)
    s.factorize(U)
    b = rng.standard_normal(U.shape[0])
    x = s.solve(b)
    assert np.abs(P @ x - b).max() <= 1e-14 * np.abs(b).max()


@needs_pardiso
def test_pardiso_ordering_option_keeps_pardisos_own_and_is_checked(rng, monkeypatch):
    monkeypatch.setattr(linsolve, "_ORDERINGS", {})
    U = _grid_stiffness(5, rng)
    s = linsolve.PardisoCholesky(threads=1, ordering="pardiso")
    s.factorize(U)
    assert s.ordering == "solver's own" and linsolve._ORDERINGS == {}
    from hydrostat.errors import HydrostatError

    with pytest.raises(HydrostatError, match="ordering"):
        linsolve.PardisoCholesky(ordering="metis")


@needs_pardiso
def test_a_new_pattern_on_the_same_solver_is_analysed_again(rng, monkeypatch):
    """Two patterns in turn on one solver (same threads): each solve is that pattern's, to rounding."""
    monkeypatch.setattr(linsolve, "_ORDERINGS", {})
    s = linsolve.PardisoCholesky(threads=1)
    for U in (_grid_stiffness(4, rng), _grid_stiffness(5, rng), _grid_stiffness(4, rng)):
        P = U + sp.triu(U, 1).T
        s.factorize(U)
        b = rng.standard_normal(U.shape[0])
        x = s.solve(b)
        assert np.abs(P @ x - b).max() / (abs(P).sum(axis=1).max() * np.abs(x).max()) < 1e-15


@needs_metis
@needs_pardiso
def test_an_ordering_the_analysis_refuses_is_passed_over(rng, monkeypatch):
    """With every user ordering refused at the analysis, the solver keeps PARDISO's own and still solves;
    and a failed factorisation leaves nothing to solve with, rather than a factor of another pattern."""
    from pypardiso.pardiso_wrapper import PyPardisoError

    monkeypatch.setattr(linsolve, "_ORDERINGS", {})
    original = linsolve.PardisoCholesky._phase

    def refuse_user_orders(self, phase, A, B):
        if phase == 11 and self.ps.iparm[4] == 1:
            raise PyPardisoError(-3)
        return original(self, phase, A, B)

    monkeypatch.setattr(linsolve.PardisoCholesky, "_phase", refuse_user_orders)
    U = _grid_stiffness(5, rng)
    s = linsolve.PardisoCholesky(threads=1)
    s.factorize(U)
    assert s.ordering == "solver's own"
    b = rng.standard_normal(U.shape[0])
    P = U + sp.triu(U, 1).T
    assert np.abs(P @ s.solve(b) - b).max() <= 1e-12 * np.abs(b).max()

    def refuse_factor(self, phase, A, B):
        if phase == 22:
            raise PyPardisoError(-4)
        return original(self, phase, A, B)

    monkeypatch.setattr(linsolve.PardisoCholesky, "_phase", refuse_factor)
    with pytest.raises(np.linalg.LinAlgError):
        s.factorize(_grid_stiffness(4, rng))
    with pytest.raises(np.linalg.LinAlgError, match="no factorisation"):
        s.solve(b)
