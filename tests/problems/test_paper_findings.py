"""The qualitative findings of Stavness et al. 2012 (SPEC §4) on the ArtiSynth tongue.

Each reference movement is tracked with the default controller; the peak
activations must rank the muscle groups the way the paper reports. Rankings,
not numbers: the paper's absolute values depend on weights it does not state.
"""
import warnings

import numpy as np
import pytest

from hydrostat.output.run import track
from hydrostat.fe.step import Simulator
from problems.artisynth import load_artisynth
from problems.tasks import TASK_EXCITERS, get_task

pytestmark = [pytest.mark.artisynth, pytest.mark.slow]


@pytest.fixture(scope="module")
def runs(data_dir):
    out = {}
    for name in ("protrusion", "upward-bending", "left-lateral-bending"):
        model = load_artisynth(data_dir, TASK_EXCITERS[name])
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a tracking warning would mean the targets were not followed
            out[name] = track(Simulator(model), get_task(name, model, data_dir), progress=False, frames=False)
    return out


def _rank(peaks: dict, names) -> list[str]:
    return sorted(names, key=lambda n: -peaks[n])


def test_tracking_errors_are_small_but_not_zero(runs):
    """At the default weight the paper-like recruitment costs some accuracy:
    protrusion 9.5 % RMS (3.7 % at w_a = 1e-3, results/weights/), the bendings 2–3 %."""
    for name, rec in runs.items():
        assert 0 < rec.rms_tip_error < 0.12 * rec.peak_displacement, name


def test_protrusion_uses_genioglossus_and_the_intrinsic_muscles(runs):
    p = runs["protrusion"].peak_activation()
    top3 = _rank(p, p)[:3]
    assert "TRANS" in top3 and "GGM" in top3
    # posterior and middle genioglossus over the anterior part, which would pull the front down
    assert p["GGM"] + p["GGP"] > 2 * p["GGA"]
    # vertical and mylohyoid take part (the paper: moderately)
    assert p["VERT"] > 0.01 and p["MH"] > 0.01
    # the retractors stay quiet
    assert max(p["STY"], p["HG"]) < 0.5 * p["TRANS"]


def test_upward_bending_is_mainly_superior_longitudinal(runs):
    p = runs["upward-bending"].peak_activation()
    assert _rank(p, p)[0] == "SL"
    assert p["TRANS"] > 0.05 and p["MH"] > 0.05  # also transverse and mylohyoid
    assert p["GGM"] < 0.5 * p["SL"]  # a little middle genioglossus at most


def test_left_lateral_bending_recruits_the_contralateral_genioglossus_and_intrinsics(runs):
    p = runs["left-lateral-bending"].peak_activation()
    for base in ("GGP", "GGM", "TRANS", "VERT"):  # right side (contralateral)
        assert p[f"{base}_R"] > p[f"{base}_L"], base
    for base in ("STY", "SL", "HG"):  # left side (ipsilateral)
        assert p[f"{base}_L"] > p[f"{base}_R"], base
    assert _rank(p, p)[0] == "TRANS_R"


def test_activations_stay_in_bounds_and_vary_smoothly(runs):
    for name, rec in runs.items():
        A = np.asarray(rec.activations)
        assert (A >= 0).all() and (A <= 1).all(), name
        # no bang-bang chatter: the largest step-to-step change is a small part of the range
        assert np.abs(np.diff(A, axis=0)).max() < 0.1, name
