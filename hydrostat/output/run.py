"""A tracking run: its record, its files, and how to continue or replay it.

Files in a run directory (each written atomically, so a reader never sees a
half-written one; all are rewritten at every checkpoint, so an interrupted
run keeps every checkpointed step):

- ``activations.csv``: ``time`` (start of the step in which the activation
  acts), then one column per exciter, named as the exciter.
- ``tracking.csv``: ``time``, ``error_m`` (RMS over target nodes of the
  position error), ``solver``, then ``target_<row>`` and ``actual_<row>``
  for every target row (e.g. ``target_338.x``).
- ``summary.json``: model, task, settings, versions, ``peak_activation``
  (name → value in [0, 1]), ``rms_tip_error_m``, timings (medians, ms),
  solver fallbacks, warnings.
- ``trajectory.npz``: times, all nodal positions, the last velocities and
  activations (what :func:`resume` needs), activations, targets.
- ``frames.pvd`` + ``frames/``: the mesh and fibres per step for ParaView.
"""
from __future__ import annotations

import csv
import io
import json
import platform
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..control.controller import ControllerSettings, ControlStep, TrackingController
from ..errors import HydrostatError
from .io import write_atomic, write_json, write_npz
from ..fe.step import Simulator, State


class TrackingWarning(UserWarning):
    """The targets were not followed closely (unreachable or conflicting targets)."""


