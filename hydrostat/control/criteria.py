"""Further cost criteria for redundancy studies (beyond terms.py's L2, L1, WeightedL2, Effort)."""
from __future__ import annotations

import casadi as ca

from .. import validate
from .terms import Term


class Cubic(Term):
    """w Σ_i a_i³: Crowninshield & Brand's (1981) endurance criterion. Not quadratic: needs solver='ipopt'."""

    def __init__(self, weight: float = 1.0):
        self.weight = validate.nonnegative("Cubic.weight", weight, "weight of Σ a³")

    def _objective(self, ctx):
        return self.weight * ca.sum1(ctx.a ** 3)
