import json

import numpy as np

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
