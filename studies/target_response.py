r"""The target rows' response by adjoint solves against the direct one (issue 10, "real time").

The local controller needs H_m = J_m H_u (k target rows × m activations) every step. The direct response
solves the step's m activation columns (and a = 0) and multiplies by J_m; the adjoint response solves the
k target rows, W = K⁻¹ [J_mᵀ; 0], and forms H_m = Wᵀ h A(q), the step matrix K being symmetric, then
solves the step taken for the chosen activations (one column more). With few target points (one point
dragged by a user: k = 3) it solves fewer columns; with the paper's 14 tip nodes (k = 42) more
(``ControllerSettings.target_response``, ``auto`` choosing by k and m).

For each task (protrusion: 11 activations; left lateral bending: 22) and each number of target points
(the first p of the task's tip nodes, tracked in x, y and z on the task's own trajectories) the controller
runs ``--steps`` steps with each response, in turn within each of ``--reps`` repeats (one process, one
discretisation: the machine's load falls on both alike). Reported per case: the medians over the runs of
the per-run medians of each phase (first two steps left out), the range of the runs' totals, which
response ``auto`` takes, and the largest difference between the two runs of the first repeat in the
activations and in the target points' positions (the unrefined responses' rounding, ~1e-7 relative,
carried through the activations).

Writes results/target_response/target_response.json and target_response.png. Usage:
python studies/target_response.py [--artisynth PATH] [--model artisynth|tongue|beam] [--points 1 2 3 5 14]
                                  [--steps 40] [--reps 3] [--step-matrix lagged|current]
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from hydrostat.control.controller import ADJOINT_MARGIN, ControllerSettings, TrackingController
from hydrostat.control.targets import Targets
from hydrostat.control.timing import PHASES
from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.output.io import read_json, save_figure, write_progress
from hydrostat.output.provenance import machine
from problems import chosen_model, model_and_named_task, study_parser

TASKS = ("protrusion", "left-lateral-bending")
METHODS = ("direct", "adjoint")
OUT = Path(__file__).resolve().parents[1] / "results" / "target_response"


def _controller(sim, task, points: int, method: str) -> TrackingController:
    """The controller on the task's first ``points`` target nodes (x, y and z), on their own trajectories."""
    targets = Targets.of_nodes(np.asarray(task.nodes)[:points])
    reference = lambda t: np.asarray(task.position(t))[:points].ravel()  # noqa: E731
    return TrackingController(sim, targets, reference, settings=ControllerSettings(target_response=method))


def _run(model, disc, task, points: int, method: str, steps: int, step_matrix: str, progress) -> dict:
    sim = Simulator(model, StepSettings(step_matrix=step_matrix), discretisation=disc)
    ctl = _controller(sim, task, points, method)
    a, x, timings = [], [], []
    for k in range(steps):
        cs = ctl.step(k)
        a.append(cs.a), x.append(cs.actual)
        if k >= 2:
            timings.append(cs.timings)
        progress()
    sim.wait_for_factorisation()
    return {"a": np.array(a), "points": np.array(x),
            "phases": {p: float(np.median([t[p] for t in timings])) for p in (*PHASES, "total")}}


def run_task(model_name: str, task_name: str, artisynth: str | None, point_counts, steps: int, reps: int,
             step_matrix: str, cap: bool = True) -> dict:
    """``cap``: point counts above the task's target nodes become that count (the defaults, made for the
    ArtiSynth tongue's 14); without it they are refused (counts a user asked for)."""
    from tqdm import tqdm

    from hydrostat.validate import ParameterError

    model, task = model_and_named_task(model_name, task_name, artisynth)
    n_nodes = len(task.nodes)
    over = [p for p in point_counts if p > n_nodes]
    if over and not cap:
        raise ParameterError("--points", over[0], f"an integer ≤ {n_nodes}", f"number of target points: task "
                             f"{task_name} on {model.name} has {n_nodes} target nodes")
    point_counts = sorted({min(p, n_nodes) for p in point_counts})
    steps = min(steps, int(round(task.duration / StepSettings().h)))
    disc = Discretisation(model)
    runs = {(p, m): [] for p in point_counts for m in METHODS}
    with tqdm(total=reps * len(runs) * steps, desc=f"{task_name} on {model.name}", unit="step") as bar:
        for _ in range(reps):
            for p in point_counts:
                for m in METHODS:
                    runs[p, m].append(_run(model, disc, task, p, m, steps, step_matrix, bar.update))
    cases = []
    for p in point_counts:
        probe = _controller(Simulator(model, discretisation=disc), task, p, "auto")
        first = {m: runs[p, m][0] for m in METHODS}
        da = np.abs(first["adjoint"]["a"] - first["direct"]["a"])
        dx = np.linalg.norm((first["adjoint"]["points"] - first["direct"]["points"]).reshape(steps, p, 3), axis=2)
        cases.append({
            "points": p, "target_rows": 3 * p, "auto": "adjoint" if probe.adjoint else "direct",
            "phases_ms": {m: {ph: float(np.median([r["phases"][ph] for r in runs[p, m]])) for ph in (*PHASES, "total")}
                          for m in METHODS},
            "total_ms_runs": {m: [r["phases"]["total"] for r in runs[p, m]] for m in METHODS},
            "h_ms_runs": {m: [r["phases"]["h"] for r in runs[p, m]] for m in METHODS},
            "adjoint_vs_direct": {"activation_max": float(da.max()),
                                  "activation_peak": float(np.abs(first["direct"]["a"]).max()),
                                  "points_max_m": float(dx.max())},
        })
    return {"model": model.name, "task": task_name, "activations": int(disc.m), "hexes": int(disc.n_elements),
            "dof": int(disc.n), "steps": steps, "reps": reps, "step_matrix": step_matrix, "cases": cases}


