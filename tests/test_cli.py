import json

import numpy as np
import pytest

from hydrostat.cli import main


def test_simulate_writes_trajectory_and_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--steps", "3", "--quiet", "--out", str(out), "--activate", "UL_L=0.5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["status"] == "finished"
    assert summary["activation"]["UL_L"] == 0.5
    data = np.load(out / "trajectory.npz")
    assert data["x"].shape[0] == 4 and np.isfinite(data["x"]).all()


def test_unknown_exciter_and_model_name_list_the_valid_ones(tmp_path, capsys):
    assert main(["simulate", "--steps", "1", "--quiet", "--out", str(tmp_path), "--activate", "GGX"]) == 2
    assert "UL_L, UL_R" in capsys.readouterr().err
    assert main(["show", "nosuchmodel"]) == 2
    assert "choose one of: beam" in capsys.readouterr().err


def test_track_and_replay_on_the_beam(tmp_path, capsys):
    """The CLI's main job end to end on the smallest model: a run directory with
    the documented files, then an open-loop replay that reproduces it."""
    out = tmp_path / "run"
    assert main(["track", "upward-bending", "--model", "beam", "--steps", "8", "--quiet", "--out", str(out),
                 "--no-animation"]) == 0
    text = capsys.readouterr().out
    assert "RMS tip error" in text and "peak activation" in text
    for f in ("activations.csv", "tracking.csv", "summary.json", "trajectory.npz", "frames.pvd"):
        assert (out / f).is_file(), f
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 8 and summary["settings"]["model_spec"] == "beam"
    assert main(["replay", str(out), "--quiet"]) == 0
    assert json.loads((out / "replay.json").read_text())["max_deviation_m"] < 1e-6


@pytest.mark.filterwarnings("ignore::hydrostat.output.run.TrackingWarning")  # a few steps lag
@pytest.mark.parametrize("option, value, key, bad", [
    ("--integrator", "implicit", "integrator", "rk4"),
    ("--step-matrix", "lagged", "step_matrix", "previous"),  # the previous step's matrix (hydrostat.fe.lagged)
    ("--constraint-predictor", "none", "constraint_predictor", "linear"),
])
def test_track_records_the_step_it_ran_on_and_replays_on_it(option, value, key, bad, tmp_path, capsys):
    """The step option reaches the simulator, the record names it, and `replay` (which rebuilds the step
    settings from the record) reproduces the run on that map; an unknown value is refused."""
    out = tmp_path / "run"
    assert main(["track", "upward-bending", "--model", "beam", "--steps", "5", "--quiet", "--out", str(out),
                 "--no-figures", "--no-frames", option, value]) == 0
    assert json.loads((out / "summary.json").read_text())["settings"]["step"][key] == value
    assert main(["replay", str(out), "--quiet"]) == 0
    assert json.loads((out / "replay.json").read_text())["max_deviation_m"] < 1e-9
    with pytest.raises(SystemExit) as e:
        main(["track", "upward-bending", "--model", "beam", option, bad])
    assert e.value.code == 2 and f"invalid choice: '{bad}'" in capsys.readouterr().err


def test_track_profile_prints_the_phase_medians(tmp_path, capsys):
    """--profile prints the per-phase medians the benchmark reports, from the run's own timings."""
    from hydrostat.output.run import RunRecord
    from hydrostat.control.timing import LABELS, PHASES

    out = tmp_path / "run"
    assert main(["track", "protrusion", "--model", "beam", "--steps", "4", "--quiet", "--out", str(out),
                 "--no-figures", "--no-frames", "--profile"]) == 0
    text = capsys.readouterr().out
    assert "per-step phases over 3 steps" in text
    medians = RunRecord.load(out).median_timings()
    for phase in (*PHASES, "total"):
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(LABELS[phase]))
        assert float(line[len(LABELS[phase]) + 2:].split()[0]) == pytest.approx(medians[phase], abs=0.006)
    # the phases partition each step (medians are not additive, so compare step by step)
    for t in RunRecord.load(out).timings[1:]:
        assert t["total"] >= sum(t.get(p, 0.0) for p in PHASES) * 0.999
    # and how the step matrix was factorised (with PARDISO: the ordering kept and its operation count)
    solver_line = next(ln for ln in text.splitlines() if ln.startswith("step matrix solver: "))
    from hydrostat.fe import linsolve

    if "pardiso" in linsolve.available():
        assert "PARDISO" in solver_line and "ordering: " in solver_line and "Mflop" in solver_line
    # and which target response the run took (the beam's tip face, 25 nodes: the direct one)
    response_line = next(ln for ln in text.splitlines() if ln.startswith("target response: "))
    k = len(RunRecord.load(out).target_labels)
    assert k == 75 and response_line == \
        f"target response: direct (k = {k} target rows, m = 7 activations: 7 + 1 columns)"