@dataclass
class RunRecord:
    """Everything a tracking run produced, step by step."""

    model: str
    task: str
    exciter_names: list[str]
    target_labels: list[str]
    target_nodes: np.ndarray
    h: float
    settings: dict
    times: list[float] = field(default_factory=list)
    """t_0 … t_K (K + 1)."""
    positions: list[np.ndarray] = field(default_factory=list)
    """Nodal positions at each time (K + 1, N, 3)."""
    activations: list[np.ndarray] = field(default_factory=list)
    """a of each step (K, m); step k acts over [t_k, t_{k+1}]."""
    targets: list[np.ndarray] = field(default_factory=list)
    """p*(t) per time (K + 1, k)."""
    actual: list[np.ndarray] = field(default_factory=list)
    """p(t) per time (K + 1, k)."""
    solvers: list[str] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    timings: list[dict] = field(default_factory=list)
    log: list[str] = field(default_factory=list)
    velocity: np.ndarray | None = None
    """Nodal velocities at the last time (for resuming)."""

    @property
    def n_steps(self) -> int:
        return len(self.activations)

    def add(self, step: ControlStep) -> None:
        self.times.append(step.state.t)
        self.positions.append(step.state.x.copy())
        self.activations.append(step.a.copy())
        self.targets.append(step.target.copy())
        self.actual.append(step.actual.copy())
        self.solvers.append(step.qp.solver)
        self.statuses.append(step.qp.status)
        self.timings.append(step.timings)
        self.velocity = step.state.u.copy()

    # -- derived numbers ----------------------------------------------------------
    def node_errors(self, last: bool = False) -> np.ndarray:
        """Per time, the RMS over target nodes of the position error, m (K + 1,); ``last``: the last time only."""
        actual, targets = (self.actual[-1:], self.targets[-1:]) if last else (self.actual, self.targets)
        d = np.asarray(actual) - np.asarray(targets)
        return np.sqrt(np.mean(self._per_node(d ** 2), axis=1))

    def _per_node(self, rows: np.ndarray) -> np.ndarray:
        """Sum rows that belong to the same target node: (T, k) → (T, nodes)."""
        nodes = np.asarray(self.target_nodes)
        uniq, inv = np.unique(nodes, return_inverse=True)
        out = np.zeros((rows.shape[0], len(uniq)))
        np.add.at(out, (slice(None), inv), rows)
        return out

    @property
    def rms_tip_error(self) -> float:
        """RMS over all times and target nodes of the position error, m."""
        e = self.node_errors()
        return float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")

    @property
    def peak_displacement(self) -> float:
        """Largest distance of a target node's target from its start, m."""
        p = np.asarray(self.targets)
        if not len(p):
            return 0.0
        return float(np.sqrt(self._per_node((p - p[0]) ** 2)).max())

    def peak_activation(self) -> dict[str, float]:
        A = np.asarray(self.activations).reshape(-1, len(self.exciter_names))
        peak = A.max(axis=0) if len(A) else np.zeros(len(self.exciter_names))
        return {n: float(v) for n, v in zip(self.exciter_names, peak)}

    def median_timings(self) -> dict[str, float]:
        if not self.timings:
            return {}
        skip = 1 if len(self.timings) > 1 else 0  # the first step pays one-off analysis and warm-up
        return {k: float(np.median([t[k] for t in self.timings[skip:]])) for k in self.timings[0]}

    def summary(self) -> dict:
        import casadi
        import scipy

        from .. import __version__

        return {
            "model": self.model, "task": self.task, "steps": self.n_steps, "h": self.h,
            "duration_s": self.times[-1] - self.times[0] if self.times else 0.0,
            "exciters": self.exciter_names, "targets": self.target_labels, "settings": self.settings,
            "peak_activation": self.peak_activation(), "rms_tip_error_m": self.rms_tip_error,
            "peak_target_displacement_m": self.peak_displacement,
            "max_tip_error_m": float(self.node_errors().max()) if self.times else float("nan"),
            "timings_ms": self.median_timings(), "solvers_used": sorted(set(self.solvers)),
            "log": self.log,
            "versions": {"hydrostat": __version__, "casadi": casadi.__version__, "numpy": np.__version__,
                         "scipy": scipy.__version__, "python": platform.python_version()},
        }

    # -- files ------------------------------------------------------------------------
    def save(self, out: str | Path) -> Path:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "activations.csv", self._activations_csv())
        write_atomic(out / "tracking.csv", self._tracking_csv())
        write_json(out / "summary.json", self.summary())
        write_npz(out / "trajectory.npz", times=np.asarray(self.times), positions=np.asarray(self.positions),
                  activations=np.asarray(self.activations).reshape(-1, len(self.exciter_names)),
                  targets=np.asarray(self.targets), actual=np.asarray(self.actual),
                  velocity=self.velocity if self.velocity is not None else np.zeros(0),
                  target_nodes=np.asarray(self.target_nodes),
                  meta=np.array(json.dumps({
                      "model": self.model, "task": self.task, "exciter_names": self.exciter_names,
                      "target_labels": self.target_labels, "h": self.h, "settings": self.settings,
                      "solvers": self.solvers, "statuses": self.statuses, "timings": self.timings,
                      "log": self.log})))
        return out

    def _activations_csv(self) -> bytes:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["time"] + self.exciter_names)
        for t, a in zip(self.times, self.activations):
            w.writerow([f"{t:.6f}"] + [f"{v:.9g}" for v in a])
        return buf.getvalue().encode()

    def _tracking_csv(self) -> bytes:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["time", "error_m", "solver"] + [f"target_{r}" for r in self.target_labels]
                   + [f"actual_{r}" for r in self.target_labels])
        err = self.node_errors()
        for i, t in enumerate(self.times):
            solver = self.solvers[i - 1] if i > 0 else ""
            w.writerow([f"{t:.6f}", f"{err[i]:.6e}", solver] + [f"{v:.9g}" for v in self.targets[i]]
                       + [f"{v:.9g}" for v in self.actual[i]])
        return buf.getvalue().encode()

    @classmethod
    def load(cls, out: str | Path) -> "RunRecord":
        path = Path(out) / "trajectory.npz"
        if not path.is_file():
            raise HydrostatError(f"{path} does not exist: {out} is not a hydrostat run directory")
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            r = cls(meta["model"], meta["task"], meta["exciter_names"], meta["target_labels"], z["target_nodes"],
                    meta["h"], meta["settings"])
            r.times = [float(t) for t in z["times"]]
            r.positions = list(z["positions"])
            r.activations = list(z["activations"])
            r.targets, r.actual = list(z["targets"]), list(z["actual"])
            r.velocity = z["velocity"] if z["velocity"].size else None
        r.solvers, r.statuses, r.timings, r.log = meta["solvers"], meta["statuses"], meta["timings"], meta["log"]
        return r


