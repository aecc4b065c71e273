"""studies/target_response.py on the beam: it writes what its README reads, and compares two runs that differ."""
import json
import re

import pytest

from conftest import load_study


@pytest.fixture(scope="module")
def beam_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("target_response")
    results = load_study("target_response").main(["--model", "beam", "--tasks", "protrusion", "--steps", "5",
                                                   "--reps", "2", "--points", "1", "2", "--out", str(out)])
    return out, results[0]


def test_writes_json_and_figure(beam_run):
    out, r = beam_run
    data = json.loads((out / "target_response.json").read_text())
    assert "machine" in data and data["tasks"][0]["task"] == "protrusion"
    assert [c["target_rows"] for c in r["cases"]] == [3, 6]
    for c in r["cases"]:
        for m in ("direct", "adjoint"):
            assert set(c["phases_ms"][m]) >= {"assembly", "factor", "h", "qp", "finish", "total"}
            assert len(c["total_ms_runs"][m]) == 2
    assert (out / "target_response.png").stat().st_size > 10_000


def test_the_methods_are_compared_on_runs_that_move_and_agree(beam_run):
    """The two responses agree to the unrefined responses' accuracy: activations to 1e-6 of their peak (the
    runs move: the comparison is not between two rests)."""
    _, r = beam_run
    for c in r["cases"]:
        d = c["adjoint_vs_direct"]
        assert c["auto"] == "direct"  # the beam's 7 activations: 3 rows is not few enough (k ≤ m − 8)
        assert d["activation_peak"] > 1e-4  # (measured 2e-3 after 5 steps)
        assert 0 <= d["activation_max"] < 1e-6 * d["activation_peak"]


@pytest.mark.parametrize("argv, message", [
    (["--points", "0"], r"argument --points: '0': must be an integer ≥ 1"),
    (["--points", "2", "2"], r"argument --points: 2 is given twice"),
    (["--steps", "2"], r"argument --steps: '2': must be an integer ≥ 3"),
    (["--reps", "x"], r"argument --reps: 'x': must be an integer"),
    (["--tasks", "protrusion", "protrusion"], r"argument --tasks: 'protrusion' is given twice")])
def test_bad_counts_are_refused_by_name(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        load_study("target_response").main(["--model", "beam"] + argv)
    assert e.value.code == 2 and re.search(message, capsys.readouterr().err)


def test_more_points_than_the_task_has_are_refused_when_asked_for():
    """A count a user gives above the task's target nodes is refused (it was capped silently); the
    defaults, made for the ArtiSynth tongue's 14 tip nodes, are capped on a smaller task."""
    from hydrostat.validate import ParameterError

    with pytest.raises(ParameterError, match=r"--points = 999 .* task protrusion on beam has \d+ target nodes"):
        load_study("target_response").run_task("beam", "protrusion", None, [1, 999], 3, 1, "current", cap=False)
