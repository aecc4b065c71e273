"""Benchmark of whole-movement optimisation: protrusion, 100 steps, 11 bilateral activations.

For each model (ArtiSynth tongue when its data are available, the built-in
tongue) and control grid it runs the local controller (the warm start), then
the reduced-space SQP (:func:`hydrostat.control.trajectory_solvers.solve_sqp`)
on the whole movement's objective (stage-wise position tracking + L2, the
local controller's weights) and reports wall time, iterations, forward and
adjoint simulations, the final stationarity, and the objective against the
local run's (the issue's targets: ≤ 15 min, aim ≤ 5 min on the ArtiSynth tongue).

Writes results/bench_trajectory.json and its convergence figure results/bench_trajectory.png. Usage:
python studies/bench_trajectory.py [--models artisynth tongue] [--grid 0.05] [--max-iter 30] [--tol 1e-4]
       [--decrease-tol 1e-4]
"""
from __future__ import annotations

import argparse
import os
import platform
import time
import warnings
from pathlib import Path

from hydrostat.control.controller import ControllerSettings
from hydrostat.control.trajectory import TrajectorySettings
from hydrostat.fe.step import Simulator
from hydrostat.output.io import save_figure, write_json
from hydrostat.output.optimise import optimise
from hydrostat.validate import distinct_option, option_integer, option_real
from problems import model_option


def run(name, artisynth, grid, max_iter, tol, out: Path | None, decrease_tol: float = 0.0) -> dict:
    from problems import get_model_with_exciters, model_spec
    from problems.tasks import controller_defaults, get_task

    model = get_model_with_exciters(model_spec(name, artisynth), "bilateral")
    task = get_task("protrusion", model, data_dir=artisynth if name == "artisynth" else None)
    controller = ControllerSettings(**controller_defaults(model))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        record, res = optimise(Simulator(model), task, controller=controller, out=out, frames=False,
                               settings=TrajectorySettings(grid=grid, max_iter=max_iter, tol=tol,
                                                           decrease_tol=decrease_tol))
    return {"model": name, "model_name": model.name, "task": "protrusion", "steps": record.n_steps,
            "grid_s": grid, "variables": len(res.alpha), "status": res.status, "iterations": res.iterations,
            "wall_time_s": time.perf_counter() - t0, "optimisation_s": res.wall_time_s,
            "objective": res.objective, "objective_local": res.objective_start,
            "objective_over_local": res.objective / res.objective_start, "stationarity": res.stationarity,
            "tol": res.tol, "decrease_tol": decrease_tol, "model_decrease": res.model_decrease,
            "forward_simulations": res.forward_simulations,
            "adjoint_simulations": res.adjoint_simulations, "timings_s": res.timings_s,
            "rms_tip_error_m": record.rms_tip_error, "objective_history": res.objective_history,
            "seconds_to_within_1pct_of_final": _time_to(res, 0.01)}


def _time_to(res, rel: float) -> float | None:
    """Optimisation wall time until J/J0 first came within ``rel`` of its final value (None if not recorded)."""
    times = res.timings_s.get("iteration_times_s") or []
    final = min(res.objective_history) if res.objective_history else None
    for t, f in zip(times, res.objective_history):
        if final is not None and f <= final * (1 + rel):
            return float(t)
    return None


def convergence_figure(cases: list[dict]):
    """J/J_local against wall time, one line per case: how fast the optimisation gets where it ends."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.6), layout="constrained")
    ax = fig.subplots()
    for c in cases:
        t = c["timings_s"].get("iteration_times_s") or []
        f = c["objective_history"][:len(t)]
        ax.plot(t, f, "o-", ms=3, label=f"{c['model']} {c['task']} ({c['status']}, {c['iterations']} it.)")
    for x, lab in ((900, "target 15 min"), (300, "aim 5 min")):
        ax.axvline(x, color="k", lw=0.8, ls="--" if x == 900 else ":")
        ax.text(x, ax.get_ylim()[1], lab, fontsize=8, ha="right", va="top", rotation=90)
    ax.set_yscale("log")
    ax.set_xlabel("optimisation wall time (s)")
    ax.set_ylabel("J / J(local warm start)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("whole-movement optimisation (reduced-space SQP, Gauss–Newton)", fontsize=10)
    return fig


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--models", nargs="+", default=["artisynth", "tongue"], type=model_option(),
                   action=distinct_option())
    p.add_argument("--grid", type=option_real(minimum=0.0, strict_minimum=True), default=0.05)
    p.add_argument("--max-iter", type=option_integer(minimum=1), default=30)
    p.add_argument("--tol", type=option_real(minimum=0.0, strict_minimum=True), default=1e-4)
    p.add_argument("--decrease-tol", type=option_real(minimum=0.0), default=1e-4,
                   help="stop when the SQP's QP model predicts a decrease ≤ this × J (0: projected gradient only)")
    p.add_argument("--runs", default="out/bench_trajectory")
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "bench_trajectory.json"))
    p.add_argument("--plot-only", action="store_true", help="redraw the figure from the JSON in --out")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.plot_only:
        import json

        save_figure(convergence_figure(json.loads(out.read_text())["cases"]), out.with_suffix(".png"), dpi=100)
        return
    load_start = os.getloadavg()
    rows = []
    for name in args.models:
        if name == "artisynth" and not args.artisynth:
            print("skipping the ArtiSynth tongue: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
            continue
        r = run(name, args.artisynth, args.grid, args.max_iter, args.tol, Path(args.runs) / name, args.decrease_tol)
        rows.append(r)
        print(f"{r['model_name']}: {r['status']} after {r['iterations']} iterations, {r['wall_time_s']:.0f} s, "
              f"J/J_local {r['objective_over_local']:.3f}, stationarity {r['stationarity']:.1e}", flush=True)
    write_json(out, {"cases": rows, "targets": {"artisynth_protrusion_s": {"max": 900, "aim": 300}},
                     "machine": {"cpu": platform.processor() or platform.machine(),
                                 "cores": os.cpu_count(), "python": platform.python_version(),
                                 "load_average_1_5_15_min": {"start": load_start, "end": os.getloadavg()},
                                 "note": "shared machine; wall times include the local warm-start run"}})
    if rows:
        save_figure(convergence_figure(rows), out.with_suffix(".png"), dpi=100)


if __name__ == "__main__":
    main()
