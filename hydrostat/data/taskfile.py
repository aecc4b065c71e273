r'''Tasks from marker trajectories: a TOML task file and a CSV of marker positions.

Task file (every key but ``trajectories`` and ``[[marker]]`` is optional)::

    name = "ema-tip-blade"
    model = "tongue.toml"        # default model for 'hydrostat track --task' (a model file or a built-in name)
    exciters = "bilateral"       # exciter set to build the model with, if it has several
    trajectories = "ema.csv"     # relative to this file
    unit = "mm"                  # length unit of the CSV and of marker positions: m (default), cm, mm, um
    smoothing = 0.0              # 0: interpolating cubic spline; > 0: smoothing spline λ; "auto": λ by GCV
    max_gap = 0.05               # s: longest allowed interval without a sample (NaN rows are gaps)
    relative = false             # true: targets = rest position + (sample − first sample)
    duration = 1.0               # s; default: last sample time − first

    [[marker]]
    name = "tip"
    position = [1.5, 0.0, 2.0]   # rest position (in `unit`), located in the mesh …
    axes = "xyz"                 # tracked axes (default xyz)
    weight = 1.0                 # weight of its rows in the motion target (default 1)

    [[marker]]
    name = "blade"
    element = 12                 # … or element and natural coordinates in [−1, 1]³
    xi = [0.0, 0.5, 1.0]

    [[marker]]
    name = "n40"
    node = 40                    # … or a mesh node (a corner of an element holding it)

CSV: a header row ``time, tip.x, tip.y, tip.z, blade.x, …`` (any column
order; extra columns are ignored; a unit may follow a name as ``tip.x [mm]``
or ``time (ms)`` and must then agree across the length columns and with
``unit``), then one row per sample. Time is in seconds (or the unit its
column declares), strictly increasing, at any rate; the first row is t = 0
of the task. Every row has as many fields as the header; empty cells and
``nan`` are missing samples.

Resampling: per marker coordinate, the samples that are present are fitted
by scipy's not-a-knot :class:`~scipy.interpolate.CubicSpline` (``smoothing
= 0``, passes through every sample) or by
:func:`~scipy.interpolate.make_smoothing_spline` (a cubic smoothing spline
minimising Σ (y_i − s(t_i))² + λ ∫ s''² dt; ``"auto"`` chooses λ by
generalised cross-validation). The controller evaluates it at its own steps
(any step, slower or faster sampling alike); :meth:`MarkerTask.velocity` is
the spline's derivative, and the controllers take each step's velocity
target from it at the step's midpoint, ṗ*(t_k + h/2)
(:mod:`hydrostat.control.controller` states why). Before the first and after
the last sample the position is held (velocity zero).

A marker's target rows are the trilinear interpolation of its element's
nodes (:mod:`hydrostat.data.markers`); the point id of marker i is
n_nodes + i.
'''
from __future__ import annotations

import csv
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import HydrostatError, ModelError
from ..fe import element as hex8
from ..fe.model import Model
from .errors import DataFileError
from .markers import Marker, locate

UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}
TIME_UNITS = {"s": 1.0, "ms": 1e-3}
_TOP = {"name", "model", "exciters", "trajectories", "unit", "smoothing", "max_gap", "relative", "duration", "marker"}
_MARKER = {"name", "position", "element", "xi", "node", "axes", "weight"}
_HEAD = re.compile(r"\s*(.*?)\s*(?:[\[(]\s*([^\])]*?)\s*[\])])?\s*")
DEFAULT_MAX_GAP = 0.05


