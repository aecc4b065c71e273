"""Case functions for sweeps (:mod:`hydrostat.sweep`): one tracking run from a JSON configuration.

``tracking_case(config)`` with config keys:

- ``model``: ``beam``, ``tongue`` or ``artisynth[:PATH]`` (``artisynth`` alone reads
  ``$HYDROSTAT_ARTISYNTH_DIR``); ``task``: a task name (problems.tasks);
- ``steps`` (optional, default: the whole task), ``solver`` (default qpoases),
  ``w_m``, ``w_a``, ``feedback_time`` (ControllerSettings);
- ``terms`` (optional): a list of ``[name, {kwargs}]`` of hydrostat terms
  (``MotionTarget``, ``L2``, ``L1``, ``WeightedL2``, ``Effort``, ``ActivationRate``,
  ``Bounds``, ``Paralysis`` with ``{"names": [...]}``, ``Cubic``);
  default: the controller's MotionTarget + L2;
- ``activations`` (optional): return the activation history too.

Returns RMS tip error, relative error, peak activation per exciter and the
final tip positions' mean (m).
"""
from __future__ import annotations

import os
import warnings

import numpy as np


def build_terms(specs, exciter_names):
    from hydrostat.control import terms as T
    from hydrostat.errors import HydrostatError

    out = []
    for name, kw in specs:
        kw = dict(kw)
        if name == "Paralysis":
            names = list(kw.get("names", []))
            unknown = [n for n in names if n not in exciter_names]
            if unknown:
                raise HydrostatError(f"unknown muscle/exciter {unknown[0]!r} in the lesion list; this model's "
                                     f"exciters are: {', '.join(exciter_names)}")
            out.append(T.Paralysis(*names))
        elif name in ("Cubic", "MinMax"):
            from hydrostat.control import criteria

            out.append(getattr(criteria, name)(**kw))
        elif hasattr(T, name) and isinstance(getattr(T, name), type):
            out.append(getattr(T, name)(**kw))
        else:
            raise HydrostatError(f"unknown term {name!r} in a sweep case")
    return out


def data_digest(spec: str) -> str | None:
    """SHA-256 of the data files model ``spec`` is read from, whichever exciter set is built: every file of
    an ArtiSynth folder (``artisynth`` alone: ``$HYDROSTAT_ARTISYNTH_DIR``), a model file and the mesh it
    names; None for a built-in model (the code version covers it) or data that cannot be found (building
    the model then says what is missing)."""
    import hashlib
    import tomllib
    from pathlib import Path

    from hydrostat.output.provenance import file_hash

    from . import split_spec

    base = split_spec(spec)[0]
    if base.partition(":")[0] == "artisynth":
        folder = base.partition(":")[2] or os.environ.get("HYDROSTAT_ARTISYNTH_DIR", "")
        root = Path(folder) if folder else None
        files = sorted(p for p in root.rglob("*") if p.is_file()) if root is not None and root.is_dir() else []
    elif base.endswith(".toml") and Path(base).is_file():
        root = Path(base).parent
        try:
            mesh = tomllib.loads(Path(base).read_text(encoding="utf-8")).get("mesh")
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            mesh = None
        files = [Path(base)] + ([root / mesh] if isinstance(mesh, str) and (root / mesh).is_file() else [])
    else:
        return None
    if not files:
        return None
    h = hashlib.sha256()
    for f in files:
        h.update(f"{f.relative_to(root) if f.is_relative_to(root) else f.name}:{file_hash(f)}\n".encode())
    return h.hexdigest()[:20]


def pin_data(cases: list[dict]) -> list[dict]:
    """``cases`` with each one's ``data``: the :func:`data_digest` of its model's files, computed here (the
    sweep's client), so that the case's cache key changes with the data and a worker that reads other
    data (another ``$HYDROSTAT_ARTISYNTH_DIR``) refuses the case instead of computing it on them."""
    digests: dict[str, str | None] = {}
    out = []
    for c in cases:
        spec = c.get("model", "tongue")
        if spec not in digests:
            digests[spec] = data_digest(spec)
        out.append({**c, "data": digests[spec]} if digests[spec] is not None else dict(c))
    return out


