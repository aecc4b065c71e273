r"""A window in which the user drags a target point and the model's muscles answer (``hydrostat live``).

The lateral (x–z) view of :func:`~hydrostat.output.figures.posture_figure`: surface, rest outline, fibres
coloured by activation, the target point (red cross, draggable with the mouse) and the tracked node (yellow
dot). Every frame (a matplotlib timer, ``frame_ms``) takes the controlled steps the wall clock asks for
since the last frame (none when it is ahead), at most ``max_steps_per_frame``: when the machine is slower
than real time, the simulation falls behind the wall clock instead of the window freezing (and the steps
it could not take are forgiven, so that it never fast-forwards to catch up after a pause), and the title
says by how much (wall time over simulated time) and what a step cost. A drag moves the target in x and z; y keeps its value.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from ..control.controller import TrackingController
from ..control.live import MovableTargets
from ..errors import HydrostatError, SimulationError
from ..validate import integer, real
from .figures import FIBRE_CMAP, MM_PER_M, PostureView, lateral_view


class LiveView:
    """The interactive view of ``controller``, whose reference is ``reference``; ``point`` is the target point
    the mouse moves (index or name, as :meth:`MovableTargets.move_point` takes it).

    ``figure``: draw into this one (default: a new :class:`matplotlib.figure.Figure`; ``hydrostat live`` passes
    a pyplot window). ``clock``: seconds, what paces the frames (a test's, or a scripted run's simulated
    clock); a step's cost is always measured on the wall clock."""

    #: how near the target (in pixels) a press must be to pick it up
    PICK_PIXELS = 12.0

    def __init__(self, controller: TrackingController, reference: MovableTargets, point: int | str = 0,
                 figure: Figure | None = None, frame_ms: float = 40.0, max_steps_per_frame: int = 5,
                 clock: Callable[[], float] = time.perf_counter):
        if getattr(controller.reference, "fn", None) is not reference:
            raise HydrostatError("LiveView: reference must be the controller's own reference (the MovableTargets "
                                 "it was built with, e.g. by hydrostat.control.live.point_controller)")
        self.controller, self.reference, self.clock = controller, reference, clock
        self.rows = reference.rows_of(point)
        self.point = point
        self.point_index = reference.index_of(point)
        self.frame_ms = real("frame_ms", frame_ms, "milliseconds between frames (a timer's whole milliseconds)",
                             minimum=1.0, maximum=10_000.0)
        self.max_steps_per_frame = integer("max_steps_per_frame", max_steps_per_frame,
                                           "controlled steps one frame may take", minimum=1)
        sim = controller.sim
        model = sim.model
        segments = model.muscles.segments(model.mesh) if sim.m else None
        self.E = model.muscles.excitation_matrix(segments) if sim.m else None
        seg_nodes = segments.nodes if sim.m else np.zeros((0, 2), dtype=np.int64)
        faces, _ = model.mesh.surface_faces()
        rest = sim.state.x * MM_PER_M
        self.fig = figure if figure is not None else Figure(figsize=(7.5, 6))
        self.ax = self.fig.add_subplot(1, 1, 1)
        self.view = PostureView(self.ax, lateral_view("lateral (x–z, looking along +y): drag the red cross"), rest,
                                seg_nodes, faces, Normalize(0.0, 1.0), FIBRE_CMAP, "rest")
        lo, hi = rest.min(axis=0), rest.max(axis=0)
        pad = 0.3 * (hi - lo).max()
        self.view.limits(lo - pad, hi + pad)
        self.title = self.fig.suptitle("", fontsize=10)
        self.dragging = False
        self.steps_taken, self.step_ms = 0, []
        self._start = None
        self._draw()
        canvas = self.fig.canvas
        canvas.mpl_connect("button_press_event", self.on_press)
        canvas.mpl_connect("motion_notify_event", self.on_motion)
        canvas.mpl_connect("button_release_event", self.on_release)

    # -- the mouse -------------------------------------------------------------------------------------
    def target_position(self) -> np.ndarray:
        """The dragged point's target (3,), m, from its rows (exact for a node's x, y, z rows)."""
        d = self.reference.targets.directions[self.rows]
        return np.linalg.lstsq(d, self.reference(0.0)[self.rows], rcond=None)[0]

    def on_press(self, event) -> None:
        if event.inaxes is not self.ax or event.button != 1:
            return
        p = self.target_position() * MM_PER_M
        px = self.ax.transData.transform((p[0], p[2]))
        self.dragging = bool(np.hypot(px[0] - event.x, px[1] - event.y) <= self.PICK_PIXELS)

    def on_motion(self, event) -> None:
        if not self.dragging or event.inaxes is not self.ax or event.xdata is None:
            return
        p = self.target_position()
        self.reference.move_point(self.point, [event.xdata / MM_PER_M, p[1], event.ydata / MM_PER_M])

    def on_release(self, event) -> None:
        self.dragging = False

    # -- the clock -------------------------------------------------------------------------------------
    def tick(self) -> int:
        """Take the steps due since the last frame (none when the simulation is ahead of the clock, at most
        :attr:`max_steps_per_frame`) and redraw; returns how many were taken."""
        now = self.clock()
        if self._start is None:
            self._start = self._first = now
        h = self.controller.sim.settings.h
        due = int(np.floor((now - self._start) / h + 1e-9)) + 1 - self.steps_taken  # (k h exactly due at k h)
        n = min(max(due, 0), self.max_steps_per_frame)
        if due > n:  # behind by more than a frame may take: forgive the rest, rather than fast-forward later
            self._start += (due - n) * h
        for _ in range(n):
            t0 = time.perf_counter()  # (the cost always on the wall clock, whatever paces the frames)
            self.controller.step(self.steps_taken)
            self.step_ms.append((time.perf_counter() - t0) * 1e3)
            self.steps_taken += 1
        self._draw(now)
        return n

    def start(self):
        """Start the frame timer (for a window); returns it."""
        timer = self.fig.canvas.new_timer(interval=int(self.frame_ms))
        timer.add_callback(self._frame)
        timer.start()
        self._timer = timer
        return timer

    def _frame(self) -> None:
        try:
            self.tick()
        except HydrostatError as e:  # stop stepping; keep the window, and the last good state in it
            self._timer.stop()
            if isinstance(e, SimulationError):
                self.controller.sim.state = e.last_good_state
            self._draw()
            self.title.set_text(f"stopped at t = {self.controller.sim.state.t:.2f} s: {e}")
        self.fig.canvas.draw_idle()

    def _draw(self, now: float | None = None) -> None:
        sim = self.controller.sim
        x = sim.state.x * MM_PER_M
        a = sim.state.a if len(sim.state.a) == sim.m else np.zeros(sim.m)
        a_seg = np.asarray(self.E @ a, dtype=float) if self.E is not None else np.zeros(0)
        goal = self.target_position()[None, :] * MM_PER_M
        actual = self.reference.targets.points(sim.state.x)[[self.point_index]] * MM_PER_M
        self.view.update(x, a_seg, goal, actual)
        t = sim.state.t
        text = f"t = {t:.2f} s simulated"
        if self.step_ms:
            recent = np.median(self.step_ms[-50:])
            wall = (now - self._first) if (now is not None and self._start is not None) else 0.0
            text += f", a step {recent:.1f} ms (h = {sim.settings.h * 1e3:g} ms)"
            if t > 0 and wall > 0:
                text += f", wall / simulated {wall / t:.2f}"
        self.title.set_text(text)
