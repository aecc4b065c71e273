"""studies/live_drag.py: the drag's path and the delay estimate against closed forms, and a short run on the
built-in tongue that writes what its README reads."""
import json
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import load_study


def test_the_drag_goes_once_round_the_circle_from_rest_forward_and_up_first_and_holds():
    from problems.tasks import drag_path

    rest, r, period = np.array([0.06, 0.001, 0.09]), 5e-3, 2.0
    for forward in (-1.0, 1.0):
        path = drag_path(rest, r, period, forward)
        np.testing.assert_allclose(path(0.0), rest, rtol=0, atol=1e-17)
        np.testing.assert_allclose(path(period / 2), rest + [0, 0, 2 * r], rtol=0, atol=1e-16)
        np.testing.assert_allclose(path(period / 4), rest + [forward * r, 0, r], rtol=0, atol=1e-16)
        centre = rest + [0, 0, r]
        radii = [np.linalg.norm(path(t) - centre) for t in np.linspace(0, period, 37)]
        np.testing.assert_allclose(radii, r, rtol=1e-12)
        np.testing.assert_allclose(path(period + 0.3), rest, rtol=0, atol=1e-16)


def test_forward_points_to_the_tip():
    """On the tongues the tip is at small x, so forward is −x (problems/tasks.py's axes)."""
    from problems.tasks import drag_setup

    model, task, node, forward = drag_setup("tongue")
    assert forward == -1.0 and node in set(np.asarray(task.nodes).tolist())
    assert len(model.exciter_names) == 22


def test_the_delay_is_the_signed_shift_that_matches_the_paths():
    study = load_study("live_drag")
    t = np.arange(120) * 0.01
    hand = np.stack([np.sin(3 * t), np.zeros_like(t), np.cos(2 * t)], axis=1)
    actual = np.vstack([np.repeat(hand[:1], 4, axis=0), hand[:-4]])  # the same path, 4 steps later
    assert study.delay(hand, actual, most=10) == 4
    assert study.delay(hand, hand, most=10) == 0
    ahead = np.vstack([hand[3:], np.repeat(hand[-1:], 3, axis=0)])  # the same path, 3 steps earlier
    assert study.delay(hand, ahead, most=10) == -3


def test_the_study_refuses_a_velocity_window_shorter_than_two_steps():
    from hydrostat.errors import HydrostatError

    with pytest.raises(HydrostatError, match="--velocity-window"):
        load_study("live_drag").main(["--model", "tongue", "--velocity-window", "15"])


def test_the_tip_node_is_the_task_node_nearest_their_centroid():
    from problems.tasks import tip_node

    x = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0.9, 0.2, 0], [5, 5, 5]])
    # centroid (0.975, 0.05, 0): node 1 at 0.056, node 3 at 0.168; node 4 is not a task node
    assert tip_node(SimpleNamespace(nodes=[0, 1, 2, 3]), x) == 1


@pytest.fixture(scope="module")
def tongue_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("live_drag")
    result = load_study("live_drag").main(["--model", "tongue", "--period", "0.1", "--radius", "2",
                                           "--out", str(out)])
    return out, result


def test_a_short_drag_writes_its_json_and_figure(tongue_run):
    out, result = tongue_run
    data = json.loads((out / "live_drag.json").read_text())
    assert data["response"] == "adjoint"  # one point, 22 activations: k = 3 ≤ m − 8
    assert data["activations"] == 22 and "machine" in data
    paced = data["paced"]
    for key in ("compute_ms_median", "compute_ms_p95", "late_step_share", "wall_over_simulated", "moves"):
        assert key in paced
    assert paced["moves"] > 0 and paced["steps"] >= 2
    assert data["scheduled"]["steps"] == 13  # 1.25 × 0.1 s at h = 10 ms
    # each way of moving also with the target's velocity estimated over the default 100 ms
    assert data["velocity_window_s"] == pytest.approx(0.1, rel=1e-15)
    assert data["scheduled_velocity"]["steps"] == 13 and data["paced_velocity"]["moves"] > 0
    assert (out / "live_drag.png").stat().st_size > 10_000


