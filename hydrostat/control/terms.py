r"""Objective terms: the extension point of the activation problems.

A term turns CasADi expressions of the activations a (and of per-step data)
into a contribution to the objective and, optionally, constraints and
bounds. The controller adds up the terms of a problem; the same term
objects serve the local QP and later horizon problems, because they only
see a :class:`TermContext`.

Writing a term (the README shows one)::

    class PreferGGP(Term):
        def _objective(self, ctx):
            return -0.01 * ctx.a[ctx.index("GGP")]

Per-step data in the context are CasADi *parameters* (symbols whose values
change every step), so a problem is built and its solver initialised once
and then only re-evaluated. For the QP solvers, objectives must be at most
quadratic in a and constraints affine in a; Ipopt accepts any smooth term.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from ..errors import HydrostatError


@dataclass
class Constraint:
    """lower ≤ expr ≤ upper, elementwise (use ±inf for one-sided)."""

    expr: ca.SX
    lower: np.ndarray
    upper: np.ndarray


@dataclass
class TermContext:
    """What a term may use. Symbols are CasADi SX of the shapes given."""

    a: ca.SX
    """Activations (m,), the decision variables."""
    H_m: ca.SX
    """Target response (k, m): v⁺ = v₀ + H_m a (parameter)."""
    v_bar: ca.SX
    """Velocity still to be produced, v* − J_m u₀ (k,) (parameter)."""
    a_prev: ca.SX
    """Activations of the previous step (m,) (parameter)."""
    exciter_names: tuple[str, ...]
    """Names of the m exciters, in the order of a."""
    max_force: np.ndarray
    """Total maximum force of each exciter, N (m,) (constant)."""
    target_labels: tuple[str, ...]
    """A name per target row, e.g. ``"338.x"`` (k,)."""
    target_nodes: np.ndarray
    """Node index of each target row (k,)."""
    target_axes: np.ndarray
    """Unit direction of each target row (k, 3)."""
    h: float = 0.01
    """Time step, s."""

    @property
    def m(self) -> int:
        return self.a.numel()

    def index(self, name: str) -> int:
        """Position of exciter ``name`` in a; an unknown name lists the valid ones."""
        try:
            return self.exciter_names.index(name)
        except ValueError:
            raise HydrostatError(
                f"unknown muscle/exciter {name!r}; this model's exciters are: {', '.join(self.exciter_names)}"
            ) from None

    def vector(self, values: Mapping[str, float] | Sequence[float] | float, default: float) -> np.ndarray:
        """Per-exciter numbers from a scalar, a full sequence, or a {name: value} mapping."""
        if isinstance(values, Mapping):
            out = np.full(self.m, float(default))
            for name, v in values.items():
                out[self.index(name)] = float(v)
            return out
        arr = np.broadcast_to(np.asarray(values, dtype=float), (self.m,)) if np.ndim(values) == 0 else \
            np.asarray(values, dtype=float)
        if arr.shape != (self.m,):
            raise HydrostatError(f"expected {self.m} values (one per exciter: {', '.join(self.exciter_names)}), "
                                 f"got {arr.size}")
        return arr.copy()


@dataclass
class Contribution:
    objective: ca.SX
    constraints: list[Constraint] = field(default_factory=list)
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None


class Term:
    """Base class. Public ``contribute`` calls the protected hooks a subclass overrides:
    ``_objective`` (a scalar expression), ``_constraints`` (a list of
    :class:`Constraint`) and ``_bounds`` ((lower, upper) arrays, or None)."""

    def contribute(self, ctx: TermContext) -> Contribution:
        obj = self._objective(ctx)
        obj = ca.SX(0) if obj is None else ca.SX(obj)
        if obj.numel() != 1:
            raise HydrostatError(f"{type(self).__name__}._objective must return a scalar, got shape {obj.shape}")
        bounds = self._bounds(ctx)
        lower, upper = (None, None) if bounds is None else bounds
        return Contribution(obj, list(self._constraints(ctx) or []), lower, upper)

    def _objective(self, ctx: TermContext):
        return None

    def _constraints(self, ctx: TermContext) -> list[Constraint]:
        return []

    def _bounds(self, ctx: TermContext):
        return None

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"{type(self).__name__}({fields})"


class MotionTarget(Term):
    r"""(w/2) Σ_r W_r (v̄_r − (H_m a)_r)²: the paper's tracking term.

    ``node_weights`` maps target node index → weight and ``axis_weights``
    gives (w_x, w_y, w_z); the row weight is W_r = w_node · Σ_i w_i d_{r,i}²
    (for axis-aligned rows simply the node's weight times the axis's).
    """

    def __init__(self, weight: float = 1.0, node_weights: Mapping[int, float] | None = None,
                 axis_weights: Sequence[float] = (1.0, 1.0, 1.0)):
        self.weight, self.node_weights, self.axis_weights = float(weight), dict(node_weights or {}), axis_weights

    def row_weights(self, ctx: TermContext) -> np.ndarray:
        w_node = np.array([self.node_weights.get(int(n), 1.0) for n in ctx.target_nodes])
        w_axis = np.asarray(ctx.target_axes) ** 2 @ np.asarray(self.axis_weights, dtype=float)
        return w_node * w_axis

    def _objective(self, ctx):
        r = ctx.v_bar - ctx.H_m @ ctx.a
        return 0.5 * self.weight * ca.dot(self.row_weights(ctx) * r, r)


class L2(Term):
    """(w/2) aᵀa: the paper's regulariser, spreading load over muscles."""

    def __init__(self, weight: float):
        self.weight = float(weight)

    def _objective(self, ctx):
        return 0.5 * self.weight * ca.dot(ctx.a, ctx.a)


