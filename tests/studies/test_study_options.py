"""Every benchmark's and study's command line refuses, before any work, a value that would run nothing, run a
case twice or be ignored; argparse names the option and exits with status 2."""
import re

import pytest

from conftest import load_study

REFUSED = [
    ("factor_reuse", ["--ages", "0"], r"--ages.*'0': must be an integer ≥ 1"),
    ("factor_reuse", ["--ages", "1", "1"], r"--ages: 1 is given twice"),
    ("factor_reuse", ["--steps", "0"], r"--steps.*must be an integer ≥ 1"),
    ("factor_reuse", ["--detail-every", "0"], r"--detail-every.*must be an integer ≥ 1"),
    ("factor_reuse", ["--response-tolerance", "0"], r"--response-tolerance.*'0'"),
    ("factor_reuse", ["--tasks", "swallow"], r"invalid choice: 'swallow'"),
    ("factor_reuse", ["--models", "brain"], r"--models: 'brain' is not a model: choose from beam, tongue, artisynth"),
    ("factor_reuse", ["--models", "beam-refined"], r"'beam-refined' is not a model"),
    ("horizon", ["--models", "tongue", "absent.toml"], r"'absent\.toml' is not a model.*existing \.toml"),
    ("bench_trajectory", ["--models", "tongue", "tongue"], r"'tongue' is given twice"),
    ("bench_forward", ["--steps", "0"], r"--steps.*must be an integer ≥ 1"),
    ("bench_forward", ["--repeats", "-1"], r"--repeats.*must be an integer ≥ 1"),
    ("bench_inverse", ["--repeats", "0"], r"--repeats.*must be an integer ≥ 1"),
    ("bench_inverse", ["--refined-steps", "x"], r"--refined-steps.*'x'"),
    ("bench_inverse", ["--models", "tongue", "tongue"], r"'tongue' is given twice"),
    ("bench_inverse", ["--models", "brain"], r"invalid choice: 'brain'"),
    ("bench_horizon", ["--steps", "0"], r"--steps.*must be an integer ≥ 1"),
    ("bench_horizon", ["--N", "5", "5"], r"--N: 5 is given twice"),
    ("bench_horizon", ["--N", "0"], r"--N.*must be an integer ≥ 1"),
    ("bench_trajectory", ["--grid", "0"], r"--grid.*'0'"),
    ("bench_trajectory", ["--grid", "nan"], r"--grid.*'nan'"),
    ("bench_trajectory", ["--max-iter", "0"], r"--max-iter.*must be an integer ≥ 1"),
    ("bench_trajectory", ["--tol=-1e-4"], r"--tol.*'-1e-4'"),
    ("bench_trajectory", ["--decrease-tol", "-1"], r"--decrease-tol.*'-1'"),
    ("bench_kernel", ["--calls", "0"], r"--calls.*must be an integer ≥ 1"),
    ("lagged_step", ["--steps", "1"], r"--steps.*must be an integer ≥ 2"),
    ("lagged_step", ["--reps", "0"], r"--reps.*must be an integer ≥ 1"),
    ("live_drag", ["--model", "tongue", "--speed-table", "--period", "1"], r"--speed-table.*drop --period"),
    ("live_drag", ["--model", "tongue", "--speed-table", "--wa", "1e-3"], r"--speed-table.*drop --wa"),
    ("live_drag", ["--model", "tongue", "--speed-table", "--velocity-window", "50"],
     r"--speed-table.*drop --velocity-window"),
]


@pytest.mark.parametrize("script, argv, message", REFUSED, ids=[f"{s}{' '.join(a)}" for s, a, _ in REFUSED])
def test_a_bad_option_is_refused_by_name_before_any_work(script, argv, message, capsys, monkeypatch):
    def wrote(path, data):  # an option that is not refused must not run a study into results/
        raise AssertionError(f"{script} {' '.join(argv)} was not refused: it wrote {path}")

    monkeypatch.setattr("hydrostat.output.io.write_atomic", wrote)
    with pytest.raises(SystemExit) as e:
        load_study(script).main(argv)
    assert e.value.code == 2
    assert re.search(message, capsys.readouterr().err)


def test_models_sheet_reports_a_broken_data_path_and_still_draws_the_others(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    status = load_study("models").main(["--artisynth", str(tmp_path / "absent"), "--out", str(tmp_path / "out")])
    assert status == 1
    assert "error: artisynth:" in capsys.readouterr().err
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"beam.md", "beam.png", "tongue.md", "tongue.png"}


@pytest.mark.parametrize("script, file, key", [("lagged_step", "lagged_step.json", "cases"),
                                               ("target_response", "target_response.json", "tasks")])
def test_an_interrupted_study_keeps_the_tasks_it_finished(script, file, key, tmp_path, monkeypatch):
    import json

    study = load_study(script)

    def run_task(model, task, *args, **kw):
        if task != "protrusion":
            raise KeyboardInterrupt  # the user stops the study during its second task
        return {"task": task, "series": {"t": [0.0, 0.01]}}

    monkeypatch.setattr(study, "run_task", run_task)
    (tmp_path / file).write_text('{"the": "last complete run"}')
    with pytest.raises(KeyboardInterrupt):
        study.main(["--model", "tongue", "--tasks", "protrusion", study.TASKS[-1], "--out", str(tmp_path)])
    partial = json.loads((tmp_path / file.replace(".json", ".partial.json")).read_text())
    assert [r["task"] for r in partial[key]] == ["protrusion"] and partial["complete"] is False
    assert json.loads((tmp_path / file).read_text()) == {"the": "last complete run"}  # left as it was


def test_the_studies_take_every_model_and_task_their_code_builds(tmp_path, capsys):
    """What the command lines accept is what the studies run: the beam, a model file, the refined tongues
    where a study refines, every task a study's code sets up."""
    import argparse

    from problems import model_option

    for name in ("beam", "tongue", "artisynth"):
        assert model_option()(name) == name
    assert model_option(refined=True)("tongue-refined") == "tongue-refined"
    with pytest.raises(argparse.ArgumentTypeError, match="'tongue-refined' is not a model"):
        model_option()("tongue-refined")
    model_file = tmp_path / "mine.toml"
    model_file.write_text("")
    assert model_option()(str(model_file)) == str(model_file)
    # factor_reuse takes the beam and right lateral bending: only the count below is refused
    with pytest.raises(SystemExit):
        load_study("factor_reuse").main(["--models", "beam", "--tasks", "right-lateral-bending", "--steps", "0"])
    err = capsys.readouterr().err
    assert "--steps" in err and "--models" not in err.split("error:")[1] and "--tasks" not in err.split("error:")[1]


def test_the_paper_study_commits_no_path_of_its_machine(tmp_path):
    """The run summaries copied into results/paper name the data folder as the user does."""
    paper = load_study("paper")
    data = tmp_path / "data"
    data.mkdir()
    summary = {"provenance": {"task": {"data_dir": str(data), "files": [str(data), "tasks/a.txt"]}}, "n": 1}
    assert paper.redact(summary, str(data)) == {
        "provenance": {"task": {"data_dir": "$HYDROSTAT_ARTISYNTH_DIR",
                                "files": ["$HYDROSTAT_ARTISYNTH_DIR", "tasks/a.txt"]}}, "n": 1}
    root = __import__("pathlib").Path(__file__).resolve().parents[2] / "results" / "paper"
    for path in root.glob("*/*/summary.json"):
        assert '"data_dir": "/' not in path.read_text(), path