def test_the_scheduled_run_is_scored_against_the_hand_at_each_steps_end_and_moves_the_tip(tongue_run):
    """The tip after step k is compared with the hand at t_{k+1} = (k + 1) h, exactly the path there, and the
    tip leaves rest towards it (the run is a real controlled run, not a rest)."""
    _, result = tongue_run
    run, h = result["scheduled"], result["h_s"]
    expected = np.array([result["path"]((k + 1) * h) for k in range(len(run["_hand"]))])
    np.testing.assert_array_equal(run["_hand"], expected)
    np.testing.assert_allclose(run["_t"], h * np.arange(1, len(expected) + 1), rtol=1e-12)
    d = np.linalg.norm(run["_actual"] - run["_hand"], axis=1)
    assert run["rms_error_m"] == pytest.approx(np.sqrt(np.mean(d ** 2)), rel=1e-12)
    moved = np.linalg.norm(run["_actual"][-1] - result["path"](0.0))
    assert moved > 0.1 * result["radius_m"]
    # the same hand with the velocity estimated: the same targets, a tip led by more than rounding
    led = result["scheduled_velocity"]
    np.testing.assert_array_equal(led["_hand"], run["_hand"])
    assert np.abs(led["_actual"] - run["_actual"]).max() > 1e-3 * result["radius_m"]


@pytest.mark.parametrize("period, helps", [(0.6, True), (0.1, False)])
def test_the_velocity_estimate_helps_a_slow_drag_and_hurts_a_fast_turn(period, helps):
    """The scheduled drag of a 2 mm circle on the built-in tongue, with and without the 100 ms velocity
    estimate (results/live_drag/README.md's table): at T = 0.6 s the tip follows closer (0.46 against
    0.83 mm RMS) and trails by fewer steps; at T = 0.1 s the estimate, the velocity of ~50 ms ago, points
    backwards and the tip follows worse (3.20 against 2.08 mm)."""
    from problems.tasks import drag_path, drag_setup

    study = load_study("live_drag")
    model, _, node, forward = drag_setup("tongue", None)
    path = drag_path(model.mesh.nodes[node], 2e-3, period, forward)
    steps = int(np.ceil(1.25 * period / 0.01 - 1e-9))
    bar = SimpleNamespace(update=lambda: None)
    alone = study.run_scheduled(model, node, path, steps, bar)
    led = study.run_scheduled(model, node, path, steps, bar, window=0.1)
    if helps:
        assert led["rms_error_m"] < 0.7 * alone["rms_error_m"]
        assert led["delay_steps"] < alone["delay_steps"]
    else:
        assert led["rms_error_m"] > 1.3 * alone["rms_error_m"]


def test_the_speed_table_moves_the_target_as_a_mouse_would_and_tabulates_every_window():
    """A 60 Hz mouse on a 0.1 mm grid: each step tracks the hand at the mouse's last event before the
    previous step ended, rounded to the grid; the table has one row per period and input, a cell per
    window, as the README shows it."""
    from problems.tasks import drag_path, drag_setup

    study = load_study("live_drag")
    model, _, node, forward = drag_setup("tongue", None)
    path = drag_path(model.mesh.nodes[node], 2e-3, 0.1, forward)
    bar = SimpleNamespace(update=lambda: None)
    run = study.run_scheduled(model, node, path, 6, bar, mouse_hz=60.0, pixel_m=1e-4)
    rest = model.mesh.nodes[node]
    np.testing.assert_array_equal(run["_target"][0], rest)  # the first step: the target where the tip rests
    for k in range(1, 6):  # step k tracks where the mouse was at its last event before step k − 1 ended
        event = np.floor(k * 0.01 * 60.0 + 1e-9) / 60.0
        np.testing.assert_allclose(run["_target"][k], np.round(np.asarray(path(event)) / 1e-4) * 1e-4,
                                   rtol=0, atol=1e-15)
    rows = study.speed_table(model, node, forward, 2e-3, periods=(0.1,), windows=(None, 0.1))
    assert [r["input"] for r in rows] == ["clean", "mouse"]
    assert all(len(r["rms_error_m"]) == len(r["delay_steps"]) == 2 for r in rows)
    # the clean row is the plain scheduled drag
    clean = study.run_scheduled(model, node, path, 13, bar)
    assert rows[0]["rms_error_m"][0] == pytest.approx(clean["rms_error_m"], rel=1e-9)
    table = study.speed_markdown(rows).splitlines()
    assert table[0] == "| T (tip speed) | input | feedback only | W = 100 ms |"
    assert table[2].startswith("| 0.1 s (126 mm/s) | clean | ") and len(table) == 4
