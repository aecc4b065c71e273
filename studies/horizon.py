"""Local versus receding horizon versus whole movement: do the predicted activations differ?

The FE-hydrostat analogue of Anderson & Pandy (2001), "Static and dynamic
optimization solutions for gait are practically equivalent". For each model
(ArtiSynth tongue when its data are available, the built-in tongue) and each
of the paper's three tasks it runs

- ``local``: the paper's per-step controller (velocity target + feedback, L2);
- ``horizon`` N ∈ {1, 2, 5, 10, 20}: receding horizons with stage-wise
  position targets + L2, weighted like the local controller
  (:func:`hydrostat.control.horizon.default_horizon_terms`);
- ``trajectory``: whole-movement optimisation of the same objective, warm
  started from the local run (when ``hydrostat.control.trajectory`` is there).

Every case is scored by one objective, the whole-movement
J = Σ_k (w_m/h²)/2 ‖p*(t_{k+1}) − p_{k+1}‖² + (w_a/2)‖a_k‖², evaluated by
:func:`hydrostat.control.evaluate.score` from the run's record, so no method
is judged by its own cost. Also per case: RMS and max tip error, effort
Σ h‖a‖², peak activations, each muscle's correlation with the local time
course, onset lead over local, compute time.

Runs are cached in ``--runs`` (default ``out/horizon``): a finished case is
read back, not recomputed. Writes ``results/horizon/summary.json`` (list
``cases``), ``tables.md``, ``fig2_<model>.md/.png`` (peak activations per
method) and the figures ``activations_<model>_<task>.png``,
``error_effort_<model>.png``, ``compute_<model>.png``.

With ``--integrator implicit`` the local and horizon runs step on the implicit
map (the root of the backward-Euler residual, to 1e-11) instead of the paper's
linearised step, so they and whole-movement optimisation are scored on one
discrete map; write those results to their own folder with ``--results``.

Usage: python studies/horizon.py [--models artisynth tongue] [--tasks …] [--N 1 2 5 10 20]
       [--no-trajectory] [--quick] [--integrator implicit] [--trajectory-warm-start best]
"""
from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hydrostat.control.controller import ControllerSettings
from hydrostat.control.evaluate import score
from hydrostat.control.horizon import HorizonController, HorizonSettings, default_horizon_terms
from hydrostat.errors import HydrostatError
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.output import compare
from hydrostat.output.figures import peak_activation_table
from hydrostat.output.io import read_json, save_figure, write_atomic, write_json
from hydrostat.output.plot import group_colour
from hydrostat.output.run import RunRecord, track
from hydrostat.validate import distinct_option, option_integer
from problems import model_option

TASKS = ("protrusion", "upward-bending", "left-lateral-bending")
HORIZONS = (1, 2, 5, 10, 20)
#: whole-movement optimisation: activation knots every 50 ms (piecewise linear), SQP iterations
TRAJECTORY_GRID = 0.05
TRAJECTORY_ITERATIONS = 30
TRAJECTORY_WARM_START = "local"
#: the plant of the local and horizon runs: the linearised step (the paper's), or the implicit map that
#: whole-movement optimisation optimises (``--integrator implicit``), so that every case is on one map
INTEGRATOR = "linearised"
RESULTS = Path(__file__).resolve().parents[1] / "results" / "horizon"


def _setup(name, task_name, artisynth):
    from problems import get_model_with_exciters, model_spec
    from problems.tasks import TASK_EXCITERS, controller_defaults, get_task

    model = get_model_with_exciters(model_spec(name, artisynth), TASK_EXCITERS[task_name])
    task = get_task(task_name, model, data_dir=artisynth if name == "artisynth" else None)
    return model, task, ControllerSettings(**controller_defaults(model))


def _finished(run: Path, steps: int, made_with: dict) -> RunRecord | None:
    """The cached run in ``run`` if it has exactly ``steps`` steps and its case.json says it was made with
    ``made_with`` (the study's settings that a run's own record does not keep, e.g. the optimisation's
    iteration limit); else None, and it is computed (continued: the run's own resume takes what fits)."""
    try:
        rec = RunRecord.load(run)
        info = json.loads((run / "case.json").read_text())
    except Exception:  # an absent or unreadable cache entry is recomputed
        return None
    return rec if rec.n_steps == steps and info.get("made_with") == made_with else None


