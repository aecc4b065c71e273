"""The CLI on files: export a model, show it, track a marker task from a task file."""
from __future__ import annotations

import json

import numpy as np

from hydrostat.cli import main
from problems import get_model
from problems.tasks import get_task


def test_export_show_and_track_a_task_file(tmp_path, capsys):
    model_file = tmp_path / "beam.toml"
    assert main(["export", "beam", str(model_file)]) == 0
    assert main(["show", str(model_file)]) == 0
    assert "exciters (7)" in capsys.readouterr().out
    beam = get_model(str(model_file))
    task = get_task("upward-bending", beam)
    t = np.arange(0.0, 1.0 + 1e-9, 1 / 250)
    tip = task.nodes[:3]
    pos = task.position(t)[:, :3]
    head = "time," + ",".join(f"n{n}.{c} [mm]" for n in tip for c in "xyz")
    rows = [head] + [",".join([f"{s:.4f}"] + [repr(float(v)) for v in 1e3 * p.ravel()]) for s, p in zip(t, pos)]
    (tmp_path / "ema.csv").write_text("\n".join(rows) + "\n")
    markers = "".join(f'\n[[marker]]\nname = "n{n}"\nnode = {int(n)}\n' for n in tip)
    (tmp_path / "task.toml").write_text(f'name = "ema"\nmodel = "beam.toml"\nunit = "mm"\n'
                                        f'trajectories = "ema.csv"\n{markers}')
    out = tmp_path / "run"
    rc = main(["track", "--task", str(tmp_path / "task.toml"), "--steps", "5", "--out", str(out), "--quiet",
               "--no-frames", "--no-animation"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["task"] == "ema" and summary["targets"][0] == f"n{tip[0]}.x"
    assert summary["settings"]["model_spec"].endswith("beam.toml")
    assert (out / "tracking.csv").read_text().splitlines()[0].startswith("time,error_m,solver,target_n")
    # a task-file run replays (only the model is compared: a replay does not read the task)
    assert main(["replay", str(out), "--quiet"]) == 0
    assert json.loads((out / "replay.json").read_text())["max_deviation_m"] < 1e-9
    # a positional task beside --task is refused, not silently dropped
    assert main(["track", "protrusion", "--task", str(tmp_path / "task.toml"), "--steps", "1", "--quiet",
                 "--out", str(tmp_path / "two")]) == 2
    assert "two tasks given" in capsys.readouterr().err
    # the named tasks still run on a model file
    assert main(["track", "protrusion", "--model", str(model_file), "--steps", "2", "--out", str(tmp_path / "p"),
                 "--quiet", "--no-frames", "--no-figures"]) == 0


def test_a_run_resumes_on_its_model_file_moved_and_refuses_another(tmp_path, capsys):
    """The spec locates the model; the content hashes decide whether it is the run's. A moved folder (or a
    record that kept a relative path) resumes and the record takes the new location; a changed file is
    refused."""
    from hydrostat.output.run import RunRecord

    first, moved = tmp_path / "first", tmp_path / "moved"
    first.mkdir()
    assert main(["export", "beam", str(first / "beam.toml")]) == 0
    out = tmp_path / "run"
    run = ["track", "protrusion", "--quiet", "--no-frames", "--no-figures", "--out", str(out)]
    assert main(run + ["--model", str(first / "beam.toml"), "--steps", "3"]) == 0
    first.rename(moved)
    assert main(run + ["--model", str(moved / "beam.toml"), "--steps", "5", "--resume"]) == 0
    r = RunRecord.load(out)
    assert r.n_steps == 5
    assert r.settings["provenance"]["model_spec"] == str((moved / "beam.toml").resolve())
    assert r.settings["model_spec"] == str((moved / "beam.toml").resolve())
    assert any("the run recorded" in line and "first" in line for line in r.log)
    assert main(["replay", str(out), "--quiet"]) == 0  # the replay finds the model where the record says
    # another model at the run's own path: its content differs, so it is refused whatever the path
    text = (moved / "beam.toml").read_text()
    assert "density = 1040.0" in text
    (moved / "beam.toml").write_text(text.replace("density = 1040.0", "density = 1100.0"))
    assert main(run + ["--model", str(moved / "beam.toml"), "--steps", "6", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and "differs" in err
