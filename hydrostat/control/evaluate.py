r"""A finished movement scored by terms: the one objective that every method is compared on.

Whatever produced a run (the local controller, a horizon, trajectory
optimisation), its record holds the activations a_k and the target rows'
positions p_k. With v_k = (p_{k+1} − p_k)/h (exact for the step q_{k+1} =
q_k + h u_{k+1}) every stage's quantities z_k = (a_k, a_{k−1}, v_k, p_{k+1})
are known, and the terms give

    J = Σ_terms [ Σ_k ℓ(z_k; π_k) + ℓ_T(z_{K−1}) + ℓ_traj(z_0 … z_{K−1}) ]

through the same stage functions as the horizon and trajectory problems
(:class:`~hydrostat.control.stages.StageTerms`, problem = 'trajectory'),
with π_k = (v*_k, p*(t_{k+1}), k, t_k) and v*_k = (p*(t_{k+1}) − p*(t_k))/h (no
feedback: the score is of the movement, not of a controller).
"""
from __future__ import annotations

import numpy as np

from ..errors import HydrostatError
from .stages import StageTerms
from .targets import Targets
from .terms import Term


def stage_quantities(record, a_initial: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """z (K, nz) and π (K, npi) of every step of a run record (module doc)."""
    A = np.asarray(record.activations, dtype=float).reshape(-1, len(record.exciter_names))
    P = np.asarray(record.actual, dtype=float)
    Pt = np.asarray(record.targets, dtype=float)
    K = len(A)
    if K == 0 or P.shape[0] != K + 1 or Pt.shape[0] != K + 1:
        raise HydrostatError(f"run record of {record.task} has {K} activation rows and {P.shape[0]} positions: "
                             "a record to score needs one more position than activation rows")
    h = float(record.h)
    a_prev = np.vstack([np.zeros(A.shape[1]) if a_initial is None else a_initial, A[:-1]])
    V = np.diff(P, axis=0) / h
    Vt = np.diff(Pt, axis=0) / h
    times = np.asarray(record.times[:-1], dtype=float)
    z = np.hstack([A, a_prev, V, P[1:]])
    pi = np.column_stack([Vt, Pt[1:], np.arange(K), times])
    return z, pi


def score(record, terms: list[Term], targets: Targets, max_force: np.ndarray) -> dict:
    """J of a run under ``terms`` (module doc), in total and per term (by the term's repr)."""
    z, pi = stage_quantities(record)
    K = len(z)
    parts = {}
    for term in terms:
        st = StageTerms([term], record.exciter_names, max_force, targets, record.h, K, "trajectory")
        value = 0.0
        for kind, rows in (("interior", slice(0, K - 1)), ("terminal", slice(K - 1, K))):
            fns = st.interior if kind == "interior" else st.terminal
            if fns is None or rows.start >= rows.stop:
                continue
            f = fns.objective.map(rows.stop - rows.start)(z[rows].T, pi[rows].T)[0]
            value += float(np.asarray(f).sum())
        if st.trajectory is not None:
            value += float(st.trajectory(z.ravel(), pi.ravel())[0])
        parts[repr(term)] = value
    return {"objective": float(sum(parts.values())), "terms": parts}
