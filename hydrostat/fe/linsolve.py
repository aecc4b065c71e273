r"""Sparse direct solvers for the step's KKT system, selectable by name.

The step matrix is the symmetric saddle point

    K = [ H  Gᵀ ]      H = M̂ (n × n, symmetric, positive definite in practice),
        [ G  0  ]      G = constraint gradients (c × n).

General-purpose LU and symmetric-indefinite codes pivot on its zero block
and were slow (SuperLU, CasADi's MUMPS LU) or inaccurate (MUMPS and PARDISO
in their symmetric-indefinite modes) when measured on the 740-hex tongue.
The default therefore solves it as a *regularised* saddle point:

    K_D = [ H  Gᵀ ]    D = δ · diag(Σ_k G_ek² / H_kk)   (δ = 1e-8, relative)
          [ G  −D ]

is quasi-definite, and eliminating the second block exactly gives the
symmetric positive-definite n × n system

    P x₁ = b₁ + Gᵀ D⁻¹ b₂,   P = H + Gᵀ D⁻¹ G,   x₂ = D⁻¹ (G x₁ − b₂),

which a sparse Cholesky factorises fast and stably, keeping its ordering
and symbolic analysis from step to step (the pattern of P is fixed). The
O(δ) difference between K_D and K is removed by iterative refinement with
the true K until the backward error is at rounding level, so the answer is
that of K to the digit. ``studies/bench_linsolve.py`` compares the
backends in one run.
"""
from __future__ import annotations

import ctypes
import os
import warnings
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import HydrostatError
from . import ordering

# MKL's OpenMP threads (PARDISO) spin for 200 ms after each parallel region by default, on the core the
# element kernels' second thread and other processes need next; let them sleep at once (must be set
# before MKL is loaded, which happens at the first PardisoCholesky). Measured on the 740-hex tongue,
# 2 shared cores, interleaved runs: controlled step 388/220 → 191/188 ms (load 9), assembly 93/72 → 59/56 ms.
os.environ.setdefault("KMP_BLOCKTIME", "0")


class LinearSolver:
    """Public API: ``factorize(A)`` then ``solve(B)`` for any number of columns.

    Backends implement ``_factorize`` and ``_solve``; B may be (N,) or (N, k).
    """

    name = "base"

    def factorize(self, A: sp.spmatrix) -> None:
        A = sp.csc_matrix(A)
        if not np.isfinite(A.data).all():
            raise FloatingPointError("the step matrix has non-finite entries")
        self._factorize(A)
        self.A, self._norm_A = A, None

    @property
    def norm_A(self) -> float:
        """‖A‖∞ of the factorised matrix (row sums of |A|; A is symmetric, so column sums of the CSC data)."""
        if self._norm_A is None:
            A = self.A
            if isinstance(A, SplitKKT):
                self._norm_A = A.inf_norm()
            else:
                self._norm_A = float(np.add.reduceat(np.abs(A.data), A.indptr[:-1]).max()) if A.nnz else 0.0
        return self._norm_A

    def describe(self) -> str:
        """One line on how this solver factorises (what ``hydrostat track --profile`` prints)."""
        return self.name

    def backward_error(self, B: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R = B − A X, the normwise backward error of each column ‖R‖∞ / (‖B‖∞ + ‖A‖∞ ‖X‖∞))."""
        R = B - self.A @ X
        scale = np.abs(B).max(axis=0) + self.norm_A * np.abs(X).max(axis=0)
        return R, np.abs(R).max(axis=0) / np.where(scale > 0, scale, 1.0)

    def solve(self, B: np.ndarray, refine: bool = True) -> np.ndarray:
        """X = A⁻¹ B. ``refine=False`` allows a solver that refines iteratively
        to stop after its first pass (relative error ~1e-6 for SaddlePoint):
        enough for a correction inside an outer iteration that converges anyway."""
        B = np.asarray(B, dtype=float)
        X = self._solve(B if B.ndim == 2 else B[:, None], refine)
        return X if B.ndim == 2 else X[:, 0]

    def _factorize(self, A):  # pragma: no cover - interface
        raise NotImplementedError

    def _solve(self, B, refine):  # pragma: no cover - interface
        raise NotImplementedError


# -- general square matrices (reference solvers for the full KKT system) ---------
class SuperLU(LinearSolver):
    """scipy's SuperLU with partial pivoting on the full matrix."""

    name = "superlu-kkt"

    def __init__(self, ordering: str = "COLAMD"):
        self.ordering = ordering

    def _factorize(self, A):
        self.lu = spla.splu(A, permc_spec=self.ordering)

    def _solve(self, B, refine):
        return self.lu.solve(B)


