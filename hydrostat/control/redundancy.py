r"""Redundancy analysis of one step's activation problem: feasible activation ranges and muscle effectiveness.

Both work on the controller's linearised step at a state (:meth:`TrackingController.response`):
the target rows move with v = J_m u₀ + H_m a, and v̄ = v* − J_m u₀ is what the activations must add.

Feasible ranges (Sohn, McKay & Ting 2013, for the tongue). With the tracking residual
f(a) = ½ Σ_r W_r (v̄ − H_m a)_r² and its optimum over the activation box B = [lower, upper],
f* = min_B f, the activations that track within (1 + ε) of the optimum are

    F_ε = { a ∈ B : f(a) ≤ (1 + ε) f* },

a convex set (a sublevel set of a convex quadratic). For each muscle i its range is
[min_{F_ε} a_i, max_{F_ε} a_i]: 2m small convex problems. A muscle whose minimum is > 0 is
*necessary*: no activation pattern that tracks that well does without it. For ε = 0, or when the
target is reached exactly (f* = 0), F_ε = {a ∈ B : H_m a = H_m a*} (f is strictly convex in
y = H_m a, so its minimisers share one image y*) and each range is an LP; otherwise each is a
quadratically constrained LP, solved by Ipopt.

Effectiveness. Column j of H_m is the target rows' velocity after one step per unit activation of
muscle j (with the step's inertia and damping, from the state's velocity zeroed out by v̄). For
node targets in x, y, z the mean over the nodes is the tip's velocity per unit activation
e_j ∈ R³, split into its part along the task direction d and its size across it:
e_j·d and ‖e_j − (e_j·d) d‖.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.optimize import linprog, lsq_linear

from .. import validate
from ..errors import HydrostatError


@dataclass
class FeasibleRanges:
    epsilon: float
    lower: np.ndarray
    """min a_i over F_ε (m,)."""
    upper: np.ndarray
    """max a_i over F_ε (m,)."""
    optimum: np.ndarray
    """a* minimising the tracking residual over the box (m,) (one of them when not unique)."""
    residual: float
    """f* = ½ Σ W_r (v̄ − H_m a*)_r²."""
    names: tuple[str, ...] = ()

    @property
    def necessary(self) -> np.ndarray:
        """Mask of the muscles whose minimum over F_ε is > 0 (above ``NECESSARY_THRESHOLD``)."""
        return self.lower > NECESSARY_THRESHOLD

    def as_dict(self) -> dict:
        names = self.names or tuple(str(i) for i in range(len(self.lower)))
        return {"epsilon": self.epsilon, "residual": self.residual,
                "ranges": {n: [float(lo), float(hi)] for n, lo, hi in zip(names, self.lower, self.upper)},
                "optimum": dict(zip(names, map(float, self.optimum))),
                "necessary": [n for n, x in zip(names, self.necessary) if x]}


NECESSARY_THRESHOLD = 1e-6
"""An activation minimum above this counts as > 0 (the solvers' tolerance is ~1e-9)."""

_QCLP: dict = {}


def _qclp(k: int, m: int) -> ca.Function:
    """min cᵀa s.t. ½‖w ∘ (v − H a)‖² ≤ bound, lbx ≤ a ≤ ubx, built once per (k, m)."""
    if (k, m) not in _QCLP:
        a = ca.SX.sym("a", m)
        H = ca.SX.sym("H", k, m)
        v, w, c = ca.SX.sym("v", k), ca.SX.sym("w", k), ca.SX.sym("c", m)
        r = w * (v - ca.mtimes(H, a))
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-10,
                "error_on_fail": False}
        _QCLP[(k, m)] = ca.nlpsol("feasible_range", "ipopt",
                                  {"x": a, "p": ca.vertcat(ca.vec(H), v, w, c), "f": ca.dot(c, a),
                                   "g": 0.5 * ca.dot(r, r)}, opts)
    return _QCLP[(k, m)]


def tracking_optimum(H_m, v_bar, lower=0.0, upper=1.0, row_weights=None):
    """(a*, f*): the bounded least-squares optimum of ½ Σ W_r (v̄ − H_m a)_r² (scipy BVLS)."""
    H, v, w, lo, hi = _data(H_m, v_bar, lower, upper, row_weights)
    a = lo.copy()  # fixed exciters (lower = upper, e.g. paralysed) stay there; BVLS needs lower < upper
    free = lo < hi
    if free.any():
        rhs = w * (v - H[:, ~free] @ lo[~free])
        a[free] = lsq_linear(w[:, None] * H[:, free], rhs, bounds=(lo[free], hi[free]), method="bvls", tol=1e-13).x
    a = np.clip(a, lo, hi)
    return a, 0.5 * float(np.sum((w * (v - H @ a)) ** 2))


