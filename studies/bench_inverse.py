"""Benchmark of the tracking controller against the paper's timings (SPEC §4).

For each model (ArtiSynth tongue when its data are available, the built-in
tongue) and activation count (11 bilateral: protrusion; 22 unilateral: left
lateral bending) it runs the whole task under control, then replays the
recorded activations open loop in the same process, and reports medians
over the run (first step excluded: one-off symbolic analysis) of

- ``forward_ms``: one forward step (assembly, factorisation, solve, volume
  iterations, checks), from the replay;
- ``h_ms``: the controller's m + 1 back-solves and H_m = J_m H_u;
- ``qp_ms``: the activation QP;
- ``total_ms``: one controlled step, everything included;
- ``controller_over_forward``: (h_ms + qp_ms) / forward_ms, the cost the
  controller adds per step relative to simulating it (the paper's
  controller/forward ratio: 386/104 = 3.7 with 11 and 643/104 = 6.2 with 22
  activations; the ideal is the cost of m + 1 back-solves, far below 1);
- ``realtime_factor``: total_ms / 10 ms (below 1 is faster than real time);
- ``total_ms_p95``, ``total_ms_max`` and ``late_step_share``: a run's 95th percentile and slowest
  controlled step, and the share of its steps slower than the 10 ms time step (first step excluded; a row
  holds the medians over its runs): what a paced, interactive loop meets beyond the median;
- ``factorisation_ms``: one numeric factorisation of the last step's matrix by the step's own path, into
  a default solver (PARDISO's threads by size, for either step matrix: a lagged run's own solvers keep to
  one thread), repeated after the run in the same process (median), and
  ``total_over_factorisation`` = total_ms / factorisation_ms, a figure that
  depends little on the machine;
- ``factor_mflop`` and ``ordering``: PARDISO's count of that factorisation's operations and the
  fill-reducing ordering the solver kept (:mod:`hydrostat.fe.ordering`); ``factorisation_pardiso_ordering_ms``
  and ``factor_mflop_pardiso_ordering``: the same factorisation in PARDISO's own ordering, the unit the
  real-time issue's targets were set in, and ``total_over_factorisation_pardiso_ordering`` against it;

Each case runs with each ``--step-matrices`` (``step_matrix`` in its row): ``current``, the step's own
matrix, and ``lagged``, the previous step's, factorised on a second thread while that step finishes
(:mod:`hydrostat.fe.lagged`); a lagged row's ``tracking_vs_current_rms_m`` is the RMS distance of its
target points from the current-matrix run's (what the lag changes; results/lagged_step/ sets it beside
the step's own discretisation error).

Each case runs ``--repeats`` times (default 3). Within one activation count the runs go round the
models and step matrices in turn (repeat 1: artisynth current, artisynth lagged, refined current, refined
lagged, tongue current, …; then repeat 2), so that the variants and both sizes meet the same load: a
row's figures are the medians over its runs of the per-run medians, and ``total_ms_runs`` lists each
run's total (the spread is the machine's noise).

The phases are those of :mod:`hydrostat.control.timing` (what ``hydrostat track
--profile`` prints). ``artisynth-refined`` is the ArtiSynth tongue refined
once (5920 hexes, ``refine=1``), run for ``--refined-steps`` steps; the
``growth`` entries give the exponent p of total ∝ hexes^p between the two: ``total_exponent`` from the
rows' medians, and ``total_exponent_runs`` one per repeat, from the two sizes' runs of that repeat, which
ran minutes apart (their median and range say how far the machine's noise moves the exponent).

Writes results/bench_inverse.json; ``--table`` prints the README's performance table from it
(tests/studies/test_bench_inverse.py checks that the README holds that table). Usage:
python studies/bench_inverse.py [--artisynth PATH] [--models artisynth artisynth-refined tongue] [--step-matrices current lagged]
                                [--repeats 3] [--table]
"""
from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

import numpy as np

from hydrostat.output.io import write_progress
from hydrostat.output.provenance import machine
from hydrostat.validate import distinct_option, option_integer
from hydrostat.output.run import replay, track
from hydrostat.fe.linsolve import PardisoCholesky, make_solver
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.control.timing import factorisation_ms, growth_exponents

PAPER = {"forward_ms": 104.0, "controller_ms": {"11": 386.0, "22": 643.0}, "dof": 2493,
         "cpu": "2.2 GHz Core i7 (2012)"}