class CasadiLinsol(LinearSolver):
    """A CasADi ``Linsol`` plugin (``mumps``, ``ldl``, ``qr``, ``csparse``) on the full matrix.

    The symbolic factorisation (``sfact``) is done once per pattern. Note that
    CasADi's numeric ``Linsol.solve`` refactorises on every call, so pass all
    right-hand sides in one call.
    """

    def __init__(self, plugin: str):
        self.name = plugin
        self.plugin = plugin
        self.ls = None

    def _factorize(self, A):
        import casadi as ca

        A.sort_indices()
        if self.ls is None:
            self.sparsity = ca.Sparsity(A.shape[0], A.shape[1], A.indptr.tolist(), A.indices.tolist())
            self.ls = ca.Linsol("kkt", self.plugin, self.sparsity)
            self.ls.sfact(ca.DM(self.sparsity, A.data))
        self.values = ca.DM(self.sparsity, A.data)

    def _solve(self, B, refine):
        import casadi as ca

        return np.asarray(self.ls.solve(self.values, ca.DM(B)))


# -- symmetric positive-definite factorisations (the inner solve of SaddlePoint) -----
class SPDSolver:
    """Factorise a symmetric positive-definite matrix given by its upper triangle (CSR)."""

    name = "spd"

    def factorize(self, upper: sp.csr_matrix) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def solve(self, B: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


class PardisoCholesky(SPDSolver):
    """Intel MKL PARDISO (through ``pypardiso``): supernodal, multithreaded.

    The ordering and symbolic analysis (phase 11) run once per pattern; each
    step pays only the numeric factorisation (phase 22). The ordering is the
    one with the fewest factorisation operations among PARDISO's own and
    METIS's nested dissection of the matrix's supervariables (the mesh's nodes;
    :mod:`hydrostat.fe.ordering`), as PARDISO's analysis counts them; on the
    tongue it is METIS's, with ~30 % fewer operations. If the matrix turns
    out not to be positive definite (a strongly compressed fibre or tissue
    state), it switches to PARDISO's symmetric-indefinite mode (Bunch–Kaufman
    with pivot perturbation), whose small error the outer refinement removes.
    """

    name = "pardiso"

    #: below this many nonzeros in P's upper triangle PARDISO runs on one thread (see :meth:`_threads_for`)
    SERIAL_BELOW_NNZ = 300_000

    #: the values of ``ordering``: the candidate with the fewest operations, or PARDISO's own METIS ordering
    ORDERINGS = ("fewest-operations", "pardiso")

    def __init__(self, threads: int | None = None, ordering: str = "fewest-operations"):
        import pypardiso  # noqa: F401  (raises ImportError when absent)

        from ..validate import choice, integer

        if threads is not None:
            threads = integer("threads", threads, "MKL threads of PARDISO (None: by size)", minimum=1)
        self.requested_threads = threads
        """MKL threads for every phase of this solver; None: by size (:meth:`_threads_for`) or
        $PARDISO_THREADS."""
        self.requested_ordering = choice("ordering", ordering, self.ORDERINGS, "fill-reducing ordering of PARDISO")
        """How the ordering is chosen (:data:`ORDERINGS`; :meth:`_analyse`)."""
        self.ordering: str | None = None
        """The ordering kept for the current pattern (a name), after the first factorisation."""
        self.factor_mflop: int | None = None
        """PARDISO's count of the factorisation's operations in that ordering (Mflop)."""
        self.threads = None
        self._new(2)

    def _new(self, mtype: int):
        import pypardiso

        self.ps = pypardiso.PyPardisoSolver(mtype=mtype)
        _check_pypardiso(pypardiso, self.ps)
        # pypardiso finds MKL by a recursive search of the Python prefix on every new solver (0.5–1 s);
        # its own variable names the library found, so every later solver of this process skips the search
        os.environ.setdefault("PYPARDISO_MKL_RT", self.ps.libmkl._name)
        self.ps.msglvl = 0
        self.pattern = None
        self._one_based = None  # the pattern's one-based index arrays, made at the analysis (_phase)

    def __del__(self):
        # pypardiso keeps MKL's factor and analysis until told otherwise: a solver dropped without this
        # leaks them (tens of MB per tongue factorisation)
        try:
            self.ps.free_memory(everything=True)
        except Exception:  # interpreter shutdown, a half-built solver
            pass

    def describe(self) -> str:
        if self.ordering is None:
            return "PARDISO (not factorised yet)"
        mode = "Cholesky" if self.ps.mtype == 2 else "symmetric indefinite (Bunch–Kaufman)"
        return (f"PARDISO {mode}, ordering: {self.ordering}, {self.factor_mflop} Mflop a factorisation, "
                f"L {int(self.ps.iparm[17]) / 1e6:.2f} M nonzeros, {self.threads} MKL thread(s)")

    def _threads_for(self, upper) -> int:
        """MKL threads for a matrix: $PARDISO_THREADS or the constructor's count, else one thread below
        :data:`SERIAL_BELOW_NNZ` nonzeros and MKL's maximum above.

        Why by size: on two cores a small factor gains nothing from a second thread, and every call wakes it
        (KMP_BLOCKTIME=0, above). Measured in one process, separate solvers, interleaved; idle: the 740-hex
        tongue (P 2493², 85k nonzeros, 0.16 Gflop) factor 6.5 ms either way, one-column solve 0.6 against
        1.4 ms, 12 columns 1.6 against 2.9 ms; its refinement once (19k², 714k, 7.4 Gflop) factor 223 against
        149 ms. At load 1.7 the small systems' factor 9 against 16 ms and the refined 246 against 350 ms.
        """
        from ..validate import environment_integer

        env = environment_integer("PARDISO_THREADS", "MKL threads of PARDISO", minimum=1)
        if env is not None:
            return env
        if self.requested_threads is not None:
            return self.requested_threads
        return 1 if upper.nnz < self.SERIAL_BELOW_NNZ else int(self.ps.libmkl.MKL_Get_Max_Threads())

    def _phase(self, phase: int, A, B) -> np.ndarray:
        """PARDISO's ``phase`` on A (the CSR upper triangle) with right-hand sides B; the solution in Fortran
        order (as PARDISO writes it).

        Called through MKL directly rather than pypardiso's call, which converts the pattern to one-based
        int32 arrays and copies the solution to C order on every call: 0.12–0.21 ms a solve on the 740-hex
        tongue (1–24 columns, interleaved). The one-based pattern is made at the analysis (phase 11) and
        kept, since the later phases of a factor see that pattern only (:meth:`factorize` checks it).
        """
        from pypardiso.pardiso_wrapper import PyPardisoError

        ps = self.ps
        if phase == 11 or self._one_based is None:
            self._one_based = ((A.indptr + 1).astype(np.int32), (A.indices + 1).astype(np.int32))
        ia, ja = self._one_based
        data = np.ascontiguousarray(A.data, dtype=float)
        B = np.asfortranarray(B, dtype=float)
        X = np.empty_like(B, order="F")
        i32, f64 = ctypes.POINTER(ctypes.c_int32), ctypes.POINTER(ctypes.c_double)
        error = ctypes.c_int32(0)
        # the count is MKL's thread-local one, set around every call and the same for all phases of this
        # solver's factor (changing it between the phases of one factor crashed PARDISO)
        lib = ps.libmkl
        previous = lib.MKL_Set_Num_Threads_Local(ctypes.c_int(self.threads))
        try:
            ps._mkl_pardiso(ps.pt.ctypes.data_as(ctypes.POINTER(ps._pt_type[0])),
                            ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(1)),  # maxfct, mnum
                            ctypes.byref(ctypes.c_int32(ps.mtype)), ctypes.byref(ctypes.c_int32(phase)),
                            ctypes.byref(ctypes.c_int32(A.shape[0])), data.ctypes.data_as(f64),
                            ia.ctypes.data_as(i32), ja.ctypes.data_as(i32), ps.perm.ctypes.data_as(i32),
                            ctypes.byref(ctypes.c_int32(1 if B.ndim == 1 else B.shape[1])),
                            ps.iparm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(0)),  # msglvl
                            B.ctypes.data_as(f64), X.ctypes.data_as(f64), ctypes.byref(error))
        finally:
            lib.MKL_Set_Num_Threads_Local(ctypes.c_int(previous))
        if error.value != 0:
            raise PyPardisoError(error.value)
        return X

    def factorize(self, upper):
        from pypardiso.pardiso_wrapper import PyPardisoError

        zero = np.zeros((upper.shape[0], 1))
        self.upper = None  # until this factorisation succeeds: no solve with a factor of another pattern
        try:
            if self.pattern is None or not _same_pattern(self.pattern, upper):
                threads = self._threads_for(upper)
                if self.threads is not None and threads != self.threads:
                    self.ps.free_memory(everything=True)  # a new count starts a new handle, not new phases
                    self._new(self.ps.mtype)
                self.threads = threads
                self._analyse(upper, zero)
                self.pattern = (upper.indptr.copy(), upper.indices.copy())
            self._phase(22, upper, zero)
        except PyPardisoError:
            if self.ps.mtype == -2:
                raise np.linalg.LinAlgError("PARDISO could not factorise the step matrix") from None
            self.ps.free_memory(everything=True)
            self._new(-2)
            self.factorize(upper)
            return
        self.upper = upper

    def _analyse(self, upper, zero) -> None:
        """Ordering and symbolic analysis (phase 11) of a new pattern, with the ordering of
        :func:`hydrostat.fe.ordering.candidate_orderings` PARDISO counts fewest factorisation operations
        for (iparm(19), whole Mflop; ties by the factor's nonzeros, iparm(18)). A candidate PARDISO's
        analysis refuses is passed over. The choice is kept per pattern for the process, so a second solver
        of the pattern (a lagged run's worker, the indefinite fallback) analyses once; it is not weighed
        again there (the count does not depend on the threads, and the symmetric-indefinite mode factorises
        in the same order)."""
        from pypardiso.pardiso_wrapper import PyPardisoError

        if self.requested_ordering == "pardiso":
            key, chosen = None, ("solver's own", None)
        else:
            key = _pattern_key(upper)
            chosen = _ORDERINGS.get(key)
        candidates = [chosen] if chosen is not None else ordering.candidate_orderings(upper)
        best, analysed, refused = None, None, None
        for name, perm in candidates:
            self._set_parameters(perm)
            try:
                self._phase(11, upper, zero)
            except PyPardisoError as e:
                refused = e
                continue
            analysed = name
            cost = (int(self.ps.iparm[18]), int(self.ps.iparm[17]))
            if best is None or cost < best[2]:
                best = (name, perm, cost)
        if best is None:
            raise refused
        if best[0] != analysed:  # the handle holds the last candidate's analysis: redo the kept one's
            self._set_parameters(best[1])
            self._phase(11, upper, zero)
        if key is not None:
            _remember(_ORDERINGS, key, best[:2], limit=16)  # a few models per process
        self.ordering, self.factor_mflop = best[0], best[2][0]

    def _set_parameters(self, perm) -> None:
        """iparm from MKL's defaults for the matrix type (``pardisoinit``), with: the permutation ``perm``
        (iparm(5) = 1; perm[i] is the row placed i-th, which is what PARDISO takes: its inverse gave 4.6× the
        factor's nonzeros on the 740-hex tongue and 14× on the refined one) or, None, PARDISO's own
        ordering; the operation count reported (iparm(19) = −1); and no iterative refinement inside PARDISO (iparm(8) = 0): it would cost two more triangular solve pairs
        per right-hand side, and SaddlePoint refines against the true KKT matrix anyway (measured on the
        740-hex tongue: a 12-column solve 8.8 → 2.9 ms, backward error on P 4e-17 either way; 0 still
        refines automatically after perturbed pivots, the indefinite fallback)."""
        ps = self.ps
        iparm = np.zeros(64, dtype=np.int32)
        pt = np.zeros(64, dtype=np.int64)  # pardisoinit clears the handle it is given: not the live one
        ps.libmkl.pardisoinit(pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                              ctypes.byref(ctypes.c_int32(ps.mtype)),
                              iparm.ctypes.data_as(ctypes.POINTER(ctypes.c_int32)))
        iparm[0] = 1  # use these values, not the defaults again
        iparm[7] = 0
        iparm[18] = -1
        if perm is None:
            ps.perm = np.zeros(0, dtype=np.int32)
        else:
            iparm[4] = 1
            ps.perm = (np.asarray(perm) + 1).astype(np.int32)  # one-based, as ia and ja
        ps.iparm[:] = iparm

    def solve(self, B):
        if getattr(self, "upper", None) is None:
            raise np.linalg.LinAlgError("PARDISO has no factorisation to solve with (the last one failed)")
        return self._phase(33, self.upper, B)


