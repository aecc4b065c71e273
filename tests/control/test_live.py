"""Interactive tracking (hydrostat.control.live): targets moved from outside the run, steps paced by the clock."""
import threading

import numpy as np
import pytest

from hydrostat.control.controller import ControllerSettings, TrackingController
from hydrostat.control.live import MovableTargets, PacedRun, PacedStep, pacing_summary
from hydrostat.control.targets import Targets
from hydrostat.errors import HydrostatError, SimulationError
from hydrostat.fe.step import Simulator
from problems.beam import beam
from conftest import beam_tip_centre

#: the beam's muscles and its one target point want a small regulariser (as tests/control/test_controller.py)
BEAM = ControllerSettings(w_a=1e-5)


@pytest.fixture(scope="module")
def beam_model():
    return beam(longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)


def _controller(model, targets=None):
    sim = Simulator(model)
    targets = targets or Targets.of_nodes([beam_tip_centre(model)])
    reference = MovableTargets(targets, sim.state.x)
    return TrackingController(sim, targets, reference, settings=BEAM), reference


def test_moved_rows_take_the_direction_times_the_position_from_any_thread(beam_model):
    """A point's rows become direction · position (exactly), by index or name; the other points keep theirs;
    a move made from a second thread is read back."""
    x = beam_model.mesh.nodes
    tip = beam_model.node_sets["tip"][:2]
    d = np.array([[1.0, 2.0, 2.0]]) / 3.0
    targets = Targets.along(np.concatenate([tip, tip[:1]]), np.vstack([d, [[0, 0, 1]], [[1, 0, 0]]]))
    targets = Targets(targets.nodes, targets.directions, ("a.d", "b.d", "a.e"))
    reference = MovableTargets(targets, x)
    np.testing.assert_array_equal(reference(0.0), targets.measure(x))
    p = np.array([0.11, -0.02, 0.04])
    reference.move_point("a", p)
    values = reference(123.0)  # any time: a moved target has no schedule
    assert values[0] == pytest.approx(targets.directions[0] @ p, rel=1e-14) and values[2] == p[0]
    assert values[1] == targets.measure(x)[1]
    reference.move_point(1, p)
    assert reference(0.0)[1] == p[2] and reference.moves == 2
    wanted = np.array([1.0, 2.0, 3.0])
    worker = threading.Thread(target=reference.move, args=(wanted,))
    worker.start()
    worker.join()
    np.testing.assert_array_equal(reference(0.0), wanted)
    reference(0.0)[0] = 99.0  # a copy: the caller cannot change the target
    assert reference(0.0)[0] == 1.0


def test_bad_moves_are_refused_by_name(beam_model):
    targets = Targets.of_nodes([beam_tip_centre(beam_model)])
    reference = MovableTargets(targets, beam_model.mesh.nodes)
    with pytest.raises(HydrostatError, match=r"no target point named 'tip'.*the points are"):
        reference.move_point("tip", [0, 0, 0])
    with pytest.raises(HydrostatError, match="target point"):
        reference.move_point(1, [0, 0, 0])
    with pytest.raises(HydrostatError, match=r"position of target point 0\[1\]"):
        reference.move_point(0, [0.0, np.nan, 0.0])
    with pytest.raises(HydrostatError, match=r"shape \(3,\)"):
        reference.move([0.0, 0.0])
    assert reference.moves == 0


@pytest.mark.parametrize("x, said", [(np.zeros((3, 3)), "3 nodes"), (np.zeros(6), r"shape \(6,\)"),
                                     (np.full((200, 3), np.nan), "finite")])
def test_start_positions_that_are_not_the_models_are_refused(beam_model, x, said):
    targets = Targets.of_nodes([beam_tip_centre(beam_model)])
    with pytest.raises(HydrostatError, match=said):
        MovableTargets(targets, x)


def test_a_move_reaches_the_next_step_and_the_point_follows_it(beam_model):
    """A target moved after step 2 is what step 3 tracks (the controller reads it afresh each step), and the
    tip, held still until then, moves to within a fifth of the 2 mm by step 40 (τ = 50 ms = 5 steps),
    monotonically closer on the way."""
    controller, reference = _controller(beam_model)
    rest = reference(0.0)
    moved = rest + np.array([0.0, 0.0, 2e-3])

    def drag(step: PacedStep):
        if step.index == 2:
            reference.move(moved)

    log = PacedRun(controller, clock=lambda: 0.0, sleep=lambda s: None).run(40, on_step=drag)
    for step in log[:3]:
        np.testing.assert_array_equal(step.target, rest)
        assert np.abs(step.actual - rest).max() < 1e-6
    for step in log[3:]:
        np.testing.assert_array_equal(step.target, moved)
    distance = np.array([np.linalg.norm(s.actual - moved) for s in log[3:]])
    assert distance[-1] < 0.2 * 2e-3
    assert (np.diff(distance) < 0).mean() > 0.9


