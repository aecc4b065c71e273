"""Sparse direct solvers for the step's KKT system, selectable by name.

Each backend keeps what it can of the symbolic analysis between steps (the
pattern is fixed for a model), factorises once per step, then solves for any
number of right-hand sides. ``studies/bench_linsolve.py`` measures them; the
default ``"auto"`` takes the fastest one installed on the measured sizes.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import HydrostatError


class LinearSolver:
    """Public API: ``factorize(A)`` then ``solve(B)``; backends implement the hooks."""

    name = "base"

    def factorize(self, A: sp.csc_matrix) -> None:
        if not np.isfinite(A.data).all():
            raise FloatingPointError("the step matrix has non-finite entries")
        self._factorize(A)

    def solve(self, B: np.ndarray) -> np.ndarray:
        B = np.asarray(B, dtype=float)
        X = self._solve(B if B.ndim == 2 else B[:, None])
        return X if B.ndim == 2 else X[:, 0]

    def _factorize(self, A):  # pragma: no cover - interface
        raise NotImplementedError

    def _solve(self, B):  # pragma: no cover - interface
        raise NotImplementedError


class SuperLU(LinearSolver):
    """scipy's SuperLU; the fill-reducing column order of the first
    factorisation is kept and reused (``permc_spec='NATURAL'`` on the
    pre-permuted matrix), so later steps skip the ordering."""

    name = "superlu"

    def __init__(self, ordering: str = "COLAMD"):
        self.ordering = ordering
        self.perm = None

    def _factorize(self, A):
        if self.perm is None:
            lu = spla.splu(A, permc_spec=self.ordering)
            self.perm = lu.perm_c.copy()
            self.lu = lu
            self._permuted = False
            return
        self.lu = spla.splu(
            A[:, self.perm], permc_spec="NATURAL"
        )
        self._permuted = True

    def _solve(self, B):
        X = self.lu.solve(B)
        if self._permuted:
            out = np.empty_like(X)
            out[self.perm] = X
            return out
        return X


class CasadiLinsol(LinearSolver):
    """A CasADi ``Linsol`` plugin (``mumps``, ``ldl``, ``qr``, ``csparse``);
    the symbolic factorisation (``sfact``) is done once per pattern."""

    def __init__(self, plugin: str):
        self.name = plugin
        self.plugin = plugin
        self.ls = None

    def _factorize(self, A):
        import casadi as ca

        A = A.tocsc()
        A.sort_indices()
        if self.ls is None:
            self.sparsity = ca.Sparsity(A.shape[0], A.shape[1], A.indptr.tolist(), A.indices.tolist())
            self.ls = ca.Linsol("kkt", self.plugin, self.sparsity)
            self.ls.sfact(ca.DM(self.sparsity, A.data))
        self.A = ca.DM(self.sparsity, A.data)
        self.ls.nfact(self.A)

    def _solve(self, B):
        import casadi as ca

        return np.asarray(self.ls.solve(self.A, ca.DM(B)))


class Pardiso(LinearSolver):
    """Intel MKL PARDISO through ``pypardiso`` (optional dependency)."""

    name = "pardiso"

    def __init__(self):
        import pypardiso  # noqa: F401  (raises ImportError when absent)

        self.solver = pypardiso.PyPardisoSolver(mtype=-2)  # real symmetric indefinite
        self.A = None

    def _factorize(self, A):
        self.A = sp.triu(A, format="csr")
        self.solver.factorize(self.A)

    def _solve(self, B):
        return self.solver.solve(self.A, np.asfortranarray(B))


def available() -> list[str]:
    names = ["superlu", "mumps", "ldl", "csparse"]
    try:
        import pypardiso  # noqa: F401

        names.append("pardiso")
    except ImportError:
        pass
    return names


#: measured default: on the step's saddle-point matrix (740 hexes) MUMPS's LU
#: factorises 5× faster than SuperLU; the symmetric-indefinite modes of MUMPS
#: and PARDISO lose accuracy on its zero block (see the engine issue's note)
DEFAULT = "mumps"


def make_solver(name: str = "auto") -> LinearSolver:
    """A fresh solver by name: 'auto', 'superlu', 'mumps', 'ldl', 'csparse', 'pardiso'."""
    name = DEFAULT if name == "auto" else name
    if name == "superlu":
        return SuperLU()
    if name in ("mumps", "ldl", "csparse", "qr"):
        return CasadiLinsol(name)
    if name == "pardiso":
        try:
            return Pardiso()
        except ImportError as e:
            raise HydrostatError("solver 'pardiso' needs the optional package pypardiso (pip install pypardiso)") from e
    raise HydrostatError(f"unknown linear solver {name!r}; choose one of: auto, {', '.join(available())}")
