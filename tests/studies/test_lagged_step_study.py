"""studies/lagged_step.py on the beam: it writes what its README reads, and its comparisons are the right ones."""
import json

import numpy as np
import pytest

from conftest import load_study


def _study():
    return load_study("lagged_step")


@pytest.fixture(scope="module")
def beam_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lagged")
    results = _study().main(["--model", "beam", "--tasks", "protrusion", "--steps", "12", "--reps", "1",
                             "--out", str(out)])
    return out, results[0]


def test_writes_json_and_figure(beam_run):
    out, _ = beam_run
    data = json.loads((out / "lagged_step.json").read_text())
    case = data["cases"][0]
    assert case["steps"] == 12 and case["lagged_steps"] == 11  # every step but the first lagged
    for mode in ("current", "lagged"):
        assert set(case["phases_ms"][mode]) >= {"assembly", "factor", "h", "qp", "finish", "total"}
    assert (out / "lagged_step.png").stat().st_size > 10_000
    assert "machine" in data


def test_the_lag_is_far_below_the_steps_own_error_and_not_zero(beam_run):
    """The open-loop comparison is of different maps (the lag is not zero) and the lag is the smaller
    (the beam: ~1e-3 of the step's own error over 12 steps)."""
    _, r = beam_run
    o = r["open_loop"]
    assert 0 < o["lag_points"]["rms_m"] < 0.1 * o["own_points"]["rms_m"]
    assert 0 < o["lag_nodes"]["max_m"] < 0.1 * o["own_nodes"]["max_m"]


def test_the_activation_comparison_is_of_different_runs(beam_run):
    """Both activation differences are of different runs (neither is zero) and within the bounds."""
    _, r = beam_run
    assert r["exciters"] == len(_study()._model_and_task("beam", "protrusion", None)[0].exciter_names)
    a = r["activations"]
    assert 0 < a["lagged_vs_current"]["rms"] <= a["lagged_vs_current"]["max"] <= 1
    assert 0 < a["current_h_vs_half_h"]["rms"] <= a["current_h_vs_half_h"]["max"] <= 1
    assert 0 < a["peak_current"] <= 1


def test_the_replay_reproduces_the_controlled_run(beam_run):
    """The open-loop replay with the current matrix starts where the controller did and takes its steps: the
    replayed target points equal the controlled run's (so ``own`` and ``lag`` are about the controlled
    movement)."""
    study = _study()
    from hydrostat.fe.assembly import Discretisation
    from hydrostat.fe.step import StepSettings

    model, task = study._model_and_task("beam", "protrusion", None)
    disc = Discretisation(model)
    run = study._controlled(model, disc, task, "current", 6, lambda: None)
    _, points = study._replay(model, disc, run["a"], StepSettings(), 1, run["targets"], lambda: None)
    np.testing.assert_allclose(points, run["actual"], rtol=0, atol=1e-12)


def test_redraw_from_the_json(beam_run):
    out, _ = beam_run
    (out / "lagged_step.png").unlink()
    _study().main(["--redraw", "--out", str(out)])
    assert (out / "lagged_step.png").stat().st_size > 10_000


def test_an_unknown_model_or_missing_data_is_refused_by_the_command_line(capsys, monkeypatch):
    monkeypatch.delenv("HYDROSTAT_ARTISYNTH_DIR", raising=False)
    study = load_study("lagged_step")
    with pytest.raises(SystemExit) as e:
        study.main(["--model", "brain"])
    assert e.value.code == 2 and "invalid choice: 'brain'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        study.main(["--model", "artisynth", "--artisynth", ""])
    assert e.value.code == 2 and "needs the model's data" in capsys.readouterr().err