def track(sim: Simulator, task, out: str | Path | None = None, settings: ControllerSettings = ControllerSettings(),
          terms=None, steps: int | None = None, progress: bool = True, frames: bool = True,
          checkpoint_every: int = 10, resume: bool = False, warn_ratio: float = 0.25,
          meta: dict | None = None) -> RunRecord:
    """Run the tracking controller over a task (``task.nodes``, ``task.position``, ``task.duration``).

    With ``out`` the run is written there (see the module docstring) every
    ``checkpoint_every`` steps and at the end — also when it stops on an
    error or Ctrl-C, so every finished step is kept. ``resume=True``
    continues the run found in ``out`` from its last step. A run whose RMS
    tip error exceeds ``warn_ratio`` × the peak target displacement ends
    with a :class:`TrackingWarning` stating the error. ``meta`` is stored
    with the settings (e.g. how to rebuild the model for a replay).
    """
    ctl = task.controller(sim, terms=terms, settings=settings) if hasattr(task, "controller") else \
        TrackingController.for_task(sim, task, terms=terms, settings=settings)  # markers: hydrostat.data
    h = sim.settings.h
    n_steps = int(np.ceil(task.duration / h - 1e-9)) if steps is None else int(steps)
    record = None
    if resume and out is not None and (Path(out) / "trajectory.npz").is_file():
        record = RunRecord.load(out)
        _restore(sim, record, task)
    if record is None:
        record = RunRecord(sim.model.name, task.name, list(sim.model.exciter_names), list(ctl.targets.labels),
                           ctl.targets.nodes, h, {"controller": asdict(settings), "step": asdict(sim.settings),
                                                  "terms": [repr(t) for t in ctl.terms], **(meta or {})})
        record.times.append(sim.state.t)
        record.positions.append(sim.state.x.copy())
        record.targets.append(ctl.reference(sim.state.t))
        record.actual.append(ctl.targets.measure(sim.state.x))
        record.velocity = sim.state.u.copy()
    writer = _frames(out, sim.model, record) if (frames and out is not None) else None
    todo = range(record.n_steps, n_steps)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, initial=record.n_steps, desc=f"{task.name} on {sim.model.name}", unit="step")
    try:
        for k in todo:
            step = ctl.step(k)
            record.add(step)
            if writer is not None:
                writer.append(step.state.t, step.state.x, step.a)
            if bar is not None:
                err = record.node_errors(last=True)[0]
                bar.set_postfix_str(f"err {err * 1e3:.2f} mm, {step.timings['total']:.0f} ms/step", refresh=False)
                bar.update(1)
            if out is not None and (k + 1) % checkpoint_every == 0:
                record.log = list(ctl.solver.log)
                record.save(out)
    finally:
        if bar is not None:
            bar.close()
        record.log = list(dict.fromkeys(record.log + ctl.solver.log))
        if out is not None:
            record.save(out)
    peak = record.peak_displacement
    if peak > 0 and record.rms_tip_error > warn_ratio * peak:
        warnings.warn(
            f"{task.name} on {sim.model.name}: RMS tip error {record.rms_tip_error * 1e3:.2f} mm is "
            f"{record.rms_tip_error / peak:.0%} of the peak target displacement {peak * 1e3:.2f} mm "
            "(targets unreachable with these muscles, or the regulariser too strong)", TrackingWarning, stacklevel=2)
    return record


def _frames(out, model, record):
    from .vtk import TimeSeriesWriter

    writer = TimeSeriesWriter(Path(out) / "frames.pvd", model)
    if not writer.times:
        writer.append(record.times[0], record.positions[0], None)
    return writer


def _restore(sim: Simulator, record: RunRecord, task) -> None:
    if record.task != task.name or record.model != sim.model.name:
        raise HydrostatError(f"cannot resume: the run directory holds {record.task} on {record.model}, "
                             f"not {task.name} on {sim.model.name}")
    if record.velocity is None:
        raise HydrostatError("cannot resume: the run has no saved velocities")
    a = record.activations[-1] if record.activations else np.zeros(sim.m)
    sim.state = State(record.times[-1], np.asarray(record.positions[-1]).copy(), record.velocity.copy(),
                      np.asarray(a, dtype=float).copy(), np.zeros(sim.disc.n_constraints))
    sim.steps_taken = record.n_steps


def replay(sim: Simulator, record: RunRecord, progress: bool = False) -> list[State]:
    """Re-run a record's activations open loop (no controller), from the record's first state.

    Each step uses the fibre stiffness at the previous step's activations,
    as the controller did, so the trajectory is reproduced to rounding.
    """
    sim.state = State(record.times[0], np.asarray(record.positions[0]).copy(), np.zeros_like(record.positions[0]),
                      np.zeros(sim.m), np.zeros(sim.disc.n_constraints))
    if record.h != sim.settings.h:
        raise HydrostatError(f"the run used h = {record.h}, the simulator h = {sim.settings.h}")
    states = [sim.state.copy()]
    a_prev = np.zeros(sim.m)
    it = record.activations
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="replay", unit="step")
    for a in it:
        states.append(sim.step(a, stiffness_activation=a_prev).copy())
        a_prev = np.asarray(a, dtype=float)
    return states