def case_spec(config: dict, default: str = "tongue") -> str:
    """The model spec of a case (``artisynth`` alone: the folder ``$HYDROSTAT_ARTISYNTH_DIR`` names), its
    data checked against the case's ``data`` (:func:`pin_data`) where it has one."""
    from hydrostat.errors import HydrostatError

    from . import model_spec

    spec = config.get("model", default)
    if spec == "artisynth":
        spec = model_spec("artisynth", os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    if config.get("data") is not None:
        found = data_digest(spec)
        if found != config["data"]:
            raise HydrostatError(f"model {spec}: its data files (digest {found}) are not the ones the sweep was "
                                 f"set up with ({config['data']}): this worker reads another data folder "
                                 "(HYDROSTAT_ARTISYNTH_DIR) or the files changed since")
    return spec


def model_and_task(config: dict):
    """(model, task) of a case: ``model`` spec, ``task`` name, optional ``exciters`` ('bilateral' or
    'unilateral'; default: the set the task asks for)."""
    from . import get_model_with_exciters
    from .tasks import TASK_EXCITERS, get_task

    spec = case_spec(config)
    model = get_model_with_exciters(spec, config.get("exciters") or TASK_EXCITERS.get(config["task"]))
    task = get_task(config["task"], model, data_dir=spec.partition(":")[2] or None if spec.startswith("artisynth")
                    else None)
    return model, task


def _controller_setup(config: dict, model):
    """(ControllerSettings, terms or None) from a case's ``w_m``, ``w_a``, ``feedback_time``, ``solver``, ``terms``."""
    from hydrostat.control.controller import ControllerSettings

    kw = {k: config[k] for k in ("w_m", "w_a", "feedback_time", "solver") if k in config}
    if "solver" in kw:
        kw["fallbacks"] = () if kw["solver"] == "ipopt" else ("ipopt",)
    terms = build_terms(config["terms"], model.exciter_names) if config.get("terms") else None
    return ControllerSettings(**kw), terms


def tracking_case(config: dict, controller_class=None) -> dict:
    from hydrostat.fe.step import Simulator
    from hydrostat.output.run import track

    model, task = model_and_task(config)
    settings, terms = _controller_setup(config, model)
    sim = Simulator(model)
    ctl = None
    if controller_class is not None:
        ctl = controller_class.for_task(sim, task, settings=settings, terms=terms)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = track(sim, task, settings=settings, terms=terms, steps=config.get("steps"),
                    progress=False, frames=False, controller=ctl)
    out = {"model": model.name, "task": task.name, "exciters": list(model.exciter_names), "steps": rec.n_steps,
           "rms_tip_error_m": rec.rms_tip_error, "relative_error": rec.rms_tip_error / rec.peak_displacement,
           "peak_activation": rec.peak_activation(),
           "final_tip_mean_m": np.asarray(rec.actual[-1]).reshape(-1, 3).mean(axis=0).tolist()}
    if config.get("activations") or ctl is not None:
        out["times"] = list(map(float, rec.times[1:]))
        out["activations"] = np.asarray(rec.activations).tolist()
    if ctl is not None:
        out.update(ctl.findings())
    return out


def ranges_case(config: dict) -> dict:
    """A tracking run (as :func:`tracking_case`) that also records, before the steps ``every`` apart
    (default 5, i.e. 50 ms) the feasible activation ranges for each ε of ``epsilons`` (default 1 %, 5 %)
    at the step's operating point, and the muscles' effectiveness (columns of H_m along and across the
    task direction: the mean tip displacement at ``peak_time``, default 0.5 s) at rest (step 0) and at
    the step nearest ``peak_time`` (or the last one). Each instant also gets the ranges of the set that
    tracks as well as the controller's own (regularised) choice, ε = f(a_chosen)/f* − 1 (key "as_chosen")."""
    from hydrostat.control.controller import TrackingController
    from hydrostat.control.redundancy import effectiveness, feasible_ranges

    every = int(config.get("every", 5))
    epsilons = [float(e) for e in config.get("epsilons", (0.01, 0.05))]
    peak_time = float(config.get("peak_time", 0.5))
    steps = config.get("steps")

    class Probe(TrackingController):
        instants: list = []
        eff: dict = {}

        def step(self, step_index=None):
            k = int(step_index or 0)
            t = self.sim.state.t
            names = self.sim.model.exciter_names
            if k == 0:
                p = self.reference(peak_time).reshape(-1, 3) - self.reference(0.0).reshape(-1, 3)
                self.direction = p.mean(axis=0)
            last = steps is not None and k == int(steps) - 1
            at_peak = abs(t - peak_time) < 0.5 * self.sim.settings.h or (last and "peak" not in self.eff)
            if k % every and not (k == 0 or at_peak):
                return super().step(step_index)
            _, _, H_m, _, v_bar = self.response()
            if k == 0 or at_peak:
                self.eff["rest" if k == 0 else "peak"] = {
                    "t": t, **effectiveness(H_m, self.targets, self.direction, names).as_dict()}
            if k % every:
                return super().step(step_index)
            pb = self.problem
            found = {str(e): feasible_ranges(H_m, v_bar, e, pb.lower, pb.upper, names=names) for e in epsilons}
            out = super().step(step_index)
            r = next(iter(found.values()))
            chosen = 0.5 * float(np.sum((v_bar - H_m @ out.a) ** 2))
            ratio = chosen / r.residual if r.residual > 0 else None
            if ratio is not None and ratio > 1:  # the activations that track as well as the chosen ones
                found["as_chosen"] = feasible_ranges(H_m, v_bar, ratio - 1, pb.lower, pb.upper, names=names)
            self.instants.append({"t": t, "step": k, "chosen": dict(zip(names, map(float, out.a))),
                                  "chosen_residual_over_optimal": ratio,
                                  "eps": {e: f.as_dict() for e, f in found.items()}})
            return out

        def findings(self):
            return {"instants": self.instants, "effectiveness": self.eff}

    Probe.instants, Probe.eff = [], {}
    return tracking_case(config, controller_class=Probe)


def hemiparesis_case(config: dict) -> dict:
    """Forward experiment: the bilateral run's activations replayed with one side's muscles switched off.

    config: ``model``, ``task`` (default protrusion), ``steps``, ``side`` ('L' or 'R': the paralysed side).
    Tracks the task with the bilateral exciters, maps each bilateral activation to both of its unilateral
    exciters (SL to SL_L and SL_R), zeroes the paralysed side and simulates open loop; returns the tip's
    mean lateral deviation (final y minus the intact replay's final y, m).
    """
    from hydrostat.fe.step import Simulator

    from . import get_model_with_exciters

    base = tracking_case({**config, "activations": True, "task": config.get("task", "protrusion")})
    spec = case_spec(config)
    uni = get_model_with_exciters(spec, "unilateral")
    names = list(uni.exciter_names)
    A = np.asarray(base["activations"])
    col = {n: i for i, n in enumerate(base["exciters"])}
    from .tasks import get_task

    tip = get_task(base["task"] if "task" in base else "protrusion", uni,
                   data_dir=spec.partition(":")[2] or None if spec.startswith("artisynth") else None).nodes

    def replay(off: str | None):
        sim = Simulator(uni)
        for row in A:
            a = np.array([0.0 if off and n.endswith("_" + off) else row[col[n[:-2]]] for n in names])
            sim.step(a)
        return sim.state.x[tip].mean(axis=0)

    intact = replay(None)
    lesioned = replay(config["side"])
    return {"side": config["side"], "tip_dy_m": float(lesioned[1] - intact[1]), "tip_dx_m": float(lesioned[0] - intact[0]),
            "tip_dz_m": float(lesioned[2] - intact[2]), "intact_tip_mean_m": intact.tolist(), "model": uni.name}


def stiffness_case(config: dict) -> dict:
    """Posture holding with a stiffness target: the tip nodes' stiffness along ``axis`` ('x' or 'z').

    config: ``model`` (default tongue; ``artisynth`` reads ``$HYDROSTAT_ARTISYNTH_DIR``), ``axis``, the target as ``ratio`` (k*/k_passive) or as
    ``fraction`` of the posture-holding maximum (:func:`hydrostat.fe.stiffness.max_stiffness`, tip within
    ``tolerance`` = 0.5 mm), ``steps`` (default 30), ``ramp_time`` (default 0.1 s). Zero-velocity targets on
    the tip nodes, MotionTarget + L2(1e-4) + ActivationRate(1e-2) + StiffnessTarget(as_constraint). Returns
    the passive and maximal stiffnesses, k_target, the measured k after every step, the largest tip
    displacement, the final activations, and where the run stopped if it failed.
    """
    from hydrostat.control.controller import TrackingController
    from hydrostat.control.stiffness import StiffnessTarget
    from hydrostat.control.targets import Targets
    from hydrostat.control.terms import L2, ActivationRate, MotionTarget
    from hydrostat.errors import HydrostatError
    from hydrostat.fe.step import Simulator
    from hydrostat.fe.stiffness import max_stiffness, stiffness

    from . import get_model_with_exciters

    model = get_model_with_exciters(case_spec(config), "bilateral")
    sim = Simulator(model)
    tip = model.node_sets["tip"]
    d = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[config["axis"]]
    tol = float(config.get("tolerance", 5e-4))
    k0 = stiffness(sim, tip, d)
    held = max_stiffness(sim, tip, d, posture_nodes=tip, tolerance=tol)
    free = max_stiffness(sim, tip, d)
    k_target = config["ratio"] * k0 if "ratio" in config else config["fraction"] * held.k
    targets = Targets.of_nodes(tip)
    rest = targets.measure(sim.state.x)
    term = StiffnessTarget(tip, d, k_target, as_constraint=True, ramp_time=float(config.get("ramp_time", 0.1)))
    ctl = TrackingController(sim, targets, lambda t: rest,
                             terms=[MotionTarget(1.0), L2(1e-4), ActivationRate(1e-2), term])
    ks, posture, a, error = [], [], np.zeros(sim.m), None
    for i in range(int(config.get("steps", 30))):
        try:
            step = ctl.step(i)
            a = step.a
            ks.append(stiffness(sim, tip, d, a))
        except HydrostatError as e:  # SimulationError, an infeasible QP or an unstable state
            error = f"step {i}: {type(e).__name__}: {str(e).splitlines()[0][:300]}"
            break
        posture.append(float(np.linalg.norm((step.actual - rest).reshape(-1, 3), axis=1).max()))
    last = ks[-10:]
    return {"model": model.name, "axis": config["axis"], "k_passive": k0, "k_target": k_target,
            "k_target_over_passive": k_target / k0, "k_max_posture": held.k, "k_max_posture_bound": held.upper_bound,
            "a_max_posture": held.a.tolist(), "k_max_free": free.k, "k_measured": ks[-1] if ks else None,
            "k_measured_mean_last10": float(np.mean(last)) if last else None, "k_history": ks,
            "max_tip_displacement_m": max(posture) if posture else None, "steps_done": len(ks),
            "final_activation": dict(zip(model.exciter_names, map(float, a))), "error": error}
