"""Benchmark of the receding horizon against the local controller, and of the QP formulation.

Part 1, cost per step: on each model (ArtiSynth tongue when its data are
available, the built-in tongue), protrusion with 11 bilateral activations,
the local controller and horizons N ∈ {1, 2, 5, 10, 20} run the same steps
of the movement *in one process, interleaved step by step* (the machine is
shared: interleaving exposes every variant to the same load). Reported:
medians over the steps (first excluded) of the total and of each phase, and
``over_local`` = horizon total / local total (issue target: ≤ 5 at N = 10).

Part 2, formulation: at one state of the movement the same horizon QP is
solved (a) condensed, dense in N·m activations (what HorizonController
does), with each QP solver; (b) sparse, with the stage outputs as extra
variables and the prediction as equality constraints Y = T A + t (the
"non-condensed" form; its Hessian is block-sparse), with the sparse solvers
OSQP and HiGHS and with qpOASES. A state-space formulation in the FE state
itself (what HPIPM/FATROP exploit) would carry 2n ≈ 5000 states per stage
on the tongues: their Riccati recursion costs O(N n_x³) ≈ 10 × 1.25·10¹¹
flops per solve, so it is not measured. Reported: median solve ms and the
largest activation difference from the condensed qpOASES solution.

Writes results/bench_horizon.json. Usage:
python studies/bench_horizon.py [--models artisynth tongue] [--steps 30] [--N 1 2 5 10 20]
"""
from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.sparse as sp

from hydrostat.control.controller import ControllerSettings, TrackingController
from hydrostat.control.horizon import HorizonController, HorizonSettings
from hydrostat.control.prediction import horizon_response
from hydrostat.control.qp import QP_SOLVERS, _OPTIONS, _silenced_stdout
from hydrostat.fe.step import Simulator
from hydrostat.output.io import write_json
from hydrostat.output.provenance import machine
from hydrostat.validate import distinct_option, option_integer
from problems import model_option


def _setup(name, artisynth):
    from problems import get_model_with_exciters, model_spec
    from problems.tasks import controller_defaults, get_task

    model = get_model_with_exciters(model_spec(name, artisynth), "bilateral")
    task = get_task("protrusion", model, data_dir=artisynth if name == "artisynth" else None)
    return model, task, ControllerSettings(**controller_defaults(model))


def per_step(name, artisynth, steps, Ns) -> list[dict]:
    model, task, settings = _setup(name, artisynth)
    ctls = {"local": TrackingController.for_task(Simulator(model), task, settings=settings)}
    disc = ctls["local"].sim.disc
    for N in Ns:
        ctls[f"N{N}"] = HorizonController.for_task(Simulator(model, discretisation=disc), task, settings=settings,
                                                   horizon=HorizonSettings(n_stages=N), n_steps=100)
    timings = {key: [] for key in ctls}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k in range(steps):
            for key, ctl in ctls.items():
                timings[key].append(ctl.step(k).timings)
            print(f"\r{name}: step {k + 1}/{steps}", end="", flush=True)
    print()
    med = {key: {p: float(np.median([t[p] for t in ts[1:]])) for p in ts[0]} for key, ts in timings.items()}
    rows = []
    for key, t in med.items():
        rows.append({"model": name, "model_name": model.name, "case": key,
                     "N": None if key == "local" else int(key[1:]), "dof": disc.n, "activations": disc.m,
                     "steps": steps, "total_ms": t["total"], "phase_ms": t,
                     "over_local": t["total"] / med["local"]["total"]})
    return rows


