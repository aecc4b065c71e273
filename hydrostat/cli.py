"""The ``hydrostat`` command."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .errors import HydrostatError, SimulationError
from .io import write_json, write_npz


def _summary(model) -> str:
    from .assembly import Discretisation

    d = Discretisation(model)
    lines = [f"model {model.name}: {model.mesh.n_nodes} nodes, {model.mesh.n_elements} hexes, "
             f"{d.n} DOF, {d.n_constraints} constraints, {len(model.fixed_nodes)} fixed nodes"]
    for gi, g in enumerate(model.muscles.groups):
        lines.append(f"  {g.name:8s} {len(g.fascicles):4d} fascicles {g.n_segments:5d} segments "
                     f"F_max {g.max_force:7.2f} N")
    lines.append(f"  exciters ({d.m}): {', '.join(model.exciter_names)}")
    return "\n".join(lines)


def cmd_show(args) -> int:
    from problems import get_model

    print(_summary(get_model(args.model)))
    return 0


def cmd_simulate(args) -> int:
    """Forward simulation with constant activations; writes every finished step."""
    from tqdm import tqdm

    from problems import get_model
    from .step import Simulator, StepSettings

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hydrostat", description="Muscle activations for FE muscular hydrostats")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("show", help="summary of a model")
    s.add_argument("model", nargs="?", default="beam", help="beam (built-in) or artisynth[:PATH]")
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