def _case_run(name, task_name, method, N, artisynth, runs: Path, steps=None):
    """Where a case is cached and what it is made with: (model, task, controller settings, step settings,
    run folder, steps, made_with). The folder is the study integrator's: a whole-movement optimisation runs
    on the implicit map either way, but its warm start is a run on the study's map. No simulator is built:
    the 'best' warm start asks this of every candidate and runs none of them."""
    model, task, settings = _setup(name, task_name, artisynth)
    warm = TRAJECTORY_WARM_START if method == "trajectory" else None
    label = method if N is None else f"{method}_N{N}"
    if warm not in (None, "local"):
        label = f"{method}_from_N{warm}"
    plant = "implicit" if method == "trajectory" else INTEGRATOR
    run = runs / (name if INTEGRATOR == "linearised" else f"{name}-implicit") / task_name / label
    step = StepSettings(integrator=plant)
    whole = int(np.ceil(task.duration / step.h - 1e-9))
    n_steps = steps or whole
    if n_steps != whole:  # (a shorter run, --quick, has its own folder: a whole run's record is not it)
        run = run.with_name(f"{run.name}_{n_steps}steps")
    made_with = {"steps": n_steps} if method != "trajectory" else {
        "steps": n_steps, "max_iter": TRAJECTORY_ITERATIONS, "warm_start": warm, "grid": TRAJECTORY_GRID,
        "warm_start_integrator": INTEGRATOR}
    return model, task, settings, step, run, n_steps, made_with


def run_case(name, task_name, method, N, artisynth, runs: Path, steps=None):
    """One case, from the cache when it is complete; returns (record, case info)."""
    model, task, settings, step, run, n_steps, made_with = _case_run(name, task_name, method, N, artisynth,
                                                                     runs, steps)
    warm = made_with.get("warm_start")
    rec = _finished(run, n_steps, made_with)
    if rec is not None:
        return rec, json.loads((run / "case.json").read_text())
    sim = Simulator(model, step)
    t0 = time.perf_counter()
    info = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if method == "local":
            rec = track(sim, task, out=run, settings=settings, steps=n_steps, frames=False, progress=True,
                        resume=True)
        elif method == "horizon":
            ctl = HorizonController.for_task(sim, task, settings=settings, horizon=HorizonSettings(n_stages=N),
                                             n_steps=n_steps)
            rec = track(sim, task, out=run, controller=ctl, steps=n_steps, frames=False, progress=True, resume=True)
        else:
            from hydrostat.control.trajectory import TrajectorySettings
            from hydrostat.output.optimise import optimise

            # the warm start: the local run (the default), or a horizon run of the same objective
            start, _ = run_case(name, task_name, "local" if warm == "local" else "horizon",
                                None if warm == "local" else int(warm), artisynth, runs, steps)
            info["warm_start"] = "local" if warm == "local" else f"horizon N = {warm}"
            if INTEGRATOR != "linearised":
                info["warm_start"] += f" ({INTEGRATOR} map)"
            rec, result = optimise(sim, task, terms=default_horizon_terms(settings, HorizonSettings(), sim.settings.h),
                                   settings=TrajectorySettings(grid=TRAJECTORY_GRID, max_iter=TRAJECTORY_ITERATIONS,
                                                               tol=1e-4),
                                   controller=settings, out=run, warm_start=start, steps=n_steps, frames=False,
                                   progress=True, resume=True)
            info["optimisation"] = {k: v for k, v in result.as_dict().items()
                                    if isinstance(v, (int, float, str, bool)) or v is None}
    info["seconds"] = time.perf_counter() - t0
    info["made_with"] = made_with
    write_json(run / "case.json", info)
    return rec, info


