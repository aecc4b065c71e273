"""Where a controlled step's time goes: one phase timer and one summary of it.

The tracking controller times each step's phases with :class:`PhaseTimer`;
``hydrostat track --profile`` prints :func:`format_profile` of a run's steps,
and ``studies/bench_inverse.py`` reports :func:`phase_medians` of the same
numbers, so the command line and the benchmark show one measurement.

Phases, in milliseconds:

- ``assembly``: element and segment kernels, the step matrix and right-hand side;
- ``factor``: the factorisation of the step matrix;
- ``h``: the response: the m + 1 back-solves of the activation response and H_m = J_m H_u, or with the
  adjoint response (``ControllerSettings.target_response``) k + 1 back-solves, H_m and the step's solve;
- ``qp``: the activation problem;
- ``finish``: refinement and volume iterations of the chosen step, its checks;
- ``total``: the whole step.
"""
from __future__ import annotations

import time

import numpy as np

PHASES = ("assembly", "factor", "h", "qp", "finish")
LABELS = {"assembly": "assembly", "factor": "factorisation", "h": "H (back-solves of the response, H_m)", "qp": "QP",
          "finish": "finish (refinement, volume iterations, checks)", "total": "total"}


class PhaseTimer:
    """Accumulates wall-clock milliseconds per phase; ``lap(phase)`` charges the time since the last mark."""

    def __init__(self):
        self.ms: dict[str, float] = {}
        self._start = self._mark = time.perf_counter()

    def add(self, phase: str, seconds: float) -> None:
        self.ms[phase] = self.ms.get(phase, 0.0) + 1e3 * seconds

    def mark(self) -> None:
        """Start the next phase now (time since the last mark is charged to no phase)."""
        self._mark = time.perf_counter()

    def lap(self, phase: str | None = None) -> float:
        """The seconds since the last mark, charged to ``phase`` (to none without it); marks now."""
        now = time.perf_counter()
        dt, self._mark = now - self._mark, now
        if phase is not None:
            self.add(phase, dt)
        return dt

    def result(self) -> dict[str, float]:
        """Milliseconds per phase (in :data:`PHASES` order, all present) and ``total`` since the timer began."""
        out = {p: self.ms.get(p, 0.0) for p in PHASES}
        out.update({p: v for p, v in self.ms.items() if p not in out})
        out["total"] = 1e3 * (time.perf_counter() - self._start)
        return out


def _rows(timings: list[dict], skip_first: bool) -> list[dict]:
    rows = [t for t in timings if t]
    return rows[1:] if skip_first and len(rows) > 1 else rows  # the first step pays one-off analysis


def phase_medians(timings: list[dict], skip_first: bool = True) -> dict[str, float]:
    """Median milliseconds per phase over the steps (the first skipped: one-off symbolic analysis, warm-up)."""
    rows = _rows(timings, skip_first)
    if not rows:
        return {}
    return {k: float(np.median([t[k] for t in rows])) for k in rows[0]}


def format_profile(timings: list[dict], skip_first: bool = True) -> str:
    """A table of the per-phase medians, quartiles and shares of the total."""
    rows = _rows(timings, skip_first)
    if not rows:
        return "no timed steps"
    med = phase_medians(rows, skip_first=False)
    total = med.get("total", 0.0)
    lines = [f"per-step phases over {len(rows)} steps (ms; first step excluded):",
             f"  {'phase':50s} {'median':>8s} {'25%':>8s} {'75%':>8s} {'share':>6s}"]
    for k in [*(p for p in PHASES if p in med), *(p for p in med if p not in PHASES and p != "total"), "total"]:
        if k not in med:
            continue
        v = np.array([t[k] for t in rows])
        share = f"{100 * med[k] / total:5.0f}%" if total > 0 and k != "total" else ""
        lines.append(f"  {LABELS.get(k, k):50s} {med[k]:8.2f} {np.percentile(v, 25):8.2f} "
                     f"{np.percentile(v, 75):8.2f} {share:>6s}")
    return "\n".join(lines)


def factorisation_ms(step, reps: int = 10, solver=None) -> float:
    """Median milliseconds of ``reps`` numeric factorisations of a factorised step's matrix, by the step's own
    path (:meth:`hydrostat.fe.step.LinearisedStep.refactorize`: the fused SPD parts where the solver takes
    them; the symbolic analysis is not counted): the unit of the benchmarks' machine-independent
    ``total_over_factorisation``. ``solver``: factorise into that one (after one untimed factorisation
    for its analysis) instead of the step's own, e.g. a fresh default solver, so that runs whose solvers
    differ (a lagged run's keep to one MKL thread) share one unit."""
    if solver is not None:
        step.refactorize(solver)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        step.refactorize(solver)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def growth_exponents(small: dict, large: dict, phases) -> dict:
    """Exponents p of cost ∝ hexes^p between two benchmark rows of the same case on two meshes (rows with
    ``hexes``, ``{phase}_ms`` medians and ``total_ms_runs``): ``{phase}_exponent`` from the medians, and
    ``total_exponent_runs`` one per repeat, the two rows' runs paired in order (the benchmarks run the
    meshes of one repeat together, so each pair met the same load)."""
    ratio = np.log(large["hexes"] / small["hexes"])
    return {**{f"{k}_exponent": float(np.log(large[f"{k}_ms"] / small[f"{k}_ms"]) / ratio) for k in phases},
            "total_exponent_runs": [float(np.log(b / a) / ratio)
                                    for a, b in zip(small["total_ms_runs"], large["total_ms_runs"])]}
