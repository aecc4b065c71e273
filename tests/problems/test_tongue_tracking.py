"""The built-in tongue tracks the three reference movements with the default controller.

``hydrostat track TASK --model tongue`` in code: the built-in tongue with the
task's exciter set, its tip targets from :func:`problems.tasks.get_task`
(the 14 tip nodes translated rigidly by the ArtiSynth probes' mean
displacement, or SPEC §4's where the probes are absent) and the default
:class:`~hydrostat.control.controller.ControllerSettings`. The issue's bound is an
RMS tip error under 10 % of the peak target displacement; the model is
designed for under 8 % (measured 5.3 %, 5.3 %, 4.8 %), so a regression in
the anatomy shows here before it reaches users. The recruitment checks are
the paper's qualitative findings (SPEC §4), as rankings, not numbers.

The anatomy cases of tests/test_anatomy.py run here on the built-in tongue
too: whatever is changed to make tracking work must leave each muscle
moving the tongue the anatomical way.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from hydrostat.output.run import TrackingWarning, replay, track
from hydrostat.fe.step import Simulator
from problems.tasks import TASK_EXCITERS, get_task
from problems.tongue import tongue
from test_anatomy import TONGUE_CASES, _check, _response

TASKS = ("protrusion", "upward-bending", "left-lateral-bending")

#: the issue's bound on the RMS tip error, as a fraction of the peak target displacement
MAX_RMS = 0.10


@pytest.fixture(scope="module")
def runs():
    """task → (simulator, record) of a default tracking run on the built-in tongue."""
    out = {}
    for name in TASKS:
        model = tongue(exciters=TASK_EXCITERS[name])
        sim = Simulator(model)
        with warnings.catch_warnings():
            warnings.simplefilter("error", TrackingWarning)  # a warning would mean the targets were lost
            record = track(sim, get_task(name, model), progress=False, frames=False)
        out[name] = (sim, record)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", TASKS)
def test_default_controller_tracks_the_task_within_ten_percent(runs, name):
    _, rec = runs[name]
    assert rec.n_steps == 100  # the whole second, no step failed
    peak = rec.peak_displacement
    assert peak > 8e-3  # the task really moves the tip (8.5 mm protrusion … 29.5 mm upward bending)
    assert 0 < rec.rms_tip_error < MAX_RMS * peak, (name, rec.rms_tip_error / peak)
    A = np.asarray(rec.activations)
    assert A.shape == (100, len(rec.exciter_names))
    assert (A >= 0).all() and (A <= 1).all(), name
    assert rec.node_errors()[-1] < 0.2 * peak  # back near rest at the end


@pytest.mark.slow
@pytest.mark.parametrize("name", TASKS)
def test_replaying_the_activations_open_loop_reproduces_the_run(runs, name):
    sim, rec = runs[name]
    states = replay(sim.with_settings(), rec)
    assert len(states) == len(rec.positions)
    for state, x in zip(states, rec.positions):
        assert np.abs(state.x - x).max() < 1e-6


@pytest.mark.slow
def test_recruitment_follows_the_paper(runs):
    """Protrusion by the posterior genioglossus and the transverse, retractors quiet; upward
    bending mainly by the superior longitudinal; left lateral bending by the contralateral
    (right) genioglossus, transverse and vertical, helped on the left by the styloglossus
    and hyoglossus."""
    p = runs["protrusion"][1].peak_activation()
    top = sorted(p, key=lambda n: -p[n])
    assert {"GGP", "TRANS"} <= set(top[:2])
    assert p["GGP"] + p["GGM"] > 2 * p["GGA"]
    assert max(p["STY"], p["HG"]) < 0.5 * p["TRANS"]

    p = runs["upward-bending"][1].peak_activation()
    top = sorted(p, key=lambda n: -p[n])
    assert "SL" in top[:2] and p["SL"] > 0.1
    assert p["MH"] > 0.01 and p["GGM"] < 0.5 * p["SL"]

    p = runs["left-lateral-bending"][1].peak_activation()
    for base in ("TRANS", "VERT"):
        assert p[f"{base}_R"] > p[f"{base}_L"], base
    assert p["GGP_R"] + p["GGM_R"] > p["GGP_L"] + p["GGM_L"]
    for base in ("STY", "HG"):
        assert p[f"{base}_L"] > p[f"{base}_R"], base
    assert "TRANS_R" in sorted(p, key=lambda n: -p[n])[:2]


@pytest.fixture(scope="module")
def models():
    return {s: tongue(exciters=s) for s in ("bilateral", "unilateral")}


@pytest.mark.parametrize("exciter,exciters,quantity,sign", TONGUE_CASES)
def test_built_in_tongue_moves_the_way_anatomy_says(models, exciter, exciters, quantity, sign):
    r = _response(models[exciters], exciter, 0.1, 30)
    assert r["moved"] > 1e-3  # a tenth of full activation moves the tip by millimetres
    _check(r, quantity, sign, f"{exciter} → {quantity} {'+' if sign > 0 else '−'}")