def test_track_unknown_task_lists_the_valid_ones(capsys):
    assert main(["track", "swallow", "--model", "beam"]) == 2
    assert "protrusion, upward-bending" in capsys.readouterr().err


def test_show_prints_the_summary_and_writes_picture_and_vtu(tmp_path, capsys):
    png, vtu = tmp_path / "beam.png", tmp_path / "beam.vtu"
    assert main(["show", "beam", "--png", str(png), "--vtu", str(vtu)]) == 0
    text = capsys.readouterr().out
    assert "| hexahedra |" in text and "UL_L" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import meshio

    mesh = meshio.read(vtu)
    assert {c.type for c in mesh.cells} == {"hexahedron", "line"}


def test_track_sto_writes_the_activations_in_opensim_storage_format(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["track", "upward-bending", "--model", "beam", "--steps", "3", "--quiet", "--out", str(out),
                 "--no-figures", "--no-frames", "--sto"]) == 0
    lines = (out / "activations.sto").read_text().splitlines()
    end = lines.index("endheader")
    header = dict(line.split("=") for line in lines[1:end])
    assert header == {"version": "1", "nRows": "3", "nColumns": str(len(lines[end + 1].split("\t"))),
                      "inDegrees": "no"}
    sto = np.array([[float(v) for v in row.split("\t")] for row in lines[end + 2:]])
    csv = np.genfromtxt(out / "activations.csv", delimiter=",", names=True)
    assert lines[end + 1].split("\t") == list(csv.dtype.names)
    assert np.array_equal(sto, np.column_stack([csv[n] for n in csv.dtype.names]))


@pytest.mark.filterwarnings("ignore::hydrostat.output.run.TrackingWarning")
def test_track_records_the_target_response_and_refuses_an_adjoint_horizon(tmp_path, capsys):
    """--target-response reaches the controller and the record says which response the run took; with
    --horizon the adjoint response is refused before the model is built."""
    out = tmp_path / "run"
    assert main(["track", "upward-bending", "--model", "beam", "--steps", "3", "--quiet", "--out", str(out),
                 "--no-figures", "--no-frames", "--target-response", "adjoint", "--profile"]) == 0
    assert "target response: adjoint (k = 75 target rows, m = 7 activations: 75 + 1 columns, then the step's)" \
        in capsys.readouterr().out
    settings = json.loads((out / "summary.json").read_text())["settings"]
    assert settings["controller"]["target_response"] == "adjoint"
    assert settings["method"]["target_response"] == "adjoint"
    assert main(["track", "upward-bending", "--model", "beam", "--steps", "3", "--quiet", "--out",
                 str(tmp_path / "h"), "--horizon", "3", "--target-response", "adjoint"]) == 2
    assert "--target-response direct" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["track", "upward-bending", "--model", "beam", "--target-response", "transpose"])
    assert e.value.code == 2 and "invalid choice: 'transpose'" in capsys.readouterr().err