@dataclass(frozen=True, eq=False)
class MarkerTask:
    """Target trajectories of markers at material points of a model's mesh.

    Works with :func:`hydrostat.output.run.track` like a node task: ``name``,
    ``nodes`` (a point id per marker), ``position(t)`` (n, 3), ``duration``,
    and :meth:`controller`, which builds the tracking controller on the
    markers' rows and their weights.
    """

    name: str
    markers: tuple[Marker, ...]
    support: np.ndarray
    """(n, 8) element nodes of each marker."""
    coefficients: np.ndarray
    """(n, 8) shape function values N_a(ξ) of each marker."""
    ids: np.ndarray
    """(n,) point ids, n_nodes + marker index."""
    times: np.ndarray
    """(K,) sample times from 0, s."""
    samples: np.ndarray
    """(K, n, 3) target positions, m (NaN where missing)."""
    duration: float
    axes: tuple[str, ...]
    weights: np.ndarray
    smoothing: float | str = 0.0
    exciters: str | None = None
    source: str = ""
    _splines: list = field(default_factory=list, repr=False)

    def __post_init__(self):
        if not self._splines:
            self._splines.extend(_fit(self.times, self.samples[:, i, :], self.smoothing)
                                 for i in range(len(self.markers)))

    @property
    def nodes(self) -> np.ndarray:
        return self.ids

    @property
    def n_targets(self) -> int:
        return len(self.markers)

    def position(self, t) -> np.ndarray:
        """Target positions at ``t``: (n, 3) for a scalar, (len(t), n, 3) for an array; held outside the samples."""
        t = np.asarray(t, dtype=float)
        out = np.stack([self._eval(s, t, 0) for s in self._splines], axis=-2)
        return out

    def velocity(self, t) -> np.ndarray:
        """The spline's derivative, m/s (zero where the position is held)."""
        t = np.asarray(t, dtype=float)
        return np.stack([self._eval(s, t, 1) for s in self._splines], axis=-2)

    def _eval(self, spline, t, nu):
        lo, hi = spline[1], spline[2]
        tc = np.clip(t, lo, hi)
        v = spline[0](tc, nu) if nu else spline[0](tc)
        if nu:
            v = np.where(((t < lo) | (t > hi))[..., None], 0.0, v)
        return v

    def rest_positions(self, model: Model) -> np.ndarray:
        return np.einsum("np,npi->ni", self.coefficients, model.mesh.nodes[self.support])

    def targets(self):
        from ..control.targets import Targets

        return Targets.of_points(self.ids, self.support, self.coefficients, list(self.axes),
                                 [m.name for m in self.markers])

    def reference(self, t: float) -> np.ndarray:
        """p*(t) in the rows of :meth:`targets` (marker-major, the marker's axes)."""
        return self._rows(self.position(t))

    def reference_velocity(self, t: float) -> np.ndarray:
        """ṗ*(t), the spline's derivative, in the rows of :meth:`targets`; the controllers take their
        velocity targets from it at each step's midpoint (:mod:`hydrostat.control.controller`)."""
        return self._rows(self.velocity(t))

    def _rows(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) per-marker values → the target rows (each marker's axes)."""
        return np.concatenate([p[i, ["xyz".index(c) for c in a]] for i, a in enumerate(self.axes)])

    def point_weights(self) -> dict[int, float]:
        """Weight of each marker by its point id (the controllers' default terms apply them)."""
        return {int(i): float(w) for i, w in zip(self.ids, self.weights)}

    def controller(self, sim, terms=None, settings=None):
        """The tracking controller on the markers; default terms weight each marker's rows by its weight."""
        from ..control.controller import ControllerSettings, TrackingController

        settings = ControllerSettings() if settings is None else settings
        return TrackingController.for_task(sim, self, terms=terms, settings=settings)


def _fit(times: np.ndarray, y: np.ndarray, smoothing):
    """A spline of one marker's present samples (K', 3): (callable, first time, last time)."""
    from scipy.interpolate import CubicSpline, make_smoothing_spline

    ok = np.isfinite(y).all(axis=1)
    t, v = times[ok], y[ok]
    if len(t) == 1:
        const = v[0]
        return (lambda s, nu=0: np.broadcast_to(const * (0 if nu else 1), np.shape(s) + (3,)).copy(), t[0], t[0])
    if smoothing == 0 or len(t) < 5:
        s = CubicSpline(t, v, axis=0, bc_type="not-a-knot" if len(t) > 3 else "natural")
        return (lambda x, nu=0: s(x, nu), t[0], t[-1])
    lam = None if smoothing == "auto" else float(smoothing)
    parts = [make_smoothing_spline(t, v[:, k], lam=lam) for k in range(3)]
    return (lambda x, nu=0: np.stack([p(x, nu) for p in parts], axis=-1), t[0], t[-1])


# -- reading ---------------------------------------------------------------------------------
def _number(v) -> bool:
    # TOML's true and false arrive as Python bools, which are ints: ``node = true`` would be node 1
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _unit(text: str, file, where, table=UNITS, what="length") -> float:
    if text not in table:
        raise DataFileError(file, where, f"unknown {what} unit {text!r}; use one of: {', '.join(table)}")
    return table[text]


def read_trajectories(path: str | Path, names: list[str], unit: str = "m", max_gap: float = DEFAULT_MAX_GAP):
    """(times from 0 (K,), positions in m (K, n, 3) with NaN where missing) for markers ``names``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise DataFileError(path, None, f"cannot read trajectory file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise DataFileError(path, None, f"not UTF-8 text: {exc}") from exc
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(text.splitlines()))
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise DataFileError(path, None, "empty trajectory file: expected a header 'time, <marker>.x, …'")
    hline, header = rows[0]
    cols, units = {}, {}
    for j, h in enumerate(header):
        m = _HEAD.fullmatch(h)
        name, u = m.group(1), m.group(2)
        if not name:
            # a column without a name is read by nobody: refused where it holds values (an empty one, a
            # spreadsheet's trailing separator, is passed over)
            held = next((line for line, r in rows[1:] if j < len(r) and r[j].strip()), None)
            if held is not None:
                after = f" (after {header[j - 1].strip()!r})" if j else ""
                raise DataFileError(path, f"line {held}", f"column {j + 1}{after} has values but no name in the "
                                                          f"header (line {hline}); name it or delete it")
            continue
        if name in cols:
            raise DataFileError(path, f"line {hline}", f"column {name!r} appears twice")
        cols[name] = j
        if u:
            units[name] = u
    if "time" not in cols:
        raise DataFileError(path, f"line {hline}", f"no 'time' column; the header has: {', '.join(cols)}")
    tscale = _unit(units.get("time", "s"), path, f"line {hline}, column time", TIME_UNITS, "time")
    need = [f"{n}.{c}" for n in names for c in "xyz"]
    missing = [c for c in need if c not in cols]
    if missing:
        raise DataFileError(path, f"line {hline}", f"missing column {missing[0]!r} (marker {missing[0][:-2]}); "
                                                   f"the header has: {', '.join(cols)}")
    declared = {c: units[c] for c in need if c in units}
    if len(set(declared.values())) > 1:
        a, b = sorted(set(declared.values()))[:2]
        ca = next(c for c, u in declared.items() if u == a)
        cb = next(c for c, u in declared.items() if u == b)
        raise DataFileError(path, f"line {hline}", f"mixed units: column {ca!r} is in {a}, {cb!r} in {b}")
    if declared:
        u = next(iter(declared.values()))
        if len(declared) != len(need):
            c = next(c for c in need if c not in declared)
            raise DataFileError(path, f"line {hline}", f"mixed units: column {c!r} declares no unit, others {u}")
        if u != unit and unit != "m":
            raise DataFileError(path, f"line {hline}", f"the columns are in {u}, the task file says unit = {unit!r}")
        unit = u
    scale = _unit(unit, path, f"line {hline}")
    idx = [cols["time"]] + [cols[c] for c in need]
    times, data, lines = [], [], []
    for line, r in rows[1:]:
        if len(r) != len(header):
            # fields are read by position: a stray or lost separator puts values under the wrong columns,
            # and a short row would pass for missing samples, which are empty cells (',,') instead
            n = len(r)
            raise DataFileError(path, f"line {line}", f"{n} field{'s' * (n != 1)}, but the header (line {hline}) "
                                                      f"has {len(header)}; write a missing sample as an empty cell")
        vals = []
        for k, j in enumerate(idx):
            cell = r[j].strip()
            col = "time" if k == 0 else need[k - 1]
            if cell == "" or cell.lower() == "nan":
                if k == 0:
                    raise DataFileError(path, f"line {line}", "missing time")
                vals.append(math.nan)
                continue
            try:
                v = float(cell)
            except ValueError:
                raise DataFileError(path, f"line {line}, column {col}", f"not a number: {cell[:40]!r}") from None
            if not math.isfinite(v):
                raise DataFileError(path, f"line {line}, column {col}", f"not a finite number: {cell!r}")
            vals.append(v)
        if times and vals[0] * tscale <= times[-1]:
            raise DataFileError(path, f"line {line}", f"time {vals[0]:g} does not increase (previous row "
                                                      f"line {lines[-1]} has {times[-1] / tscale:g}): sort the rows")
        times.append(vals[0] * tscale)
        data.append(vals[1:])
        lines.append(line)
    if len(times) < 2:
        raise DataFileError(path, None, "needs at least two samples")
    t = np.array(times)
    X = np.array(data).reshape(len(t), len(names), 3) * scale
    for i, n in enumerate(names):
        partial = np.isnan(X[:, i]).any(axis=1) & ~np.isnan(X[:, i]).all(axis=1)
        if partial.any():
            k = int(np.flatnonzero(partial)[0])
            raise DataFileError(path, f"line {lines[k]}", f"marker {n} has some coordinates missing at t = {t[k]:g} s")
        ok = ~np.isnan(X[:, i, 0])
        if not ok.any():
            raise DataFileError(path, None, f"marker {n} has no sample")
        tt = np.concatenate([[t[0]], t[ok], [t[-1]]])
        gaps = np.diff(tt)
        if (gaps > max_gap + 1e-12).any():
            k = int(np.argmax(gaps > max_gap + 1e-12))
            raise DataFileError(path, None, f"marker {n} has no sample from t = {tt[k]:g} s to t = {tt[k + 1]:g} s "
                                            f"({gaps[k]:g} s; max_gap = {max_gap:g} s)")
    return t - t[0], X


def task_file_info(path: str | Path) -> dict:
    """The task file's table (to find its model and exciter set before the model is built)."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DataFileError(path, None, f"cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise DataFileError(path, None, f"not valid TOML: {exc}") from exc


def task_model_spec(path: str | Path) -> str | None:
    """The ``model`` a task file names, as a spec for ``problems.get_model`` (a file path resolved
    relative to the task file)."""
    path = Path(path)
    spec = task_file_info(path).get("model")
    if spec is None:
        return None
    if not isinstance(spec, str):
        raise DataFileError(path, "model", f"must be a string, got {spec!r}")
    if spec.endswith(".toml") or "/" in spec:
        return str((path.parent / spec).resolve())
    return spec


def task_exciters(path: str | Path) -> str | None:
    """The exciter set a task file asks for, if any (its name is checked against the model by
    ``problems.files.model_and_task``, which knows the model's sets)."""
    path = Path(path)
    exciters = task_file_info(path).get("exciters")
    if exciters is not None and not isinstance(exciters, str):
        raise DataFileError(path, "exciters", f"must be the name of an exciter set, got {exciters!r}")
    return exciters


def _marker(path: Path, model: Model, m, i: int, scale: float) -> tuple[Marker, str, float]:
    key = f"marker[{i}]"
    if not isinstance(m, dict):
        raise DataFileError(path, key, "must be a table [[marker]]")
    extra = sorted(set(m) - _MARKER)
    if extra:
        raise DataFileError(path, f"{key}.{extra[0]}", f"unknown key; allowed: {', '.join(sorted(_MARKER))}")
    name = m.get("name")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_\-]+", name):
        raise DataFileError(path, f"{key}.name", f"a marker needs a name of letters, digits, _ or -, got {name!r}")
    ways = [k for k in ("position", "element", "node") if k in m]
    if len(ways) != 1:
        raise DataFileError(path, key, f"marker {name}: give exactly one of position, element (+ xi) or node")
    mesh = model.mesh
    try:
        if "position" in m:
            p = m["position"]
            if not (isinstance(p, list) and len(p) == 3 and all(_number(v) for v in p)):
                raise DataFileError(path, f"{key}.position", f"marker {name}: must be 3 numbers, got {p!r}")
            mk = locate(mesh, np.asarray(p, dtype=float) * scale, name)
        elif "element" in m:
            e, xi = m["element"], m.get("xi")
            if not isinstance(e, int) or isinstance(e, bool):
                raise DataFileError(path, f"{key}.element", f"marker {name}: must be an element index, got {e!r}")
            if not (isinstance(xi, list) and len(xi) == 3 and all(_number(v) for v in xi)):
                raise DataFileError(path, f"{key}.xi", f"marker {name}: needs 3 natural coordinates (numbers in "
                                                       f"[−1, 1]), got {xi!r}")
            mk = Marker(name, e, tuple(xi)).check(mesh)
        else:
            n = m["node"]
            if not isinstance(n, int) or isinstance(n, bool):
                raise DataFileError(path, f"{key}.node", f"marker {name}: must be a node index, got {n!r}")
            if not 0 <= n < mesh.n_nodes:
                raise DataFileError(path, f"{key}.node", f"marker {name}: node {n!r} is not in the mesh "
                                                         f"(nodes 0…{mesh.n_nodes - 1})")
            where = np.argwhere(mesh.elements == n)
            if not len(where):
                raise DataFileError(path, f"{key}.node", f"marker {name}: node {n} belongs to no element")
            e, a = where[0]
            mk = Marker(name, int(e), tuple(hex8.CORNERS[a]))
    except DataFileError:
        raise
    except HydrostatError as exc:
        raise DataFileError(path, key, str(exc)) from exc
    axes = m.get("axes", "xyz")
    if not (isinstance(axes, str) and axes and set(axes) <= set("xyz") and len(set(axes)) == len(axes)):
        raise DataFileError(path, f"{key}.axes", f"marker {name}: axes must be distinct letters of 'xyz', got {axes!r}")
    w = m.get("weight", 1.0)
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w >= 0):
        raise DataFileError(path, f"{key}.weight", f"marker {name}: weight must be a finite number ≥ 0, got {w!r}")
    return mk, axes, float(w)


