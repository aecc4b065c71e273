"""studies/redundancy.py: which cases a selection of studies runs, and what the lesions are measured against
(the sweep itself is tests/test_sweep.py's; here it is replaced by one that answers every case at once)."""
import json

from conftest import load_study


def _fake_sweep(calls):
    def run_sweep(function, cases, out, label, **kw):
        calls.append((function, cases))
        recs = []
        for c in cases:
            intact = c["study"] == "criteria"
            recs.append({"status": "ok", "config": c, "result": {
                "rms_tip_error_m": 1e-3 if intact else 2e-3, "relative_error": 0.1, "peak_activation": {"GGP": 0.1}}})
        return recs
    return run_sweep


def test_lesions_alone_run_their_own_intact_reference_not_a_criteria_json_left_in_the_folder(tmp_path, monkeypatch):
    study = load_study("redundancy")
    calls = []
    monkeypatch.setattr(study, "run_sweep", _fake_sweep(calls))
    monkeypatch.setattr(study, "figures", lambda out: None)
    monkeypatch.setattr(study, "tables", lambda out, model, quick: None)
    (tmp_path / "criteria.json").write_text(json.dumps({"cases": [
        {"task": "protrusion", "criterion": "L2", "rms_tip_error_m": 5e-4}]}))  # another run's: ignored
    assert study.main(["--quick", "--serial", "--only", "lesions", "--out", str(tmp_path)]) == 0
    (function, cases), = calls
    intact = [c for c in cases if c["study"] == "criteria"]
    assert [(c["task"], c["criterion"]) for c in intact] == [("protrusion", "L2")]
    lesions = json.loads((tmp_path / "lesions.json").read_text())["cases"]
    bilateral = [x for x in lesions if not x["removed"].startswith(("all _", "none"))]
    assert bilateral and all(abs(x["error_increase"] - 1.0) < 1e-12 for x in bilateral)  # 2 mm against 1 mm


def test_the_intact_reference_is_the_criteria_studys_own_L2_case(tmp_path, monkeypatch):
    """With both studies selected the L2 case is run once, as a criteria case: the same config a later
    `--only lesions` asks for, so the sweep's cache answers it there."""
    study = load_study("redundancy")
    both, alone = [], []
    monkeypatch.setattr(study, "figures", lambda out: None)
    monkeypatch.setattr(study, "run_sweep", _fake_sweep(both))
    study.main(["--quick", "--serial", "--only", "criteria,lesions", "--out", str(tmp_path / "a")])
    monkeypatch.setattr(study, "run_sweep", _fake_sweep(alone))
    study.main(["--quick", "--serial", "--only", "lesions", "--out", str(tmp_path / "b")])
    l2 = [c for c in both[0][1] if c.get("criterion") == "L2"]
    assert len(l2) == 1 and l2[0] in alone[0][1]