def case_row(name, task_name, method, N, rec, info, local, artisynth, one_stage=None) -> dict:
    model, task, settings = _setup(name, task_name, artisynth)
    sim = Simulator(model)
    from hydrostat.control.targets import Targets

    targets = Targets.of_nodes(task.nodes)
    max_force = np.asarray(sim.disc.excitation.T @ sim.disc.segments.max_force).ravel()
    terms = default_horizon_terms(settings, HorizonSettings(), rec.h)
    J = score(rec, terms, targets, max_force)
    row = {
        "model": name, "task": task_name, "method": method, "N": N,
        "integrator": "implicit" if method == "trajectory" else INTEGRATOR,
        "rms_tip_error_m": rec.rms_tip_error, "max_tip_error_m": float(rec.node_errors().max()),
        "effort": compare.effort(rec), "objective": J["objective"], "objective_terms": J["terms"],
        "peak_activation": rec.peak_activation(),
        "correlation_with_local": compare.correlations(rec, local),
        "onset_lead_over_local_s": compare.onset_leads(rec, local),
    }
    if one_stage is not None:  # the same objective solved one step at a time: the "static" solution
        row["correlation_with_N1"] = compare.correlations(rec, one_stage)
        row["onset_lead_over_N1_s"] = compare.onset_leads(rec, one_stage)
    if method == "trajectory":
        row["warm_start"] = info.get("warm_start", "local")
        row["total_s"] = info.get("optimisation", {}).get("wall_time_s", info.get("seconds"))
        row["optimisation"] = info.get("optimisation", {})
    else:
        t = rec.median_timings()
        row["ms_per_step"] = t.get("total", float("nan"))
        row["phase_ms"] = t
    return row


# -- figures ------------------------------------------------------------------------------------------
def _label(row) -> str:
    if row["method"] == "trajectory" and row.get("warm_start", "local") != "local":
        return f"whole (from {row['warm_start']})"
    return row["method"] if row["N"] is None else f"N = {row['N']}"


def _shown_horizon(rows) -> int | None:
    """The horizon drawn beside local and whole movement: N = 10 if it was run, else the longest."""
    Ns = [r["N"] for r in rows if r["method"] == "horizon"]
    return 10 if 10 in Ns else max(Ns, default=None)


def activation_figure(rows, records, model_name, task_name) -> Figure:
    """Activation time courses of the active muscles: local (solid), N = 10 (dashed), whole movement (dotted)."""
    shown = _shown_horizon(rows)
    chosen = [r for r in rows if r["method"] == "local" or r["N"] == shown or r["method"] == "trajectory"]
    names = list(records[0].exciter_names)
    peak = np.max([[r["peak_activation"][n] for n in names] for r in chosen], axis=0)
    active = [n for n, p in zip(names, peak) if p >= 0.02] or names[:1]
    cols = 4
    nrow = int(np.ceil(len(active) / cols))
    fig = Figure(figsize=(3.0 * cols, 2.0 * nrow + 0.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrow, cols, sharex=True, sharey=True, squeeze=False)).ravel()
    styles = {"local": "-", "horizon": "--", "trajectory": ":"}
    for ax, n in zip(axes, active):
        j = names.index(n)
        for r, rec in zip(rows, records):
            if r not in chosen:
                continue
            A = compare.activation_matrix(rec)
            ax.plot(np.asarray(rec.times[:len(A)]), 100 * A[:, j], styles[r["method"]], color=group_colour(n),
                    lw=1.6, label=_label(r))
        ax.set_title(n, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[len(active):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7, loc="upper right")
    fig.supxlabel("time (s)", fontsize=9)
    fig.supylabel("activation (%)", fontsize=9)
    whole = ", whole movement (dotted)" if any(r["method"] == "trajectory" for r in chosen) else ""
    fig.suptitle(f"{task_name} on {model_name}: local (solid), horizon N = {shown} (dashed){whole}", fontsize=10)
    return fig


def error_effort_figure(rows, model_name) -> Figure:
    whole = any(r["method"] == "trajectory" for r in rows)
    fig = Figure(figsize=(10, 3.4), layout="constrained")
    axes = fig.subplots(1, 3)
    keys = (("rms_tip_error_m", 1e3, "RMS tip error (mm)"), ("effort", 1.0, "effort Σ h‖a‖² (s)"),
            ("objective", 1.0, "whole-movement objective J"))
    for ax, (key, scale, label) in zip(axes, keys):
        for i, task in enumerate(TASKS):
            rs = [r for r in rows if r["task"] == task]
            if not rs:
                continue
            colour = f"C{i}"
            hz = sorted((r for r in rs if r["method"] == "horizon"), key=lambda r: r["N"])
            ax.plot([r["N"] for r in hz], [scale * r[key] for r in hz], "o-", color=colour, label=task)
            for r in rs:
                if r["method"] == "local":
                    ax.axhline(scale * r[key], color=colour, ls=":", lw=1)
                if r["method"] == "trajectory":
                    ax.plot([40], [scale * r[key]], "*", ms=12, color=colour)
        ax.set_xscale("log")
        ticks = [1, 2, 5, 10, 20] + ([40] if whole else [])
        ax.set_xticks(ticks, [str(t) for t in ticks[:5]] + (["whole"] if whole else []))
        ax.set_xlabel("horizon N (steps)")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{model_name}: horizons (lines), local controller (dotted)"
                 + (", whole movement (stars)" if whole else ""), fontsize=10)
    return fig


