r"""Stiffness targets: the static stiffness seen by chosen nodes along a direction, as a QP term.

The stiffness k(a) of :mod:`hydrostat.fe.stiffness` is nonlinear (concave) in
the activations. The term uses its exact first-order model about the
previous activations a_prev at the current state,

    k_lin(a) = k(a_prev) + ∇k(a_prev) · (a − a_prev),

whose gradient costs no solve beyond the one that gives k (each fibre's
stiffness is linear in its activation; envelope theorem). The model's error
is exactly the strain energy of the change of deflection shape,

    k_lin(a) − k(a) = (x̂_prev − x̂_a)ᵀ K(a) (x̂_prev − x̂_a) ≥ 0,

so it never underestimates: a step that meets k_lin = k* lands at or below
k*, and the next step (re-linearised about the new activations) closes the
gap — a Newton iteration on a concave function, converging from below.
Measured on the built-in tongue at rest, tip nodes (14), from a = 0 to all
exciters at a: along x, k = 32.8 N/m passive; a = 0.05 gives k = 50.1 against
k_lin = 66.0 (+32 %), a = 0.2: 75.4 against 165 (+119 %), a = 1: 156 against
696. Along z: 9.7 N/m passive; a = 0.05: 20.2 against 26.9 (+33 %). So the
model is good only for small activation changes per step (error ∝ Δa²; on the
beam 1e-4 → < 1e-6 relative), which is what the ramp below is for. Note also
that with every exciter at 1 the built-in tongue's tip reaches only 4.7×
(x) and 7.4× (z) its passive stiffness (at the rest geometry every fibre is
at r = 1, where f_L' = 0, so activation adds only the geometric stiffness
F/l across the fibre), and holding the tip within 0.5 mm (first order,
:func:`hydrostat.fe.stiffness.max_stiffness`) only 1.60× (x) and 2.19× (z):
an 8× target is not reachable there.
The model is also evaluated
at the current state q_k: motion over the step changes K, a second source of
error that the zero-velocity posture keeps small.

The same term works in the local QP and in receding horizons, where every
stage uses the model about the current state (frozen over the horizon, see
:class:`StiffnessTarget`); the whole-movement problem refuses it.
"""
from __future__ import annotations

import numpy as np
import casadi as ca

from .. import validate
from ..fe.stiffness import StiffnessSystem, load_vector, unit_direction
from .prediction import step_response
from .terms import ResidualTerm


def _system(ls, a_prev) -> StiffnessSystem:
    """One static factorisation per step and activation, shared by every stiffness term of the step."""
    cache = ls.__dict__.setdefault("_stiffness_systems", {})
    key = np.asarray(a_prev, dtype=float).tobytes()
    if key not in cache:
        s = ls.state
        nc = ls.disc.n_constraints
        pressure = s.constraint_impulse / ls.h if len(s.constraint_impulse) == nc and nc else None
        cache[key] = StiffnessSystem(ls, a_prev, pressure=pressure)
    return cache[key]


def _pressure_response(ls) -> np.ndarray:
    """∂p/∂a (E, m) of the step's pressures p = λ/h (the step's solution holds −λ: H's multiplier rows)."""
    cache = ls.__dict__.setdefault("_stiffness_systems", {})
    if "dpressure" not in cache:
        _, H = step_response(ls, sensitive=True)  # the controller's, already solved
        cache["dpressure"] = -H[ls.disc.n:] / ls.h
    return cache["dpressure"]


