"""Benchmark of the forward step (engine issue): medians over ≥ 20 steps.

Runs the Fig. 7 beam at tongue-like size (≈ 770 hexes, ≈ 2500 DOF) and one
refinement level up (≈ 6100 hexes), with the upper longitudinal fibres fully
active, and reports assembly (kernels + scatter), factorisation, back-solves
(including the volume chord iterations) and total per 10 ms step, with peak
memory. Writes results/bench_forward.json and prints the paper's figure beside.
Usage: python studies/bench_forward.py [--steps 20] [--linear-solver auto]
"""
from __future__ import annotations

import argparse
import platform
import resource
import time
from pathlib import Path

import numpy as np

from hydrostat.output.io import write_json
from hydrostat.fe.step import Simulator, StepSettings
from problems.beam import beam

PAPER = {"forward_ms": 104.0, "dof": 2493, "cpu": "2.2 GHz Core i7 (2012)"}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(divisions, steps, solver):
    model = beam(length=0.07, width=0.05, height=0.05, divisions=divisions,
                 longitudinal_force=2.0, transverse_force=2.0)
    t0 = time.perf_counter()
    sim = Simulator(model, StepSettings(linear_solver=solver))
    setup = time.perf_counter() - t0
    a = np.zeros(sim.m)
    a[[model.exciter_names.index(n) for n in ("UL_L", "UL_R")]] = 0.5
    rows = []
    for _ in range(steps + 1):
        t = time.perf_counter()
        sim.step(a)
        total = time.perf_counter() - t
        tm = sim.last_step.timings
        rows.append((tm.assembly, tm.factor, tm.solve, total))
    r = np.array(rows[1:]) * 1e3  # the first step pays the one-off symbolic analysis
    return {
        "hexes": model.mesh.n_elements, "dof": sim.disc.n, "constraints": sim.disc.n_constraints,
        "segments": sim.disc.n_segments, "setup_s": setup,
        "assembly_ms": float(np.median(r[:, 0])), "factor_ms": float(np.median(r[:, 1])),
        "solve_ms": float(np.median(r[:, 2])), "total_ms": float(np.median(r[:, 3])),
        "total_ms_iqr": [float(np.percentile(r[:, 3], 25)), float(np.percentile(r[:, 3], 75))],
        "first_step_ms": float(rows[0][3] * 1e3), "peak_rss_mb": peak_rss_mb(), "steps": steps,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--linear-solver", default="auto")
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "bench_forward.json"))
    args = p.parse_args()
    meshes = []
    for div in [(12, 8, 8), (24, 16, 16)]:
        meshes.append(run(div, args.steps, args.linear_solver))
        m = meshes[-1]
        print(f"{m['hexes']:5d} hexes {m['dof']:6d} DOF: assembly {m['assembly_ms']:7.1f}  factor {m['factor_ms']:7.1f}"
              f"  solve {m['solve_ms']:6.1f}  total {m['total_ms']:7.1f} ms/step  peak {m['peak_rss_mb']:.0f} MB",
              flush=True)
    print(f"paper (ArtiSynth, {PAPER['cpu']}): {PAPER['forward_ms']:.0f} ms/step at {PAPER['dof']} DOF")
    write_json(Path(args.out), {
        "meshes": meshes, "paper": PAPER, "linear_solver": args.linear_solver,
        "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
    })


if __name__ == "__main__":
    main()
