"""Whole-movement optimisation as a run: warm start, checkpoints, progress, record and files.

Files in the run directory, besides the run record's (:mod:`hydrostat.output.run`;
the record is the implicit map's forward simulation of the optimal
activations): ``optimisation.json`` (:class:`OptimisationResult` fields:
status, iterations, objective history, final and start objective,
stationarity and its tolerance, wall time, forward and adjoint simulations,
cost split) and ``optimisation_checkpoint.npz`` (the best knot activations so
far, rewritten atomically every iteration; ``resume=True`` starts from it).
"""
from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..control.controller import ControllerSettings
from ..control.trajectory import TrajectoryProblem, TrajectorySettings
from ..control.trajectory_solvers import (Monitor, OptimisationResult, solve_full, solve_lbfgsb,
                                                 solve_reduced, solve_sqp)
from ..errors import HydrostatError
from ..fe.step import Simulator
from .io import write_json, write_npz
from .provenance import canonical, provenance
from .run import RunRecord, _diff, _Frames, track

CHECKPOINT = "optimisation_checkpoint.npz"


def _warm_start(problem: TrajectoryProblem, sim: Simulator, task, controller: ControllerSettings, warm,
                progress: bool):
    if not isinstance(warm, str):
        A = np.asarray(warm.activations, dtype=float)
        if A.shape != (problem.n_steps, problem.m):
            raise HydrostatError(f"warm-start record has activations of shape {A.shape}, the problem needs "
                                 f"({problem.n_steps}, {problem.m})")
        return problem.knots_from(A), "record"
    if warm == "zero":
        return np.clip(np.zeros(problem.n_variables), problem.lower, problem.upper), "zero"
    local = Simulator(sim.model, sim.settings, discretisation=sim.disc)
    local.state = sim.state.copy()
    rec = track(local, task, settings=controller, terms=None, steps=problem.n_steps, progress=progress,
                frames=False, warn_ratio=np.inf)
    return problem.knots_from(np.asarray(rec.activations)), "local"


def record_of(problem: TrajectoryProblem, alpha: np.ndarray, meta: dict) -> RunRecord:
    """The run record of activations α: the implicit map simulated forward."""
    sim, disc = problem.sim, problem.disc
    A = problem.activations(alpha)
    steps = problem.simulate(A)
    rec = RunRecord(sim.model.name, problem.task.name, list(sim.model.exciter_names),
                    list(problem.targets.labels), problem.targets.nodes, problem.h, meta)
    rec.times.append(problem.t0)
    rec.positions.append(problem.x0.copy())
    rec.targets.append(problem.reference(problem.t0))
    rec.actual.append(problem.targets.measure(problem.x0))
    for j, st in enumerate(steps):
        t = problem.t0 + (j + 1) * problem.h
        rec.times.append(t)
        rec.positions.append(st.x_next.copy())
        rec.activations.append(A[j].copy())
        rec.targets.append(problem.reference(t))
        rec.actual.append(problem.targets.measure(st.x_next))
        rec.solvers.append("trajectory")
        rec.statuses.append(f"implicit step, {st.iterations} iterations")
        rec.timings.append({})
    rec.velocity = disc.expand(steps[-1].w[: disc.n]).reshape(-1, 3)
    return rec


#: what a resumed optimisation may change: how the problem is solved, not which problem it is
SOLVER_SETTINGS = ("method", "optimiser", "max_iter", "tol", "hessian", "decrease_tol", "warm_start")


def _problem_identity(problem: TrajectoryProblem, settings: TrajectorySettings, controller: ControllerSettings,
                      spec: str | None) -> dict:
    """What makes two optimisations one problem: model and task (content hashes), step, controller
    weights, terms, knot grid and steps. The checkpoint keeps it, so a resume on another problem with
    as many variables (another weight, task or model of the same size) is refused, not continued."""
    sim = problem.sim
    return canonical({"provenance": provenance(sim.model, problem.task, problem.h, spec),
                      "step": asdict(sim.settings), "controller": asdict(controller),
                      "terms": [repr(t) for t in problem.terms], "n_steps": problem.n_steps,
                      "n_variables": problem.n_variables,
                      "trajectory": {k: v for k, v in asdict(settings).items() if k not in SOLVER_SETTINGS}})


def _load_checkpoint(out: Path, problem: TrajectoryProblem, identity: dict) -> dict:
    """The checkpoint in ``out``, refused (naming what differs) unless it is this problem's."""
    from .provenance import refuse_differences, same_model

    path = out / CHECKPOINT
    try:
        with np.load(path) as z:
            previous = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise HydrostatError(f"cannot resume: {path} is not a readable checkpoint ({e})") from None
    missing = {"alpha", "iterations", "history", "scale", "objective_start"} - set(previous)
    if missing:
        raise HydrostatError(f"cannot resume: {path} lacks {', '.join(sorted(missing))}")
    if previous["alpha"].shape != (problem.n_variables,):
        raise HydrostatError(f"cannot resume: the checkpoint in {out} has {previous['alpha'].size} variables, "
                             f"this problem {problem.n_variables} (different grid, steps or exciters)")
    if "problem" in previous:  # a checkpoint written before it kept its problem is taken on its size alone
        stored = json.loads(str(previous["problem"]))
        refuse_differences(stored.get("provenance"), identity["provenance"], "resume")
        if same_model(stored.get("provenance") or {}, identity["provenance"]):
            stored["provenance"]["model_spec"] = identity["provenance"]["model_spec"]  # moved, same content
        diffs = _diff(stored, identity)
        if diffs:
            listing = "; ".join(f"{k}: checkpoint {a!r}, now {b!r}" for k, a, b in diffs[:8])
            raise HydrostatError(f"cannot resume the optimisation in {out}: the problem differs from its "
                                 f"checkpoint's: {listing}. Only the solver's settings ({', '.join(SOLVER_SETTINGS)}) "
                                 "may change; drop --resume (resume=False) or choose another --out to start anew")
    return previous