class WeightedL2(Term):
    """(1/2) Σ_i w_i a_i²; ``weights`` a scalar, one per exciter, or {name: w} (others ``default``)."""

    def __init__(self, weights, default: float = 0.0):
        self.weights, self.default = weights, default

    def _objective(self, ctx):
        w = ctx.vector(self.weights, self.default)
        return 0.5 * ca.dot(w * ctx.a, ctx.a)


class L1(Term):
    """Σ_i w_i |a_i| = Σ_i w_i a_i, because activations are bounded below by 0:
    favours few active muscles (sparse solutions). ``weights`` as in WeightedL2."""

    def __init__(self, weights=1.0, default: float = 0.0):
        self.weights, self.default = weights, default

    def _objective(self, ctx):
        return ca.dot(ctx.vector(self.weights, self.default), ctx.a)


class ActivationRate(Term):
    """(w/2) ‖a − a_prev‖²: smooth activations in time (h-independent if w ∝ 1/h²)."""

    def __init__(self, weight: float):
        self.weight = float(weight)

    def _objective(self, ctx):
        d = ctx.a - ctx.a_prev
        return 0.5 * self.weight * ca.dot(d, d)


class Effort(Term):
    """(w/2) Σ_i (F_max,i a_i)²: effort in force units (N²), so strong muscles cost more per unit activation."""

    def __init__(self, weight: float):
        self.weight = float(weight)

    def _objective(self, ctx):
        f = ctx.max_force * ctx.a
        return 0.5 * self.weight * ca.dot(f, f)


class Bounds(Term):
    """Per-exciter activation bounds, e.g. ``Bounds(upper={"GGP": 0})`` for a paralysed muscle.

    Bounds of several terms intersect (largest lower, smallest upper).
    """

    def __init__(self, lower: Mapping[str, float] | None = None, upper: Mapping[str, float] | None = None):
        self.lower, self.upper = dict(lower or {}), dict(upper or {})

    def _bounds(self, ctx):
        return ctx.vector(self.lower, 0.0), ctx.vector(self.upper, 1.0)


def Paralysis(*names: str) -> Bounds:
    """The named exciters are held at zero activation (e.g. after nerve damage or resection)."""
    return Bounds(upper={n: 0.0 for n in names})
