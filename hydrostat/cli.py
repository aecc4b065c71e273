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


# -- checks of the options (hydrostat.validate names option, value, range and meaning) -------------
def _opt_real(name, value, meaning, **kw):
    from . import validate as v

    return None if value is None else v.real(name, value, meaning, **kw)


def _opt_steps(value):
    from . import validate as v

    if value is None:
        return None
    try:
        value = int(value) if str(value).strip().lstrip("+-").isdigit() else value
    except ValueError:
        pass
    return v.integer("--steps", value, "number of time steps to run", minimum=1, maximum=10_000_000)


def _opt_h(value, duration=None):
    from . import validate as v

    # at least 1 µs: a smaller step is a typo, and would need more than a million steps per second simulated
    return v.real("--h", value, "time step, s" + (f" (the task lasts {duration:g} s)" if duration else ""),
                  minimum=1e-6, maximum=duration if duration else 10.0)


def _opt_feedback(value):
    """``off``/``none`` turns the feedback off; otherwise a positive time constant (0 is refused: it meant off)."""
    from . import validate as v

    if value is None:
        return "default"
    if isinstance(value, str) and value.strip().lower() in ("off", "none"):
        return None
    return v.positive("--feedback", value, "position feedback time constant τ, s; 'off' turns the feedback off",
                      maximum=1e6)


