"""The ``hydrostat`` command."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .control.controller import ControllerSettings as ControllerDefaults
from .errors import HydrostatError, SimulationError
from .output.io import write_json, write_npz


def cmd_show(args) -> int:
    """A model's summary (nodes, elements, DOF, constraints, groups), optionally its
    Fig. 1-like picture (PNG) and a ParaView file of mesh and fibres (VTU)."""
    from .output.summary import summary_markdown

    from problems import get_model_with_exciters

    model = get_model_with_exciters(args.model, args.exciters)
    print(summary_markdown(model))
    print(f"\nexciters ({len(model.exciter_names)}): {', '.join(model.exciter_names)}")
    if args.png:
        from .output.plot import save_model_figure

        print(f"wrote {save_model_figure(model, args.png)}")
    if args.vtu:
        from .output.vtk import write_vtu

        print(f"wrote {write_vtu(args.vtu, model)}")
    return 0


def cmd_simulate(args) -> int:
    """Forward simulation with constant activations; writes every finished step."""
    from tqdm import tqdm

    from problems import get_model
    from .fe.step import Simulator, StepSettings

    model = get_model(args.model)
    sim = Simulator(model, StepSettings(h=args.h, linear_solver=args.linear_solver))
    a = np.zeros(sim.m)
    for item in args.activate:
        name, _, val = item.partition("=")
        if name not in model.exciter_names:
            raise HydrostatError(f"unknown exciter {name!r}; the model has: {', '.join(model.exciter_names)}")
        a[model.exciter_names.index(name)] = float(val or 1.0)
    out = Path(args.out)
    xs, ts = [sim.state.x.copy()], [0.0]
    times = []
    status = "finished"
    bar = tqdm(range(args.steps), desc=f"simulate {model.name}", unit="step", disable=args.quiet)
    try:
        for _ in bar:
            t0 = time.perf_counter()
            s = sim.step(a)
            times.append(time.perf_counter() - t0)
            xs.append(s.x.copy())
            ts.append(s.t)
            bar.set_postfix(ms_per_step=f"{1e3 * np.median(times):.1f}")
    except SimulationError as e:
        status = f"stopped: {e}"
        print(f"hydrostat: {e}", file=sys.stderr)
    finally:
        write_npz(out / "trajectory.npz", t=np.array(ts), x=np.array(xs), elements=model.mesh.elements)
        write_json(out / "summary.json", {
            "model": model.name, "steps": len(ts) - 1, "h": args.h, "status": status,
            "activation": dict(zip(model.exciter_names, a.tolist())),
            "median_step_ms": 1e3 * float(np.median(times)) if times else None,
            "dof": sim.disc.n, "constraints": sim.disc.n_constraints,
        })
    print(f"wrote {out / 'trajectory.npz'} and {out / 'summary.json'} ({len(ts) - 1} steps, {status})")
    return 0 if status == "finished" else 1


def _print_run(record, out) -> None:
    peaks = record.peak_activation()
    top = sorted(peaks.items(), key=lambda kv: -kv[1])
    print(f"{record.task} on {record.model}: {record.n_steps} steps, RMS tip error "
          f"{record.rms_tip_error * 1e3:.2f} mm (peak target displacement {record.peak_displacement * 1e3:.1f} mm)")
    print("peak activation: " + ", ".join(f"{n} {100 * v:.0f}%" for n, v in top if v >= 0.005))
    t = record.median_timings()
    if t:
        print(f"median per step: total {t['total']:.1f} ms (assembly {t['assembly']:.1f}, factor {t['factor']:.1f}, "
              f"H {t['h']:.1f}, QP {t['qp']:.2f}, finish {t['finish']:.1f})")
    for line in record.log:
        print(f"  log: {line}")
    if out is not None:
        print(f"wrote {out}")


def cmd_track(args) -> int:
    """Track a task with the per-step controller; writes the run and its figures."""
    from problems.tasks import TASK_EXCITERS, TASK_NAMES, get_task

    from .control.controller import ControllerSettings
    from .output.run import track
    from .fe.step import Simulator, StepSettings

    if args.task not in TASK_NAMES:
        raise HydrostatError(f"unknown task {args.task!r}; choose one of: {', '.join(TASK_NAMES)}")
    from problems import get_model_with_exciters

    model = get_model_with_exciters(args.model, TASK_EXCITERS[args.task])
    task = get_task(args.task, model)
    sim = Simulator(model, StepSettings(h=args.h, linear_solver=args.linear_solver))
    from problems.tasks import controller_defaults

    chosen = {"w_m": args.wm, "w_a": args.wa, "feedback_time": args.feedback}
    values = {**controller_defaults(model), **{k: v for k, v in chosen.items() if v is not None}}
    if values.get("feedback_time") is not None and values["feedback_time"] <= 0:
        values["feedback_time"] = None
    settings = ControllerSettings(solver=args.solver, **values)
    out = Path(args.out) if args.out else Path("out") / f"{args.task}_{model.name}"
    status = 0
    try:
        record = track(sim, task, out=out, settings=settings, steps=args.steps, progress=not args.quiet,
                       frames=not args.no_frames, resume=args.resume,
                       meta={"model_spec": args.model.partition(":")[0]})
    except SimulationError as e:
        print(f"hydrostat: {e}; every finished step is in {out}", file=sys.stderr)
        return 1
    if not args.no_figures:
        status = _figures(model, record, out, animation=not args.no_animation)
    _print_run(record, out)
    return status


def _figures(model, record, out, animation: bool) -> int:
    try:
        from .output.figures import save_run_figures
    except ImportError:  # pragma: no cover - figures are part of the package
        return 0
    save_run_figures(model, record, out, animation=animation)
    return 0


def cmd_replay(args) -> int:
    """Re-run a recorded run's activations open loop and report how far it strays."""
    from .output.run import RunRecord, replay
    from .fe.step import Simulator, StepSettings

    record = RunRecord.load(args.run)
    spec = args.model or record.settings.get("model_spec")
    if spec is None:
        raise HydrostatError(f"{args.run} does not say which model it ran on; pass --model")
    exciters = "unilateral" if any(n.endswith(("_L", "_R")) for n in record.exciter_names) else "bilateral"
    from problems import get_model_with_exciters

    model = get_model_with_exciters(spec, exciters)
    if list(model.exciter_names) != list(record.exciter_names):
        raise HydrostatError(f"model {model.name} has exciters {model.exciter_names}, the run {record.exciter_names}")
    step = record.settings.get("step", {})
    sim = Simulator(model, StepSettings(**step) if step else StepSettings(h=record.h))
    states = replay(sim, record, progress=not args.quiet)
    dev = np.array([np.abs(s.x - x).max() for s, x in zip(states, record.positions)])
    result = {"run": str(args.run), "steps": len(states) - 1, "max_deviation_m": float(dev.max()),
              "deviation_per_step_m": dev.tolist()}
    write_json(Path(args.run) / "replay.json", result)
    print(f"replayed {len(states) - 1} steps open loop: largest deviation from the controlled run "
          f"{dev.max():.3e} m (written to {Path(args.run) / 'replay.json'})")
    return 0