def _data(H_m, v_bar, lower, upper, row_weights):
    H = np.atleast_2d(np.asarray(H_m, dtype=float))
    k, m = H.shape
    v = np.asarray(v_bar, dtype=float).ravel()
    if v.shape != (k,):
        raise HydrostatError(f"v_bar has {v.size} entries, H_m has {k} rows")
    w = np.ones(k) if row_weights is None else np.sqrt(validate.reals("row_weights", row_weights,
                                                                      "weight W_r of each target row",
                                                                      minimum=0.0, shape=(k,)))
    lo = np.broadcast_to(np.asarray(lower, dtype=float), (m,)).copy()
    hi = np.broadcast_to(np.asarray(upper, dtype=float), (m,)).copy()
    if (lo > hi).any():
        raise HydrostatError("activation bounds are empty (lower > upper)")
    return H, v, w, lo, hi


def feasible_ranges(H_m, v_bar, epsilon: float, lower=0.0, upper=1.0, row_weights=None,
                    names=()) -> FeasibleRanges:
    """Each muscle's [min, max] activation over F_ε (module doc) for one step's H_m (k, m) and v̄ (k,).

    ``lower``/``upper``: the activation box (scalars or (m,), e.g. 0 for a paralysed muscle);
    ``row_weights`` W_r of the residual (default ones, the MotionTarget's). ε ≥ 0.
    """
    epsilon = validate.nonnegative("epsilon", epsilon, "relative slack ε of the tracking residual, f ≤ (1 + ε) f*")
    H, v, w, lo, hi = _data(H_m, v_bar, lower, upper, row_weights)
    k, m = H.shape
    a_opt, f_opt = tracking_optimum(H, v, lo, hi, None if row_weights is None else w ** 2)
    scale = max(0.5 * float(np.sum((w * v) ** 2)), 1e-300)
    exact = epsilon == 0.0 or f_opt <= 1e-14 * scale
    out_lo, out_hi = np.empty(m), np.empty(m)
    if exact:
        y = H @ a_opt
        for i in range(m):
            for sign, dest in ((1.0, out_lo), (-1.0, out_hi)):
                res = linprog(sign * np.eye(m)[i], A_eq=H, b_eq=y, bounds=list(zip(lo, hi)), method="highs")
                if res.status != 0:
                    raise HydrostatError(f"feasible range LP for exciter {i} failed: {res.message}")
                dest[i] = res.x[i]
    else:
        solver = _qclp(k, m)
        bound = (1.0 + epsilon) * f_opt
        for i in range(m):
            for sign, dest in ((1.0, out_lo), (-1.0, out_hi)):
                c = sign * np.eye(m)[i]
                sol = solver(x0=a_opt, p=np.r_[H.ravel(order="F"), v, w, c], lbx=lo, ubx=hi, lbg=-np.inf, ubg=bound)
                if not solver.stats()["success"]:
                    raise HydrostatError(f"feasible range of exciter {i} (ε = {epsilon}): Ipopt "
                                         f"{solver.stats()['return_status']}")
                dest[i] = float(np.clip(np.asarray(sol["x"]).ravel()[i], lo[i], hi[i]))
    return FeasibleRanges(epsilon, out_lo, out_hi, a_opt, f_opt, tuple(names))


@dataclass
class Effectiveness:
    along: np.ndarray
    """e_j·d (m,): tip velocity along the task direction per unit activation, m/s."""
    across: np.ndarray
    """‖e_j − (e_j·d) d‖ (m,): its size across the task direction, m/s."""
    vectors: np.ndarray
    """e_j (m, 3): mean tip velocity per unit activation."""
    direction: np.ndarray
    names: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        names = self.names or tuple(str(i) for i in range(len(self.along)))
        return {"direction": self.direction.tolist(),
                "along_m_per_s": dict(zip(names, map(float, self.along))),
                "across_m_per_s": dict(zip(names, map(float, self.across))),
                "vectors_m_per_s": {n: list(map(float, e)) for n, e in zip(names, self.vectors)}}


def effectiveness(H_m, targets, direction, names=()) -> Effectiveness:
    """Each muscle's mean tip velocity per unit activation (columns of H_m), along and across ``direction``.

    ``targets``: the rows of H_m (:class:`~hydrostat.control.targets.Targets`); the mean is over all its
    rows' points, each row contributing its velocity component along its own direction (for node
    targets in x, y, z that is the mean nodal velocity vector).
    """
    from ..fe.stiffness import unit_direction

    d = unit_direction(direction)
    H = np.atleast_2d(np.asarray(H_m, dtype=float))
    if H.shape[0] != len(targets):
        raise HydrostatError(f"H_m has {H.shape[0]} rows, the targets {len(targets)}")
    n_points = len(targets.target_nodes)
    E = (np.asarray(targets.directions).T @ H).T / n_points  # (m, 3): Σ_r d_r (H_m)_rj / points
    along = E @ d
    across = np.linalg.norm(E - np.outer(along, d), axis=1)
    return Effectiveness(along, across, E, d, tuple(names))

