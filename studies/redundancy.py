"""Muscle redundancy and stiffness: criteria, feasible ranges, effectiveness, lesions, hemiparesis, stiffness targets.

Cases (each a run, cached per configuration and code version under results/redundancy/<model>/cases/), as dask sweeps:
- criteria: L2 (the paper), L1, Σa³ (Crowninshield & Brand, Ipopt), effort weighted by max force, min–max;
- ranges: the L2 run with each muscle's feasible activation range (tracking residual within 1 % and 5 % of
  its optimum) every 50 ms, necessary muscles, and the muscles' effectiveness at rest and at the peak;
- lesions: each bilateral exciter removed with Paralysis; one whole side removed (all _L, then all _R
  unilateral exciters) against the intact unilateral run;
- hemiparesis: the bilateral protrusion activations replayed with the left or the right side off;
- stiffness: posture holding with the tip stiffness along x and z at 2×, 4×, 8×
  passive and at a reachable fraction of the computed posture-holding maximum.

Writes results/redundancy/<model>[-quick]/{criteria,ranges,effectiveness,lesions,hemiparesis,stiffness}.json, tables.md and
figures (criteria.png, ranges_<task>.png, lesions.png, stiffness.png).
Usage: python studies/redundancy.py [--quick] [--model tongue|artisynth] [--scheduler ADDRESS] [--workers N]
       [--serial] [--only criteria,ranges,lesions,hemiparesis,stiffness]
       (also: hydrostat sweep redundancy --quick)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the workers import problems.cases from the project
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from scipy.stats import spearmanr  # noqa: E402

from hydrostat.output.io import save_figure, write_atomic, write_json  # noqa: E402
from hydrostat.sweep import failures, run_sweep  # noqa: E402
from problems.cases import pin_data  # noqa: E402

BILATERAL = ("GGP", "GGM", "GGA", "STY", "GH", "MH", "HG", "VERT", "TRANS", "IL", "SL")
W_A = 0.3
#: min–max weight: w·max a with w = 0.1 w_a, so that its marginal cost (w per unit of the largest
#: activation) matches L2's (w_a a) at a ≈ 0.1; ε = 1e-3 breaks ties among equal-maximum patterns
MINMAX_W, MINMAX_EPS = 0.1 * W_A, 1e-3
CRITERIA = ("L2", "L1", "cubic", "effort", "minmax")
STUDIES = ("criteria", "ranges", "lesions", "hemiparesis", "stiffness")
#: stiffness cases: (axis, target) with target {"ratio": k*/k_passive} or {"fraction": of the posture maximum}
STIFFNESS = [(ax, t) for ax in ("x", "z") for t in ({"ratio": 2.0}, {"ratio": 4.0}, {"ratio": 8.0})] + \
    [("x", {"fraction": 0.9}), ("z", {"fraction": 0.7})]


def criteria_terms(name: str, mean_force: float):
    motion = ["MotionTarget", {"weight": 1.0}]
    return {"L2": [motion, ["L2", {"weight": W_A}]],
            "L1": [motion, ["L1", {"weights": W_A}]],
            "cubic": [motion, ["Cubic", {"weight": W_A}]],
            "effort": [motion, ["Effort", {"weight": W_A / mean_force ** 2}]],
            "minmax": [motion, ["MinMax", {"weight": MINMAX_W, "regularisation": MINMAX_EPS}]]}[name]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="built-in tongue, protrusion, 15 steps")
    p.add_argument("--model", default=None, choices=("tongue", "artisynth"),
                   help="tongue or artisynth (default: artisynth, tongue with --quick)")
    p.add_argument("--scheduler", default=None, help="address of an existing dask scheduler (default: local cluster)")
    p.add_argument("--workers", type=int, default=None, help="local workers (default: one per core)")
    p.add_argument("--serial", action="store_true", help="run in this process, no dask")
    p.add_argument("--out", default=None, help="output folder (default: results/redundancy/<model>[-quick])")
    p.add_argument("--only", default=",".join(STUDIES), help="comma-separated studies to run (default: all)")
    args = p.parse_args(argv)
    only = [x.strip() for x in args.only.split(",") if x.strip()]
    for x in only:
        if x not in STUDIES:
            raise SystemExit(f"unknown study {x!r} in --only; choose from {', '.join(STUDIES)}")
    model = args.model or ("tongue" if args.quick else "artisynth")
    tasks = ("protrusion",) if args.quick else ("protrusion", "upward-bending", "left-lateral-bending")
    steps = 15 if args.quick else None
    base = {"model": model, "steps": steps}
    mean_force = 22.0  # N, mean bilateral group force of SPEC §1 (11 groups, 310.5 N / 11 ≈ 28); effort scale only
    cases, rcases, scases, hemi = [], [], [], []
    unilateral = _unilateral_names(model) if "lesions" in only else []
    def criteria_case(t, c):
        return {**base, "task": t, "study": "criteria", "criterion": c,
                "solver": "ipopt" if c == "cubic" else "qpoases", "terms": criteria_terms(c, mean_force)}

    for t in tasks:
        if "criteria" in only:
            cases += [criteria_case(t, c) for c in CRITERIA]
        elif "lesions" in only:
            # the lesions' intact reference: the same case as the criteria study's L2 one (its cached record
            # when that study ran before), never whatever criteria.json the folder holds
            cases.append(criteria_case(t, "L2"))
        if "ranges" in only:
            rcases.append({**base, "task": t, "study": "ranges", "terms": criteria_terms("L2", mean_force),
                           "every": 5, "epsilons": [0.01, 0.05]})
        if "lesions" in only:
            if t != "left-lateral-bending":
                for m in BILATERAL:
                    cases.append({**base, "task": t, "study": "lesions", "removed": m,
                                  "terms": criteria_terms("L2", mean_force) + [["Paralysis", {"names": [m]}]]})
                cases.append({**base, "task": t, "study": "lesions", "removed": "none (unilateral)",
                              "exciters": "unilateral", "terms": criteria_terms("L2", mean_force)})
            for side in ("L", "R"):
                names = [n for n in unilateral if n.endswith("_" + side)]
                cases.append({**base, "task": t, "study": "lesions", "removed": f"all _{side}", "exciters": "unilateral",
                              "terms": criteria_terms("L2", mean_force) + [["Paralysis", {"names": names}]]})
    if "hemiparesis" in only:
        hemi = [{**base, "task": "protrusion", "side": s} for s in ("L", "R")]
    if "stiffness" in only:
        scases = [{"model": model, "axis": ax, **target, "steps": 30, "study": "stiffness"} for ax, target in STIFFNESS]
    sched = "serial" if args.serial else args.scheduler
    out = Path(args.out or ROOT / "results" / "redundancy" / (model + ("-quick" if args.quick else "")))
    kw = dict(scheduler=sched, workers=args.workers)
    # each case carries its model data's digest: the cache key changes with the data, a worker reading others refuses
    cases, rcases, hemi, scases = (pin_data(c) for c in (cases, rcases, hemi, scases))
    recs = run_sweep("problems.cases:tracking_case", cases, out, label="redundancy", **kw) if cases else []
    rrecs = run_sweep("problems.cases:ranges_case", rcases, out, label="ranges", **kw) if rcases else []
    hrecs = run_sweep("problems.cases:hemiparesis_case", hemi, out, label="hemiparesis", **kw) if hemi else []
    srecs = run_sweep("problems.cases:stiffness_case", scases, out, label="stiffness", **kw) if scases else []
    failed = failures(recs + rrecs + hrecs + srecs)
    for r in failed:
        print(f"case failed ({r['status']}): {r['config']} — {r['error']}", file=sys.stderr)
    report(out, model, tasks, args.quick, recs, rrecs, hrecs, srecs, only)
    if failed:
        print(f"{len(failed)} of {len(recs + rrecs + hrecs + srecs)} cases failed (their records in {out / 'cases'}; "
              "a rerun computes only them)", file=sys.stderr)
    return 1 if failed else 0


def _unilateral_names(model: str) -> list[str]:
    from problems import get_model_with_exciters, model_spec

    spec = model_spec("artisynth", os.environ.get("HYDROSTAT_ARTISYNTH_DIR")) if model == "artisynth" else model
    return list(get_model_with_exciters(spec, "unilateral").exciter_names)


def _row(r):
    res = r["result"]
    return {"task": r["config"]["task"], "rms_tip_error_m": res["rms_tip_error_m"],
            "relative_error": res["relative_error"], "peak_activation": res["peak_activation"]}


def _load(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def report(out: Path, model: str, tasks, quick: bool, recs, rrecs, hrecs, srecs, only):
    """Write the JSON of each study that ran, then tables.md and the figures from every JSON present."""
    meta = {"model": model, "quick": bool(quick), "steps": 15 if quick else "whole task"}
    ok = [r for r in recs if r["status"] == "ok"]
    if "criteria" in only:
        crit = [{**_row(r), "criterion": r["config"]["criterion"]} for r in ok if r["config"]["study"] == "criteria"]
        write_json(out / "criteria.json", {**meta, "cases": crit, "spearman_peak_activation": _spearman(crit, tasks),
                                           "minmax": {"weight": MINMAX_W, "regularisation": MINMAX_EPS}})
    if "lesions" in only:
        crit = [{**_row(r), "criterion": r["config"]["criterion"]} for r in ok if r["config"]["study"] == "criteria"]
        les = [{**_row(r), "removed": r["config"]["removed"]} for r in ok if r["config"]["study"] == "lesions"]
        intact = {c["task"]: c["rms_tip_error_m"] for c in crit if c["criterion"] == "L2"}
        uni = {x["task"]: x["rms_tip_error_m"] for x in les if x["removed"] == "none (unilateral)"}
        for x in les:
            ref = uni.get(x["task"], intact.get(x["task"])) if x["removed"].startswith("all _") else \
                intact.get(x["task"])
            x["error_increase"] = x["rms_tip_error_m"] / ref - 1 if ref and x["removed"] != "none (unilateral)" \
                else None
        write_json(out / "lesions.json", {**meta, "cases": les, "error_increase": "RMS tip error / intact − 1; a "
                   "bilateral exciter removed vs the L2 criteria run; one side removed vs the intact unilateral run "
                   "(lateral bending: the L2 run, already unilateral)"})
    if "hemiparesis" in only:
        h = {r["config"]["side"]: r["result"] for r in hrecs if r["status"] == "ok"}
        write_json(out / "hemiparesis.json", {
            "left_paralysed_tip_dy_m": h.get("L", {}).get("tip_dy_m"),
            "right_paralysed_tip_dy_m": h.get("R", {}).get("tip_dy_m"),
            "model": model, "task": "protrusion", **meta,
            "axes": "+y is the model's +y axis, the model's right side (the _L groups lie at −y; SPEC §5)",
            "deviation": "final tip mean y of the replay with one side's exciters off minus that of the intact replay"})
    if "ranges" in only:
        write_json(out / "ranges.json", {**meta, **_ranges_summary(rrecs)})
        write_json(out / "effectiveness.json", {**meta, "tasks": {
            r["config"]["task"]: r["result"]["effectiveness"] for r in rrecs if r["status"] == "ok"},
            "definition": "mean tip velocity after one 10 ms step per unit activation (columns of H_m), m/s, "
                          "along the task direction (mean tip displacement at 0.5 s) and its size across it"})
    if "stiffness" in only:
        write_json(out / "stiffness.json", {
            "model": "tongue (built-in)" if model == "tongue" else model, "posture_tolerance_m": 5e-4, "steps": 30,
            "cases": [{**{k: r["config"].get(k) for k in ("axis", "ratio", "fraction")},
                       **(r["result"] if r["status"] == "ok" else {"error": r.get("error")})} for r in srecs]})
    tables(out, model, quick)
    figures(out)


def _spearman(crit, tasks) -> dict:
    rank = {}
    for t in tasks:
        rows = {c["criterion"]: c for c in crit if c["task"] == t}
        names = list(next(iter(rows.values()))["peak_activation"]) if rows else []
        for a in rows:
            for b in rows:
                if a < b:
                    x = [rows[a]["peak_activation"][n] for n in names]
                    y = [rows[b]["peak_activation"][n] for n in names]
                    rho = spearmanr(x, y).statistic
                    rank[f"{t}: {a} vs {b}"] = None if not np.isfinite(rho) else float(rho)
    return rank


def _ranges_summary(rrecs) -> dict:
    tasks = {}
    for r in rrecs:
        if r["status"] != "ok":
            continue
        res = r["result"]
        inst = res["instants"]
        eps = list(inst[0]["eps"]) if inst else []
        names = res["exciters"]
        nec = {e: sorted({n for i in inst for n in i["eps"][e]["necessary"]}, key=names.index) for e in eps}
        per = {e: [len(i["eps"][e]["necessary"]) for i in inst] for e in eps}
        tasks[res["task"]] = {
            "exciters": names, "times": res["times"], "activations": res["activations"],
            "rms_tip_error_m": res["rms_tip_error_m"], "instants": inst,
            "necessary_at_any_instant": nec,
            "necessary_count_per_instant": per,
            "necessary_fraction_max": {e: max(v, default=0) / len(names) for e, v in per.items()},
            "necessary_fraction_at_any_instant": {e: len(v) / len(names) for e, v in nec.items()}}
    return {"tasks": tasks, "definition": "range of a_i over {a in the activation box: ½‖v̄ − H_m a‖² ≤ (1 + ε) × "
            "its minimum}, at the step's linearisation (H_m, v̄); necessary: minimum > 1e-6"}


def tables(out: Path, model: str, quick: bool):
    crit, les = _load(out / "criteria.json"), _load(out / "lesions.json")
    rng, eff = _load(out / "ranges.json"), _load(out / "effectiveness.json")
    h, st = _load(out / "hemiparesis.json"), _load(out / "stiffness.json")
    lines = [f"# Redundancy ({model}, {'quick: protrusion, 15 steps' if quick else 'full tasks'})", ""]
    if crit:
        lines += ["## Cost criteria: peak activation (%) and RMS tip error"]
        for t in dict.fromkeys(c["task"] for c in crit["cases"]):
            rows = [c for c in crit["cases"] if c["task"] == t]
            names = list(rows[0]["peak_activation"])
            lines += ["", "| task | criterion | RMS error (% of peak) | " + " | ".join(names) + " |",
                      "|---|---|---:|" + "---:|" * len(names)]
            for c in rows:
                lines.append(f"| {t} | {c['criterion']} | {100 * c['relative_error']:.1f} | "
                             + " | ".join(f"{100 * c['peak_activation'].get(n, 0):.0f}" for n in names) + " |")
        lines += ["", "Spearman rank correlation of peak activations between criteria:", ""]
        lines += [f"- {k}: {'undefined' if v is None else f'{v:.2f}'}" for k, v in crit["spearman_peak_activation"].items()]
    if rng:
        lines += ["", "## Feasible ranges: necessary muscles (minimum activation > 0 within (1+ε) of the optimal "
                  "tracking residual)", "",
                  "| task | ε | necessary at some instant | count / m | largest count at one instant |",
                  "|---|---:|---|---:|---:|"]
        for t, x in rng["tasks"].items():
            m = len(x["exciters"])
            for e, n in x["necessary_at_any_instant"].items():
                eps = "as good as L2" if e == "as_chosen" else f"{float(e):.0%}"
                lines.append(f"| {t} | {eps} | {', '.join(n) or '–'} | {len(n)}/{m} | "
                             f"{max(x['necessary_count_per_instant'][e], default=0)} |")
    if eff:
        lines += ["", "## Effectiveness: tip velocity per unit activation along the task direction (mm/s), "
                  "rest → peak", ""]
        for t, x in eff["tasks"].items():
            names = list(x["rest"]["along_m_per_s"])
            lines += [f"**{t}**: " + ", ".join(
                f"{n} {1e3 * x['rest']['along_m_per_s'][n]:+.0f}→{1e3 * x.get('peak', x['rest'])['along_m_per_s'][n]:+.0f}"
                f" (across {1e3 * x['rest']['across_m_per_s'][n]:.0f})" for n in names), ""]
    if les:
        lines += ["", "## Lesions", "",
                  "| task | removed | RMS error (% of peak) | error increase (%) | largest compensators (peak %) |",
                  "|---|---|---:|---:|---|"]
        for x in les["cases"]:
            top = sorted(x["peak_activation"].items(), key=lambda kv: -kv[1])[:3]
            inc = "–" if x.get("error_increase") is None else f"{100 * x['error_increase']:.0f}"
            lines.append(f"| {x['task']} | {x['removed']} | {100 * x['relative_error']:.1f} | {inc} | "
                         + ", ".join(f"{n} {100 * v:.0f}" for n, v in top) + " |")
    if h and h.get("left_paralysed_tip_dy_m") is not None:
        lines += ["", "## Hemiparesis (forward replay of bilateral protrusion)", "",
                  f"- left paralysed: tip Δy = {1e3 * h['left_paralysed_tip_dy_m']:+.2f} mm",
                  f"- right paralysed: tip Δy = {1e3 * h['right_paralysed_tip_dy_m']:+.2f} mm",
                  "(+y: the model's +y axis, the right side)"]
    if st:
        lines += ["", f"## Stiffness targets, posture held ({st['model']}, tip nodes, 30 steps)", "",
                  "| axis | k*/k_passive | k_final/k_passive | mean last 10 / k_passive | posture-holding max | "
                  "a = 1 at rest | tip moved (mm) | stopped |", "|---|---:|---:|---:|---:|---:|---:|---|"]
        for c in st["cases"]:
            if "k_passive" not in c:
                lines.append(f"| {c['axis']} | – | failed: {c.get('error')} |")
                continue
            k0 = c["k_passive"]
            f = (lambda v: "–" if v is None else f"{v / k0:.2f}")
            mv = "–" if c["max_tip_displacement_m"] is None else f"{1e3 * c['max_tip_displacement_m']:.2f}"
            lines.append(f"| {c['axis']} | {c['k_target_over_passive']:.2f} | {f(c['k_measured'])} | "
                         f"{f(c['k_measured_mean_last10'])} | {c['k_max_posture'] / k0:.2f} | {c['k_max_free'] / k0:.2f} | "
                         f"{mv} | {_short(c['error']) if c['error'] else 'ran 30 steps'} |")
    write_atomic(out / "tables.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


def _short(error: str) -> str:
    """'step 15: SimulationError: step 15 (t = …) failed: element 638 inverted (…)…' → 'step 15: element 638 inverted'."""
    step = error.split(":", 1)[0]
    what = error.split("failed: ", 1)[-1].split(" (", 1)[0]
    what = what[len(step) + 2:] if what.startswith(step + ": ") else what  # a solver failure names its step too
    return f"{step}: {what}"


def figures(out: Path, dpi: int = 90):
    """criteria.png, ranges_<task>.png, lesions.png, stiffness.png from the JSON files present."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig, name):
        save_figure(fig, out / name, dpi=dpi, bbox_inches="tight")

    crit = _load(out / "criteria.json")
    if crit and crit["cases"]:
        tasks = list(dict.fromkeys(c["task"] for c in crit["cases"]))
        # constrained: the rotated muscle names of a unilateral panel ran into the next panel's title
        fig, axes = plt.subplots(len(tasks), 1, figsize=(9, 2.8 * len(tasks)), squeeze=False, layout="constrained")
        for ax, t in zip(axes[:, 0], tasks):
            rows = [c for c in crit["cases"] if c["task"] == t]
            names = list(rows[0]["peak_activation"])
            M = np.array([[100 * c["peak_activation"][n] for n in names] for c in rows])
            im = ax.imshow(M, cmap="viridis", aspect="auto", vmin=0, vmax=max(M.max(), 1e-9))
            ax.set_xticks(range(len(names)), names, rotation=60 if len(names) > 11 else 0, fontsize=8)
            ax.set_yticks(range(len(rows)), [f"{c['criterion']} ({100 * c['relative_error']:.1f} %)" for c in rows])
            for (i, k), v in np.ndenumerate(M):
                ax.text(k, i, f"{v:.0f}", ha="center", va="center", fontsize=7,
                        color="w" if v < 0.6 * M.max() else "k")
            ax.set_title(f"{t}: peak activation (%) per criterion (RMS tip error, % of peak displacement)",
                         fontsize=9)
            fig.colorbar(im, ax=ax, label="peak a (%)")
        save(fig, "criteria.png")

    rng = _load(out / "ranges.json")
    for t, x in (rng or {}).get("tasks", {}).items():
        names, A = x["exciters"], np.asarray(x["activations"])
        times = np.asarray(x["times"])
        ti = np.array([i["t"] for i in x["instants"]])
        cols = 6 if len(names) > 11 else 4
        rows_ = int(np.ceil(len(names) / cols))
        fig, axes = plt.subplots(rows_, cols, figsize=(2.4 * cols, 1.7 * rows_), sharex=True, squeeze=False)
        for k, (ax, n) in enumerate(zip(axes.ravel(), names)):
            t_end = np.r_[ti, times[-1]]
            for e, colour, lab in (("as_chosen", "#eeeeee", "as good as the L2 solution"),
                                   ("0.05", "#c6dbef", "within 5 % of optimal"), ("0.01", "#6baed6", "within 1 %")):
                if all(e in i["eps"] for i in x["instants"]):
                    lo = [100 * i["eps"][e]["ranges"][n][0] for i in x["instants"]]
                    hi = [100 * i["eps"][e]["ranges"][n][1] for i in x["instants"]]
                    ax.fill_between(t_end, lo + lo[-1:], hi + hi[-1:], step="post", color=colour, lw=0,
                                    label=lab if k == 0 else None)
            ax.plot(times, 100 * A[:, k], "k", lw=1.2, label="L2 solution" if k == 0 else None)
            nec = n in x["necessary_at_any_instant"].get("0.05", [])
            ax.set_title(n + (" (necessary)" if nec else ""), fontsize=8, color="C3" if nec else "k")
            ax.tick_params(labelsize=7)
        for ax in axes.ravel()[len(names):]:
            ax.axis("off")
        fig.supxlabel("t (s)", fontsize=8)
        fig.supylabel("activation (%)", fontsize=8)
        fig.legend(loc="lower center", fontsize=7, ncol=4, bbox_to_anchor=(0.5, -0.06))
        fig.suptitle(f"{t}: feasible activation ranges (tracking residual within (1+ε) of its optimum) behind the "
                     "L2 solution; red: necessary at 5 %", fontsize=9)
        save(fig, f"ranges_{t}.png")

    les = _load(out / "lesions.json")
    if les and les["cases"]:
        tasks = list(dict.fromkeys(c["task"] for c in les["cases"]))
        removed = list(dict.fromkeys(c["removed"] for c in les["cases"] if c["removed"] != "none (unilateral)"))
        M = np.full((len(removed), len(tasks)), np.nan)
        for c in les["cases"]:
            if c["removed"] in removed and c.get("error_increase") is not None:
                M[removed.index(c["removed"]), tasks.index(c["task"])] = 100 * c["error_increase"]
        fig, ax = plt.subplots(figsize=(1.6 + 1.8 * len(tasks), 0.35 * len(removed) + 1.2))
        lim = max(np.nanmax(np.abs(M)) if np.isfinite(M).any() else 1, 1)
        im = ax.imshow(M, cmap="Reds", vmin=0, vmax=lim, aspect="auto")
        ax.set_xticks(range(len(tasks)), tasks, fontsize=8)
        ax.set_yticks(range(len(removed)), removed, fontsize=8)
        for (i, k), v in np.ndenumerate(M):
            ax.text(k, i, "–" if not np.isfinite(v) else f"{v:+.0f}", ha="center", va="center", fontsize=7,
                    color="w" if np.isfinite(v) and v > 0.6 * lim else "k")
        ax.set_title("Lesions: RMS tracking-error increase (%)", fontsize=9)
        fig.colorbar(im, ax=ax, label="error increase (%)")
        save(fig, "lesions.png")

    st = _load(out / "stiffness.json")
    ok = [c for c in (st or {}).get("cases", []) if "k_passive" in c]
    if ok:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [1, 1.6]})
        for c in ok:
            k0 = c["k_passive"]
            colour = "C0" if c["axis"] == "x" else "C1"
            meas = c["k_measured_mean_last10"]
            tgt = c["k_target_over_passive"]
            if meas is not None:
                a1.plot(tgt, meas / k0, "o" if c["error"] is None else "x", color=colour, ms=7)
        for ax_, colour in (("x", "C0"), ("z", "C1")):
            c = next((c for c in ok if c["axis"] == ax_), None)
            if c:
                a1.axhline(c["k_max_posture"] / c["k_passive"], color=colour, ls="--", lw=1,
                           label=f"{ax_}: posture-holding max {c['k_max_posture'] / c['k_passive']:.2f}×")
                a1.axhline(c["k_max_free"] / c["k_passive"], color=colour, ls=":", lw=1,
                           label=f"{ax_}: all a = 1 at rest {c['k_max_free'] / c['k_passive']:.2f}×")
        top = max(c["k_target_over_passive"] for c in ok)
        a1.plot([0, top], [0, top], "k-", lw=0.6, label="k = k*")
        a1.set_xlabel("target k* / k_passive")
        a1.set_ylabel("measured k / k_passive (mean of last 10 steps)")
        a1.set_title("stiffness reached (o ran 30 steps, x stopped early)", fontsize=9)
        a1.legend(fontsize=7)
        names = list(ok[0]["final_activation"])
        width = 0.8 / len(ok)
        for i, c in enumerate(ok):
            lab = f"{c['axis']} {c['k_target_over_passive']:.2f}×" + ("" if c["error"] is None else " (stopped)")
            a2.bar(np.arange(len(names)) + i * width, [100 * c["final_activation"][n] for n in names], width,
                   label=lab)
        a2.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, fontsize=8)
        a2.set_ylabel("final activation (%)")
        a2.set_title("co-contraction pattern (last good step)", fontsize=9)
        a2.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
        save(fig, "stiffness.png")


if __name__ == "__main__":
    raise SystemExit(main())
