"""Hill-type fibre force–length curves, as CasADi expressions of r = l / l_opt."""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


def blemker_active(r):
    """Active force–length curve of Blemker et al. 2005.

    f_L(r) = 9(r−0.4)²   for 0.4 < r ≤ 0.6
           = 1 − 4(1−r)² for 0.6 < r < 1.4
           = 9(r−1.6)²   for 1.4 ≤ r < 1.6
           = 0           otherwise.
    Works on CasADi symbols and on numbers (returns a CasADi DM then).
    """
    return ca.if_else(
        ca.logic_and(r > 0.4, r <= 0.6),
        9 * (r - 0.4) ** 2,
        ca.if_else(
            ca.logic_and(r > 0.6, r < 1.4),
            1 - 4 * (1 - r) ** 2,
            ca.if_else(ca.logic_and(r >= 1.4, r < 1.6), 9 * (r - 1.6) ** 2, 0),
        ),
    )


def blemker_active_slope(r: np.ndarray) -> np.ndarray:
    """d f_L / d r of :func:`blemker_active`, numerically (numpy arrays)."""
    r = np.asarray(r, dtype=float)
    return np.select(
        [(r > 0.4) & (r <= 0.6), (r > 0.6) & (r < 1.4), (r >= 1.4) & (r < 1.6)],
        [18 * (r - 0.4), 8 * (1 - r), 18 * (r - 1.6)],
        0.0,
    )


@dataclass(frozen=True)
class PassiveExponential:
    """Passive fibre force f_P(r) = P1 (exp(P2 (r − 1)) − 1) for r > 1, else 0.

    Blemker et al. 2005 use P1 = 0.05, P2 = 6.6 (force relative to F_max).
    ``P1 = 0`` disables the passive term.
    """

    P1: float = 0.0
    """Scale, fraction of F_max."""
    P2: float = 6.6
    """Exponential rate."""

    def __post_init__(self):
        from ..validate import nonnegative, positive

        # a negative P1 or P2 would push the fibre's ends apart, and P2 = 0 switch a nonzero P1 off silently
        nonnegative("PassiveExponential.P1", self.P1, "scale of the passive fibre force (0: off)")
        positive("PassiveExponential.P2", self.P2, "exponential rate of the passive fibre force")

    def __call__(self, r):
        return ca.if_else(r > 1, self.P1 * (ca.exp(self.P2 * (r - 1)) - 1), 0)

    def key(self) -> tuple:
        return ("PassiveExponential", self.P1, self.P2)


def evaluate(curve, r) -> np.ndarray:
    """Evaluate a curve numerically on an array of stretch ratios."""
    r = np.asarray(r, dtype=float)
    s = ca.SX.sym("r")
    f = ca.Function("curve", [s], [curve(s)])
    return np.array(f.map(r.size)(r.reshape(1, -1))).reshape(r.shape)
