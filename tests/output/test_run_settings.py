"""hydrostat.output.run: resuming compares settings key by key; keys added later are filled in for older runs."""
from types import SimpleNamespace

import pytest

from hydrostat.errors import HydrostatError
from hydrostat.output.run import ADDED_SETTINGS, _compare_settings


def _record(settings):
    return SimpleNamespace(settings=settings, task="protrusion", model="beam", n_steps=4, log=[])


def _now(response="auto", taken="direct", method="local"):
    return {"controller": {"w_a": 0.3, "target_response": response},
            "method": {"method": method, **({"target_response": taken} if method == "local" else {})}}


def test_a_run_recorded_before_the_target_response_setting_resumes_as_the_direct_response():
    older = {"controller": {"w_a": 0.3}, "method": {"method": "local"}}
    _compare_settings(_record(older), _now(), override=False)  # auto, which takes the direct response here
    with pytest.raises(HydrostatError, match="method.target_response: run \"direct\", now \"adjoint\""):
        _compare_settings(_record(older), _now(taken="adjoint"), override=False)
    horizon = {"controller": {"w_a": 0.3}, "method": {"method": "horizon"}}
    _compare_settings(_record(horizon), _now(method="horizon"), override=False)  # (no such key for a horizon)


def test_a_change_of_the_setting_itself_is_still_refused():
    stored = _now(response="direct")
    with pytest.raises(HydrostatError, match="controller.target_response"):
        _compare_settings(_record(stored), _now(response="adjoint", taken="adjoint"), override=False)
    assert {(section, key) for section, key, _, _ in ADDED_SETTINGS} >= {("controller", "target_response")}