def cmd_optimise(args) -> int:
    """Whole-movement trajectory optimisation of a task (warm-started from local tracking)."""
    from problems import get_model_with_exciters
    from problems.tasks import TASK_EXCITERS, TASK_NAMES, controller_defaults, get_task

    from .control.controller import ControllerSettings
    from .control.trajectory import TrajectorySettings
    from .fe.step import Simulator, StepSettings
    from .output.optimise import optimise

    if args.task not in TASK_NAMES:
        raise HydrostatError(f"unknown task {args.task!r}; choose one of: {', '.join(TASK_NAMES)}")
    model = get_model_with_exciters(args.model, TASK_EXCITERS[args.task])
    task = get_task(args.task, model)
    sim = Simulator(model, StepSettings(h=args.h))
    chosen = {"w_m": args.wm, "w_a": args.wa}
    controller = ControllerSettings(**{**controller_defaults(model), **{k: v for k, v in chosen.items()
                                                                        if v is not None}})
    settings = TrajectorySettings(grid=args.grid, method=args.method, max_iter=args.max_iter, tol=args.tol)
    out = Path(args.out) if args.out else Path("out") / f"optimise_{args.task}_{model.name}"
    record, result = optimise(sim, task, settings=settings, controller=controller, out=out, steps=args.steps,
                              progress=not args.quiet, resume=args.resume,
                              meta={"model_spec": args.model.partition(":")[0]})
    if not args.no_figures:
        _figures(model, record, out, animation=False)
    print(f"{task.name} on {model.name}: {result.method} optimisation {result.status} after {result.iterations} "
          f"iterations, objective {result.objective:.6g} (warm start {result.objective_start:.6g}), "
          f"stationarity {result.stationarity:.2e} (tol {result.tol:g}), {result.wall_time_s:.1f} s")
    _print_run(record, out)
    if result.interrupted:
        print(f"hydrostat: interrupted; the best point so far is in {out} (continue with --resume)",
              file=sys.stderr)
        return 130
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hydrostat", description="Muscle activations for FE muscular hydrostats")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("show", help="summary of a model, its picture (--png) and a ParaView file (--vtu)")
    s.add_argument("model", nargs="?", default="tongue", help="tongue (built-in), beam or artisynth[:PATH]")
    s.add_argument("--exciters", choices=("bilateral", "unilateral"), default=None,
                   help="exciter set of the tongues (default bilateral)")
    s.add_argument("--png", default=None, help="write a Fig. 1-like picture here")
    s.add_argument("--vtu", default=None, help="write mesh and fibres for ParaView here")
    s.set_defaults(func=cmd_show)
    s = sub.add_parser("simulate", help="forward simulation with constant activations")
    s.add_argument("--model", default="beam")
    s.add_argument("--steps", type=int, default=50)
    s.add_argument("--h", type=float, default=0.01, help="time step, s")
    s.add_argument("--activate", nargs="*", default=["UL_L=1", "UL_R=1"], metavar="EXCITER[=A]")
    s.add_argument("--linear-solver", default="auto")
    s.add_argument("--out", default="out/simulate")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_simulate)
    s = sub.add_parser("track", help="predict the activations that make the tip follow a task")
    s.add_argument("task", help="protrusion, upward-bending, left-lateral-bending or right-lateral-bending")
    s.add_argument("--model", default="tongue", help="tongue (built-in), artisynth[:PATH] or beam")
    s.add_argument("--solver", default="qpoases", help="qpoases, daqp, osqp, proxqp, highs or ipopt")
    s.add_argument("--wm", type=float, default=None,
                   help=f"weight of the motion target (default {ControllerDefaults.w_m})")
    s.add_argument("--wa", type=float, default=None,
                   help=f"weight of the L2 regulariser (default {ControllerDefaults.w_a}; the model's own where it has one)")
    s.add_argument("--feedback", type=float, default=None,
                   help=f"position feedback time constant τ, s; 0 turns it off (default {ControllerDefaults.feedback_time})")
    s.add_argument("--h", type=float, default=0.01, help="time step, s")
    s.add_argument("--steps", type=int, default=None, help="number of steps (default: the task's duration)")
    s.add_argument("--linear-solver", default="auto")
    s.add_argument("--out", default=None, help="run directory (default out/TASK_MODEL)")
    s.add_argument("--resume", action="store_true", help="continue the run in --out from its last step")
    s.add_argument("--no-frames", action="store_true", help="do not write the ParaView time series")
    s.add_argument("--no-figures", action="store_true", help="do not draw the run's figures")
    s.add_argument("--no-animation", action="store_true", help="draw the figures but not the animation")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_track)
    s = sub.add_parser("replay", help="re-run a recorded run's activations open loop")
    s.add_argument("run", help="run directory written by hydrostat track")
    s.add_argument("--model", default=None, help="model (default: the one the run names)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_replay)
    s = sub.add_parser("optimise", help="optimise the whole movement's activations (trajectory optimisation)")
    s.add_argument("task", help="protrusion, upward-bending, left-lateral-bending or right-lateral-bending")
    s.add_argument("--model", default="tongue", help="tongue (built-in), artisynth[:PATH] or beam")
    s.add_argument("--grid", type=float, default=None, help="control grid spacing, s (default: every step)")
    s.add_argument("--method", choices=("reduced", "full"), default="reduced",
                   help="reduced (adjoint gradients; tongues) or full (direct transcription; small meshes)")
    s.add_argument("--max-iter", type=int, default=200, help="Ipopt iteration limit")
    s.add_argument("--tol", type=float, default=1e-6, help="stationarity tolerance (relative objective)")
    s.add_argument("--wm", type=float, default=None, help="weight of the motion target (as for track)")
    s.add_argument("--wa", type=float, default=None, help="weight of the L2 regulariser (as for track)")
    s.add_argument("--h", type=float, default=0.01, help="time step, s")
    s.add_argument("--steps", type=int, default=None, help="number of steps (default: the task's duration)")
    s.add_argument("--out", default=None, help="run directory (default out/optimise_TASK_MODEL)")
    s.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    s.add_argument("--no-figures", action="store_true", help="do not draw the run's figures")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_optimise)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except HydrostatError as e:
        print(f"hydrostat: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
