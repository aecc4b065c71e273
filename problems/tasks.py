"""Reference tasks: target trajectories of the tip nodes (SPEC §4).

A :class:`Task` moves its target nodes from rest (t = 0) to a deformed set
(t = 0.5 s) and back to rest (t = 1 s). Four tasks exist:

============================  ==========  ======================================
name                          exciters    mean tip displacement at 0.5 s (SPEC)
============================  ==========  ======================================
``protrusion``                bilateral   −8.5 mm x (x points posterior)
``upward-bending``            bilateral   +17.7 mm x, +23.6 mm z
``left-lateral-bending``      unilateral  −20.9 mm y, +4.3 mm x (left is −y)
``right-lateral-bending``     unilateral  the mirror image of left (y → −y)
============================  ==========  ======================================

Where the targets come from (:func:`get_task`):

* ArtiSynth tongue (``model.name`` starts with ``"artisynth"``): the probe
  files ``<dir>/tasks/{protrude,upbend,leftbend}_final.txt`` (SPEC §5), per
  node, at the probe's keyframes inside its active interval (0, 0.5, 1.0 s);
  right lateral bending is the left one mirrored (y → −y, and each node takes
  the target of its mirror partner so that node i's target stays node i's).
* Any other model: the model's ``node_sets["tip"]`` rest positions, translated
  rigidly by the task's mean displacement — from the probe files of an explicit
  ``data_dir``, else from :data:`SPEC_MEAN_DISPLACEMENT` (never from the
  environment variable, which names the ArtiSynth data only). A rigid translation of
  the tip asks the body to deform (like the rigid tip targets of the paper).

The beam (``frame="beam"``, chosen automatically when ``model.name`` starts
with ``"beam"``): x runs along the beam from its fixed root to its free tip at
+x, z is up and left is +y, whereas the tongue's x points posterior (from the
tip towards the root) and its left is −y. The tongue frame maps onto the
beam's by a half turn about z, (x, y, z) → (−x, −y, z), and displacements are
scaled by the beam's length over :data:`BEAM_REFERENCE_LENGTH`. So on the
default 60 mm beam, *protrusion* stretches the tip 8.5 mm along +x,
*upward bending* lifts it 23.6 mm (+z) while pulling it 17.7 mm back (−x), and
*left lateral bending* moves it 20.9 mm to +y and 4.3 mm back: the same
movements as the tongue's, relative to the body, which is what the beam is
for (the hydrostatic analogue of each task).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from hydrostat.errors import ModelError
from hydrostat.fe.model import Model

from .artisynth import ENV_VAR, TIP_NODES, ArtisynthError, ArtisynthFormatError
from .artisynth import _float as _number  # the same strict number token as the model files
from .artisynth import _show

ExciterSet = Literal["bilateral", "unilateral"]
Frame = Literal["tongue", "beam"]

#: the task names, in the paper's order
TASK_NAMES: tuple[str, ...] = ("protrusion", "upward-bending", "left-lateral-bending", "right-lateral-bending")

#: activation set each task is solved with (SPEC §4): lateral bending needs the
#: two sides apart (22 unilateral exciters), the symmetric tasks do not (11)
TASK_EXCITERS: dict[str, ExciterSet] = {
    "protrusion": "bilateral",
    "upward-bending": "bilateral",
    "left-lateral-bending": "unilateral",
    "right-lateral-bending": "unilateral",
}

#: ArtiSynth probe file of each task under ``<dir>/tasks/``; right lateral
#: bending has none, it is the mirror image of left
PROBE_FILES: dict[str, str] = {
    "protrusion": "protrude_final.txt",
    "upward-bending": "upbend_final.txt",
    "left-lateral-bending": "leftbend_final.txt",
}

#: mean tip displacement at t = 0.5 s, metres, in the tongue frame (x
#: posterior, left −y, z up), as SPEC §4 states it. Only the fallback when the
#: probe files are not available: the probes give (−8.502, 0, 0),
#: (17.656, 0, 23.613) and (4.291, −20.923, −1.279) mm; SPEC leaves out the
#: −1.3 mm z of lateral bending, so the fallback has z = 0 there.
SPEC_MEAN_DISPLACEMENT: dict[str, tuple[float, float, float]] = {
    "protrusion": (-8.5e-3, 0.0, 0.0),
    "upward-bending": (17.7e-3, 0.0, 23.6e-3),
    "left-lateral-bending": (4.3e-3, -20.9e-3, 0.0),
    "right-lateral-bending": (4.3e-3, 20.9e-3, 0.0),
}

#: keyframe times of the SPEC tasks (rest, deformed, rest) and their length, s
SPEC_TIMES: tuple[float, float, float] = (0.0, 0.5, 1.0)
SPEC_DURATION = 1.0

#: beam length on which the beam analogue of a task has the tongue's
#: displacements unscaled: the default length of the Fig. 7 beam, of the order
#: of the tongue's own (its mesh spans 74 mm in x)
BEAM_REFERENCE_LENGTH = 0.06

#: tongue frame → beam frame: a half turn about z (tip direction −x → +x, left −y → +y)
_TONGUE_TO_BEAM = np.diag([-1.0, -1.0, 1.0])

#: largest distance, m, between a tip node mirrored in y and its partner
MIRROR_TOL = 1e-6


# -- the task -----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Task:
    """Target positions of ``nodes`` over time.

    Interpolation is a cubic Hermite spline with zero velocity at every
    keyframe (scipy's :class:`~scipy.interpolate.CubicHermiteSpline`). It is
    C¹, passes through the keyframes exactly, and between two of them each
    coordinate moves monotonically (a smoothstep), so it never overshoots the
    rest or the deformed shape. That is right here because the keyframes are
    extremes of the movement (rest, deformed, rest): the slope that
    ArtiSynth's Catmull-Rom-like "Cubic" probe interpolation takes at the
    middle keyframe is zero for rest → deformed → rest, and starting from zero
    velocity matches a model that starts at rest. For the three keyframes at
    0, 0.5 and 1 s with equal end shapes it is the same curve as a clamped C²
    :class:`~scipy.interpolate.CubicSpline` with zero end slopes; with unequal
    steps such a spline would overshoot the deformed shape, the Hermite form
    does not. Before the first and after the last keyframe the position is
    held.
    """

    name: str
    """Task name, one of :data:`TASK_NAMES`."""
    exciters: ExciterSet
    """Activation set the task is solved with: ``"bilateral"`` (11) or ``"unilateral"`` (22)."""
    times: np.ndarray
    """(K,) keyframe times, s, strictly increasing."""
    keyframes: np.ndarray
    """(K, n_targets, 3) target positions, m, at ``times``."""
    duration: float
    """Length of a run of the task, s (≥ the last keyframe time)."""
    nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(n_targets,) model node index of each target, in keyframe order."""
    source: str = ""
    """Where the targets come from (a probe file, or SPEC §4), for reports."""

    def __post_init__(self):
        times = np.asarray(self.times, dtype=float)
        keys = np.asarray(self.keyframes, dtype=float)
        nodes = np.asarray(self.nodes, dtype=np.int64)
        if times.ndim != 1 or len(times) < 2:
            raise ModelError(f"task {self.name}: needs at least two keyframe times, got {times.tolist()}")
        if not np.isfinite(times).all() or (np.diff(times) <= 0).any():
            raise ModelError(f"task {self.name}: keyframe times must be finite and increasing, got {times.tolist()}")
        if keys.ndim != 3 or keys.shape[0] != len(times) or keys.shape[2] != 3:
            raise ModelError(
                f"task {self.name}: keyframes must have shape ({len(times)}, n_targets, 3), got {keys.shape}")
        if not np.isfinite(keys).all():
            raise ModelError(f"task {self.name}: keyframes contain a non-finite coordinate")
        if len(nodes) != keys.shape[1]:
            raise ModelError(f"task {self.name}: {len(nodes)} nodes for {keys.shape[1]} targets")
        if self.exciters not in ("bilateral", "unilateral"):
            raise ModelError(f"task {self.name}: exciters must be 'bilateral' or 'unilateral', got {self.exciters!r}")
        if not (np.isfinite(self.duration) and self.duration >= times[-1]):
            raise ModelError(f"task {self.name}: duration {self.duration} ends before the last keyframe {times[-1]}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "keyframes", keys)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "duration", float(self.duration))
        spline = CubicHermiteSpline(times, keys, np.zeros_like(keys), axis=0)
        object.__setattr__(self, "_spline", spline)
        object.__setattr__(self, "_dspline", spline.derivative())

    @property
    def n_targets(self) -> int:
        return self.keyframes.shape[1]

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """Target positions at ``t``: (n_targets, 3) for a scalar, (len(t), n_targets, 3) for an array."""
        t = np.asarray(t, dtype=float)
        x = self._spline(np.clip(t, self.times[0], self.times[-1]))
        # held exactly (the spline's value at its ends is only equal up to rounding)
        x = np.where((t <= self.times[0])[..., None, None], self.keyframes[0], x)
        return np.where((t >= self.times[-1])[..., None, None], self.keyframes[-1], x)

    def derivative(self, t: float | np.ndarray) -> np.ndarray:
        """The exact time derivative of :meth:`position` (zero at keyframes and outside them)."""
        t = np.asarray(t, dtype=float)
        inside = (t >= self.times[0]) & (t <= self.times[-1])
        d = self._dspline(np.clip(t, self.times[0], self.times[-1]))
        return np.where(inside[..., None, None], d, 0.0)

    def velocity(self, t: float | np.ndarray, h: float) -> np.ndarray:
        """Target velocities v*(t) = (x*(t + h) − x*(t − h)) / 2h, ``h`` the step size.

        Central differences as the controller's formulation asks: the target
        velocity the step should reach is the one the discrete trajectory
        has, not the spline's exact derivative. The error is O(h²) where the
        spline is smooth over [t − h, t + h]. At the middle keyframe of a
        rest → deformed → rest task it is exactly zero (the movement is
        symmetric about it); at the first and last keyframes, where the held
        position meets the cubic and the acceleration jumps, it is O(h).
        """
        if not (np.isfinite(h) and h > 0):
            raise ModelError(f"step size h must be positive, got {h}")
        t = np.asarray(t, dtype=float)
        return (self.position(t + h) - self.position(t - h)) / (2.0 * h)

    def samples(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Step times 0, h, 2h, … up to ``duration`` (N + 1 of them) and the targets there (N + 1, n, 3).

        N = ⌈duration / h⌉ (a step size that does not divide the duration
        runs one step past it, where the targets are held).
        """
        if not (np.isfinite(h) and h > 0):
            raise ModelError(f"step size h must be positive, got {h}")
        n = int(np.ceil(self.duration / h - 1e-9))
        times = h * np.arange(n + 1)
        return times, self.position(times)

    def mean_displacement(self, t: float | None = None) -> np.ndarray:
        """Mean over the targets of x*(t) − x*(0), m; ``t`` defaults to the keyframe farthest from rest."""
        if t is None:
            d = self.keyframes - self.keyframes[0]
            t = float(self.times[int(np.argmax(np.linalg.norm(d.mean(axis=1), axis=1)))])
        return (self.position(t) - self.position(self.times[0])).mean(axis=0)


# -- probe files -----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Probe:
    """An ArtiSynth numeric input probe file, as read.

    Times are ArtiSynth's *probe-local* times; the probe maps local time s to
    timeline time ``start + scale·s`` and is active from ``start`` to ``stop``
    (ArtiSynth's ``Probe.getTimelineTime``), holding its last value past its
    last knot.
    """

    file: str
    """File name, for messages."""
    start: float
    """Start time on the timeline, s."""
    stop: float
    """Stop time on the timeline, s."""
    scale: float
    """Time scale: local time s is timeline time start + scale·s."""
    interpolation: str
    """Interpolation order named in the file (``Cubic``, ``Linear``, ``Step``, …)."""
    times: np.ndarray
    """(K,) local knot times, s, strictly increasing."""
    values: np.ndarray
    """(K, n) knot values."""
    lines: np.ndarray
    """(K,) 1-based line of each knot, for messages."""

    def timeline_times(self) -> np.ndarray:
        return self.start + self.scale * self.times

    def active(self) -> np.ndarray:
        """Mask of the knots inside [start, stop] on the timeline (a relative 1e-9 slack)."""
        t = self.timeline_times()
        slack = 1e-9 * max(1.0, abs(self.stop), abs(self.start))
        return (t >= self.start - slack) & (t <= self.stop + slack)


_INT = re.compile(r"[+-]?[0-9]+", re.ASCII)
#: interpolation orders of ArtiSynth's maspack.interpolation.Interpolation.Order
_ORDERS = {o.lower(): o for o in ("Step", "Linear", "Parabolic", "Cubic", "CubicStep",
                                  "SphericalLinear", "SphericalCubic")}
_MAX_VALUES = 10**6


def _time_quantity(file: Path, line: int, token: str, what: str) -> float:
    """ArtiSynth's start/stop time: an integer means nanoseconds, a decimal seconds."""
    value = _number(file, line, token, what)
    return value * 1e-9 if _INT.fullmatch(token) else value


def _probe_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(1-based line, tokens) of the non-blank lines, ``#`` comments removed.

    Latin-1 decodes every byte; lines split on LF with a trailing CR dropped,
    so numbers match an editor's.
    """
    try:
        text = path.read_bytes().decode("latin-1")
    except OSError as exc:
        raise ArtisynthError(f"cannot read probe file {path}: {exc.strerror or exc}") from exc
    out = []
    for number, raw in enumerate(text.split("\n"), start=1):
        tokens = raw.rstrip("\r").split("#", 1)[0].split()
        if tokens:
            out.append((number, tokens))
    return out


def read_probe(path: str | Path, n_values: int | None = None) -> Probe:
    """Parse an ArtiSynth numeric input probe file.

    Format (ArtiSynth ``NumericInputProbe.read``): a header line
    ``start stop scale``, an interpolation line ``Order n explicit`` (or
    ``Order n step`` with implicit knot times 0, step, 2·step, …), then one
    knot per line: ``t v1 … vn`` (or ``v1 … vn``). ``#`` starts a comment.
    Lenient about encoding (Latin-1), CRLF, comments and blank lines; strict
    about content: a wrong token count, a non-number, a non-finite value or
    knot times that do not increase raise :class:`ArtisynthFormatError` naming
    the file and line. ``n_values`` checks the declared vector size.
    """
    path = Path(path)
    lines = _probe_lines(path)
    if not lines:
        raise ArtisynthFormatError(path, None, "empty probe file: expected a header line 'start stop scale'")
    line, tok = lines[0]
    if len(tok) != 3:
        raise ArtisynthFormatError(path, line, f"header must be 'start stop scale', got {len(tok)} fields")
    start = _time_quantity(path, line, tok[0], "start time")
    stop = _time_quantity(path, line, tok[1], "stop time")
    scale = _number(path, line, tok[2], "scale")
    if stop <= start:
        raise ArtisynthFormatError(path, line, f"stop time {stop:g} s is not after start time {start:g} s")
    if scale <= 0:
        raise ArtisynthFormatError(path, line, f"scale must be positive, got {scale:g}")
    if len(lines) < 2:
        raise ArtisynthFormatError(path, None, "no interpolation line 'Order n explicit' after the header")
    line, tok = lines[1]
    if len(tok) != 3:
        raise ArtisynthFormatError(path, line, f"interpolation line must be 'Order n explicit', got {len(tok)} fields")
    order = _ORDERS.get(tok[0].lower())
    if order is None:
        raise ArtisynthFormatError(
            path, line, f"unknown interpolation {_show(tok[0])}; expected one of {', '.join(_ORDERS.values())}")
    if not _INT.fullmatch(tok[1]) or not 1 <= int(tok[1]) <= _MAX_VALUES:
        raise ArtisynthFormatError(path, line, f"number of values must be an integer ≥ 1, got {_show(tok[1])}")
    n = int(tok[1])
    if n_values is not None and n != n_values:
        raise ArtisynthFormatError(path, line, f"probe has {n} values per knot, expected {n_values}")
    step = None
    if tok[2] != "explicit":
        step = _number(path, line, tok[2], "time step (or 'explicit')")
        if step <= 0:
            raise ArtisynthFormatError(path, line, f"time step must be positive, got {step:g}")
    width = n + (1 if step is None else 0)
    times, values, where = [], [], []
    for k, (line, tok) in enumerate(lines[2:]):
        if len(tok) != width:
            raise ArtisynthFormatError(
                path, line, f"expected {width} numbers ({'t and ' if step is None else ''}{n} values), got {len(tok)}")
        if step is None:
            t = _number(path, line, tok[0], "time")
            vals = tok[1:]
        else:
            t, vals = k * step, tok
        if times and t <= times[-1]:
            raise ArtisynthFormatError(
                path, line, f"time {t:g} does not increase (previous knot at {times[-1]:g}, line {where[-1]})")
        times.append(t)
        values.append([_number(path, line, v, f"value {j + 1}") for j, v in enumerate(vals)])
        where.append(line)
    if not times:
        raise ArtisynthFormatError(path, None, "no data rows after the interpolation line")
    return Probe(path.name, start, stop, scale, order, np.array(times), np.array(values).reshape(len(times), n),
                 np.array(where, dtype=np.int64))


def probe_keyframes(probe: Probe, n_targets: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Keyframe times (from the probe's start), positions (K, n_targets, 3) and duration.

    The knots inside the probe's active interval only: the published tasks
    carry further rest knots past their stop time (1.245 s, 5 s) that
    ArtiSynth never reaches.
    """
    if probe.values.shape[1] != 3 * n_targets:
        raise ArtisynthFormatError(probe.file, None,
                                   f"{probe.values.shape[1]} values per knot, expected 3 × {n_targets} targets")
    act = probe.active()
    if act.sum() < 2:
        raise ArtisynthFormatError(
            probe.file, int(probe.lines[0]),
            f"fewer than two knots inside the active interval [{probe.start:g}, {probe.stop:g}] s")
    times = probe.timeline_times()[act] - probe.start
    return times, probe.values[act].reshape(-1, n_targets, 3), probe.stop - probe.start


# -- mirror ---------------------------------------------------------------------------------
def mirror_partners(rest: np.ndarray, tol: float = MIRROR_TOL) -> np.ndarray:
    """For each point of ``rest`` (n, 3), the index of the point at its mirror image (x, −y, z).

    Midline points are their own partners. Raises if some point has no
    partner within ``tol`` or two share one.
    """
    rest = np.asarray(rest, dtype=float)
    mirrored = rest * [1.0, -1.0, 1.0]
    dist = np.linalg.norm(mirrored[:, None, :] - rest[None, :, :], axis=2)
    partner = np.argmin(dist, axis=1)
    bad = np.flatnonzero(dist[np.arange(len(rest)), partner] > tol)
    if len(bad):
        i = int(bad[0])
        raise ModelError(f"target {i} at {rest[i].tolist()} has no mirror partner within {tol:g} m")
    if len(np.unique(partner)) != len(partner):
        raise ModelError("two targets share a mirror partner: the targets are not symmetric in y")
    return partner


def mirror_task(task: Task, name: str, partners: np.ndarray | None = None) -> Task:
    """The mirror image of ``task`` in y: y → −y, and target i takes its partner's trajectory.

    ``partners`` (default :func:`mirror_partners` of the first keyframe) pairs
    each target with the one at its mirror image, so that target i belongs to
    the same node in both tasks.
    """
    partners = mirror_partners(task.keyframes[0]) if partners is None else np.asarray(partners)
    keys = task.keyframes[:, partners, :] * [1.0, -1.0, 1.0]
    return Task(name, task.exciters, task.times, keys, task.duration, task.nodes,
                f"mirror image (y → −y) of {task.name}: {task.source}")


# -- building tasks -------------------------------------------------------------------------
def _check_name(name: str) -> None:
    if name not in TASK_NAMES:
        raise ModelError(f"unknown task {name!r}; choose one of: {', '.join(TASK_NAMES)}")


def _probe_dir(data_dir: str | Path | None, required: bool) -> Path | None:
    """``<data>/tasks``: from ``data_dir`` or ``$HYDROSTAT_ARTISYNTH_DIR``.

    Given explicitly (or ``required``), it must exist; found only through the
    environment variable for a non-ArtiSynth model, a folder without the probe
    files means "not available" (SPEC fallback), not an error.
    """
    if data_dir is None:
        env = os.environ.get(ENV_VAR, "").strip()
        if not env:
            if required:
                raise ArtisynthError(
                    f"the ArtiSynth tasks need the probe files: pass data_dir or set {ENV_VAR} "
                    "to the tongue3d folder (SPEC §5)")
            return None
        root, explicit = Path(env).expanduser(), False
    else:
        root, explicit = Path(data_dir).expanduser(), True
    tasks = root / "tasks"
    if not all((tasks / f).is_file() for f in PROBE_FILES.values()):
        if explicit or required:
            missing = [f for f in PROBE_FILES.values() if not (tasks / f).is_file()]
            raise ArtisynthError(f"probe files missing in {tasks}: {', '.join(missing)}")
        return None
    return tasks


def _probe_task(name: str, tasks: Path, nodes: np.ndarray) -> Task:
    """A task of the ArtiSynth targets (TIP_NODES order), left mirrored for right."""
    base = "left-lateral-bending" if name == "right-lateral-bending" else name
    probe = read_probe(tasks / PROBE_FILES[base], n_values=3 * len(TIP_NODES))
    times, keys, duration = probe_keyframes(probe, len(TIP_NODES))
    task = Task(base, TASK_EXCITERS[base], times, keys, duration, nodes, f"ArtiSynth probe {probe.file}")
    return mirror_task(task, name) if base != name else task


def mean_displacements(data_dir: str | Path | None = None) -> dict[str, np.ndarray]:
    """Mean tip displacement of each task at its farthest keyframe, m, tongue frame.

    From the probe files of ``data_dir`` (default ``$HYDROSTAT_ARTISYNTH_DIR``);
    :data:`SPEC_MEAN_DISPLACEMENT` where they are not available.
    """
    return _mean_displacements(data_dir)[0]


def _mean_displacements(data_dir: str | Path | None) -> tuple[dict[str, np.ndarray], str]:
    """:func:`mean_displacements` and a note of where they come from."""
    tasks = _probe_dir(data_dir, required=False)
    if tasks is None:
        return {k: np.array(v) for k, v in SPEC_MEAN_DISPLACEMENT.items()}, "SPEC §4 mean displacement"
    nodes = np.arange(len(TIP_NODES))
    means = {name: _probe_task(name, tasks, nodes).mean_displacement() for name in TASK_NAMES}
    return means, "mean displacement of the ArtiSynth probes"


def _tip_nodes(model: Model) -> np.ndarray:
    tip = model.node_sets.get("tip")
    if tip is None or len(tip) == 0:
        raise ModelError(f"model {model.name} has no 'tip' node set (its node sets: "
                         f"{', '.join(model.node_sets) or 'none'}); the tasks move the tip nodes")
    return np.asarray(tip, dtype=np.int64)


def get_task(name: str, model: Model, data_dir: str | Path | None = None,
             frame: Frame | None = None) -> Task:
    """The task ``name`` (one of :data:`TASK_NAMES`, or a task file ``*.toml`` of markers) for ``model``.

    ArtiSynth model: the probe files of ``data_dir`` (default
    ``$HYDROSTAT_ARTISYNTH_DIR``) for the 14 tip nodes; they must be there and
    the model's tip nodes must be the probes' (their rest positions agree to
    1 µm). Other models: their ``tip`` nodes translated by the mean
    displacement (probes if available, else SPEC §4), in ``frame``
    (default ``"beam"`` for a model named beam…, else ``"tongue"``; see the
    module docstring).
    """
    if str(name).endswith(".toml"):  # a task file of markers (hydrostat.data.taskfile)
        from hydrostat.data.taskfile import read_task

        return read_task(name, model)
    _check_name(name)
    tip = _tip_nodes(model)
    rest = model.mesh.nodes[tip]
    if model.name.startswith("artisynth"):
        if len(tip) != len(TIP_NODES) or (tip != TIP_NODES).any():
            raise ModelError(f"the ArtiSynth probes target nodes {TIP_NODES.tolist()}; "
                             f"model {model.name} has tip nodes {tip.tolist()}")
        if data_dir is None and model.source.get("data_dir"):
            data_dir = model.source["data_dir"]  # artisynth:PATH means PATH for the tasks too
        tasks_dir = _probe_dir(data_dir, required=True)
        task = _probe_task(name, tasks_dir, tip)
        from hydrostat.output.provenance import file_hash

        base = "left-lateral-bending" if name == "right-lateral-bending" else name
        object.__setattr__(task, "files", {f"tasks/{PROBE_FILES[base]}": file_hash(tasks_dir / PROBE_FILES[base])})
        off = np.abs(task.keyframes[0] - rest).max()
        if off > MIRROR_TOL:
            raise ArtisynthError(f"{task.source}: the rest targets are {off * 1e3:.3f} mm from the model's "
                                 "tip nodes; probe and geometry do not belong together")
        return task
    frame = frame or ("beam" if model.name.startswith("beam") else "tongue")
    if frame not in ("tongue", "beam"):
        raise ModelError(f"frame must be 'tongue' or 'beam', got {frame!r}")
    # only an explicit data_dir brings the probes' means: the environment variable names the
    # ArtiSynth data, it must not change another model's task
    means, source = _mean_displacements(data_dir) if data_dir is not None else (
        {k: np.array(v) for k, v in SPEC_MEAN_DISPLACEMENT.items()}, "SPEC §4 mean displacement")
    d = means[name]
    if frame == "beam":
        length = np.ptp(model.mesh.nodes[model.mesh.nodes_in_elements(), 0])
        d = (_TONGUE_TO_BEAM @ d) * (length / BEAM_REFERENCE_LENGTH)
        source += f", beam analogue (half turn about z, × {length / BEAM_REFERENCE_LENGTH:.3g})"
    keys = np.stack([rest, rest + d, rest])
    return Task(name, TASK_EXCITERS[name], np.array(SPEC_TIMES), keys, SPEC_DURATION, tip, source)


#: regulariser weights that suit each model's scale (SPEC §2's w_a multiplies
#: activation², w_m squared velocity error summed over target rows): the
#: tongues' value was chosen on the ArtiSynth tongue (studies/weights.py); the
#: beam's muscles are ~10× weaker and it is tracked on fewer rows
_CONTROLLER_DEFAULTS = {"beam": {"w_a": 1e-5}}


#: the task whose exciter set (the 22 unilateral muscles) moves the tip in every direction, and whose tip
#: nodes :func:`tip_node` picks the dragged one from (``hydrostat live``, studies/live_drag.py)
DRAG_TASK = "left-lateral-bending"


def drag_setup(spec: str, artisynth_dir: str | None = None):
    """(model, task, node, forward) for dragging one target: the model ``spec`` with :data:`DRAG_TASK`'s
    exciters, that task, the dragged :func:`tip_node` and the sign of x that points from the body to the tip
    (−1 on the tongues, whose tip is at small x; +1 on the beam)."""
    from . import get_model_with_exciters, model_spec

    model = get_model_with_exciters(model_spec(spec, artisynth_dir), TASK_EXCITERS[DRAG_TASK])
    base = spec.partition(":")[0]
    task = get_task(DRAG_TASK, model, data_dir=artisynth_dir if base == "artisynth" else None)
    x = model.mesh.nodes
    node = tip_node(task, x)
    forward = 1.0 if x[node, 0] > x[model.mesh.nodes_in_elements(), 0].mean() else -1.0
    return model, task, node, forward


def drag_path(rest: np.ndarray, radius: float, period: float, forward: float):
    """p(t) (3,): once round a circle in the x–z plane from ``rest`` (its lowest point), centred ``radius``
    above it, forward (``forward``, the sign of x towards the tip) and up first, in ``period`` s; then held
    at ``rest``."""
    rest = np.asarray(rest, dtype=float)

    def position(t: float) -> np.ndarray:
        phase = 2 * np.pi * min(max(t, 0.0), period) / period
        return rest + radius * np.array([forward * np.sin(phase), 0.0, 1.0 - np.cos(phase)])

    return position


def tip_node(task, x: np.ndarray) -> int:
    """The task's target node nearest the centroid of all of them (the middle of the tongue's tip): the one
    point a user drags (``hydrostat live``, studies/live_drag.py)."""
    nodes = np.asarray(task.nodes)
    centre = x[nodes].mean(axis=0)
    return int(nodes[np.argmin(np.linalg.norm(x[nodes] - centre, axis=1))])


def one_point_controller_defaults(model: Model) -> dict:
    """:func:`controller_defaults` for tracking one point in x, y and z: on a tongue the regulariser's weight
    × 3/42, so that effort weighs against the point's 3 rows as the default does against the paper's 42 (the
    motion term sums over rows); the beam's own weight is already set for its one tip point."""
    values = controller_defaults(model)
    if "w_a" not in values:
        from hydrostat.control.controller import ControllerSettings

        values["w_a"] = ControllerSettings().w_a * 3 / 42
    return values


def drag_controller(model: Model, node: int, step_matrix: str = "lagged", w_a: float | None = None,
                    velocity_window: float | None = None, clock: Callable[[], float] | None = None):
    """(controller, reference) of a dragged target on ``node`` (``hydrostat.control.live.point_controller``):
    a new simulator of ``model`` with ``step_matrix``, the :func:`one_point_controller_defaults` (``w_a``
    replacing theirs when given), the target's velocity estimated over ``velocity_window`` s on ``clock``
    (default: the simulated time) when given."""
    from hydrostat.control.controller import ControllerSettings
    from hydrostat.control.live import point_controller
    from hydrostat.fe.step import Simulator, StepSettings

    values = one_point_controller_defaults(model)
    if w_a is not None:
        values["w_a"] = w_a
    sim = Simulator(model, StepSettings(step_matrix=step_matrix))
    return point_controller(sim, node, ControllerSettings(**values), velocity_window=velocity_window, clock=clock)


def controller_defaults(model: Model) -> dict:
    """Controller settings (ControllerSettings field → value) recommended for ``model``."""
    for prefix, values in _CONTROLLER_DEFAULTS.items():
        if model.name.startswith(prefix):
            return dict(values)
    return {}