class StiffnessTarget(ResidualTerm):
    r"""Relative stiffness error r = (k_lin(a) − k*) / k* of ``nodes`` along ``direction``.

    As a cost (default): (w/2) r². With ``as_constraint=True``: lower ≤ r ≤
    upper, by default r ≥ 0, i.e. k_lin(a) ≥ k* (activations only add
    stiffness, so an equality would be infeasible whenever k* is below the
    passive value; with any effort term the bound is met with equality when
    it binds); ``upper=0`` makes it k_lin = k*. k* in N/m, the force per mean
    displacement of the nodes along the direction for a load spread evenly
    over them (:func:`hydrostat.fe.stiffness.stiffness`). The linear model
    and its error are described in the module doc: k_lin ≥ k, with the
    difference the energy of the change of deflection shape.

    ``ramp_time`` T > 0 raises the target linearly, k*(t) = k_target·min(1, t/T):
    activations that jump in one step from rest make the semi-implicit step
    violent (the fibre stiffness in the step matrix lags by one step) and the
    linear model poor; a ramp keeps each step's change small.

    ``pressure_response`` (default True) adds to ∇k the change of the
    hydrostatic pressures with the activations over the step: the next
    state's stiffness is measured with the next step's pressures p(a) =
    λ(a)/h, affine in a (the multiplier rows of the step's response H), and
    K holds −Σ_e p_e ∇²V_e, so ∂k/∂a_j gains −Σ_e (∂p_e/∂a_j) x̂_eᵀ∇²V_e x̂_e
    (:meth:`~hydrostat.fe.stiffness.StiffnessSystem.pressure_gradient`).
    Without it the model sees only the fibres' own stiffness and overrates
    what co-contraction gives: squeezing the incompressible tissue raises
    its pressure, whose curvature term lowers k.

    A QP term with per-step data (terms.py, "Per-step data"): ``prepare``
    measures k and ∇k at the current state and a_prev with one solve (and,
    for the pressure response, the step's m + 1 back-solves).

    In a receding horizon (:class:`~hydrostat.control.horizon.HorizonController`)
    the data are prepared once per re-plan at the current state and every
    stage j the term acts at (all, or the terminal one with
    ``stages="terminal"``) uses the same model, k_j ≈ k₀ + ∇k·(a_j − a_prev):
    frozen over the horizon like the motion prediction. Besides the error
    above (now of a_j − a_prev, which grows along the plan), it ignores that
    the state moves over the horizon (K, the fibres' lengths and the
    pressures change) while k's model does not. The whole-movement problem
    refuses the term (it has no factorised step per stage).
    """

    def __init__(self, nodes, direction, k_target: float, weight: float = 1.0, as_constraint: bool = False,
                 lower: float = 0.0, upper: float = np.inf, stages: str = "all", ramp_time: float = 0.0,
                 pressure_response: bool = True):
        nodes = np.atleast_1d(np.asarray(nodes))
        if nodes.size == 0 or nodes.dtype.kind not in "iu":
            raise validate.ParameterError("StiffnessTarget.nodes", nodes.tolist(), "a nonempty list of node indices",
                                          "nodes whose stiffness is targeted")
        self.nodes = nodes.astype(np.int64)
        try:
            self.direction = unit_direction(direction)
        except validate.ParameterError as e:
            raise validate.ParameterError("StiffnessTarget.direction", e.value, e.allowed,
                                          "direction of the targeted stiffness") from None
        self.k_target = validate.positive("StiffnessTarget.k_target", k_target, "target stiffness in N/m")
        self._setup(weight, "constraint" if as_constraint else "cost", stages, lower, upper)
        self.pressure_response = bool(pressure_response)
        self.ramp_time = validate.nonnegative("StiffnessTarget.ramp_time", ramp_time,
                                              "time over which the target rises linearly from 0 to k_target, s")

    def step_parameters(self, m, k):
        return {"k": 1, "gradient": m}

    def prepare(self, ls, a_prev):
        system = _system(ls, a_prev)
        meas = system.measure(load_vector(ls.disc, self.nodes, self.direction))
        gradient = meas.gradient
        if self.pressure_response and ls.disc.n_constraints:
            gradient = gradient + system.pressure_gradient(meas.shape, _pressure_response(ls))
        return {"k": [meas.k], "gradient": gradient}

    def linear_stiffness(self, ctx) -> ca.SX:
        """k_lin(a) as an expression of the stage's activations, about the activations its data were prepared
        at (the step's a_prev; in a horizon, the current state's at every stage)."""
        k0, g = ctx.step_data(self, "k"), ctx.step_data(self, "gradient")
        return k0 + ca.dot(g, ctx.a - ctx.step_activations)

    def target(self, ctx):
        """k* at the end of the stage: k_target, or its linear ramp from 0 over ``ramp_time``."""
        if self.ramp_time == 0:
            return self.k_target
        return self.k_target * ca.fmin(1.0, (ctx.time + ctx.h) / self.ramp_time)

    def _residual(self, ctx):
        return (self.linear_stiffness(ctx) - self.target(ctx)) / self.k_target, None

    def __repr__(self):
        return (f"StiffnessTarget(nodes={self.nodes.tolist()}, direction={self.direction.tolist()}, "
                f"k_target={self.k_target!r}, weight={self.weight!r}, mode={self.mode!r})")
