"""studies/horizon.py refuses a warm start it does not know before any case runs."""
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "studies" / "horizon.py"


@pytest.mark.parametrize("start", ["bestt", "0", "-3", "N5"])
def test_unknown_trajectory_warm_start_is_refused_by_name(start, tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPT), "--trajectory-warm-start", start, "--runs", str(tmp_path),
                          "--results", str(tmp_path / "results")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "--trajectory-warm-start" in res.stderr and repr(start) in res.stderr
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("argv, message", [
    (["--N", "0"], "argument --N: '0': must be an integer ≥ 1"),
    (["--N"], "argument --N: expected at least one argument"),
    (["--N", "5", "5"], "argument --N: 5 is given twice"),
    (["--quick", "--N", "2"], "--quick runs N = 1 and 5 over 30 steps: drop --N"),
    (["--tasks", "protrusionn"], "argument --tasks: invalid choice: 'protrusionn'"),
    (["--models", "tongue", "--trajectory-cases", "tongue/protusion"],
     "--trajectory-cases: 'tongue/protusion' is not one of this run's cases"),
    (["--trajectory-iterations", "0"], "argument --trajectory-iterations: '0': must be an integer ≥ 1")])
def test_meaningless_options_are_refused_before_any_case_runs(argv, message, tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPT), *argv, "--runs", str(tmp_path), "--results",
                          str(tmp_path / "results")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and message in res.stderr, res.stderr
    assert not (tmp_path / "results").exists()


def test_a_quick_run_is_cached_apart_from_a_whole_one(tmp_path):
    """A 30-step run has its own folder and is reused only as that: a whole run's record in the cache was
    scored beside 30-step ones (J 1.76 against 0.048); case.json says what the run was made with."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("horizon_study", SCRIPT)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    rec, info = study.run_case("tongue", "protrusion", "local", None, None, tmp_path, steps=3)
    run = tmp_path / "tongue" / "protrusion" / "local_3steps"
    assert rec.n_steps == 3 and json.loads((run / "case.json").read_text())["made_with"] == {"steps": 3}
    assert study._finished(run, 3, {"steps": 3}) is not None
    assert study._finished(run, 4, {"steps": 4}) is None  # another length is not this run
    assert not (tmp_path / "tongue" / "protrusion" / "local").exists()


def _study():
    import importlib.util

    spec = importlib.util.spec_from_file_location("horizon_study", SCRIPT)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    return study


@pytest.mark.parametrize("folder", ["horizon", "horizon/linearised"])
def test_redraw_reproduces_the_committed_peak_tables_from_the_summary(folder, tmp_path):
    """--redraw rebuilds the figures that need no run records from summary.json alone: its peak-activation
    tables are the committed ones to the character."""
    import shutil

    results = Path(__file__).resolve().parents[2] / "results" / folder
    shutil.copy(results / "summary.json", tmp_path / "summary.json")
    assert _study().main(["--redraw", "--results", str(tmp_path)]) == 0
    for name in ("artisynth", "tongue"):
        assert (tmp_path / f"fig2_{name}.md").read_text() == (results / f"fig2_{name}.md").read_text()
        for figure in ("error_effort", "compute", "fig2"):
            assert (tmp_path / f"{figure}_{name}.png").stat().st_size > 10_000


def test_a_figure_names_the_whole_movement_only_where_one_ran():
    study = _study()
    rows = [{"task": "protrusion", "method": m, "N": n, "rms_tip_error_m": 1e-3, "effort": 0.1, "objective": 1.0}
            for m, n in (("local", None), ("horizon", 1), ("horizon", 5))]
    title = study.model_title("tongue")

    def suptitle(rows):
        return study.error_effort_figure(rows, title)._suptitle.get_text()

    assert "whole" not in suptitle(rows) and title in suptitle(rows)
    assert "whole movement (stars)" in suptitle(rows + [{**rows[0], "method": "trajectory"}])


def test_the_best_warm_start_takes_only_an_optimisation_made_as_this_run_would_make_it(tmp_path, monkeypatch):
    """'best' looks at the cache, never computes: a cached optimisation made otherwise (steps, iterations,
    another map's warm start) is not run again to be judged."""
    from types import SimpleNamespace

    study = _study()
    rows = [{"method": "horizon", "N": n, "objective": j} for n, j in ((2, 3.0), (5, 2.0), (10, 2.5))]
    args = SimpleNamespace(artisynth=None)

    def never(*a, **k):
        raise AssertionError("the warm start's choice ran a case")

    monkeypatch.setattr(study, "run_case", never)
    seen = []
    monkeypatch.setattr(study, "_finished", lambda run, steps, made_with: seen.append((run.name, made_with)))
    assert study._best_start(rows, "tongue", "protrusion", args, tmp_path, 30, None, None) == "5"
    assert [name for name, _ in seen] == ["trajectory_from_N2_30steps", "trajectory_from_N5_30steps",
                                          "trajectory_from_N10_30steps"]
    assert all(m["steps"] == 30 and m["warm_start_integrator"] == study.INTEGRATOR for _, m in seen)
    # a finished one at or below every horizon's J is taken
    monkeypatch.setattr(study, "_finished", lambda run, steps, made_with: "record" if "N10" in run.name else None)
    (tmp_path / "tongue" / "protrusion" / "trajectory_from_N10_30steps").mkdir(parents=True)
    (tmp_path / "tongue" / "protrusion" / "trajectory_from_N10_30steps" / "case.json").write_text("{}")
    monkeypatch.setattr(study, "case_row", lambda *a, **k: {"objective": 1.5})
    assert study._best_start(rows, "tongue", "protrusion", args, tmp_path, 30, None, None) == "10"