def _controller_ms(row) -> float:
    """The controller's share of a step: its median total less the finish phase, where the plant's step
    (refinement, volume iterations and, on the implicit map, the implicit solve) is timed."""
    return row["ms_per_step"] - row.get("phase_ms", {}).get("finish", 0.0)


def compute_figure(rows, model_name) -> Figure:
    fig = Figure(figsize=(5, 3.6), layout="constrained")
    ax = fig.subplots()
    for i, task in enumerate(TASKS):
        rs = [r for r in rows if r["task"] == task]
        hz = sorted((r for r in rs if r["method"] == "horizon"), key=lambda r: r["N"])
        if hz:
            ax.plot([r["N"] for r in hz], [_controller_ms(r) for r in hz], "o-", color=f"C{i}", label=task)
        for r in rs:
            if r["method"] == "local":
                ax.axhline(_controller_ms(r), color=f"C{i}", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks([1, 2, 5, 10, 20], ["1", "2", "5", "10", "20"])
    ax.set_xlabel("horizon N (steps)")
    ax.set_ylabel("controller time per 10 ms step (ms)\n(assembly, factorisation, H, QP)", fontsize=8)
    ax.axhline(10.0, color="k", lw=0.8)
    ax.text(1, 10.5, "real time", fontsize=8)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    name, _, detail = model_name.partition(" (")
    ax.set_title(f"controller cost (dotted: local), {name}" + (f"\n({detail}" if detail else ""), fontsize=9)
    return fig


def model_title(name: str) -> str:
    """A model's name in the figures that hold all three tasks (whose exciter sets differ: the lateral bending's
    is unilateral)."""
    what = {"artisynth": "the ArtiSynth tongue", "tongue": "the built-in tongue"}.get(name, name)
    return f"{what} (bilateral exciters; unilateral in lateral bending)"


def model_figures(results: Path, name: str, model_rows: list[dict]) -> None:
    """error_effort_<name>.png, compute_<name>.png and fig2_<name>.{md,png} from the model's summary rows."""
    if not model_rows:
        return
    if not any(r["method"] == "horizon" for r in model_rows):
        print(f"{name}: no horizon case finished, so no figures (the table and summary.json are written)")
        return
    title = model_title(name)
    _save(error_effort_figure(model_rows, title), results / f"error_effort_{name}.png")
    _save(compute_figure(model_rows, title), results / f"compute_{name}.png")
    shown = _shown_horizon(model_rows)
    chosen = [r for r in model_rows if r["method"] != "horizon" or r["N"] == shown]
    text, fig = peak_activation_table([(f"{r['task']} / {_label(r)}", r["peak_activation"]) for r in chosen],
                                      model=title)
    write_atomic(results / f"fig2_{name}.md", text.encode())
    _save(fig, results / f"fig2_{name}.png")


def redraw(results: Path) -> None:
    """The figures that need no run records (all but the activation curves) from ``results``/summary.json."""
    rows = read_json(results / "summary.json")["cases"]
    for name in dict.fromkeys(r["model"] for r in rows):
        model_figures(results, name, [r for r in rows if r["model"] == name])


def _undefined_as_null(obj):
    """NaN (a correlation or onset of an idle muscle: undefined) as JSON null."""
    if isinstance(obj, dict):
        return {k: _undefined_as_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_undefined_as_null(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _save(fig: Figure, path: Path):
    save_figure(fig, path, dpi=110)


def tables(rows) -> str:
    lines = ["| model | task | method | RMS error (mm) | max error (mm) | effort (s) | objective J | "
             "compute | mean corr. with local | mean onset lead (ms) | mean corr. with N = 1 | "
             "mean onset lead over N = 1 (ms) |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        corr = [v for v in r["correlation_with_local"].values() if np.isfinite(v)]
        lead = [v for v in r["onset_lead_over_local_s"].values() if np.isfinite(v)]
        c1 = [v for v in r.get("correlation_with_N1", {}).values() if np.isfinite(v)]
        l1 = [v for v in r.get("onset_lead_over_N1_s", {}).values() if np.isfinite(v)]
        cost = f"{r['ms_per_step']:.0f} ms/step" if "ms_per_step" in r else f"{r['total_s']:.0f} s total"
        lines.append(f"| {r['model']} | {r['task']} | {_label(r)} | {1e3 * r['rms_tip_error_m']:.2f} | "
                     f"{1e3 * r['max_tip_error_m']:.2f} | {r['effort']:.4f} | {r['objective']:.4g} | {cost} | "
                     f"{np.mean(corr) if corr else float('nan'):.3f} | "
                     f"{1e3 * np.mean(lead) if lead else float('nan'):.0f} | "
                     f"{np.mean(c1) if c1 else float('nan'):.3f} | {1e3 * np.mean(l1) if l1 else float('nan'):.0f} |")
    return "\n".join(lines) + "\n"


def _best_start(rows, name, task_name, args, runs: Path, steps, local, one) -> str:
    """The warm start "best": a finished whole-movement run of this task already at or below every
    horizon's objective J, if the cache holds one (its optimum can only be lower still); otherwise the
    horizon N with the lowest J among ``rows`` (the local run if no horizon ran)."""
    hz = [r for r in rows if r["method"] == "horizon"]
    if not hz:
        return "local"
    best = min(hz, key=lambda r: r["objective"])
    # a finished optimisation made as this run would make it (steps, iterations, grid, the warm start's map)
    # is taken; anything else is left alone: trying it here would run a whole optimisation per candidate
    for N in sorted({r["N"] for r in hz}):
        globals()["TRAJECTORY_WARM_START"] = str(N)
        *_, run, n_steps, made_with = _case_run(name, task_name, "trajectory", None, args.artisynth, runs, steps)
        rec = _finished(run, n_steps, made_with)
        if rec is None:
            continue
        info = json.loads((run / "case.json").read_text())
        if case_row(name, task_name, "trajectory", None, rec, info, local, args.artisynth, one)["objective"] \
                <= best["objective"]:
            return str(N)
    return str(best["N"])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--models", nargs="+", default=["artisynth", "tongue"], type=model_option(),
                   action=distinct_option())
    # the paper's three: the figures and tables lay the tasks out in this order
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS, action=distinct_option())
    p.add_argument("--N", nargs="+", type=option_integer(minimum=1), default=None, action=distinct_option(),
                   help=f"horizon lengths (default {' '.join(map(str, HORIZONS))}; --quick: 1 5)")
    p.add_argument("--no-trajectory", action="store_true", help="leave out whole-movement optimisation")
    p.add_argument("--trajectory-cases", nargs="*", default=None, metavar="MODEL/TASK",
                   help="whole-movement optimisation only for these cases, e.g. artisynth/protrusion (default all)")
    p.add_argument("--trajectory-warm-start", default="local", metavar="local|N|best",
                   help="start the whole-movement optimisation from the local run (default), the horizon N run, "
                        "or the horizon run with the lowest objective J on this task (best: the optimum can then "
                        "only be at or below every horizon's J on the same map)")
    p.add_argument("--trajectory-iterations", type=option_integer(minimum=1), default=TRAJECTORY_ITERATIONS,
                   help=f"SQP iteration limit of the whole-movement optimisation (default {TRAJECTORY_ITERATIONS})")
    p.add_argument("--integrator", choices=("linearised", "implicit"), default="linearised",
                   help="the plant of the local and horizon runs (whole-movement optimisation is always on the "
                        "implicit map); with implicit, every case is scored on one discrete map")
    p.add_argument("--quick", action="store_true", help="30 steps, N ∈ {1, 5}: a smoke run in minutes")
    p.add_argument("--runs", default="out/horizon")
    p.add_argument("--results", default=str(RESULTS))
    p.add_argument("--redraw", action="store_true",
                   help="run nothing: redraw the error/effort, compute and peak-activation figures from "
                        "--results' summary.json (the activation curves need the runs)")
    args = p.parse_args(argv)
    if args.redraw:
        redraw(Path(args.results))
        return 0
    if args.quick and args.N is not None:
        p.error("--quick runs N = 1 and 5 over 30 steps: drop --N, or drop --quick to choose the horizons")
    for case in args.trajectory_cases or ():
        model_name, _, task_name = case.partition("/")
        if model_name not in args.models or task_name not in args.tasks:
            p.error(f"--trajectory-cases: {case!r} is not one of this run's cases MODEL/TASK (models "
                    f"{', '.join(args.models)}; tasks {', '.join(args.tasks)})")
    start = args.trajectory_warm_start
    if start not in ("local", "best") and not (start.isdigit() and int(start) >= 1):
        p.error(f"--trajectory-warm-start: {start!r} is not local, best or a horizon length N ≥ 1")
    globals()["TRAJECTORY_ITERATIONS"] = args.trajectory_iterations  # read by run_case
    globals()["TRAJECTORY_WARM_START"] = args.trajectory_warm_start
    globals()["INTEGRATOR"] = args.integrator
    steps, Ns = (30, [1, 5]) if args.quick else (None, args.N or list(HORIZONS))
    runs, results = Path(args.runs), Path(args.results)
    rows, failed = [], []
    for name in args.models:
        if name == "artisynth" and not args.artisynth:
            print("skipping the ArtiSynth tongue: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
            continue
        model_rows, model_name = [], name
        for task_name in args.tasks:
            methods = [("local", None)] + [("horizon", N) for N in Ns]
            wanted = args.trajectory_cases is None or f"{name}/{task_name}" in args.trajectory_cases
            if not args.no_trajectory and wanted:
                methods.append(("trajectory", None))
            local = one = None
            task_rows, task_records = [], []
            for method, N in methods:
                if method == "trajectory" and args.trajectory_warm_start == "best":
                    globals()["TRAJECTORY_WARM_START"] = _best_start(task_rows, name, task_name, args, runs, steps,
                                                                     local, one)
                try:
                    rec, info = run_case(name, task_name, method, N, args.artisynth, runs, steps)
                except ImportError as e:
                    print(f"{name} {task_name} {method}: not available ({e})")
                    continue
                except HydrostatError as e:  # a case that fails is reported, and the others still run
                    print(f"{name} {task_name} {method} N={N}: failed: {e}", flush=True)
                    failed.append({"model": name, "task": task_name, "method": method, "N": N,
                                   "integrator": "implicit" if method == "trajectory" else INTEGRATOR,
                                   "error": str(e)})
                    continue
                model_name = rec.model
                local = rec if method == "local" else local
                if method == "horizon" and N == 1:
                    one = rec
                row = case_row(name, task_name, method, N, rec, info, local, args.artisynth,
                               one if method != "local" and rec is not one else None)
                print(f"{name:9s} {task_name:21s} {_label(row):10s} RMS {1e3 * row['rms_tip_error_m']:.2f} mm  "
                      f"J {row['objective']:.4g}  effort {row['effort']:.4f}", flush=True)
                task_rows.append(row)
                task_records.append(rec)
            model_rows += task_rows
            if task_rows:
                _save(activation_figure(task_rows, task_records, model_name, task_name),
                      results / f"activations_{name}_{task_name}.png")
        rows += model_rows
        # the numbers first: a figure that cannot be drawn (no horizon case finished) loses none of them
        write_json(results / "summary.json", {"cases": _undefined_as_null(rows), "failed": failed})
        write_atomic(results / "tables.md", tables(rows).encode())
        model_figures(results, name, model_rows)
    write_json(results / "summary.json", {"cases": _undefined_as_null(rows), "failed": failed})
    write_atomic(results / "tables.md", tables(rows).encode())
    print(f"wrote {results}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
