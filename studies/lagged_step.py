r"""The lagged step matrix (issue 10, "real time"): what it saves and what it changes.

``StepSettings(step_matrix='lagged')`` solves step k with step k − 1's factorised matrix and the chord
correction (K_{k−1} − K_k) x_p on the right-hand side (:mod:`hydrostat.fe.lagged`); the factorisation
of step k's own matrix runs on a worker thread while step k solves. This study answers, on the paper's
three tasks:

- **Time.** The controlled step's phases with the current and the lagged matrix, runs interleaved in
  one process (``--reps`` each), medians over the steps (first excluded).
- **Controlled result.** The target points' positions of the lagged run against the current run's
  (RMS and max over the run), beside each run's tracking error.
- **The chosen activations.** The lagged run's activations against the current run's (RMS and max over
  steps and exciters), beside their own discretisation error: the current run's against the controller
  at h/2, whose two sub-steps per step are averaged. (The chord correction makes the step's solution for
  given activations O(h²)-close, but the controller chooses them from the lagged matrix's response,
  which is O(h) off.)
- **The forward map against the step's own error.** The current run's activations replayed open loop
  with the current matrix, the lagged matrix, and the current matrix at h/4 (each activation held over
  four sub-steps). ``lag`` = |x_lagged − x_current| and ``own`` = |x_current − x_{h/4}| at the target
  points and over all nodes; ``own`` underestimates the step's error at h by the h/4 run's own
  (×4/3 for a first-order method), so ``lag / own`` overstates the ratio a little.

Writes results/lagged_step/lagged_step.json (with the per-step series the figure draws) and
lagged_step.png. Usage:
python studies/lagged_step.py [--artisynth PATH] [--model artisynth|tongue|beam] [--tasks …] [--steps N] [--reps R]
python studies/lagged_step.py --redraw    # the figure again from the JSON
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from hydrostat.control.controller import TrackingController
from hydrostat.control.timing import PHASES
from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.step import Simulator, State, StepSettings
from hydrostat.output.io import save_figure, write_progress
from hydrostat.validate import option_integer
from hydrostat.output.provenance import machine
from problems import chosen_model, study_parser

TASKS = ("protrusion", "upward-bending", "left-lateral-bending")
OUT = Path(__file__).resolve().parents[1] / "results" / "lagged_step"


def _model_and_task(model_name: str, task_name: str, artisynth: str | None):
    from problems import model_and_named_task

    return model_and_named_task(model_name, task_name, artisynth)


def _controlled(model, disc, task, mode: str, steps: int, progress, h: float = StepSettings().h) -> dict:
    sim = Simulator(model, StepSettings(step_matrix=mode, h=h), discretisation=disc)
    ctl = TrackingController.for_task(sim, task)
    actual, target, acts, timings = [], [], [], []
    for k in range(steps):
        cs = ctl.step(k)
        actual.append(cs.actual), target.append(cs.target), acts.append(cs.a)
        if k:
            timings.append(cs.timings)
        progress()
    lagged = sim._lagged.lagged_steps if sim._lagged is not None else 0
    return dict(actual=np.array(actual), target=np.array(target), a=np.array(acts), timings=timings,
                lagged_steps=lagged, targets=ctl.targets)


def _replay(model, disc, activations, settings: StepSettings, sub: int, targets, progress):
    """States at the 10 ms grid, each activation held over ``sub`` sub-steps (the fibre stiffness at the
    previous activation on the first, as the controller took it)."""
    sim = Simulator(model, settings, discretisation=disc)
    N = disc.n_nodes
    sim.state = State(0.0, model.mesh.nodes.copy(), np.zeros((N, 3)), np.zeros(sim.m), np.zeros(disc.n_constraints))
    a_prev = np.zeros(sim.m)
    xs, points = [], []
    for a in activations:
        for j in range(sub):
            sim.step(a, stiffness_activation=a_prev if j == 0 else a)
        a_prev = a
        xs.append(sim.state.x.copy())
        points.append(targets.measure(sim.state.x))
        progress()
    return np.array(xs), np.array(points)


def _activation_norms(d: np.ndarray) -> dict:
    """RMS and max over steps and exciters of a difference of activations (steps, m)."""
    return {"rms": float(np.sqrt((d ** 2).mean())), "max": float(np.abs(d).max())}


def _norms(d: np.ndarray) -> dict:
    """RMS and max over time of a difference of positions (steps, points·3 or nodes, 3)."""
    d = d.reshape(d.shape[0], -1, 3)
    r = np.linalg.norm(d, axis=2)
    return {"rms_m": float(np.sqrt((r ** 2).mean())), "max_m": float(r.max())}


def run_task(model_name: str, task_name: str, artisynth: str | None, steps: int, reps: int) -> dict:
    from tqdm import tqdm

    model, task = _model_and_task(model_name, task_name, artisynth)
    steps = min(steps, int(round(task.duration / 0.01)))
    disc = Discretisation(model)
    total = 2 * reps * steps + 8 * steps
    with tqdm(total=total, desc=f"{task_name} on {model.name}", unit="step") as bar:
        runs = {"current": [], "lagged": []}
        for _ in range(reps):  # interleaved: the machine's load falls on both alike
            for mode in runs:
                runs[mode].append(_controlled(model, disc, task, mode, steps, bar.update))
        cur, lag = runs["current"][-1], runs["lagged"][-1]
        targets = cur["targets"]
        h = StepSettings().h
        x_cur, p_cur = _replay(model, disc, cur["a"], StepSettings(), 1, targets, bar.update)
        x_lag, p_lag = _replay(model, disc, cur["a"], StepSettings(step_matrix="lagged"), 1, targets, bar.update)
        x_ref, p_ref = _replay(model, disc, cur["a"], StepSettings(h=h / 4), 4, targets, bar.update)
        # the activations' own discretisation error: the controller at h/2, each pair of its steps averaged
        half = _controlled(model, disc, task, "current", 2 * steps, bar.update, h=h / 2)["a"]
        a_half = 0.5 * (half[0::2] + half[1::2])
    phases = {}
    for mode, rs in runs.items():
        rows = [t for r in rs for t in r["timings"]]
        phases[mode] = {k: float(np.median([t[k] for t in rows])) for k in (*PHASES, "total")}
    lag_points, own_points = _norms(p_lag - p_cur), _norms(p_cur - p_ref)
    return {
        "model": model.name, "task": task_name, "steps": steps, "hexes": int(disc.n_elements), "dof": int(disc.n),
        "exciters": int(disc.m), "reps": reps, "phases_ms": phases,
        "speed_up": phases["current"]["total"] / phases["lagged"]["total"],
        "lagged_steps": lag["lagged_steps"],
        "controlled": {
            "lagged_vs_current": _norms(lag["actual"] - cur["actual"]),
            "tracking_error_current": _norms(cur["actual"] - cur["target"]),
            "tracking_error_lagged": _norms(lag["actual"] - lag["target"]),
        },
        "activations": {
            "lagged_vs_current": _activation_norms(lag["a"] - cur["a"]),
            "current_h_vs_half_h": _activation_norms(cur["a"] - a_half),
            "peak_current": float(cur["a"].max()),
        },
        "open_loop": {
            "lag_points": lag_points, "own_points": own_points,
            "lag_nodes": _norms(x_lag - x_cur), "own_nodes": _norms(x_cur - x_ref),
            "lag_over_own_rms": lag_points["rms_m"] / own_points["rms_m"],
        },
        "series": {"lag": np.linalg.norm((p_lag - p_cur).reshape(steps, -1, 3), axis=2).max(axis=1),
                    "own": np.linalg.norm((p_cur - p_ref).reshape(steps, -1, 3), axis=2).max(axis=1),
                    "controlled": np.linalg.norm((lag["actual"] - cur["actual"]).reshape(steps, -1, 3),
                                                 axis=2).max(axis=1),
                    "tracking": np.linalg.norm((cur["actual"] - cur["target"]).reshape(steps, -1, 3),
                                               axis=2).max(axis=1)},
    }


def figure(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 6.4), squeeze=False)
    for j, r in enumerate(results):
        s = {k: np.asarray(v) for k, v in r["series"].items()}
        t = 0.01 * np.arange(1, len(s["lag"]) + 1)
        ax = axes[0, j]
        ax.semilogy(t, s["own"], label="step's own error (h against h/4)", color="C3")
        ax.semilogy(t, s["lag"], label="lagged − current, open loop", color="C0")
        ax.semilogy(t, s["controlled"], label="lagged − current, controlled", color="C0", ls="--")
        ax.semilogy(t, s["tracking"], label="tracking error (current)", color="0.6", ls=":")
        # the exciter count was written under "activations" and overwritten by the activation norms before
        ax.set_title(f"{r['task']}\n{r['model']}" + (f", {r['exciters']} exciters" if "exciters" in r else ""),
                     fontsize=10)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("max over target points (m)")
        if j == 0:
            ax.legend(fontsize=7)
        ax = axes[1, j]
        bottom = np.zeros(2)
        for k, phase in enumerate(PHASES):
            v = np.array([r["phases_ms"][m][phase] for m in ("current", "lagged")])
            ax.bar(["current", "lagged"], v, bottom=bottom, label=phase, color=f"C{k}")
            bottom += v
        for i, m in enumerate(("current", "lagged")):
            ax.text(i, r["phases_ms"][m]["total"] + 0.3, f"{r['phases_ms'][m]['total']:.1f} ms", ha="center")
        ax.set_ylabel("controlled step, median (ms)")
        ax.set_ylim(0, 1.5 * max(r["phases_ms"][m]["total"] for m in ("current", "lagged")))
        if j == 0:
            ax.legend(fontsize=7, loc="upper right", ncol=3)
    fig.suptitle(f"Lagged step matrix ({results[0]['hexes']} hexes)")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def main(argv=None) -> list[dict]:
    p = study_parser(__doc__, TASKS)
    p.add_argument("--steps", type=option_integer(minimum=2), default=100, help="steps per task (≥ 2)")
    p.add_argument("--reps", type=option_integer(minimum=1), default=2,
                   help="interleaved controlled runs per mode (≥ 1)")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--redraw", action="store_true", help="only redraw the figure from the JSON in --out")
    args = p.parse_args(argv)
    if args.redraw:
        import json

        results = json.loads((args.out / "lagged_step.json").read_text())["cases"]
        figure(results, args.out / "lagged_step.png")
        return results
    model = chosen_model(p, args)
    load_start = os.getloadavg()
    results = []

    def save(complete: bool):  # after every task: an interrupted study keeps the tasks it finished
        write_progress(args.out / "lagged_step.json", {
            "cases": [{**r, "series": {k: np.asarray(v).tolist() for k, v in r["series"].items()}} for r in results],
            "machine": machine(load_start)}, complete)

    for i, t in enumerate(args.tasks):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            results.append(run_task(model, t, args.artisynth, args.steps, args.reps))
        save(complete=i == len(args.tasks) - 1)
    figure(results, args.out / "lagged_step.png")
    for r in results:
        ph = r["phases_ms"]
        o = r["open_loop"]
        print(f"{r['task']:22s} step {ph['current']['total']:.1f} → {ph['lagged']['total']:.1f} ms  "
              f"controlled Δ RMS {r['controlled']['lagged_vs_current']['rms_m']:.2e} m  "
              f"open loop lag {o['lag_points']['rms_m']:.2e} vs own {o['own_points']['rms_m']:.2e} m  "
              f"activations Δ RMS {r['activations']['lagged_vs_current']['rms']:.1e} vs h → h/2 "
              f"{r['activations']['current_h_vs_half_h']['rms']:.1e}", flush=True)
    return results


if __name__ == "__main__":
    main()
