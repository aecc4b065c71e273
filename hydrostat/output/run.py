"""A tracking run: its record, its files, and how to continue or replay it.

The record itself (what :meth:`RunRecord.load`, ``--resume`` and ``replay``
read) is ``checkpoint/``: ``manifest.json`` plus parts ``part-A-B.npz``, each
holding the steps A…B−1 that were new at one checkpoint (times, positions,
targets, measured positions, activations, per-step solver and timings, the
velocities at its end, and the simulator's continuation there: what its next
step takes beyond the state, :meth:`~hydrostat.fe.step.Simulator.continuation`,
so that a resumed run ends where the uninterrupted one does, to rounding). A
checkpoint writes its new part, then replaces the manifest atomically; the
manifest lists every part with its SHA-256, so a
reader sees one consistent checkpoint — all of its files or, after a crash,
the previous one — and a checkpoint costs O(new steps). Loading checks hashes,
keys, shapes, lengths, dtypes and ranges and reports ``damaged run record: …``.

At the end of a run (also after an error or Ctrl-C) the outputs are written
from the record, then listed in the manifest with their hashes (a checkpoint
removes outputs that no longer match the record):

- ``activations.csv``: ``time`` (start of the step in which the activation
  acts), then one column per exciter, named as the exciter.
- ``activations.sto`` (only with ``hydrostat track --sto`` or
  :meth:`RunRecord.save_sto`): the same columns, tab-separated, as an
  OpenSim storage file (a header ending in ``endheader``, ``inDegrees=no``).
- ``tracking.csv``: ``time``, ``error_m`` (RMS over target nodes of the
  position error), ``solver``, then ``target_<row>`` and ``actual_<row>``
  for every target row (e.g. ``target_338.x``).
- ``summary.json``: model, task, settings (with the model spec, content
  hashes of model and task), versions, ``peak_activation`` (name → value in
  [0, 1]), ``rms_tip_error_m``, timings (medians, ms), solver fallbacks,
  warnings. Strict JSON: an undefined number is ``null``.
- ``trajectory.npz``: times, all nodal positions, the last velocities,
  activations, targets (the whole record in one file, for users).
- ``frames.pvd`` + ``frames/``: the mesh and fibres per step for ParaView.
- ``points.pvd`` + ``points/``: beside them, the tracked points (target nodes
  or markers) and their targets per step as a point set
  (:func:`hydrostat.output.vtk.points_mesh`: ``kind`` 0 actual, 1 target).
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
from .io import read_json, strict_json, write_atomic, write_json, write_npz
from ..fe.step import Simulator, State


CHECKPOINT = "checkpoint"
MANIFEST = "manifest.json"
FORMAT = 2
OUTPUTS = ("activations.csv", "tracking.csv", "summary.json", "trajectory.npz")
_HEADER_KEYS = {"format": int, "model": str, "task": str, "exciter_names": list, "target_labels": list,
                "target_nodes": list, "h": float, "settings": dict, "log": list, "steps": int, "parts": list,
                "outputs": dict}
_PART_KEYS = ("times", "positions", "targets", "actual", "activations", "velocity", "steps_meta")
#: prefix of a part's optional arrays of :attr:`RunRecord.continuation` (the last part's are the record's)
CONTINUATION = "continuation_"


class RunRecordError(HydrostatError):
    """A run directory's record is damaged or inconsistent."""

    def __init__(self, where, message: str):
        super().__init__(f"damaged run record: {where}: {message}")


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
    continuation: dict = field(default_factory=dict)
    """What the simulator's next step takes beyond the last state (:meth:`Simulator.continuation`, arrays):
    with it a resumed run continues exactly as the uninterrupted one; a record without it (made before it
    was saved) resumes from the state alone."""
    _parts: list = field(default_factory=list, repr=False, compare=False)
    _saved_dir: Path | None = field(default=None, repr=False, compare=False)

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
        """Median milliseconds per phase (:func:`hydrostat.control.timing.phase_medians`; the first step excluded)."""
        from ..control.timing import phase_medians

        return phase_medians(self.timings)

    def summary(self) -> dict:
        import casadi
        import scipy

        from .. import __version__

        return {
            "model": self.model, "task": self.task, "steps": self.n_steps, "h": self.h,
            "duration_s": self.times[-1] - self.times[0] if self.times else 0.0,
            "exciters": self.exciter_names, "targets": self.target_labels, "settings": self.settings,
            "peak_activation": self.peak_activation(), "rms_tip_error_m": _finite_or_none(self.rms_tip_error),
            "peak_target_displacement_m": _finite_or_none(self.peak_displacement),
            "max_tip_error_m": _finite_or_none(float(self.node_errors().max())) if self.times else None,
            "timings_ms": self.median_timings(), "solvers_used": sorted(set(self.solvers)),
            "log": self.log,
            "versions": {"hydrostat": __version__, "casadi": casadi.__version__, "numpy": np.__version__,
                         "scipy": scipy.__version__, "python": platform.python_version()},
        }

    # -- files ------------------------------------------------------------------------
    def _header(self) -> dict:
        return {"format": FORMAT, "model": self.model, "task": self.task, "exciter_names": list(self.exciter_names),
                "target_labels": list(self.target_labels),
                "target_nodes": np.asarray(self.target_nodes, dtype=np.int64).tolist(), "h": float(self.h),
                "settings": self.settings, "log": list(self.log), "steps": self.n_steps}

    def checkpoint(self, out: str | Path, outputs: dict | None = None) -> Path:
        """Write the steps added since the last checkpoint as a new part, then switch the manifest.

        Costs O(new steps). Outputs (CSV, summary, trajectory.npz) no longer
        matching the record are removed first, so the directory never mixes
        checkpoints; ``outputs`` (name → SHA-256) lists outputs just written.
        """
        out = Path(out)
        root = out / CHECKPOINT
        if self._saved_dir is None or self._saved_dir.resolve() != out.resolve():
            self._parts = []  # a new directory: write everything
            if root.is_dir():
                for f in root.glob("part-*.npz"):
                    f.unlink()
        root.mkdir(parents=True, exist_ok=True)
        t0 = self._parts[-1]["times"][1] if self._parts else 0
        s0 = self._parts[-1]["steps"][1] if self._parts else 0
        t1, s1 = len(self.times), self.n_steps
        if t1 > t0 or s1 > s0 or not self._parts:
            name = f"part-{s0:06d}-{s1:06d}.npz"
            m = len(self.exciter_names)
            meta = [{"solver": self.solvers[i], "status": self.statuses[i], "timings": self.timings[i]}
                    for i in range(s0, s1)]
            vel = self.velocity if self.velocity is not None else np.zeros((0, 3))
            write_npz(root / name, times=np.asarray(self.times[t0:t1], dtype=float),
                      positions=np.asarray(self.positions[t0:t1], dtype=float).reshape(t1 - t0, -1, 3),
                      targets=np.asarray(self.targets[t0:t1], dtype=float).reshape(t1 - t0, len(self.target_labels)),
                      actual=np.asarray(self.actual[t0:t1], dtype=float).reshape(t1 - t0, len(self.target_labels)),
                      activations=np.asarray(self.activations[s0:s1], dtype=float).reshape(s1 - s0, m),
                      velocity=np.asarray(vel, dtype=float), steps_meta=np.array(strict_json(meta, "steps", None)),
                      **{CONTINUATION + k: np.asarray(v, dtype=float) for k, v in self.continuation.items()})
            from .provenance import file_hash

            self._parts.append({"file": name, "sha256": file_hash(root / name), "times": [t0, t1], "steps": [s0, s1]})
        if outputs is None:
            for f in OUTPUTS:
                if (out / f).exists():
                    (out / f).unlink()
        header = {**self._header(), "parts": self._parts, "outputs": outputs or {}}
        write_json(root / MANIFEST, header)
        self._saved_dir = out
        return out

    def save(self, out: str | Path) -> Path:
        """The checkpoint, then every output file, then the manifest listing them (O(K) once)."""
        from .provenance import file_hash

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        self.checkpoint(out)
        write_atomic(out / "activations.csv", self._activations_csv())
        write_atomic(out / "tracking.csv", self._tracking_csv())
        write_json(out / "summary.json", self.summary())
        write_npz(out / "trajectory.npz", times=np.asarray(self.times), positions=np.asarray(self.positions),
                  activations=np.asarray(self.activations).reshape(-1, len(self.exciter_names)),
                  targets=np.asarray(self.targets), actual=np.asarray(self.actual),
                  velocity=self.velocity if self.velocity is not None else np.zeros(0),
                  target_nodes=np.asarray(self.target_nodes),
                  meta=np.array(strict_json({
                      "model": self.model, "task": self.task, "exciter_names": self.exciter_names,
                      "target_labels": self.target_labels, "h": self.h, "settings": self.settings,
                      "solvers": self.solvers, "statuses": self.statuses, "timings": self.timings,
                      "log": self.log}, "trajectory meta", None)))
        self.checkpoint(out, outputs={f: file_hash(out / f) for f in OUTPUTS})
        return out

    def _activations_csv(self) -> bytes:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["time"] + self.exciter_names)
        for t, a in zip(self.times, self.activations):
            w.writerow([f"{t:.6f}"] + [f"{v:.9g}" for v in a])
        return buf.getvalue().encode()

    def save_sto(self, out: str | Path) -> Path:
        """Write ``activations.sto`` in run directory ``out``: the activations as an OpenSim storage file
        (module docstring), for OpenSim's tools and plots; returns its path."""
        path = Path(out) / "activations.sto"
        write_atomic(path, self._activations_sto())
        return path

    def _activations_sto(self) -> bytes:
        rows = [[f"{t:.6f}"] + [f"{v:.9g}" for v in a] for t, a in zip(self.times, self.activations)]
        head = [f"{self.task} activations", "version=1", f"nRows={len(rows)}",
                f"nColumns={len(self.exciter_names) + 1}", "inDegrees=no", "endheader"]
        lines = head + ["\t".join(["time"] + self.exciter_names)] + ["\t".join(r) for r in rows]
        return ("\n".join(lines) + "\n").encode()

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
        """Read and check the record in run directory ``out`` (see the module docstring)."""
        out = Path(out)
        manifest = out / CHECKPOINT / MANIFEST
        if not manifest.is_file():
            if (out / "trajectory.npz").is_file():
                return _load_single(out / "trajectory.npz")
            raise HydrostatError(f"{manifest} does not exist: {out} is not a hydrostat run directory")
        try:
            head = read_json(manifest)
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise RunRecordError(manifest, f"not readable strict JSON ({e})") from None
        _check_header(manifest, head)
        r = cls(head["model"], head["task"], head["exciter_names"], head["target_labels"],
                np.asarray(head["target_nodes"], dtype=np.int64), float(head["h"]), head["settings"])
        r.log = [str(x) for x in head["log"]]
        from .provenance import file_hash

        t_next = s_next = 0
        for i, part in enumerate(head["parts"]):
            if not (isinstance(part, dict) and isinstance(part.get("file"), str) and isinstance(part.get("sha256"), str)
                    and _pair(part.get("times")) and _pair(part.get("steps"))):
                raise RunRecordError(manifest, f"part {i} is not {{file, sha256, times: [a, b], steps: [a, b]}}")
            path = out / CHECKPOINT / Path(part["file"]).name
            if part["times"][0] != t_next or part["steps"][0] != s_next:
                raise RunRecordError(manifest, f"part {part['file']} starts at time row {part['times'][0]}, step "
                                               f"{part['steps'][0]}; expected {t_next}, {s_next}")
            if not path.is_file():
                raise RunRecordError(path, "listed in the manifest but missing")
            if file_hash(path) != part["sha256"]:
                raise RunRecordError(path, "content differs from the SHA-256 the manifest lists (edited or truncated)")
            z = _npz(path, _PART_KEYS)
            nt, ns = part["times"][1] - part["times"][0], part["steps"][1] - part["steps"][0]
            try:
                meta = json.loads(str(z["steps_meta"]))
            except ValueError as e:
                raise RunRecordError(path, f"steps_meta is not JSON ({e})") from None
            if not isinstance(meta, list) or len(meta) != ns or not all(
                    isinstance(x, dict) and {"solver", "status", "timings"} <= set(x) for x in meta):
                raise RunRecordError(path, f"steps_meta must list {ns} {{solver, status, timings}} entries")
            for key, n in (("times", nt), ("positions", nt), ("targets", nt), ("actual", nt), ("activations", ns)):
                if z[key].shape[0] != n:
                    raise RunRecordError(path, f"{key} has {z[key].shape[0]} rows, the manifest says {n}")
            r.times += z["times"].tolist()
            r.positions += list(z["positions"])
            r.targets += list(z["targets"])
            r.actual += list(z["actual"])
            r.activations += list(z["activations"])
            r.solvers += [str(x["solver"]) for x in meta]
            r.statuses += [str(x["status"]) for x in meta]
            r.timings += [x["timings"] for x in meta]
            r.velocity = z["velocity"] if z["velocity"].size else None
            r.continuation = {k[len(CONTINUATION):]: z[k] for k in z if k.startswith(CONTINUATION)}
            for k, a in r.continuation.items():
                if a.dtype.kind != "f":
                    raise RunRecordError(path, f"{CONTINUATION + k} must be floats, got {a.dtype}")
                if not np.isfinite(a).all():
                    raise RunRecordError(path, f"{CONTINUATION + k} holds a non-finite number")
            t_next, s_next = part["times"][1], part["steps"][1]
        if s_next != head["steps"]:
            raise RunRecordError(manifest, f"the parts hold {s_next} steps, the manifest says {head['steps']}")
        _check_record(manifest, r)
        r._parts, r._saved_dir = list(head["parts"]), out
        return r