#: {pattern key: (name, perm)} of the orderings PardisoCholesky chose (see PardisoCholesky._analyse)
_ORDERINGS: dict[tuple, tuple[str, np.ndarray | None]] = {}


def _pattern_key(A) -> tuple:
    """A process-wide key of a sparse matrix's pattern (shape, nonzeros and a hash of its index arrays), for
    the per-pattern caches of this module."""
    import hashlib

    digest = hashlib.blake2b(np.ascontiguousarray(A.indptr).tobytes(), digest_size=16)
    digest.update(np.ascontiguousarray(A.indices).tobytes())
    return A.shape, A.nnz, digest.hexdigest()


def _remember(cache: dict, key, value, limit: int):
    """``cache[key] = value``, the oldest entries dropped beyond ``limit``; returns ``value``."""
    cache[key] = value
    while len(cache) > limit:
        cache.pop(next(iter(cache)))
    return value


class SuperLUCholesky(SPDSolver):
    """scipy's SuperLU in symmetric mode (minimum-degree ordering on A + Aᵀ,
    diagonal pivots preferred): the dependency-free fallback."""

    name = "superlu"

    def factorize(self, upper):
        full = (upper + sp.triu(upper, 1, format="csr").T).tocsc()
        self.lu = spla.splu(full, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.01,
                            options=dict(SymmetricMode=True))

    def solve(self, B):
        return self.lu.solve(B)


