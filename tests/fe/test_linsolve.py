"""The step's sparse solvers agree with a dense solve and with each other."""
import numpy as np
import pytest
import scipy.sparse as sp

from hydrostat.fe import linsolve
from hydrostat.errors import HydrostatError
from hydrostat.fe.linsolve import make_solver
from hydrostat.fe.step import Simulator, StepSettings
from problems.beam import beam

SOLVERS = linsolve.available()


def _kkt(rng, n=30, c=8, indefinite=0):
    """A random sparse saddle point [H Gᵀ; G 0] with H SPD (or with
    ``indefinite`` negative eigenvalues, K still non-singular)."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = rng.uniform(1.0, 10.0, n)
    eig[:indefinite] *= -0.05
    H = (Q * eig) @ Q.T
    H[np.abs(H) < 0.3] = 0.0  # make it sparse but keep symmetry
    H = 0.5 * (H + H.T) + np.diag(np.abs(H).sum(axis=1) * (indefinite == 0))
    G = rng.standard_normal((c, n)) * (rng.uniform(size=(c, n)) < 0.3)
    G[np.arange(c), rng.choice(n, c, replace=False)] += 1.0  # full row rank
    return sp.csc_matrix(np.block([[H, G.T], [G, np.zeros((c, c))]])), n


def _backward_error(A, X, B):
    R = B - A @ X
    return np.abs(R).max() / (np.abs(B).max() + abs(A).sum(axis=1).max() * np.abs(X).max())


@pytest.mark.parametrize("name", SOLVERS)
def test_random_saddle_point_matches_dense_solve(name, rng):
    A, n = _kkt(rng)
    B = rng.standard_normal((A.shape[0], 5))
    s = make_solver(name, n=n)
    s.factorize(A)
    X = s.solve(B)
    X_ref = np.linalg.solve(A.toarray(), B)
    cond = np.linalg.cond(A.toarray())
    assert _backward_error(A, X, B) < 1e-14
    assert np.abs(X - X_ref).max() / np.abs(X_ref).max() < 1e-15 * cond * 10


@pytest.mark.parametrize("c", [8, 0])
@pytest.mark.parametrize("name", [s for s in SOLVERS if s in ("pardiso", "superlu")])
def test_indefinite_h_block_is_still_solved(name, c, rng):
    """A compressed state can make M̂ indefinite; the SPD path must notice and still be exact
    (c = 0: no constraints, so P = H itself is indefinite)."""
    A, n = _kkt(rng, c=c, indefinite=2)
    B = rng.standard_normal(A.shape[0])
    s = make_solver(name, n=n)
    s.factorize(A)
    assert _backward_error(A, s.solve(B), B) < 1e-13


@pytest.mark.parametrize("name", SOLVERS)
def test_many_right_hand_sides_equal_single_solves(name, rng):
    A, n = _kkt(rng)
    B = rng.standard_normal((A.shape[0], 4))
    s = make_solver(name, n=n)
    s.factorize(A)
    X = s.solve(B)
    for j in range(4):
        assert np.allclose(s.solve(B[:, j]), X[:, j], rtol=0, atol=1e-12 * np.abs(X).max())


@pytest.mark.parametrize("name", SOLVERS)
def test_new_values_on_the_same_pattern_are_not_answered_from_the_old_factorisation(name, rng):
    A, n = _kkt(rng)
    s = make_solver(name, n=n)
    s.factorize(A)
    A2 = A.copy()
    A2.data = A2.data * (1.0 + 0.1 * rng.uniform(size=A2.nnz))
    A2 = sp.csc_matrix(0.5 * (A2 + A2.T))
    b = rng.standard_normal(A.shape[0])
    s.factorize(A2)
    assert _backward_error(A2, s.solve(b), b) < 1e-14


def test_step_matrix_of_the_beam_all_solvers_agree():
    """One real KKT system (hard incompressibility, active fibres): every
    backend gives the same step to near rounding."""
    model = beam(divisions=(6, 2, 2), longitudinal_force=0.3)
    sim = Simulator(model)
    a = np.full(sim.m, 0.3)
    for _ in range(3):
        sim.step(a)
    ls = sim.linearise(a)
    B = np.column_stack([ls.rhs0, ls.rhs_activation])
    ref = make_solver("superlu-kkt")
    ref.factorize(ls.matrix)
    X_ref = ref.solve(B)
    for name in SOLVERS:
        s = make_solver(name, n=sim.disc.n)
        s.factorize(ls.matrix)
        X = s.solve(B)
        assert _backward_error(ls.matrix, X, B) < 1e-13, name
        assert np.abs(X - X_ref).max() < 1e-9 * np.abs(X_ref).max(), name


@pytest.mark.parametrize("mass", ["lumped", "consistent"])
@pytest.mark.parametrize("name", [s for s in SOLVERS if s in ("pardiso", "superlu")])
def test_split_factorisation_is_the_kkt_factorisation(name, mass):
    """The step's fused path (H's upper triangle and G straight from the element blocks, no KKT matrix)
    factorises the same matrix as the assembled KKT: products, ‖·‖∞ and solutions agree to rounding."""
    model = beam(divisions=(6, 2, 2), longitudinal_force=0.3, mass=mass)
    sim = Simulator(model, StepSettings(linear_solver=name))
    a = np.full(sim.m, 0.3)
    for _ in range(3):
        sim.step(a)
    ls = sim.linearise(a)
    A = ls.matrix
    split = ls.solver.A
    assert isinstance(split, linsolve.SplitKKT)
    np.testing.assert_allclose(split.toarray(), A.toarray(), rtol=0, atol=1e-15 * abs(A).max())
    B = np.column_stack([ls.rhs0, ls.rhs_activation])
    np.testing.assert_allclose(split @ B, A @ B, rtol=0, atol=1e-14 * np.abs(A @ B).max())
    assert ls.solver.norm_A == pytest.approx(abs(A).sum(axis=1).max(), rel=1e-14)
    X = ls.solve(B)
    ref = make_solver(name, n=sim.disc.n)
    ref.factorize(A)
    assert _backward_error(A, X, B) < 1e-14
    assert np.abs(X - ref.solve(B)).max() < 1e-12 * np.abs(X).max()
    np.testing.assert_array_equal(ls.constraint_matrix.toarray(), A[sim.disc.n:, :sim.disc.n].toarray())


def test_soft_incompressibility_has_no_constraint_block():
    from hydrostat.fe.kernels import Incompressibility

    model = beam(divisions=(4, 2, 2), incompressibility=Incompressibility(hard=False))
    sim = Simulator(model)
    sim.step(np.full(sim.m, 0.5))
    assert sim.disc.kkt_size == sim.disc.n
    assert np.isfinite(sim.state.x).all()


def test_unknown_solver_lists_the_valid_ones():
    with pytest.raises(HydrostatError, match="superlu"):
        make_solver("umfpack", n=3)


def test_missing_pardiso_says_what_to_use_instead(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_pardiso(name, *args, **kw):
        if name == "pypardiso":
            raise ImportError("no pypardiso")
        return real(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_pardiso)
    with pytest.raises(HydrostatError, match="superlu"):
        make_solver("pardiso", n=3)
    assert make_solver("auto", n=3).name == "superlu"


@pytest.mark.skipif("pardiso" not in SOLVERS, reason="pypardiso is not installed")
@pytest.mark.parametrize("missing", ["_mkl_pardiso", "iparm", "PyPardisoError"])
def test_a_pypardiso_without_the_internals_hydrostat_calls_is_refused_by_name(monkeypatch, missing):
    """hydrostat calls pypardiso's ctypes binding of MKL itself (linsolve.PYPARDISO_INTERNALS): a release that
    renamed those would fail inside the first factorisation. 'pardiso' refuses it naming what is missing and
    what to install or choose instead; 'auto' runs on SuperLU and says why."""
    import warnings

    import pypardiso
    from pypardiso import pardiso_wrapper

    from hydrostat.fe.linsolve import PardisoInterfaceError, SolverFallbackWarning

    if missing == "PyPardisoError":
        monkeypatch.delattr(pardiso_wrapper, "PyPardisoError")
    else:
        real = pypardiso.PyPardisoSolver.__init__

        def renamed(self, *a, **kw):
            real(self, *a, **kw)
            delattr(self, missing)

        monkeypatch.setattr(pypardiso.PyPardisoSolver, "__init__", renamed)
    with pytest.raises(PardisoInterfaceError, match=rf"{missing}.*pypardiso>=0.4.6,<0.5.*superlu"):
        make_solver("pardiso", n=3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solver = make_solver("auto", n=3)
    assert solver.name == "superlu"
    assert [w.category for w in caught] == [SolverFallbackWarning]
    assert missing in str(caught[0].message)


def test_the_installed_pypardiso_has_every_internal_hydrostat_calls():
    """The pin in pyproject.toml keeps pypardiso where these exist; this fails on a release that moved them."""
    pypardiso = pytest.importorskip("pypardiso", reason="pypardiso is not installed")
    from hydrostat.fe.linsolve import _check_pypardiso

    _check_pypardiso(pypardiso, pypardiso.PyPardisoSolver())


@pytest.mark.skipif("pardiso" not in SOLVERS, reason="pypardiso is not installed")
def test_pardiso_does_no_inner_refinement_on_the_spd_system(rng):
    """SaddlePoint refines against the true KKT matrix, so PARDISO's own refinement steps (MKL's default
    of two) would only triple each solve's triangular passes: iparm(7), the steps it performed, stays 0,
    and its single pass is already at rounding level on P."""
    A, n = _kkt(rng, n=60, c=10)
    s = make_solver("pardiso", n=n)
    s.factorize(A)
    for _ in range(2):  # the second factorisation reuses the analysis: the setting must survive it
        B = rng.standard_normal((n, 3))
        X = s.inner.solve(B)
        assert s.inner.ps.get_iparm(7) == 0
        upper = s.inner.upper
        P = (upper + sp.triu(upper, 1).T).toarray()
        assert _backward_error(P, X, B) < 1e-15
        s.factorize(A)


@pytest.mark.skipif("pardiso" not in SOLVERS, reason="pypardiso is not installed")
def test_pardiso_threads_by_size_and_a_new_count_gets_a_new_factor(rng, monkeypatch):
    """Small systems factorise on one MKL thread; a pattern whose size asks for another count starts a new
    PARDISO handle (not new phases on the old one) and still solves to rounding; PARDISO_THREADS overrides."""
    monkeypatch.delenv("PARDISO_THREADS", raising=False)
    A, n = _kkt(rng, n=40, c=6)
    s = make_solver("pardiso", n=n)
    s.factorize(A)
    assert s.inner.threads == 1
    s.inner.SERIAL_BELOW_NNZ = 0  # as if the next pattern were large
    A2, n2 = _kkt(rng, n=40, c=6)
    s.factorize(A2)
    assert s.inner.threads == s.inner.ps.libmkl.MKL_Get_Max_Threads()
    B = rng.standard_normal((A2.shape[0], 2))
    assert _backward_error(A2, s.solve(B), B) < 1e-14
    monkeypatch.setenv("PARDISO_THREADS", "1")
    s3 = make_solver("pardiso", n=n)
    s3.factorize(A)
    assert s3.inner.threads == 1
    for bad in ("two", "0", "-1", "1.5"):
        monkeypatch.setenv("PARDISO_THREADS", bad)
        with pytest.raises(HydrostatError, match="PARDISO_THREADS"):
            make_solver("pardiso", n=n).factorize(A)
    monkeypatch.delenv("PARDISO_THREADS")
    for bad in (0, -2, 1.5, float("nan"), True):
        with pytest.raises(HydrostatError, match="threads"):
            linsolve.PardisoCholesky(threads=bad)
    assert linsolve.PardisoCholesky(threads=2).requested_threads == 2
