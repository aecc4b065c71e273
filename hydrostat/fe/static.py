r"""Static equilibrium by Newton's method on the exact AD residual.

Solves f_e(q) + f_f(q, a) + f_ext + G(q)ᵀλ = 0 and V(q) = V₀ (hard
incompressibility) for q and λ, with the Jacobian (including the constraint
curvature λ ∇²V) from CasADi AD of :class:`~hydrostat.fe.symbolic.SymbolicModel`.
It shares the kernels with the time step but not the time integration, so
it is an independent check of where a damped simulation must come to rest.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse.linalg as spla

from .assembly import Discretisation
from ..errors import SimulationError
from .symbolic import SymbolicModel


@dataclass
class StaticResult:
    x: np.ndarray
    """Equilibrium nodal positions (N, 3)."""
    lam: np.ndarray
    """Constraint multipliers (element pressures × volume gradient scale), one per hard constraint."""
    iterations: int
    residual: float


# One residual and one Jacobian function per discretisation: building the symbolic Jacobian of a tongue
# costs seconds, several times one Newton solve, and callers solve many loads on one model
_RESIDUALS: "weakref.WeakKeyDictionary[Discretisation, tuple[ca.Function, ca.Function]]" = \
    weakref.WeakKeyDictionary()


def _residual_functions(disc: Discretisation) -> tuple[ca.Function, ca.Function]:
    """r(w, a, f) and ∂r/∂w(w, a, f) for w = (q, λ) and a reduced load f."""
    if disc not in _RESIDUALS:
        sm = SymbolicModel(disc)
        n, nc, m = disc.n, disc.n_constraints, disc.m
        q, lam = ca.MX.sym("q", n), ca.MX.sym("lam", nc)
        a, f_ext = ca.MX.sym("a", m), ca.MX.sym("f_ext", n)
        f, V, dV = sm.tissue(q)
        r = f + sm.fibre_force(q, a) + f_ext
        if nc:
            r = ca.vertcat(r + sm.constraint_force(dV, lam), ca.reshape(V - sm.V0, nc, 1))
        w = ca.vertcat(q, lam)
        _RESIDUALS[disc] = (ca.Function("static_residual", [w, a, f_ext], [r]),
                            ca.Function("static_jacobian", [w, a, f_ext], [ca.jacobian(r, w)]))
    return _RESIDUALS[disc]


def solve_static(disc: Discretisation, a=None, f_ext=None, tol: float = 1e-10, max_iter: int = 50,
                 x0: np.ndarray | None = None) -> StaticResult:
    """Newton iterations until ‖residual‖∞ ≤ tol·(1 + ‖f_ext‖∞) (N and m³)."""
    n, nc, m = disc.n, disc.n_constraints, disc.m
    a = np.zeros(m) if a is None else np.asarray(a, dtype=float)
    fe = np.zeros(3 * disc.n_nodes) if f_ext is None else np.asarray(f_ext, dtype=float).ravel()
    f_red = disc.reduce(fe)
    residual, jacobian = _residual_functions(disc)
    x_start = disc.model.mesh.nodes if x0 is None else x0
    wk = np.concatenate([disc.reduce(x_start.ravel()), np.zeros(nc)])
    scale = 1.0 + np.abs(f_red).max()
    res = np.inf
    for it in range(1, max_iter + 1):
        rv = np.asarray(residual(wk, a, f_red)).ravel()
        res = np.abs(rv).max()
        if res <= tol * scale:
            break
        wk = wk - spla.spsolve(jacobian(wk, a, f_red).sparse().tocsc(), rv)
        if not np.isfinite(wk).all():
            raise SimulationError("static Newton iteration diverged", it, None)
    else:
        raise SimulationError(f"static Newton did not converge in {max_iter} iterations (residual {res:.3e})",
                              max_iter, None)
    x = disc.expand(wk[:n], disc.model.mesh.nodes).reshape(-1, 3)
    return StaticResult(x, wk[n:], it, res)
