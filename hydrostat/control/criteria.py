r"""Further cost criteria for redundancy studies (beyond terms.py's L2, L1, WeightedL2, Effort).

- :class:`Cubic`: Σ a³ (Crowninshield & Brand 1981), needs Ipopt;
- :class:`MinMax`: the largest activation, max_i a_i, as the exact LP/QP
  reformulation with one auxiliary variable t (min t s.t. a_i ≤ t).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .. import validate
from .terms import VARIABLE_SCOPES, Constraint, Term


class Cubic(Term):
    """w Σ_i a_i³: Crowninshield & Brand's (1981) endurance criterion. Not quadratic: needs solver='ipopt'."""

    def __init__(self, weight: float = 1.0):
        self.weight = validate.nonnegative("Cubic.weight", weight, "weight of Σ a³")

    def _objective(self, ctx):
        return self.weight * ca.sum1(ctx.a ** 3)


class MinMax(Term):
    r"""w max_i a_i + (ε/2) aᵀa: minimise the largest activation (the min–max / "minimum fatigue" criterion).

    Exact reformulation with one auxiliary decision variable t ∈ [0, 1]
    (terms.py, "Auxiliary variables"):

        min  w t + (ε/2) aᵀa     s.t.  a_i − t ≤ 0  (i = 1 … m),

    which equals w max_i a_i + (ε/2) aᵀa at the optimum (t = max_i a_i,
    because a ≥ 0 and t is pushed down). An LP in t, a QP with the other
    terms. max_i a_i alone has many minimisers (all a with the same largest
    entry); the small L2 part ``regularisation`` ε picks the one of least
    norm among them (within O(ε/w) of the min–max optimum).

    In a receding horizon of N stages, ``over`` says what is minimised:
    ``"stage"`` (default) gives each stage its own t_j, i.e. w Σ_j max_i a_ij
    (like L2, a sum over the stages); ``"horizon"`` one t for the whole plan,
    w max_ij a_ij (its w t counted once, at the terminal stage). In the local
    problem the two are the same. The whole-movement problem does not carry
    auxiliary variables and refuses the term.
    """

    def __init__(self, weight: float = 1.0, regularisation: float = 1e-6, over: str = "stage"):
        self.weight = validate.nonnegative("MinMax.weight", weight, "weight of the largest activation, w·max a")
        self.regularisation = validate.nonnegative("MinMax.regularisation", regularisation,
                                                   "weight ε of the tie-breaking (ε/2)‖a‖²")
        self.over = validate.choice("MinMax.over", over, VARIABLE_SCOPES,
                                    "the largest activation of each stage, or of the whole horizon")

    def variables(self, m, k):
        return {"t": (1, 0.0, 1.0, self.over)}

    def _objective(self, ctx):
        own = self.weight * ctx.variable(self, "t") if self.over == "stage" else 0.0
        return own + 0.5 * self.regularisation * ca.dot(ctx.a, ctx.a)

    def _terminal(self, ctx):
        return self.weight * ctx.variable(self, "t") if self.over == "horizon" else None

    def _constraints(self, ctx):
        t = ctx.variable(self, "t")
        return [Constraint(ctx.a - ca.repmat(t, ctx.m, 1), np.full(ctx.m, -np.inf), np.zeros(ctx.m))]