def _out_dir(path) -> Path:
    """A run directory that can be written, checked before anything is computed."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise HydrostatError(f"--out {out} is an existing file, not a directory; name a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".hydrostat-write-test-{__import__('os').getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise HydrostatError(f"--out {out} cannot be written ({e.strerror or e}); choose another directory") from None
    return out


def _print_checks(checks) -> None:
    print("\nplausibility checks:")
    for c in checks:
        print("  " + c.line())


def _require_plausible(model, task=None, allow_free=False) -> None:
    from .fe.checks import require_plausible

    require_plausible(model, task, allow_free=allow_free,
                      warn=lambda c: print(f"hydrostat: warning: {c.name}: {c.message}", file=sys.stderr))


def _figure_format(option: str, path: str) -> None:
    """Refuse a figure file whose suffix matplotlib cannot write, naming the formats it can."""
    from matplotlib.backend_bases import FigureCanvasBase

    formats = FigureCanvasBase.get_supported_filetypes()
    suffix = Path(path).suffix.lstrip(".").lower()
    if suffix not in formats:
        raise HydrostatError(f"{option} {path}: name a figure file ending in one of "
                             f"{', '.join('.' + f for f in sorted(formats))}, or an existing directory")


def cmd_show(args) -> int:
    """A model's summary (nodes, elements, DOF, constraints, groups), optionally its
    Fig. 1-like picture (PNG) and a ParaView file of mesh and fibres (VTU)."""
    from .output.summary import summary_markdown

    from problems import get_model_with_exciters

    from .fe.checks import check_model

    # the output names are checked before the model is built and its summary printed
    if args.vtu and not Path(args.vtu).is_dir() and Path(args.vtu).suffix != ".vtu":
        raise HydrostatError(f"--vtu {args.vtu}: name a .vtu file or an existing directory")
    if args.png and not Path(args.png).is_dir():
        _figure_format("--png", args.png)
    from problems.files import exciter_set_names

    sets = exciter_set_names(args.model) if args.exciters is not None else None
    if sets is not None and args.exciters not in sets:
        raise HydrostatError(f"--exciters {args.exciters}: model {args.model} " + (
            f"has the exciter sets {', '.join(sets)}" if sets else "has one exciter set, which has no name: "
            "leave --exciters out"))
    model = get_model_with_exciters(args.model, args.exciters)
    print(summary_markdown(model))
    print(f"\nexciters ({len(model.exciter_names)}): {', '.join(model.exciter_names)}")
    checks = check_model(model, allow_free=args.allow_free)
    _print_checks(checks)
    if args.vtu and Path(args.vtu).is_dir():
        args.vtu = str(Path(args.vtu) / f"{model.name}.vtu")
    if args.png and Path(args.png).is_dir():
        args.png = str(Path(args.png) / f"{model.name}.png")
    if args.png:
        from .output.plot import save_model_figure

        print(f"wrote {save_model_figure(model, args.png)}")
    if args.vtu:
        from .output.vtk import write_vtu

        print(f"wrote {write_vtu(args.vtu, model)}")
    return 1 if any(c.status == "fail" for c in checks) else 0


#: what ``simulate`` activates when --activate is not given: the beam's upper layer, which bends it up
BEAM_ACTIVATION = ("UL_L=1", "UL_R=1")


def cmd_simulate(args) -> int:
    """Forward simulation with constant activations; writes every finished step."""
    from tqdm import tqdm

    from problems import get_model
    from .fe.step import Simulator, StepSettings

    from . import validate as v

    args.h = _opt_h(args.h)
    args.steps = _opt_steps(args.steps)
    step_settings = StepSettings(h=args.h, linear_solver=args.linear_solver)
    model = get_model(args.model)
    _require_plausible(model, allow_free=args.allow_free)
    a = np.zeros(len(model.exciter_names))
    if args.activate is None:
        if not set(BEAM_ACTIVATION) <= set(model.exciter_names):
            raise HydrostatError(f"--activate not given, and its default ({' '.join(BEAM_ACTIVATION)}) is the beam's: "
                                 f"model {model.name} has the exciters {', '.join(model.exciter_names)}; pass "
                                 "--activate EXCITER[=A] … (or --activate alone for a passive run)")
        args.activate = list(BEAM_ACTIVATION)
    for item in args.activate:
        name, eq, val = item.partition("=")
        if name not in model.exciter_names:
            raise HydrostatError(f"unknown exciter {name!r}; the model has: {', '.join(model.exciter_names)}")
        a[model.exciter_names.index(name)] = v.real(f"--activate {name}", val if eq else 1.0,
                                                    f"activation of exciter {name}, a fraction of its maximum force",
                                                    minimum=0.0, maximum=1.0)
    out = _out_dir(args.out)
    sim = Simulator(model, step_settings)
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
    except KeyboardInterrupt:
        status = "interrupted"
    finally:
        write_npz(out / "trajectory.npz", t=np.array(ts), x=np.array(xs), elements=model.mesh.elements)
        write_json(out / "summary.json", {
            "model": model.name, "steps": len(ts) - 1, "h": args.h, "status": status,
            "activation": dict(zip(model.exciter_names, a.tolist())),
            "median_step_ms": 1e3 * float(np.median(times)) if times else None,
            "dof": sim.disc.n, "constraints": sim.disc.n_constraints,
        })
    print(f"wrote {out / 'trajectory.npz'} and {out / 'summary.json'} ({len(ts) - 1} steps, {status})")
    if status == "interrupted":
        print(f"hydrostat: interrupted; {len(ts) - 1} steps saved in {out}", file=sys.stderr)
        return 130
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

    from problems.tasks import controller_defaults

    chosen = {"w_m": _opt_real("--wm", args.wm, "weight of the motion-target term (0 would track nothing)",
                               minimum=0.0, strict_minimum=True, maximum=1e12),
              "w_a": _opt_real("--wa", args.wa, "weight of the L2 activation regulariser", minimum=0.0, maximum=1e12)}
    feedback = _opt_feedback(args.feedback)
    steps = _opt_steps(args.steps)
    _opt_h(args.h)
    if args.out:
        _out_dir(args.out)
    horizon = _horizon_settings(args)  # checked before the model is built
    if horizon is not None and args.target_response == "adjoint":
        raise HydrostatError("--target-response adjoint gives the first stage's target rows only; the horizon "
                             "propagates the whole state: use --target-response direct or auto with --horizon")
    if args.task_file and args.task:
        raise HydrostatError(f"two tasks given: {args.task!r} and --task {args.task_file}; pass one of them")
    task_file = args.task_file or (args.task if (args.task or "").endswith(".toml") else None)
    if task_file is not None:  # markers from a task file (hydrostat.data.taskfile)
        from problems.files import model_and_task

        from .data.taskfile import task_model_spec

        args.model = args.model or task_model_spec(task_file)
        model, task = model_and_task(task_file, args.model)
    else:
        if args.task not in TASK_NAMES:
            raise HydrostatError(f"unknown task {args.task!r}; choose one of: {', '.join(TASK_NAMES)}, "
                                 "or --task FILE.toml")
        from problems import get_model_with_exciters

        args.model = args.model or "tongue"
        model = get_model_with_exciters(args.model, TASK_EXCITERS[args.task])
        task = get_task(args.task, model)
    suffix = (f"_N{horizon.n_stages}" if horizon is not None else "") + \
        ("_implicit" if args.integrator == "implicit" else "")
    out = _out_dir(args.out if args.out else Path("out") / f"{task.name}_{model.name}{suffix}")
    h = _opt_h(args.h, task.duration)
    _require_plausible(model, task, allow_free=args.allow_free)
    sim = Simulator(model, StepSettings(h=h, linear_solver=args.linear_solver, integrator=args.integrator,
                                        step_matrix=args.step_matrix, constraint_predictor=args.constraint_predictor))
    values = {**controller_defaults(model), **{k: x for k, x in chosen.items() if x is not None}}
    if feedback != "default":
        values["feedback_time"] = feedback
    settings = ControllerSettings(solver=args.solver, target_response=args.target_response, **values)
    controller = _horizon_controller(args, sim, task, settings, steps)
    status = 0
    try:
        record = track(sim, task, out=out, settings=settings, steps=steps, progress=not args.quiet,
                       frames=not args.no_frames, resume=args.resume, override=args.override,
                       meta={"model_spec": model.source.get("spec", args.model)}, controller=controller)
    except SimulationError as e:
        print(f"hydrostat: {e}; every finished step is in {out}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        from .output.run import RunRecord

        try:
            saved = RunRecord.load(out).n_steps
        except HydrostatError:
            saved = 0
        argv = list(getattr(args, "argv", []) or [])
        if "--out" not in argv and not any(a.startswith("--out=") for a in argv):
            argv += ["--out", str(out)]
        if "--resume" not in argv:
            argv.append("--resume")
        import shlex

        print(f"\nhydrostat: interrupted; {saved} step(s) saved in {out}. Continue with:\n"
              f"  hydrostat {shlex.join(argv)}", file=sys.stderr)
        return 130
    if args.sto:
        record.save_sto(out)
    if not args.no_figures:
        status = _figures(model, record, out, animation=not args.no_animation)
    _print_run(record, out)
    if args.profile:
        from .control.timing import format_profile

        print(format_profile(record.timings))
        print(f"step matrix solver: {sim.solver.describe()}")
        response = (record.settings.get("method") or {}).get("target_response")
        if response is not None:
            k, m = len(record.target_labels), len(record.exciter_names)
            columns = f"{k} + 1 columns, then the step's" if response == "adjoint" else f"{m} + 1 columns"
            print(f"target response: {response} (k = {k} target rows, m = {m} activations: {columns})")
    return status


def _opt_int(name, value, meaning, minimum=1):
    from . import validate as v

    if value is None:
        return None
    value = int(value) if str(value).strip().lstrip("+-").isdigit() else value
    return v.integer(name, value, meaning, minimum=minimum, maximum=10_000_000)


def _horizon_settings(args):
    """HorizonSettings from --horizon, --horizon-stride, --horizon-end, or None for the local controller."""
    N = _opt_int("--horizon", args.horizon, "receding horizon length N, steps")
    stride = _opt_int("--horizon-stride", args.horizon_stride, "steps between re-plans")
    if N is None:
        if stride is not None or args.horizon_end is not None:
            raise HydrostatError("--horizon-stride and --horizon-end need --horizon N")
        return None
    from .control.horizon import HorizonSettings

    options = {"n_stages": N}
    if stride is not None:
        if stride > N:
            raise HydrostatError(f"--horizon-stride = {stride} is not allowed: re-plans must come at least every "
                                 f"N = {N} steps (--horizon)")
        options["stride"] = stride
    if args.horizon_end is not None:
        options["end"] = args.horizon_end
    return HorizonSettings(**options)


def _horizon_controller(args, sim, task, settings, steps):
    """The receding-horizon controller that --horizon asks for, or None for the local one."""
    horizon = _horizon_settings(args)
    if horizon is None:
        return None
    from .control.horizon import HorizonController

    n_steps = int(np.ceil(task.duration / sim.settings.h - 1e-9)) if steps is None else steps
    return HorizonController.for_task(sim, task, settings=settings, horizon=horizon, n_steps=n_steps)


def cmd_export(args) -> int:
    """Write a built-in model as a model file (TOML) with its mesh (VTU) beside it."""
    from problems.files import export_model

    if Path(args.out).suffix != ".toml":  # (the mesh goes beside it as .vtu: a .vtu name would be overwritten)
        raise HydrostatError(f"export {args.out}: name a model file ending in .toml (its mesh is written beside "
                             "it with the suffix .vtu)")
    path = export_model(args.model, args.out)
    print(f"wrote {path} and its mesh {path.with_suffix('.vtu').name}")
    return 0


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

    from .output.provenance import provenance, refuse_differences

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
    try:
        step_settings = StepSettings(**step) if step else StepSettings(h=record.h)
    except TypeError as e:
        raise HydrostatError(f"damaged run record: {args.run}: step settings {step} ({e})") from None
    recorded = record.settings.get("provenance")
    if recorded:
        # a replay re-runs the recorded activations: only the model must be the run's, not the task (which
        # may be a task file since moved or edited, or a named task since redefined)
        now = {"model_hash": provenance(model, _NoTask(), record.h)["model_hash"],
               "model_files": model.source.get("files", {})}
        refuse_differences({k: recorded[k] for k in ("model_hash", "model_files") if k in recorded}, now,
                           f"replay {args.run}")
    sim = Simulator(model, step_settings)
    states = replay(sim, record, progress=not args.quiet)
    dev = np.array([np.abs(s.x - x).max() for s, x in zip(states, record.positions)])
    result = {"run": str(args.run), "steps": len(states) - 1, "max_deviation_m": float(dev.max()),
              "deviation_per_step_m": dev.tolist()}
    write_json(Path(args.run) / "replay.json", result)
    print(f"replayed {len(states) - 1} steps open loop: largest deviation from the controlled run "
          f"{dev.max():.3e} m (written to {Path(args.run) / 'replay.json'})")
    return 0


class _NoTask:
    name, nodes, duration, source = "", np.zeros(0, dtype=np.int64), 0.0, ""

    def position(self, t):
        return np.zeros(0)


def cmd_sweep(args) -> int:
    """Run the study ``studies/NAME.py`` (its ``main(argv)``) with the remaining options, e.g. --quick,
    --scheduler ADDRESS; studies are found in ./studies or next to the installed package."""
    import importlib.util

    roots = [Path.cwd() / "studies", Path(__file__).resolve().parents[1] / "studies"]
    for root in roots:
        path = root / f"{args.name}.py"
        if path.is_file():
            break
    else:
        known = sorted({p.stem for r in roots if r.is_dir() for p in r.glob("*.py")})
        raise HydrostatError(f"unknown study {args.name!r}; studies found: {', '.join(known) or 'none'} "
                             "(looked in ./studies and beside the installed package)")
    spec = importlib.util.spec_from_file_location(f"studies_{args.name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    study = getattr(mod, "main", None)
    # its own main(argv) (a study that imports hydrostat.cli.main has that under the name, not its own)
    if not callable(study) or getattr(study, "__module__", None) != spec.name:
        raise HydrostatError(f"study {args.name!r} ({path.name}) has no main(argv) of its own to run; run it as "
                             f"python {path}")
    rc = study(list(args.options))
    # a study's main returns its exit status, or its results (a list or dict) when it ran to the end
    return rc if isinstance(rc, int) and not isinstance(rc, bool) else 0


def cmd_optimise(args) -> int:
    """Whole-movement trajectory optimisation of a task (warm-started from local tracking)."""
    from problems import get_model_with_exciters
    from problems.tasks import TASK_EXCITERS, TASK_NAMES, controller_defaults, get_task

    from .control.controller import ControllerSettings
    from .control.trajectory import TrajectorySettings
    from .fe.step import Simulator, StepSettings
    from .output.optimise import optimise

    # every option checked before the model is built (hydrostat.validate names the option and its range)
    chosen = {"w_m": _opt_real("--wm", args.wm, "weight of the motion-target term (0 would track nothing)",
                               minimum=0.0, strict_minimum=True, maximum=1e12),
              "w_a": _opt_real("--wa", args.wa, "weight of the L2 activation regulariser", minimum=0.0, maximum=1e12)}
    grid = _opt_real("--grid", args.grid, "control grid spacing, s", minimum=0.0, strict_minimum=True, maximum=1e3)
    max_iter = _opt_int("--max-iter", args.max_iter, "iteration limit of the optimiser", minimum=0)
    tol = _opt_real("--tol", args.tol, "stationarity tolerance (relative objective)", minimum=0.0,
                    strict_minimum=True, maximum=1.0)
    decrease_tol = _opt_real("--decrease-tol", args.decrease_tol, "relative model decrease at which the SQP stops",
                             minimum=0.0, maximum=1.0)
    steps = _opt_steps(args.steps)
    _opt_h(args.h)
    if args.out:
        _out_dir(args.out)
    if args.task not in TASK_NAMES:
        raise HydrostatError(f"unknown task {args.task!r}; choose one of: {', '.join(TASK_NAMES)}")
    model = get_model_with_exciters(args.model, TASK_EXCITERS[args.task])
    task = get_task(args.task, model)
    h = _opt_h(args.h, task.duration)
    _require_plausible(model, task)
    sim = Simulator(model, StepSettings(h=h))
    controller = ControllerSettings(**{**controller_defaults(model), **{k: v for k, v in chosen.items()
                                                                        if v is not None}})
    settings = TrajectorySettings(grid=grid, method=args.method, optimiser=args.optimiser, max_iter=max_iter,
                                  tol=tol, hessian=args.hessian, decrease_tol=decrease_tol)
    out = _out_dir(args.out if args.out else Path("out") / f"optimise_{args.task}_{model.name}")
    record, result = optimise(sim, task, settings=settings, controller=controller, out=out, steps=steps,
                              progress=not args.quiet, resume=args.resume,
                              meta={"model_spec": model.source.get("spec", args.model)})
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


def cmd_live(args) -> int:
    """Drag a target point with the mouse and watch the muscles answer (or, with --frames, a scripted drag
    without a window)."""
    import matplotlib

    from problems.tasks import drag_controller, drag_path, drag_setup

    from .fe.step import StepSettings
    from .output.live_view import LiveView

    frames = _opt_int("--frames", args.frames, "frames of a scripted drag without a window", minimum=1)
    w_a = _opt_real("--wa", args.wa, "weight of the L2 activation regulariser", minimum=0.0, maximum=1e12)
    window_ms = _opt_real("--velocity-window", args.velocity_window,
                          "milliseconds of simulated time the target velocity is estimated over (0: none)",
                          minimum=0.0, maximum=10_000.0)
    h_ms = 1e3 * StepSettings().h
    if window_ms and window_ms < 2 * h_ms:  # (one step's moves or fewer: the estimate is zero)
        raise HydrostatError(f"--velocity-window {window_ms:g}: give 0 (no velocity) or at least two steps, "
                             f"{2 * h_ms:g} ms (the moves are stamped with the simulated time, a step apart)")
    window_s = window_ms * 1e-3 if window_ms else None
    save = Path(args.save) if args.save else None
    if save is not None:
        if frames is None:
            raise HydrostatError("--save writes the last frame of a scripted drag: give --frames N with it")
        if save.suffix.lower() not in (".png", ".pdf", ".svg"):
            raise HydrostatError(f"--save {save}: name a .png, .pdf or .svg file")
        if not save.resolve().parent.is_dir():
            raise HydrostatError(f"--save {save}: the folder {save.resolve().parent} does not exist")
    if frames is None and matplotlib.get_backend().lower() in ("agg", "pdf", "ps", "svg", "cairo", "template"):
        raise HydrostatError(f"live needs a window, and matplotlib's backend {matplotlib.get_backend()!r} "
                             "draws none (no display?): run it where a display is, or use --frames N --save FILE.png "
                             "for a scripted drag without one")
    node = _opt_int("--node", args.node, "the dragged node's index", minimum=0)
    model, task, tip, forward = drag_setup(args.model)
    _require_plausible(model, task)
    in_elements = model.mesh.nodes_in_elements()
    if node is not None and (node >= len(in_elements) or not in_elements[node]):
        raise HydrostatError(f"--node {node} is not a node of {model.name}'s elements "
                             f"(nodes 0…{len(in_elements) - 1}, those of some element)")
    node = tip if node is None else node
    controller, reference = drag_controller(model, node, args.step_matrix, w_a=w_a, velocity_window=window_s)
    sim = controller.sim
    if frames is None:
        import matplotlib.pyplot as plt

        view = LiveView(controller, reference, figure=plt.figure(figsize=(8, 6.5)))
        view.start()
        print(f"hydrostat live: drag the red cross (node {node}) on {model.name}; close the window to stop")
        plt.show()
    else:  # the circle of studies/live_drag.py, by a clock that each frame advances by one frame's time
        frame = 0
        view = LiveView(controller, reference, clock=lambda: frame * view.frame_ms * 1e-3)
        path = drag_path(sim.state.x[node], 5e-3, 2.0, forward)
        for frame in range(frames):
            reference.move_point(0, path(sim.state.t))
            view.tick()
        if save is not None:
            from .output.io import save_figure

            save_figure(view.fig, save, dpi=100, close=False)
            print(f"wrote {save}")
    sim.wait_for_factorisation()
    if view.step_ms:
        print(f"{view.steps_taken} steps to t = {sim.state.t:.2f} s; a step took {np.median(view.step_ms):.1f} ms "
              f"(median; h = {sim.settings.h * 1e3:g} ms)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hydrostat", description="Muscle activations for FE muscular hydrostats")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("show", help="summary of a model, its picture (--png) and a ParaView file (--vtu)")
    s.add_argument("model", nargs="?", default="tongue",
                   help="tongue (built-in), beam, artisynth[:PATH] or a model file MODEL.toml")
    s.add_argument("--exciters", choices=("bilateral", "unilateral"), default=None,
                   help="exciter set of the tongues (default bilateral)")
    s.add_argument("--png", default=None, help="write a Fig. 1-like picture here")
    s.add_argument("--vtu", default=None, help="write mesh and fibres for ParaView here (a .vtu file or a directory)")
    s.add_argument("--allow-free", action="store_true", help="accept a model without fixed nodes (a free body)")
    s.set_defaults(func=cmd_show)
    s = sub.add_parser("simulate", help="forward simulation with constant activations")
    s.add_argument("--model", default="beam")
    s.add_argument("--steps", default=50, help="number of steps (≥ 1)")
    s.add_argument("--h", default=0.01, help="time step, s")
    s.add_argument("--allow-free", action="store_true", help="accept a model without fixed nodes (a free body)")
    s.add_argument("--activate", nargs="*", default=None, metavar="EXCITER[=A]",
                   help=f"activations held for the run (default on the beam: {' '.join(BEAM_ACTIVATION)})")
    s.add_argument("--linear-solver", default="auto")
    s.add_argument("--out", default="out/simulate")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_simulate)
    s = sub.add_parser("track", help="predict the activations that make the tip follow a task")
    s.add_argument("task", nargs="?", default=None,
                   help="protrusion, upward-bending, left-lateral-bending or right-lateral-bending")
    s.add_argument("--task", dest="task_file", default=None, metavar="TASK.toml",
                   help="a task file of markers and their trajectories (instead of a named task)")
    s.add_argument("--model", default=None,
                   help="tongue (built-in, the default), artisynth[:PATH], beam or MODEL.toml; "
                        "with --task: the task file's model unless given")
    s.add_argument("--solver", default="qpoases", help="qpoases, daqp, osqp, proxqp, highs or ipopt")
    s.add_argument("--wm", default=None,
                   help=f"weight of the motion target (default {ControllerDefaults.w_m})")
    s.add_argument("--wa", default=None,
                   help=f"weight of the L2 regulariser (default {ControllerDefaults.w_a}; the model's own where it has one)")
    s.add_argument("--feedback", default=None,
                   help=f"position feedback time constant τ, s (> 0), or 'off' (default {ControllerDefaults.feedback_time})")
    s.add_argument("--h", default=0.01, help="time step, s (> 0, at most the task's duration)")
    s.add_argument("--steps", default=None, help="number of steps, ≥ 1 (default: the task's duration)")
    s.add_argument("--linear-solver", default="auto")
    s.add_argument("--integrator", choices=("linearised", "implicit"), default="linearised",
                   help="the plant's step: the paper's linearised step, or the implicit residual solved to "
                        "tolerance (the map `hydrostat optimise` optimises, so the two score alike)")
    s.add_argument("--target-response", choices=("auto", "direct", "adjoint"), default="auto",
                   help="the target rows' response H_m from the m activation columns (direct) or from k adjoint "
                        "solves, one per target row (adjoint: faster for one or a few target points); auto "
                        "chooses by k and m")
    s.add_argument("--step-matrix", choices=("current", "lagged"), default="current",
                   help="the step matrix of the step's own state, or of the previous step's, factorised on a "
                        "second thread while that step finishes (faster; its difference is measured in "
                        "results/lagged_step/)")
    s.add_argument("--constraint-predictor", choices=("extrapolated", "none"), default="extrapolated",
                   help="start the volume iterations from the shift extrapolated from the last two steps (one "
                        "iteration fewer per step), or from the linearised step; both end at the same tolerance")
    s.add_argument("--out", default=None, help="run directory (default out/TASK_MODEL)")
    s.add_argument("--horizon", default=None, metavar="N",
                   help="receding horizon of N steps (stage-wise position targets; default: the local controller)")
    s.add_argument("--horizon-stride", default=None, metavar="S",
                   help="re-plan every S steps, applying the stored plan in between (default 1; needs --horizon)")
    s.add_argument("--horizon-end", choices=("hold", "shrink"), default=None,
                   help="near the movement's end, plan towards the final target (hold, default) or shrink N")
    s.add_argument("--resume", action="store_true", help="continue the run in --out from its last step "
                   "(refused when a setting, the model or the task differs from the run's)")
    s.add_argument("--override", action="store_true", help="with --resume: continue although settings differ "
                   "(recorded in the run; never for h, model or task)")
    s.add_argument("--allow-free", action="store_true", help="accept a model without fixed nodes (a free body)")
    s.add_argument("--no-frames", action="store_true", help="do not write the ParaView time series")
    s.add_argument("--sto", action="store_true", help="also write activations.sto (OpenSim storage format)")
    s.add_argument("--no-figures", action="store_true", help="do not draw the run's figures")
    s.add_argument("--no-animation", action="store_true", help="draw the figures but not the animation")
    s.add_argument("--profile", action="store_true",
                   help="print the per-step phase medians (assembly, factorisation, H, QP, finish), as the benchmark")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_track)
    s = sub.add_parser("export", help="write a built-in model as a model file (TOML + VTU mesh)")
    s.add_argument("model", help="beam, tongue or artisynth[:PATH]")
    s.add_argument("out", help="model file to write, e.g. tongue.toml (the mesh goes beside it as .vtu)")
    s.set_defaults(func=cmd_export)
    s = sub.add_parser("replay", help="re-run a recorded run's activations open loop")
    s.add_argument("run", help="run directory written by hydrostat track")
    s.add_argument("--model", default=None, help="model (default: the one the run names)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_replay)
    s = sub.add_parser("sweep", help="run a study's sweep by name (studies/NAME.py), e.g. redundancy --quick")
    s.add_argument("name", help="study name, e.g. redundancy")
    s.add_argument("options", nargs=argparse.REMAINDER, help="the study's options (--quick, --scheduler ADDRESS, …)")
    s.set_defaults(func=cmd_sweep)
    s = sub.add_parser("optimise", help="optimise the whole movement's activations (trajectory optimisation)")
    s.add_argument("task", help="protrusion, upward-bending, left-lateral-bending or right-lateral-bending")
    s.add_argument("--model", default="tongue", help="tongue (built-in), artisynth[:PATH] or beam")
    s.add_argument("--grid", default=None, help="control grid spacing, s: piecewise-linear knots (a multiple of "
                   "h that divides the movement, e.g. 0.05; default: every step)")
    s.add_argument("--method", choices=("reduced", "full"), default="reduced",
                   help="reduced (adjoint gradients; tongues) or full (direct transcription; small meshes)")
    s.add_argument("--optimiser", choices=("sqp", "lbfgsb", "ipopt"), default="sqp",
                   help="optimiser of the reduced method (default sqp: Gauss–Newton Hessian along the movement, "
                        "BFGS near the optimum, line search)")
    s.add_argument("--hessian", choices=("gauss-newton", "limited-memory", "exact"), default=None,
                   help="Hessian model (default: gauss-newton for sqp on ≤ 600 knot values, limited-memory "
                        "otherwise, exact for --method full)")
    s.add_argument("--max-iter", default=200, help="iteration limit (≥ 0)")
    s.add_argument("--tol", default=1e-6, help="stationarity tolerance (relative objective, > 0)")
    s.add_argument("--decrease-tol", default=0.0, help="SQP: also stop when its QP model predicts a decrease "
                   "≤ this × J, the scale-invariant test (e.g. 1e-4; 0: off)")
    s.add_argument("--wm", default=None, help="weight of the motion target (as for track)")
    s.add_argument("--wa", default=None, help="weight of the L2 regulariser (as for track)")
    s.add_argument("--h", default=0.01, help="time step, s")
    s.add_argument("--steps", default=None, help="number of steps (default: the task's duration)")
    s.add_argument("--out", default=None, help="run directory (default out/optimise_TASK_MODEL)")
    s.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    s.add_argument("--no-figures", action="store_true", help="do not draw the run's figures")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_optimise)
    s = sub.add_parser("live", help="drag a target point with the mouse and watch the muscles answer")
    s.add_argument("--model", default="tongue", help="tongue (built-in), artisynth[:PATH] or beam")
    s.add_argument("--node", default=None, help="the dragged node (default: the tip node nearest the centroid "
                   "of the model's tip targets)")
    s.add_argument("--wa", default=None, help="weight of the L2 regulariser (default: the one-point default)")
    s.add_argument("--step-matrix", choices=("current", "lagged"), default="lagged",
                   help="lagged (default here: the faster step) or current (as for track)")
    s.add_argument("--velocity-window", default="100", metavar="MS",
                   help="estimate the dragged target's velocity from its moves over the last MS milliseconds of "
                   "simulated time and lead the tip by it (default 100; 0: position feedback only, the tip trails "
                   "by ~τ). The estimate is the velocity of MS/2 ago: for a hand that turns within a few windows "
                   "(a circle in under ~3 MS) shorten it or turn it off")
    s.add_argument("--frames", default=None, help="no window: run N frames of 40 ms (4 steps of 10 ms) of a scripted "
                   "drag (a 5 mm circle, forward and up first, once in 2 s: 50 frames)")
    s.add_argument("--save", default=None, metavar="FILE.png", help="with --frames: write the last frame")
    s.set_defaults(func=cmd_live)
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        return args.func(args)
    except HydrostatError as e:
        print(f"hydrostat: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nhydrostat: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
