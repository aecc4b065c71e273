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
        elif name == "Cubic":
            from hydrostat.control import criteria

            out.append(getattr(criteria, name)(**kw))
        elif hasattr(T, name) and isinstance(getattr(T, name), type):
            out.append(getattr(T, name)(**kw))
        else:
            raise HydrostatError(f"unknown term {name!r} in a sweep case")
    return out


def tracking_case(config: dict) -> dict:
    from hydrostat.control.controller import ControllerSettings
    from hydrostat.fe.step import Simulator
    from hydrostat.output.run import track

    from . import get_model_with_exciters, model_spec
    from .tasks import TASK_EXCITERS, get_task

    spec = config["model"]
    data = os.environ.get("HYDROSTAT_ARTISYNTH_DIR")
    if spec == "artisynth":
        spec = model_spec("artisynth", data)
    model = get_model_with_exciters(spec, TASK_EXCITERS.get(config["task"]))
    task = get_task(config["task"], model, data_dir=spec.partition(":")[2] or None if spec.startswith("artisynth")
                    else None)
    kw = {k: config[k] for k in ("w_m", "w_a", "feedback_time", "solver") if k in config}
    if "solver" in kw:
        kw["fallbacks"] = () if kw["solver"] == "ipopt" else ("ipopt",)
    settings = ControllerSettings(**kw)
    terms = build_terms(config["terms"], model.exciter_names) if config.get("terms") else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = track(Simulator(model), task, settings=settings, terms=terms, steps=config.get("steps"),
                    progress=False, frames=False)
    out = {"model": model.name, "task": task.name, "exciters": list(model.exciter_names), "steps": rec.n_steps,
           "rms_tip_error_m": rec.rms_tip_error, "relative_error": rec.rms_tip_error / rec.peak_displacement,
           "peak_activation": rec.peak_activation(),
           "final_tip_mean_m": np.asarray(rec.actual[-1]).reshape(-1, 3).mean(axis=0).tolist()}
    if config.get("activations"):
        out["times"] = list(map(float, rec.times[1:]))
        out["activations"] = np.asarray(rec.activations).tolist()
    return out


def hemiparesis_case(config: dict) -> dict:
    """Forward experiment: the bilateral run's activations replayed with one side's muscles switched off.

    config: ``model``, ``task`` (default protrusion), ``steps``, ``side`` ('L' or 'R': the paralysed side).
    Tracks the task with the bilateral exciters, maps each bilateral activation to both of its unilateral
    exciters (SL to SL_L and SL_R), zeroes the paralysed side and simulates open loop; returns the tip's
    mean lateral deviation (final y minus the intact replay's final y, m).
    """
    from hydrostat.fe.step import Simulator

    from . import get_model_with_exciters, model_spec

    base = tracking_case({**config, "activations": True, "task": config.get("task", "protrusion")})
    spec = model_spec("artisynth", os.environ.get("HYDROSTAT_ARTISYNTH_DIR")) if config["model"] == "artisynth" \
        else config["model"]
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