CASES = {11: "protrusion", 22: "left-lateral-bending"}


def run_case(name: str, m: int, artisynth: str | None, steps: int | None = None,
             step_matrix: str = "current") -> dict:
    from problems import get_model_with_exciters, model_spec
    from problems.tasks import TASK_EXCITERS, get_task

    task_name = CASES[m]
    refined = name.endswith("-refined")
    base = name.removesuffix("-refined")
    options = {"refine": 1} if refined else {}
    model = get_model_with_exciters(model_spec(base, artisynth), TASK_EXCITERS[task_name], **options)
    task = get_task(task_name, model, data_dir=artisynth if base == "artisynth" else None)
    settings = StepSettings(step_matrix=step_matrix)
    sim = Simulator(model, settings)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = track(sim, task, progress=True, frames=False, steps=steps)
    sim.wait_for_factorisation()  # a lagged run's worker must not share the machine with the timing below
    # the unit: a default solver's factorisation (a lagged run's own solvers keep to one MKL thread)
    unit = make_solver(sim.settings.linear_solver, n=sim.disc.n)
    factor = factorisation_ms(sim.last_step, solver=unit)
    # and one in PARDISO's own ordering, the unit the issue's targets were set in
    own = _pardiso_own_ordering(sim.disc.n) if isinstance(getattr(unit, "inner", None), PardisoCholesky) else None
    factor_own = factorisation_ms(sim.last_step, solver=own) if own is not None else None
    # the forward step with the same activations, timed step by step
    fwd = Simulator(model, settings, discretisation=sim.disc)
    times = []
    untimed = fwd.step

    def timed_step(*a, **kw):  # replay() steps internally: time each of its steps
        t0 = time.perf_counter()
        out = untimed(*a, **kw)
        times.append(time.perf_counter() - t0)
        return out

    fwd.step = timed_step
    replay(fwd, rec)
    fwd.wait_for_factorisation()
    t = rec.median_timings()
    forward = float(np.median(times[1:])) * 1e3
    return {
        "model": name, "model_name": model.name, "task": task_name, "activations": m, "step_matrix": step_matrix,
        "dof": sim.disc.n, "hexes": model.mesh.n_elements, "steps": rec.n_steps,
        "forward_ms": forward, "h_ms": t["h"], "qp_ms": t["qp"], "total_ms": t["total"],
        "assembly_ms": t["assembly"], "factor_ms": t["factor"], "finish_ms": t["finish"],
        "controller_over_forward": (t["h"] + t["qp"]) / forward,
        "total_over_forward": t["total"] / forward,
        "factorisation_ms": factor, "total_over_factorisation": t["total"] / factor,
        "total_over_factorisation_pardiso_ordering": t["total"] / factor_own if factor_own else None,
        "factor_mflop": getattr(getattr(unit, "inner", None), "factor_mflop", None),
        "ordering": getattr(getattr(unit, "inner", None), "ordering", None),
        "factorisation_pardiso_ordering_ms": factor_own,
        "factor_mflop_pardiso_ordering": own.inner.factor_mflop if own is not None else None,
        "realtime_factor": t["total"] / (rec.h * 1e3), "time_step_ms": rec.h * 1e3,
        **_tail(rec),
        "rms_tip_error_m": rec.rms_tip_error,
        "solvers_used": sorted(set(rec.solvers)),
        "_actual": np.array(rec.actual),
    }


def _tail(rec) -> dict:
    """What a real-time user meets beyond the median: the 95th percentile and the slowest of one run's
    controlled steps, and the share of its steps slower than the time step (a paced loop's late steps)."""
    totals = np.array([t["total"] for t in rec.timings[1:]], dtype=float)
    if not totals.size:
        return {"total_ms_p95": None, "total_ms_max": None, "late_step_share": None}
    return {"total_ms_p95": float(np.percentile(totals, 95)), "total_ms_max": float(totals.max()),
            "late_step_share": float(np.mean(totals > rec.h * 1e3))}


def _pardiso_own_ordering(n: int):
    """A default-threaded PARDISO solver of the step in PARDISO's own ordering (None without PARDISO)."""
    from hydrostat.fe.linsolve import SaddlePoint

    try:
        return SaddlePoint(n, PardisoCholesky(ordering="pardiso"))
    except ImportError:
        return None


