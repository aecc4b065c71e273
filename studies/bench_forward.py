"""Benchmark of the forward step (engine issue): medians over ≥ 20 steps.

Runs the Fig. 7 beam at tongue-like size (≈ 770 hexes, ≈ 2500 DOF) and one
refinement level up (≈ 6100 hexes), with the upper longitudinal fibres half
active, and — when its data are available — the ArtiSynth tongue (740 hexes)
and the same tongue refined once (5920 hexes, ``refine=1``) with GGP and
TRANS at 0.1 (a step to 0.2 at once makes the refined tongue diverge). Reports assembly (kernels + scatter), factorisation,
back-solves (including refinement and the volume chord iterations) and total
per 10 ms step, with peak memory, ``factorisation_ms`` (one numeric
factorisation of the last step's matrix, repeated after the run) and
``total_over_factorisation``, and the growth exponent p of total ∝ hexes^p
between each pair of sizes. Each mesh runs ``--repeats`` times (default 3), going round the meshes
repeat by repeat so that both sizes of a pair meet the same load: a row holds the medians over its runs
(``total_ms_runs`` each run's), and a growth entry also ``total_exponent_runs``, one exponent per
repeat from that repeat's two runs (how far the machine's noise moves it). Writes
results/bench_forward.json and prints the paper's figure beside.
Usage: python studies/bench_forward.py [--steps 20] [--repeats 3] [--linear-solver auto] [--artisynth PATH]
"""
from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

import numpy as np

from hydrostat.output.io import write_json
from hydrostat.output.provenance import machine
from hydrostat.validate import option_integer
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.control.timing import factorisation_ms, growth_exponents
from problems.beam import beam

PAPER = {"forward_ms": 104.0, "dof": 2493, "cpu": "2.2 GHz Core i7 (2012)"}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def beam_case(divisions):
    model = beam(length=0.07, width=0.05, height=0.05, divisions=divisions,
                 longitudinal_force=2.0, transverse_force=2.0)
    return model, {"UL_L": 0.5, "UL_R": 0.5}


def tongue_case(artisynth, refine):
    from problems.artisynth import load_artisynth

    return load_artisynth(artisynth, refine=refine), {"GGP": 0.1, "TRANS": 0.1}


def run(label, model, active, steps, solver):
    t0 = time.perf_counter()
    sim = Simulator(model, StepSettings(linear_solver=solver))
    setup = time.perf_counter() - t0
    a = np.zeros(sim.m)
    a[[model.exciter_names.index(n) for n in active]] = list(active.values())
    rows = []
    for _ in range(steps + 1):
        t = time.perf_counter()
        sim.step(a)
        total = time.perf_counter() - t
        tm = sim.last_step.timings
        rows.append((tm.assembly, tm.factor, tm.solve, total))
    r = np.array(rows[1:]) * 1e3  # the first step pays the one-off symbolic analysis
    factor = factorisation_ms(sim.last_step)
    total = float(np.median(r[:, 3]))
    return {
        "model": label, "model_name": model.name, "hexes": model.mesh.n_elements, "dof": sim.disc.n,
        "constraints": sim.disc.n_constraints, "segments": sim.disc.n_segments, "activations": active,
        "setup_s": setup,
        "assembly_ms": float(np.median(r[:, 0])), "factor_ms": float(np.median(r[:, 1])),
        "solve_ms": float(np.median(r[:, 2])), "total_ms": total,
        "total_ms_iqr": [float(np.percentile(r[:, 3], 25)), float(np.percentile(r[:, 3], 75))],
        "factorisation_ms": factor, "total_over_factorisation": total / factor,
        "first_step_ms": float(rows[0][3] * 1e3), "peak_rss_mb": peak_rss_mb(), "steps": steps,
        "_step_totals": r[:, 3],
    }


#: per-run figures a row takes the median of (total_over_factorisation is formed again from the medians)
TIMED = ("assembly_ms", "factor_ms", "solve_ms", "total_ms", "factorisation_ms")


def median_row(runs: list[dict]) -> dict:
    """One row from repeated runs of a mesh: the medians of the timed fields, each run's total in
    ``total_ms_runs``, the interquartile range of all their steps; setup and first step from the first run
    (the later ones find the kernels and the symbolic analysis made)."""
    row = {k: v for k, v in runs[0].items() if not k.startswith("_")}
    for k in TIMED:
        row[k] = float(np.median([r[k] for r in runs]))
    steps = np.concatenate([r["_step_totals"] for r in runs])
    row.update(total_over_factorisation=row["total_ms"] / row["factorisation_ms"],
               total_ms_runs=[r["total_ms"] for r in runs],
               total_ms_iqr=[float(np.percentile(steps, 25)), float(np.percentile(steps, 75))],
               peak_rss_mb=max(r["peak_rss_mb"] for r in runs))
    return row


def growth(small: dict, large: dict) -> dict:
    """Exponents p of cost ∝ hexes^p between two rows: from the medians per phase, and for the total also
    per repeat (``total_ms_runs`` paired in order: one repeat's runs met the same load)."""
    return {"models": [small["model"], large["model"]], "hexes": [small["hexes"], large["hexes"]],
            **growth_exponents(small, large, ("total", "assembly", "factor", "solve"))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=option_integer(minimum=1), default=20)
    p.add_argument("--repeats", type=option_integer(minimum=1), default=3,
                   help="runs of each mesh, going round the meshes")
    p.add_argument("--linear-solver", default="auto")
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "bench_forward.json"))
    args = p.parse_args(argv)
    load_start = os.getloadavg()
    cases = [("beam", lambda: beam_case((12, 8, 8))), ("beam-refined", lambda: beam_case((24, 16, 16)))]
    if args.artisynth:
        cases += [("artisynth", lambda: tongue_case(args.artisynth, 0)),
                  ("artisynth-refined", lambda: tongue_case(args.artisynth, 1))]
    else:
        print("skipping the ArtiSynth tongue: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
    built = {label: build() for label, build in cases}
    runs = {label: [] for label in built}
    for _ in range(args.repeats):
        for label, (model, active) in built.items():
            runs[label].append(run(label, model, active, args.steps, args.linear_solver))
    meshes = []
    for label in built:
        meshes.append(median_row(runs[label]))
        m = meshes[-1]
        print(f"{m['model']:18s} {m['hexes']:5d} hexes {m['dof']:6d} DOF: assembly {m['assembly_ms']:7.1f}  "
              f"factor {m['factor_ms']:7.1f}  solve {m['solve_ms']:6.1f}  total {m['total_ms']:7.1f} ms/step  "
              f"total/factorisation {m['total_over_factorisation']:.2f}  peak {m['peak_rss_mb']:.0f} MB", flush=True)
    by = {m["model"]: m for m in meshes}
    growths = [growth(by[a], by[a + "-refined"]) for a in ("beam", "artisynth") if a in by and a + "-refined" in by]
    for g in growths:
        e = g["total_exponent_runs"]
        print(f"growth {g['models'][0]}: {g['hexes'][0]} → {g['hexes'][1]} hexes, total ∝ n^{g['total_exponent']:.2f} "
              f"(per repeat: median n^{np.median(e):.2f}, {min(e):.2f}–{max(e):.2f})")
    print(f"paper (ArtiSynth, {PAPER['cpu']}): {PAPER['forward_ms']:.0f} ms/step at {PAPER['dof']} DOF")
    write_json(Path(args.out), {
        "meshes": meshes, "growth": growths, "paper": PAPER, "linear_solver": args.linear_solver,
        "machine": machine(load_start),
    })


if __name__ == "__main__":
    main()