class SplitKKT:
    """The symmetric KKT matrix [[H, Gᵀ], [G, 0]] held as H's upper triangle (CSR) and G (CSR): what
    refinement needs (products and ‖·‖∞) without the assembled matrix."""

    def __init__(self, H_upper: sp.csr_matrix, G: sp.csr_matrix):
        self.H_upper, self.G = H_upper, G
        self.n = H_upper.shape[0]
        self.shape = (self.n + G.shape[0],) * 2
        self.H_diag = H_upper.diagonal()
        # the transposes once (CSC views of the same arrays): each product would otherwise build them anew
        self._HT, self._GT = H_upper.T, G.T

    def __matmul__(self, X):
        n, H, G = self.n, self.H_upper, self.G
        X1, X2 = X[:n], X[n:]
        d = self.H_diag if X.ndim == 1 else self.H_diag[:, None]
        top = H @ X1 + self._HT @ X1 - d * X1 + self._GT @ X2
        return np.concatenate([top, G @ X1])

    def inf_norm(self) -> float:
        n, H, G = self.n, self.H_upper, self.G
        if n == 0:
            return 0.0
        absH = np.abs(H.data)
        # row sums of the upper triangle by segments (every row holds its diagonal entry, so none is empty)
        h = np.add.reduceat(absH, H.indptr[:-1]) + np.bincount(H.indices, absH, minlength=n) - np.abs(self.H_diag)
        absG = np.abs(G.data)
        h += np.bincount(G.indices, absG, minlength=n)
        g = np.add.reduceat(absG, G.indptr[:-1]) if G.nnz else np.zeros(0)
        return float(max(h.max(initial=0.0), g.max(initial=0.0)))

    def toarray(self) -> np.ndarray:
        H = self.H_upper
        full = (H + sp.triu(H, 1).T).tocsr()
        return sp.bmat([[full, self.G.T], [self.G, None]]).toarray()


