r"""Numbers that compare two runs of the same movement: effort, timing, shape of the activations.

- effort E = Σ_k h ‖a_k‖² (activation² · s);
- per muscle, the Pearson correlation of its activation time course with a
  reference run's (NaN where either is constant, e.g. an idle muscle);
- per muscle, the onset time: the first time its activation reaches
  ``fraction`` of its peak (only for muscles whose peak reaches ``active``),
  and the lead over the reference, onset_ref − onset (positive: the run
  activates the muscle earlier, i.e. anticipates).
"""
from __future__ import annotations

import numpy as np


def activation_matrix(record) -> np.ndarray:
    return np.asarray(record.activations, dtype=float).reshape(-1, len(record.exciter_names))


def effort(record) -> float:
    """Σ_k h ‖a_k‖²."""
    A = activation_matrix(record)
    return float(record.h * (A ** 2).sum())


def correlations(record, reference) -> dict[str, float]:
    """Per exciter, the correlation of the activation time courses (NaN where one is constant)."""
    A, B = activation_matrix(record), activation_matrix(reference)
    n = min(len(A), len(B))
    out = {}
    for j, name in enumerate(record.exciter_names):
        x, y = A[:n, j], B[:n, j]
        if x.std() < 1e-12 or y.std() < 1e-12:
            out[name] = float("nan")
        else:
            out[name] = float(np.corrcoef(x, y)[0, 1])
    return out


def onsets(record, fraction: float = 0.2, active: float = 0.02) -> dict[str, float]:
    """Per exciter, the first time (s) its activation reaches ``fraction`` × its peak (NaN if the peak < ``active``)."""
    A = activation_matrix(record)
    t = np.asarray(record.times[: len(A)], dtype=float)
    out = {}
    for j, name in enumerate(record.exciter_names):
        peak = A[:, j].max(initial=0.0)
        out[name] = float(t[np.argmax(A[:, j] >= fraction * peak)]) if peak >= active else float("nan")
    return out


def onset_leads(record, reference, fraction: float = 0.2, active: float = 0.02) -> dict[str, float]:
    """onset(reference) − onset(record) per exciter, s (positive: ``record`` starts the muscle earlier)."""
    a, b = onsets(record, fraction, active), onsets(reference, fraction, active)
    return {n: b[n] - a[n] for n in record.exciter_names}