def formulations(name, artisynth, N, repeats=5) -> dict:
    """Condensed versus sparse (outputs as variables) at one state after 30 steps of protrusion."""
    model, task, settings = _setup(name, artisynth)
    ctl = HorizonController.for_task(Simulator(model), task, settings=settings, horizon=HorizonSettings(n_stages=N))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k in range(30):
            ctl.step(k)
    sim = ctl.sim
    cqp, _ = ctl.problem_for(N)
    ls = sim.linearise(stiffness_activation=sim.state.a)
    R = horizon_response(ls, ctl.J, ctl.targets.measure(sim.state.x), N)
    T, t = cqp.stage_maps(R, sim.state.a)
    V, P = ctl.stage_targets(sim.state.t, sim.state.x, N)
    pi = cqp.stages.stage_data(V, P, sim.state.t)
    Q, c, const, C, lba, uba = cqp.assemble(T, t, pi)
    s = 1.0 / np.abs(np.diag(Q)).max()
    nx = cqp.nx
    out = {"N": N, "variables_condensed": nx, "cases": []}

    def timed(fn, args):
        ts, sol = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            sol = fn(**args)
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) * 1e3, np.asarray(sol["x"]).ravel()[:nx]

    ref = None
    for solver in QP_SOLVERS:
        with _silenced_stdout():
            f = ca.conic("c", solver, {"h": ca.Sparsity.dense(nx, nx), "a": ca.Sparsity.dense(0, nx)},
                         dict(_OPTIONS[solver], error_on_fail=False))
            ms, x = timed(f, dict(h=s * Q, g=s * c, lbx=cqp.lower, ubx=cqp.upper))
        ref = x if ref is None else ref
        out["cases"].append({"formulation": "condensed", "solver": solver, "ms": ms,
                             "max_da": float(np.abs(x - ref).max())})
    # sparse: x = (A, Y) with Y the stacked stage quantities except the activations: z_j = S_j x
    L = cqp.stages.layout
    m, k = L.m, L.k
    Tout = np.concatenate([T[j, 2 * m:] for j in range(N)])   # (2kN, nx)
    tout = np.concatenate([t[j, 2 * m:] for j in range(N)])
    ny = Tout.shape[0]
    Hz = sp.block_diag([sp.csr_matrix(np.asarray(cqp.stages.stage(j).objective(t[j], pi[j])[2])) for j in range(N)])
    gz = np.concatenate([np.asarray(cqp.stages.stage(j).objective(t[j], pi[j])[1]).ravel()
                         - np.asarray(cqp.stages.stage(j).objective(t[j], pi[j])[2]) @ t[j] for j in range(N)])
    # S maps x = (A, Y) to stacked z (the activation rows select A, the output rows select Y)
    S = sp.lil_matrix((N * L.nz, nx + ny))
    for j in range(N):
        base = j * L.nz
        for i in range(m):
            S[base + i, j * m + i] = 1.0
            if j:
                S[base + m + i, (j - 1) * m + i] = 1.0
        for r in range(2 * k):
            S[base + 2 * m + r, nx + j * 2 * k + r] = 1.0
    S = S.tocsr()
    z_const = np.zeros(N * L.nz)
    z_const[m:2 * m] = sim.state.a  # a_prev of the first stage
    H = (S.T @ Hz @ S).tocsc()
    g = S.T @ (gz + Hz @ z_const)
    A_eq = sp.hstack([-sp.csr_matrix(Tout), sp.identity(ny)]).tocsc()
    lbx = np.concatenate([cqp.lower, np.full(ny, -np.inf)])
    ubx = np.concatenate([cqp.upper, np.full(ny, np.inf)])

    def dm(M):
        M = sp.csc_matrix(M)
        M.sort_indices()
        return ca.DM(ca.Sparsity(M.shape[0], M.shape[1], M.indptr.tolist(), M.indices.tolist()), M.data)

    for solver in ("osqp", "highs", "qpoases"):
        Hd, Ad = dm(s * H), dm(A_eq)
        with _silenced_stdout():
            f = ca.conic("s", solver, {"h": Hd.sparsity(), "a": Ad.sparsity()}, dict(_OPTIONS[solver], error_on_fail=False))
            ms, x = timed(f, dict(h=Hd, g=s * g, a=Ad, lba=tout, uba=tout, lbx=lbx, ubx=ubx))
        out["cases"].append({"formulation": "sparse", "solver": solver, "ms": ms, "variables": nx + ny,
                             "max_da": float(np.abs(x - ref).max())})
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--models", nargs="+", default=["artisynth", "tongue"], type=model_option(),
                   action=distinct_option())
    p.add_argument("--steps", type=option_integer(minimum=1), default=30)
    p.add_argument("--N", nargs="+", type=option_integer(minimum=1), default=[1, 2, 5, 10, 20],
                   action=distinct_option(), help="horizons to time (steps, each ≥ 1)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "bench_horizon.json"))
    args = p.parse_args(argv)
    rows, forms = [], []
    for name in args.models:
        if name == "artisynth" and not args.artisynth:
            print("skipping the ArtiSynth tongue: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
            continue
        for r in per_step(name, args.artisynth, args.steps, args.N):
            rows.append(r)
            print(f"{r['model_name']:28s} {r['case']:6s} total {r['total_ms']:7.1f} ms/step "
                  f"(×{r['over_local']:.2f} local)  H {r['phase_ms']['h']:6.1f}  QP {r['phase_ms']['qp']:5.2f}")
        for N in (10, 20):
            _write(args.out, rows, forms)  # what has finished so far survives an interrupted run
            f = formulations(name, args.artisynth, N)
            f["model"] = name
            forms.append(f)
            for c in f["cases"]:
                print(f"{name} N={N} {c['formulation']:9s} {c['solver']:8s} {c['ms']:8.2f} ms  "
                      f"|Δa| {c['max_da']:.1e}")
    _write(args.out, rows, forms)


def _write(path, rows, forms):
    write_json(Path(path), {
        "per_step": rows, "formulations": forms,
        "machine": machine(note="shared machine: compare rows of one run"),
    })


if __name__ == "__main__":
    main()