def _same_pattern(pattern, A) -> bool:
    indptr, indices = pattern
    return indptr.shape == A.indptr.shape and indices.shape == A.indices.shape and \
        np.array_equal(indptr, A.indptr) and np.array_equal(indices, A.indices)


class PreparedSplit(NamedTuple):
    """A KKT matrix ready for its inner factorisation (:meth:`SaddlePoint.prepare_split`)."""

    P: sp.csr_matrix
    """Upper triangle of P = H + Gᵀ D⁻¹ G."""
    G: sp.csr_matrix
    w: np.ndarray
    """D⁻¹, one weight per constraint row."""
    A: SplitKKT
    """The true KKT matrix that refinement runs against."""


class SaddlePoint(LinearSolver):
    """The step's KKT system by regularised elimination and refinement (module docstring).

    ``n`` is the size of the H block; with ``n`` equal to the matrix size
    (no constraints) it is a plain Cholesky solve.
    """

    def __init__(self, n: int, inner: SPDSolver, delta: float = 1e-8, max_refinements: int = 6,
                 backward_error: float = 1e-14):
        self.n, self.inner, self.delta = n, inner, delta
        self.max_refinements, self.tolerance = max_refinements, backward_error
        self.name = inner.name
        self._plan = None
        self.refinements = 0
        """Refinement iterations the last solve needed (for diagnostics)."""

    def describe(self) -> str:
        inner = self.inner.describe() if hasattr(self.inner, "describe") else self.inner.name
        return f"regularised saddle point (δ = {self.delta:g}) refined to a backward error of {self.tolerance:g}; " \
               f"the SPD part by {inner}"

    def _factorize(self, A):
        if self._plan is None or not _same_pattern(self._plan["pattern"], A):
            self._plan = _shared_plan(A, self.n)
        plan, n = self._plan, self.n
        data = A.data
        H_diag = data[plan["diag"]]
        if (H_diag <= 0).any():
            k = int(np.flatnonzero(H_diag <= 0)[0])
            raise np.linalg.LinAlgError(f"the step matrix has a non-positive diagonal entry at unknown {k}")
        g = data[plan["g_pos"]]  # entries of G row by row (CSR order)
        D = self.delta * np.bincount(plan["g_row"], g * g / H_diag[plan["g_col"]], minlength=A.shape[0] - n)
        if (D <= 0).any():
            r = int(np.flatnonzero(D <= 0)[0])
            raise np.linalg.LinAlgError(f"constraint row {r} of the step matrix is zero")
        w = 1.0 / D
        values = np.bincount(plan["h_dst"], data[plan["h_src"]], minlength=plan["nnz"])
        values += np.bincount(plan["pair_dst"], g[plan["pair_a"]] * g[plan["pair_b"]] * w[plan["pair_row"]],
                              minlength=plan["nnz"])
        upper = sp.csr_matrix((values, plan["indices"], plan["indptr"]), shape=(n, n))
        self.inner.factorize(upper)
        self.G, self.w = A[n:, :n].tocsr(), w

    def factorize_split(self, H_upper: sp.csr_matrix, G: sp.csr_matrix | None, gram) -> None:
        """As :meth:`factorize` for the KKT matrix [[H, Gᵀ], [G, 0]] given as H's upper triangle (CSR) and
        G (CSR, or None without constraints), never assembled: ``gram(w)`` is the data of the upper
        triangle of Gᵀ diag(w) G in H_upper's pattern (the caller knows G's structure; an element's volume
        gradient pairs fall on its own stiffness block). Refinement then runs against :class:`SplitKKT`."""
        self.factorize_prepared(self.prepare_split(H_upper, G, gram))
        # ‖A‖∞ for the refinement's backward errors now rather than at the first of them: a lagged run's
        # worker thread factorises here, beside the step (0.3 ms of the step's own thread on the 740-hex tongue)
        self._norm_A = self.A.inf_norm()

    def prepare_split(self, H_upper: sp.csr_matrix, G: sp.csr_matrix | None, gram) -> "PreparedSplit":
        """The checks and the assembly of P = H + Gᵀ D⁻¹ G of :meth:`factorize_split` (numpy work, done by
        the caller's thread), without the factorisation: :meth:`factorize_prepared` does that, on
        another thread if wished (it only calls the inner solver, which releases the GIL)."""
        if G is None:
            G = sp.csr_matrix((0, H_upper.shape[0]))
        if not (np.isfinite(H_upper.data).all() and np.isfinite(G.data).all()):
            raise FloatingPointError("the step matrix has non-finite entries")
        A = SplitKKT(H_upper, G)
        H_diag = A.H_diag
        if (H_diag <= 0).any():
            k = int(np.flatnonzero(H_diag <= 0)[0])
            raise np.linalg.LinAlgError(f"the step matrix has a non-positive diagonal entry at unknown {k}")
        values = H_upper.data
        w = np.zeros(0)
        if G.shape[0]:
            G2 = sp.csr_matrix((G.data * G.data, G.indices, G.indptr), shape=G.shape)
            D = self.delta * (G2 @ (1.0 / H_diag))
            if (D <= 0).any():
                r = int(np.flatnonzero(D <= 0)[0])
                raise np.linalg.LinAlgError(f"constraint row {r} of the step matrix is zero")
            w = 1.0 / D
            values = values + gram(w)
        P = sp.csr_matrix((values, H_upper.indices, H_upper.indptr), shape=H_upper.shape)
        return PreparedSplit(P, G, w, A)

    def factorize_prepared(self, prepared: "PreparedSplit") -> None:
        """Factorise P of :meth:`prepare_split`; this solver then solves that KKT matrix."""
        self.inner.factorize(prepared.P)
        self.G, self.w = prepared.G, prepared.w
        self.A, self._norm_A = prepared.A, None

    def _solve_regularised(self, R):
        n, G, w = self.n, self.G, self.w
        r1, r2 = R[:n], R[n:]
        # Gᵀ D⁻¹ r₂ only for the columns that have a constraint part: the activation columns of the response
        # have none (22 of its 24 columns on the 740-hex tongue: 0.23 → 0.13 ms of a 4.0 ms solve, alone)
        live = np.flatnonzero(np.any(r2, axis=0))
        if live.size == R.shape[1]:
            rhs = r1 + G.T @ (w[:, None] * r2)
        else:
            rhs = np.array(r1, order="F")  # (PARDISO's column-major layout)
            if live.size:
                rhs[:, live] += G.T @ (w[:, None] * r2[:, live])
        x1 = self.inner.solve(rhs)
        return np.vstack([x1, w[:, None] * (G @ x1 - r2)])

    def _solve(self, B, refine):
        X = self._solve_regularised(B)
        if not refine:
            self.refinements = 0
            return X
        for k in range(self.max_refinements + 1):
            R, err = self.backward_error(B, X)
            if (err <= self.tolerance).all() or k == self.max_refinements:
                break
            X = X + self._solve_regularised(R)
        self.refinements = k
        if (err > 1e-9).any():
            raise np.linalg.LinAlgError(
                f"the step system did not converge under refinement (backward error {err.max():.1e}): "
                "the constraints are (nearly) dependent or H is not positive definite")
        return X