#: per-run figures a row takes the median of (the ratios are formed again from the medians)
TIMED = ("forward_ms", "h_ms", "qp_ms", "total_ms", "assembly_ms", "factor_ms", "finish_ms", "factorisation_ms",
         "factorisation_pardiso_ordering_ms", "total_ms_p95", "total_ms_max", "late_step_share")


def _growth(small: dict, large: dict) -> dict:
    """The exponents p of cost ∝ hexes^p between two rows of one activation count and step matrix: from the
    rows' medians per phase, and for the total also per repeat (``total_ms_runs`` paired in order: the
    runs of one repeat went round the models together, so they met the same load)."""
    return {"activations": small["activations"], "step_matrix": small["step_matrix"],
            "hexes": [small["hexes"], large["hexes"]],
            **growth_exponents(small, large, ("total", "forward", "assembly", "factor", "h", "finish"))}


def _median_row(runs: list[dict]) -> dict:
    """One row from repeated runs of a case: the medians of the timed fields, the ratios of those medians,
    each run's total in ``total_ms_runs``; the rest (tracking, sizes) from the first run (the runs are
    the same computation)."""
    row = dict(runs[0])
    for k in TIMED:
        values = [r[k] for r in runs]
        row[k] = None if None in values else float(np.median(values))  # None: no PARDISO for that unit
    row["total_ms_runs"] = [r["total_ms"] for r in runs]
    forward, total, own = row["forward_ms"], row["total_ms"], row["factorisation_pardiso_ordering_ms"]
    row.update(controller_over_forward=(row["h_ms"] + row["qp_ms"]) / forward, total_over_forward=total / forward,
               total_over_factorisation=total / row["factorisation_ms"],
               total_over_factorisation_pardiso_ordering=total / own if own else None,
               realtime_factor=total / row["time_step_ms"])
    return row


#: the table's name of each benchmarked model
MODEL_LABELS = {"artisynth": "ArtiSynth tongue", "artisynth-refined": "ArtiSynth tongue refined",
                "tongue": "built-in tongue", "tongue-refined": "built-in tongue refined", "beam": "beam"}
TABLE_HEADER = ("| model (hexes, DOF) | m | step matrix | forward ms | controlled step ms (assembly / factor / H / QP / "
                "finish) | range of the runs | total ÷ factorisation | paper (2.2 GHz Core i7, 2012): forward / "
                "controlled step ms |\n|---|---|---|---|---|---|---|---|")


