"""The paper's three reference movements (Stavness et al. 2012, SPEC §4), end to end.

Runs protrusion and upward bending with 11 bilateral activations and left
lateral bending with 22 unilateral ones, on the ArtiSynth tongue (when its
data are available) and on the built-in tongue, with the default controller.
Heavy run data (trajectories, ParaView frames) go to ``--runs`` (default
``out/paper``); ``results/paper/`` receives what a reader looks at:

- ``fig2_<model>.md`` / ``.png``: peak activations (%) in the paper's Fig. 2
  layout (rows = tasks, lateral bending one row per side);
- ``<model>/<task>/``: tip tracking, activations and posture figures, the
  animation, ``summary.json`` and ``activations.csv``;
- ``summary.json``: per model and task, RMS tip error and peak activations.

Usage: python studies/paper.py [--artisynth PATH] [--models artisynth tongue] [--no-animation]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import warnings
from pathlib import Path

from hydrostat.output.figures import peak_activation_table, save_run_figures
from hydrostat.output.io import read_json, save_figure, write_atomic, write_json
from hydrostat.validate import distinct_option
from hydrostat.output.run import track
from hydrostat.fe.step import Simulator

TASKS = ("protrusion", "upward-bending", "left-lateral-bending")
LIGHT = ("summary.json", "activations.csv", "tracking.csv")


def redact(obj, data_dir: str, name: str = "$HYDROSTAT_ARTISYNTH_DIR"):
    """``obj`` with every string that is the ArtiSynth data folder ``data_dir`` (as given or resolved) as
    ``name``: results/ holds no path of the machine they were made on."""
    paths = {str(data_dir), str(Path(data_dir).resolve())}
    if isinstance(obj, dict):
        return {k: redact(v, data_dir, name) for k, v in obj.items()}
    if isinstance(obj, list):
        return [redact(v, data_dir, name) for v in obj]
    return name if isinstance(obj, str) and obj in paths else obj


def run_model(name: str, artisynth: str | None, runs: Path, results: Path, animation: bool) -> list:
    from problems import get_model_with_exciters, model_spec
    from problems.tasks import TASK_EXCITERS, get_task

    records = []
    for task_name in TASKS:
        model = get_model_with_exciters(model_spec(name, artisynth), TASK_EXCITERS[task_name])
        task = get_task(task_name, model, data_dir=artisynth if name == "artisynth" else None)
        run_dir = runs / name / task_name
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rec = track(Simulator(model), task, out=run_dir, meta={"model_spec": name})
        for w in caught:
            print(f"warning: {w.message}")
        rec.log.extend(str(w.message) for w in caught)
        rec.save(run_dir)
        dest = results / name / task_name
        dest.mkdir(parents=True, exist_ok=True)
        for path in save_run_figures(model, rec, dest, animation=animation, animation_every=4,
                                     animation_dpi=60).values():
            print(f"  wrote {path}")
        for f in LIGHT:
            shutil.copyfile(run_dir / f, dest / f)
        if artisynth:  # the committed copy names the data folder as the user does, not this machine's path
            write_json(dest / "summary.json", redact(read_json(dest / "summary.json"), artisynth))
        records.append(rec)
        print(f"{task_name} on {model.name}: RMS tip error {rec.rms_tip_error * 1e3:.2f} mm of "
              f"{rec.peak_displacement * 1e3:.1f} mm peak", flush=True)
    title = {"artisynth": "the ArtiSynth tongue", "tongue": "the built-in tongue"}.get(name, name)
    text, fig = peak_activation_table(records, model=title)
    write_atomic(results / f"fig2_{name}.md", (f"# Peak activations (%), {title}\n\n" + text + "\n").encode())
    save_figure(fig, results / f"fig2_{name}.png", dpi=100)
    return records


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--models", nargs="+", default=["artisynth", "tongue"], choices=("artisynth", "tongue"),
                   action=distinct_option())
    p.add_argument("--runs", default="out/paper", help="where the full run directories go")
    p.add_argument("--results", default=str(Path(__file__).resolve().parents[1] / "results" / "paper"))
    p.add_argument("--no-animation", action="store_true")
    args = p.parse_args(argv)
    results = Path(args.results)
    # the models run now replace their own entries; the others' stay (a run of one model kept only it)
    old = results / "summary.json"
    summary = json.loads(old.read_text()) if old.is_file() else {}
    for name in args.models:
        if name == "artisynth" and not args.artisynth:
            print("skipping the ArtiSynth tongue: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
            continue
        recs = run_model(name, args.artisynth, Path(args.runs), results, not args.no_animation)
        summary[name] = {r.task: {"rms_tip_error_m": r.rms_tip_error, "peak_target_displacement_m":
                                  r.peak_displacement, "peak_activation": r.peak_activation(),
                                  "timings_ms": r.median_timings()} for r in recs}
        write_json(results / "summary.json", summary)


if __name__ == "__main__":
    main()