_PLANS: dict = {}


def _shared_plan(A: sp.csc_matrix, n: int) -> dict:
    """:func:`_penalty_plan` shared by all solvers of a process: a trajectory keeps one factorisation per
    step alive (for its adjoint), and each new solver would otherwise redo the 0.1–0.2 s analysis."""
    key = (n, *_pattern_key(A))
    plan = _PLANS.get(key)
    if plan is None:  # a few patterns at most (step matrix, exact Jacobian) per model
        plan = _remember(_PLANS, key, _penalty_plan(A, n), limit=8)
    return plan


def _penalty_plan(A: sp.csc_matrix, n: int) -> dict:
    """Index maps that assemble the upper triangle of P = H + Gᵀ W G from A.data.

    Computed once per pattern, so each step assembles P with two bincounts.
    """
    A = A.tocsc()
    A.sort_indices()
    N = A.shape[0]
    col = np.repeat(np.arange(N), np.diff(A.indptr))
    row = A.indices
    pos = np.arange(A.nnz)
    h = (row < n) & (col < n) & (row <= col)
    # G = A[n:, :n] in CSR order: sort its entries by (row, col)
    gm = (row >= n) & (col < n)
    g_pos, g_row, g_col = pos[gm], row[gm] - n, col[gm]
    order = np.lexsort((g_col, g_row))
    g_pos, g_row, g_col = g_pos[order], g_row[order], g_col[order]
    starts = np.searchsorted(g_row, np.arange(N - n + 1))
    # all pairs (a, b) of entries in the same G row with col_a <= col_b
    pa, pb = [], []
    counts = np.diff(starts)
    for k in np.unique(counts):
        rows_k = np.flatnonzero(counts == k)
        if k == 0:
            continue
        ia, ib = np.triu_indices(k)
        base = starts[rows_k][:, None]
        pa.append((base + ia).ravel())
        pb.append((base + ib).ravel())
    pa = np.concatenate(pa) if pa else np.zeros(0, np.int64)
    pb = np.concatenate(pb) if pb else np.zeros(0, np.int64)
    # the pattern of P: union of H's upper triangle and the pairs
    pr = np.concatenate([row[h], g_col[pa]])
    pc = np.concatenate([col[h], g_col[pb]])
    key = pr.astype(np.int64) * n + pc
    uniq, dst = np.unique(key, return_inverse=True)
    P = sp.csr_matrix((np.ones(len(uniq)), (uniq // n, uniq % n)), shape=(n, n))
    P.sort_indices()
    # csr_matrix from coo sorts by (row, col), the same order as the sorted keys
    n_h = int(h.sum())
    diag_pos = np.full(n, -1)
    hd = h & (row == col)
    diag_pos[row[hd]] = pos[hd]
    if (diag_pos < 0).any():
        raise HydrostatError(f"the step matrix has no diagonal entry for unknown {int(np.flatnonzero(diag_pos < 0)[0])}")
    return dict(pattern=(A.indptr.copy(), A.indices.copy()), indptr=P.indptr, indices=P.indices, nnz=len(uniq),
                h_src=pos[h], h_dst=dst[:n_h], pair_dst=dst[n_h:], pair_a=pa, pair_b=pb, pair_row=g_row[pa],
                g_pos=g_pos, g_row=g_row, g_col=g_col, diag=diag_pos)


#: what :class:`PardisoCholesky` uses of pypardiso beyond its public solve: the MKL library it loaded, its
#: ctypes binding of ``pardiso`` with the handle's element type, and the handle, iparm and perm arrays that
#: binding is called with (:meth:`PardisoCholesky._phase`, :meth:`PardisoCholesky._set_parameters`).
#: pypardiso 0.4.6–0.4.7 have them; pyproject.toml keeps pypardiso below 0.5 for that reason.
PYPARDISO_INTERNALS = ("libmkl", "_mkl_pardiso", "_pt_type", "pt", "iparm", "perm", "mtype", "msglvl",
                       "free_memory")


class PardisoInterfaceError(HydrostatError):
    """The installed pypardiso lacks the internals :class:`PardisoCholesky` calls."""


class SolverFallbackWarning(UserWarning):
    """``linear_solver='auto'`` could not use PARDISO although pypardiso is installed, and uses SuperLU."""


def _check_pypardiso(module, solver) -> None:
    """Raise :class:`PardisoInterfaceError` when ``solver`` (a new ``PyPardisoSolver``) or ``module`` lacks
    what :class:`PardisoCholesky` calls: a pypardiso release that renamed its internals would otherwise
    fail deep inside the first factorisation with an AttributeError."""
    missing = [name for name in PYPARDISO_INTERNALS if not hasattr(solver, name)]
    wrapper = getattr(module, "pardiso_wrapper", None)
    if wrapper is None or not hasattr(wrapper, "PyPardisoError"):
        missing.append("pardiso_wrapper.PyPardisoError")
    if missing:
        version = getattr(module, "__version__", "of unknown version")
        raise PardisoInterfaceError(
            f"pypardiso {version} lacks what hydrostat's PARDISO solver calls ({', '.join(missing)}); "
            "install a version it was written for (pip install 'pypardiso>=0.4.6,<0.5') or choose "
            "linear_solver='superlu' (--linear-solver superlu)")


def _has_pardiso() -> bool:
    try:
        import pypardiso  # noqa: F401
    except ImportError:
        return False
    return True


def available() -> list[str]:
    """Solver names usable here, fastest first."""
    names = (["pardiso"] if _has_pardiso() else []) + ["superlu", "superlu-kkt", "mumps"]
    return names


def make_solver(name: str = "auto", n: int | None = None, threads: int | None = None) -> LinearSolver:
    """A fresh solver by name for a KKT matrix whose H block has size ``n``.

    'auto' (PARDISO if installed, else SuperLU), 'pardiso' and 'superlu' use
    :class:`SaddlePoint` and need ``n``; 'superlu-kkt' and 'mumps' factorise
    the full matrix (reference solvers). ``threads``: PARDISO's MKL threads
    (:class:`PardisoCholesky`; None: by the matrix's size); the other solvers
    run on one thread.
    """
    automatic = name == "auto"
    if automatic:
        name = "pardiso" if _has_pardiso() else "superlu"
    if name in ("pardiso", "superlu"):
        if n is None:
            raise HydrostatError(f"solver {name!r} needs the size n of the KKT matrix's H block")
        inner = None
        if name == "pardiso":
            try:
                inner = PardisoCholesky(threads)
            except ImportError as e:
                raise HydrostatError(
                    "solver 'pardiso' needs the package pypardiso (pip install pypardiso); "
                    "use linear_solver='superlu' instead") from e
            except PardisoInterfaceError as e:
                if not automatic:
                    raise
                # 'auto' still runs, on the slower solver, and says why
                warnings.warn(f"linear_solver='auto' uses SuperLU: {e}", SolverFallbackWarning, stacklevel=2)
        return SaddlePoint(n, inner if inner is not None else SuperLUCholesky())
    if name == "superlu-kkt":
        return SuperLU()
    if name in ("mumps", "ldl", "csparse", "qr"):
        return CasadiLinsol(name)
    raise HydrostatError(f"unknown linear solver {name!r}; choose one of: auto, {', '.join(available())}")
