"""Muscle redundancy: how the L2 regulariser weight w_a shapes the predicted recruitment.

The tracking objective (w_m/2)‖v̄ − H_m a‖² + (w_a/2)‖a‖² has one free ratio.
This study sweeps w_a over decades for the three reference movements and
records, per weight, the RMS tip error, the peak activation of every muscle
and whether the run finished (small weights let a few muscles jump to
saturation, which the semi-implicit step may not survive). It is how the
controller's default w_a was chosen: the value where the tip still follows
closely and the recruitment is stable against the weight.

Writes results/weights/<model>.json, <model>.md and <model>.png.
Usage: python studies/weights.py [--model artisynth|tongue] [--artisynth PATH] [--weights 0.001 0.01 0.1 0.3 1 3]
"""
from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hydrostat import validate
from hydrostat.control.controller import ControllerSettings
from hydrostat.errors import SimulationError
from hydrostat.output.figures import MUSCLE_ORDER
from hydrostat.output.io import save_figure, write_atomic, write_json
from hydrostat.output.run import track
from hydrostat.fe.step import Simulator

TASKS = ("protrusion", "upward-bending", "left-lateral-bending")


def sweep(model_name: str, weights, artisynth: str | None, on_row=None) -> list[dict]:
    """The runs, a row per task and weight; ``on_row(rows)`` after each (the study writes what has finished)."""
    from problems import get_model_with_exciters, model_spec
    from problems.tasks import TASK_EXCITERS, get_task

    rows = []
    for task_name in TASKS:
        model = get_model_with_exciters(model_spec(model_name, artisynth), TASK_EXCITERS[task_name])
        task = get_task(task_name, model, data_dir=artisynth if model_name == "artisynth" else None)
        for w in weights:
            row = {"task": task_name, "w_a": float(w)}
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    rec = track(Simulator(model), task, settings=ControllerSettings(w_a=float(w)), progress=False,
                                frames=False)
            except SimulationError as e:
                row.update(finished=False, failed_at_step=e.step)
            else:
                row.update(finished=True, rms_tip_error_m=rec.rms_tip_error,
                           relative_error=rec.rms_tip_error / rec.peak_displacement,
                           peak_activation=rec.peak_activation())
            rows.append(row)
            if on_row is not None:
                on_row(rows)
            status = (f"RMS {100 * row['relative_error']:.1f} % of peak" if row["finished"]
                      else f"failed at step {row['failed_at_step']}")
            print(f"{task_name:22s} w_a = {w:<8g} {status}", flush=True)
    return rows


def _base_peaks(peaks: dict) -> dict[str, float]:
    """Largest activation per base muscle (GGP_L and GGP_R → GGP)."""
    out: dict[str, float] = {}
    for name, v in peaks.items():
        base = name[:-2] if name.endswith(("_L", "_R")) else name
        out[base] = max(out.get(base, 0.0), v)
    return out


def figure(rows: list[dict], model_name: str) -> Figure:
    fig = Figure(figsize=(13, 7.5), layout="constrained")
    axes = fig.subplots(2, len(TASKS), sharex=True)
    from hydrostat.output.plot import group_colour

    for j, task in enumerate(TASKS):
        r = [x for x in rows if x["task"] == task]
        w = np.array([x["w_a"] for x in r])
        ok = np.array([x["finished"] for x in r])
        err = np.array([100 * x.get("relative_error", np.nan) for x in r])
        ax = axes[0, j]
        ax.semilogx(w[ok], err[ok], "o-", color="black")
        for wi in w[~ok]:
            ax.axvline(wi, color="red", ls=":", lw=1)
        ax.axhline(10, color="grey", ls="--", lw=0.8)
        ax.set_title(task)
        ax.set_ylabel("RMS tip error (% of peak)")
        if (~ok).any():
            ax.text(0.02, 0.95, "red: run diverged", transform=ax.transAxes, va="top", fontsize=8, color="red")
        ax = axes[1, j]
        for m in MUSCLE_ORDER:
            vals = np.array([100 * _base_peaks(x["peak_activation"]).get(m, np.nan) if x["finished"] else np.nan
                             for x in r])
            if np.nanmax(vals, initial=0) >= 2:
                ax.semilogx(w, vals, "o-", ms=3, color=group_colour(m), label=m)
        ax.set_xlabel("regulariser weight w_a")
        ax.set_ylabel("peak activation (%)")
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle(f"{model_name}: tracking error and recruitment against the L2 weight (w_m = 1)")
    return fig


def markdown(rows: list[dict]) -> str:
    lines = ["| task | w_a | finished | RMS error (% of peak) | top muscles (peak %) |", "|---|---:|---|---:|---|"]
    for x in rows:
        if x["finished"]:
            top = sorted(x["peak_activation"].items(), key=lambda kv: -kv[1])[:5]
            lines.append(f"| {x['task']} | {x['w_a']:g} | yes | {100 * x['relative_error']:.1f} | "
                         + ", ".join(f"{n} {100 * v:.0f}" for n, v in top) + " |")
        else:
            lines.append(f"| {x['task']} | {x['w_a']:g} | diverged at step {x['failed_at_step']} | – | – |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="artisynth", choices=("artisynth", "tongue"))
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--weights", type=validate.option_real(minimum=0.0), nargs="+", action=validate.distinct_option(),
                   default=[0.001, 0.01, 0.1, 0.3, 1.0, 3.0], help="regulariser weights w_a (each ≥ 0, once)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "weights"))
    args = p.parse_args(argv)
    if args.model == "artisynth" and not args.artisynth:
        raise SystemExit("the ArtiSynth tongue needs --artisynth PATH or HYDROSTAT_ARTISYNTH_DIR")
    out = Path(args.out)
    # every finished run is kept: the JSON is rewritten (atomically) after each, the table and figure at the end
    rows = sweep(args.model, args.weights, args.artisynth, on_row=lambda rows: write_json(out / f"{args.model}.json",
                                                                                         rows))
    write_atomic(out / f"{args.model}.md", (f"# Regulariser sweep, {args.model} tongue\n\n"
                                            + markdown(rows) + "\n").encode())
    out.mkdir(parents=True, exist_ok=True)
    save_figure(figure(rows, args.model), out / f"{args.model}.png", dpi=100)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