def markdown_table(data: dict) -> str:
    """The README's performance table from results/bench_inverse.json's ``data``: one row per case, the
    paper's forward / controlled step (forward + controller) beside the ArtiSynth tongue's, the fastest
    controlled step of the ArtiSynth tongue for each activation count in bold; rows by model, activations and
    step matrix."""
    paper = data["paper"]
    cases = data["cases"]
    best = {}
    for c in cases:
        if c["model"] == "artisynth":
            best[c["activations"]] = min(best.get(c["activations"], np.inf), c["total_ms"])
    lines = [TABLE_HEADER]
    order = list(MODEL_LABELS)
    for c in sorted(cases, key=lambda c: (order.index(c["model"]) if c["model"] in order else len(order),
                                          c["activations"], c["step_matrix"] != "current")):
        m = c["activations"]
        total = f"{c['total_ms']:.1f}"
        if c["model"] == "artisynth" and c["total_ms"] == best[m]:
            total = f"**{total}**"
        phases = " / ".join(f"{c[k]:.{2 if k == 'qp_ms' else 1}f}"
                            for k in ("assembly_ms", "factor_ms", "h_ms", "qp_ms", "finish_ms"))
        runs = c.get("total_ms_runs") or [c["total_ms"]]
        paper_controller = paper["controller_ms"].get(str(m)) if c["model"] == "artisynth" else None
        # the paper's controlled step is its forward step plus its controller's time
        papers = "–" if paper_controller is None else \
            f"{paper['forward_ms']:.0f} / {paper['forward_ms'] + paper_controller:.0f}"
        lines.append(f"| {MODEL_LABELS.get(c['model'], c['model'])} ({c['hexes']}, {c['dof']}) | {m} | "
                     f"{c['step_matrix']} | {c['forward_ms']:.1f} | {total} ({phases}) | "
                     f"{min(runs):.1f}–{max(runs):.1f} | {c['total_over_factorisation']:.1f} | {papers} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--models", nargs="+", default=["artisynth", "artisynth-refined", "tongue"],
                   choices=tuple(MODEL_LABELS), action=distinct_option())
    p.add_argument("--refined-steps", type=option_integer(minimum=1), default=30,
                   help="steps of the refined tongue's runs")
    p.add_argument("--step-matrices", nargs="+", default=["current", "lagged"], choices=["current", "lagged"],
                   action=distinct_option(),
                   help="StepSettings.step_matrix of the runs (lagged: the previous step's matrix, "
                        "factorised on a second thread; results/lagged_step/)")
    p.add_argument("--repeats", type=option_integer(minimum=1), default=3,
                   help="runs of each case, going round the models and step matrices; a row holds the medians over them")
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "bench_inverse.json"))
    p.add_argument("--table", action="store_true",
                   help="run nothing: print the README's performance table from the JSON at --out")
    args = p.parse_args(argv)
    if args.table:
        import json

        print(markdown_table(json.loads(Path(args.out).read_text())))
        return
    load_start = os.getloadavg()
    rows = []
    if not args.artisynth and any(name.startswith("artisynth") for name in args.models):
        print("skipping the ArtiSynth tongue: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
    models = [name for name in args.models if args.artisynth or not name.startswith("artisynth")]
    for m in (11, 22):
        runs = {(name, sm): [] for name in models for sm in args.step_matrices}
        for _ in range(args.repeats):
            for name, step_matrix in runs:
                runs[name, step_matrix].append(run_case(name, m, args.artisynth,
                                                        args.refined_steps if name.endswith("-refined") else None,
                                                        step_matrix))
        for name in models:
            for step_matrix in args.step_matrices:
                r = _median_row(runs[name, step_matrix])
                current = [c for c in rows if (c["model"], c["activations"], c["step_matrix"]) == (name, m, "current")]
                if step_matrix != "current" and current:
                    d = np.linalg.norm((r["_actual"] - current[0]["_actual"]).reshape(len(r["_actual"]), -1, 3), axis=2)
                    r["tracking_vs_current_rms_m"] = float(np.sqrt((d ** 2).mean()))
                rows.append(r)
                print(f"{r['model_name']:36s} m={m:2d} {step_matrix:7s} {r['dof']:5d} DOF: forward {r['forward_ms']:6.1f}  "
                      f"H {r['h_ms']:5.1f}  QP {r['qp_ms']:5.2f}  total {r['total_ms']:6.1f} ms/step  "
                      f"controller/forward {r['controller_over_forward']:.2f}  real time ×{r['realtime_factor']:.1f}  "
                      f"total/factorisation {r['total_over_factorisation']:.2f}" + (
                          f"  p95 {r['total_ms_p95']:.1f} ms  late {100 * r['late_step_share']:.0f} %"
                          if r["total_ms_p95"] is not None else ""), flush=True)
        if m == 11:  # an interrupted benchmark keeps the 11-activation rows
            write_progress(Path(args.out), {"cases": [{k: v for k, v in r.items() if not k.startswith("_")}
                                                      for r in rows],
                                            "growth": [], "paper": PAPER, "machine": machine(load_start)}, False)
    print(f"paper ({PAPER['cpu']}, {PAPER['dof']} DOF): forward {PAPER['forward_ms']:.0f} ms, controller "
          f"{PAPER['controller_ms']['11']:.0f} ms (11) / {PAPER['controller_ms']['22']:.0f} ms (22): "
          f"controller/forward 3.7 / 6.2, real time ×{(104 + 386) / 10:.0f} / ×{(104 + 643) / 10:.0f}")
    growth = []
    for m, step_matrix in ((m, sm) for m in (11, 22) for sm in args.step_matrices):
        pair = [r for r in rows if r["activations"] == m and r["model"] in ("artisynth", "artisynth-refined")
                and r["step_matrix"] == step_matrix]
        if len(pair) == 2:
            small, large = sorted(pair, key=lambda r: r["hexes"])
            growth.append(_growth(small, large))
            g = growth[-1]
            print(f"growth {small['hexes']} → {large['hexes']} hexes, m = {m}, {step_matrix}: total ∝ "
                  f"n^{g['total_exponent']:.2f} (per repeat: median n^{np.median(g['total_exponent_runs']):.2f}, "
                  f"{min(g['total_exponent_runs']):.2f}–{max(g['total_exponent_runs']):.2f})")
    write_progress(Path(args.out), {
        "cases": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows], "growth": growth, "paper": PAPER,
        "machine": machine(load_start),
    }, complete=True)


if __name__ == "__main__":
    main()
