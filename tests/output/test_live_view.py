"""The live view (hydrostat.output.live_view): a press picks the target up, a drag moves it in x and z, and each
frame takes the steps the clock asks for, within its limit."""
import numpy as np
import pytest
from matplotlib.backend_bases import MouseEvent

from hydrostat.control.controller import ControllerSettings, TrackingController
from hydrostat.control.live import MovableTargets
from hydrostat.control.targets import Targets
from hydrostat.errors import HydrostatError
from hydrostat.fe.step import Simulator
from hydrostat.output.live_view import LiveView
from problems.beam import beam


class _Clock:
    def __init__(self):
        self.now = 50.0

    def __call__(self):
        return self.now


@pytest.fixture
def view():
    model = beam(longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)
    tip = model.node_sets["tip"]
    node = int(tip[np.argmin(np.linalg.norm(model.mesh.nodes[tip, 1:], axis=1))])
    sim = Simulator(model)
    targets = Targets.of_nodes([node])
    reference = MovableTargets(targets, sim.state.x)
    controller = TrackingController(sim, targets, reference, settings=ControllerSettings(w_a=1e-5))
    return LiveView(controller, reference, clock=_Clock(), max_steps_per_frame=4)


def _event(view, name, x_mm, z_mm, button=1):
    px, py = view.ax.transData.transform((x_mm, z_mm))
    event = MouseEvent(name, view.fig.canvas, px, py, button=button)
    view.fig.canvas.callbacks.process(name, event)
    return event


def test_a_press_on_the_target_picks_it_up_and_a_drag_moves_it_in_x_and_z(view):
    start = view.target_position().copy()
    x, z = start[0] * 1e3, start[2] * 1e3
    _event(view, "button_press_event", x + 40.0, z)  # far from the cross: nothing picked
    assert not view.dragging
    _event(view, "motion_notify_event", x + 2.0, z + 3.0)
    assert view.reference.moves == 0
    _event(view, "button_press_event", x, z)
    assert view.dragging
    event = _event(view, "motion_notify_event", x + 2.0, z + 3.0)
    moved = view.target_position()
    # the pointer's data coordinates, in m; y keeps its value
    np.testing.assert_allclose(moved, [event.xdata * 1e-3, start[1], event.ydata * 1e-3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(moved - start, [2e-3, 0.0, 3e-3], rtol=0, atol=1e-9)  # (pixel rounding)
    _event(view, "button_release_event", x + 2.0, z + 3.0)
    _event(view, "motion_notify_event", x, z)
    np.testing.assert_array_equal(view.target_position(), moved)


def test_each_frame_takes_the_steps_due_within_its_limit(view):
    h = view.controller.sim.settings.h
    assert view.tick() == 1  # the first frame starts the clock
    view.clock.now += 3.5 * h
    assert view.tick() == 3  # steps 1, 2, 3 were due
    view.clock.now += 100 * h
    assert view.tick() == 4  # behind the clock: at most max_steps_per_frame, the other 96 forgiven
    view.clock.now += 2.0 * h
    assert view.tick() == 2  # in step with the clock again, not fast-forwarding to pay the 96 back
    view.clock.now += 0.2 * h
    assert view.tick() == 0  # ahead of the clock (frames faster than h): no step, only a redraw
    assert view.steps_taken == 10 and len(view.step_ms) == 10
    assert view.controller.sim.state.t == pytest.approx(10 * h)
    # the title's wall time runs from the first frame, forgiven steps included: 105.7 h over 10 h
    assert "wall / simulated 10.57" in view.title.get_text()


def test_bad_settings_are_refused(view):
    with pytest.raises(HydrostatError, match="max_steps_per_frame"):
        LiveView(view.controller, view.reference, max_steps_per_frame=0)
    with pytest.raises(HydrostatError, match="no target point named"):
        LiveView(view.controller, view.reference, point="tip")
    with pytest.raises(HydrostatError, match="frame_ms"):
        LiveView(view.controller, view.reference, frame_ms=0.5)
    other = MovableTargets(view.reference.targets, view.controller.sim.state.x)
    with pytest.raises(HydrostatError, match="the controller's own reference"):
        LiveView(view.controller, other)


class _Timer:
    def __init__(self):
        self.running = True

    def stop(self):
        self.running = False


@pytest.mark.parametrize("failure", ["simulation", "solver"])
def test_a_failed_step_stops_the_frames_and_shows_why(view, monkeypatch, failure):
    """A step that fails in a frame stops the timer, puts the last good state on screen (a failed simulation
    step's; a failed QP leaves the state as it was) and says why in the title, instead of failing again at
    every frame."""
    from hydrostat.errors import SimulationError

    view.tick()
    good = view.controller.sim.state.copy()
    view.controller.sim.state.x = view.controller.sim.state.x + 1e-3  # what a failing step might leave

    def failing(index):
        if failure == "simulation":
            raise SimulationError("element 3 inverted", index, good)
        raise HydrostatError("every activation solver failed")

    monkeypatch.setattr(view.controller, "step", failing)
    view._timer = _Timer()
    view.clock.now += view.controller.sim.settings.h  # a step is due
    view._frame()
    assert not view._timer.running
    if failure == "simulation":
        assert view.controller.sim.state is good
        assert "stopped at t = 0.01 s: element 3 inverted" in view.title.get_text()
    else:
        assert "every activation solver failed" in view.title.get_text()