def figure(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5.0 * len(results), 4.3), squeeze=False,
                             layout="constrained")
    for ax, r in zip(axes[0], results):
        k = np.array([c["target_rows"] for c in r["cases"]])
        for j, (m, style) in enumerate(zip(METHODS, ("o-", "s--"))):
            for phase, alpha in (("total", 1.0), ("h", 0.55)):
                key = "total_ms_runs" if phase == "total" else "h_ms_runs"
                med = np.array([c["phases_ms"][m][phase] for c in r["cases"]])
                lo = np.array([min(c[key][m]) for c in r["cases"]])
                hi = np.array([max(c[key][m]) for c in r["cases"]])
                ax.errorbar(k, med, yerr=[med - lo, hi - med], fmt=style, color=f"C{j}", alpha=alpha, capsize=3,
                            label=f"{m}: {'step' if phase == 'total' else 'H phase'}")
        ax.axvline(r["activations"] - ADJOINT_MARGIN + 0.5, color="0.6", ls=":", label="auto: adjoint to the left")
        ax.set_xlabel("target rows k (3 per point)")
        ax.set_ylabel(f"median per controlled step (ms), {r['step_matrix']} matrix")
        ax.set_title(f"{r['task']} on {r['model']}, {r['activations']} activations", fontsize=9)
        ax.set_ylim(0, None)
    # below the panels: inside, the legend hid the direct H phase at the largest k
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=7)
    fig.suptitle(f"Target response: direct (m + 1 columns) against adjoint (k + 1, then the step), "
                 f"{results[0]['hexes']} hexes", fontsize=10)
    save_figure(fig, path, dpi=90)


def main(argv=None) -> list[dict]:
    from hydrostat import validate as v

    p = study_parser(__doc__, TASKS)
    p.add_argument("--points", nargs="+", type=v.option_integer(minimum=1), default=None, action=v.distinct_option(),
                   help="numbers of target points (the task's first tip nodes), each ≥ 1 and at most the task's "
                        "target nodes (default: 1 2 3 5 14, capped at the task's)")
    p.add_argument("--steps", type=v.option_integer(minimum=3), default=40, help="controlled steps per run (≥ 3)")
    p.add_argument("--reps", type=v.option_integer(minimum=1), default=3, help="interleaved runs per case (≥ 1)")
    p.add_argument("--step-matrix", default="lagged", choices=("current", "lagged"))
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--redraw", action="store_true", help="only redraw the figure from the JSON in --out")
    args = p.parse_args(argv)
    if args.redraw:
        results = read_json(args.out / "target_response.json")["tasks"]
        figure(results, args.out / "target_response.png")
        return results
    steps, reps = args.steps, args.reps
    points = args.points or [1, 2, 3, 5, 14]
    model = chosen_model(p, args)
    load_start = os.getloadavg()
    results = []
    for i, t in enumerate(args.tasks):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            results.append(run_task(model, t, args.artisynth, points, steps, reps, args.step_matrix,
                                    cap=args.points is None))
        # after every task: an interrupted study keeps the tasks it finished
        write_progress(args.out / "target_response.json", {"tasks": results, "machine": machine(load_start)},
                       complete=i == len(args.tasks) - 1)
    figure(results, args.out / "target_response.png")
    for r in results:
        for c in r["cases"]:
            d, a = c["phases_ms"]["direct"], c["phases_ms"]["adjoint"]
            print(f"{r['task']:22s} m={r['activations']:2d} k={c['target_rows']:2d} auto={c['auto']:7s} "
                  f"step {d['total']:.1f} → {a['total']:.1f} ms, H {d['h']:.2f} → {a['h']:.2f} ms, "
                  f"Δa {c['adjoint_vs_direct']['activation_max']:.1e}, "
                  f"Δp {c['adjoint_vs_direct']['points_max_m']:.1e} m", flush=True)
    return results


if __name__ == "__main__":
    main()