def test_live_leads_the_tip_by_the_targets_velocity_on_the_simulated_clock_unless_told_not_to(capsys, monkeypatch):
    """By default the dragged target's velocity is estimated over 100 ms and given to the controller, its
    moves stamped with the simulated time (so a scripted drag's do not depend on the machine);
    --velocity-window 0 leaves the feedback alone, and a negative window is refused by name."""
    import matplotlib

    import hydrostat.control.live as live

    monkeypatch.setattr(matplotlib, "get_backend", lambda: "agg")
    made = []
    original = live.point_controller

    def recording(*a, **kw):
        made.append(original(*a, **kw))
        return made[-1]

    monkeypatch.setattr(live, "point_controller", recording)
    assert main(["live", "--model", "beam", "--frames", "3"]) == 0
    controller, reference = made[-1]
    assert reference.velocity_window == pytest.approx(0.1, rel=1e-15)
    assert controller.reference_velocity == reference.velocity
    assert reference.clock() == controller.sim.state.t > 0  # (moves stamped with the simulated time)
    assert np.linalg.norm(reference.velocity()) > 0  # the circle has started
    assert main(["live", "--model", "beam", "--frames", "2", "--velocity-window", "0"]) == 0
    controller, reference = made[-1]
    assert reference.velocity_window is None and controller.reference_velocity is None
    capsys.readouterr()
    assert main(["live", "--model", "beam", "--frames", "1", "--velocity-window", "-5"]) == 2
    assert "--velocity-window" in capsys.readouterr().err
    assert main(["live", "--model", "beam", "--frames", "1", "--velocity-window", "15"]) == 2  # one step's moves
    assert "at least two steps, 20 ms" in capsys.readouterr().err


def test_live_runs_a_scripted_drag_without_a_window_and_refuses_what_it_cannot_do(tmp_path, capsys, monkeypatch):
    """--frames runs the drag and --save writes its last frame; without a display and without --frames the
    command says what to do instead; --save alone, a bad --save path and a node outside the mesh are refused."""
    import matplotlib

    monkeypatch.setattr(matplotlib, "get_backend", lambda: "agg")  # no display, whatever this machine has
    png = tmp_path / "live.png"
    assert main(["live", "--model", "beam", "--frames", "2", "--save", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert "steps to t =" in capsys.readouterr().out
    assert main(["live", "--model", "beam"]) == 2
    assert "--frames N --save FILE.png" in capsys.readouterr().err
    assert main(["live", "--model", "beam", "--save", str(png)]) == 2
    assert "give --frames N" in capsys.readouterr().err
    assert main(["live", "--model", "beam", "--frames", "1", "--node", "100000"]) == 2
    assert "is not a node of" in capsys.readouterr().err
    assert main(["live", "--model", "beam", "--frames", "1", "--save", str(tmp_path / "no" / "x.png")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["live", "--model", "beam", "--frames", "1", "--save", str(tmp_path / "x.gif")]) == 2
    assert ".png, .pdf or .svg" in capsys.readouterr().err
    assert main(["live", "--model", "beam", "--frames", "0"]) == 2


def test_sweep_runs_a_studys_own_main_with_its_options(tmp_path, monkeypatch, capsys):
    """``hydrostat sweep NAME …`` calls the study's own main(argv): its exit status, or 0 for a study that
    returns its results; a study without a main of its own (one that imports hydrostat.cli's) is refused,
    not run as another command."""
    from hydrostat.cli import main as cli

    studies = tmp_path / "studies"
    studies.mkdir()
    (studies / "returns_rows.py").write_text("def main(argv=None):\n    return [{'argv': argv}]\n")
    (studies / "exits_three.py").write_text("def main(argv=None):\n    return 3 if argv == ['--x'] else 0\n")
    (studies / "borrowed.py").write_text("from hydrostat.cli import main\n")
    monkeypatch.chdir(tmp_path)
    assert cli(["sweep", "returns_rows", "--quick"]) == 0
    assert cli(["sweep", "exits_three", "--x"]) == 3
    assert cli(["sweep", "borrowed", "show", "beam"]) == 2
    assert "has no main(argv) of its own" in capsys.readouterr().err