class _Clock:
    """A clock that the controller's steps advance by given durations."""

    def __init__(self):
        self.now, self.sleeps = 100.0, []

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        self.now += seconds


def test_steps_wait_for_their_time_and_late_ones_are_counted(beam_model, monkeypatch):
    """Step k starts at k h: a step faster than h is followed by a sleep to the next one's time; a slower one
    makes the next start late by the excess (no sleep), and the lateness carries until a fast step absorbs it."""
    controller, _ = _controller(beam_model)
    h = controller.sim.settings.h
    clock = _Clock()
    durations = iter([0.004, 0.013, 0.012, 0.002, 0.001])
    real = controller.step

    def timed(index):
        out = real(index)
        clock.now += next(durations)
        return out

    monkeypatch.setattr(controller, "step", timed)
    log = PacedRun(controller, clock=clock, sleep=clock.sleep).run(5)
    np.testing.assert_allclose([s.compute_ms for s in log], [4.0, 13.0, 12.0, 2.0, 1.0], atol=1e-9)
    # starts: 0, 10 (slept 6), 23 (late 3), 35 (late 5), then 40 on time after sleeping 3
    np.testing.assert_allclose([s.late_ms for s in log], [0.0, 0.0, 3.0, 5.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(clock.sleeps, [0.006, 0.003], atol=1e-12)
    assert [s.index for s in log] == [0, 1, 2, 3, 4] and log[-1].due_s == pytest.approx(4 * h)
    assert log[-1].t == pytest.approx(5 * h)
    summary = pacing_summary(log, h)
    assert summary["compute_ms_max"] == pytest.approx(13.0)  # the first step (4 ms) left out
    assert summary["compute_ms_median"] == pytest.approx(np.median([13.0, 12.0, 2.0, 1.0]))
    assert summary["late_step_share"] == 0.5 and summary["max_late_ms"] == pytest.approx(5.0)
    assert summary["wall_over_simulated"] == pytest.approx((0.040 + 0.001) / (5 * h))


def test_a_failed_step_leaves_every_finished_one_in_the_log(beam_model, monkeypatch):
    controller, _ = _controller(beam_model)
    real = controller.step
    failures = [3]

    def failing(index):
        if failures and index == failures[0]:
            failures.pop()
            raise SimulationError("an element inverted", index, controller.sim.state)
        return real(index)

    monkeypatch.setattr(controller, "step", failing)
    run = PacedRun(controller, clock=lambda: 0.0, sleep=lambda s: None)
    with pytest.raises(SimulationError):
        run.run(10)
    assert [s.index for s in run.log] == [0, 1, 2]
    second = run.run(1)  # a second run continues the count, and returns its own steps
    assert [s.index for s in second] == [3] and [s.index for s in run.log] == [0, 1, 2, 3]


def test_a_run_stops_when_told_and_refuses_a_nonsense_length(beam_model):
    controller, _ = _controller(beam_model)
    run = PacedRun(controller, clock=lambda: 0.0, sleep=lambda s: None)
    assert len(run.run(10, on_step=lambda s: s.index < 1)) == 2
    with pytest.raises(HydrostatError, match="steps"):
        run.run(0)
    with pytest.raises(HydrostatError, match="at least 2 steps"):
        pacing_summary(run.log[:1], 0.01)
    run.run(2)
    with pytest.raises(HydrostatError, match="several runs"):
        pacing_summary(run.log, 0.01)  # two runs' steps, each due from 0


def test_a_step_sees_one_snapshot_of_a_target_moved_while_it_runs(beam_model, monkeypatch):
    """A move made between the step's reads of p*(t) and p*(t + h) must not become a target velocity Δ/h:
    the step reads the moved reference once for all its times. Here every read of the reference moves the
    target (the worst a second thread could do), and the step's mean target velocity stays zero."""
    controller, reference = _controller(beam_model)
    real = MovableTargets.__call__
    reads = []

    def moving_read(self, t):
        value = real(self, t)
        reads.append(t)
        self.move(value + 1e-3)  # the hand moves right after each read
        return value

    monkeypatch.setattr(MovableTargets, "__call__", moving_read)
    controller.reference.clear()
    t = controller.sim.state.t
    np.testing.assert_array_equal(controller.step_velocity(t), 0.0)
    assert len(reads) == 1  # p*(t) and p*(t + h): one read
    first = controller.reference(t)
    np.testing.assert_array_equal(controller.reference(t + 0.5), first)
    controller.reference.clear()  # the next step reads afresh: the moves made since are seen
    np.testing.assert_array_equal(controller.reference(t), first + 1e-3)


# -- the target's estimated velocity ----------------------------------------------------------------------

def _held_slope(moves, start_value, window, now):
    """An independent estimate: np.polyfit through the held signal sampled densely over the window (the
    target made at time 0 with ``start_value``)."""
    times = np.array([0.0] + [t for t, _ in moves])
    values = np.array([start_value] + [v for _, v in moves])
    start = max(0.0, now - window)
    s = start + (np.arange(400_000) + 0.5) * (now - start) / 400_000  # (midpoints: the held value on each)
    held = values[np.searchsorted(times, s, side="right") - 1]
    return np.polyfit(s - now, held, 1)[0]


def test_steady_moves_give_the_velocity_times_one_minus_one_over_n_squared(beam_model):
    """Moves at v every Δ, read at a move with a window of N = 6 whole intervals: the held staircase is the
    ramp less a sawtooth whose least-squares slope is v/N² (closed form), so the estimate is v (1 − 1/N²)."""
    targets = Targets.of_nodes([beam_tip_centre(beam_model)])
    now = [0.0]
    reference = MovableTargets(targets, np.zeros_like(beam_model.mesh.nodes), velocity_window=0.1,
                               clock=lambda: now[0])
    v, step = np.array([0.01, -0.02, 0.005]), 0.1 / 6
    for i in range(1, 40):
        now[0] = i * step
        reference.move_point(0, v * now[0])
    np.testing.assert_allclose(reference.velocity(), v * (1 - 1 / 36), rtol=1e-10)
    assert len(reference._held) <= 8  # (what is older than the window is let go)


def test_the_estimate_is_the_slope_through_the_held_target_and_falls_to_zero_when_it_stops(beam_model):
    """Irregular moves (random times and places) against a dense polyfit through the held signal, read inside
    the moves, after the last and with the window reaching back before the target was made; zero once the
    window holds one value."""
    rng = np.random.default_rng(3)
    targets = Targets.of_nodes([beam_tip_centre(beam_model)])
    now = [0.0]
    x = np.zeros_like(beam_model.mesh.nodes)
    reference = MovableTargets(targets, x, velocity_window=0.08, clock=lambda: now[0])
    moves = []
    for t in np.cumsum(rng.uniform(0.003, 0.03, 25)):
        now[0] = t
        p = rng.normal(size=3) * 1e-3
        reference.move_point(0, p)
        moves.append((t, p))
        if len(moves) in (1, 4, 25):  # the first moves' window starts where the target was made
            np.testing.assert_allclose(reference.velocity(), _held_slope(moves, np.zeros(3), 0.08, t),
                                       rtol=1e-4, atol=1e-9)
    for later in (0.01, 0.05):
        now[0] = moves[-1][0] + later
        np.testing.assert_allclose(reference.velocity(), _held_slope(moves, np.zeros(3), 0.08, now[0]),
                                   rtol=1e-4, atol=1e-9)
    now[0] = moves[-1][0] + 0.08  # (the window's start rounds to within ~1e-17 s of the last move)
    np.testing.assert_allclose(reference.velocity(), 0.0, rtol=0, atol=1e-12)
    now[0] = moves[-1][0] + 0.081
    np.testing.assert_array_equal(reference.velocity(), np.zeros(3))


def test_a_clock_set_back_undoes_the_later_moves(beam_model):
    """A simulator resumed from an earlier state sets the simulated clock back: the moves stamped after it
    are dropped, so the estimate is the fresh ramp's (as a new target's) and the history stays short."""
    targets = Targets.of_nodes([beam_tip_centre(beam_model)])
    now = [0.0]
    x = np.zeros_like(beam_model.mesh.nodes)
    v, step = np.array([0.1, 0.0, 0.0]), 0.01

    def ramp(reference, start):
        for i in range(1, 40):
            now[0] = start + i * step
            reference.move_point(0, v * i * step)

    reference = MovableTargets(targets, x, velocity_window=0.1, clock=lambda: now[0])
    ramp(reference, 1.0)
    now[0] = 0.0
    reference.move_point(0, np.zeros(3))
    ramp(reference, 0.0)
    now[0] = 0.0
    fresh = MovableTargets(targets, x, velocity_window=0.1, clock=lambda: now[0])
    ramp(fresh, 0.0)
    np.testing.assert_allclose(reference.velocity(), fresh.velocity(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(reference.velocity(), v * (1 - 1 / 100), rtol=1e-10)
    assert len(reference._held) <= 13


def test_a_velocity_wants_a_window_a_sound_one_and_a_clock(beam_model):
    targets = Targets.of_nodes([beam_tip_centre(beam_model)])
    with pytest.raises(HydrostatError, match="velocity_window=W"):
        MovableTargets(targets, beam_model.mesh.nodes).velocity()
    for bad in (0.0, -0.1, np.nan, "soon"):
        with pytest.raises(HydrostatError, match="velocity_window"):
            MovableTargets(targets, beam_model.mesh.nodes, velocity_window=bad, clock=lambda: 0.0)
    # per second of which clock: it must be said (the simulated time is what a controller tracks in)
    for bad in (None, 3.0):
        with pytest.raises(HydrostatError, match=r"clock.*sim\.state\.t"):
            MovableTargets(targets, beam_model.mesh.nodes, velocity_window=0.1, clock=bad)


def test_the_velocity_removes_the_feedbacks_lag_behind_a_ramp(beam_model):
    """A target moved along a ramp at v after each step (stamped with the simulated time, point_controller's
    default clock). With d_k = p*_k − p_k the
    gap at a step's start, a step closes p_{k+1} = p_k + h v̂ + (h/τ) d_k, so d settles at τ (v − v̂): v τ
    by the feedback alone (v̂ = 0), v τ / N² with the estimated velocity v̂ = v (1 − 1/N²), N = W / h = 10
    (closed forms; the beam tracks one point exactly up to its regulariser). The controller is given the
    estimate as ṗ*."""
    from hydrostat.control.live import point_controller

    v = np.array([0.0, 0.0, 4e-3])  # m/s
    gaps = {}
    for window in (None, 0.1):
        sim = Simulator(beam_model)
        controller, reference = point_controller(sim, beam_tip_centre(beam_model), BEAM, velocity_window=window)
        assert (controller.reference_velocity is None) == (window is None)
        rest = reference(0.0).copy()

        def ramp(step):  # (stamped by point_controller with the simulated time: step.t here)
            reference.move(rest + v * step.t)

        log = PacedRun(controller, clock=lambda: 0.0, sleep=lambda s: None).run(60, on_step=ramp)
        if window is not None:
            np.testing.assert_allclose(controller.step_velocity(sim.state.t), v * (1 - 1 / 100), rtol=1e-10, atol=1e-15)
        gaps[window] = np.linalg.norm(reference(0.0) - log[-1].actual)  # (the hand where the last step ended)
    tau = controller.settings.feedback_time
    assert gaps[None] == pytest.approx(np.linalg.norm(v) * tau, rel=0.02)
    assert gaps[0.1] == pytest.approx(np.linalg.norm(v) * tau / 100, rel=0.1)


def test_a_horizon_extrapolates_a_dragged_target_along_its_estimated_velocity(beam_model):
    """With the estimate as its reference velocity a horizon's stages take p*_j = p* + j h v̂ (positions that
    agree with the stage velocities v̂); without it they hold p*. The first stage's velocity carries the
    feedback, as locally."""
    from hydrostat.control.horizon import HorizonController, HorizonSettings

    sim = Simulator(beam_model)
    targets = Targets.of_nodes([beam_tip_centre(beam_model)])
    now = [0.0]
    led = MovableTargets(targets, sim.state.x, velocity_window=0.05, clock=lambda: now[0])
    held = MovableTargets(targets, sim.state.x)
    start = targets.measure(sim.state.x)
    v = np.array([0.0, 0.0, 0.02])
    for i in range(1, 6):
        now[0] = i * 0.01
        for r in (led, held):
            r.move(start + v * now[0])
    v_hat = led.velocity()
    assert np.abs(v_hat - v).max() < 0.2 * np.abs(v).max()  # (N = 5 intervals: v (1 − 1/25))
    h, N = sim.settings.h, 4
    horizon = HorizonSettings(n_stages=N)
    with_v = HorizonController(sim, targets, led, settings=BEAM, horizon=horizon, reference_velocity=led.velocity)
    without = HorizonController(sim, targets, held, settings=BEAM, horizon=horizon)
    for ctl in (with_v, without):
        ctl.reference.clear()
    V, P = with_v.stage_targets(sim.state.t, sim.state.x, N)
    p = start + v * now[0]
    np.testing.assert_allclose(P, p + h * np.arange(1, N + 1)[:, None] * v_hat, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(V[1:], np.tile(v_hat, (N - 1, 1)))
    np.testing.assert_allclose(V[0], with_v.target_velocity(sim.state.t, sim.state.x), rtol=0, atol=1e-15)
    V0, P0 = without.stage_targets(sim.state.t, sim.state.x, N)
    np.testing.assert_array_equal(P0, np.tile(p, (N, 1)))
    np.testing.assert_array_equal(V0[1:], 0.0)