def _finite_or_none(x):
    return float(x) if x is not None and np.isfinite(x) else None


def _pair(v) -> bool:
    return (isinstance(v, list) and len(v) == 2 and all(isinstance(i, int) and not isinstance(i, bool) for i in v)
            and 0 <= v[0] <= v[1])


def _npz(path: Path, keys) -> dict:
    """The arrays of an .npz (no pickles), or a RunRecordError saying what is wrong."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise RunRecordError(path, f"lacks the array(s) {', '.join(missing)}")
            return {k: z[k] for k in z.files}
    except RunRecordError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        raise RunRecordError(path, f"not a readable .npz archive ({type(e).__name__}: {e})") from None


def _check_header(where, head) -> None:
    if not isinstance(head, dict):
        raise RunRecordError(where, "the manifest is not a JSON object")
    for key, typ in _HEADER_KEYS.items():
        if key not in head:
            raise RunRecordError(where, f"the key {key!r} is missing")
        v = head[key]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) if typ is float else \
            isinstance(v, typ) and not isinstance(v, bool)
        if not ok:
            raise RunRecordError(where, f"{key!r} must be {typ.__name__}, got {type(v).__name__}")
    if head["format"] != FORMAT:
        raise RunRecordError(where, f"format {head['format']}, this version reads {FORMAT}")


def _check_record(where, r: "RunRecord") -> None:
    """Shapes, lengths, dtypes and ranges of a loaded record."""
    K, m, k = r.n_steps, len(r.exciter_names), len(r.target_labels)
    if not all(isinstance(x, str) for x in r.exciter_names + r.target_labels):
        raise RunRecordError(where, "exciter names and target labels must be strings")
    if not (np.isfinite(r.h) and r.h > 0):
        raise RunRecordError(where, f"h = {r.h} is not a positive time step")
    if len(r.times) != K + 1:
        raise RunRecordError(where, f"{len(r.times)} times for {K} steps (expected {K + 1})")
    if len(np.asarray(r.target_nodes)) != k:
        raise RunRecordError(where, f"{len(np.asarray(r.target_nodes))} target nodes for {k} target rows")
    arrays = {"positions": (np.asarray(r.positions), 3), "targets": (np.asarray(r.targets), 2),
              "actual": (np.asarray(r.actual), 2), "activations": (np.asarray(r.activations).reshape(K, -1) if K else
                                                                   np.zeros((0, m)), 2)}
    for name, (a, nd) in arrays.items():
        if a.dtype.kind != "f" or a.ndim != nd:
            raise RunRecordError(where, f"{name} must be a {nd}-d float array, got {a.dtype} of shape {a.shape}")
        if not np.isfinite(a).all():
            raise RunRecordError(where, f"{name} holds a non-finite number")
    P = arrays["positions"][0]
    if P.shape[2] != 3:
        raise RunRecordError(where, f"positions have shape {P.shape}, expected (times, nodes, 3)")
    for name in ("targets", "actual"):
        if arrays[name][0].shape != (K + 1, k):
            raise RunRecordError(where, f"{name} have shape {arrays[name][0].shape}, expected ({K + 1}, {k})")
    A = arrays["activations"][0]
    if A.shape != (K, m):
        raise RunRecordError(where, f"activations have shape {A.shape}, expected ({K}, {m}) (steps, exciters)")
    if K and (A.min() < -1e-9 or A.max() > 1 + 1e-9):
        i, j = np.unravel_index(int(np.argmax(np.maximum(-A, A - 1))), A.shape)
        raise RunRecordError(where, f"activation of {r.exciter_names[j]} at step {i} is {A[i, j]:g}, outside [0, 1]")
    t = np.asarray(r.times, dtype=float)
    if not np.isfinite(t).all() or (K and np.abs(np.diff(t) - r.h).max() > 1e-9 * max(1.0, abs(t).max())):
        raise RunRecordError(where, f"times are not spaced by h = {r.h}")
    if r.velocity is not None and (np.asarray(r.velocity).shape != P.shape[1:] or not np.isfinite(r.velocity).all()):
        raise RunRecordError(where, f"velocity has shape {np.asarray(r.velocity).shape}, expected {P.shape[1:]}")
    if not (len(r.solvers) == len(r.statuses) == len(r.timings) == K):
        raise RunRecordError(where, f"{len(r.solvers)} solver entries for {K} steps")


def _load_single(path: Path) -> "RunRecord":
    """A record from ``trajectory.npz`` alone (written by earlier versions, or copied without checkpoint/)."""
    z = _npz(path, ("times", "positions", "activations", "targets", "actual", "velocity", "target_nodes", "meta"))
    try:
        meta = json.loads(str(z["meta"]))
    except ValueError as e:
        raise RunRecordError(path, f"meta is not JSON ({e})") from None
    keys = ("model", "task", "exciter_names", "target_labels", "h", "settings", "solvers", "statuses", "timings", "log")
    if not isinstance(meta, dict) or any(k not in meta for k in keys):
        raise RunRecordError(path, f"meta must hold the keys {', '.join(keys)}")
    try:
        r = RunRecord(str(meta["model"]), str(meta["task"]), list(meta["exciter_names"]), list(meta["target_labels"]),
                      np.asarray(z["target_nodes"], dtype=np.int64), float(meta["h"]), dict(meta["settings"]))
        r.times = [float(t) for t in np.asarray(z["times"], dtype=float).ravel()]
        r.positions, r.activations = list(z["positions"]), list(z["activations"])
        r.targets, r.actual = list(z["targets"]), list(z["actual"])
        r.velocity = z["velocity"] if z["velocity"].size else None
        r.solvers, r.statuses, r.timings, r.log = (list(meta["solvers"]), list(meta["statuses"]),
                                                   list(meta["timings"]), list(meta["log"]))
    except (TypeError, ValueError) as e:
        raise RunRecordError(path, f"unexpected content ({e})") from None
    _check_record(path, r)
    return r


def track(sim: Simulator, task, out: str | Path | None = None, settings: ControllerSettings = ControllerSettings(),
          terms=None, steps: int | None = None, progress: bool = True, frames: bool = True,
          checkpoint_every: int = 10, resume: bool = False, warn_ratio: float = 0.25,
          meta: dict | None = None, override: bool = False, controller=None) -> RunRecord:
    """Run the tracking controller over a task (``task.nodes``, ``task.position``, ``task.duration``).

    With ``out`` the run is written there (see the module docstring) every
    ``checkpoint_every`` steps and at the end — also when it stops on an
    error or Ctrl-C, so every finished step is kept. ``resume=True``
    continues the run found in ``out`` from its last step. A run whose RMS
    tip error exceeds ``warn_ratio`` × the peak target displacement ends
    with a :class:`TrackingWarning` stating the error. ``meta`` is stored
    with the settings (e.g. how to rebuild the model for a replay), next to
    ``provenance`` (content hashes of model and task). Resuming compares the
    whole stored settings dict with this run's, key by key, and refuses any
    difference (listing them) unless ``override`` (never for h).
    ``controller`` replaces the default local controller (built from
    ``settings`` and ``terms``) by any controller with the same ``step``,
    e.g. a :class:`~hydrostat.control.horizon.HorizonController`.
    """
    from .. import validate as v
    from .provenance import canonical, check_reference, provenance

    h = sim.settings.h
    n_steps = int(np.ceil(task.duration / h - 1e-9)) if steps is None else \
        v.integer("steps", steps, "number of steps to run", minimum=1, maximum=10_000_000)
    checkpoint_every = v.integer("checkpoint_every", checkpoint_every, "steps between checkpoints", minimum=1)
    check_reference(task, h, n_steps)
    if controller is not None:
        ctl = controller
    elif hasattr(task, "controller"):  # a task with its own targets and default terms (markers: hydrostat.data)
        ctl = task.controller(sim, terms=terms, settings=settings)
    else:
        ctl = TrackingController.for_task(sim, task, terms=terms, settings=settings)
    meta = dict(meta or {})
    spec = meta.get("model_spec")
    run_settings = canonical({"controller": asdict(ctl.settings), "method": ctl.describe(),
                              "step": asdict(sim.settings),
                              "terms": [repr(t) for t in ctl.terms], **meta,
                              "provenance": provenance(sim.model, task, h, spec)})
    record = None
    if resume and out is not None and ((Path(out) / CHECKPOINT / MANIFEST).is_file()
                                       or (Path(out) / "trajectory.npz").is_file()):
        record = RunRecord.load(out)
        _compare_settings(record, run_settings, override)
        _restore(sim, record, task, override)
    if record is None:
        record = RunRecord(sim.model.name, task.name, list(sim.model.exciter_names), list(ctl.targets.labels),
                           ctl.targets.nodes, h, run_settings)
        record.times.append(sim.state.t)
        record.positions.append(sim.state.x.copy())
        record.targets.append(ctl.reference(sim.state.t))
        record.actual.append(ctl.targets.measure(sim.state.x))
        record.velocity = sim.state.u.copy()
    writer = _Frames(out, sim.model, ctl.targets, task, record) if (frames and out is not None) else None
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
                record.log = list(dict.fromkeys(record.log + ctl.solver_log))
                record.continuation = _continuation(sim, record)
                record.checkpoint(out)
    finally:
        if bar is not None:
            bar.close()
        record.log = list(dict.fromkeys(record.log + ctl.solver_log))
        if out is not None:
            record.continuation = _continuation(sim, record)
            record.save(out)
    peak = record.peak_displacement
    if peak > 0 and record.rms_tip_error > warn_ratio * peak:
        warnings.warn(
            f"{task.name} on {sim.model.name}: RMS tip error {record.rms_tip_error * 1e3:.2f} mm is "
            f"{record.rms_tip_error / peak:.0%} of the peak target displacement {peak * 1e3:.2f} mm "
            "(targets unreachable with these muscles, or the regulariser too strong)", TrackingWarning, stacklevel=2)
    return record


class _Frames:
    """A run's ParaView series: ``frames.pvd`` (mesh and fibres) and ``points.pvd`` (the tracked points and their
    targets, in 3-D, when the task gives a position per point of the controller's targets)."""

    def __init__(self, out, model, targets, task, record):
        from .vtk import PointSeriesWriter, TimeSeriesWriter

        self.mesh = TimeSeriesWriter(Path(out) / "frames.pvd", model)
        self.targets, self.task = targets, task
        fits = np.shape(task.position(record.times[0])) == (len(targets.target_nodes), 3)
        self.points = PointSeriesWriter(Path(out) / "points.pvd", targets.point_names) if fits else None
        if not self.mesh.times:
            self.mesh.append(record.times[0], record.positions[0], None)
        if self.points is not None and not self.points.times:
            self._points(record.times[0], record.positions[0])

    def _points(self, t, x):
        self.points.append(t, self.targets.points(np.asarray(x)), np.asarray(self.task.position(t), dtype=float))

    def append(self, t, x, a):
        self.mesh.append(t, x, a)
        if self.points is not None:
            self._points(t, x)


