r"""The target rows' response over N steps, with the step's linearisation frozen.

At the current state (q₀, u₀) the step system [M̂ Gᵀ; G 0] is factorised once
(:class:`~hydrostat.fe.step.LinearisedStep`). Freezing M̂, the activation
forces A, the constraint gradients G and the stiffness K = K_t + K_f(a_K) over
the horizon and linearising f(q_j) ≈ f(q₀) − K d_j and V(q_j) ≈ V(q₀) + G d_j
(d_j = q_j − q₀), stage j of the horizon is

    [M̂ Gᵀ] [ u_{j+1}]   [M u_j + h f(q₀) − h K d_j + h A a_j]
    [G  0] [−λ_{j+1}] = [(V₀ − V(q₀))/h − G d_j / h          ],   d_{j+1} = d_j + h u_{j+1}.

Stage 0 is exactly the numeric step, so a one-stage horizon is the local
controller. The system is linear and time-invariant in (d, u, a), so the
response of stage j to a_i depends only on j − i (block Toeplitz): the free
response (a = 0) and the m impulse responses each take one back-solve per
stage, N (m + 1) in all, with the one factorisation. The outputs are, per
stage j, the target-row velocity v_j = J_m u_{j+1} and position
p_{j+1} = J_m q_{j+1}:

    v_j = v_free,j + Σ_{i ≤ j} Hv_{j−i} a_i,   p_{j+1} = p_free,j + Σ_{i ≤ j} Hp_{j−i} a_i.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..fe.step import LinearisedStep

def step_response(ls: LinearisedStep, sensitive: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(x₀, H) of the factorised step ``ls`` as the controllers use it: the step's solution
    x(a) = x₀ + H a (:meth:`~hydrostat.fe.step.LinearisedStep.activation_response`), solved once per step
    and shared by the local controller, a horizon's first stage and the terms' step data.

    Unrefined unless ``sensitive``: its relative error, ~2e-7 on the 740-hex tongue (the solver's
    regularisation, δ = 1e-8, times the constraints' conditioning), moves the chosen activations by as
    little, while the step taken, x₀ + H a, is refined against the exact right-hand side for that a
    (:meth:`~hydrostat.fe.step.Simulator.guarded`): the movement is the exact step of the chosen
    activations. Refining H too costs one more (m + 1)-column solve and two (m + 1)-column residuals per
    step (protrusion, interleaved runs: the "h" phase 14.6 → 5.6 ms before PARDISO's own refinement was
    switched off; tracked positions moved by 1.3e-11 m RMS). ``sensitive`` is for problems with per-step
    data (:class:`~hydrostat.control.stiffness.StiffnessTarget`): a stiffness constraint held near the
    posture's stability limit amplifies a perturbation of the activations ~3× per step on average (10× in
    bursts; built-in tongue, x-stiffness at 0.9 of its maximum: 5e-11 at step 6, 8e-3 at step 22), so the
    unrefined response's 2e-7 makes the run differ at O(1e-2) within ~10 steps (in one build the tongue went
    statically unstable at step 28), while from the refined response's rounding-level error (1e-16) that
    takes ~18 steps more (tests/control/test_stiffness.py).
    """
    return ls.activation_response(refine=sensitive)


@dataclass
class HorizonResponse:
    """Free and impulse responses of the target rows over N stages."""

    v_free: np.ndarray
    """(N, k) velocities with all activations zero."""
    p_free: np.ndarray
    """(N, k) positions at the stages' ends with all activations zero."""
    Hv: np.ndarray
    """(N, k, m): Hv[l] = ∂v_{i+l} / ∂a_i."""
    Hp: np.ndarray
    """(N, k, m): Hp[l] = ∂p_{i+l+1} / ∂a_i."""
    first: np.ndarray
    """(n + c, m + 1): stage 0's solution [x₀ | H] (the local controller's activation response)."""

    @property
    def n_stages(self) -> int:
        return self.v_free.shape[0]

    def condensed(self, which: str) -> tuple[np.ndarray, np.ndarray]:
        """(free (N·k,), T (N·k, N·m)): the stacked outputs as an affine map of the stacked activations."""
        free, blocks = (self.v_free, self.Hv) if which == "velocity" else (self.p_free, self.Hp)
        N, k, m = blocks.shape
        T = np.zeros((N * k, N * m))
        for l in range(N):
            for i in range(N - l):
                T[(i + l) * k:(i + l + 1) * k, i * m:(i + 1) * m] = blocks[l]
        return free.ravel(), T


def horizon_response(ls: LinearisedStep, J, p_now: np.ndarray, n_stages: int,
                     sensitive: bool = False) -> HorizonResponse:
    """The frozen-linearisation response of the target rows (module doc) with N(m + 1) back-solves.

    ``J`` is the target map on the free dofs (k × n), ``p_now`` = J_m q₀ (k,); ``sensitive`` as in
    :func:`step_response`, for stage 0 (the local controller's response).
    """
    disc, h = ls.disc, ls.h
    n = disc.n
    x0, H0 = step_response(ls, sensitive)  # the local controller's, shared
    first = np.column_stack([x0, H0])
    X = first
    U = X[:n]
    D = h * U
    k, m = J.shape[0], disc.m
    v_free, p_free = np.zeros((n_stages, k)), np.zeros((n_stages, k))
    Hv, Hp = np.zeros((n_stages, k, m)), np.zeros((n_stages, k, m))

    def record(j):
        JU, JD = J @ U, J @ D
        v_free[j], p_free[j] = JU[:, 0], p_now + JD[:, 0]
        Hv[j], Hp[j] = JU[:, 1:], JD[:, 1:]

    record(0)
    if n_stages > 1:
        K = ls.stiffness()
        G = ls.constraint_matrix
        M = disc.M
        shift = ls.rhs0.copy()  # the free column's constant part: h f(q₀) and the volume error
        shift[:n] -= M @ disc.reduce(ls.state.u.ravel())
        rhs = np.zeros_like(X)
        for j in range(1, n_stages):
            rhs[:n] = M @ U - h * (K @ D)
            if rhs.shape[0] > n:
                rhs[n:] = -(G @ D) / h
            rhs[:, 0] += shift
            # unrefined: the regularised solve's ~1e-8 relative error is far below the frozen
            # linearisation's; stage 0 (the local controller's response) stays refined
            X = ls.solve(rhs, refine=False)
            U = X[:n]
            D = D + h * U
            record(j)
    return HorizonResponse(v_free, p_free, Hv, Hp, first)