class _Progress:
    def __init__(self, enabled: bool, total: int, desc: str, initial: int):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit="it")

    def update(self, k, f, stat):
        if self.bar is not None:
            s = "–" if stat is None else f"{stat:.2e}"
            self.bar.set_postfix_str(f"J/J0 {f:.6g}, stationarity {s}", refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def optimise(sim: Simulator, task, terms=None, settings: TrajectorySettings = TrajectorySettings(),
             controller: ControllerSettings = ControllerSettings(), out: str | Path | None = None,
             warm_start=None, steps: int | None = None, progress: bool = True, resume: bool = False,
             frames: bool = True, meta: dict | None = None) -> tuple[RunRecord, OptimisationResult]:
    """Optimise a task's whole movement (:mod:`hydrostat.control.trajectory`) and write the run.

    ``warm_start`` (a RunRecord, 'local' or 'zero') overrides ``settings.warm_start``.
    With ``out``, the best activations are checkpointed every iteration and
    ``resume=True`` continues from the checkpoint there. Ctrl-C stops at the
    end of the current iteration keeping the best point (a second Ctrl-C at
    once); the result then has ``interrupted`` set and status 'User_Requested_Stop'.
    """
    t_start = time.perf_counter()
    problem = TrajectoryProblem(sim, task, terms, settings, controller, steps)
    out = Path(out) if out is not None else None
    meta = dict(meta or {})
    identity = _problem_identity(problem, settings, controller, meta.get("model_spec"))
    previous = None
    if resume and out is not None and (out / CHECKPOINT).is_file():
        previous = _load_checkpoint(out, problem, identity)
        alpha0, source = previous["alpha"], "checkpoint"
    else:
        alpha0, source = _warm_start(problem, sim, task, controller,
                                     warm_start if warm_start is not None else settings.warm_start, progress)
    j_local = problem.evaluate(alpha0, gradient=False).objective
    done_before = int(previous["iterations"]) if previous is not None else 0
    history_before = list(previous["history"]) if previous is not None else []
    scale = float(previous["scale"]) if previous is not None else 1.0 / max(j_local, 1e-300)
    j_start = float(previous["objective_start"]) if previous is not None else j_local
    bar = _Progress(progress, done_before + settings.max_iter, f"optimise {task.name} on {sim.model.name}",
                    done_before)

    problem_json = np.array(json.dumps(identity, sort_keys=True))

    def on_iteration(k, alpha, f, stat):
        bar.update(k, f, stat)
        if out is not None and monitor.best_alpha is not None:
            write_npz(out / CHECKPOINT, alpha=monitor.best_alpha, iterations=np.array(done_before + k + 1),
                      history=np.array(history_before + monitor.history), scale=np.array(scale),
                      objective_start=np.array(j_start), problem=problem_json)

    monitor = Monitor(on_iteration)
    old = None
    if threading.current_thread() is threading.main_thread():
        def stop(signum, frame):
            monitor.stop_requested = True
            signal.signal(signal.SIGINT, old)  # a second Ctrl-C interrupts at once

        old = signal.signal(signal.SIGINT, stop)
    try:
        reduced = {"sqp": solve_sqp, "lbfgsb": solve_lbfgsb, "ipopt": solve_reduced}[settings.optimiser]
        solve = reduced if settings.method == "reduced" else solve_full
        result = solve(problem, alpha0, monitor, scale)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
        bar.close()
    result.iterations += done_before
    result.objective_history = history_before + result.objective_history
    result.objective_start = j_start
    result.wall_time_s = time.perf_counter() - t_start
    result.forward_simulations = problem.forward_simulations
    result.adjoint_simulations = problem.adjoint_simulations
    # 'method' says what made the record (replay reads it); the settings' own method is the transcription
    info = {"method": {**{k: v for k, v in asdict(settings).items() if k not in ("warm_start", "method")},
                       "method": "trajectory", "transcription": settings.method, "warm_start": source},
            "controller": asdict(controller), "step": asdict(sim.settings),
            "terms": [repr(t) for t in problem.terms], **meta, "provenance": identity["provenance"]}
    record = record_of(problem, result.alpha, info)
    if out is not None:
        write_npz(out / CHECKPOINT, alpha=result.alpha, iterations=np.array(result.iterations),
                  history=np.array(result.objective_history), scale=np.array(scale),
                  objective_start=np.array(j_start), problem=problem_json)
        record.save(out)
        if frames:
            writer = _Frames(out, sim.model, problem.targets, task, record)  # writes the first state
            for k in range(1, len(record.times)):
                writer.append(record.times[k], record.positions[k], record.activations[k - 1])
        write_json(out / "optimisation.json", {**result.as_dict(), "objective_warm_start_source": source,
                                               "n_variables": problem.n_variables, "n_steps": problem.n_steps,
                                               "grid_s": settings.grid})
    return record, result