def _diff(a, b, prefix: str = "") -> list[tuple[str, object, object]]:
    """Every key path where two JSON-like values differ: (path, a's value, b's value)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            key = f"{prefix}.{k}" if prefix else str(k)
            if k not in a:
                out.append((key, "(absent)", b[k]))
            elif k not in b:
                out.append((key, a[k], "(absent)"))
            else:
                out += _diff(a[k], b[k], key)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{prefix}[{i}]")]
    return [] if a == b else [(prefix, a, b)]


#: settings added after runs were first recorded: (section, key, applies to a stored section, the value a
#: run recorded before behaved as), filled in before the comparison so that such a run still resumes
ADDED_SETTINGS = (
    ("controller", "target_response", lambda section: True, "auto"),
    ("method", "target_response", lambda section: section.get("method") == "local", "direct"),
)


def _with_added_settings(stored: dict) -> dict:
    """``stored`` with :data:`ADDED_SETTINGS` that it lacks, at the value its run behaved as."""
    out = dict(stored)
    for section, key, applies, value in ADDED_SETTINGS:
        part = out.get(section)
        if isinstance(part, dict) and key not in part and applies(part):
            out[section] = {**part, key: value}
    return out


def _relocated(record: RunRecord, stored: dict, now: dict) -> dict:
    """``stored`` with the model's spec as ``now`` gives it, where only the model's location differs.

    The spec says where the model was read from (a model file's path, the ArtiSynth folder); a run whose
    content hashes match was made on this model, so it resumes although the folder moved, the record
    comes from another machine, or it recorded a relative path. The record then takes the new spec, so
    that a replay finds the model, and its log keeps the old one."""
    from .provenance import same_model

    was, prov = stored.get("provenance") or {}, now.get("provenance") or {}
    old, new = was.get("model_spec"), prov.get("model_spec")
    if not (old and new and old != new and same_model(was, prov)):
        return stored
    record.log.append(f"resumed with the model read from {new!r} (the run recorded {old!r}; the same content)")
    out = {**stored, "provenance": {**was, "model_spec": new}}
    if "model_spec" in stored and "model_spec" in now:
        out["model_spec"] = now["model_spec"]
    record.settings = {**record.settings, "provenance": out["provenance"],
                       **({"model_spec": out["model_spec"]} if "model_spec" in out else {})}
    return out


def _compare_settings(record: RunRecord, now: dict, override: bool) -> None:
    """Refuse to resume with settings that differ from the run's (all keys, generically)."""
    from .provenance import refuse_differences

    stored = _with_added_settings({k: v for k, v in record.settings.items() if k != "overrides"})
    refuse_differences(stored.get("provenance"), now.get("provenance", {}), "resume")
    stored = _relocated(record, stored, now)
    diffs = _diff(stored, now)
    if not diffs:
        return
    def show(x):
        text = json.dumps(x, default=str)
        return text if len(text) <= 80 else text[:77] + "..."
    listing = "; ".join(f"{k}: run {show(a)}, now {show(b)}" for k, a, b in diffs)
    fixed = [k for k, _, _ in diffs if k == "step.h" or k.startswith("provenance.")]
    if not override or fixed:
        why = (f" ({', '.join(fixed)} cannot be overridden: a run has one step size, one model and one task)"
               if override else "; pass --override (override=True) to continue with the new settings anyway")
        raise HydrostatError(f"cannot resume {record.task} on {record.model}: the settings differ from the run's: "
                             f"{listing}{why}")
    record.settings = {**now, "overrides": record.settings.get("overrides", []) + [
        {"at_step": record.n_steps, "changes": {k: [a, b] for k, a, b in diffs}}]}
    record.log.append(f"resumed at step {record.n_steps} with overridden settings: {listing}")


def _continuation(sim: Simulator, record: RunRecord) -> dict:
    """The simulator's continuation when its state is the record's last (not after a step that was taken
    but not recorded, e.g. Ctrl-C between the two: resuming then starts from the record's state alone)."""
    if record.times and sim.state.t == record.times[-1] and np.array_equal(sim.state.x, record.positions[-1]):
        return sim.continuation()
    return {}


def _restore(sim: Simulator, record: RunRecord, task, override: bool = False) -> None:
    if record.task != task.name or record.model != sim.model.name:
        raise HydrostatError(f"cannot resume: the run directory holds {record.task} on {record.model}, "
                             f"not {task.name} on {sim.model.name}")
    if record.velocity is None:
        raise HydrostatError("cannot resume: the run has no saved velocities")
    a = record.activations[-1] if record.activations else np.zeros(sim.m)
    state = State(record.times[-1], np.asarray(record.positions[-1]), record.velocity, np.asarray(a, dtype=float))
    try:
        sim.resume(state, record.continuation)
    except HydrostatError as e:
        if not override:
            raise HydrostatError(f"{e}; pass --override (override=True) to resume from the state alone, "
                                 "at the tolerances' level of the uninterrupted run") from None
        sim.resume(state)
        record.log.append(f"resumed at step {record.n_steps} from the state alone, without the saved continuation "
                          f"({e})")
    sim.steps_taken = record.n_steps


def replay(sim: Simulator, record: RunRecord, progress: bool = False) -> list[State]:
    """Re-run a record's activations open loop (no controller), from the record's first state.

    Each step uses the fibre stiffness at the previous step's activations,
    as the controller did, so the trajectory is reproduced to rounding. A
    whole-movement optimisation's record, and a run with ``integrator='implicit'``, are
    replayed on the map they ran on, the fully implicit step (:class:`hydrostat.fe.implicit.ImplicitStep`,
    to the run's tolerance): the linearised step would stray from it by O(h²) per step.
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
    method = record.settings.get("method") or {}
    if method.get("method") == "trajectory" or "optimiser" in method:  # (older records lack the first)
        return states + _replay_implicit(sim, it, float(method.get("step_tol", 1e-11)))
    step = record.settings.get("step") or {}
    if step.get("integrator") == "implicit":  # a controller run on the implicit map
        return states + _replay_implicit(sim, it, float(step.get("implicit_tol", 1e-11)))
    for a in it:
        states.append(sim.step(a, stiffness_activation=a_prev).copy())
        a_prev = np.asarray(a, dtype=float)
    return states


def _replay_implicit(sim: Simulator, activations, step_tol: float) -> list[State]:
    from ..fe.implicit import ImplicitStep

    disc, h = sim.disc, sim.settings.h
    imp = ImplicitStep(disc, h, sim.settings.linear_solver, tol=step_tol, fibre_stiffness=sim.settings.fibre_stiffness)
    out = []
    A = (np.asarray(a, dtype=float) for a in activations)  # lazily: a progress bar advances per step
    for sol in imp.movement(sim.state.x, disc.reduce(sim.state.u.ravel()), sim.state.t, A):
        sim.state = State(sol.t + h, sol.x_next, disc.expand(sol.w[: disc.n]).reshape(-1, 3), sol.a.copy(),
                          -sol.w[disc.n:])
        out.append(sim.state.copy())
    return out