def read_task(path: str | Path, model: Model) -> MarkerTask:
    """The marker task of a task file (module docstring) on ``model``."""
    path = Path(path)
    d = task_file_info(path)
    extra = sorted(set(d) - _TOP)
    if extra:
        raise DataFileError(path, extra[0], f"unknown key; allowed: {', '.join(sorted(_TOP))}")
    if "trajectories" not in d:
        raise DataFileError(path, "trajectories", "missing key 'trajectories': the CSV of marker positions")
    if not isinstance(d["trajectories"], str) or not d["trajectories"]:
        raise DataFileError(path, "trajectories", f"must be the CSV file's name, got {d['trajectories']!r}")
    unit = d.get("unit", "m")
    if not isinstance(unit, str):
        raise DataFileError(path, "unit", f"must be a string, got {unit!r}")
    scale = _unit(unit, path, "unit")
    max_gap = d.get("max_gap", DEFAULT_MAX_GAP)
    if isinstance(max_gap, bool) or not isinstance(max_gap, (int, float)) or not max_gap > 0:
        raise DataFileError(path, "max_gap", f"must be a positive number of seconds, got {max_gap!r}")
    smoothing = d.get("smoothing", 0.0)
    if not (smoothing == "auto" or (isinstance(smoothing, (int, float)) and not isinstance(smoothing, bool)
                                    and math.isfinite(smoothing) and smoothing >= 0)):
        raise DataFileError(path, "smoothing", f"must be a number ≥ 0 or 'auto', got {smoothing!r}")
    relative = d.get("relative", False)
    if not isinstance(relative, bool):
        raise DataFileError(path, "relative", f"must be true or false, got {relative!r}")
    exciters = task_exciters(path)
    built = getattr(model, "source", {}).get("exciters")
    if exciters is not None and built is not None and exciters != built:
        raise DataFileError(path, "exciters", f"the task asks for exciter set {exciters!r}, model {model.name} "
                                              f"was built with {built!r}: build it with problems."
                                              f"get_model_with_exciters(spec, {exciters!r}), or take model and task "
                                              "together from problems.files.model_and_task(path)")
    markers = d.get("marker")
    if not isinstance(markers, list) or not markers:
        raise DataFileError(path, "marker", "missing [[marker]] tables: a task needs at least one marker")
    parsed = [_marker(path, model, m, i, scale) for i, m in enumerate(markers)]
    names = [p[0].name for p in parsed]
    if len(set(names)) != len(names):
        raise DataFileError(path, "marker", f"two markers are named {next(n for n in names if names.count(n) > 1)!r}")
    if not any(p[2] > 0 for p in parsed):
        raise DataFileError(path, "marker", "every marker has weight 0: nothing would be tracked; give at least one "
                                            "a weight > 0")
    t, X = read_trajectories(path.parent / str(d["trajectories"]), names, unit, float(max_gap))
    mesh = model.mesh
    support = np.array([mesh.elements[p[0].element] for p in parsed])
    coef = np.array([p[0].weights() for p in parsed])
    rest = np.einsum("np,npi->ni", coef, mesh.nodes[support])
    first = np.array([X[np.flatnonzero(~np.isnan(X[:, i, 0]))[0], i] for i in range(len(names))])
    size = np.ptp(mesh.nodes[mesh.nodes_in_elements()], axis=0).max()
    far = np.linalg.norm(first - rest, axis=1)
    if relative:
        X = X - first[None] + rest[None]
    elif (far > size).any():
        i = int(np.argmax(far))
        raise DataFileError(path, "unit", f"marker {names[i]}'s trajectory starts {far[i]:.3g} m from its rest position "
                                          f"{rest[i].tolist()} m, farther than the body's size {size:.3g} m: is the "
                                          f"unit ({unit!r}) right? (or set relative = true)")
    duration = d.get("duration", float(t[-1]))
    if not (_number(duration) and math.isfinite(duration) and duration > 0):
        raise DataFileError(path, "duration", f"must be a finite positive number of seconds, got {duration!r}")
    name = d.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise DataFileError(path, "name", f"must be a non-empty string, got {name!r}")
    try:
        return MarkerTask(name, tuple(p[0] for p in parsed), support, coef,
                          mesh.n_nodes + np.arange(len(parsed), dtype=np.int64), t, X, float(duration),
                          tuple(p[1] for p in parsed), np.array([p[2] for p in parsed]), smoothing, exciters,
                          f"{path.name} + {Path(str(d['trajectories'])).name}")
    except ModelError as exc:
        raise DataFileError(path, None, str(exc)) from exc
