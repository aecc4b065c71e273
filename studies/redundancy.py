"""Muscle redundancy: cost criteria, lesions and the hemiparesis forward experiment, run as a dask sweep.

Cases (each a tracking run, cached per configuration and code version under results/redundancy/cases/):
- criteria: L2 (the paper), L1, Σa³ (Crowninshield & Brand, Ipopt), effort weighted by max force;
- lesions: each bilateral exciter removed with Paralysis; one whole side removed (unilateral exciters);
- hemiparesis: the bilateral protrusion activations replayed with the left or the right side off.

Writes results/redundancy/{criteria,lesions,hemiparesis}.json, tables.md.
Usage: python studies/redundancy.py [--quick] [--model tongue|artisynth] [--scheduler ADDRESS] [--workers N]
       (also: hydrostat sweep redundancy --quick)
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the workers import problems.cases from the project
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from scipy.stats import spearmanr  # noqa: E402

from hydrostat.output.io import write_atomic, write_json  # noqa: E402
from hydrostat.sweep import failures, run_sweep  # noqa: E402

BILATERAL = ("GGP", "GGM", "GGA", "STY", "GH", "MH", "HG", "VERT", "TRANS", "IL", "SL")
W_A = 0.3


def criteria_terms(name: str, mean_force: float):
    motion = ["MotionTarget", {"weight": 1.0}]
    return {"L2": [motion, ["L2", {"weight": W_A}]],
            "L1": [motion, ["L1", {"weights": W_A}]],
            "cubic": [motion, ["Cubic", {"weight": W_A}]],
            "effort": [motion, ["Effort", {"weight": W_A / mean_force ** 2}]]}[name]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="built-in tongue, protrusion, 15 steps")
    p.add_argument("--model", default=None, help="tongue or artisynth (default: artisynth, tongue with --quick)")
    p.add_argument("--scheduler", default=None, help="address of an existing dask scheduler (default: local cluster)")
    p.add_argument("--workers", type=int, default=None, help="local workers (default: one per core)")
    p.add_argument("--serial", action="store_true", help="run in this process, no dask")
    p.add_argument("--out", default=str(ROOT / "results" / "redundancy"))
    args = p.parse_args(argv)
    model = args.model or ("tongue" if args.quick else "artisynth")
    tasks = ("protrusion",) if args.quick else ("protrusion", "upward-bending", "left-lateral-bending")
    steps = 15 if args.quick else None
    base = {"model": model, "steps": steps}
    from problems import get_model

    mean_force = 22.0  # N, mean bilateral group force of SPEC §1 (11 groups, 310.5 N / 11 ≈ 28); effort scale only
    cases = []
    for t in tasks:
        for c in ("L2", "L1", "cubic", "effort"):
            cases.append({**base, "task": t, "study": "criteria", "criterion": c,
                          "solver": "ipopt" if c == "cubic" else "qpoases", "terms": criteria_terms(c, mean_force)})
        if t != "left-lateral-bending":
            for m in BILATERAL:
                cases.append({**base, "task": t, "study": "lesions", "removed": m,
                              "terms": criteria_terms("L2", mean_force) + [["Paralysis", {"names": [m]}]]})
    hemi = [{**base, "task": "protrusion", "side": s} for s in ("L", "R")]
    sched = "serial" if args.serial else args.scheduler
    out = Path(args.out)
    recs = run_sweep("problems.cases:tracking_case", cases, out, scheduler=sched, workers=args.workers,
                     label="redundancy")
    hrecs = run_sweep("problems.cases:hemiparesis_case", hemi, out, scheduler=sched, workers=args.workers,
                      label="hemiparesis")
    for r in failures(recs + hrecs):
        print(f"case failed ({r['status']}): {r['config']} — {r['error']}", file=sys.stderr)
    report(recs, hrecs, out, model, tasks, args)
    return 0


def _row(r):
    res = r["result"]
    return {"task": r["config"]["task"], "rms_tip_error_m": res["rms_tip_error_m"],
            "relative_error": res["relative_error"], "peak_activation": res["peak_activation"]}


def report(recs, hrecs, out: Path, model: str, tasks, args):
    ok = [r for r in recs if r["status"] == "ok"]
    crit = [{**_row(r), "criterion": r["config"]["criterion"]} for r in ok if r["config"]["study"] == "criteria"]
    les = [{**_row(r), "removed": r["config"]["removed"]} for r in ok if r["config"]["study"] == "lesions"]
    rank = {}
    for t in tasks:
        rows = {c["criterion"]: c for c in crit if c["task"] == t}
        names = list(next(iter(rows.values()))["peak_activation"]) if rows else []
        for a in rows:
            for b in rows:
                if a < b:
                    x = [rows[a]["peak_activation"][n] for n in names]
                    y = [rows[b]["peak_activation"][n] for n in names]
                    rank[f"{t}: {a} vs {b}"] = float(spearmanr(x, y).statistic)
    intact = {c["task"]: c["rms_tip_error_m"] for c in crit if c["criterion"] == "L2"}
    for x in les:
        x["error_increase"] = x["rms_tip_error_m"] / intact[x["task"]] - 1 if x["task"] in intact else None
    meta = {"model": model, "quick": bool(args.quick), "steps": 15 if args.quick else "whole task"}
    write_json(out / "criteria.json", {**meta, "cases": crit, "spearman_peak_activation": rank})
    write_json(out / "lesions.json", {**meta, "cases": les})
    h = {r["config"]["side"]: r["result"] for r in hrecs if r["status"] == "ok"}
    if h:
        write_json(out / "hemiparesis.json", {
            "left_paralysed_tip_dy_m": h.get("L", {}).get("tip_dy_m"),
            "right_paralysed_tip_dy_m": h.get("R", {}).get("tip_dy_m"),
            "model": model, "task": "protrusion", **meta,
            "axes": "+y is the model's +y axis, the model's right side (the _L groups lie at −y; SPEC §5)",
            "deviation": "final tip mean y of the replay with one side's exciters off minus that of the intact replay"})
    lines = [f"# Redundancy ({model}, {'quick: protrusion, 15 steps' if args.quick else 'full'})", "",
             "## Cost criteria: peak activation (%) and RMS tip error", ""]
    names = BILATERAL
    lines += ["| task | criterion | RMS error (% of peak) | " + " | ".join(names) + " |",
              "|---|---|---:|" + "---:|" * len(names)]
    for c in crit:
        lines.append(f"| {c['task']} | {c['criterion']} | {100 * c['relative_error']:.1f} | "
                     + " | ".join(f"{100 * c['peak_activation'].get(n, 0):.0f}" for n in names) + " |")
    lines += ["", "Spearman rank correlation of peak activations between criteria:", ""]
    lines += [f"- {k}: {v:.2f}" for k, v in rank.items()]
    lines += ["", "## Lesions (one bilateral exciter removed)", "",
              "| task | removed | RMS error (% of peak) | error increase (%) | largest compensators (peak %) |",
              "|---|---|---:|---:|---|"]
    for x in les:
        top = sorted(x["peak_activation"].items(), key=lambda kv: -kv[1])[:3]
        inc = "–" if x["error_increase"] is None else f"{100 * x['error_increase']:.0f}"
        lines.append(f"| {x['task']} | {x['removed']} | {100 * x['relative_error']:.1f} | {inc} | "
                     + ", ".join(f"{n} {100 * v:.0f}" for n, v in top) + " |")
    if h:
        lines += ["", "## Hemiparesis (forward replay of bilateral protrusion)", "",
                  f"- left paralysed: tip Δy = {1e3 * h['L']['tip_dy_m']:+.2f} mm" if "L" in h else "",
                  f"- right paralysed: tip Δy = {1e3 * h['R']['tip_dy_m']:+.2f} mm" if "R" in h else "",
                  "(+y: the model's +y axis, the right side)"]
    write_atomic(out / "tables.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    raise SystemExit(main())
